"""The dashboard and the plain log on the REAL runtime: `run_teleop` on the world twin (configs/sim.toml, the
scripted page flip) with the dashboard attached on a terminal (a pseudo-terminal as its keyboard), the
status dicts it was given captured, then fed through the dashboard and the plain log: every figure the
runtime reports (per-path rates and p50/p99, wrench raw and compensated, servo angles, finger bends,
pinch, fingertip forces, ERM duty, clutch, task state) appears where it belongs. The keys act on the
runtime: `e` re-engages the arm (`Runtime.engage_arm`), `q` ends the run (made safe, summary, the
runtime's exit code). One world-twin run for the whole module (~15 s)."""

from __future__ import annotations

import io
import os
import pty
import re
import threading
import time

import pytest
from rich.console import Console

from glovity.runtime.rig_config import default_config_path
from glovity.runtime.teleop import TeleopOptions, run_teleop
from glovity.view.dashboard import plain_line, render
from glovity.view.live import TeleopView
from glovity.view.status import BAD_STATES, ERMS, FINGERS, teleop_view

ANSI = re.compile(r"\x1b\[[0-9;?]*[A-Za-z]")
PATHS = ("hand", "haptics", "wrench", "arm")


def wait_for(pred, timeout_s: float, period_s: float = 0.02):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        v = pred()
        if v:
            return v
        time.sleep(period_s)
    return pred()


class Capture:
    """A StatusView beside the dashboard: keeps every status the runtime's loop handed out."""

    def __init__(self) -> None:
        self.statuses: list[dict] = []

    def start(self, runtime) -> None:
        pass

    def update(self, status: dict) -> None:
        self.statuses.append(status)

    def stop(self) -> None:
        pass


def _running(st: dict) -> bool:
    """Every path has written commands, and the hand and wrench paths are live (not in their safe state)."""
    p = st["paths"]
    return all(p[n]["outputs"] > 0 for n in PATHS) and not p["hand"]["safe"] and not p["wrench"]["safe"]


@pytest.fixture(scope="module")
def run():
    master, slave = pty.openpty()
    keyboard = os.fdopen(slave, "rb", buffering=0)
    screen = io.StringIO()
    console = Console(file=screen, force_terminal=True, width=120, color_system="standard")
    cap = Capture()
    view = TeleopView(8.0, "tui", None, screen, console, stdin=keyboard, extra=[cap])
    keys: dict = {}

    def operator() -> None:  # presses keys once the dashboard shows the rig running
        wait_for(lambda: view.live is not None and view.live.frames >= 3, 60.0)
        keys["running"] = bool(wait_for(lambda: cap.statuses and _running(cap.statuses[-1]), 25.0))
        os.write(master, b"e")
        keys["engaged"] = bool(wait_for(lambda: view.engage_requests >= 1, 5.0))
        n = view.live.frames
        wait_for(lambda: view.live.frames >= n + 2, 5.0)
        keys["t_quit"] = time.monotonic()
        os.write(master, b"q")

    presser = threading.Thread(target=operator, daemon=True)
    presser.start()
    t0 = time.monotonic()
    try:
        opts = TeleopOptions(config=str(default_config_path()), duration_s=90.0, status_period_s=0.125)
        res = run_teleop(opts, view=view, out=screen, stop_when=view.stop_when)
    finally:
        presser.join(timeout=5.0)
        keyboard.close()
        os.close(master)
    keys["t_end"] = time.monotonic()
    keys["elapsed_s"] = keys["t_end"] - t0
    return {"res": res, "view": view, "statuses": cap.statuses, "screen": screen.getvalue(), "keys": keys}


def _best(statuses: list[dict]) -> dict:
    """The latest status with every path running (else the last one): the one whose figures are checked."""
    running = [s for s in statuses if _running(s)]
    return running[-1] if running else statuses[-1]


def _dashboard(st: dict) -> list[str]:
    c = Console(width=140, record=True, file=io.StringIO())
    c.print(render(teleop_view(st)))
    return c.export_text().splitlines()


