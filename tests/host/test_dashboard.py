"""The teleop dashboard and plain log render the status dict only, and a device in trouble cannot be missed."""

from __future__ import annotations

import copy
import io
import re
import threading
import time

import pytest
from rich.console import Console

from glovity.view.dashboard import plain_line, render
from glovity.view.live import LiveView
from glovity.view.status import SCHEMA, problems, teleop_view

ANSI = re.compile(r"\x1b\[[0-9;?]*[A-Za-z]")


def _ok(name: str, port: str) -> dict:
    return {"device": name, "port": port, "state": "ok", "message": "", "losses": 0, "recoveries": 0, "faults": 0}


SAMPLE = {
    "schema": SCHEMA,
    "t_s": 12.34,
    "rig": {"config": "configs/sim.toml"},
    "paths": {
        "hand": {"rate_hz": 99.8, "input_hz": 100.0, "latency_p50_ms": 0.21, "latency_p99_ms": 0.74, "safe": False},
        "haptics": {"rate_hz": 60.1, "latency_p50_ms": 0.3, "latency_p99_ms": 1.13, "safe": False},
        "wrench": {"rate_hz": 100.0, "input_hz": 100.0, "latency_p50_ms": 0.35, "latency_p99_ms": 1.27, "safe": False},
        "arm": {"rate_hz": 98.5, "input_hz": 100.0, "latency_p50_ms": 0.41, "latency_p99_ms": 1.52, "safe": False},
    },
    "devices": {
        "glove": _ok("glove", "/dev/pts/4"),
        "rh56": _ok("RH56 hand", "/dev/pts/5"),
        "ft300": _ok("Robotiq FT300", "/dev/pts/6"),
        "forearm": _ok("forearm", "/dev/pts/7"),
        "arm": _ok("UR5e", "127.0.0.2"),
    },
    "wrench": {"raw": [1.25, -0.5, 10.31, 0.01, 0.02, -0.003], "compensated": [0.22, -0.1, 3.14, 0.0, 0.01, 0.0]},
    "servos": {"command_deg": [181.2, 178.9, 180.0, 183.4], "present_deg": [181.0, 179.1, 180.2, 183.0]},
    "glove": {
        "bend_deg": {"index": 12.0, "middle": 30.5, "ring": 44.1, "little": 50.0},
        "thumb_bend_deg": 10.0,
        "thumb_rot_deg": -5.0,
        "pinch": 0.42,
        "erm_applied": [0.0, 0.5, 0.2, 0.0, 0.0],
    },
    "hand": {
        "command": [800, 700, 600, 500, 400, 300],
        "angles": [810, 705, 600, 520, 400, 310],
        "forces_g": [0, 0, 10, 157, 123, 0],
    },
    "erm_duty": [0.0, 0.55, 0.2, 0.0, 0.0],
    "arm": {"clutch": "engaged", "state": "following", "q_rad": [0.0, -1.571, 1.571, -1.571, -1.571, 0.0]},
    "task": {"name": "page-flip", "phase": "slide", "success": None},
    "faults": [],
}


def _text(status: dict, width: int = 120) -> str:
    c = Console(width=width, record=True, file=io.StringIO())
    c.print(render(teleop_view(status)))
    return c.export_text()


def _ansi(status: dict) -> str:
    c = Console(width=120, file=io.StringIO(), force_terminal=True, color_system="standard")
    c.print(render(teleop_view(status)))
    return c.file.getvalue()


def _with(**changes) -> dict:
    st = copy.deepcopy(SAMPLE)
    for dotted, value in changes.items():
        d = st
        *parents, leaf = dotted.split("__")
        for p in parents:
            d = d[p]
        d[leaf] = value
    return st


def test_dashboard_shows_every_signal_of_a_representative_status():
    out = _text(SAMPLE)
    assert "all OK" in out and "configs/sim.toml" in out and "12.3 s" in out
    # per-path rates and latencies
    for line_start, figures in (
        (" hand", ("99.8", "0.21", "0.74")),
        (" haptics", ("60.1", "1.13")),
        (" wrench", ("100.0", "0.35", "1.27")),
        (" arm", ("98.5", "0.41", "1.52")),
    ):
        row = next(line for line in out.splitlines() if line.startswith(line_start) and "->" in line)
        assert all(f in row for f in figures), row
    raw = next(line for line in out.splitlines() if line.startswith(" raw"))
    comp = next(line for line in out.splitlines() if line.startswith(" compensated"))
    assert "1.25" in raw and "10.31" in raw and "3.14" in comp and "0.22" in comp
    assert "181.2" in out and "183.4" in out and "179.1" in out  # servo commands and present angles
    bend = next(line for line in out.splitlines() if line.startswith(" bend"))
    assert all(v in bend for v in ("12.0", "30.5", "44.1", "50.0", "10.0/-5.0", "0.42"))  # fingers, thumb, pinch
    force = next(line for line in out.splitlines() if line.startswith(" force g"))
    assert "157" in force and "123" in force
    commanded = next(line for line in out.splitlines() if line.startswith(" commanded"))
    applied = next(line for line in out.splitlines() if line.startswith(" applied"))
    assert "0.55" in commanded and "0.50" in applied
    assert "ENGAGED" in out and "following" in out and "-1.571" in out
    assert "page-flip" in out and "slide" in out
    assert "nan" not in out.lower()


