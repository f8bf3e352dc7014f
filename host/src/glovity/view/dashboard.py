"""The live dashboard (rich) and the plain log line, both from the teleop status dict only.

`render(view)` builds one rich renderable from a `status.teleop_view` dict; `plain_line(view)` is the
same status as one line of plain text for `--no-tui` and logs. A device that is stale, lost or
faulted, a path in its safe state, and every fault the runtime reports are listed in a red banner at
the top, and the device's row is drawn in reverse video: it cannot be missed.

The dashboard is styled text in fixed columns, not rich Tables and Panels: a frame of tables and
panels cost about 31 ms of CPU on this 2-core machine (measured), styled text about 2 ms, and the
view shares the process (and its GIL) with the control paths.
"""

from __future__ import annotations

from rich.console import Group
from rich.text import Text

from glovity.view.status import ERMS, FINGERS, HAND_DOFS, PATH_NAMES, PATH_ROUTES, WRENCH_AXES, problems

STATE_STYLE = {
    "ok": "bold green",
    "connecting": "cyan",
    "closed": "dim",
    "stale": "bold black on yellow",
    "lost": "bold white on red",
    "fault": "bold white on red",
}
BAD = ("stale", "lost", "fault")
ALARM = "bold white on red"
NONE = "-"
WIDTH = 100  # the layout's width; wider terminals leave space on the right, narrower ones crop


def _f(x, fmt: str = "{:.1f}") -> str:
    if x is None:
        return NONE
    s = fmt.format(x)
    return s[1:] if s[0] == "-" and not s.strip("-0.") else s  # no "-0.00": a sign on a zero is noise


def _cells(values, n: int, fmt: str, width: int) -> str:
    vals = values if values is not None else [None] * n
    return "".join(_f(v, fmt).rjust(width) for v in vals)


def _bar(t: Text, x, width: int = 10) -> None:
    if x is None:
        t.append(NONE.rjust(width + 5), style="dim")
        return
    v = min(1.0, max(0.0, x))
    n = int(round(v * width))
    t.append("█" * n, style="magenta")
    t.append("░" * (width - n), style="dim")
    t.append(f" {x:4.2f}")


def _section(t: Text, title: str, extra: str = "", at: int = 0, style: str = "bold blue") -> None:
    """A section's title line; `extra` (column headings) starts at column `at` when given."""
    head = f"── {title} "
    t.append(head, style=style)
    if extra:
        t.append(" " * max(0, at - len(head)) + extra, style="dim")
    t.append("\n")


def _header(view: dict, probs: list[str]) -> Text:
    t = Text(no_wrap=False)
    t.append("glovity teleop", style="bold")
    if view.get("t_s") is not None:
        t.append(f"   t {view['t_s']:7.1f} s")
    rig = view.get("rig") or {}
    if rig.get("name"):
        t.append(f"   {rig['name']}", style="bold cyan")
    if rig.get("config"):
        t.append(f"   {_tail(rig['config'], 40)}", style="cyan")
    tw = view.get("twin") or {}
    if tw.get("real_time_factor") is not None:
        t.append(f"   twin x{tw['real_time_factor']:.2f}", style="dim")
    empty = not view.get("devices") and not view.get("paths")
    if probs:
        t.append(f"   {len(probs)} PROBLEM{'S' if len(probs) > 1 else ''}   ", style=ALARM)
        for p in probs:
            t.append("\n!! ", style=ALARM)
            t.append(p, style="bold red")
    elif empty:
        t.append("   waiting for the first status", style="yellow")
    else:
        t.append("   all OK", style="bold green")
    ui = view.get("ui") or {}
    if ui.get("keys"):
        t.append("\nkeys ", style="dim")
        for key, what in ui["keys"]:
            t.append(f" {key} ", style="reverse bold")
            t.append(f" {what}  ")
        t.append(" Ctrl-C ", style="reverse bold")
        t.append(" stop (safe)")
    if ui.get("notice"):
        t.append(f"\n>> {ui['notice']}", style="bold cyan")
    return t


def _tail(text: str, n: int) -> str:
    """The end of a long path (what tells two ports apart), marked as cut."""
    return text if len(text) <= n else "…" + text[-(n - 1) :]


