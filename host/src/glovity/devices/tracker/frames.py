"""Pose and frame helpers for the tracker sources (pure numpy).

Quaternions are unit (w, x, y, z). OpenVR's tracking space is right-handed, +Y up, +X right,
-Z forward (away from the user), metres. The arm path works z-up: `OPENVR_TO_ZUP` maps OpenVR
axes to a right-handed z-up frame with +X forward (OpenVR -Z), +Y left (OpenVR -X), +Z up
(OpenVR +Y), the ROS REP-103 convention. It is only the axis convention: the calibration from
tracker space to the robot base (a rotation about z and an offset, saved by the arm path) comes
on top.
"""

from __future__ import annotations

import numpy as np

# rows: the z-up frame's axes expressed in OpenVR axes
OPENVR_TO_ZUP = np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


def quat_to_matrix(q_wxyz) -> np.ndarray:
    w, x, y, z = (float(v) for v in np.asarray(q_wxyz, dtype=float) / np.linalg.norm(q_wxyz))
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quat(r) -> np.ndarray:
    """3x3 rotation -> unit quaternion (w, x, y, z) with w >= 0 (Shepperd's method, stable everywhere)."""
    r = np.asarray(r, dtype=float)
    t = np.trace(r)
    if t > 0:
        s = np.sqrt(t + 1.0) * 2
        q = [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = np.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2]) * 2
        q = [(r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s]
    elif r[1, 1] > r[2, 2]:
        s = np.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2]) * 2
        q = [(r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s]
    else:
        s = np.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1]) * 2
        q = [(r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return -q if q[0] < 0 else q


def pose_matrix(position_m, quat_wxyz) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = quat_to_matrix(quat_wxyz)
    t[:3, 3] = np.asarray(position_m, dtype=float).reshape(3)
    return t


def openvr_to_zup(position_m, quat_wxyz) -> tuple[np.ndarray, np.ndarray]:
    """A pose in OpenVR tracking space -> the same pose in the z-up frame (position and orientation).

    The tracked body's own axes are kept: only the space it is expressed in changes
    (R_zup = C R_openvr, p_zup = C p_openvr with C = OPENVR_TO_ZUP).
    """
    c = OPENVR_TO_ZUP
    p = c @ np.asarray(position_m, dtype=float).reshape(3)
    r = c @ quat_to_matrix(quat_wxyz)
    return p, matrix_to_quat(r)


def sample_to_zup(sample):
    """PoseSample in OpenVR space -> PoseSample in the z-up frame (same time, validity and seq)."""
    from dataclasses import replace

    p, q = openvr_to_zup(sample.position_m, sample.quat_wxyz)
    return replace(sample, position_m=p, quat_wxyz=q)
