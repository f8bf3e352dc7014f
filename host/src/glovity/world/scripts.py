"""Scripted arm motions in the world: fingertip poses -> numeric IK -> joint targets, in lockstep.

`follow(world, waypoints, tcp_offset, q)` moves the TCP (for example the index fingertip) through
timed waypoints with a cosine blend, solving the IK every control period and sending joint targets
plus their velocity, as servoJ would. `page_flip_waypoints(seed)` is the scripted page flip the
feasibility test runs: press the index fingertip on the page near its free edge, slide it 7 cm
toward the spine (the page buckles up), lift 1 cm and sweep over the spine (the fingertip pushes
the raised page over), then rise away.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from glovity.devices.arm.kinematics import fk, matrix_to_pose
from glovity.world import ik, scenes

CONTROL_PERIOD_S = 0.002  # the UR's 500 Hz


@dataclass(frozen=True)
class Waypoint:
    t_s: float  # time at which the TCP reaches the pose (from the script's start)
    pose: np.ndarray  # 4x4 TCP pose in the base frame


def tcp_offset_of(world, site: str) -> np.ndarray:
    """[x, y, z, rx, ry, rz] of a site (e.g. 'index_tip') in the flange frame, at the hand's current pose."""
    return matrix_to_pose(np.linalg.inv(world.flange_pose()) @ world.site_pose(site))


def follow(world, waypoints, tcp_offset, q_start, on_period=None) -> np.ndarray:
    """Drive the arm through the waypoints from the current pose (lockstep: steps the world itself)."""
    q = np.asarray(q_start, dtype=float).copy()
    t = 0.0
    t_prev = 0.0
    p_prev = fk(q, tcp_offset)
    for wp in waypoints:
        seg = max(wp.t_s - t_prev, CONTROL_PERIOD_S)
        while t < wp.t_s - 1e-9:
            t += CONTROL_PERIOD_S
            s = min(1.0, (t - t_prev) / seg)
            s = 0.5 - 0.5 * math.cos(math.pi * s)
            target = p_prev.copy()
            target[:3, 3] = p_prev[:3, 3] + (wp.pose[:3, 3] - p_prev[:3, 3]) * s
            # orientation: waypoints of one script share it, so interpolate only when it changes
            if not np.allclose(p_prev[:3, :3], wp.pose[:3, :3]):
                target[:3, :3] = wp.pose[:3, :3] if s >= 1.0 else _slerp(p_prev[:3, :3], wp.pose[:3, :3], s)
            q_new = ik.solve(target, q, tcp_offset, tol_m=1e-6, tol_rad=1e-6, max_iter=300)
            world.set_arm_target(q_new, (q_new - q) / CONTROL_PERIOD_S)
            q = q_new
            world.advance(CONTROL_PERIOD_S)
            if on_period is not None:
                on_period(t)
        p_prev = wp.pose
        t_prev = wp.t_s
    return q


def _slerp(r0: np.ndarray, r1: np.ndarray, s: float) -> np.ndarray:
    from glovity.devices.arm.kinematics import matrix_to_rotvec, rotvec_to_matrix

    return rotvec_to_matrix(matrix_to_rotvec(r1 @ r0.T) * s) @ r0


def fingertip_orientation(pitch_down_rad: float, yaw_rad: float) -> np.ndarray:
    """Orientation of a fingertip site: the finger points along yaw (world), pitched down; pad faces down."""
    zd = np.array([-math.cos(pitch_down_rad), 0.0, -math.sin(pitch_down_rad)])
    yd = np.array([-math.sin(pitch_down_rad), 0.0, math.cos(pitch_down_rad)])
    r_local = np.column_stack([np.cross(yd, zd), yd, zd])
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return rz @ r_local


PAGE_FLIP_HAND = (0, 0, 0, 850, 1000, 1000)  # fist, index almost straight, thumb open and not opposed


