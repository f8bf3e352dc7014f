"""The world twin: scenes and detectors, the scripted page flip, the arm backend, the RH56 plant, real time."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from glovity.devices.arm.backend import ArmBackend
from glovity.devices.rh56.driver import RH56, RH56Config
from glovity.errors import ConfigError
from glovity.world import scenes, scripts
from glovity.world.devices import MujocoArmBackend, world_rh56_twin
from glovity.world.host import WorldTwinConfig
from glovity.world.model import PALM_HALF_M, PAD_RADIUS_M, WorldConfig, build_mjcf
from glovity.world.world import HOME_Q_RAD, World


def wait_for(cond, timeout_s: float = 5.0, what: str = "condition"):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        v = cond()
        if v:
            return v
        time.sleep(0.01)
    raise AssertionError(f"timed out waiting for {what}")


# -- page flip ------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", [3, 4])  # album raised 0.4 cm and 4.7 cm
def test_scripted_press_slide_and_sweep_flips_the_page(seed):
    world = World(WorldConfig(task="page-flip", seed=seed))
    status = scripts.run_page_flip(world, seed)
    assert status["max_lift_m"] > 0.03, "pressing and sliding did not lift the page"
    assert status["success"], status
    assert status["angle_deg"] > 170.0  # lying on the other half


def test_sweeping_without_the_press_and_slide_does_not_flip_the_page():
    world = World(WorldConfig(task="page-flip", seed=3))
    status = scripts.run_page_flip(world, 3, press_m=-0.008)  # the fingertip passes 5 mm over the page
    assert status["max_lift_m"] < 0.005
    assert not status["success"]


def test_page_flip_scene_raise_is_drawn_from_the_seed_within_0_to_5_cm():
    raises = [scenes.page_raise_m(s) for s in range(50)]
    assert all(0.0 <= r <= 0.05 for r in raises)
    assert max(raises) - min(raises) > 0.03
    assert scenes.page_raise_m(7) == scenes.page_raise_m(7)
    a, b = build_mjcf(WorldConfig(task="page-flip", seed=1)), build_mjcf(WorldConfig(task="page-flip", seed=4))
    assert a != b


# -- handover and pinch detectors -------------------------------------------------------------

PALM_UP = np.column_stack([[0.0, 1.0, 0.0], [0.0, 0.0, -1.0], [-1.0, 0.0, 0.0]])  # fingers to -x, palm up


def _palm_up_world(task: str, **kw) -> tuple[World, np.ndarray]:
    from glovity.world import ik

    world = World(WorldConfig(task=task, **kw))
    world.set_hand_targets([1000] * 6)
    world.advance(0.3)
    t = np.eye(4)
    t[:3, :3] = PALM_UP
    t[:3, 3] = (-0.45, -0.13, 0.30)
    q = ik.solve(t, HOME_Q_RAD, [0, 0, 0.0375, 0, 0, 0], max_iter=500)
    world.set_arm_joints(q)
    world.advance(0.2)
    palm_face = world.ft300_pose() @ np.array([0.0, -PALM_HALF_M[1], 0.012 + PALM_HALF_M[2], 1.0])
    return world, palm_face[:3]


def _place_free_body(world: World, body: str, pos) -> None:
    import mujoco

    with world.lock:
        m, d = world.model, world.data
        j = m.body_jntadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, body)]
        a, v = m.jnt_qposadr[j], m.jnt_dofadr[j]
        d.qpos[a : a + 3] = pos
        d.qpos[a + 3 : a + 7] = (1, 0, 0, 0)
        d.qvel[v : v + 6] = 0
        mujoco.mj_forward(m, d)


def test_handover_succeeds_when_the_hand_lets_go_only_after_the_receiver_pulls():
    world, palm = _palm_up_world("handover", pull_delay_s=0.4, pull_force_n=8.0)
    _place_free_body(world, "toy", palm + [0.0, -0.012, scenes.TOY_SIZE_M[2] + 0.001])
    world.advance(0.3)
    assert world.task_status()["phase"] == "held"
    world.advance(0.3)
    st = world.task_status()
    assert st["phase"] == "pulling" and st["pull_started_s"] is not None
    world.advance(1.5)  # the pull slides the toy off the open hand; the receiver takes it
    st = world.task_status()
    assert st["success"] and st["phase"] == "received"
    assert st["released_s"] > st["pull_started_s"]
    toy = world.body_pose("toy").pos_m
    assert np.linalg.norm(toy - np.array(scenes.RECEIVER_M)) < 0.1


def test_handover_fails_when_the_hand_lets_go_before_the_pull():
    world, palm = _palm_up_world("handover", pull_delay_s=2.0)
    _place_free_body(world, "toy", palm + [0.0, -0.012, scenes.TOY_SIZE_M[2] + 0.001])
    world.advance(0.3)
    assert world.task_status()["phase"] == "held"
    q, _ = world.arm_state()
    world.set_arm_target(q + [0.0, 0.0, 0.0, 0.0, 0.0, 2.2])  # roll the palm over: the toy falls off
    world.advance(4.5)
    st = world.task_status()
    assert st["phase"] == "dropped" and not st["success"]
    assert st["pull_started_s"] is None


def test_pinch_detector_needs_lift_carry_and_a_thumb_and_finger_touch():
    world = World(WorldConfig(task="pinch", seed=2))
    world.advance(0.3)
    assert world.task_status()["phase"] == "lying"
    # carried without being pinched (teleported up and away): not a success
    start = world.body_pose("card").pos_m
    _place_free_body(world, "card", start + [0.12, 0.0, 0.08])
    world.advance(0.02)
    st = world.task_status()
    assert not st["success"] and st["lift_m"] > 0.05 and st["carry_m"] > 0.1 and not st["pinched"]


# -- the arm backend --------------------------------------------------------------------------


def test_mujoco_backend_follows_a_servoj_like_joint_trajectory_within_1_5_mrad():
    world = World(WorldConfig(task="probe"))
    backend: ArmBackend = MujocoArmBackend(world, steps_world=True)
    q0 = np.array(HOME_Q_RAD)
    amp = np.array([0.4, 0.3, 0.3, 0.5, 0.5, 0.8])
    dt = 0.002
    worst = 0.0
    w = 2 * math.pi * 0.25
    for k in range(1, 1500):  # 3 s at 500 Hz from rest, up to 1.3 rad/s
        t = k * dt
        q = q0 + amp * (1.0 - np.cos(w * t))
        qd = amp * w * np.sin(w * t)
        backend.command(q, qd)
        backend.step(dt)
        s = backend.read()
        worst = max(worst, float(np.max(np.abs(s.q_rad - q))))
    assert worst < 1.5e-3
    np.testing.assert_allclose(s.tcp_wrench_base, 0.0, atol=1e-9)  # free space: no contact wrench
    assert s.contact_force_n == 0.0


def test_mujoco_backend_reports_the_contact_wrench_at_the_tcp_in_base_axes():
    from glovity.world import ik

    world = World(WorldConfig(task="probe", probe_stiffness_n_m=800.0))
    world.set_hand_targets(scripts.PAGE_FLIP_HAND)
    world.advance(0.6)
    tcp = scripts.tcp_offset_of(world, "index_tip")
    backend = MujocoArmBackend(world, tcp_offset=tcp, steps_world=True)
    rot = scripts.fingertip_orientation(math.radians(45), 0.0)
    surface = np.array([scenes.PROBE_X_M, scenes.PROBE_Y_M, scenes.PROBE_TOP_Z_M])
    above, pressed = np.eye(4), np.eye(4)
    above[:3, :3] = pressed[:3, :3] = rot
    above[:3, 3] = surface + [0, 0, PAD_RADIUS_M + 0.02]
    pressed[:3, 3] = surface + [0, 0, PAD_RADIUS_M - 0.008]
    world.set_arm_joints(ik.solve(above, HOME_Q_RAD, tcp, max_iter=500))
    q, _ = world.arm_state()
    scripts.follow(world, [scripts.Waypoint(1.0, pressed)], tcp, q)
    world.advance(0.3)
    s = backend.read()
    depth = -float(world.data.qpos[world.model.jnt_qposadr[world._mj.mj_name2id(world.model, 3, "probe_z")]])
    # the surface pushes the fingertip up with k * depth; the contact is at the TCP, so almost no torque
    assert s.tcp_wrench_base[2] == pytest.approx(800.0 * depth, rel=0.03)
    assert np.linalg.norm(s.tcp_wrench_base[3:]) < 0.02 * 6
    assert s.contact_force_n == pytest.approx(np.linalg.norm(s.tcp_wrench_base[:3]), rel=0.2)


# -- the RH56 twin on the world -----------------------------------------------------------------


def test_rh56_commands_become_world_finger_targets_and_faults_still_hold():
    world = World(WorldConfig(task="probe"))
    world.start()
    twin = world_rh56_twin(world)
    twin.start()
    try:
        with RH56(RH56Config(port=twin.path)) as hand:
            hand.set_angles([0, 200, 400, 600, 800, 1000])
            target = np.array([0, 200, 400, 600, 800, 1000])
            wait_for(lambda: np.max(np.abs(world.hand_angles() - target)) < 15, 5, "fingers")
            # what the hand reports is the world's angle a moment later (CI: 15 read while the world was at
            # 14.x): wait on the reply itself, which is what is asserted
            wait_for(lambda: np.max(np.abs(np.array(hand.read_angles()) - target)) < 15, 5, "reported angles")
            got = hand.read_angles()
            assert np.max(np.abs(np.array(got) - target)) < 15
            assert hand.read_forces() == (0, 0, 0, 0, 0, 0)  # nothing touches the pads
            twin.inject_error(3, 0x01)  # stall on the index
            before = world.hand_angles()[3]
            hand.set_angles([None, None, None, 1000, None, None])
            time.sleep(0.3)
            assert hand.read_status()[3] == 7
            assert abs(world.hand_angles()[3] - before) < 5  # the faulted actuator holds
            hand.clear_error()
            wait_for(lambda: world.hand_angles()[3] > 990, 5, "index reopens after clear_error")
    finally:
        twin.stop()
        world.stop()


# -- real time and thread safety ----------------------------------------------------------------


def test_world_steps_in_real_time_and_snapshots_are_consistent_from_another_thread():
    world = World(WorldConfig(task="page-flip", seed=1))
    errors = []
    stop = threading.Event()

    def reader():
        while not stop.is_set():
            s = world.snapshot()
            try:
                assert {"album", "page_0", "rh56", "index_dist", "ft300_tool"} <= set(s.bodies)
                assert s.ft300_wrench.shape == (6,) and s.hand_angles.shape == (6,)
                assert np.isfinite(s.bodies["page_0"].pos_m).all()
            except AssertionError as exc:
                errors.append(exc)
            time.sleep(0.002)

    th = threading.Thread(target=reader)
    world.start()
    th.start()
    try:
        t0, s0 = time.monotonic(), world.time_s
        time.sleep(1.5)
        rtf = (world.time_s - s0) / (time.monotonic() - t0)
    finally:
        stop.set()
        th.join()
        world.stop()
    assert not errors
    st = world.stats.as_dict()
    assert rtf < 1.1  # paced: never ahead of the clock
    assert st["cpu_share_of_real_time"] < 1.0  # its own steps cost less than the time they simulate
    # In real time, or it says it fell behind: at load 10 on two cores the thread got the CPU for 0.44 of
    # real time (make test, 15 other processes); the real-time factor is bench_world.py's figure.
    assert rtf > 0.9 or st["late_resets"] > 0, (rtf, st)
    assert st["steps"] >= 1300 * min(1.0, rtf / 0.9)


def test_world_twin_config_refuses_a_non_loopback_address():
    with pytest.raises(ConfigError, match="loopback"):
        WorldTwinConfig(address="192.168.1.5").validate()
    with pytest.raises(ConfigError, match="task"):
        WorldTwinConfig(task="juggle").validate()


def test_glovity_twin_world_serves_the_ft300_and_rh56_and_stops_on_sigterm():
    from glovity.devices.ft300.driver import FT300, FT300Config

    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        [
            *[sys.executable, "-m", "glovity", "twin", "world", "--task", "probe", "--seed", "2", "--print-hz", "2"],
            *["--address", "auto"],  # the UR twin's ports are fixed: a free 127.0.0.x, parallel-safe
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    try:
        info = json.loads(proc.stdout.readline())
        assert info["device"] == "world" and info["task"] == "probe" and info["address"].startswith("127.0.0.")
        assert info["ur"]["address"] == info["address"] and info["ur"]["clock"] == "hosted"
        assert info["physics_hz"] >= 500
        with FT300(FT300Config(port=info["ft300"]["port"])) as ft:
            s = ft.wait_sample(1.0)
            assert s is not None and 5.0 < np.linalg.norm(s.wrench[:3]) < 12.0  # the hand's weight and the bias
        with RH56(RH56Config(port=info["rh56"]["port"])) as hand:
            assert len(hand.read_angles()) == 6
        status = json.loads(proc.stdout.readline())
        assert status["event"] == "status" and status["physics"]["real_time_factor"] > 0.8
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=10)
        assert proc.returncode == 130, err  # stopped by a signal, like every glovity command
        last = json.loads(out.strip().splitlines()[-1])
        assert last["event"] == "stopped" and last["physics_running"] is False
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_glovity_wrench_tare_world_recovers_the_models_hand_mass_and_com():
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "glovity",
            "wrench",
            "tare",
            "--world",
            "--json",
            "--no-save",
            "--samples",
            "10",
            "--settle-s",
            "0.05",
        ],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    ).stdout
    res = json.loads(out.strip().splitlines()[-1])
    truth = res["world_truth"]
    assert res["meta"]["source"] == "world"
    assert res["mass_kg"] == pytest.approx(truth["mass_kg"], rel=0.01)
    np.testing.assert_allclose(res["com_m"], truth["com_m"], atol=0.002)
    np.testing.assert_allclose(res["bias"][:3], truth["bias"][:3], atol=0.1)


def test_a_world_twin_whose_stop_hangs_exits_anyway_after_its_stop_timeout():
    # Regression: a `glovity twin world` whose parent was gone (stdin closed) hung in stop() and, an orphan,
    # kept stepping the physics at half a core for 40 minutes (it loaded every later test on the machine).
    code = (
        "import sys, time\n"
        "import glovity.world.host as h\n"
        "h.STOP_TIMEOUT_S = 1.0\n"
        "h.WorldTwinHost.stop = lambda self: time.sleep(600)\n"
        "sys.exit(h.serve_world(h.WorldTwinConfig(devices=()), status_period_s=60, duration_s=0.2))\n"
    )
    t0 = time.monotonic()
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1, proc.stderr[-2000:]
    assert "stopping took more than 1 s" in proc.stderr
    assert time.monotonic() - t0 < 100  # not the 600 s the stop would have taken
