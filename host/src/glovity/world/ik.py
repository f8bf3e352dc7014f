"""A small numeric IK on `kinematics.fk` (damped least squares), for scripted trajectories.

The UR5e's closed-form IK (all 8 branches) is the arm path's; this one only follows a smooth path
from a nearby seed, which is what a scripted trajectory in the world needs. Pure numpy.
"""

from __future__ import annotations

import numpy as np

from glovity.devices.arm.kinematics import fk, joint_frames, matrix_to_rotvec, pose_to_matrix
from glovity.errors import GlovityError


class IKError(GlovityError, ValueError):
    """The target was not reached from the seed (out of reach, or too far along a singular path)."""


def jacobian(q_rad, tcp_offset=None) -> np.ndarray:
    """6x6 geometric Jacobian [v; w] of the TCP in the base frame."""
    frames = joint_frames(q_rad)
    tcp = fk(q_rad, tcp_offset)[:3, 3]
    j = np.zeros((6, 6))
    prev = np.eye(4)
    for i in range(6):
        z = prev[:3, 2]
        j[:3, i] = np.cross(z, tcp - prev[:3, 3])
        j[3:, i] = z
        prev = frames[i]
    return j


def pose_error(t_target: np.ndarray, t_now: np.ndarray) -> np.ndarray:
    """[dp; rotvec(R_target R_now^T)] in the base frame."""
    dp = t_target[:3, 3] - t_now[:3, 3]
    dr = matrix_to_rotvec(t_target[:3, :3] @ t_now[:3, :3].T)
    return np.concatenate([dp, dr])


def solve(
    target,
    q_seed,
    tcp_offset=None,
    tol_m: float = 1e-7,
    tol_rad: float = 1e-7,
    max_iter: int = 100,
    damping: float = 1e-3,
    max_step_rad: float = 0.3,
) -> np.ndarray:
    """Joints that put the TCP at `target` (4x4, or [x, y, z, rx, ry, rz]), starting from q_seed."""
    t_target = np.asarray(target, dtype=float)
    if t_target.shape != (4, 4):
        t_target = pose_to_matrix(t_target)
    q = np.asarray(q_seed, dtype=float).reshape(6).copy()
    err = np.full(6, np.inf)
    for _ in range(max_iter):
        err = pose_error(t_target, fk(q, tcp_offset))
        if np.linalg.norm(err[:3]) < tol_m and np.linalg.norm(err[3:]) < tol_rad:
            return q
        j = jacobian(q, tcp_offset)
        dq = j.T @ np.linalg.solve(j @ j.T + damping**2 * np.eye(6), err)
        n = np.linalg.norm(dq)
        if n > max_step_rad:
            dq *= max_step_rad / n
        q = q + dq
    raise IKError(
        f"numeric IK did not converge from the seed: position error {np.linalg.norm(err[:3]) * 1000:.2f} mm, "
        f"orientation error {np.degrees(np.linalg.norm(err[3:])):.3f} deg; the pose may be out of reach"
    )
