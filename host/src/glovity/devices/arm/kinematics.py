"""UR5e forward kinematics from the standard DH table, and pose conversions.

Frames follow the UR controller: poses are the flange (or TCP) in the robot's
*base* frame, as `getActualTCPPose` reports them, which is the plain product of
the DH transforms below (ROS's `base_link` is this frame turned 180 deg about z).
Poses are [x, y, z, rx, ry, rz]: metres and a rotation vector (axis * angle, rad).

Pure numpy: no I/O, no clocks. The closed-form inverse lives beside it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class DH:
    """Standard Denavit-Hartenberg parameters of one joint (UR convention: `a` is Wikipedia's `r`)."""

    a_m: float
    d_m: float
    alpha_rad: float


# UR5e, from Universal Robots' published DH table (also in UR-KIN's UR5e_PARAMS).
UR5E_DH: tuple[DH, ...] = (
    DH(0.0, 0.1625, np.pi / 2),
    DH(-0.425, 0.0, 0.0),
    DH(-0.3922, 0.0, 0.0),
    DH(0.0, 0.1333, np.pi / 2),
    DH(0.0, 0.0997, -np.pi / 2),
    DH(0.0, 0.0996, 0.0),
)


def dh_transform(theta_rad: float, p: DH) -> np.ndarray:
    """Rz(theta) Tz(d) Tx(a) Rx(alpha) as a 4x4 homogeneous matrix."""
    ct, st = np.cos(theta_rad), np.sin(theta_rad)
    ca, sa = np.cos(p.alpha_rad), np.sin(p.alpha_rad)
    return np.array(
        [
            [ct, -st * ca, st * sa, p.a_m * ct],
            [st, ct * ca, -ct * sa, p.a_m * st],
            [0.0, sa, ca, p.d_m],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def joint_frames(q_rad, dh: tuple[DH, ...] = UR5E_DH) -> list[np.ndarray]:
    """Base-frame pose of every joint frame after each joint: [T_01, T_02, ..., T_06]."""
    q = np.asarray(q_rad, dtype=float).reshape(6)
    out = []
    t = np.eye(4)
    for qi, p in zip(q, dh):
        t = t @ dh_transform(qi, p)
        out.append(t)
    return out


def fk(q_rad, tcp_offset=None, dh: tuple[DH, ...] = UR5E_DH) -> np.ndarray:
    """4x4 pose of the flange (or, with `tcp_offset` [x,y,z,rx,ry,rz] in the flange frame, the TCP) in base."""
    t = joint_frames(q_rad, dh)[-1]
    if tcp_offset is not None:
        t = t @ pose_to_matrix(tcp_offset)
    return t


def rotvec_to_matrix(rv) -> np.ndarray:
    """Rotation vector (axis * angle) -> 3x3 rotation matrix (Rodrigues)."""
    rv = np.asarray(rv, dtype=float).reshape(3)
    theta = float(np.linalg.norm(rv))
    if theta < 1e-12:
        k = np.array([[0.0, -rv[2], rv[1]], [rv[2], 0.0, -rv[0]], [-rv[1], rv[0], 0.0]])
        return np.eye(3) + k  # first order: exact enough below 1e-12 rad
    k = rv / theta
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + np.sin(theta) * kx + (1.0 - np.cos(theta)) * (kx @ kx)


def matrix_to_rotvec(r) -> np.ndarray:
    """3x3 rotation matrix -> rotation vector with angle in [0, pi]; stable near 0 and near pi."""
    r = np.asarray(r, dtype=float)
    cos_t = np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0)
    theta = float(np.arccos(cos_t))
    if theta < 1e-9:
        return 0.5 * np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    if np.pi - theta < 1e-6:
        # Near pi the antisymmetric part vanishes: take the axis from the symmetric part.
        m = (r + np.eye(3)) / 2.0
        i = int(np.argmax(np.diag(m)))
        axis = m[:, i] / np.sqrt(max(m[i, i], 1e-300))
        return axis / np.linalg.norm(axis) * theta
    w = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    return w / (2.0 * np.sin(theta)) * theta


def pose_to_matrix(pose) -> np.ndarray:
    """[x, y, z, rx, ry, rz] -> 4x4."""
    p = np.asarray(pose, dtype=float).reshape(6)
    t = np.eye(4)
    t[:3, :3] = rotvec_to_matrix(p[3:])
    t[:3, 3] = p[:3]
    return t


def matrix_to_pose(t) -> np.ndarray:
    """4x4 -> [x, y, z, rx, ry, rz]."""
    t = np.asarray(t, dtype=float)
    return np.concatenate([t[:3, 3], matrix_to_rotvec(t[:3, :3])])
