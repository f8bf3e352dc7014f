"""Motion generators of the UR controller twin: how the controller's joint reference moves.

Each generator advances the reference (q, qd) by one controller period and says when it is done.
The controller then limits joint speed and acceleration and hands the reference to the backend.

servoj filter (what `lookahead_time` and `gain` do here; UR does not publish its filter):
  1. the target velocity v is the change of the servo target divided by the controller time since
     its previous change, smoothed over 20 ms (the script samples the registers once a period, so
     a client's jitter arrives as one or two steps per period); zero once the target has not
     changed for two servo times or 20 ms, whichever is longer (the client stopped streaming);
  2. lookahead: the smoothed target s follows the projected target q_t + v * T through a first-order
     lag of time constant T = lookahead_time. At constant target velocity the projection cancels
     the lag exactly, so s = q_t (no tracking error on ramps); steps and noise are smoothed over ~T;
  3. gain: the reference's deviation from s decays as exp(-gain * t) (gain in 1/s: 300 -> 3.3 ms);
  4. the joint speed and acceleration limits clip the result.
Larger lookahead = smoother and slower to react to a change of direction; larger gain = stiffer.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from glovity.devices.arm import kinematics as kin

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class DynLimits:
    """Per-joint speed (rad/s) and acceleration (rad/s^2) limits of the controller."""

    speed_rad_s: np.ndarray
    acc_rad_s2: np.ndarray


def limit_step(q, qd, qd_des, dt, lim: DynLimits) -> tuple[np.ndarray, np.ndarray]:
    """Clip a desired joint velocity to the speed and acceleration limits, integrate one period."""
    qd_new = np.clip(qd_des, -lim.speed_rad_s, lim.speed_rad_s)
    dv = np.clip(qd_new - qd, -lim.acc_rad_s2 * dt, lim.acc_rad_s2 * dt)
    qd_new = qd + dv
    return q + qd_new * dt, qd_new


class Motion:
    """Base: `step` returns the new (q, qd); `done` once the motion has finished."""

    name = "motion"
    done = False
    error: str | None = None

    def step(self, q, qd, dt, lim: DynLimits, ctx) -> tuple[np.ndarray, np.ndarray]:  # pragma: no cover
        raise NotImplementedError


class Hold(Motion):
    name = "hold"

    def step(self, q, qd, dt, lim, ctx):
        return q, np.zeros(6)


class Stop(Motion):
    """stopj(a) (joint deceleration of the leading axis) or stopl(a) (TCP deceleration, m/s^2)."""

    def __init__(self, decel: float, tool: bool = False):
        self.decel = max(float(decel), 1e-3)
        self.tool = tool
        self.name = "stopl" if tool else "stopj"

    def step(self, q, qd, dt, lim, ctx):
        if self.tool:
            v = float(np.linalg.norm(ctx.tcp_jacobian(q)[:3] @ qd))
            k = 0.0 if v <= self.decel * dt else (v - self.decel * dt) / v
            if v < 1e-9:
                k = 0.0
        else:
            m = float(np.max(np.abs(qd)))
            k = 0.0 if m <= self.decel * dt else (m - self.decel * dt) / m
        qd_new = qd * k
        if k == 0.0:
            self.done = True
        return q + qd_new * dt, qd_new


VELOCITY_SMOOTHING_S = 0.02
SERVO_STREAM_GAP_S = 0.02


class Servo(Motion):
    """servoj / servol target tracking (see the module docstring for the filter)."""

    name = "servoj"

    def __init__(self, q, now_s: float):
        self.target = np.array(q, dtype=float)
        self.smoothed = self.target.copy()
        self.v_target = np.zeros(6)
        self.t_change = now_s
        self.servo_time_s = 0.002
        self.lookahead_s = 0.1
        self.gain = 300.0

    def set_target(self, q, servo_time_s, lookahead_s, gain, now_s: float) -> None:
        q = np.asarray(q, dtype=float)
        if not np.array_equal(q, self.target):
            elapsed = max(now_s - self.t_change, 1e-4)
            # The script samples the registers once a period, so a client's jitter shows up as one
            # or two servo steps per period: smooth the velocity estimate over VELOCITY_SMOOTHING_S.
            beta = 1.0 - math.exp(-elapsed / VELOCITY_SMOOTHING_S)
            self.v_target = self.v_target + beta * ((q - self.target) / elapsed - self.v_target)
            self.t_change = now_s
            self.target = q.copy()
        self.servo_time_s = max(float(servo_time_s), 1e-4)
        self.lookahead_s = min(max(float(lookahead_s), 0.03), 0.2)
        self.gain = min(max(float(gain), 100.0), 2000.0)

    def step(self, q, qd, dt, lim, ctx):
        # The client stopped streaming (not merely one late packet, or a burst of catch-up periods).
        if ctx.now_s - self.t_change > max(2.0 * self.servo_time_s, SERVO_STREAM_GAP_S):
            self.v_target = np.zeros(6)
        tau = self.lookahead_s
        alpha = 1.0 - math.exp(-dt / tau)
        s_new = self.smoothed + alpha * (self.target + self.v_target * tau - self.smoothed)
        q_des = s_new + (q - self.smoothed) * math.exp(-self.gain * dt)
        self.smoothed = s_new
        return limit_step(q, qd, (q_des - q) / dt, dt, lim)


class SpeedJ(Motion):
    """speedj(qd, a): accelerate the joint velocity toward qd (leading axis at a)."""

    name = "speedj"

    def __init__(self, qd_target, acc):
        self.set(qd_target, acc)

    def set(self, qd_target, acc) -> None:
        self.qd_target = np.array(qd_target, dtype=float)
        self.acc = max(float(acc), 1e-3)

    def step(self, q, qd, dt, lim, ctx):
        d = self.qd_target - qd
        m = float(np.max(np.abs(d)))
        if m > self.acc * dt:
            d = d * (self.acc * dt / m)
        return limit_step(q, qd, qd + d, dt, lim)


class SpeedL(Motion):
    """speedl(xd, a): accelerate the TCP velocity [v; w] (base frame) toward xd at a."""

    name = "speedl"

    def __init__(self, xd_target, acc):
        self.v_cmd = np.zeros(6)
        self.set(xd_target, acc)

    def set(self, xd_target, acc) -> None:
        self.xd_target = np.array(xd_target, dtype=float)
        self.acc = max(float(acc), 1e-3)

    def step(self, q, qd, dt, lim, ctx):
        d = self.xd_target - self.v_cmd
        m = float(np.max(np.abs(d)))
        if m > self.acc * dt:
            d = d * (self.acc * dt / m)
        self.v_cmd = self.v_cmd + d
        j = ctx.tcp_jacobian(q)
        # damped least squares: bounded joint speeds through singularities
        qd_des = j.T @ np.linalg.solve(j @ j.T + 1e-4 * np.eye(6), self.v_cmd)
        scale = min(1.0, float(np.min(lim.speed_rad_s / np.maximum(np.abs(qd_des), 1e-12))))
        return limit_step(q, qd, qd_des * scale, dt, lim)


def _trapezoid(dist: float, v: float, a: float) -> tuple[float, float, float]:
    """(accel time, peak speed, total time) of a rest-to-rest profile over `dist`."""
    v, a = max(v, 1e-6), max(a, 1e-6)
    if dist <= v * v / a:
        t_acc = math.sqrt(dist / a)
        return t_acc, a * t_acc, 2.0 * t_acc
    return v / a, v, dist / v + v / a


def _profile(t: float, dist: float, prof) -> tuple[float, float]:
    """(distance, speed) at time t."""
    t_acc, vp, total = prof
    a = vp / t_acc if t_acc > 0 else 0.0
    if t >= total:
        return dist, 0.0
    if t < t_acc:
        return 0.5 * a * t * t, a * t
    if t > total - t_acc:
        r = total - t
        return dist - 0.5 * a * r * r, a * r
    return 0.5 * a * t_acc * t_acc + vp * (t - t_acc), vp


class MoveJ(Motion):
    """movej(q, a, v): synchronised trapezoid in joint space, leading axis at v and a."""

    name = "movej"

    def __init__(self, q_start, q_goal, v, a, lim: DynLimits):
        self.q0 = np.array(q_start, dtype=float)
        self.delta = np.array(q_goal, dtype=float) - self.q0
        self.dist = float(np.max(np.abs(self.delta)))
        v = min(float(v), float(np.min(lim.speed_rad_s)))
        a = min(float(a), float(np.min(lim.acc_rad_s2)))
        self.prof = _trapezoid(self.dist, v, a)
        self.t = 0.0
        self.done = self.dist < 1e-9

    def step(self, q, qd, dt, lim, ctx):
        if self.done:
            return self.q0 + self.delta, np.zeros(6)
        self.t += dt
        s, sd = _profile(self.t, self.dist, self.prof)
        if self.t >= self.prof[2]:
            self.done = True
        u = self.delta / self.dist
        return self.q0 + u * s, u * sd


class MoveL(Motion):
    """movel(pose, a, v): straight line for the TCP (orientation slerped), trapezoid at v and a
    (m/s, m/s^2; a rotation-only move uses them as rad/s and rad/s^2). Joints from IK each period."""

    name = "movel"

    def __init__(self, q_start, pose_goal, v, a, ctx):
        self.q_prev = np.array(q_start, dtype=float)
        t0 = ctx.tcp_matrix(self.q_prev)
        t1 = kin.pose_to_matrix(pose_goal)
        self.p0, self.p1 = t0[:3, 3], t1[:3, 3]
        self.r0 = t0[:3, :3]
        self.rv = kin.matrix_to_rotvec(self.r0.T @ t1[:3, :3])  # rotation from start to goal, in the start frame
        lin = float(np.linalg.norm(self.p1 - self.p0))
        rot = float(np.linalg.norm(self.rv))
        self.dist = lin if lin > 1e-6 else rot
        self.prof = _trapezoid(self.dist, float(v), float(a))
        self.t = 0.0
        self.done = self.dist < 1e-9 and rot < 1e-9

    def pose_at(self, u: float) -> np.ndarray:
        t = np.eye(4)
        t[:3, 3] = self.p0 + (self.p1 - self.p0) * u
        t[:3, :3] = self.r0 @ kin.rotvec_to_matrix(self.rv * u)
        return t

    def step(self, q, qd, dt, lim, ctx):
        if self.done:
            return q, np.zeros(6)
        self.t += dt
        s, _ = _profile(self.t, self.dist, self.prof)
        if self.t >= self.prof[2]:
            self.done = True
        u = 1.0 if self.dist <= 0 else s / self.dist
        try:
            q_new = ctx.ik(self.pose_at(u), q)
        except kin.IKError as exc:
            self.error = f"movel: {exc}"
            self.done = True
            return q, np.zeros(6)
        qd_new = (q_new - q) / dt
        if np.any(np.abs(qd_new) > lim.speed_rad_s * 1.0001):
            self.error = "movel: the straight line needs joint speeds above the limit (too close to a singularity)"
            self.done = True
            return q, np.zeros(6)
        return q_new, qd_new


class PathMotion(Motion):
    """A sequence of movej/movel segments (ur_rtde's moveJ/moveL path, injected into the script).
    Blend radii are not emulated: the arm stops at every waypoint."""

    name = "path"

    def __init__(self, segments, on_progress=None):
        self.segments = list(segments)  # (kind, target, v, a)
        self.index = -1
        self.current: Motion | None = None
        self.on_progress = on_progress
        self.done = not self.segments

    def step(self, q, qd, dt, lim, ctx):
        if self.current is None or self.current.done:
            if self.current is not None and self.current.error:
                self.error, self.done = self.current.error, True
                return q, np.zeros(6)
            self.index += 1
            if self.index >= len(self.segments):
                self.done = True
                return q, np.zeros(6)
            if self.on_progress:
                self.on_progress(self.index)
            kind, target, v, a = self.segments[self.index]
            if kind == "movej":
                self.current = MoveJ(q, target, v, a, lim)
            else:
                self.current = MoveL(q, target, v, a, ctx)
        return self.current.step(q, qd, dt, lim, ctx)