def _row(lines: list[str], start: str, section: str = "") -> str:
    """The first line starting with `start` after the section heading `── <section>`."""
    i = next(i for i, ln in enumerate(lines) if ln.startswith("── " + section)) if section else 0
    return next(ln for ln in lines[i:] if ln.startswith(start))


def _fmt(x, fmt: str) -> str:
    """As the views print a number: a zero has no sign."""
    s = fmt.format(x)
    return s[1:] if s.startswith("-") and float(s) == 0 else s


def _all(values, fmt: str) -> list[str]:
    return [_fmt(v, fmt) for v in values]


def test_the_dashboard_shows_every_figure_of_a_real_runtime_status(run):
    assert run["keys"]["running"], "the rig never had every path running: " + repr(run["statuses"][-1]["paths"])
    st = _best(run["statuses"])
    lines = _dashboard(st)
    for name in PATHS:
        p = st["paths"][name]
        row = _row(lines, f" {name:<8}", "paths")
        want = [_fmt(p["rate_hz"], "{:.1f}"), _fmt(p["input_hz"], "{:.1f}")]
        want += [_fmt(p[k], "{:.2f}") for k in ("latency_p50_ms", "latency_p99_ms")]
        assert row[35:].split()[:4] == want, (name, want, row)  # after the name and the route
        assert ("SAFE" in row) == p["safe"], (p, row)
    w = st["wrench"]
    for label, key in (" raw", "raw"), (" compensated", "compensated"):
        assert _row(lines, label).split()[1:7] == _all(w[key], "{:.2f}")
    assert _row(lines, " servos cmd").split()[2:6] == _all(st["servos"]["command_deg"], "{:.1f}")
    assert _row(lines, " servos now").split()[2:6] == _all(st["servos"]["present_deg"], "{:.1f}")
    g = st["glove"]
    bend = _row(lines, " bend")
    assert bend.split()[1:5] == _all([g["bend_deg"][f] for f in FINGERS], "{:.1f}")
    assert (
        f"{_fmt(g['thumb_bend_deg'], '{:.1f}')}/{_fmt(g['thumb_rot_deg'], '{:.1f}')}" in bend
        and f"{g['pinch']:4.2f}" in bend
    )
    h = st["hand"]
    assert _row(lines, " command ", "hand").split()[1:7] == _all(h["command"], "{:.0f}")
    assert _row(lines, " angle").split()[1:7] == _all(h["angles"], "{:.0f}")
    assert _row(lines, " force g").split()[2:8] == _all(h["forces_g"], "{:.0f}")
    for label, vals in ((" commanded", st["erm_duty"]), (" applied", g["erm_applied"])):
        assert re.findall(r"\d\.\d\d", _row(lines, label)) == _all(vals, "{:.2f}"), (label, vals)
    assert len(ERMS) == len(st["erm_duty"]) == 5
    a = st["arm"]
    clutch = _row(lines, " clutch")
    assert a["clutch"].upper() in clutch and f"state {a['state']}" in clutch
    assert _row(lines, " q rad").split()[2:8] == _all(a["q_rad"], "{:.3f}")
    t = st["task"]
    task = _row(lines, f" {t['name']}")
    assert f"phase {t['phase']}" in task and f"operator {t['operator']['phase']}" in task
    assert ("all OK" in lines[0]) == (not st["faults"] and not any(p["safe"] for p in st["paths"].values()))
    # every fault is in the banner: as the runtime worded it, or (a device in a bad state) on that device's own
    # banner line, which carries the same message (the banner says it once: view.status.problems)
    devices = teleop_view(st)["devices"]
    for f in st["faults"]:
        name, _, msg = f.partition(": ")
        own = name in devices and devices[name]["state"] in BAD_STATES
        assert any(f in ln or (own and name in ln and msg in ln) for ln in lines), (f, lines[:8])


