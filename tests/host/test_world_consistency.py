"""The world is physically consistent, read through the real FT300 and RH56 drivers.

One rig per module: the probe scene (a plate on a vertical spring of stiffness k, friction mu), the
FT300 twin fed from the world's force/torque sensor and the RH56 twin whose fingers are the world's,
with the real drivers on their pseudo-terminals. The world steps in lockstep (the test advances it),
so a reading is taken on a settled, paused world: the twins keep streaming the paused state.
"""

from __future__ import annotations

import math
import time

import mujoco
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from glovity.devices.arm.kinematics import fk
from glovity.devices.ft300.driver import FT300, FT300Config
from glovity.devices.rh56.driver import RH56, RH56Config
from glovity.paths import tare
from glovity.runtime.tare_capture import collect_readings
from glovity.world import ik, scenes, scripts
from glovity.world.devices import GRAM_FORCE_N, world_ft300_twin, world_rh56_twin
from glovity.world.model import FT300_ORIGIN_Z_M, PALM_HALF_M, PAD_RADIUS_M, WorldConfig
from glovity.world.world import HOME_Q_RAD, World

K_N_M = 800.0
MU = 0.6


@pytest.fixture(scope="module")
def rig():
    world = World(WorldConfig(task="probe", probe_stiffness_n_m=K_N_M, probe_friction=MU))
    ft_twin = world_ft300_twin(world, noise_force_n=0.05, noise_torque_nm=0.002)
    rh_twin = world_rh56_twin(world)
    ft_twin.start()
    rh_twin.start()
    ft = FT300(FT300Config(port=ft_twin.path))
    hand = RH56(RH56Config(port=rh_twin.path))
    ft.connect()
    hand.connect()
    r = Rig(world, ft_twin, rh_twin, ft, hand)
    try:
        yield r
    finally:
        ft.close()
        hand.close()
        ft_twin.stop()
        rh_twin.stop()


class Rig:
    def __init__(self, world, ft_twin, rh_twin, ft, hand):
        self.world, self.ft_twin, self.rh_twin, self.ft, self.hand = world, ft_twin, rh_twin, ft, hand
        m = world.model
        self.plate_qadr = m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "probe_z")]

    def set_hand(self, angles) -> None:
        """Command the hand through the RH56 driver, wait for the twin's actuators, let the fingers settle."""
        self.hand.set_angles(angles)
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline:
            if all(abs(d.actuator - a) < 0.5 for d, a in zip(self.rh_twin._dofs, angles)):
                break
            time.sleep(0.01)
        else:
            raise AssertionError("RH56 twin actuators did not reach the command")
        time.sleep(0.01)  # one more twin tick pushes the final targets into the world
        self.world.advance(0.6)

    def ft_mean(self, n: int = 20) -> np.ndarray:
        # The first frames after the world was advanced average the steps since the previous frame
        # (motion included, as the sensor's filter would); skip them, then the world is at rest.
        for _ in range(3):
            self.ft.wait_sample(0.5)
        out = []
        for _ in range(n):
            s = self.ft.wait_sample(0.5)
            assert s is not None, "FT300 stream stalled"
            out.append(s.wrench)
        return np.mean(out, axis=0)

    def plate_depth_m(self) -> float:
        return -float(self.world.data.qpos[self.plate_qadr])

    def pose_at(self, site: str, rot: np.ndarray, pos) -> tuple[np.ndarray, np.ndarray]:
        """Reset the arm (at rest) so `site` has the pose; returns (q, tcp offset)."""
        tcp = scripts.tcp_offset_of(self.world, site)
        t = np.eye(4)
        t[:3, :3] = rot
        t[:3, 3] = pos
        q = ik.solve(t, HOME_Q_RAD, tcp, max_iter=500)
        self.world.set_arm_joints(q)
        self.world.advance(0.4)
        return q, tcp

    def move(self, site_tcp, q, rot, pos, duration_s: float = 1.0) -> np.ndarray:
        t = np.eye(4)
        t[:3, :3] = rot
        t[:3, 3] = pos
        return scripts.follow(self.world, [scripts.Waypoint(duration_s, t)], site_tcp, q)

    def contact_point_in_ft(self, geoms: set[str]) -> np.ndarray:
        """Force-weighted mean position of the contacts between the plate and the given geoms, FT300 frame."""
        t = self.world.ft300_pose()
        pts, wts = [], []
        for c in self.world.contacts():
            if "probe_plate" in (c.geom1, c.geom2) and ({c.geom1, c.geom2} & geoms):
                pts.append(c.pos_m)
                wts.append(c.normal_n)
        assert pts, f"no contact between the plate and {sorted(geoms)}"
        p = np.average(np.array(pts), axis=0, weights=np.array(wts))
        return t[:3, :3].T @ (p - t[:3, 3])


