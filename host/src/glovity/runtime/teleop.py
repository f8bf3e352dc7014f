"""`glovity teleop` as a function: load the rig config, run the runtime, show its status, stop it safe,
read every device back, summarise, decide the exit code. The CLI (cli/teleop.py) only parses and calls.

The live view is a seam (`StatusView`): `run_teleop(opts, view)` calls `view.start(runtime)` once the rig
is up, `view.update(status)` every `status_period_s` with `Runtime.status()`, and `view.stop()` before
the summary is printed. Shipped here: `LogView` (one plain line per second: when stdout is not a
terminal, or with --no-tui) and `JsonView` (--json: one status object per line). `render(status)` is
the plain-text block of one status, for views that draw a screen. The dashboard (a rich TUI, the Rerun
view) implements `StatusView` and is passed in by the CLI.

Exit codes (the CLI's convention): 1 when a device ended lost or faulted and not recovered, a safe
action failed, a device could not be confirmed safe, a twin died or a path stopped on a fault (each
named in the summary); else 130 after Ctrl-C or SIGTERM; else 0.
"""

from __future__ import annotations

import json
import logging
import sys
import threading
from dataclasses import dataclass, field
from typing import Protocol

from glovity.runtime.clock import now

log = logging.getLogger(__name__)

MAX_DURATION_S = 30 * 24 * 3600.0


@dataclass
class TeleopOptions:
    config: str | None = None  # a rig config (TOML); None: the packaged configs/sim.toml
    duration_s: float | None = None  # None: until Ctrl-C / SIGTERM
    json: bool = False
    status_period_s: float = 0.25  # how often Runtime.status() goes to the view (the CLI's --print-hz)


@dataclass
class TeleopResult:
    exit_code: int
    summary: list[str]
    problems: list[str] = field(default_factory=list)
    interrupted: bool = False
    status: dict | None = None  # the last Runtime.status()
    report: dict | None = None  # StopReport.as_dict()
    peaks: dict = field(default_factory=dict)
    runtime: object = None  # the Runtime that ran (stopped): for commands that print more of it

    def as_dict(self) -> dict:
        return {
            "exit_code": self.exit_code,
            "interrupted": self.interrupted,
            "problems": self.problems,
            "summary": self.summary,
            "report": self.report,
            "peaks": self.peaks,
            "status": self.status,
        }


class StatusView(Protocol):
    def start(self, runtime) -> None: ...

    def update(self, status: dict) -> None: ...

    def stop(self) -> None: ...


def _f(v, fmt="{:.1f}") -> str:
    return "-" if v is None else fmt.format(v)


def _path_line(name: str, p: dict) -> str:
    safe = f" SAFE: {p['reason']}" if p.get("safe") else ""
    return (
        f"{name} {_f(p.get('rate_hz'))} Hz {_f(p.get('latency_p50_ms'), '{:.2f}')}/"
        f"{_f(p.get('latency_p99_ms'), '{:.2f}')} ms{safe}"
    )


def render(status: dict) -> str:
    """One status as a plain-text block (what a screen view draws; the dashboard has its own)."""
    st = status
    lines = [f"{st['rig']['name'] or 'rig'}   t = {st['t_s']:6.1f} s   (Ctrl-C or SIGTERM stops, safe)"]
    for name, p in st["paths"].items():
        lines.append("  " + _path_line(f"{name:8}", p))
    g = st.get("glove")
    if g and g.get("bend_deg"):
        fd = g["bend_deg"]
        lines.append(
            "  glove    " + " ".join(f"{k} {v:5.1f}" for k, v in fd.items()) + f"  thumb {_f(g['thumb_bend_deg'])}/"
            f"{_f(g['thumb_rot_deg'])} deg  pinch {_f(g['pinch'], '{:.2f}')}"
        )
    h = st.get("hand")
    if h:
        lines.append(f"  hand     command {h['command']}  angles {h['angles']}  forces g {h['forces_g']}")
    if st.get("erm_duty") is not None or (g and g.get("erm_applied")):
        lines.append(f"  ERMs     sent {st.get('erm_duty')}  applied {(g or {}).get('erm_applied')}")
    w = st.get("wrench")
    if w:
        lines.append(f"  wrench   raw {w.get('raw')}  compensated {w.get('compensated')}")
    fa = st.get("servos")
    if fa:
        lines.append(f"  servos   command {fa['command_deg']}  present {fa['present_deg']} deg")
    a = st.get("arm")
    if a:
        lines.append(f"  arm      {a['state']} ({a['path_reason'] or 'ok'})  clutch {a['clutch']}  tcp {a['tcp_pose']}")
    t = st.get("task")
    if t:
        lines.append(f"  task     {_task_line(t)}")
    lines.append("  faults   " + ("; ".join(st["faults"]) if st["faults"] else "none"))
    return "\n".join(lines)


