"""UR5e kinematics: closed-form IK against our FK over generated poses, branch choice, singularities."""

import math

import numpy as np
import pytest
from hypothesis import assume, example, given, settings
from hypothesis import strategies as st

from glovity.devices.arm import kinematics as k

LIM = k.UR5E_JOINT_LIMITS
CFG = k.IKConfig()


def angle(v):
    return st.floats(min_value=v[0], max_value=v[1], allow_nan=False)


# Joint vectors inside the range (elbow +-pi), kept clear of every singularity by twice the margin.
joints = st.tuples(
    angle((-6.0, 6.0)),
    angle((-6.0, 6.0)),
    angle((-3.0, 3.0)),
    angle((-6.0, 6.0)),
    angle((-6.0, 6.0)),
    angle((-6.0, 6.0)),
)
tcp_offsets = st.one_of(
    st.none(),
    st.tuples(*[st.floats(-0.15, 0.15)] * 3, *[st.floats(-1.0, 1.0)] * 3),
)


def clear_of_singularities(q) -> bool:
    sh, el, wr = k.singularity_factors(q)
    return sh > 2 * CFG.shoulder_min_m and el > 2 * CFG.elbow_min_sin and wr > 2 * CFG.wrist_min_sin


def pose_error(a, b):
    """(position error m, rotation error rad) between two 4x4 poses."""
    dp = float(np.linalg.norm(a[:3, 3] - b[:3, 3]))
    r = a[:3, :3].T @ b[:3, :3]
    dr = math.acos(max(-1.0, min(1.0, (np.trace(r) - 1.0) / 2.0)))
    return dp, dr


@given(joints, tcp_offsets)
def test_fk_of_ik_is_the_pose_for_all_eight_branches_and_the_chosen_one(q, tcp):
    assume(clear_of_singularities(q))
    target = k.fk(q, tcp)
    sols = k.ik_all(target, tcp_offset=tcp)
    assert sum(s is not None for s in sols) >= 2  # a pose FK produced is reachable by its own branch at least
    for s in sols:
        if s is None:
            continue
        dp, dr = pose_error(k.fk(s, tcp), target)
        assert dp < 1e-6 and dr < 1e-6
    chosen = k.ik(k.matrix_to_pose(target), np.asarray(q) + 0.01, tcp_offset=tcp)
    dp, dr = pose_error(k.fk(chosen, tcp), target)
    assert dp < 1e-6 and dr < 1e-6
    # q's own branch is nearest to a point 0.01 rad from q: the answer is q itself, not a sibling
    assert np.max(np.abs(chosen - np.asarray(q))) < 1e-6


@given(joints)
def test_fast_pose_fk_matches_the_dh_product(q):
    p = k.fk_pose(q)
    dp, dr = pose_error(k.pose_to_matrix(p), k.fk(q))
    assert dp < 1e-12 and dr < 1e-7


@settings(max_examples=100)
@given(joints, st.tuples(*[st.floats(-0.6, 0.6)] * 6))
def test_branch_is_continuous_along_a_smooth_path(q0, dq):
    # q(t) = q0 + dq sin(t): a smooth path; each solve is seeded with the previous answer.
    ts = np.linspace(0.0, math.pi, 60)
    path = [np.asarray(q0) + np.asarray(dq) * math.sin(t) for t in ts]
    assume(all(clear_of_singularities(q) and not LIM.violations(q) for q in path))
    near = path[0]
    prev = None
    for q in path:
        sol = k.ik(k.fk_pose(q), near)
        assert np.max(np.abs(sol - q)) < 1e-6, "the solver left the path's branch"
        if prev is not None:
            assert np.max(np.abs(sol - prev)) < 0.1
        prev = near = sol


def test_nearest_wraps_by_whole_turns_into_the_joint_range():
    q = np.array([0.3, -1.2, 1.4, -1.7, -1.5, 0.2])
    pose = k.fk_pose(q)
    near = q + np.array([-2 * math.pi, 0, 0, 0, 0, -2 * math.pi])
    sol = k.ik(pose, near)
    assert sol[0] == pytest.approx(q[0] - 2 * math.pi, abs=1e-9)
    assert sol[5] == pytest.approx(q[5] - 2 * math.pi, abs=1e-9)
    # a seed past the +2 pi limit still answers inside the range
    sol = k.ik(pose, q + np.array([4 * math.pi, 0, 0, 0, 0, 0]))
    assert -2 * math.pi <= sol[0] <= 2 * math.pi


