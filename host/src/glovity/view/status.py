"""The status dict the operator-facing views render: `Runtime.status()` (runtime/README.md, "Status").

The dashboard, the plain log and the 3D view read only this plain, JSON-serialisable dict (they never
touch a device). `teleop_view(status)` keeps what they show of it, every number finite or None and
every section present (empty when the rig has no such device or path), so a renderer never has to
guard a key. What is kept, schema "glovity.teleop.status/1":

    t_s       seconds since the runtime started
    rig       {"config": path, "name": str, "twin": "world" | "devices" | None}
    paths     {name: {"rate_hz", "input_hz", "latency_p50_ms", "latency_p99_ms", "latency_max_ms",
               "outputs", "skipped", "errors", "episodes", "safe": bool, "reason": str | None}}
              names: "hand" (glove -> RH56), "haptics" (RH56 forces -> glove ERMs),
              "wrench" (FT300 -> forearm servos), "arm" (tracker -> UR5e)
    devices   {name: the device's health (HealthSnapshot.as_dict(): "device", "port", "state"
               ok|connecting|stale|lost|fault|closed, "message", "losses", "recoveries", "faults",
               "stale_events", "last_problem")}
    wrench    {"raw": [fx, fy, fz, tx, ty, tz] (N, N m, sensor frame, as read),
               "compensated": [6] (bias and payload removed), "saturated": bool, "tare": str | None}
    servos    {"command_deg": [4], "present_deg": [4] | None, "torque_on": bool | None}
    glove     {"bend_deg": {"index", "middle", "ring", "little"}, "thumb_bend_deg", "thumb_rot_deg",
               "pinch": 0..1, "erm_applied": [5] (duty the glove reports applying)}
    hand      {"command": [6], "angles": [6], "forces_g": [6], "holding": bool, "fault": str | None}
              (RH56 units; DOF order little, ring, middle, index, thumb bend, thumb rotation)
    erm_duty  [5] duty commanded (thumb, index, middle, ring, little), 0..1
    arm       {"clutch": "engaged" | "disengaged", "state": str, "path_reason": str | None,
               "engage_pending": bool, "driver_state": str | None, "q_rad": [6], "tcp_pose": [6],
               "force_stop": bool, "force_stop_detail": str | None}
    tracker   {"source", "valid": bool, "position_m": [3], "clutch": bool | None, "latency_ms"}
    task      {"name", "phase", "success": bool | None, "outcome": str | None, "operator_phase",
               "runs": int (the operator's finished runs), "last_run": str | None}
    twin      {"kind", "alive": bool, "real_time_factor"}
    record    {"state": "idle" | "recording" | "saving", "episode", "saved", "discarded", "elapsed_s",
               "target_s", "streams": [str], "last_flags": [str], "out": str} (`glovity record`)
    faults    [str]: the problems now, one line each (naming the device, the port and the fix)
"""

from __future__ import annotations

import math
from typing import Any

SCHEMA = "glovity.teleop.status/1"

PATH_NAMES = ("hand", "haptics", "wrench", "arm")
PATH_ROUTES = {
    "hand": ("glove", "RH56"),
    "haptics": ("RH56 forces", "glove ERMs"),
    "wrench": ("FT300", "forearm"),
    "arm": ("tracker", "UR5e"),
}
FINGERS = ("index", "middle", "ring", "little")
ERMS = ("thumb", "index", "middle", "ring", "little")
HAND_DOFS = ("little", "ring", "middle", "index", "t.bend", "t.rot")
WRENCH_AXES = ("fx", "fy", "fz", "tx", "ty", "tz")
BAD_STATES = ("stale", "lost", "fault")


def _num(x: Any) -> float | None:
    """A finite number, else None (a status must never show NaN as a value)."""
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def _vec(v: Any, n: int | None = None) -> list[float | None] | None:
    if v is None or isinstance(v, (str, bytes, dict)):
        return None
    try:
        out = [_num(x) for x in v]
    except TypeError:
        return None
    if not out:
        return None
    if n is not None and len(out) != n:
        return None
    return out