def _task_line(t: dict) -> str:
    op = t.get("operator") or {}
    parts = [f"{t.get('name', '?')}: {t.get('outcome') or ('success' if t.get('success') else t.get('phase', '?'))}"]
    if op:
        done = "done" if t.get("results") else "waiting"
        parts.append(f"operator {op.get('phase') or (done if not op.get('running') else '?')}")
    return ", ".join(parts)


class LogView:
    """A plain log: one line per `every_s` (stdout not a terminal, or --no-tui)."""

    def __init__(self, stream=None, every_s: float = 1.0) -> None:
        self.stream = stream or sys.stdout
        self.every_s = every_s
        self._next = 0.0

    def start(self, runtime) -> None:
        c = runtime.config
        self._line(f"teleop: {c.summary()}; ports {runtime.ports}")
        for w in runtime.warnings:
            self._line(f"warning: {w}")

    def update(self, status: dict) -> None:
        t = now()
        if t < self._next:
            return
        self._next = t + self.every_s
        parts = [_path_line(n, p) for n, p in status["paths"].items()]
        if status.get("task"):
            parts.append("task " + _task_line(status["task"]))
        parts.append("faults: " + ("; ".join(status["faults"]) if status["faults"] else "none"))
        self._line(f"t={status['t_s']:.1f}s " + " | ".join(parts))

    def stop(self) -> None:
        pass

    def _line(self, text: str) -> None:
        self.stream.write(text + "\n")
        self.stream.flush()


class JsonView:
    """--json: one `Runtime.status()` object per line."""

    def __init__(self, stream=None) -> None:
        self.stream = stream or sys.stdout

    def start(self, runtime) -> None:
        pass

    def update(self, status: dict) -> None:
        self.stream.write(json.dumps(status) + "\n")
        self.stream.flush()

    def stop(self) -> None:
        pass


class _Peaks:
    """What the run reached (for the summary): ERM duty, fingertip force, servo deflection, pinch."""

    def __init__(self) -> None:
        self.d: dict = {}

    def _max(self, key: str, values) -> None:
        if values is None:
            return
        cur = self.d.get(key)
        vals = [0.0 if v is None else float(v) for v in values]
        self.d[key] = vals if cur is None else [max(a, b) for a, b in zip(cur, vals)]

    def add(self, st: dict) -> None:
        g = st.get("glove") or {}
        self._max("erm_applied", g.get("erm_applied"))
        self._max("erm_commanded", st.get("erm_duty"))
        h = st.get("hand") or {}
        self._max("hand_force_g", h.get("forces_g"))
        fa = st.get("servos") or {}
        cmd = fa.get("command_deg")
        if cmd is not None:
            self._max("servo_offset_deg", [abs(c - 180.0) for c in cmd])
        if g.get("pinch") is not None:
            self._max("pinch", [g["pinch"]])