@given(joints, st.floats(-0.5, 0.5), st.sampled_from([0.0, math.pi]))
# regression (hypothesis found it): q5 = pi through a rotation vector leaves |sin q5| ~ 6e-10 of noise, which
# picked a far member of the singular family, so ik answered from the other shoulder branch
@example((-5.125, -5.125, 0.6675, 0.0, 0.0, 0.668), 0.0, math.pi)
def test_wrist_singular_poses_are_rejected_naming_the_wrist(q, frac, base):
    q = list(q)
    q[4] = base + frac * CFG.wrist_min_sin  # |sin q5| below the margin
    sh, el, _ = k.singularity_factors(q)
    assume(sh > 2 * CFG.shoulder_min_m and el > 2 * CFG.elbow_min_sin)
    with pytest.raises(k.IKError) as exc:
        k.ik(k.fk_pose(q), q)
    assert "wrist" in exc.value.kinds
    assert "wrist" in str(exc.value)


@given(joints, st.floats(-0.5, 0.5), st.sampled_from([0.0, math.pi]))
def test_elbow_singular_poses_are_rejected_naming_the_elbow(q, frac, base):
    q = list(q)
    q[2] = (base if base == 0.0 else math.pi) + frac * CFG.elbow_min_sin
    if q[2] > math.pi:
        q[2] -= 2 * math.pi
    sh, _, wr = k.singularity_factors(q)
    assume(sh > 2 * CFG.shoulder_min_m and wr > 2 * CFG.wrist_min_sin)
    with pytest.raises(k.IKError) as exc:
        k.ik(k.fk_pose(q), q)
    assert "elbow" in exc.value.kinds


A2, A3, D5 = k.UR5E_DH[1].a_m, k.UR5E_DH[2].a_m, k.UR5E_DH[4].d_m


def on_shoulder_plane(q1, q2, q23_sign, planar_m, x5_m, q5, q6, q234_branch):
    """Joints whose wrist centre is x5_m from the base/shoulder-axis plane (X5 = planar + d5 sin q234)."""
    q23 = q23_sign * math.acos((planar_m - A2 * math.cos(q2)) / A3)
    s234 = (x5_m - planar_m) / D5
    q234 = math.asin(s234) if q234_branch else math.pi - math.asin(s234)
    q3 = k._wrap_pi(q23 - q2)
    return [q1, q2, q3, k._wrap_pi(q234 - q23), q5, q6]


@given(
    angle((-3.0, 3.0)),
    st.one_of(angle((0.9, 2.2)), angle((-2.2, -0.9))),
    st.sampled_from([1.0, -1.0]),
    st.floats(-0.09, 0.09),
    st.floats(-0.5, 0.5),
    angle((0.3, 2.8)),
    angle((-3.0, 3.0)),
    st.booleans(),
)
def test_shoulder_singular_poses_are_rejected_naming_the_shoulder(q1, q2, sgn, planar, frac, q5, q6, branch):
    q = on_shoulder_plane(q1, q2, sgn, planar, frac * CFG.shoulder_min_m, q5, q6, branch)
    _, el, wr = k.singularity_factors(q)
    assume(el > 2 * CFG.elbow_min_sin and wr > 2 * CFG.wrist_min_sin)
    with pytest.raises(k.IKError) as exc:
        k.ik(k.fk_pose(q), q)
    assert "shoulder" in exc.value.kinds


def test_shoulder_singularity_is_named_for_a_pose_just_off_it():
    q = on_shoulder_plane(0.2, -1.0, -1.0, 0.0, 0.004, 1.2, 0.3, True)
    assert k.singularity_factors(q)[0] == pytest.approx(0.004, abs=1e-9)
    with pytest.raises(k.IKError) as exc:
        k.ik(k.fk_pose(q), q)
    assert exc.value.kinds == ("shoulder",)
    assert "shoulder" in str(exc.value) and "mm" in str(exc.value)
    # 2.5x further out it is accepted, and answers q itself
    q = on_shoulder_plane(0.2, -1.0, -1.0, 0.0, 0.025, 1.2, 0.3, True)
    assert np.allclose(k.ik(k.fk_pose(q), q), q, atol=1e-9)