def _devices(t: Text, view: dict) -> None:
    devs = view.get("devices") or {}
    _section(t, "devices", "" if devs else "none reports its health yet")
    for name, d in devs.items():
        state = d["state"]
        style = STATE_STYLE.get(state, "yellow")
        bad = state in BAD
        t.append(f" {name:<9}", style=ALARM if bad else "bold")
        t.append(f" {state.upper():<10}", style=style)
        t.append(f" {_tail(d['port'] or NONE, 24):<24}")
        t.append(f" lost {d['losses']} back {d['recoveries']} faults {d['faults']} stale {d['stale_events']}  ")
        if d["message"]:
            t.append(d["message"], style="bold red" if bad else None)
        elif d["last_problem"]:
            t.append(f"last: {d['last_problem']}", style="dim")
        t.append("\n")


def _paths(t: Text, view: dict) -> None:
    paths = view.get("paths") or {}
    if not paths:
        _section(t, "paths", "none running")
        return
    _section(t, "paths", f"{'Hz':>8}{'in Hz':>8}{'p50 ms':>9}{'p99 ms':>9}{'max ms':>9}{'safe#':>6}   state", at=35)
    for name in [n for n in PATH_NAMES if n in paths] + [n for n in paths if n not in PATH_NAMES]:
        p = paths[name]
        src, dst = PATH_ROUTES.get(name, ("", ""))
        route = f"{src} -> {dst}" if src else ""
        t.append(f" {name:<8}", style="bold")
        t.append(f"{route:<26}")
        t.append(_f(p["rate_hz"]).rjust(8) + _f(p["input_hz"]).rjust(8))
        t.append(_f(p["latency_p50_ms"], "{:.2f}").rjust(9) + _f(p["latency_p99_ms"], "{:.2f}").rjust(9))
        t.append(_f(p["latency_max_ms"], "{:.1f}").rjust(9) + _f(p["episodes"], "{:d}").rjust(6) + "   ")
        if p["safe"]:
            t.append("SAFE" + (f": {p['reason']}" if p["reason"] else ""), style=ALARM)
        else:
            t.append("live", style="green")
        t.append("\n")


def _wrench(t: Text, view: dict) -> None:
    w = view.get("wrench") or {}
    sv = view.get("servos") or {}
    if not w and not sv:
        _section(t, "wrench", "FT300 and forearm: not in this rig")
        return
    tare = f"   tare {w['tare']}" if w.get("tare") else ""
    _section(t, "wrench N, N m", "".join(a.rjust(9) for a in WRENCH_AXES) + tare, at=14)
    for label in ("raw", "compensated"):
        t.append(f" {label:<13}" + _cells(w.get(label), 6, "{:.2f}", 9))
        if label == "compensated" and w.get("saturated"):
            t.append("   SATURATED", style=ALARM)
        t.append("\n")
    if sv:
        cmd, pres = sv.get("command_deg"), sv.get("present_deg")
        n = len(cmd or pres or [None] * 4)
        torque = {True: "   torque on", False: "   torque OFF", None: ""}[sv.get("torque_on")]
        t.append(" servos cmd   " + _cells(cmd, n, "{:.1f}", 9) + "   deg" + torque + "\n")
        if pres is not None:
            t.append(" servos now   " + _cells(pres, n, "{:.1f}", 9) + "   deg\n")


def _glove(t: Text, view: dict) -> None:
    g = view.get("glove") or {}
    duty = view.get("erm_duty")
    if not g and duty is None:
        _section(t, "glove", "not in this rig")
        return
    _section(t, "glove deg", "".join(f.rjust(8) for f in FINGERS) + "  thumb bend/rot", at=10)
    bend = g.get("bend_deg") or {}
    t.append(" bend     " + "".join(_f(bend.get(f)).rjust(8) for f in FINGERS))
    t.append(f"  {_f(g.get('thumb_bend_deg'))}/{_f(g.get('thumb_rot_deg'))}".ljust(18))
    t.append(" pinch ")
    _bar(t, g.get("pinch"), 16)
    t.append("\n")
    applied = g.get("erm_applied")
    t.append(" ERM duty ", style="bold")
    t.append("".join(e.rjust(17) for e in ERMS) + "\n")
    for label, vals in (("commanded", duty), ("applied", applied)):
        t.append(f" {label:<9}")
        for i in range(len(ERMS)):
            t.append("  ")
            _bar(t, None if vals is None else vals[i])
        t.append("\n")


