"""The scripted operator against a stand-in host, in lockstep on one thread (fast: no ptys, no sockets).

For developing and property-testing the operator's tasks many seeds at a time; the real proof is the
end-to-end run through the real host stack (tests/host/test_teleop_twin_e2e.py, tests/bench/
bench_operator.py). The stand-in keeps the host's algorithms: the arm path (`paths.arm.ArmPath`, the
true alignment, its force limit), the retargeting of the hand model's true pose (`paths.retarget`,
default calibration), the wrench mapping (`paths.wrench_map`, on the world's FT300 reading minus its
free-air value) and the haptics mapping (`paths.haptics`). It leaves out the drivers, the glove's IMU
fusion, the servo and UR twins' dynamics and every transport delay.
"""

from __future__ import annotations

import collections
import math

import numpy as np

from glovity.devices.arm import kinematics as kin
from glovity.devices.tracker.base import PoseSample
from glovity.world import operator as op
from glovity.world.model import WorldConfig
from glovity.world.world import World

GRAM_FORCE_N = 9.80665e-3


def tracker_alignment():
    """base <- tracker (the FrameAlignment the host uses on the twin)."""
    from glovity.paths.arm import FrameAlignment

    return FrameAlignment(op.rz(op.TRACKER_YAW_DEG), np.array(op.TRACKER_TRANSLATION_M), 0.0, "world twin tracker")


def twin_arm_limits():
    """The arm path's limits for the world twin's tasks: the default workspace and speeds, the force stop at
    40 N and 8 N*m of compensated FT300 wrench. The page flip needs more than the default 3 N*m: the
    fingertip is about 0.19 m from the FT300's origin, and the scripted flip (no limits) peaks at 25 N and
    4.6 N*m while it buckles and sweeps the page."""
    from glovity.paths.arm_limits import ArmLimitsConfig

    return ArmLimitsConfig(force_limit_n=op.FORCE_STOP_N, torque_limit_nm=op.TORQUE_STOP_NM)


class LockstepSenses(op.Senses):
    def __init__(self, rig: LockstepRig) -> None:
        self.rig = rig

    def felt_deg(self):
        return self.rig.felt.copy()

    def erm(self):
        return self.rig.erm.copy()

    def truth(self, what: str) -> np.ndarray:
        return truth_of(self.rig.world, what)

    def task_status(self) -> dict:
        return self.rig.world.task_status()

    def ft_truth(self):
        return self.rig.world.ft_wrench()

    def names(self):
        return self.rig.world.body_names


def truth_of(world, what: str) -> np.ndarray:
    """A site's position, else a body's (robot base frame)."""
    import mujoco

    if mujoco.mj_name2id(world.model, mujoco.mjtObj.mjOBJ_SITE, what) >= 0:
        return world.site_pose(what)[:3, 3]
    return world.body_pose(what).pos_m


class LockstepBody(op.Body):
    def __init__(self, rig: LockstepRig) -> None:
        self.rig = rig

    def wrist(self, position_m, quat_wxyz, clutch: bool) -> None:
        self.rig.wrist = (np.asarray(position_m, dtype=float).copy(), np.asarray(quat_wxyz, dtype=float), clutch)

    def fingers(self, ramp_s: float = 0.4, **pose) -> None:
        self.rig.finger_pose = dict(op.HAND_OPEN, **pose)


class LockstepRig:
    def __init__(self, task: str, seed: int, feedback: bool = True, delay_s: float = 0.0, **operator_kw) -> None:
        from glovity.paths.arm import ArmPath, ArmPathConfig
        from glovity.paths.haptics import HapticsConfig
        from glovity.paths.retarget import RetargetCalibration, load_profile
        from glovity.paths.wrench_map import WrenchMapper, load_map_config

        self.world = World(WorldConfig(task=task, seed=seed))
        q = op.ready_joints(self.world, task)
        self.world.set_arm_joints(q)
        self.world.set_hand_targets(op.ready_hand_targets(task))
        self.world.advance(0.5)
        self.path = ArmPath(ArmPathConfig(limits=twin_arm_limits()), tracker_alignment())
        self.mapper = WrenchMapper(load_map_config())
        self.haptics = HapticsConfig()
        self.profile = load_profile("rh56_right")
        self.cal = RetargetCalibration()
        self.felt = np.array(self.mapper.neutral_deg, dtype=float)
        self.erm = np.zeros(5)
        self.wrist = None
        self.finger_pose = dict(op.HAND_OPEN)
        self._ft0 = self.world.ft_wrench()
        # transport and filter delays of the real stack, lumped: arm targets and what is felt arrive late
        self.delay_s = delay_s
        self._arm_q = collections.deque()
        self._felt_q = collections.deque()
        self.operator = op.Operator(
            op.OperatorConfig(task=task, feedback=feedback, seed=seed, **operator_kw),
            LockstepSenses(self),
            LockstepBody(self),
        )

    def _hand(self) -> None:
        from glovity.paths.retarget import HandInputs, retarget

        p = self.finger_pose
        pinch = max(0.0, min(1.0, 1.0 - p["pinch_mm"] / 40.0))
        inp = HandInputs(tuple(p["bends_deg"]), p["thumb_bend_deg"], p["thumb_rot_deg"], pinch)
        self.world.set_hand_targets(retarget(inp, self.cal, self.profile))

    def _feel(self, dt: float) -> None:
        from glovity.paths.haptics import rh56_forces_to_erm

        w = self.world.ft_wrench() - self._ft0
        pads = self.world.pad_forces_n()
        g = [pads[n] / GRAM_FORCE_N for n in ("little", "ring", "middle", "index", "thumb")] + [0.0]
        t = self.world.time_s
        self._felt_q.append((t, self.mapper.map(w), np.array(rh56_forces_to_erm(g, self.haptics))))
        while self._felt_q and self._felt_q[0][0] <= t - self.delay_s + 1e-9:
            _, target, erm = self._felt_q.popleft()
            a = 1.0 - math.exp(-dt / 0.03)  # the servos' time constant
            self.felt = self.felt + a * (target - self.felt)
            self.erm = erm

    def run(self, period_s: float = 0.01) -> dict:
        from glovity.paths.arm import ArmFeedback

        w = self.world
        q_prev, _ = w.arm_state()
        engaged_once = False
        while self.operator.result is None:
            t = w.time_s
            self.operator.step(t)
            p, q, clutch = self.wrist
            sample = PoseSample(t, p, q, True, 0, clutch)
            qa, _ = w.arm_state()
            fb = ArmFeedback(qa, kin.fk_pose(qa, np.zeros(6)))
            if clutch and self.path.state in ("disengaged", "force_stop") and not engaged_once:
                ok, why = self.path.engage(t, fb, sample)
                engaged_once = ok
            elif not clutch:  # the clutch released: the next press (false -> true) engages again, as on the host
                if self.path.state != "disengaged":
                    self.path.disengage()
                engaged_once = False
            cmd = self.path.step(t, sample, fb)
            self._arm_q.append((t, cmd))
            while self._arm_q and self._arm_q[0][0] <= t - self.delay_s + 1e-9:
                _, c = self._arm_q.popleft()
                if c.moving:
                    w.set_arm_target(c.q_rad, (c.q_rad - q_prev) / period_s)
                    q_prev = c.q_rad
                else:
                    w.set_arm_target(q_prev, np.zeros(6))
            self.path.note_force(w.ft_wrench() - self._ft0, t)
            self._hand()
            w.advance(period_s)
            self._feel(period_s)
        r = dict(self.operator.result)
        r["arm_path_state"] = self.path.state
        return r
