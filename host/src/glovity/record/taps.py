"""Device samples -> stream values, and listener taps on today's drivers and paths.

The `*_values` functions are the one place that knows how a device sample maps onto
its stream's fields (schema.py); the teleop runtime calls them from its device
threads: ``streams["glove"].append(state.t_host_s, glove_values(state))``.

The `tap_*` functions attach those appends as listeners to what exists now (GloveLink,
HandPath, HandBus, WrenchPath, a PoseSource, the teleop Runtime), so a recording runs on
the twins today. Each returns a `Tap` whose `remove()` detaches it.
"""

from __future__ import annotations


import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from glovity.record import schema as S
from glovity.record.recorder import Recorder, Stream


def glove_values(s) -> tuple:
    """GloveState -> the glove stream's fields."""
    return (*s.bend_deg, s.thumb_bend_deg, s.thumb_rot_deg, s.pinch, s.hall_uv, *s.erm_duty, s.t_device_s)


def pose_values(p) -> tuple:
    """PoseSample -> the tracker stream's fields."""
    return (*np.asarray(p.position_m, dtype=float), *np.asarray(p.quat_wxyz, dtype=float), float(bool(p.valid)))


def hand_values(fb) -> tuple | None:
    """HandFeedback -> the hand stream's fields (None until both angles and forces were read)."""
    if fb.angles is None or fb.forces_g is None:
        return None
    return (*fb.angles, *fb.forces_g)


def ft_values(raw, compensated) -> tuple:
    return (*np.asarray(raw, dtype=float), *np.asarray(compensated, dtype=float))


@dataclass
class Tap:
    streams: dict[str, Stream] = field(default_factory=dict)
    _undo: list[Callable[[], None]] = field(default_factory=list)

    def remove(self) -> None:
        while self._undo:
            self._undo.pop()()

    def merge(self, other: Tap) -> Tap:
        self.streams.update(other.streams)
        self._undo.extend(other._undo)
        return self


def _chain(obj, attr: str, fn) -> Callable[[], None]:
    """Install fn as obj.attr observer, calling any previous one first; return the undo."""
    prev = getattr(obj, attr)

    def both(*a):
        if prev is not None:
            prev(*a)
        fn(*a)

    setattr(obj, attr, both)
    return lambda: setattr(obj, attr, prev)


def tap_glove(rec: Recorder, link, rate_hz: float = 100.0) -> Tap:
    st = rec.stream("glove", S.glove(rate_hz))

    def on_state(s):
        st.append(s.t_host_s, glove_values(s))

    link.add_listener(on_state)
    return Tap({"glove": st}, [lambda: link.remove_listener(on_state)])


def tap_pose(rec: Recorder, source, rate_hz: float = 90.0) -> Tap:
    st = rec.stream("tracker", S.tracker(rate_hz))

    def on_pose(p):
        st.append(p.t_s, pose_values(p))

    source.add_listener(on_pose)
    return Tap({"tracker": st}, [lambda: source.remove_listener(on_pose)])


def tap_hand_path(rec: Recorder, path, glove_rate_hz: float = 100.0) -> Tap:
    """Hand commands (one per glove frame), ERM duty sent, and the RH56 angles and forces read."""
    cmd = rec.stream("hand_cmd", S.hand_cmd(glove_rate_hz))
    # the haptics path sends once per FORCE_ACT read (its watchdog at haptics_rate_hz only turns them off)
    # gated as the haptics path itself judges its input: stale after its hand_stale_s
    stale_s = getattr(getattr(path, "config", None), "hand_stale_s", None)
    erm = rec.stream("erm_cmd", replace(S.erm_cmd(_force_read_hz(path.bus)), stale_after_s=stale_s))
    hand = rec.stream("hand", replace(S.hand(_force_read_hz(path.bus)), stale_after_s=stale_s))
    undo = [
        _chain(path, "on_command", lambda t, a: cmd.append(t, a)),
        _chain(path, "on_haptics", lambda t, d: erm.append(t, d)),
    ]

    def on_feedback(fb):
        v = hand_values(fb)
        if v is not None and fb.t_forces_s is not None:
            hand.append(fb.t_forces_s, v)

    path.bus.add_listener(on_feedback)
    undo.append(lambda: path.bus.remove_listener(on_feedback))
    return Tap({"hand_cmd": cmd, "erm_cmd": erm, "hand": hand}, undo)


def _force_read_hz(bus) -> float:
    """The force-read rate the bus guarantees, the hand and erm_cmd streams' nominal rate (their cadence
    gate): a read is deferred while the next glove frame is due, but never for longer than max_read_gap_s,
    and `read_pattern` reads forces in its share of reads. When every read fits after its write (a read per
    glove frame) the rate is up to twice this; on a loaded twin it was 36-45 Hz against the 50 Hz that the
    old nominal assumed, and every episode was flagged for cadence."""
    cfg = bus.config
    return cfg.read_pattern.count("forces") / len(cfg.read_pattern) / cfg.max_read_gap_s


def tap_ft(rec: Recorder, ft, compensate, rate_hz: float = 100.0) -> Tap:
    """Every valid FT300 sample (its arrival), raw and compensated (`compensate(raw)`: the runtime's tare and
    gravity), whether or not a path used it (a forearm that is not OK leaves the wrench path safe)."""
    st = rec.stream("ft", S.ft(rate_hz, *_ft_limits(ft)))

    def on_sample(sample):
        st.append(sample.t_s, ft_values(sample.wrench, compensate(sample.wrench)))

    ft.add_listener(on_sample)
    return Tap({"ft": st}, [lambda: ft.remove_listener(on_sample)])


