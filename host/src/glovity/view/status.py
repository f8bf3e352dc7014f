"""The status dict the operator-facing views render, and its adapter from today's `Rig.status()`.

The dashboard, the plain log and the 3D view read only a plain, JSON-serialisable dict (they never
touch a device). Its schema, "glovity.teleop.status/1" (every key optional; a missing section is a
device or path this rig does not have, shown as such):

    schema    "glovity.teleop.status/1"
    t_s       seconds since the runtime started
    rig       {"config": path, "name": str}
    paths     {name: {"source", "sink", "rate_hz", "input_hz", "latency_p50_ms", "latency_p99_ms",
               "outputs", "skipped", "errors", "safe": bool, "reason": str | None}}
              names: "hand" (glove -> RH56), "haptics" (RH56 forces -> glove ERMs),
              "wrench" (FT300 -> forearm servos), "arm" (tracker -> UR5e)
    devices   {name: the device's health (devices.health.HealthSnapshot.as_dict(): "device", "port",
               "state" ok|connecting|stale|lost|fault|closed, "message", "losses", "recoveries",
               "faults", "stale_events", "last_problem")}
    wrench    {"raw": [fx, fy, fz, tx, ty, tz] (N, N m, sensor frame, as read),
               "compensated": [6] (bias and payload removed), "saturated": bool}
    servos    {"command_deg": [4], "present_deg": [4] | None}
    glove     {"bend_deg": {"index", "middle", "ring", "little"}, "thumb_bend_deg", "thumb_rot_deg",
               "pinch": 0..1, "erm_applied": [5] (duty the glove reports applying)}
    hand      {"command": [6], "angles": [6], "forces_g": [6]} (RH56 units; DOF order little, ring,
               middle, index, thumb bend, thumb rotation)
    erm_duty  [5] duty commanded (thumb, index, middle, ring, little), 0..1
    arm       {"clutch": "engaged" | "disengaged", "state": str, "q_rad": [6], "tcp_pose": [6],
               "force_stop": bool}
    task      {"name", "phase", "success": bool | None, "outcome": str | None}
    faults    [str]: the problems now, one line each (naming the device, the port and the fix)

`teleop_view(status)` returns a dict of this schema: a dict that already says `schema` passes
through; today's `Rig.status()` (runtime/rig.py, the two feedback paths on twins) is converted.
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


def _from_rig(st: dict) -> dict:
    """Today's `Rig.status()` (runtime/rig.py) in the teleop schema."""
    g = st.get("glove") or {}
    h = st.get("hand") or {}
    w = st.get("wrench") or {}
    s = st.get("glove_state") or {}
    paths: dict[str, dict] = {}
    if h:
        paths["hand"] = {
            "rate_hz": h.get("write_hz"),
            "input_hz": g.get("rate_hz"),
            "outputs": h.get("writes"),
            "safe": bool(h.get("hand_lost") or h.get("fault")),
            "reason": h.get("fault") or ("hand lost" if h.get("hand_lost") else None),
        }
        paths["haptics"] = {"rate_hz": h.get("haptics_hz")}
    if w:
        paths["wrench"] = {
            "rate_hz": w.get("rate_hz"),
            "latency_p50_ms": w.get("latency_p50_ms"),
            "latency_p99_ms": w.get("latency_p99_ms"),
            "outputs": w.get("samples"),
            "safe": bool(w.get("stale")),
            "reason": w.get("fault") or ("stale FT300 stream" if w.get("stale") else None),
        }
    view: dict = {"schema": SCHEMA, "paths": paths, "devices": dict(st.get("health") or {})}
    if w:
        view["wrench"] = {"raw": None, "compensated": w.get("wrench")}
        view["servos"] = {"command_deg": w.get("command_deg"), "present_deg": None}
    if s:
        view["glove"] = {
            "bend_deg": s.get("bend_deg"),
            "thumb_bend_deg": s.get("thumb_bend_deg"),
            "thumb_rot_deg": s.get("thumb_rot_deg"),
            "pinch": s.get("pinch"),
            "erm_applied": list((s.get("erm_duty") or {}).values()) or None,
        }
    if h:
        view["hand"] = {"command": h.get("command"), "angles": h.get("angles"), "forces_g": h.get("forces_g")}
        view["erm_duty"] = h.get("erm_duty")
    faults = [str(h["fault"])] if h.get("fault") else []
    if w.get("fault"):
        faults.append(str(w["fault"]))
    for name, tw in (st.get("twins") or {}).items():
        if not tw.get("alive", True):
            faults.append(f"twin {name} (pid {tw.get('pid')}) is not running")
    view["faults"] = faults
    return view


