"""The arm path (pure): limits under generated tracker streams, the force stop, clutch, pause, filter, alignment."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from glovity.devices.arm import kinematics as kin
from glovity.devices.tracker.base import PoseSample
from glovity.errors import ConfigError
from glovity.paths.arm import (
    ArmFeedback,
    ArmPath,
    ArmPathConfig,
    FrameAlignment,
    fit_alignment,
    matrix_to_quat,
    quat_to_matrix,
)
from glovity.paths.arm_limits import ArmLimitsConfig, ForceLimit, in_box

Q0 = np.array([0.0, -1.7, 1.6, -1.5, -1.5708, 0.0])
LIM = ArmLimitsConfig()
SERVO_PERIOD_S = 0.002


def feedback(q, bits=1, ok=True):
    return ArmFeedback(np.asarray(q, dtype=float), kin.fk_pose(q), bits, ok)


def sample(t, p, quat=(1.0, 0.0, 0.0, 0.0), valid=True):
    return PoseSample(
        t_s=t, position_m=np.asarray(p, dtype=float), quat_wxyz=np.asarray(quat, dtype=float), valid=valid
    )


def rot_angle(a, b):
    return math.acos(max(-1.0, min(1.0, (np.trace(a.T @ b) - 1.0) / 2.0)))


# One tracker event per 10 ms step: (kind, dx, dy, dz, rotation about z).
events = st.lists(
    st.tuples(
        st.sampled_from(["walk", "walk", "walk", "jump", "noise", "far", "stale", "invalid", "old"]),
        st.floats(-1.0, 1.0),
        st.floats(-1.0, 1.0),
        st.floats(-1.0, 1.0),
        st.floats(-0.5, 0.5),
    ),
    min_size=20,
    max_size=120,
)


@settings(max_examples=40, deadline=None)
@given(events, st.floats(0.3, 3.0), st.floats(0.005, 0.03))
def test_commanded_tcp_stays_in_the_box_and_under_the_speed_limits(evs, scale, dt):
    path = ArmPath(ArmPathConfig(translation_scale=scale))
    t = 0.0
    hand = np.array([0.1, 0.2, 1.0])
    yaw = 0.0
    arm = feedback(Q0)
    assert path.engage(t, arm, sample(t, hand)) == (True, "")
    prev_t = kin.pose_to_matrix(arm.tcp_pose)
    prev_q = Q0.copy()
    prev_now = t
    for kind, dx, dy, dz, dyaw in evs:
        t += dt
        smp = None
        if kind == "walk":
            hand = hand + 0.01 * np.array([dx, dy, dz])
            yaw += 0.05 * dyaw
        elif kind == "jump":
            hand = hand + 0.4 * np.array([dx, dy, dz])
            yaw += 2 * dyaw
        elif kind == "far":
            hand = hand + 3.0 * np.array([dx, dy, dz])  # far outside the box
        elif kind == "noise":
            hand = hand + 0.003 * np.array([dx, dy, dz])
        quat = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
        if kind == "stale":
            smp = None
        elif kind == "invalid":
            smp = sample(t, hand, quat, valid=False)
        elif kind == "old":
            smp = sample(t - 1.0, hand, quat)
        else:
            smp = sample(t, hand, quat)
        cmd = path.step(t, smp, arm)
        got = kin.pose_to_matrix(kin.fk_pose(cmd.q_rad))
        step_dt = t - prev_now
        assert in_box(got[:3, 3], LIM), f"left the box: {got[:3, 3]}"
        assert (
            np.linalg.norm(got[:3, 3] - prev_t[:3, 3])
            <= min(LIM.tcp_step_max_m, LIM.tcp_speed_max_m_s * step_dt) + 1e-7
        )
        assert rot_angle(prev_t[:3, :3], got[:3, :3]) <= LIM.tcp_rot_speed_max_rad_s * step_dt + 1e-6
        assert np.max(np.abs(cmd.q_rad - prev_q)) <= LIM.joint_speed_max_rad_s * step_dt * (1 + 1e-9) + 1e-12
        if not cmd.moving:
            assert np.allclose(cmd.q_rad, prev_q)
        prev_t, prev_q, prev_now = got, cmd.q_rad, t
        arm = feedback(cmd.q_rad)  # an ideal arm follows its command


@settings(max_examples=30, deadline=None)
@given(st.lists(st.tuples(st.floats(0.0, 0.2), st.floats(0.0, 60.0)), min_size=1, max_size=12))
def test_force_over_the_limit_stops_the_command_within_one_servo_period(forces):
    """Steps at the servo period; force samples at any time: from the first step at or after an
    over-limit sample (at most one period later) the command is frozen until re-engage."""
    path = ArmPath()
    arm = feedback(Q0)
    path.engage(0.0, arm, sample(0.0, [0.0, 0.0, 0.0]))
    samples = sorted(forces)
    tripped_at = next((t for t, f in samples if f > LIM.force_limit_n), None)
    si = 0
    frozen_q = None
    t = 0.0
    last_q = Q0.copy()
    while t < 0.24:
        t = round(t + SERVO_PERIOD_S, 9)
        while si < len(samples) and samples[si][0] <= t:
            ts, f = samples[si]
            path.note_force([f, 0.0, 0.0, 0.0, 0.0, 0.0], ts)
            si += 1
        hand = [0.05 * math.sin(8 * t), 0.03 * t, 0.0]  # the hand keeps moving
        cmd = path.step(t, sample(t, hand), arm)
        if tripped_at is not None and t >= tripped_at:
            assert t - tripped_at < SERVO_PERIOD_S + 1e-9 or frozen_q is not None
            if frozen_q is None:
                frozen_q = last_q
            assert not cmd.moving and cmd.state == "force_stop"
            assert np.array_equal(cmd.q_rad, frozen_q)
        else:
            assert cmd.state == "engaged"
        last_q = cmd.q_rad
        arm = feedback(cmd.q_rad)
    if tripped_at is not None:
        assert "force" in path.reason and "limit" in path.reason


def test_force_stop_is_latched_until_re_engage_which_moves_relative_again():
    path = ArmPath()
    arm = feedback(Q0)
    path.engage(0.0, arm, sample(0.0, [0, 0, 0]))
    assert path.note_force([0, 0, 45.0, 0, 0, 0], 0.001) is not None
    assert path.note_force([0, 0, 1.0, 0, 0, 0], 0.002) is None  # below the limit again: still latched
    cmd = path.step(0.01, sample(0.01, [0.02, 0, 0]), arm)
    assert not cmd.moving and cmd.state == "force_stop"
    assert path.engage(0.02, arm, sample(0.02, [0.3, 0.3, 0.3]))[0]
    t, cmds = 0.02, []
    for i in range(60):
        t += 0.01
        cmds.append(path.step(t, sample(t, [0.3 + 0.0005 * i, 0.3, 0.3]), feedback(cmds[-1].q_rad if cmds else Q0)))
    assert all(c.moving for c in cmds)
    moved = kin.fk_pose(cmds[-1].q_rad)[:3] - arm.tcp_pose[:3]
    assert 0.0 < moved[0] < 0.03 and abs(moved[1]) < 1e-3  # relative to where it was, not to the hand's 0.3 m


def test_torque_and_ur_tcp_force_and_non_finite_wrenches_stop_too():
    f = ForceLimit(LIM)
    assert f.check([0, 0, 0, 0, 0, 0], None, 0.0) is None
    assert "torque" in f.check([0, 0, 0, 0, 0, 3.5], None, 0.0)
    assert "UR TCP force" in f.check(None, [0, 0, 90.0, 0, 0, 0], 0.0)
    assert "not finite" in f.check([float("nan"), 0, 0, 0, 0, 0], None, 0.0)


def test_protective_stop_pauses_until_cleared_and_re_engaged():
    path = ArmPath()
    arm = feedback(Q0)
    path.engage(0.0, arm, sample(0.0, [0, 0, 0]))
    cmd = path.step(0.01, sample(0.01, [0.001, 0, 0]), feedback(Q0, bits=1 << 2 | 1 << 10))
    assert cmd.state == "paused" and not cmd.moving and "protective" in cmd.reason
    cleared = feedback(Q0)
    cmd = path.step(0.02, sample(0.02, [0.002, 0, 0]), cleared)
    assert cmd.state == "paused" and not cmd.moving  # clearing the stop does not restart motion
    ok, why = path.engage(0.03, feedback(Q0, bits=1 << 2), sample(0.03, [0, 0, 0]))
    assert not ok and "protective" in why
    assert path.engage(0.04, cleared, sample(0.04, [0.5, 0.5, 0.5]))[0]
    cmd = path.step(0.05, sample(0.05, [0.501, 0.5, 0.5]), cleared)
    assert cmd.moving and cmd.state == "engaged"
    assert np.linalg.norm(kin.fk_pose(cmd.q_rad)[:3] - cleared.tcp_pose[:3]) < 0.0015


def test_engage_never_jumps_and_refuses_without_tracker_or_outside_the_box():
    path = ArmPath()
    arm = feedback(Q0)
    assert not path.engage(1.0, arm, None)[0]
    assert not path.engage(1.0, arm, sample(0.5, [0, 0, 0]))[0]  # stale
    assert not path.engage(1.0, arm, sample(1.0, [0, 0, 0], valid=False))[0]
    high = np.array([0.0, -1.57, 0.3, -1.5, -1.5708, 0.0])  # TCP well above the 0.8 m box top
    assert kin.fk_pose(high)[2] > LIM.box_upper_m[2]
    ok, why = path.engage(1.0, feedback(high), sample(1.0, [0, 0, 0]))
    assert not ok and "box" in why
    assert path.engage(1.0, arm, sample(1.0, [5.0, -3.0, 2.0]))[0]  # the hand is anywhere: no matter
    cmd = path.step(1.01, sample(1.01, [5.0, -3.0, 2.0]), arm)
    assert np.allclose(cmd.q_rad, Q0, atol=1e-9)


def test_stale_tracker_holds_then_continues_from_the_arm_not_from_the_hand():
    path = ArmPath()
    arm = feedback(Q0)
    path.engage(0.0, arm, sample(0.0, [0, 0, 0]))
    last = path.step(0.01, sample(0.01, [0, 0, 0]), arm)
    for i in range(2, 30):  # no tracker for 0.28 s while the hand moves 20 cm
        cmd = path.step(i * 0.01, None, arm)
        assert not cmd.moving and cmd.state == "stale"
        assert np.array_equal(cmd.q_rad, last.q_rad)
    cmd = path.step(0.30, sample(0.30, [0.2, 0, 0]), arm)
    assert cmd.state == "engaged"
    assert np.linalg.norm(kin.fk_pose(cmd.q_rad)[:3] - kin.fk_pose(last.q_rad)[:3]) < 1e-6


def test_translation_scale_and_the_alignment_map_hand_motion_into_the_base():
    # tracker world is the base turned 90 deg about z: tracker +x = base +y
    rz = kin.rotvec_to_matrix([0, 0, math.pi / 2])
    al = FrameAlignment(rz, np.array([1.0, 2.0, 3.0]))
    path = ArmPath(ArmPathConfig(translation_scale=0.5, filter_cutoff_hz=50.0), al)
    arm = feedback(Q0)
    path.engage(0.0, arm, sample(0.0, [0, 0, 0]))
    t, q = 0.0, Q0
    for i in range(1, 200):
        t = i * 0.01
        cmd = path.step(t, sample(t, [min(0.04, 0.001 * i), 0, 0]), feedback(q))
        q = cmd.q_rad
    moved = kin.fk_pose(q)[:3] - arm.tcp_pose[:3]
    assert np.allclose(moved, [0.0, 0.02, 0.0], atol=2e-4)


def test_low_pass_reaches_63_percent_after_one_time_constant():
    fc = 2.0
    lim = ArmLimitsConfig(tcp_speed_max_m_s=3.0, tcp_step_max_m=0.1, joint_speed_max_rad_s=3.0)
    path = ArmPath(ArmPathConfig(limits=lim, filter_cutoff_hz=fc))
    arm = feedback(Q0)
    path.engage(0.0, arm, sample(0.0, [0, 0, 0]))
    dt, t, q = 0.001, 0.0, Q0
    tau = 1.0 / (2 * math.pi * fc)
    while t < tau - 1e-9:
        t += dt
        q = path.step(t, sample(t, [0.01, 0, 0]), feedback(q)).q_rad
    x = kin.fk_pose(q)[0] - arm.tcp_pose[0]
    assert x == pytest.approx(0.01 * (1 - math.exp(-1)), rel=0.02)


def test_a_target_through_the_shoulder_singularity_is_never_commanded_the_path_holds_short():
    path = ArmPath(ArmPathConfig(limits=ArmLimitsConfig(tcp_step_max_m=0.05, tcp_speed_max_m_s=3.0)))
    arm = feedback(Q0)
    path.engage(0.0, arm, sample(0.0, [0, 0, 0]))
    tcp0 = arm.tcp_pose[:3]
    q, held = Q0, 0
    for i in range(1, 400):  # the hand drives the TCP onto the base axis
        t = i * 0.01
        cmd = path.step(t, sample(t, [-tcp0[0] * min(1.0, i / 100), -tcp0[1] * min(1.0, i / 100), 0.0]), feedback(q))
        assert kin.singularity_factors(cmd.q_rad)[0] >= kin.IKConfig().shoulder_min_m
        held += path.reason.startswith("holding")
        q = cmd.q_rad
    assert held > 0
    assert any(w in path.reason for w in ("singularit", "reach", "joint speed"))


@given(
    st.tuples(*[st.floats(-math.pi, math.pi)] * 3),
    st.tuples(*[st.floats(-2.0, 2.0)] * 3),
    st.lists(st.tuples(*[st.floats(-0.3, 0.3)] * 3), min_size=4, max_size=10, unique=True),
)
def test_fit_alignment_recovers_rotation_and_translation(rv, t, pts):
    pts = np.array(pts)
    if np.linalg.svd(pts - pts.mean(0), compute_uv=False)[1] < 0.05:
        return  # nearly collinear: rejected (tested below)
    r = kin.rotvec_to_matrix(rv)
    robot = pts @ r.T + np.array(t)
    al = fit_alignment(pts, robot)
    assert np.allclose(al.rotation, r, atol=1e-6)
    assert np.allclose(al.translation_m, t, atol=1e-6)
    assert al.residual_rms_m < 1e-9
    back = FrameAlignment.from_dict(al.to_dict())
    assert np.allclose(back.rotation, r, atol=1e-6)


def test_fit_alignment_rejects_collinear_points_and_bad_files():
    line = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]], dtype=float)
    with pytest.raises(ConfigError, match="one line"):
        fit_alignment(line, line)
    with pytest.raises(ConfigError, match="rotation"):
        FrameAlignment.from_dict({"rotation": [[2, 0, 0], [0, 1, 0], [0, 0, 1]], "translation_m": [0, 0, 0]})


@given(st.tuples(*[st.floats(-3.0, 3.0)] * 3))
def test_quaternion_round_trip(rv):
    r = kin.rotvec_to_matrix(rv)
    assert np.allclose(quat_to_matrix(matrix_to_quat(r)), r, atol=1e-9)


def test_config_errors_name_the_field():
    with pytest.raises(ConfigError, match="limits.tcp_speed_max_m_s"):
        ArmPath(ArmPathConfig(limits=ArmLimitsConfig(tcp_speed_max_m_s=-1)))
    with pytest.raises(ConfigError, match="box_lower_m"):
        ArmPath(ArmPathConfig(limits=ArmLimitsConfig(box_lower_m=(0, 0, 1), box_upper_m=(1, 1, 0.5))))
    with pytest.raises(ConfigError, match="filter_cutoff_hz"):
        ArmPath(ArmPathConfig(filter_cutoff_hz=0.0))