def _hand(t: Text, view: dict) -> None:
    h = view.get("hand") or {}
    if not h:
        _section(t, "hand", "RH56: not in this rig")
        return
    _section(t, "hand RH56", "".join(d.rjust(8) for d in HAND_DOFS) + "   (0..1000, 1000 = open)", at=10)
    for label, key in (("command", "command"), ("angle", "angles"), ("force g", "forces_g")):
        t.append(f" {label:<9}" + _cells(h.get(key), 6, "{:.0f}", 8))
        if key == "command" and h.get("holding"):
            t.append("   HOLDING", style="bold yellow")
        if key == "command" and h.get("fault"):
            t.append(f"   {h['fault']}", style=ALARM)
        t.append("\n")


def _arm_task(t: Text, view: dict) -> None:
    a = view.get("arm") or {}
    if a:
        _section(t, "arm")
        clutch = a.get("clutch") or NONE
        t.append(" clutch ")
        t.append(f"{clutch.upper():<12}", style="bold green" if clutch == "engaged" else "bold yellow")
        state = a.get("state") or NONE
        t.append(" state ")
        t.append(state, style="bold green" if state == "engaged" else "bold yellow")
        if a.get("driver_state"):
            t.append(f"   driver {a['driver_state']}")
        if a.get("engage_pending"):
            t.append("   re-engage pending: on the next fresh pose", style="cyan")
        if a.get("force_stop"):
            t.append("   FORCE STOP", style=ALARM)
        t.append("\n")
        if a.get("path_reason") and state != "engaged":
            t.append(f" why      {a['path_reason']}", style="yellow")
            if (view.get("ui") or {}).get("engage_key"):
                t.append(f"   (press {view['ui']['engage_key']})", style="bold cyan")
            t.append("\n")
        t.append(" q rad    " + _cells(a.get("q_rad"), 6, "{:.3f}", 8) + "\n")
        t.append(" TCP      " + _cells(a.get("tcp_pose"), 6, "{:.3f}", 8) + "   m, rotation vector rad\n")
        tr = view.get("tracker") or {}
        if tr:
            t.append(f" tracker  {tr.get('source') or NONE}  ")
            t.append("valid" if tr.get("valid") else "INVALID", style="green" if tr.get("valid") else "bold red")
            t.append("  at " + _cells(tr.get("position_m"), 3, "{:.3f}", 8) + " m")
            clutch_in = {True: "pressed", False: "released", None: NONE}[tr.get("clutch")]
            t.append(f"   clutch {clutch_in}   latency {_f(tr.get('latency_ms'), '{:.1f}')} ms\n")
    else:
        _section(t, "arm", "arm and tracker: not in this rig")
    task = view.get("task") or {}
    if task:
        _section(t, "task")
        t.append(f" {task.get('name') or NONE}   phase {task.get('phase') or NONE}   ")
        ok = task.get("success")
        if ok is True:
            t.append("SUCCESS", style="bold green")
        elif ok is False:
            t.append("not yet", style="yellow")
        if task.get("outcome"):
            t.append(f"   {task['outcome']}")
        if task.get("operator_phase"):
            t.append(f"   operator {task['operator_phase']}")
        if task.get("runs"):
            t.append(f"   runs {task['runs']}, last {task.get('last_run') or NONE}")
        t.append("\n")


def _record(t: Text, view: dict) -> None:
    r = view.get("record") or {}
    if not r:
        return  # no recorder in this run
    state = r["state"]
    _section(t, "record", f"-> {r['out']}" if r.get("out") else "", at=12)
    t.append(" ")
    t.append(
        f" {state.upper()} ",
        style={"recording": "bold white on red", "saving": "bold black on yellow"}.get(state, "bold"),
    )
    t.append(f"  episode {_f(r['episode'], '{:d}')}   saved {r['saved']}   discarded {r['discarded']}   ")
    el, tg = r.get("elapsed_s"), r.get("target_s")
    if el is not None:
        t.append(f"{el:.1f} s" + (f" / {tg:.1f} s" if tg is not None else ""))
        if tg:
            t.append("  ")
            _bar(t, min(1.0, el / tg), 12)
    t.append("\n")
    t.append(" streams  " + (" ".join(r["streams"]) if r["streams"] else NONE) + "\n")
    if r["last_flags"]:
        t.append(" last episode flags  ")
        t.append(" ".join(r["last_flags"]), style="bold yellow")
        t.append("\n")
    elif r["saved"] or r["discarded"]:
        t.append(" last episode flags  none\n", style="dim")