def _clean_path(p: Any) -> dict:
    p = p if isinstance(p, dict) else {}
    out = {k: _num(p.get(k)) for k in ("rate_hz", "input_hz", "latency_p50_ms", "latency_p99_ms")}
    for k in ("outputs", "skipped", "errors"):
        v = _num(p.get(k))
        out[k] = None if v is None else int(v)
    out["safe"] = bool(p.get("safe"))
    out["reason"] = None if p.get("reason") in (None, "") else str(p.get("reason"))
    return out


def _clean_device(name: str, d: Any) -> dict:
    d = d if isinstance(d, dict) else {}
    state = str(d.get("state") or "unknown").lower()
    return {
        "device": str(d.get("device") or name),
        "port": str(d.get("port") or ""),
        "state": state,
        "message": str(d.get("message") or ""),
        "losses": int(_num(d.get("losses")) or 0),
        "recoveries": int(_num(d.get("recoveries")) or 0),
        "faults": int(_num(d.get("faults")) or 0),
        "last_problem": str(d.get("last_problem") or ""),
    }


def teleop_view(status: dict | None) -> dict:
    """The status in the teleop schema, every number finite or None, every section present (maybe empty)."""
    st = status if isinstance(status, dict) else {}
    if st.get("schema") != SCHEMA and ("glove" in st or "wrench" in st or "hand" in st) and "paths" not in st:
        st = _from_rig(st)
    paths = st.get("paths") if isinstance(st.get("paths"), dict) else {}
    devices = st.get("devices") if isinstance(st.get("devices"), dict) else {}
    w = st.get("wrench") if isinstance(st.get("wrench"), dict) else {}
    sv = st.get("servos") if isinstance(st.get("servos"), dict) else {}
    g = st.get("glove") if isinstance(st.get("glove"), dict) else {}
    h = st.get("hand") if isinstance(st.get("hand"), dict) else {}
    a = st.get("arm") if isinstance(st.get("arm"), dict) else {}
    t = st.get("task") if isinstance(st.get("task"), dict) else {}
    bend = g.get("bend_deg")
    if isinstance(bend, dict):
        bend = {f: _num(bend.get(f)) for f in FINGERS}
    else:
        v = _vec(bend, 4)
        bend = None if v is None else dict(zip(FINGERS, v))
    faults = st.get("faults")
    view = {
        "schema": SCHEMA,
        "t_s": _num(st.get("t_s")),
        "rig": st.get("rig") if isinstance(st.get("rig"), dict) else {},
        "paths": {str(k): _clean_path(v) for k, v in paths.items()},
        "devices": {str(k): _clean_device(str(k), v) for k, v in devices.items()},
        "wrench": {
            "raw": _vec(w.get("raw"), 6),
            "compensated": _vec(w.get("compensated"), 6),
            "saturated": bool(w.get("saturated")),
        }
        if w
        else {},
        "servos": {"command_deg": _vec(sv.get("command_deg")), "present_deg": _vec(sv.get("present_deg"))}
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
        "hand": {k: _vec(h.get(k), 6) for k in ("command", "angles", "forces_g")} if h else {},
        "erm_duty": _vec(st.get("erm_duty"), 5),
        "arm": {
            "clutch": None if a.get("clutch") is None else str(a.get("clutch")),
            "state": None if a.get("state") is None else str(a.get("state")),
            "q_rad": _vec(a.get("q_rad"), 6),
            "tcp_pose": _vec(a.get("tcp_pose"), 6),
            "force_stop": bool(a.get("force_stop")),
        }
        if a
        else {},
        "task": {
            "name": None if t.get("name") is None else str(t.get("name")),
            "phase": None if t.get("phase") is None else str(t.get("phase")),
            "success": t.get("success") if isinstance(t.get("success"), bool) else None,
            "outcome": None if t.get("outcome") is None else str(t.get("outcome")),
        }
        if t
        else {},
        "faults": [str(f) for f in faults] if isinstance(faults, (list, tuple)) else [],
    }
    return view


def problems(view: dict) -> list[str]:
    """Everything an operator must not miss, one line each: devices stale/lost/faulted, paths in their safe
    state, the runtime's faults. Empty when all is well."""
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
    if view.get("arm", {}).get("force_stop"):
        out.append("arm FORCE STOP: re-engage the clutch after the contact is released")
    out.extend(f for f in view.get("faults", []) if f not in said)
    return list(dict.fromkeys(out))