def tap_forearm_cmd(rec: Recorder, path, rate_hz: float = 100.0) -> Tap:
    """The forearm servo goals the wrench path wrote (after clamp, slew and ramp), stamped with the write."""
    fa = path.forearm
    fc = rec.stream("forearm_cmd", S.forearm_cmd(rate_hz, fa.min_deg, fa.max_deg))

    def on_cycle(info):
        cmd = path.last_command_deg
        if cmd is not None:
            fc.append(fa.last_write_t, tuple(float(x) for x in cmd))

    return Tap({"forearm_cmd": fc}, [_chain(path, "on_cycle", on_cycle)])


def tap_wrench_path(rec: Recorder, path, ft_rate_hz: float = 100.0) -> Tap:
    """FT300 raw and compensated wrench of every processed sample, and the forearm servo goals written
    (a wrench path on its own; `tap_rig` records the FT300 from the driver with `tap_ft` instead)."""
    fa = path.forearm
    ft = rec.stream("ft", S.ft(ft_rate_hz, *_ft_limits(path.ft)))
    fc = rec.stream("forearm_cmd", S.forearm_cmd(ft_rate_hz, fa.min_deg, fa.max_deg))

    def on_cycle(info):
        raw, w, cmd = path.last_raw, path.last_wrench, path.last_command_deg
        if raw is None or cmd is None:
            return
        ft.append(info["t_s"], ft_values(raw, getattr(path, "last_compensated", w)))
        fc.append(fa.last_write_t, tuple(float(x) for x in cmd))

    return Tap({"ft": ft, "forearm_cmd": fc}, [_chain(path, "on_cycle", on_cycle)])


def _ft_limits(ft) -> tuple[float, float]:
    cfg = getattr(ft, "config", None)
    return (getattr(cfg, "saturation_force_n", 300.0), getattr(cfg, "saturation_torque_nm", 30.0))


def arm_values(st) -> tuple | None:
    """ArmStatus -> the arm stream's fields (None until the arm reports joints and the TCP)."""
    if st.q_rad is None or st.tcp_pose is None:
        return None
    return (*np.asarray(st.q_rad, dtype=float), *np.asarray(st.tcp_pose, dtype=float))


def arm_cmd_values(cmd) -> tuple:
    """paths.arm.ArmCommand -> the arm_cmd stream's fields (TCP target, then the joint target)."""
    return (*np.asarray(cmd.tcp_pose, dtype=float), *np.asarray(cmd.q_rad, dtype=float))


def tap_arm(rec: Recorder, teleop, driver, rate_hz: float = 100.0, cmd_rate_hz: float = 100.0) -> Tap:
    """The UR5e's measured joints and TCP pose (every status the servo process relays, stamped with its
    own `t_s`), and the arm path's targets: after the path ran on a pose (a tracker listener added after
    the path's own, so on the same thread right after `set_target_q`), the command it sent when moving."""
    arm = rec.stream("arm", S.arm(rate_hz))
    cmd = rec.stream("arm_cmd", S.arm_cmd(cmd_rate_hz))
    last_t = [None]

    def on_status(st):
        v = arm_values(st)
        if v is not None and st.t_s != last_t[0]:
            last_t[0] = st.t_s
            arm.append(float(st.t_s), v)

    def on_pose(_sample):
        c = teleop.last_command
        if c is not None and c.moving and not teleop.safety.safe:
            cmd.append(time.monotonic(), arm_cmd_values(c))

    driver.add_status_listener(on_status)
    teleop.tracker.add_listener(on_pose)
    return Tap(
        {"arm": arm, "arm_cmd": cmd},
        [lambda: driver.remove_status_listener(on_status), lambda: teleop.tracker.remove_listener(on_pose)],
    )


def tap_rig(rec: Recorder, rig) -> Tap:
    """Every stream of the teleop runtime (`runtime.runtime.Runtime`) that the rig runs: the glove, the hand
    path (hand_cmd, erm_cmd, hand), the FT300 (ft: every sample, raw and compensated), the wrench path's
    servo goals (forearm_cmd), the tracker and the arm (arm, arm_cmd). Call it on a started runtime (the arm's command tap must come after the path's listener)."""
    loop_hz = float(getattr(rig, "loop_hz", 100))
    tap = Tap()
    if getattr(rig, "glove", None) is not None:
        tap.merge(tap_glove(rec, rig.glove, loop_hz))
    if getattr(rig, "hand_path", None) is not None:
        tap.merge(tap_hand_path(rec, rig.hand_path, loop_hz))
    if getattr(rig, "ft", None) is not None:
        tap.merge(tap_ft(rec, rig.ft, rig.compensate_wrench))
    if getattr(rig, "wrench_path", None) is not None:
        tap.merge(tap_forearm_cmd(rec, rig.wrench_path))
    tracker = getattr(rig, "tracker", None)
    if tracker is not None:
        tap.merge(tap_pose(rec, tracker, 100.0))
    if getattr(rig, "arm_teleop", None) is not None:
        tap.merge(tap_arm(rec, rig.arm_teleop, rig.arm))
    return tap