def _str(x: Any) -> str | None:
    return None if x in (None, "") else str(x)


def _int(x: Any) -> int | None:
    v = _num(x)
    return None if v is None else int(v)


def _bool(x: Any) -> bool | None:
    return x if isinstance(x, bool) else None


def _detail(d: Any) -> str | None:
    """The force stop's detail: the runtime gives the driver's dict (reason, times, the frozen joints)."""
    if isinstance(d, dict):
        return _str(d.get("reason"))
    return _str(d)


def _dict(st: dict, key: str) -> dict:
    v = st.get(key)
    return v if isinstance(v, dict) else {}


def _clean_path(p: Any) -> dict:
    p = p if isinstance(p, dict) else {}
    out = {k: _num(p.get(k)) for k in ("rate_hz", "input_hz", "latency_p50_ms", "latency_p99_ms", "latency_max_ms")}
    for k in ("outputs", "skipped", "errors", "episodes"):
        out[k] = _int(p.get(k))
    out["safe"] = bool(p.get("safe"))
    out["reason"] = _str(p.get("reason"))
    return out


def _clean_device(name: str, d: Any) -> dict:
    d = d if isinstance(d, dict) else {}
    state = str(d.get("state") or "unknown").lower()
    return {
        "device": str(d.get("device") or name),
        "port": str(d.get("port") or ""),
        "state": state,
        "message": str(d.get("message") or ""),
        "losses": _int(d.get("losses")) or 0,
        "recoveries": _int(d.get("recoveries")) or 0,
        "faults": _int(d.get("faults")) or 0,
        "stale_events": _int(d.get("stale_events")) or 0,
        "last_problem": str(d.get("last_problem") or ""),
    }


def _clean_task(t: dict) -> dict:
    if not t:
        return {}
    op = t.get("operator") if isinstance(t.get("operator"), dict) else {}
    results = t.get("results") if isinstance(t.get("results"), list) else []
    if not results and isinstance(op.get("results"), list):
        results = op["results"]
    last = None
    if results and isinstance(results[-1], dict):
        r = results[-1]
        last = "success" if r.get("success") else f"failed ({r.get('failure') or '?'})"
    return {
        "name": _str(t.get("name")),
        "phase": _str(t.get("phase")),
        "success": _bool(t.get("success")),
        "outcome": _str(t.get("outcome")),
        "operator_phase": (_str(op.get("phase")) if op.get("running") else ("done" if results else "waiting"))
        if op
        else None,
        "runs": len(results),
        "last_run": last,
    }


def _clean_record(r: dict) -> dict:
    if not r:
        return {}
    streams = r.get("streams")
    flags = r.get("last_flags")
    return {
        "state": str(r.get("state") or "unknown"),
        "episode": _int(r.get("episode")),
        "saved": _int(r.get("saved")) or 0,
        "discarded": _int(r.get("discarded")) or 0,
        "elapsed_s": _num(r.get("elapsed_s")),
        "target_s": _num(r.get("target_s")),
        "streams": [str(x) for x in streams] if isinstance(streams, (list, tuple)) else [],
        "last_flags": [str(x) for x in flags] if isinstance(flags, (list, tuple)) else [],
        "out": _str(r.get("out")),
    }