def render(view: dict):
    """The whole dashboard for one `teleop_view` dict."""
    probs = problems(view)
    body = Text(no_wrap=True, overflow="crop")
    _devices(body, view)
    _paths(body, view)
    _wrench(body, view)
    _glove(body, view)
    _hand(body, view)
    _arm_task(body, view)
    _record(body, view)
    body.rstrip()
    return Group(_header(view, probs), body)


def plain_line(view: dict) -> str:
    """The status as one plain line (no escape codes): time, each path's rate and p50/p99, each device's state,
    the wrench raw and compensated, servo commands, finger bends, pinch, fingertip forces, ERM duty
    commanded and applied, the arm and clutch, the task, the recorder, the problem count. Problems are in
    capitals so `grep -E 'LOST|STALE|FAULT|SAFE'` finds them."""
    parts = []
    t = view.get("t_s")
    parts.append(f"t={t:.1f}s" if t is not None else "t=-")
    paths = view.get("paths") or {}
    for name in [n for n in PATH_NAMES if n in paths] + [n for n in paths if n not in PATH_NAMES]:
        p = paths[name]
        s = f"{name} {_f(p['rate_hz'])}Hz"
        if p["latency_p50_ms"] is not None:
            s += f" p50 {p['latency_p50_ms']:.2f}ms"
        if p["latency_p99_ms"] is not None:
            s += f" p99 {p['latency_p99_ms']:.2f}ms"
        if p["safe"]:
            s += " SAFE"
        parts.append(s)
    devs = view.get("devices") or {}
    if devs:
        parts.append(
            "devices " + " ".join(f"{n}={'ok' if d['state'] == 'ok' else d['state'].upper()}" for n, d in devs.items())
        )

    def vec(v, fmt: str) -> str:
        return ",".join(_f(x, fmt) for x in v)

    w = view.get("wrench") or {}
    ws = [f"{k} {vec(w[key], '{:.2f}')}" for k, key in (("raw", "raw"), ("comp", "compensated")) if w.get(key)]
    if ws:
        parts.append("wrench " + " ".join(ws) + (" SATURATED" if w.get("saturated") else ""))
    sv = view.get("servos") or {}
    if sv.get("command_deg") is not None:
        parts.append("servos " + vec(sv["command_deg"], "{:.1f}") + "deg")
    g = view.get("glove") or {}
    bend = g.get("bend_deg")
    if bend:
        parts.append(
            "bend " + vec(bend.values(), "{:.0f}") + f" thumb {_f(g.get('thumb_bend_deg'), '{:.0f}')}/"
            f"{_f(g.get('thumb_rot_deg'), '{:.0f}')}deg"
        )
    if g.get("pinch") is not None:
        parts.append(f"pinch {g['pinch']:.2f}")
    h = view.get("hand") or {}
    if h.get("forces_g") is not None:
        parts.append("force g " + vec(h["forces_g"], "{:.0f}") + (" HOLDING" if h.get("holding") else ""))
    if view.get("erm_duty") is not None or g.get("erm_applied") is not None:
        erm = "erm " + vec(view.get("erm_duty") or [], "{:.2f}")
        if g.get("erm_applied") is not None:
            erm += " applied " + vec(g["erm_applied"], "{:.2f}")
        parts.append(erm)
    a = view.get("arm") or {}
    if a.get("clutch") or a.get("state"):
        parts.append(
            f"arm {a.get('state') or '-'} clutch {a.get('clutch') or '-'}"
            + (" FORCE-STOP" if a.get("force_stop") else "")
        )
    task = view.get("task") or {}
    if task.get("name"):
        s = f"task {task['name']}:{task.get('phase') or '-'}" + (" SUCCESS" if task.get("success") else "")
        if task.get("operator_phase"):
            s += f" operator {task['operator_phase']}"
        if task.get("last_run"):
            s += f" last run {task['last_run']}"
        parts.append(s)
    r = view.get("record") or {}
    if r:
        s = f"record {r['state'].upper()} ep {_f(r['episode'], '{:d}')} saved {r['saved']} discarded {r['discarded']}"
        if r.get("elapsed_s") is not None:
            s += f" {r['elapsed_s']:.1f}s" + (f"/{r['target_s']:.1f}s" if r.get("target_s") is not None else "")
        if r["streams"]:
            s += " [" + ",".join(r["streams"]) + "]"
        if r["last_flags"]:
            s += " last flags " + ",".join(r["last_flags"])
        parts.append(s)
    probs = problems(view)
    parts.append(f"{len(probs)} PROBLEM{'S' if len(probs) != 1 else ''}" if probs else "ok")
    return " | ".join(parts)
