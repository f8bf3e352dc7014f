"""What the 3D view draws, as plain records (pure: no Rerun, no I/O, no clock).

`world_records(state)` turns a world-state snapshot (the twin's world channel, `{"get": "state"}`:
every body's pose, the FT300 wrench in its own frame) into the arm as a line through its link
frames, the hand as one line per finger, every other body (the task's objects) as a frame, and the
measured force as an arrow at the sensor. On the real rig there is no world: `fk_records(q_rad)`
draws the arm from the forward kinematics of the measured joints, with the wrench at the flange.
`signal_records(view)` gives the time series of the main signals of a teleop status view.

`viz.RerunSink` sends the records to Rerun; the records are what the tests check without a viewer.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

ARM_CHAIN = ("ur_base", "ur_link1", "ur_link2", "ur_link3", "ur_link4", "ur_link5", "ur_link6", "ft300", "rh56")
FINGER_CHAINS = {
    "index": ("rh56", "index_prox", "index_dist"),
    "middle": ("rh56", "middle_prox", "middle_dist"),
    "ring": ("rh56", "ring_prox", "ring_dist"),
    "little": ("rh56", "little_prox", "little_dist"),
    "thumb": ("rh56", "thumb_base", "thumb_prox", "thumb_dist"),
}
SENSOR_BODY = "ft300_tool"  # the FT300's measuring origin in the world model
ROBOT_BODIES = frozenset((*ARM_CHAIN, *(b for c in FINGER_CHAINS.values() for b in c), SENSOR_BODY))
FORCE_SCALE_M_PER_N = 0.01  # the arrow: 1 cm per newton
AXES = ("fx", "fy", "fz", "tx", "ty", "tz")


@dataclass(frozen=True)
class Record:
    path: str  # entity path, e.g. "world/arm"
    kind: str  # "lines" (strips), "frame" (translation + quaternion), "arrow", "scalar"
    data: dict = field(default_factory=dict)


def _quat_rotate(q_wxyz, v) -> tuple[float, float, float]:
    w, x, y, z = (float(c) for c in q_wxyz)
    n = math.sqrt(w * w + x * x + y * y + z * z) or 1.0
    w, x, y, z = w / n, x / n, y / n, z / n
    vx, vy, vz = (float(c) for c in v)
    # v' = v + 2 w (u x v) + 2 u x (u x v), u = (x, y, z)
    cx, cy, cz = y * vz - z * vy, z * vx - x * vz, x * vy - y * vx
    ccx, ccy, ccz = y * cz - z * cy, z * cx - x * cz, x * cy - y * cx
    return (vx + 2 * (w * cx + ccx), vy + 2 * (w * cy + ccy), vz + 2 * (w * cz + ccz))


def _finite(v) -> bool:
    try:
        return all(isinstance(c, (int, float)) and math.isfinite(c) for c in v)
    except TypeError:
        return False


def _pos(bodies: dict, name: str):
    b = bodies.get(name)
    if not isinstance(b, dict) or not _finite(b.get("p") or ()) or len(b["p"]) != 3:
        return None
    return [float(c) for c in b["p"]]


def world_records(state: dict) -> list[Record]:
    """Arm, hand, objects and the force arrow from one world-state snapshot."""
    bodies = state.get("bodies") if isinstance(state.get("bodies"), dict) else {}
    out: list[Record] = []
    arm = [p for p in (_pos(bodies, n) for n in ARM_CHAIN) if p is not None]
    if len(arm) >= 2:
        out.append(Record("world/arm", "lines", {"strips": [arm]}))
    fingers = []
    for chain in FINGER_CHAINS.values():
        pts = [p for p in (_pos(bodies, n) for n in chain) if p is not None]
        if len(pts) >= 2:
            fingers.append(pts)
    if fingers:
        out.append(Record("world/hand", "lines", {"strips": fingers}))
    for name, b in sorted(bodies.items()):
        if name in ROBOT_BODIES or not isinstance(b, dict):
            continue
        p, q = b.get("p"), b.get("q")
        if _finite(p or ()) and _finite(q or ()) and len(p) == 3 and len(q) == 4:
            out.append(Record(f"world/objects/{name}", "frame", {"translation": list(p), "quat_wxyz": list(q)}))
    w = state.get("ft300_wrench")
    sensor = bodies.get(SENSOR_BODY)
    if isinstance(sensor, dict) and _finite(w or ()) and len(w) == 6 and _finite(sensor.get("q") or ()):
        origin = _pos(bodies, SENSOR_BODY)
        if origin is not None:
            f_world = _quat_rotate(sensor["q"], w[:3])
            out.append(
                Record(
                    "world/wrench/force",
                    "arrow",
                    {"origin": origin, "vector": [c * FORCE_SCALE_M_PER_N for c in f_world], "force_n": list(w[:3])},
                )
            )
    return out


def fk_records(q_rad, wrench=None) -> list[Record]:
    """The arm from the forward kinematics of measured joints (the real rig: no world), and the
    compensated wrench as an arrow at the flange (the FT300's axes taken as the flange's)."""
    from glovity.devices.arm.kinematics import joint_frames

    if q_rad is None or not _finite(q_rad) or len(q_rad) != 6:
        return []
    frames = joint_frames(q_rad)
    pts = [[0.0, 0.0, 0.0]] + [[float(c) for c in t[:3, 3]] for t in frames]
    out = [Record("world/arm", "lines", {"strips": [pts]})]
    if wrench is not None and _finite(wrench) and len(wrench) == 6:
        rot = frames[-1][:3, :3]
        f = [float(sum(rot[i, j] * wrench[j] for j in range(3))) for i in range(3)]
        out.append(
            Record(
                "world/wrench/force",
                "arrow",
                {"origin": pts[-1], "vector": [c * FORCE_SCALE_M_PER_N for c in f], "force_n": list(wrench[:3])},
            )
        )
    return out


def signal_records(view: dict) -> list[Record]:
    """Time series of a teleop status view: each path's rate and p99 latency, the wrench (raw and
    compensated), servo commands, pinch, ERM duty, hand forces. None values are left out."""
    out: list[Record] = []

    def scalar(path: str, v) -> None:
        if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v):
            out.append(Record(path, "scalar", {"value": float(v)}))

    for name, p in (view.get("paths") or {}).items():
        scalar(f"signals/paths/{name}/rate_hz", p.get("rate_hz"))
        scalar(f"signals/paths/{name}/latency_p99_ms", p.get("latency_p99_ms"))
    w = view.get("wrench") or {}
    for kind in ("raw", "compensated"):
        for axis, v in zip(AXES, w.get(kind) or ()):
            scalar(f"signals/wrench/{kind}/{axis}", v)
    for i, v in enumerate((view.get("servos") or {}).get("command_deg") or ()):
        scalar(f"signals/servos/command_deg/{i + 1}", v)
    scalar("signals/glove/pinch", (view.get("glove") or {}).get("pinch"))
    from glovity.view.status import ERMS, HAND_DOFS

    for name, v in zip(ERMS, view.get("erm_duty") or ()):
        scalar(f"signals/erm_duty/{name}", v)
    for name, v in zip(HAND_DOFS, (view.get("hand") or {}).get("forces_g") or ()):
        scalar(f"signals/hand/force_g/{name}", v)
    return out
