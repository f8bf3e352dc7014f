"""The arm path, pure: wrist tracker pose -> clutch -> frame alignment -> scaling -> low-pass ->
limits -> IK -> a joint target for the UR driver. No threads, no I/O, no clocks (times passed in).

    path = ArmPath(ArmPathConfig(), alignment)
    path.engage(now, arm, sample)             # the clutch: from here the arm moves relative to where it is
    cmd = path.step(now, sample, arm)         # at the tracker rate; cmd.moving -> driver.set_target_q(cmd.q_rad, now)
    path.note_force(wrench_ft, t_s)           # compensated FT300 wrench: over the limit -> stop (latched)

Conventions: the tracker pose is mapped into the robot base by the saved alignment (R, t):
p_base = R p_tracker + t, R_base = R R_tracker. On engage the path stores the tracker pose A0 and the
arm's TCP pose T0 (both in base); then the target is
    p = p_T0 + s (p_A - p_A0)      (s = translation_scale)
    R = (R_A R_A0^T) R_T0          (the hand's rotation since engage, applied in the base frame)
so engaging never jumps. The target is low-pass filtered (first order, cutoff filter_cutoff_hz:
alpha = 1 - exp(-2 pi fc dt) per step; the rotation slerps by alpha), then limited (arm_limits).

States: disengaged (the clutch is open: hold), engaged, stale (engaged but the tracker is stale or
invalid: hold; when it is fresh again the path re-anchors, so it does not jump to where the hand went),
paused (a protective or emergency stop, or the arm not ready: hold until the operator re-engages),
force_stop (the force limit tripped: hold until the operator re-engages).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from glovity.config import bounded, check_fields
from glovity.devices.arm import kinematics as kin
from glovity.errors import ConfigError
from glovity.devices.arm.kinematics import matrix_to_quat, quat_to_matrix  # noqa: F401 - re-exported
from glovity.paths.arm_limits import ArmLimitsConfig, ForceLimit, in_box, joint_step_ok, limit_tcp, tcp_step_ok

PROTECTIVE_OR_ESTOP_BITS = (1 << 2) | (1 << 5) | (1 << 6) | (1 << 7)


@dataclass
class ArmPathConfig:
    """The arm path.

    limits:             box, speeds, force limits (paths.arm_limits.ArmLimitsConfig)
    translation_scale:  arm translation per tracker translation (1 = the same; 0.5 = half)
    filter_cutoff_hz:   first-order low-pass on the target (Hz); tracker jitter above it is attenuated
    tracker_stale_s:    a tracker sample older than this makes the arm hold (s)
    follow_rotation:    follow the hand's rotation (False: keep the TCP orientation it had at engage)
    tcp_offset:         TCP [x,y,z,rx,ry,rz] in the flange frame, the same as the driver's
    joint_limits:       joint range used by the IK (UR5e: +-2 pi, elbow +-pi)
    """

    limits: ArmLimitsConfig = field(default_factory=ArmLimitsConfig)
    translation_scale: float = bounded(1.0, 0.01, 5.0)
    filter_cutoff_hz: float = bounded(5.0, 0.1, 100.0, "Hz")
    tracker_stale_s: float = bounded(0.1, 0.005, 2.0, "s")
    follow_rotation: bool = True
    tcp_offset: tuple[float, ...] = bounded((0.0,) * 6, -4.0, 4.0, "m, rad")
    joint_limits: kin.JointLimits = kin.UR5E_JOINT_LIMITS
    ik: kin.IKConfig = field(default_factory=kin.IKConfig)

    def validate(self) -> None:
        check_fields(self, "arm_path")
        self.limits.validate()
        if len(self.tcp_offset) != 6:
            raise ConfigError("arm_path.tcp_offset: expected 6 values")


@dataclass
class FrameAlignment:
    """Tracker world -> robot base: p_base = rotation @ p_tracker + translation_m (a saved calibration)."""

    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    translation_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    residual_rms_m: float = 0.0
    source: str = ""
    meta: dict = field(default_factory=dict)

    def apply(self, position_m, quat_wxyz) -> np.ndarray:
        """A tracker pose -> 4x4 in the robot base."""
        t = np.eye(4)
        t[:3, :3] = self.rotation @ quat_to_matrix(quat_wxyz)
        t[:3, 3] = self.rotation @ np.asarray(position_m, dtype=float) + self.translation_m
        return t

    def to_dict(self) -> dict:
        return {
            "rotation": [[float(v) for v in row] for row in self.rotation],
            "translation_m": [float(v) for v in self.translation_m],
            "residual_rms_m": float(self.residual_rms_m),
            "source": self.source,
            "meta": self.meta,
        }

    @classmethod
    def from_dict(cls, d: dict) -> FrameAlignment:
        r = np.array(d["rotation"], dtype=float)
        if r.shape != (3, 3) or not np.allclose(r @ r.T, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0:
            raise ConfigError("frame alignment: 'rotation' must be a 3x3 rotation matrix")
        t = np.array(d["translation_m"], dtype=float)
        if t.shape != (3,):
            raise ConfigError("frame alignment: 'translation_m' must be 3 numbers")
        return cls(r, t, float(d.get("residual_rms_m", 0.0)), str(d.get("source", "")), dict(d.get("meta", {})))


def fit_alignment(tracker_points, robot_points) -> FrameAlignment:
    """Least-squares rotation and translation with robot = R tracker + t (Kabsch on centred points).

    Take the points with the tracker rigidly on the tool and the TCP orientation constant: the
    unknown mount offset then only shifts t, and R is exact. At least 3 points, not on one line.
    """
    a = np.asarray(tracker_points, dtype=float)
    b = np.asarray(robot_points, dtype=float)
    if a.shape != b.shape or a.ndim != 2 or a.shape[1] != 3 or a.shape[0] < 3:
        raise ConfigError("frame calibration needs at least 3 matching 3-D points")
    ca, cb = a.mean(axis=0), b.mean(axis=0)
    h = (a - ca).T @ (b - cb)
    u, s, vt = np.linalg.svd(h)
    if s[1] < 1e-6 * max(s[0], 1e-12):
        raise ConfigError("frame calibration points are on one line: move along two directions at least")
    d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    t = cb - r @ ca
    res = b - (a @ r.T + t)
    return FrameAlignment(r, t, float(np.sqrt(np.mean(np.sum(res * res, axis=1)))))


@dataclass(frozen=True)
class ArmFeedback:
    """What the path needs from the arm (the driver's status)."""

    q_rad: np.ndarray
    tcp_pose: np.ndarray  # [x,y,z,rx,ry,rz] of the TCP in base
    safety_status_bits: int = 1
    ok: bool = True  # connected, script running, no stop pending

    @classmethod
    def from_status(cls, st) -> ArmFeedback | None:
        """From the UR driver's ArmStatus. ok needs the driver to follow targets: after any stop it
        waits for resume(), so re-engaging is driver.resume(), then (once ok) path.engage()."""
        if st.q_rad is None or st.tcp_pose is None:
            return None
        ok = bool(st.ok) and not bool(st.needs_resume)
        return cls(np.asarray(st.q_rad), np.asarray(st.tcp_pose), int(st.safety_status_bits), ok)


@dataclass(frozen=True)
class ArmCommand:
    """One step's output. moving: follow q_rad (else hold; q_rad is then where to hold)."""

    q_rad: np.ndarray
    tcp_pose: np.ndarray
    moving: bool
    state: str
    reason: str = ""


class ArmPath:
    """See the module docstring."""

    def __init__(self, config: ArmPathConfig | None = None, alignment: FrameAlignment | None = None):
        self.cfg = config or ArmPathConfig()
        self.cfg.validate()
        self.alignment = alignment or FrameAlignment()
        self.force = ForceLimit(self.cfg.limits)
        self.state = "disengaged"
        self.reason = "not engaged"
        self.force_stop: tuple[str, float] | None = None
        self._anchor_track: np.ndarray | None = None
        self._anchor_tcp: np.ndarray | None = None
        self._filtered: np.ndarray | None = None
        self._last_t: np.ndarray | None = None  # last commanded TCP (4x4)
        self._last_q: np.ndarray | None = None
        self._last_now: float | None = None

    # -- clutch ---------------------------------------------------------------------------
    def engage(self, now_s: float, arm: ArmFeedback | None, sample) -> tuple[bool, str]:
        """Close the clutch: (True, '') or (False, why not)."""
        if arm is None:
            return False, "no arm state yet"
        if arm.safety_status_bits & PROTECTIVE_OR_ESTOP_BITS:
            return False, "the arm is in a protective or emergency stop: unlock it first"
        if not arm.ok:
            return False, "the arm is not ready (connecting, lost or its script is not running)"
        if not self._fresh(now_s, sample):
            return False, "the tracker is stale or not tracking"
        t_tcp = kin.pose_to_matrix(arm.tcp_pose)
        if not in_box(t_tcp[:3, 3], self.cfg.limits):
            return False, "the TCP is outside the workspace box: move the arm into it first"
        self.force_stop = None
        self._anchor(sample, t_tcp)
        self._last_t = t_tcp
        self._last_q = np.asarray(arm.q_rad, dtype=float).copy()
        self._last_now = now_s
        self.state, self.reason = "engaged", ""
        return True, ""

    def disengage(self, reason: str = "clutch released") -> None:
        if self.state != "force_stop":
            self.state = "disengaged"
        self.reason = reason

    def note_force(self, wrench_ft, t_s: float, tcp_force=None) -> str | None:
        """Check a compensated FT300 wrench (and the UR's TCP force); over the limit the path stops
        at once and stays stopped until engage()."""
        why = self.force.check(wrench_ft, tcp_force, t_s)
        if why is not None and self.state != "force_stop":
            self.force_stop = (why, t_s)
            self.state, self.reason = "force_stop", why
        return why

    # -- one step ---------------------------------------------------------------------------
    def _fresh(self, now_s: float, sample) -> bool:
        return (
            sample is not None
            and bool(getattr(sample, "valid", True))
            and now_s - float(sample.t_s) <= self.cfg.tracker_stale_s
            and now_s >= float(sample.t_s) - 1.0  # a sample from the future is a clock error: not fresh
        )

    def _anchor(self, sample, t_tcp: np.ndarray) -> None:
        self._anchor_track = self.alignment.apply(sample.position_m, sample.quat_wxyz)
        self._anchor_tcp = t_tcp.copy()
        self._filtered = t_tcp.copy()

    def _hold(self, arm: ArmFeedback | None, reason: str) -> ArmCommand:
        if self._last_q is not None and self.state in ("engaged", "stale", "force_stop"):
            q, t = self._last_q, self._last_t
        elif arm is not None:
            q, t = np.asarray(arm.q_rad, dtype=float), kin.pose_to_matrix(arm.tcp_pose)
        else:
            q, t = np.full(6, np.nan), np.full((4, 4), np.nan)
        return ArmCommand(
            q.copy(), kin.matrix_to_pose(t) if np.all(np.isfinite(t)) else np.full(6, np.nan), False, self.state, reason
        )

    def step(self, now_s: float, sample, arm: ArmFeedback | None) -> ArmCommand:
        if arm is not None and (arm.safety_status_bits & PROTECTIVE_OR_ESTOP_BITS or not arm.ok):
            if self.state in ("engaged", "stale"):
                self.state = "paused"
                self.reason = (
                    "protective or emergency stop: unlock it, then re-engage"
                    if arm.safety_status_bits & PROTECTIVE_OR_ESTOP_BITS
                    else "the arm is not ready: re-engage when it is"
                )
            return self._hold(arm, self.reason)
        if self.state not in ("engaged", "stale"):
            return self._hold(arm, self.reason)
        if not self._fresh(now_s, sample):
            self.state = "stale"
            self.reason = "tracker stale: holding"
            self._last_now = now_s
            return self._hold(arm, self.reason)
        if self.state == "stale":
            # Fresh again: continue from where the arm is commanded, not from where the hand went.
            self._anchor(sample, self._last_t)
            self.state, self.reason = "engaged", ""
        dt = now_s - (self._last_now if self._last_now is not None else now_s)
        self._last_now = now_s
        if dt <= 0.0:
            return ArmCommand(self._last_q.copy(), kin.matrix_to_pose(self._last_t), True, self.state)
        target = self._target(sample)
        self._filtered = self._lowpass(self._filtered, target, dt)
        q, t = self._limited(self._filtered, dt)
        self._last_q, self._last_t = q, t
        return ArmCommand(q.copy(), kin.matrix_to_pose(t), True, self.state)

    def _target(self, sample) -> np.ndarray:
        a = self.alignment.apply(sample.position_m, sample.quat_wxyz)
        a0, t0 = self._anchor_track, self._anchor_tcp
        out = np.eye(4)
        out[:3, 3] = t0[:3, 3] + self.cfg.translation_scale * (a[:3, 3] - a0[:3, 3])
        out[:3, :3] = (a[:3, :3] @ a0[:3, :3].T) @ t0[:3, :3] if self.cfg.follow_rotation else t0[:3, :3]
        return out

    def _lowpass(self, prev: np.ndarray, target: np.ndarray, dt: float) -> np.ndarray:
        alpha = 1.0 - math.exp(-2.0 * math.pi * self.cfg.filter_cutoff_hz * dt)
        out = np.eye(4)
        out[:3, 3] = prev[:3, 3] + alpha * (target[:3, 3] - prev[:3, 3])
        rv = kin.matrix_to_rotvec(prev[:3, :3].T @ target[:3, :3])
        out[:3, :3] = prev[:3, :3] @ kin.rotvec_to_matrix(alpha * rv)
        return out

    def _limited(self, desired: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """Box/speed-limited TCP, IK, joint checks; a step that fails is retried shorter, else held."""
        lim = self.cfg.limits
        prev_t, prev_q = self._last_t, self._last_q
        step_t = limit_tcp(prev_t, desired, dt, lim)
        why = ""
        for frac in (1.0, 0.5, 0.25, 0.125):
            cand = _interp(prev_t, step_t, frac)
            try:
                q = kin.ik(
                    cand, prev_q, tcp_offset=self.cfg.tcp_offset, limits=self.cfg.joint_limits, config=self.cfg.ik
                )
            except kin.IKError as exc:
                why = str(exc)
                continue
            why = joint_step_ok(prev_q, q, dt, lim, self.cfg.joint_limits) or ""
            if why:
                continue
            got = kin.pose_to_matrix(kin.fk_pose(q, self.cfg.tcp_offset))
            if tcp_step_ok(prev_t, got, dt, lim):
                self.reason = "" if frac == 1.0 else "step shortened (joint speed)"
                return q, got
            why = "FK check failed"
        self.reason = f"holding: {why}"
        return prev_q.copy(), prev_t.copy()


def _interp(a: np.ndarray, b: np.ndarray, u: float) -> np.ndarray:
    if u >= 1.0:
        return b
    out = np.eye(4)
    out[:3, 3] = a[:3, 3] + u * (b[:3, 3] - a[:3, 3])
    out[:3, :3] = a[:3, :3] @ kin.rotvec_to_matrix(u * kin.matrix_to_rotvec(a[:3, :3].T @ b[:3, :3]))
    return out


def load_arm_config(path: str | None):
    """(URDriverConfig, ArmPathConfig) from one JSON/TOML file:
    {"tcp_offset": [x, y, z, rx, ry, rz], "driver": {...}, "path": {"limits": {...}, ...}}.
    The top-level tcp_offset (m, rotation vector, in the flange frame) is the TCP of both."""
    from glovity.config import from_mapping, load_file
    from glovity.devices.arm.driver import URDriverConfig

    if path is None:
        return URDriverConfig(), ArmPathConfig()
    data = dict(load_file(path))
    unknown = sorted(set(data) - {"tcp_offset", "driver", "path"})
    if unknown:
        raise ConfigError(f"{path}: unknown section {unknown[0]!r} (valid: tcp_offset, driver, path)")
    tcp = data.get("tcp_offset")
    drv, pa = dict(data.get("driver", {})), dict(data.get("path", {}))
    if tcp is not None:
        drv["tcp_offset"] = tcp
        pa["tcp_offset"] = tcp
    try:
        return from_mapping(URDriverConfig, drv, "driver"), from_mapping(ArmPathConfig, pa, "path")
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from exc
