"""Joint command ramp: a rate limiter that never jumps and never overshoots a still target.

Per joint, the velocity goes toward  v_ff + sign(e) * min(sqrt(2 a |e|), kp |e|)  (e = target - command,
v_ff the target's own velocity), clipped to +-v_max and changed by at most a * dt per step. The
square-root term is the braking curve (the command can always stop at the target at deceleration a);
kp sets how fast a small remaining error closes (time constant 1/kp). Pure.
"""

from __future__ import annotations

import numpy as np


def ramp_step(q, qd, q_des, v_ff, dt: float, v_max, a_max, kp: float = 30.0) -> tuple[np.ndarray, np.ndarray]:
    """One step of the command (q, qd) toward q_des; returns the new (q, qd)."""
    q = np.asarray(q, dtype=float)
    qd = np.asarray(qd, dtype=float)
    e = np.asarray(q_des, dtype=float) - q
    v_max = np.broadcast_to(np.asarray(v_max, dtype=float), q.shape)
    a_max = np.broadcast_to(np.asarray(a_max, dtype=float), q.shape)
    ae = np.abs(e)
    v_fb = np.sign(e) * np.minimum(np.sqrt(2.0 * a_max * ae), kp * ae)
    v_des = np.clip(np.asarray(v_ff, dtype=float) + v_fb, -v_max, v_max)
    qd_new = qd + np.clip(v_des - qd, -a_max * dt, a_max * dt)
    return q + qd_new * dt, qd_new
