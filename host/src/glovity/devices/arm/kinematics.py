"""UR5e forward kinematics from the standard DH table, and pose conversions.

Frames follow the UR controller: poses are the flange (or TCP) in the robot's
*base* frame, as `getActualTCPPose` reports them, which is the plain product of
the DH transforms below (ROS's `base_link` is this frame turned 180 deg about z).
Poses are [x, y, z, rx, ry, rz]: metres and a rotation vector (axis * angle, rad).

Pure numpy: no I/O, no clocks. The closed-form inverse lives beside it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from glovity.errors import GlovityError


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
    """Rotation vector (axis * angle) -> 3x3 rotation matrix (Rodrigues).

    Through the scalar `_rv_to_rows` (as `matrix_to_rotvec` through `_rows_to_rv`): the arm path calls
    both several times per tracker pose (100 Hz), and numpy's per-call overhead on 3-vectors cost ~4x the
    arithmetic."""
    x, y, z = (float(v) for v in np.asarray(rv, dtype=float).reshape(3))
    return np.array(_rv_to_rows(x, y, z)).reshape(3, 3)


def matrix_to_rotvec(r) -> np.ndarray:
    """3x3 rotation matrix -> rotation vector with angle in [0, pi]; stable near 0 and near pi."""
    return np.array(_rows_to_rv(*np.asarray(r, dtype=float).reshape(9).tolist()))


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


def quat_to_matrix(q_wxyz) -> np.ndarray:
    w, x, y, z = (float(v) for v in q_wxyz)
    n = math.sqrt(w * w + x * x + y * y + z * z) or 1.0
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quat(r) -> np.ndarray:
    """3x3 rotation -> unit quaternion (w, x, y, z), w >= 0."""
    rv = matrix_to_rotvec(r)
    ang = float(np.linalg.norm(rv))
    if ang < 1e-12:
        return np.array([1.0, 0.0, 0.0, 0.0])
    axis = rv / ang
    return np.concatenate([[math.cos(ang / 2)], axis * math.sin(ang / 2)])


# -- closed-form inverse kinematics ------------------------------------------------
#
# The UR arm has three parallel axes (joints 2-4) and a spherical-like wrist offset, so the
# inverse splits into: the shoulder angle q1 from the wrist centre (two branches), the wrist
# angle q5 from the flange position (two branches), q6 from the orientation, and a planar
# two-link problem for q2, q3 (two elbow branches), with q4 closing the planar angle sum.
# Eight solutions in all. Scalar `math` rather than numpy: one solve is ~25 us, not ~300 us.
#
# The Jacobian determinant of this arm factors as a2*a3 * sin(q3) * sin(q5) * X5, where X5 is the
# distance of the wrist centre (origin of frame 5) from the plane through the base axis and the
# shoulder axis. Each factor is one singularity: elbow (sin q3 = 0, arm stretched or folded),
# wrist (sin q5 = 0, axes 4 and 6 aligned) and shoulder (X5 = 0, the two shoulder branches merge).

TAU = 2.0 * math.pi


@dataclass(frozen=True)
class JointLimits:
    """Joint position range (rad), inclusive."""

    lower_rad: tuple[float, ...]
    upper_rad: tuple[float, ...]

    def violations(self, q) -> list[int]:
        return [i for i in range(6) if not (self.lower_rad[i] - 1e-12 <= q[i] <= self.upper_rad[i] + 1e-12)]


# UR5e: +-360 deg on every joint but the elbow, which the e-Series limits to +-180 deg (it cannot
# pass through its own upper arm). Check the robot's safety configuration: a stricter joint-limit
# setting there must be copied here.
UR5E_JOINT_LIMITS = JointLimits(
    lower_rad=(-TAU, -TAU, -math.pi, -TAU, -TAU, -TAU),
    upper_rad=(TAU, TAU, math.pi, TAU, TAU, TAU),
)


@dataclass(frozen=True)
class IKConfig:
    """How close to a singularity a solution may be before it is rejected.

    shoulder_min_m: smallest distance X5 of the wrist centre from the base-axis/shoulder-axis plane (m)
    elbow_min_sin:  smallest |sin q3| (0.03 = 1.7 deg from stretched or folded)
    wrist_min_sin:  smallest |sin q5| (0.03 = 1.7 deg from axes 4 and 6 aligned)
    """

    shoulder_min_m: float = 0.01
    elbow_min_sin: float = 0.03
    wrist_min_sin: float = 0.03


class IKError(GlovityError, ValueError):
    """No acceptable joint solution. `kinds` names the reasons: 'unreachable', 'shoulder', 'elbow',
    'wrist' (near-singular) or 'joint_limit'."""

    def __init__(self, message: str, kinds: tuple[str, ...]):
        super().__init__(message)
        self.kinds = kinds


def _rv_to_rows(rx: float, ry: float, rz: float) -> tuple[float, ...]:
    """Rotation vector -> 3x3 rotation as 9 floats, row-major (Rodrigues, scalar math)."""
    th = math.sqrt(rx * rx + ry * ry + rz * rz)
    if th < 1e-12:
        return (1.0, -rz, ry, rz, 1.0, -rx, -ry, rx, 1.0)
    kx, ky, kz = rx / th, ry / th, rz / th
    s, c = math.sin(th), math.cos(th)
    v = 1.0 - c
    return (
        c + kx * kx * v,
        kx * ky * v - kz * s,
        kx * kz * v + ky * s,
        ky * kx * v + kz * s,
        c + ky * ky * v,
        ky * kz * v - kx * s,
        kz * kx * v - ky * s,
        kz * ky * v + kx * s,
        c + kz * kz * v,
    )


def _affine_rows(target, tcp_offset) -> tuple[float, ...]:
    """A pose [x,y,z,rx,ry,rz] or a 4x4 of the TCP -> the flange pose as 12 floats (3x4, row-major)."""
    t = np.asarray(target, dtype=float)
    if t.shape == (4, 4):
        m = tuple(float(v) for v in t[:3, :4].reshape(12))
    else:
        x, y, z, rx, ry, rz = (float(v) for v in t.reshape(6))
        r = _rv_to_rows(rx, ry, rz)
        m = (r[0], r[1], r[2], x, r[3], r[4], r[5], y, r[6], r[7], r[8], z)
    if tcp_offset is not None and any(abs(float(v)) > 0.0 for v in np.asarray(tcp_offset).reshape(6)):
        # flange = TCP * inv(offset)
        ox, oy, oz, orx, ory, orz = (float(v) for v in np.asarray(tcp_offset, dtype=float).reshape(6))
        o = _rv_to_rows(orx, ory, orz)
        # inv(offset) = [R^T | -R^T t]
        it = (
            -(o[0] * ox + o[3] * oy + o[6] * oz),
            -(o[1] * ox + o[4] * oy + o[7] * oz),
            -(o[2] * ox + o[5] * oy + o[8] * oz),
        )
        ir = (o[0], o[3], o[6], o[1], o[4], o[7], o[2], o[5], o[8])
        m = _mul_affine(m, (ir[0], ir[1], ir[2], it[0], ir[3], ir[4], ir[5], it[1], ir[6], ir[7], ir[8], it[2]))
    return m


def _mul_affine(a, b) -> tuple[float, ...]:
    """(3x4) * (3x4) as affine transforms, row-major flat tuples."""
    return (
        a[0] * b[0] + a[1] * b[4] + a[2] * b[8],
        a[0] * b[1] + a[1] * b[5] + a[2] * b[9],
        a[0] * b[2] + a[1] * b[6] + a[2] * b[10],
        a[0] * b[3] + a[1] * b[7] + a[2] * b[11] + a[3],
        a[4] * b[0] + a[5] * b[4] + a[6] * b[8],
        a[4] * b[1] + a[5] * b[5] + a[6] * b[9],
        a[4] * b[2] + a[5] * b[6] + a[6] * b[10],
        a[4] * b[3] + a[5] * b[7] + a[6] * b[11] + a[7],
        a[8] * b[0] + a[9] * b[4] + a[10] * b[8],
        a[8] * b[1] + a[9] * b[5] + a[10] * b[9],
        a[8] * b[2] + a[9] * b[6] + a[10] * b[10],
        a[8] * b[3] + a[9] * b[7] + a[10] * b[11] + a[11],
    )


def _ur_params(dh: tuple[DH, ...]) -> tuple[float, float, float, float, float, float]:
    return dh[0].d_m, dh[1].a_m, dh[2].a_m, dh[3].d_m, dh[4].d_m, dh[5].d_m


def ik_all(target, tcp_offset=None, q6_hint_rad: float = 0.0, dh: tuple[DH, ...] = UR5E_DH) -> list:
    """All 8 closed-form solutions for a TCP pose ([x,y,z,rx,ry,rz] or 4x4 in base).

    Returns 8 entries in branch order (shoulder, wrist, elbow), each a tuple of 6 angles in
    (-pi, pi] or None where that branch cannot reach the pose. At the wrist singularity (sin q5 = 0)
    q6 is not determined; `q6_hint_rad` is used for it. No limit or singularity checks: see `ik`.
    """
    return _ik_all(_affine_rows(target, tcp_offset), q6_hint_rad, _ur_params(dh))


def _ik_all(m, q6_hint, params) -> list:
    d1, a2, a3, d4, d5, d6 = params
    nx, ox, ax, px, ny, oy, ay, py, nz, oz, az, pz = m
    out: list = [None] * 8
    # Wrist centre (origin of frame 5): back off from the flange along its z axis.
    wx, wy, wz = px - d6 * ax, py - d6 * ay, pz - d6 * az
    r2 = wx * wx + wy * wy
    # Inside the cylinder of radius d4 around the base axis: unreachable. The tolerance is in metres
    # (1 nm): a pose that went through a rotation vector carries ~1e-12 m of rounding, and a wrist
    # centre that close to the cylinder is on the shoulder singularity, which `ik` names as such.
    if r2 < (d4 - 1e-9) ** 2:
        return out
    psi = math.atan2(wy, wx)
    phi = math.atan2(math.sqrt(max(r2 - d4 * d4, 0.0)), d4)  # acos(d4 / r), accurate near r = d4
    for i1, sh in enumerate((1.0, -1.0)):
        q1 = psi + sh * phi + math.pi / 2.0
        s1, c1 = math.sin(q1), math.cos(q1)
        # cos q5 and |sin q5| from the orientation (z6 and the x/y axes against the shoulder axis):
        # atan2 of both stays accurate at q5 ~ 0, where acos of a position-based cosine loses half
        # its digits.
        c5 = ax * s1 - ay * c1
        num, den = -ox * s1 + oy * c1, nx * s1 - ny * c1
        s5_abs = math.hypot(num, den)
        for i5, wr in enumerate((1.0, -1.0)):
            q5 = math.atan2(wr * s5_abs, c5)
            s5 = wr * s5_abs
            if s5_abs < _WRIST_S5_EPS:
                q6 = q6_hint  # wrist singularity: q6 is not determined; the hint picks one of the family
            else:
                q6 = math.atan2(wr * num, wr * den)
            s6, c6 = math.sin(q6), math.cos(q6)
            # x axis of frame 4 in base: R06 * (c5 c6, -c5 s6, -s5)
            vx = c5 * c6 * nx - c5 * s6 * ox - s5 * ax
            vy = c5 * c6 * ny - c5 * s6 * oy - s5 * ay
            vz = c5 * c6 * nz - c5 * s6 * oz - s5 * az
            q234 = math.atan2(vz, c1 * vx + s1 * vy)
            s234, c234 = math.sin(q234), math.cos(q234)
            # Wrist centre in the shoulder plane (frame 1), then back off d5 along z4 to frame 4's origin.
            x = c1 * wx + s1 * wy - d5 * s234
            y = wz - d1 + d5 * c234
            c3 = (x * x + y * y - a2 * a2 - a3 * a3) / (2.0 * a2 * a3)
            if abs(c3) > 1.0 + 1e-9:  # rounding at the stretched or folded arm: elbow-singular, not unreachable
                continue
            c3 = max(-1.0, min(1.0, c3))
            for i3, el in enumerate((1.0, -1.0)):
                q3 = el * math.acos(c3)
                s3 = math.sin(q3)
                q2 = math.atan2(y, x) - math.atan2(a3 * s3, a2 + a3 * c3)
                q4 = q234 - q2 - q3
                out[i1 * 4 + i5 * 2 + i3] = (
                    _wrap_pi(q1),
                    _wrap_pi(q2),
                    _wrap_pi(q3),
                    _wrap_pi(q4),
                    _wrap_pi(q5),
                    _wrap_pi(q6),
                )
    return out


# Below this |sin q5| the q6 from atan2 is rounding noise: a pose that went through a rotation vector near a
# rotation of pi carries ~1e-9 there (hypothesis found q5 = pi with 6e-10: the noise picked a far member of
# the singular family, and `ik` answered from another shoulder branch instead of naming the wrist). Taking
# the hint there changes the orientation by at most about this much (rad).
_WRIST_S5_EPS = 1e-7


def _wrap_pi(a: float) -> float:
    """Angle to (-pi, pi]."""
    a = math.fmod(a, TAU)
    if a <= -math.pi:
        a += TAU
    elif a > math.pi:
        a -= TAU
    return a


def singularity_factors(q_rad, dh: tuple[DH, ...] = UR5E_DH) -> tuple[float, float, float]:
    """(shoulder X5 in m, elbow |sin q3|, wrist |sin q5|): how far q is from each singularity."""
    _, a2, a3, _, d5, _ = _ur_params(dh)
    q = [float(v) for v in np.asarray(q_rad, dtype=float).reshape(6)]
    x5 = a2 * math.cos(q[1]) + a3 * math.cos(q[1] + q[2]) + d5 * math.sin(q[1] + q[2] + q[3])
    return abs(x5), abs(math.sin(q[2])), abs(math.sin(q[4]))


def near_singularities(q_rad, config: IKConfig = IKConfig(), dh: tuple[DH, ...] = UR5E_DH) -> list[str]:
    """Names of the singularities q is closer to than `config` allows ('shoulder', 'elbow', 'wrist')."""
    sh, el, wr = singularity_factors(q_rad, dh)
    out = []
    if sh < config.shoulder_min_m:
        out.append("shoulder")
    if el < config.elbow_min_sin:
        out.append("elbow")
    if wr < config.wrist_min_sin:
        out.append("wrist")
    return out


def wrap_near(q_rad, q_near_rad, limits: JointLimits = UR5E_JOINT_LIMITS) -> tuple[list[float], list[int]]:
    """Shift each angle by whole turns to the value nearest q_near inside the joint range.

    Returns (angles, joints with no representation inside the range).
    """
    out, bad = [], []
    for j in range(6):
        a, n = float(q_rad[j]), float(q_near_rad[j])
        lo, hi = limits.lower_rad[j], limits.upper_rad[j]
        a = a + TAU * round((n - a) / TAU)  # nearest to q_near
        for _ in range(4):  # then whole turns back into the range, if it allows one
            if a > hi + 1e-12 and a - TAU >= lo - 1e-12:
                a -= TAU
            elif a < lo - 1e-12 and a + TAU <= hi + 1e-12:
                a += TAU
            else:
                break
        if not (lo - 1e-12 <= a <= hi + 1e-12):
            bad.append(j)
        out.append(a)
    return out, bad


def ik(
    target,
    q_near_rad,
    tcp_offset=None,
    limits: JointLimits = UR5E_JOINT_LIMITS,
    config: IKConfig = IKConfig(),
    dh: tuple[DH, ...] = UR5E_DH,
) -> np.ndarray:
    """The solution nearest `q_near_rad`, wrapped into the joint range; raises IKError.

    Nearest = smallest sum of squared joint differences after wrapping each angle by whole turns.
    The nearest branch is chosen first and then checked, so a pose near a singularity or past a
    limit is rejected rather than answered from a far branch (which would make the arm flip).
    """
    near = [float(v) for v in np.asarray(q_near_rad, dtype=float).reshape(6)]
    sols = _ik_all(_affine_rows(target, tcp_offset), near[5], _ur_params(dh))
    best, best_d = None, math.inf
    for s in sols:
        if s is None:
            continue
        # whole turns toward q_near (the range check comes after choosing, in wrap_near)
        w = [s[j] + TAU * round((near[j] - s[j]) / TAU) for j in range(6)]
        d = sum((w[j] - near[j]) ** 2 for j in range(6))
        if d < best_d:
            best, best_d = w, d
    if best is not None:
        best, best_bad = wrap_near(best, near, limits)
    if best is None:
        raise IKError(
            f"pose {_fmt_pose(target)} is out of the UR5e's reach (no inverse kinematics solution)", ("unreachable",)
        )
    kinds = near_singularities(best, config, dh)
    if kinds:
        raise IKError(
            f"pose {_fmt_pose(target)} is too close to the {' and '.join(kinds)} singularit"
            f"{'ies' if len(kinds) > 1 else 'y'} ({_singular_detail(best, dh)}); move the target away from it",
            tuple(kinds),
        )
    if best_bad:
        names = ", ".join(
            f"joint {j + 1} at {best[j]:.3f} rad outside [{limits.lower_rad[j]:.3f}, {limits.upper_rad[j]:.3f}]"
            for j in best_bad
        )
        raise IKError(f"pose {_fmt_pose(target)} needs {names}", ("joint_limit",))
    return np.array(best)


def _singular_detail(q, dh) -> str:
    sh, el, wr = singularity_factors(q, dh)
    return f"shoulder X5 {sh * 1000:.1f} mm, elbow |sin q3| {el:.3f}, wrist |sin q5| {wr:.3f}"


def _fmt_pose(target) -> str:
    t = np.asarray(target, dtype=float)
    if t.shape == (4, 4):
        t = matrix_to_pose(t)
    return "[" + ", ".join(f"{v:.4f}" for v in t.reshape(6)) + "]"


# -- fast forward kinematics and the Jacobian --------------------------------------


def _fk_affine(q, params) -> tuple[float, ...]:
    """Flange in base as 12 floats (3x4 row-major), scalar math (the twin calls this at 500 Hz)."""
    d1, a2, a3, d4, d5, d6 = params
    q1, q2, q3, q4, q5, q6 = q
    s1, c1 = math.sin(q1), math.cos(q1)
    s5, c5 = math.sin(q5), math.cos(q5)
    s6, c6 = math.sin(q6), math.cos(q6)
    s2, c2 = math.sin(q2), math.cos(q2)
    s23, c23 = math.sin(q2 + q3), math.cos(q2 + q3)
    s234, c234 = math.sin(q2 + q3 + q4), math.cos(q2 + q3 + q4)
    # R04 columns in base: x4, y4, z4 (y4 = -z1 direction rotated... written out from the DH product)
    x4 = (c1 * c234, s1 * c234, s234)
    y4 = (s1, -c1, 0.0)
    z4 = (c1 * s234, s1 * s234, -c234)
    # R46 = Rz(q5) Rx(-pi/2) Rz(q6): columns of R06 = R04 * R46
    r46 = (c5 * c6, -c5 * s6, -s5, s5 * c6, -s5 * s6, c5, -s6, -c6, 0.0)
    rows = []
    for k in range(3):
        a, b, c = x4[k], y4[k], z4[k]
        rows.append(
            (
                a * r46[0] + b * r46[3] + c * r46[6],
                a * r46[1] + b * r46[4] + c * r46[7],
                a * r46[2] + b * r46[5] + c * r46[8],
            )
        )
    # Origin of frame 4, then d5 along z4 (frame 5's origin), then d6 along z6.
    planar_x = a2 * c2 + a3 * c23
    planar_y = a2 * s2 + a3 * s23
    o4 = (c1 * planar_x + d4 * s1, s1 * planar_x - d4 * c1, d1 + planar_y)
    z6 = (rows[0][2], rows[1][2], rows[2][2])
    p = tuple(o4[k] + d5 * z4[k] + d6 * z6[k] for k in range(3))
    return (
        rows[0][0],
        rows[0][1],
        rows[0][2],
        p[0],
        rows[1][0],
        rows[1][1],
        rows[1][2],
        p[1],
        rows[2][0],
        rows[2][1],
        rows[2][2],
        p[2],
    )


def fk_pose(q_rad, tcp_offset=None, dh: tuple[DH, ...] = UR5E_DH) -> np.ndarray:
    """Flange (or TCP) pose [x, y, z, rx, ry, rz] in base; same result as matrix_to_pose(fk(...))."""
    m = _fk_affine([float(v) for v in np.asarray(q_rad, dtype=float).reshape(6)], _ur_params(dh))
    if tcp_offset is not None:
        m = _mul_affine(m, _affine_rows(tcp_offset, None))
    return np.array((m[3], m[7], m[11], *_rows_to_rv(m[0], m[1], m[2], m[4], m[5], m[6], m[8], m[9], m[10])))


def _rows_to_rv(r00, r01, r02, r10, r11, r12, r20, r21, r22) -> tuple[float, float, float]:
    """Scalar twin of matrix_to_rotvec (angle in [0, pi])."""
    cos_t = max(-1.0, min(1.0, (r00 + r11 + r22 - 1.0) / 2.0))
    th = math.acos(cos_t)
    wx, wy, wz = r21 - r12, r02 - r20, r10 - r01
    if th < 1e-9:
        return 0.5 * wx, 0.5 * wy, 0.5 * wz
    if math.pi - th < 1e-6:
        diag = ((r00 + 1.0) / 2.0, (r11 + 1.0) / 2.0, (r22 + 1.0) / 2.0)
        i = max(range(3), key=lambda k: diag[k])
        cols = (
            ((r00 + 1.0) / 2.0, (r10 + r01) / 4.0, (r20 + r02) / 4.0),
            ((r01 + r10) / 4.0, (r11 + 1.0) / 2.0, (r21 + r12) / 4.0),
            ((r02 + r20) / 4.0, (r12 + r21) / 4.0, (r22 + 1.0) / 2.0),
        )[i]
        n = math.sqrt(sum(c * c for c in cols)) or 1.0
        return tuple(c / n * th for c in cols)  # type: ignore[return-value]
    k = th / (2.0 * math.sin(th))
    return wx * k, wy * k, wz * k


def jacobian(q_rad, tcp_offset=None, dh: tuple[DH, ...] = UR5E_DH) -> np.ndarray:
    """Geometric Jacobian (6x6) in base: [v; w] of the flange (or TCP) = J @ qd."""
    frames = [np.eye(4), *joint_frames(q_rad, dh)]
    t_end = frames[-1] @ pose_to_matrix(tcp_offset) if tcp_offset is not None else frames[-1]
    p_end = t_end[:3, 3]
    j = np.zeros((6, 6))
    for i in range(6):
        z = frames[i][:3, 2]
        j[:3, i] = np.cross(z, p_end - frames[i][:3, 3])
        j[3:, i] = z
    return j
