"""CPU priority for a process's threads (Linux): what the runtime and the world twin ask for on a loaded
machine. Policy and nice are per thread and inherited by the threads (and processes) a thread starts, so
ask before starting them; `restore()` puts the calling thread back."""

from __future__ import annotations

import logging
import os
import threading

log = logging.getLogger(__name__)

PRIORITIES = ("realtime", "high", "normal")
RT_PRIORITY = 10  # SCHED_RR priority ("realtime"): low among real-time tasks, above every ordinary one
HIGH_NICE = -10


def _check(priority: str) -> None:
    if priority not in PRIORITIES:
        raise ValueError(f"priority: must be one of {', '.join(PRIORITIES)}, got {priority!r}")


def set_priority(priority: str, who: str = "this process") -> dict:
    """ "realtime": SCHED_RR at RT_PRIORITY (above every ordinary process; the kernel's RT throttling keeps
    5 % for them), falling back to "high" when refused; "high": nice HIGH_NICE; "normal": unchanged.

    Returns {"asked", "got", "nice", "note", "before"}: what was asked, what the calling thread now has,
    why not when the system refused (no CAP_SYS_NICE / RLIMIT_RTPRIO / RLIMIT_NICE: it then runs as it
    was), and what it had before (for `restore`)."""
    _check(priority)
    before = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority, os.getpriority(os.PRIO_PROCESS, 0))
    asked, notes = priority, []
    if priority == "realtime":
        try:
            os.sched_setscheduler(0, os.SCHED_RR, os.sched_param(RT_PRIORITY))
        except (OSError, AttributeError) as exc:
            notes.append(f"SCHED_RR {RT_PRIORITY} refused ({getattr(exc, 'strerror', None) or exc})")
            priority = "high"
    if priority == "high" and os.getpriority(os.PRIO_PROCESS, 0) > HIGH_NICE:
        try:
            os.setpriority(os.PRIO_PROCESS, 0, HIGH_NICE)
        except OSError as exc:
            notes.append(f"nice {HIGH_NICE} refused ({exc.strerror})")
    nice = os.getpriority(os.PRIO_PROCESS, 0)
    got = "realtime" if os.sched_getscheduler(0) in (os.SCHED_RR, os.SCHED_FIFO) else "high" if nice < 0 else "normal"
    note = "; ".join(notes)
    if note:
        log.info("%s: %s; running %s (nice %d): its streams may lag on a loaded machine", who, note, got, nice)
    return {"asked": asked, "got": got, "nice": nice, "note": note, "before": list(before)}


def background(nice: int = 0, who: str = "this thread") -> str:
    """Put the calling thread below the rig's paths: the ordinary policy (a thread or process started by a
    realtime rig inherits SCHED_RR, and nice means nothing to a real-time task) at `nice` or lower. For the
    batch work beside the paths (the recorder's writer, the image writer, the live view, the renderer): a
    frame can wait in its queue, a command cannot. Lowering is always allowed. Returns what it is now."""
    try:
        if os.sched_getscheduler(0) != os.SCHED_OTHER:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        tid = threading.get_native_id()
        if nice > os.getpriority(os.PRIO_PROCESS, tid):
            os.setpriority(os.PRIO_PROCESS, tid, nice)
    except (OSError, AttributeError) as exc:
        log.debug("%s: cannot lower its priority: %s", who, exc)
    return f"policy {os.sched_getscheduler(0)}, nice {os.getpriority(os.PRIO_PROCESS, 0)}"


def restore(got: dict | None) -> None:
    """Put the calling thread back to what `set_priority` found (lowering a priority is always allowed)."""
    if not got or got.get("asked") == "normal":
        return
    policy, rt, nice = got["before"]
    try:
        os.sched_setscheduler(0, policy, os.sched_param(rt))
        os.setpriority(os.PRIO_PROCESS, 0, max(nice, os.getpriority(os.PRIO_PROCESS, 0)))
    except OSError as exc:  # raising nice back may be refused without CAP_SYS_NICE: harmless
        log.debug("priority restore: %s", exc)


def probe(priority: str) -> tuple[bool, str]:
    """Whether this process may take `priority`, found by asking for it on a throwaway thread (policy and nice
    are per thread on Linux, so nothing else changes). Returns (allowed, what was found)."""
    import resource

    _check(priority)
    if priority == "normal":
        return True, "normal (nothing to ask)"
    out: dict = {}

    def ask() -> None:
        out["got"] = set_priority(priority, "priority probe")

    t = threading.Thread(target=ask, name="priority-probe", daemon=True)
    t.start()
    t.join(5.0)
    got = out.get("got") or {"got": "unknown", "note": "the probe thread did not answer"}
    if got["got"] == priority:
        return True, f"{priority} allowed"
    limit = resource.getrlimit(resource.RLIMIT_RTPRIO if priority == "realtime" else resource.RLIMIT_NICE)[0]
    which = "rtprio" if priority == "realtime" else "nice"
    return False, f"{priority} refused ({got['note'] or 'no reason given'}; {which} limit {limit}, uid {os.geteuid()})"
