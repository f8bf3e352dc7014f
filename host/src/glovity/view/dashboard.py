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
    return NONE if x is None else fmt.format(x)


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
    if rig.get("config"):
        t.append(f"   {rig['config']}", style="cyan")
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
    return t


def _devices(t: Text, view: dict) -> None:
    devs = view.get("devices") or {}
    _section(t, "devices", "" if devs else "none reports its health yet")
    for name, d in devs.items():
        state = d["state"]
        style = STATE_STYLE.get(state, "yellow")
        bad = state in BAD
        t.append(f" {name:<9}", style=ALARM if bad else "bold")
        t.append(f" {state.upper():<10}", style=style)
        t.append(f" {d['port'] or NONE:<22} lost {d['losses']} back {d['recoveries']} faults {d['faults']}  ")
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
    _section(t, "paths", f"{'Hz':>8}{'in Hz':>8}{'p50 ms':>9}{'p99 ms':>9}   state", at=35)
    for name in [n for n in PATH_NAMES if n in paths] + [n for n in paths if n not in PATH_NAMES]:
        p = paths[name]
        src, dst = PATH_ROUTES.get(name, ("", ""))
        route = f"{src} -> {dst}" if src else ""
        t.append(f" {name:<8}", style="bold")
        t.append(f"{route:<26}")
        t.append(_f(p["rate_hz"]).rjust(8) + _f(p["input_hz"]).rjust(8))
        t.append(_f(p["latency_p50_ms"], "{:.2f}").rjust(9) + _f(p["latency_p99_ms"], "{:.2f}").rjust(9) + "   ")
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
    _section(t, "wrench N, N m", "".join(a.rjust(9) for a in WRENCH_AXES), at=14)
    for label in ("raw", "compensated"):
        t.append(f" {label:<13}" + _cells(w.get(label), 6, "{:.2f}", 9))
        if label == "compensated" and w.get("saturated"):
            t.append("   SATURATED", style=ALARM)
        t.append("\n")
    if sv:
        cmd, pres = sv.get("command_deg"), sv.get("present_deg")
        n = len(cmd or pres or [None] * 4)
        t.append(" servos cmd   " + _cells(cmd, n, "{:.1f}", 9) + "   deg\n")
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
        t.append(f" {label:<9}" + _cells(h.get(key), 6, "{:.0f}", 8) + "\n")


def _arm_task(t: Text, view: dict) -> None:
    a = view.get("arm") or {}
    if a:
        _section(t, "arm")
        clutch = a.get("clutch") or NONE
        t.append(" clutch ")
        t.append(f"{clutch.upper():<12}", style="bold green" if clutch == "engaged" else "bold yellow")
        t.append(f" state {a.get('state') or NONE}")
        if a.get("force_stop"):
            t.append("   FORCE STOP", style=ALARM)
        t.append("\n")
        t.append(" q rad    " + _cells(a.get("q_rad"), 6, "{:.3f}", 8) + "\n")
        t.append(" TCP      " + _cells(a.get("tcp_pose"), 6, "{:.3f}", 8) + "   m, rotation vector rad\n")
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
        t.append("\n")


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
    body.rstrip()
    return Group(_header(view, probs), body)


def plain_line(view: dict) -> str:
    """The status as one plain line (no escape codes): time, each path's rate and p99, each device's state,
    the problem count. Problems are in capitals so `grep -E 'LOST|STALE|FAULT|SAFE'` finds them."""
    parts = []
    t = view.get("t_s")
    parts.append(f"t={t:.1f}s" if t is not None else "t=-")
    paths = view.get("paths") or {}
    for name in [n for n in PATH_NAMES if n in paths] + [n for n in paths if n not in PATH_NAMES]:
        p = paths[name]
        s = f"{name} {_f(p['rate_hz'])}Hz"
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
    w = view.get("wrench") or {}
    if w.get("compensated") is not None:
        parts.append("wrench " + ",".join(_f(x, "{:.2f}") for x in w["compensated"]))
    g = view.get("glove") or {}
    if g.get("pinch") is not None:
        parts.append(f"pinch {g['pinch']:.2f}")
    if view.get("erm_duty") is not None:
        parts.append("erm " + ",".join(_f(x, "{:.2f}") for x in view["erm_duty"]))
    a = view.get("arm") or {}
    if a.get("clutch"):
        parts.append(f"clutch {a['clutch']}" + (" FORCE-STOP" if a.get("force_stop") else ""))
    task = view.get("task") or {}
    if task.get("name"):
        parts.append(f"task {task['name']}:{task.get('phase') or '-'}" + (" SUCCESS" if task.get("success") else ""))
    probs = problems(view)
    parts.append(f"{len(probs)} PROBLEM{'S' if len(probs) != 1 else ''}" if probs else "ok")
    return " | ".join(parts)
