"""Limits of the arm path, pure: workspace box, TCP speed and per-step change, joint speed and range,
and the force limit. No clocks: every time is passed in.

Order in the arm path: target TCP -> clamp into the box -> limit the step (speed * dt, and a per-step
cap that holds even when the time stamps are wrong) -> IK nearest the last joints -> joint range and
joint speed (a too-fast joint step is retried at 1/2, 1/4, 1/8 of the TCP step, else held) ->
verify the result by FK (inside the box, within the speed) or hold. Since the box is convex and the
last command is inside it, every accepted command is inside it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from glovity.devices.arm import kinematics as kin
from glovity.errors import ConfigError


@dataclass
class ArmLimitsConfig:
    """Limits of the teleoperated TCP (base frame; set the box for your cell).

    box_lower_m / box_upper_m:  workspace box of the TCP position (m)
    tcp_speed_max_m_s:          TCP translation speed limit (m/s)
    tcp_step_max_m:             largest TCP translation per path step, whatever dt says (m)
    tcp_rot_speed_max_rad_s:    TCP rotation speed limit (rad/s)
    tcp_rot_step_max_rad:       largest TCP rotation per path step (rad)
    joint_speed_max_rad_s:      joint speed limit of the commanded joints (rad/s)
    force_limit_n:              |F| of the compensated FT300 wrench that stops the arm (N)
    torque_limit_nm:            |T| of the compensated FT300 wrench that stops the arm (N m)
    tcp_force_limit_n:          |F| of the UR's own actual_TCP_force that stops the arm (N): a second, coarser
                                source (the built-in sensor carries payload and model errors)
    """

    box_lower_m: tuple[float, float, float] = (-0.70, -0.70, 0.0)
    box_upper_m: tuple[float, float, float] = (0.70, 0.70, 0.80)
    tcp_speed_max_m_s: float = 0.25
    tcp_step_max_m: float = 0.005
    tcp_rot_speed_max_rad_s: float = 1.0
    tcp_rot_step_max_rad: float = 0.02
    joint_speed_max_rad_s: float = 1.0
    force_limit_n: float = 30.0
    torque_limit_nm: float = 3.0
    tcp_force_limit_n: float = 80.0

    def validate(self) -> None:
        lo, hi = np.asarray(self.box_lower_m), np.asarray(self.box_upper_m)
        if lo.shape != (3,) or hi.shape != (3,) or np.any(lo >= hi):
            raise ConfigError(f"limits.box_lower_m must be below box_upper_m on x, y and z, got {lo} / {hi}")
        for name in (
            "tcp_speed_max_m_s",
            "tcp_step_max_m",
            "tcp_rot_speed_max_rad_s",
            "tcp_rot_step_max_rad",
            "joint_speed_max_rad_s",
            "force_limit_n",
            "torque_limit_nm",
            "tcp_force_limit_n",
        ):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigError(f"limits.{name}: must be a positive number, got {v!r}")
        if self.tcp_speed_max_m_s > 3.0:
            raise ConfigError(f"limits.tcp_speed_max_m_s: {self.tcp_speed_max_m_s} is above the UR's 3 m/s")
        if self.joint_speed_max_rad_s > 3.14:
            raise ConfigError(f"limits.joint_speed_max_rad_s: {self.joint_speed_max_rad_s} is above the UR5e's 3.14")


def in_box(p, cfg: ArmLimitsConfig, tol_m: float = 1e-9) -> bool:
    p = np.asarray(p, dtype=float)
    return bool(np.all(p >= np.asarray(cfg.box_lower_m) - tol_m) and np.all(p <= np.asarray(cfg.box_upper_m) + tol_m))


def limit_tcp(prev_t: np.ndarray, target_t: np.ndarray, dt_s: float, cfg: ArmLimitsConfig) -> np.ndarray:
    """The TCP pose (4x4) one step from prev_t toward target_t: box, speed and per-step limits applied."""
    out = np.eye(4)
    p0 = prev_t[:3, 3]
    p = np.clip(target_t[:3, 3], cfg.box_lower_m, cfg.box_upper_m)
    dp = p - p0
    step = min(cfg.tcp_step_max_m, cfg.tcp_speed_max_m_s * max(dt_s, 0.0))
    n = float(np.linalg.norm(dp))
    if n > step:
        dp = dp * (step / n) if n > 0 else dp
    out[:3, 3] = p0 + dp
    r0 = prev_t[:3, :3]
    rv = kin.matrix_to_rotvec(r0.T @ target_t[:3, :3])  # in the previous TCP frame
    ang = float(np.linalg.norm(rv))
    rstep = min(cfg.tcp_rot_step_max_rad, cfg.tcp_rot_speed_max_rad_s * max(dt_s, 0.0))
    if ang > rstep:
        rv = rv * (rstep / ang)
    out[:3, :3] = r0 @ kin.rotvec_to_matrix(rv)
    return out


def tcp_step_ok(prev_t: np.ndarray, new_t: np.ndarray, dt_s: float, cfg: ArmLimitsConfig, tol: float = 1e-7) -> bool:
    """The check every command passes: inside the box, translation and rotation within the limits."""
    if not in_box(new_t[:3, 3], cfg):
        return False
    dp = float(np.linalg.norm(new_t[:3, 3] - prev_t[:3, 3]))
    if dp > min(cfg.tcp_step_max_m, cfg.tcp_speed_max_m_s * max(dt_s, 0.0)) + tol:
        return False
    c = (np.trace(prev_t[:3, :3].T @ new_t[:3, :3]) - 1.0) / 2.0
    ang = math.acos(max(-1.0, min(1.0, c)))
    return ang <= min(cfg.tcp_rot_step_max_rad, cfg.tcp_rot_speed_max_rad_s * max(dt_s, 0.0)) + 1e-6


def joint_step_ok(q_prev, q_new, dt_s: float, cfg: ArmLimitsConfig, limits: kin.JointLimits) -> str | None:
    """None, or why the joint step is refused (range, speed)."""
    q_new = np.asarray(q_new, dtype=float)
    bad = limits.violations(q_new)
    if bad:
        return f"joint {bad[0] + 1} outside its range"
    v = float(np.max(np.abs(q_new - np.asarray(q_prev, dtype=float)))) / max(dt_s, 1e-9)
    if v > cfg.joint_speed_max_rad_s * (1 + 1e-9):
        return f"joint speed {v:.2f} rad/s above {cfg.joint_speed_max_rad_s:g}"
    return None


@dataclass
class ForceLimit:
    """The force limit (ForceGuard of the UR driver): stateless, so several threads may call it."""

    cfg: ArmLimitsConfig

    def check(self, wrench_ft, tcp_force, t_s: float) -> str | None:
        """The reason to stop, or None. wrench_ft: compensated FT300 [fx,fy,fz,tx,ty,tz] (N, N m);
        tcp_force: the UR's actual_TCP_force. A wrench that is not finite stops the arm too."""
        c = self.cfg
        if wrench_ft is not None:
            w = np.asarray(wrench_ft, dtype=float).reshape(6)
            if not np.all(np.isfinite(w)):
                return "FT300 wrench is not finite"
            f, t = float(np.linalg.norm(w[:3])), float(np.linalg.norm(w[3:]))
            if f > c.force_limit_n:
                return f"FT300 force {f:.1f} N above the limit {c.force_limit_n:g} N"
            if t > c.torque_limit_nm:
                return f"FT300 torque {t:.2f} N m above the limit {c.torque_limit_nm:g} N m"
        if tcp_force is not None:
            w = np.asarray(tcp_force, dtype=float).reshape(6)
            f = float(np.linalg.norm(w[:3]))
            if not math.isfinite(f):
                return "UR TCP force is not finite"
            if f > c.tcp_force_limit_n:
                return f"UR TCP force {f:.1f} N above the limit {c.tcp_force_limit_n:g} N"
        return None