def test_regression_a_pose_exactly_on_the_shoulder_singularity_is_named_shoulder_not_unreachable():
    # The rotation-vector round trip put the wrist centre 1e-12 m inside the d4 cylinder, beyond a
    # relative tolerance of 1e-12 on r^2, so the pose was reported as out of reach.
    q = on_shoulder_plane(2.875, 1.0, 1.0, -0.025390625, 0.0, 0.3046875, 0.3125, True)
    with pytest.raises(k.IKError) as exc:
        k.ik(k.fk_pose(q), q)
    assert "shoulder" in exc.value.kinds


def test_regression_folded_elbow_is_named_singular_not_answered_from_another_branch():
    # q3 = pi exactly: rounding put cos q3 a hair below -1, the branch was dropped as unreachable and
    # a far, non-singular branch was answered instead (the arm would have flipped)
    q = [-6.0, 1.828125, math.pi, 2.90625, -1.125, -5.0]
    with pytest.raises(k.IKError) as exc:
        k.ik(k.fk_pose(q), q)
    assert "elbow" in exc.value.kinds


def test_unreachable_and_joint_limit_errors_name_the_cause():
    with pytest.raises(k.IKError) as exc:
        k.ik([1.5, 0.0, 0.3, 0.0, 3.14, 0.0], [0, -1.57, 1.57, -1.57, -1.57, 0])
    assert exc.value.kinds == ("unreachable",) and "reach" in str(exc.value)
    tight = k.JointLimits(lower_rad=(-1.0, *LIM.lower_rad[1:]), upper_rad=(1.0, *LIM.upper_rad[1:]))
    q = [2.0, -1.2, 1.4, -1.7, -1.5, 0.2]
    with pytest.raises(k.IKError) as exc:
        k.ik(k.fk_pose(q), q, limits=tight)
    assert exc.value.kinds == ("joint_limit",) and "joint 1" in str(exc.value)


def test_tcp_offset_moves_the_solved_flange_back_by_the_tool():
    q = np.array([0.1, -1.3, 1.5, -1.8, -1.6, 0.4])
    tool = [0.0, 0.0, 0.12, 0.0, 0.0, 0.0]
    tcp_pose = k.fk_pose(q, tool)
    sol = k.ik(tcp_pose, q, tcp_offset=tool)
    assert np.allclose(sol, q, atol=1e-9)
    flange = k.fk(q)
    assert np.allclose(tcp_pose[:3], flange[:3, 3] + 0.12 * flange[:3, 2], atol=1e-12)


@given(joints)
def test_jacobian_matches_finite_differences_and_its_determinant_factors(q):
    j = k.jacobian(q)
    h = 1e-6
    for i in range(6):
        dq = np.zeros(6)
        dq[i] = h
        p1, p0 = k.fk(np.asarray(q) + dq), k.fk(np.asarray(q) - dq)
        v = (p1[:3, 3] - p0[:3, 3]) / (2 * h)
        assert np.allclose(j[:3, i], v, atol=1e-6)
    sh, el, wr = k.singularity_factors(q)
    a2, a3 = k.UR5E_DH[1].a_m, k.UR5E_DH[2].a_m
    assert abs(np.linalg.det(j)) == pytest.approx(abs(a2 * a3) * sh * el * wr, rel=1e-6, abs=1e-12)


def _rodrigues_reference(rv):
    """The textbook matrix form, independent of kinematics.rotvec_to_matrix's scalar expansion."""
    rv = np.asarray(rv, dtype=float)
    th = float(np.linalg.norm(rv))
    if th < 1e-12:
        return np.eye(3)
    kk = rv / th
    kx = np.array([[0.0, -kk[2], kk[1]], [kk[2], 0.0, -kk[0]], [-kk[1], kk[0], 0.0]])
    return np.eye(3) + math.sin(th) * kx + (1.0 - math.cos(th)) * (kx @ kx)


@given(st.tuples(*[st.floats(-4.0, 4.0)] * 3))
@example((0.0, 0.0, 0.0))
@example((1e-13, 0.0, -1e-13))
@example((0.0, math.pi - 1e-8, 0.0))
@example((math.pi / math.sqrt(3),) * 3)
def test_rotation_vector_and_matrix_agree_with_rodrigues_and_round_trip(rv):
    r = k.rotvec_to_matrix(rv)
    np.testing.assert_allclose(r, _rodrigues_reference(rv), atol=1e-12)
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    back = k.matrix_to_rotvec(r)
    assert np.linalg.norm(back) <= math.pi + 1e-9
    np.testing.assert_allclose(k.rotvec_to_matrix(back), r, atol=1e-7)  # the same rotation (angle folded to [0, pi])