TIP_ROT = scripts.fingertip_orientation(math.radians(45.0), 0.0)
SURFACE = np.array([scenes.PROBE_X_M, scenes.PROBE_Y_M, scenes.PROBE_TOP_Z_M])


def _press_tip_to_depth(rig, depth_m: float, tol_m: float = 3e-4):
    """Press the index fingertip down until the surface under it has given depth_m (closed loop on depth)."""
    rig.set_hand(scripts.PAGE_FLIP_HAND)
    above = SURFACE + [0.0, 0.0, PAD_RADIUS_M + 0.02]
    q, tcp = rig.pose_at("index_tip", TIP_ROT, above)
    free = rig.ft_mean()
    cmd = depth_m
    for _ in range(4):
        q = rig.move(tcp, q, TIP_ROT, SURFACE + [0.0, 0.0, PAD_RADIUS_M - cmd], duration_s=0.6)
        rig.world.advance(0.4)
        got = rig.plate_depth_m()
        if abs(got - depth_m) < tol_m:
            return free, got, q, tcp
        cmd += depth_m - got  # the finger and the arm give a little under load
    raise AssertionError(f"could not press the surface {depth_m * 1000:.1f} mm deep (got {got * 1000:.2f} mm)")


def test_fingertip_pressed_1cm_into_stiffness_k_reads_k_times_1cm_on_ft300_and_rh56(rig):
    free, depth, _, _ = _press_tip_to_depth(rig, 0.010)
    expect_n = K_N_M * 0.010
    w = rig.ft_mean() - free  # bias and the hand's weight cancel
    f_world = rig.world.ft300_pose()[:3, :3] @ w[:3]
    # The FT300 reports the load on the sensor: the surface pushes the fingertip up (+z, world).
    assert f_world[2] == pytest.approx(expect_n, rel=0.05)
    assert abs(f_world[0]) < 0.1 * expect_n and abs(f_world[1]) < 0.1 * expect_n
    forces_g = rig.hand.read_forces()
    assert forces_g[3] * GRAM_FORCE_N == pytest.approx(expect_n, rel=0.05)  # index FORCE_ACT, grams
    assert max(forces_g[:3]) == 0 and forces_g[4] == 0  # the fist and the thumb touch nothing


def test_torque_about_ft300_origin_is_lever_arm_cross_force_fingertip_and_palm(rig):
    # fingertip contact
    free, _, _, _ = _press_tip_to_depth(rig, 0.006)
    w_tip = rig.ft_mean() - free
    p_tip = rig.contact_point_in_ft({"index_pad", "index_dist_g"})
    np.testing.assert_allclose(w_tip[3:], np.cross(p_tip, w_tip[:3]), atol=0.03 * np.linalg.norm(w_tip[3:]) + 0.01)
    # palm contact: the little-finger edge of the palm pressed down (the FT300 body is wider than the palm
    # is thick, so the palm's flat face cannot reach a surface first)
    rig.set_hand((1000, 1000, 1000, 1000, 1000, 1000))
    rot = np.column_stack([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])  # hand -x down, fingers to -x
    palm_c = np.array([0.0, 0.0, 0.012 + PALM_HALF_M[2]])
    # place the FT300 frame so the palm's centre is over the plate's centre
    above = SURFACE + [0.0, 0.0, PALM_HALF_M[0] + 0.02] - rot @ palm_c
    q, tcp = rig.pose_at("ft300", rot, above)
    free = rig.ft_mean()
    q = rig.move(tcp, q, rot, above - [0.0, 0.0, 0.02 + 0.005], duration_s=0.6)
    rig.world.advance(0.4)
    w_palm = rig.ft_mean() - free
    p_palm = rig.contact_point_in_ft({"palm"})
    assert np.linalg.norm(w_palm[:3]) > 2.0
    np.testing.assert_allclose(w_palm[3:], np.cross(p_palm, w_palm[:3]), atol=0.03 * np.linalg.norm(w_palm[3:]) + 0.01)
    # the torque-to-force ratios are the lever arms, and they differ: the fingertip is far out, the palm close
    ratio_tip = np.linalg.norm(w_tip[3:]) / np.linalg.norm(w_tip[:3])
    ratio_palm = np.linalg.norm(w_palm[3:]) / np.linalg.norm(w_palm[:3])
    lever = lambda p, f: np.linalg.norm(np.cross(p, f / np.linalg.norm(f)))  # noqa: E731
    assert ratio_tip == pytest.approx(lever(p_tip, w_tip[:3]), rel=0.05)
    assert ratio_palm == pytest.approx(lever(p_palm, w_palm[:3]), rel=0.05)
    assert ratio_tip > 1.5 * ratio_palm