def test_a_lost_device_is_in_a_red_banner_and_its_row_in_reverse_video():
    st = _with(
        devices__ft300={
            **_ok("Robotiq FT300", "/dev/pts/6"),
            "state": "lost",
            "losses": 1,
            "message": "Robotiq FT300 on /dev/pts/6: the port vanished; check the adapter",
        }
    )
    out = _text(st)
    first = out.splitlines()[:3]
    assert "1 PROBLEM" in first[0]
    assert first[1].startswith("!! ft300 on /dev/pts/6 LOST: Robotiq FT300 on /dev/pts/6: the port vanished")
    ansi = _ansi(st)
    # white on red (37;41) around the device's name and its state
    assert re.search(r"\x1b\[1;37;41m ft300 +\x1b\[0m\x1b\[1;37;41m LOST", ansi)
    assert "all OK" not in out


@pytest.mark.parametrize("state", ["stale", "fault"])
def test_a_stale_or_faulted_device_is_a_problem_too(state):
    st = _with(devices__rh56={**_ok("RH56 hand", "/dev/pts/5"), "state": state, "message": f"hand {state}"})
    out = _text(st)
    assert f"!! rh56 on /dev/pts/5 {state.upper()}: hand {state}" in out
    assert problems(teleop_view(st)) == [f"rh56 on /dev/pts/5 {state.upper()}: hand {state}"]


def test_a_path_in_its_safe_state_and_the_runtimes_faults_are_in_the_banner():
    st = _with(
        paths__wrench={**SAMPLE["paths"]["wrench"], "safe": True, "reason": "stale FT300 stream"},
        faults=["twin forearm (pid 123) exited with code 1"],
        arm={**SAMPLE["arm"], "force_stop": True},
    )
    out = _text(st)
    assert "3 PROBLEMS" in out
    assert "!! wrench path in its SAFE state: stale FT300 stream" in out
    assert "!! twin forearm (pid 123) exited with code 1" in out
    assert "!! arm FORCE STOP" in out
    row = next(line for line in out.splitlines() if line.startswith(" wrench") and "->" in line)
    assert "SAFE: stale FT300 stream" in row


def test_an_empty_status_renders_as_waiting_not_as_all_ok():
    out = _text({})
    assert "waiting for the first status" in out and "all OK" not in out
    assert "FT300 and forearm: not in this rig" in out and "RH56: not in this rig" in out
    assert "arm and tracker: not in this rig" in out and "glove" in out
    assert plain_line(teleop_view({})) == "t=- | ok"


def test_missing_devices_are_shown_as_absent_and_nothing_else_breaks():
    st = {k: v for k, v in SAMPLE.items() if k not in ("wrench", "servos", "arm", "task")}
    st["devices"] = {k: v for k, v in SAMPLE["devices"].items() if k in ("glove", "rh56")}
    st["paths"] = {k: v for k, v in SAMPLE["paths"].items() if k in ("hand", "haptics")}
    out = _text(st)
    assert "FT300 and forearm: not in this rig" in out and "arm and tracker: not in this rig" in out
    assert "ft300" not in out and "all OK" in out and "0.74" in out


def test_empty_values_render_as_dashes():
    st = {
        "schema": SCHEMA,
        "paths": {"hand": {}, "wrench": {"rate_hz": None}},
        "devices": {"glove": {}, "ft300": {"state": "ok"}},
        "wrench": {"raw": [], "compensated": None},
        "servos": {"command_deg": []},
        "glove": {"bend_deg": {}, "pinch": None},
        "hand": {"forces_g": [], "angles": [1, 2]},  # a wrong length is not shown as if it were six DOFs
        "erm_duty": [],
        "arm": {"q_rad": []},
        "task": {"name": ""},
        "faults": [],
    }
    out = _text(st)
    raw = next(line for line in out.splitlines() if line.startswith(" raw"))
    assert raw.split()[1:] == ["-"] * 6
    angle = next(line for line in out.splitlines() if line.startswith(" angle"))
    assert angle.split()[1:] == ["-"] * 6
    assert "UNKNOWN" in out  # a device that reports no state is not shown as OK
    assert "nan" not in out.lower()