def page_flip_waypoints(seed: int, press_m: float = 0.003, slide_m: float = 0.07) -> list[Waypoint]:
    """Index-fingertip waypoints of the scripted page flip for the page-flip scene of `seed`."""
    h = scenes.page_raise_m(seed)
    ztop = scenes.PAD_THICKNESS_M + scenes.ALBUM_BASE_THICKNESS_M + h + 2 * scenes.PAGE_HALF_THICKNESS_M
    xs, ys = scenes.ALBUM_SPINE_XY_M
    r = fingertip_orientation(math.radians(45.0), scenes.ALBUM_YAW_RAD)
    c, s = math.cos(scenes.ALBUM_YAW_RAD), math.sin(scenes.ALBUM_YAW_RAD)

    def pose(u: float, z: float) -> np.ndarray:
        # u: album-frame x (toward the landing half), measured from the spine
        t = np.eye(4)
        t[:3, :3] = r
        t[:3, 3] = (xs + c * u, ys + s * u, z)
        return t

    u0 = -(2 * scenes.ALBUM_HALF_M) + 0.04  # 4 cm in from the page's free edge
    return [
        Waypoint(1.0, pose(u0, ztop + 0.04)),
        Waypoint(2.0, pose(u0, ztop - press_m)),  # press (the pad under the album gives)
        Waypoint(3.5, pose(u0 + slide_m, ztop - press_m)),  # slide back toward the spine: the page buckles up
        Waypoint(3.8, pose(u0 + slide_m, ztop + 0.01)),  # lift off
        Waypoint(5.3, pose(0.10, ztop + 0.01)),  # sweep: the fingertip pushes the raised page over the spine
        Waypoint(6.3, pose(0.22, ztop + 0.03)),
        Waypoint(7.3, pose(0.22, ztop + 0.15)),  # rise away; the page falls onto the other half
        Waypoint(8.3, pose(0.22, ztop + 0.15)),
    ]


def start_above(world, waypoints, tcp_offset, q_seed, clearance_m: float = 0.05) -> np.ndarray:
    """Put the arm (reset, at rest) `clearance_m` above the first waypoint; returns its joints."""
    t = waypoints[0].pose.copy()
    t[2, 3] += clearance_m
    q = ik.solve(t, q_seed, tcp_offset, max_iter=500)
    world.set_arm_joints(q)
    return q


def run_page_flip(world, seed: int, press_m: float = 0.003) -> dict:
    """Set the hand, run the scripted flip in lockstep, return the detector's status."""
    from glovity.world.world import HOME_Q_RAD

    world.set_hand_targets(PAGE_FLIP_HAND)
    world.advance(0.6)  # the fingers reach the pose
    tcp = tcp_offset_of(world, "index_tip")
    wps = page_flip_waypoints(seed, press_m=press_m)
    q = start_above(world, wps, tcp, HOME_Q_RAD)
    follow(world, wps, tcp, q)
    return world.task_status()


class TareWorld:
    """An FT300 twin on a world whose arm holds the sensor at each asked orientation, in free space.

    What `glovity wrench tare --world` runs: `start()` returns the twin's port for the real FT300
    driver, `move_to(R_base_sensor)` puts the arm there (IK, then a settle in lockstep), `truth()`
    gives the model's payload (mass and centre of mass below the FT300 origin) and the twin's bias.
    """

    def __init__(self, centre_m=(-0.45, -0.13, 0.45), settle_s: float = 0.3, seed: int = 0) -> None:
        self.centre_m = np.asarray(centre_m, dtype=float)
        self.settle_s = settle_s
        self.seed = seed
        self.world = None
        self.twin = None
        self._q = None

    def start(self) -> str:
        from glovity.world.devices import world_ft300_twin
        from glovity.world.model import WorldConfig
        from glovity.world.world import HOME_Q_RAD, World

        self.world = World(WorldConfig(task="probe", seed=self.seed))
        self.world.set_hand_targets(PAGE_FLIP_HAND)
        self.world.advance(0.6)
        self._q = np.array(HOME_Q_RAD)
        self.twin = world_ft300_twin(self.world, seed=self.seed)
        return self.twin.start()

    def move_to(self, r_base_sensor) -> None:
        from glovity.world.model import FT300_ORIGIN_Z_M

        t = np.eye(4)
        t[:3, :3] = r_base_sensor
        t[:3, 3] = self.centre_m
        q = ik.solve(t, self._q, [0.0, 0.0, FT300_ORIGIN_Z_M, 0.0, 0.0, 0.0], max_iter=500)
        self.world.set_arm_joints(q)
        self.world.advance(self.settle_s)
        self._q = q

    def truth(self) -> dict:
        mass, com = self.world.payload_truth()
        return {"mass_kg": mass, "com_m": [float(v) for v in com], "bias": [float(v) for v in self.twin.bias]}

    def stop(self) -> None:
        if self.twin is not None:
            self.twin.stop()