def test_sliding_fingertip_feels_friction_opposing_the_motion(rig):
    free, _, q, tcp = _press_tip_to_depth(rig, 0.006)
    start = SURFACE + [0.0, 0.0, PAD_RADIUS_M - 0.006]
    for direction in (np.array([1.0, 0.0, 0.0]), np.array([0.0, -1.0, 0.0])):
        # slide 4 cm; read through the driver halfway, while the fingertip moves at full speed (4.2 cm/s;
        # the world pauses inside the callback and the twin streams the paused state)
        got = {}

        def read_midway(t_s, got=got):
            if not got and t_s >= 0.75:
                got["w"] = rig.ft_mean() - free
                got["v"] = rig.world.site_velocity("index_tip")

        q = scripts.follow(
            rig.world, [scripts.Waypoint(1.5, _pose(TIP_ROT, start + 0.04 * direction))], tcp, q, on_period=read_midway
        )
        w, v = got["w"], got["v"]
        assert v @ direction > 0.03, f"the fingertip was not sliding ({v} m/s)"
        f = rig.world.ft300_pose()[:3, :3] @ w[:3]
        tangential = f - f[2] * np.array([0.0, 0.0, 1.0])
        assert f[2] > 1.0, "the fingertip lost the surface"
        assert tangential @ direction < 0, f"friction {tangential} does not oppose the motion {direction}"
        assert np.linalg.norm(tangential) == pytest.approx(MU * f[2], rel=0.15)  # sliding: on the cone's edge
        # come back for the next direction
        q = scripts.follow(rig.world, [scripts.Waypoint(0.8, _pose(TIP_ROT, start))], tcp, q)


def _pose(rot, pos) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = rot
    t[:3, 3] = pos
    return t


def test_free_space_wrench_is_payload_gravity_and_tare_recovers_hand_mass_and_com(rig):
    rig.set_hand(scripts.PAGE_FLIP_HAND)
    tcp_ft = np.array([0.0, 0.0, FT300_ORIGIN_Z_M, 0.0, 0.0, 0.0])
    centre = np.array([-0.45, -0.13, 0.45])
    state = {"q": np.array(HOME_Q_RAD)}

    def move_to(r_base_sensor):
        q = ik.solve(_pose(r_base_sensor, centre), state["q"], tcp_ft, max_iter=500)
        rig.world.set_arm_joints(q)
        rig.world.advance(0.3)
        state["q"] = q

    poses = tare.scripted_orientations()
    wrenches, grav = collect_readings(rig.ft, poses, move_to, samples_per_pose=10, settle_s=0.03)
    mass, com = rig.world.payload_truth()
    res = tare.fit_tare(wrenches, grav)
    assert res.mass_kg == pytest.approx(mass, rel=0.01)
    np.testing.assert_allclose(res.com_m, com, atol=0.002)
    np.testing.assert_allclose(res.bias[:3], rig.ft_twin.bias[:3], atol=0.05)
    np.testing.assert_allclose(res.bias[3:], rig.ft_twin.bias[3:], atol=0.005)
    # and the free-space reading minus the bias is exactly the payload's gravity wrench
    move_to(poses[0])
    g = rig.world.gravity_in_ft()
    expect = np.concatenate([mass * g, np.cross(com, mass * g)])
    got = rig.ft_mean() - rig.ft_twin.bias
    np.testing.assert_allclose(got[:3], expect[:3], atol=0.05)
    np.testing.assert_allclose(got[3:], expect[3:], atol=0.004)


@settings(max_examples=150, deadline=None)
@given(st.lists(st.floats(-2 * math.pi, 2 * math.pi), min_size=6, max_size=6))
def test_kinematics_fk_equals_mujoco_flange_pose(q):
    world = _kin_world()
    with world.lock:
        world.data.qpos[world._arm_qadr] = q
        mujoco.mj_kinematics(world.model, world.data)
        t = world._site_pose(world._flange_site)
    ref = fk(q)
    np.testing.assert_allclose(t[:3, 3], ref[:3, 3], atol=1e-9)
    np.testing.assert_allclose(t[:3, :3], ref[:3, :3], atol=1e-9)


_KIN: list[World] = []


def _kin_world() -> World:
    if not _KIN:
        _KIN.append(World(WorldConfig(task="probe")))
    return _KIN[0]