def test_a_nan_or_a_string_never_shows_as_a_value():
    st = _with(wrench__raw=[float("nan"), 1.0, "x", float("inf"), 2.0, 3.0], glove__pinch=float("nan"))
    view = teleop_view(st)
    assert view["wrench"]["raw"] == [None, 1.0, None, None, 2.0, 3.0] and view["glove"]["pinch"] is None
    out = _text(st)
    assert "nan" not in out.lower() and "inf" not in out.lower()


def test_the_plain_line_has_no_escape_codes_and_names_problems_in_capitals():
    st = _with(devices__ft300={**_ok("Robotiq FT300", "/dev/pts/6"), "state": "lost"})
    st["paths"]["wrench"]["safe"] = True
    line = plain_line(teleop_view(st))
    assert not ANSI.search(line) and "\n" not in line
    assert "ft300=LOST" in line and "wrench 100.0Hz p50 0.35ms p99 1.27ms SAFE" in line and line.endswith("2 PROBLEMS")
    assert "hand 99.8Hz p50 0.21ms p99 0.74ms" in line and "pinch 0.42" in line and "clutch engaged" in line


def _wait(pred, timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.01)
    return False


class _Source:
    def __init__(self):
        self.status = copy.deepcopy(SAMPLE)
        self.threads: set[str] = set()
        self.calls = 0
        self.fail = False

    def __call__(self) -> dict:
        self.threads.add(threading.current_thread().name)
        self.calls += 1
        if self.fail:
            raise RuntimeError("runtime busy")
        return copy.deepcopy(self.status)


def test_plain_live_view_logs_on_its_own_thread_and_reports_a_problem_once_when_it_appears_and_clears():
    src, out = _Source(), io.StringIO()
    view = LiveView(src, print_hz=50.0, mode="auto", out=out)  # a StringIO is not a terminal: plain
    assert view.mode == "plain"
    view.start()
    try:
        assert _wait(lambda: src.calls >= 2)
        src.status["devices"]["ft300"].update(state="lost", message="FT300 port vanished")
        assert _wait(lambda: "PROBLEM: ft300 on /dev/pts/6 LOST: FT300 port vanished" in out.getvalue())
        n = src.calls
        assert _wait(lambda: src.calls >= n + 3)
        src.status["devices"]["ft300"].update(state="ok", message="")
        assert _wait(lambda: "cleared: ft300 on /dev/pts/6 LOST" in out.getvalue())
    finally:
        view.stop()
    text = out.getvalue()
    assert text.count("PROBLEM: ft300") == 1 and not ANSI.search(text)
    assert src.threads == {"live-view"}  # never the caller's thread
    st = view.stats()
    assert st["frames"] >= 5 and st["cpu_s"] > 0 and st["frame_cpu_ms_p50"] is not None


def test_a_flapping_device_is_one_problem_and_its_clear_line_says_how_often_it_came_back():
    # Regression: a device that flapped (or a message whose figures changed: "for 62 ms", "for 71 ms")
    # printed a PROBLEM/cleared pair per frame and flooded the plain log.
    src, out = _Source(), io.StringIO()
    view = LiveView(src, print_hz=50.0, mode="plain", out=out)
    view.start()
    try:
        ft = src.status["devices"]["ft300"]
        for k in range(4):  # lost, back, lost again... each state held for a few frames
            n = src.calls
            ft.update(state="stale", message=f"no valid frame for {60 + k} ms")
            assert _wait(lambda n=n: src.calls >= n + 3)
            n = src.calls
            ft.update(state="ok", message="")
            assert _wait(lambda n=n: src.calls >= n + 3)
        assert _wait(lambda: "cleared: ft300" in out.getvalue(), 10.0)
    finally:
        view.stop()
    text = out.getvalue()
    assert text.count("PROBLEM: ft300") == 1, text
    assert text.count("cleared: ft300") == 1
    assert "(it came back 3 times)" in text


def test_the_tui_updates_in_place_on_a_terminal_and_keeps_going_when_status_fails():
    src = _Source()
    buf = io.StringIO()
    console = Console(file=buf, force_terminal=True, width=120, color_system="standard")
    view = LiveView(src, print_hz=50.0, mode="tui", console=console)
    view.start()
    try:
        assert _wait(lambda: src.calls >= 3)
        src.fail = True
        assert _wait(lambda: view.status_errors >= 2)
        src.fail = False
        n = src.calls
        assert _wait(lambda: src.calls >= n + 2)
    finally:
        view.stop()
    raw = buf.getvalue()
    assert "\x1b[2K" in raw and "\x1b[1A" in raw  # each frame erases and redraws the previous one in place
    assert "status unavailable: RuntimeError: runtime busy" in ANSI.sub("", raw)
    assert "99.8" in ANSI.sub("", raw) and view.render_errors == 0