def run_teleop(
    opts: TeleopOptions, view: StatusView | None = None, out=None, config=None, stop_when=None
) -> TeleopResult:
    """Run until the duration ends, Ctrl-C/SIGTERM, a twin dies or `stop_when(runtime)` is true. Errors
    while starting (a bad config: ConfigError; a device that is missing or busy: DeviceError) propagate as
    one line, after everything that was opened was made safe again. `config`: a RigConfig built by the
    caller (`glovity hand run`, `glovity wrench run`) instead of `opts.config`."""
    from glovity.errors import ConfigError
    from glovity.runtime.rig_config import default_config_path, load_rig_config
    from glovity.runtime.runtime import Runtime

    if opts.duration_s is not None and not (0.0 < opts.duration_s <= MAX_DURATION_S):
        raise ConfigError(
            f"--duration-s: {opts.duration_s!r} is out of range (allowed: > 0 and <= {MAX_DURATION_S:g} s)"
        )
    out = out or sys.stdout
    cfg = config if config is not None else load_rig_config(opts.config or default_config_path())
    period = opts.status_period_s
    view = view or (JsonView(out) if opts.json else LogView(out))
    rt = Runtime(cfg)
    peaks = _Peaks()
    problems: list[str] = []
    interrupted = False
    st = None
    rt.start()  # on failure it has already stopped what it opened
    wake = threading.Event()
    try:
        view.start(rt)
        t_end = None if opts.duration_s is None else now() + opts.duration_s
        while t_end is None or now() < t_end:
            wake.wait(period if t_end is None else max(0.0, min(period, t_end - now())))
            st = rt.status()
            peaks.add(st)
            view.update(st)
            died = rt.problems_now()
            if died:
                problems += died
                break
            if stop_when is not None and stop_when(rt):
                break
    except KeyboardInterrupt:  # Ctrl-C or SIGTERM: stop below (the second signal is ignored meanwhile)
        interrupted = True
    finally:
        try:
            st = rt.status()
            peaks.add(st)
        except Exception as exc:  # noqa: BLE001 - a dead device may not answer; keep the last status
            problems.append(f"reading the final status failed: {type(exc).__name__}: {exc}")
        report = rt.stop()
        try:
            view.stop()
        except Exception:  # noqa: BLE001 - a view must not hide the summary
            log.exception("the live view failed to stop")
    problems += _unrecovered(report.devices)
    problems += report.problems
    problems += _path_problems(st)
    problems = list(dict.fromkeys(problems))
    code = 1 if problems else (130 if interrupted else 0)
    lines = summary_lines(st, report, peaks.d, rt, problems)
    return TeleopResult(code, lines, problems, interrupted, st, report.as_dict(), peaks.d, rt)


def _unrecovered(devices: dict) -> list[str]:
    out = []
    for h in devices.values():
        if h["state"] in ("lost", "fault"):
            out.append(f"{h['device']} on {h['port']}: {h['state'].upper()} at the end, not recovered: {h['message']}")
    return out


def _path_problems(st: dict | None) -> list[str]:
    if not st:
        return []
    out = []
    for name, p in st["paths"].items():
        if p.get("fault"):
            out.append(f"{name} path stopped by a fault: {p['fault']}")
        if p.get("action_failures"):
            out.append(f"{name} path: {p['action_failures']} safe action(s) failed: {p.get('last_action_error')}")
        if p.get("errors"):
            out.append(f"{name} path: {p['errors']} cycle(s) raised (see the log)")
    return out


def summary_lines(st: dict | None, rep, peaks: dict, rt, problems: list[str]) -> list[str]:
    """The final summary: per path rate and latency, drops, faults, what was read back, the task."""
    lines = ["summary"]
    if st is None:
        return lines + ["  no status was taken"]
    lines.append(f"  rig      {rt.config.summary()} ({st['t_s']:.1f} s)")
    pr = st.get("priority")
    if pr and pr.get("asked") != pr.get("got"):
        lines.append(
            f"  priority asked {pr['asked']}, got {pr['got']}: {pr.get('note') or 'refused'} (latency tails grow on "
            "a loaded machine; `glovity doctor --config ...` prints the fix)"
        )
    elif pr:
        lines.append(f"  priority {pr['got']}")
    lines.append("  path     rate       latency p50 / p99 / max (arrival -> command bytes)  inputs  commands  safe")
    for name, p in st["paths"].items():
        worst = p.get("fault_to_safe_ms_max")
        safe = f"{p['episodes']} episode(s)" + (f", worst fault->safe {worst:.0f} ms" if worst is not None else "")
        lines.append(
            f"  {name:8} {_f(p['rate_hz']):>6} Hz  {_f(p['latency_p50_ms'], '{:.3f}'):>7} / "
            f"{_f(p['latency_p99_ms'], '{:.3f}'):>7} / {_f(p['latency_max_ms'], '{:.3f}'):>7} ms"
            f"{'':26}{p['inputs']:7d}  {p['outputs']:8d}  {safe}"
        )
    drops = []
    g = st.get("glove")
    if g:
        drops.append(f"glove {g['drops']} dropped frames ({g['crc_errors']} CRC), {g['gaps']} gaps")
    w = st.get("wrench") or {}
    if "ft_crc_errors" in w:
        drops.append(f"FT300 {w['ft_crc_errors']} CRC errors")
    pw = st["paths"].get("wrench")
    if pw:
        drops.append(f"wrench {pw.get('missed_frames', 0)} FT frames missed")
    if drops:
        lines.append("  drops    " + "; ".join(drops))
    for name, h in st.get("devices", {}).items():
        extra = f" (last problem: {h['last_problem']})" if h.get("last_problem") else ""
        lines.append(
            f"  {name:8} {h['state']}: lost {h['losses']}x, recovered {h['recoveries']}x, faults {h['faults']}, "
            f"stale {h['stale_events']}x{extra}"
        )
    if peaks:
        pk = []
        for key, label, fmt in (
            ("pinch", "pinch", "{:.2f}"),
            ("hand_force_g", "fingertip force g", "{:.0f}"),
            ("erm_applied", "ERM duty applied", "{:.2f}"),
            ("servo_offset_deg", "servo offset from 180 deg", "{:.1f}"),
        ):
            if key in peaks:
                pk.append(f"{label} " + " ".join(fmt.format(v) for v in peaks[key]))
        lines.append("  peaks    " + "; ".join(pk))
    lines.append("  read back after stopping:")
    lines += ["    " + ln for ln in _readback_lines(rep, rt)]
    t = st.get("task")
    if t is not None:
        lines.append("  task     " + _task_outcome(t, rep))
    lines.append("  result   " + ("ok" if not problems else "FAILED: " + "; ".join(problems)))
    return lines