def test_the_plain_log_line_carries_the_same_figures(run):
    st = _best(run["statuses"])
    line = plain_line(teleop_view(st))
    assert not ANSI.search(line) and "\n" not in line
    for name in PATHS:
        p = st["paths"][name]
        want = (
            f"{name} {_fmt(p['rate_hz'], '{:.1f}')}Hz p50 {p['latency_p50_ms']:.2f}ms p99 {p['latency_p99_ms']:.2f}ms"
        )
        assert want in line, (want, line)
    w = st["wrench"]
    assert "wrench raw " + ",".join(_all(w["raw"], "{:.2f}")) in line
    assert "comp " + ",".join(_all(w["compensated"], "{:.2f}")) in line
    assert "servos " + ",".join(_all(st["servos"]["command_deg"], "{:.1f}")) + "deg" in line
    assert "bend " + ",".join(_all([st["glove"]["bend_deg"][f] for f in FINGERS], "{:.0f}")) in line
    assert f"pinch {st['glove']['pinch']:.2f}" in line
    assert "force g " + ",".join(_all(st["hand"]["forces_g"], "{:.0f}")) in line
    assert "erm " + ",".join(_all(st["erm_duty"], "{:.2f}")) in line
    assert "applied " + ",".join(_all(st["glove"]["erm_applied"], "{:.2f}")) in line
    assert f"arm {st['arm']['state']} clutch {st['arm']['clutch']}" in line
    assert f"task {st['task']['name']}:{st['task']['phase']}" in line


def test_every_captured_status_renders_without_a_render_error(run):
    view = run["view"]
    assert len(run["statuses"]) >= 5 and view.live.render_errors == 0 and view.live.status_errors == 0
    assert view.live.mode == "tui" and view.live.status_fn is None  # drew what the loop took: one status() each
    for st in run["statuses"][:: max(1, len(run["statuses"]) // 10)]:
        _dashboard(st)
        plain_line(teleop_view(st))


def test_the_e_key_re_engages_the_arm_and_q_ends_the_run_safe_with_the_runtimes_exit_code(run):
    res, view, keys = run["res"], run["view"], run["keys"]
    assert keys["engaged"] and view.engage_requests == 1
    assert "engage requested" in [what for _, what in res.runtime.arm_teleop.events]
    assert keys["t_end"] - keys["t_quit"] < 15.0 and keys["elapsed_s"] < 80.0  # q, not the 90 s duration
    assert not res.interrupted and res.exit_code == (1 if res.problems else 0)
    assert res.summary[-1].startswith("  result   ") and ("FAILED" in res.summary[-1]) == bool(res.problems)
    assert any(ln.startswith("    servos       Torque Enable 0 0 0 0") for ln in res.summary)  # read back safe
    shown = ANSI.sub("", run["screen"])
    assert "re-engage the arm" in shown and "re-engage requested (1x)" in shown and "quit: stopping" in shown
    assert any(ln.startswith("  keys     arm re-engaged 1x") for ln in view.cost_lines())


def test_a_real_status_with_the_recorders_section_shows_it_beside_every_other_section(run):
    st = dict(_best(run["statuses"]))
    st["record"] = {
        "state": "recording",
        "episode": 1,
        "saved": 0,
        "discarded": 0,
        "elapsed_s": 2.5,
        "target_s": 30.0,
        "streams": ["glove", "hand", "ft", "forearm_cmd", "arm"],
        "last_flags": [],
        "out": "/tmp/episodes",
    }
    lines = _dashboard(st)
    assert any("RECORDING" in ln and "episode 1" in ln and "2.5 s / 30.0 s" in ln for ln in lines)
    assert _row(lines, " streams", "record").split()[1:] == st["record"]["streams"]
    assert _row(lines, " raw", "wrench")  # the other sections are still there
    line = plain_line(teleop_view(st))
    assert "record RECORDING ep 1 saved 0 discarded 0 2.5s/30.0s [glove,hand,ft,forearm_cmd,arm]" in line