def test_the_live_view_refuses_a_display_rate_out_of_range():
    with pytest.raises(ValueError, match="print_hz"):
        LiveView(dict, print_hz=0.0)
    with pytest.raises(ValueError, match="mode"):
        LiveView(dict, mode="fancy")


def test_the_runtimes_status_renders_with_its_own_fault_line_not_repeated():
    """The shape runtime/runtime.py's Runtime.status() gives (extra keys, task None on the real rig)."""
    st = copy.deepcopy(SAMPLE)
    st.update(t_monotonic_s=123.4, task=None, twin=None, tracker={"source": "vive", "valid": True})
    st["rig"] = {"name": "ur5e-rh56-ft300", "config": "configs/ur5e-rh56-ft300.toml", "twin": None}
    st["paths"]["hand"].update(source="glove", sink="rh56", episodes=0, events=[])
    st["wrench"].update(filtered=[0.2, -0.1, 3.0, 0.0, 0.0, 0.0], tare="saved", ft_rate_hz=100.0)
    st["arm"].update(path_reason=None, engage_pending=False, driver_state="following", force_stop=False)
    st["devices"]["ft300"].update(state="lost", message="FT300 on /dev/pts/6: gone; replug it")
    st["faults"] = ["ft300: FT300 on /dev/pts/6: gone; replug it"]
    out = _text(st)
    assert "1 PROBLEM" in out and out.count("gone; replug it") == 2  # the banner once, the device row once
    assert "configs/ur5e-rh56-ft300.toml" in out and "task" not in out.split("── arm")[1]


RECORD = {
    "state": "recording",
    "episode": 3,
    "saved": 2,
    "discarded": 1,
    "elapsed_s": 4.25,
    "target_s": 20.0,
    "streams": ["glove", "hand_cmd", "ft", "cam_wrist"],
    "last_flags": ["short", "force_spike"],
    "out": "data/pageflip",
}


def test_the_recorder_section_shows_episode_time_streams_and_the_last_flags_in_both_views():
    st = _with(record=dict(RECORD))
    out = _text(st)
    lines = out.splitlines()
    head = next(i for i, ln in enumerate(lines) if ln.startswith("── record"))
    assert "-> data/pageflip" in lines[head]
    assert "RECORDING" in lines[head + 1] and "episode 3   saved 2   discarded 1   4.2 s / 20.0 s" in lines[head + 1]
    assert lines[head + 2].split() == ["streams", "glove", "hand_cmd", "ft", "cam_wrist"]
    assert lines[head + 3].split() == ["last", "episode", "flags", "short", "force_spike"]
    line = plain_line(teleop_view(st))
    assert "record RECORDING ep 3 saved 2 discarded 1 4.2s/20.0s [glove,hand_cmd,ft,cam_wrist]" in line
    assert "last flags short,force_spike" in line


def test_an_idle_recorder_after_a_clean_episode_says_no_flags_and_a_run_without_one_shows_no_section():
    st = _with(record={**RECORD, "state": "idle", "elapsed_s": None, "target_s": None, "last_flags": []})
    out = _text(st)
    assert "IDLE" in out and "last episode flags  none" in out and " s / " not in out
    assert "record IDLE ep 3 saved 2 discarded 1 [" in plain_line(teleop_view(st))
    assert "record" not in _text(SAMPLE) and "record" not in plain_line(teleop_view(SAMPLE))


def test_a_recorder_dict_with_bad_values_renders_without_inventing_numbers():
    st = _with(record={"state": "saving", "episode": "x", "elapsed_s": float("nan"), "streams": "glove"})
    view = teleop_view(st)
    assert view["record"]["episode"] is None and view["record"]["elapsed_s"] is None
    assert view["record"]["streams"] == []  # a string is not a list of streams
    out = _text(st)
    assert "SAVING" in out and "episode -" in out and "nan" not in out.lower()


def test_the_key_reader_takes_single_keys_without_echo_and_restores_the_terminal_mode():
    import os
    import pty
    import termios

    from glovity.view.keys import KeyReader

    master, slave = pty.openpty()
    stdin = os.fdopen(slave, "rb", buffering=0)
    before = termios.tcgetattr(slave)
    got: list[str] = []
    reader = KeyReader(stdin, got.append, poll_s=0.02)
    try:
        assert reader.start()
        lflag = termios.tcgetattr(slave)[3]
        assert not lflag & termios.ICANON and not lflag & termios.ECHO  # a key acts at once, unechoed
        os.write(master, b"eq")  # no Enter
        assert _wait(lambda: got == ["e", "q"])
    finally:
        reader.stop()
        after = termios.tcgetattr(slave)
        stdin.close()
        os.close(master)
    assert after == before


def test_the_key_reader_refuses_a_stream_that_is_not_a_terminal():
    from glovity.view.keys import KeyReader

    assert KeyReader(io.BytesIO(b"e"), lambda k: None).start() is False