def _readback_lines(rep, rt) -> list[str]:
    out = []
    if rep.erm_checked:
        if rep.erm_applied is None:
            out.append("glove ERMs   no STATE frame after the ERMs were turned off: NOT confirmed off")
        else:
            duty = " ".join(f"{d:.2f}" for d in rep.erm_applied)
            out.append(f"glove ERMs   applied duty {duty} (glove STATE){': NOT off' if any(rep.erm_applied) else ''}")
    if rep.hand_health is not None:
        out.append(
            f"hand         holds its last command {list(rep.hand_command) if rep.hand_command else '-'}; "
            f"health {rep.hand_health['state']} when its path stopped"
        )
    if rep.forearm_checked:
        fa = rep.forearm
        if fa is None:
            out.append("servos       nothing read back: NOT confirmed safe")
        else:
            te = " ".join("-" if sv.torque_enable is None else str(sv.torque_enable) for sv in fa.servos)
            pos = " ".join("-" if sv.present_deg is None else f"{sv.present_deg:.1f}" for sv in fa.servos)
            neutral = " ".join(f"{sv.neutral_deg:.1f}" for sv in fa.servos)
            where = "at neutral" if fa.at_neutral else "NOT at neutral"
            out.append(f"servos       Torque Enable {te}; present {pos} deg, {where} ({neutral} deg)")
    if rep.arm_checked:
        verdict = {True: "left safe", False: "NOT left safe", None: "not read back"}[rep.arm_left_safe]
        out.append(f"arm          {verdict}: {rep.arm_detail or '-'}")
    if rep.twin_stopped is not None or rep.twin_exit is not None:
        rtf = ((rep.twin_stopped or {}).get("physics") or {}).get("real_time_factor")
        out.append(f"twin world   stopped (exit code {rep.twin_exit}); physics real-time factor {_f(rtf, '{:.3f}')}")
    if not out:
        out.append("(no device to read back)")
    return out


def _task_outcome(t: dict, rep) -> str:
    results = t.get("results") or []
    if rep.twin_stopped:
        extra = (rep.twin_stopped.get("operator") or {}).get("results") or []
        if len(extra) > len(results):
            results = extra
    if results:
        r = results[-1]
        ok = "success" if r.get("success") else f"FAILED ({r.get('failure')})"
        fb = r.get("feedback")
        return (
            f"{r.get('task', t.get('name', '?'))}: {ok} (scripted operator, feedback {'on' if fb else 'off'}; peak "
            f"force {_f(r.get('peak_force_n'))} N, torque {_f(r.get('peak_torque_nm'), '{:.2f}')} N*m)"
        )
    if t.get("name"):
        return f"{t['name']}: no operator result (phase {t.get('phase')}, success {t.get('success')})"
    return "no task status"