def teleop_view(status: dict | None) -> dict:
    """The status in the teleop schema, every number finite or None, every section present (maybe empty)."""
    st = status if isinstance(status, dict) else {}
    paths, devices = _dict(st, "paths"), _dict(st, "devices")
    w, sv, g, h = _dict(st, "wrench"), _dict(st, "servos"), _dict(st, "glove"), _dict(st, "hand")
    a, tr, tw = _dict(st, "arm"), _dict(st, "tracker"), _dict(st, "twin")
    bend = g.get("bend_deg")
    if isinstance(bend, dict):
        bend = {f: _num(bend.get(f)) for f in FINGERS}
    else:
        v = _vec(bend, 4)
        bend = None if v is None else dict(zip(FINGERS, v))
    faults = st.get("faults")
    rig = _dict(st, "rig")
    view = {
        "schema": SCHEMA,
        "t_s": _num(st.get("t_s")),
        "rig": {"config": _str(rig.get("config")), "name": _str(rig.get("name")), "twin": _str(rig.get("twin"))},
        "paths": {str(k): _clean_path(v) for k, v in paths.items()},
        "devices": {str(k): _clean_device(str(k), v) for k, v in devices.items()},
        "wrench": {
            "raw": _vec(w.get("raw"), 6),
            "compensated": _vec(w.get("compensated"), 6),
            "saturated": bool(w.get("saturated")),
            "tare": _str(w.get("tare")),
        }
        if w
        else {},
        "servos": {
            "command_deg": _vec(sv.get("command_deg")),
            "present_deg": _vec(sv.get("present_deg")),
            "torque_on": _bool(sv.get("torque_on")),
        }
        if sv
        else {},
        "glove": {
            "bend_deg": bend,
            "thumb_bend_deg": _num(g.get("thumb_bend_deg")),
            "thumb_rot_deg": _num(g.get("thumb_rot_deg")),
            "pinch": _num(g.get("pinch")),
            "erm_applied": _vec(g.get("erm_applied"), 5),
        }
        if g
        else {},
        "hand": {
            **{k: _vec(h.get(k), 6) for k in ("command", "angles", "forces_g")},
            "holding": bool(h.get("holding")),
            "fault": _str(h.get("fault")),
        }
        if h
        else {},
        "erm_duty": _vec(st.get("erm_duty"), 5),
        "arm": {
            "clutch": _str(a.get("clutch")),
            "state": _str(a.get("state")),
            "path_reason": _str(a.get("path_reason")),
            "engage_pending": bool(a.get("engage_pending")),
            "driver_state": _str(a.get("driver_state")),
            "q_rad": _vec(a.get("q_rad"), 6),
            "tcp_pose": _vec(a.get("tcp_pose"), 6),
            "force_stop": bool(a.get("force_stop")),
            "force_stop_detail": _detail(a.get("force_stop_detail")),
        }
        if a
        else {},
        "tracker": {
            "source": _str(tr.get("source")),
            "valid": bool(tr.get("valid")),
            "position_m": _vec(tr.get("position_m"), 3),
            "clutch": _bool(tr.get("clutch")),
            "latency_ms": _num(tr.get("latency_ms")),
        }
        if tr
        else {},
        "task": _clean_task(_dict(st, "task")),
        "twin": {
            "kind": _str(tw.get("kind")),
            "alive": tw.get("alive") is not False,
            "real_time_factor": _num(_dict(tw, "physics").get("real_time_factor")),
        }
        if tw
        else {},
        "record": _clean_record(_dict(st, "record")),
        "faults": [str(f) for f in faults] if isinstance(faults, (list, tuple)) else [],
    }
    return view


def problems(view: dict) -> list[str]:
    """Everything an operator must not miss, one line each: devices stale/lost/faulted, paths in their safe
    state, a force stop, a twin that died, the runtime's faults. Empty when all is well."""
    out = []
    said = set()  # the runtime's own fault line for a device already listed ("ft300: <message>")
    for name, d in view.get("devices", {}).items():
        if d["state"] in BAD_STATES:
            where = f" on {d['port']}" if d["port"] else ""
            out.append(f"{name}{where} {d['state'].upper()}" + (f": {d['message']}" if d["message"] else ""))
            said.add(f"{name}: {d['message']}")
    for name, p in view.get("paths", {}).items():
        if p["safe"]:
            out.append(f"{name} path in its SAFE state" + (f": {p['reason']}" if p["reason"] else ""))
    arm = view.get("arm", {})
    if arm.get("force_stop"):
        detail = f" ({arm['force_stop_detail']})" if arm.get("force_stop_detail") else ""
        out.append(f"arm FORCE STOP{detail}: re-engage after the contact is released")
    tw = view.get("twin", {})
    if tw and not tw.get("alive", True):
        out.append(f"twin {tw.get('kind') or ''} process is not running".replace("  ", " "))
    out.extend(f for f in view.get("faults", []) if f not in said)
    return list(dict.fromkeys(out))
