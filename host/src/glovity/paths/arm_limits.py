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

from glovity.config import bounded, check_fields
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

    box_lower_m: tuple[float, float, float] = bounded((-0.70, -0.70, 0.0), -2.0, 2.0, "m")
    box_upper_m: tuple[float, float, float] = bounded((0.70, 0.70, 0.80), -2.0, 2.0, "m")
    tcp_speed_max_m_s: float = bounded(0.25, 0.001, 3.0, "m/s")
    tcp_step_max_m: float = bounded(0.005, 0.0001, 0.1, "m")
    tcp_rot_speed_max_rad_s: float = bounded(1.0, 0.001, 6.0, "rad/s")
    tcp_rot_step_max_rad: float = bounded(0.02, 0.0001, 0.5, "rad")
    joint_speed_max_rad_s: float = bounded(1.0, 0.001, 3.14, "rad/s")
    force_limit_n: float = bounded(30.0, 0.1, 500.0, "N")
    torque_limit_nm: float = bounded(3.0, 0.01, 50.0, "N m")
    tcp_force_limit_n: float = bounded(80.0, 0.1, 500.0, "N")

    def validate(self) -> None:
        check_fields(self, "limits")
        lo, hi = np.asarray(self.box_lower_m), np.asarray(self.box_upper_m)
        if lo.shape != (3,) or hi.shape != (3,) or np.any(lo >= hi):
            raise ConfigError(f"limits.box_lower_m must be below box_upper_m on x, y and z, got {lo} / {hi}")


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
