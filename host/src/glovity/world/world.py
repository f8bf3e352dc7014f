"""The physics world: one MuJoCo model and data behind a lock, stepped in real time or on demand.

Thread model: every access to `data` goes through `world.lock` (an RLock). The real-time thread
(`start()`) takes it for each batch of steps (about 0.1 ms of work every `batch_steps` steps), so a
reader waits at most one batch. Everything here is safe to call from any thread:

- `step(n)`, `advance(dt_s)`: step on the caller's thread (tests, benchmarks, lockstep hosts);
  do not mix with `start()` unless you mean to run faster than real time.
- `snapshot()`: a frozen copy of named body poses, arm and hand state, FT300 reading, contacts and
  the task's detector status.
- `with world.lock: ...world.data...`: direct access, e.g. for `mujoco.Renderer.update_scene`
  (render outside the lock: update_scene copies what it needs).
- arm and hand targets: `set_arm_target`, `set_hand_targets`; state: `arm_state`, `hand_angles`,
  `pad_forces_n`, `ft_wrench`, `gravity_in_ft`, `external_wrench`.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from glovity.world import model as wm
from glovity.world import scenes

log = logging.getLogger(__name__)

LOCK_CHUNK_STEPS = 4  # real-time thread: at most this many steps per lock hold (~1 ms of work)
HOME_Q_RAD = (0.0, -math.pi / 2, math.pi / 2, -math.pi / 2, -math.pi / 2, 0.0)  # tool down, over the table


@dataclass(frozen=True)
class BodyPose:
    pos_m: np.ndarray  # (3,) world (= UR base) frame
    quat_wxyz: np.ndarray  # (4,)


@dataclass(frozen=True)
class Contact:
    geom1: str
    geom2: str
    body1: str
    body2: str
    pos_m: np.ndarray  # (3,) world frame
    force_n: np.ndarray  # (3,) world axes: the force geom1's body exerts on geom2's body
    normal_n: float  # normal force magnitude


@dataclass(frozen=True)
class WorldSnapshot:
    time_s: float  # simulated time
    wall_s: float  # time.monotonic() when taken
    bodies: dict[str, BodyPose]
    arm_q_rad: np.ndarray
    arm_qd_rad_s: np.ndarray
    hand_angles: np.ndarray  # (6,) RH56 register units 0..1000 (1000 open)
    pad_forces_n: dict[str, float]
    ft300_wrench: np.ndarray  # (6,) FT300 frame and sign convention, no bias or noise
    flange_pose: np.ndarray  # 4x4 in the base frame
    contacts: tuple[Contact, ...]
    task: dict


@dataclass
class WorldStats:
    steps: int = 0
    sim_time_s: float = 0.0
    wall_s: float = 0.0  # wall time the real-time thread has run
    step_cpu_s: float = 0.0  # thread CPU time spent in mj_step and hooks (real-time thread)
    late_resets: int = 0  # the real-time loop fell > max_lag_s behind and dropped the backlog
    step_cost_us: deque = field(default_factory=lambda: deque(maxlen=5000))

    def as_dict(self) -> dict:
        costs = np.array(self.step_cost_us) if self.step_cost_us else np.zeros(1)
        rtf = self.sim_time_s / self.wall_s if self.wall_s > 0 else 0.0
        cpu_per_sim = self.step_cpu_s / self.sim_time_s if self.sim_time_s > 0 else 0.0
        return {
            "steps": self.steps,
            "sim_time_s": round(self.sim_time_s, 4),
            "wall_s": round(self.wall_s, 4),
            "real_time_factor": round(rtf, 4),
            "cpu_share_of_real_time": round(cpu_per_sim, 4),  # < 1: keeps up; 0.2 = 5x margin
            "step_cost_us_p50": round(float(np.percentile(costs, 50)), 1),
            "step_cost_us_p99": round(float(np.percentile(costs, 99)), 1),
            "late_resets": self.late_resets,
        }


class World:
    """One MuJoCo world (arm, FT300, hand, scene) and its lock."""

    def __init__(self, config: wm.WorldConfig | None = None) -> None:
        import mujoco

        self._mj = mujoco
        self.config = config or wm.WorldConfig()
        self.config.validate()
        self.mjcf = wm.build_mjcf(self.config)
        self.model = mujoco.MjModel.from_xml_string(self.mjcf)
        self.data = mujoco.MjData(self.model)
        self.lock = threading.RLock()
        self.detector = scenes.make_detector(self.config, self.model)
        self.stats = WorldStats()
        self._hooks: list[Callable] = []
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._index()
        self.set_arm_joints(HOME_Q_RAD)

    # -- names and addresses ---------------------------------------------------------------
    def _index(self) -> None:
        mj, m = self._mj, self.model
        obj = mj.mjtObj

        def jid(n):
            return mj.mj_name2id(m, obj.mjOBJ_JOINT, n)

        self._arm_qadr = np.array([m.jnt_qposadr[jid(f"ur_q{i + 1}")] for i in range(6)])
        self._arm_dadr = np.array([m.jnt_dofadr[jid(f"ur_q{i + 1}")] for i in range(6)])
        act = [mj.mj_name2id(m, obj.mjOBJ_ACTUATOR, f"ur_pos{i + 1}") for i in range(6)]
        self._arm_pos_act = np.array(act)
        self._arm_vel_act = np.array([mj.mj_name2id(m, obj.mjOBJ_ACTUATOR, f"ur_vel{i + 1}") for i in range(6)])
        self._hand_act = np.array([mj.mj_name2id(m, obj.mjOBJ_ACTUATOR, f"rh56_{n}") for n in wm.RH56_DOF_NAMES])
        self._hand_qmax = np.array([m.actuator_ctrlrange[a][1] for a in self._hand_act])
        hand_joints = ("little_mcp", "ring_mcp", "middle_mcp", "index_mcp", "thumb_mcp", "thumb_rot")
        self._hand_qadr = np.array([m.jnt_qposadr[jid(n)] for n in hand_joints])
        sens = {mj.mj_id2name(m, obj.mjOBJ_SENSOR, i): i for i in range(m.nsensor)}
        self._ft_adr = int(m.sensor_adr[sens["ft300_force"]])
        self._pad_adr = {p: int(m.sensor_adr[sens[f"{p}_pad"]]) for p in wm.PAD_NAMES}
        self._ft_site = mj.mj_name2id(m, obj.mjOBJ_SITE, "ft300")
        self._flange_site = mj.mj_name2id(m, obj.mjOBJ_SITE, "flange")
        self._ft_tool_body = mj.mj_name2id(m, obj.mjOBJ_BODY, "ft300_tool")
        self._body_names = {i: mj.mj_id2name(m, obj.mjOBJ_BODY, i) or f"body{i}" for i in range(m.nbody)}
        self._geom_names = {i: mj.mj_id2name(m, obj.mjOBJ_GEOM, i) or f"geom{i}" for i in range(m.ngeom)}
        self.body_names = tuple(n for i, n in self._body_names.items() if i > 0)
        # geoms on the robot (arm links, FT300, hand): their contacts are the robot's contacts
        first_link = mj.mj_name2id(m, obj.mjOBJ_BODY, "ur_link1")
        robot_bodies = set()
        for b in range(m.nbody):
            x = b
            while x > 0 and x != first_link:
                x = int(m.body_parentid[x])
            if x == first_link:
                robot_bodies.add(b)
        self._robot_geoms = np.array([g for g in range(m.ngeom) if int(m.geom_bodyid[g]) in robot_bodies], dtype=int)
        self._tool_geoms = scenes._hand_geoms(m)
        self._is_robot_geom = np.zeros(m.ngeom, dtype=bool)
        self._is_robot_geom[self._robot_geoms] = True
        self._is_tool_geom = np.zeros(m.ngeom, dtype=bool)
        self._is_tool_geom[self._tool_geoms] = True

    # -- stepping ----------------------------------------------------------------------------
    def add_step_hook(self, fn: Callable) -> None:
        """fn(model, data) runs before every physics step on the stepping thread, under the lock. Keep it short."""
        with self.lock:
            self._hooks.append(fn)

    def remove_step_hook(self, fn: Callable) -> None:
        with self.lock:
            if fn in self._hooks:
                self._hooks.remove(fn)

    def _step_once(self) -> None:
        m, d = self.model, self.data
        # The UR controller's model-based feedforward: gravity and Coriolis of everything it carries.
        d.qfrc_applied[self._arm_dadr] = d.qfrc_bias[self._arm_dadr]
        self.detector.before_step(m, d)
        for fn in self._hooks:
            fn(m, d)
        self._mj.mj_step(m, d)
        self.stats.steps += 1
        if self.stats.steps % scenes.DETECT_EVERY_STEPS == 0:
            self.detector.update(m, d)

    def step(self, n: int = 1) -> None:
        """Advance n physics steps now, on this thread."""
        with self.lock:
            for _ in range(n):
                self._step_once()

    def advance(self, dt_s: float) -> int:
        """Advance by dt_s of simulated time (whole steps); returns the number of steps taken."""
        n = max(0, int(round(dt_s / self.model.opt.timestep)))
        self.step(n)
        return n

    @property
    def time_s(self) -> float:
        with self.lock:
            return float(self.data.time)

    @property
    def timestep_s(self) -> float:
        return float(self.model.opt.timestep)

    # -- real time ---------------------------------------------------------------------------
    def start(self, batch_steps: int = 2, max_lag_s: float = 0.05, speed: float = 1.0) -> None:
        """Step in real time on a thread of its own (simulated time follows the wall clock x speed)."""
        if self._thread is not None:
            return
        self._stop.clear()
        self._thread = threading.Thread(
            target=self._run, args=(batch_steps, max_lag_s, speed), name="world-physics", daemon=True
        )
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def _run(self, batch_steps: int, max_lag_s: float, speed: float) -> None:
        dt = self.timestep_s
        wall0 = time.monotonic()
        sim0 = self.time_s
        steps_done = 0
        st = self.stats
        try:
            while not self._stop.is_set():
                now = time.monotonic()
                due = int((now - wall0) * speed / dt)
                behind = due - steps_done
                if behind * dt > max_lag_s:
                    # fell far behind (the machine stalled us): drop the backlog rather than race
                    st.late_resets += 1
                    steps_done = due - batch_steps
                    behind = batch_steps
                if behind >= batch_steps:
                    n = behind
                    c0 = time.thread_time()
                    # a backlog is stepped in chunks, the lock released between them: a reader (a twin
                    # with a frame due) waits at most one chunk, never the whole catch-up
                    done_n = 0
                    while done_n < n:
                        with self.lock:
                            for _ in range(min(LOCK_CHUNK_STEPS, n - done_n)):
                                self._step_once()
                            sim = float(self.data.time)
                        done_n += LOCK_CHUNK_STEPS
                    c1 = time.thread_time()
                    steps_done += n
                    st.step_cpu_s += c1 - c0
                    st.step_cost_us.append((c1 - c0) / n * 1e6)
                    st.sim_time_s = sim - sim0
                    st.wall_s = time.monotonic() - wall0
                    continue
                # sleep until the next batch is due
                wake = wall0 + (steps_done + batch_steps) * dt / speed
                self._stop.wait(max(0.0, wake - time.monotonic()))
        except BaseException:  # surfaced in logs; the host checks `running`
            log.exception("world physics thread crashed")
            raise

    # -- arm ---------------------------------------------------------------------------------
    def set_arm_joints(self, q_rad) -> None:
        """Put the arm at q (rad) at rest, targets included (a reset, not a motion)."""
        q = np.asarray(q_rad, dtype=float).reshape(6)
        with self.lock:
            d = self.data
            d.qpos[self._arm_qadr] = q
            d.qvel[self._arm_dadr] = 0.0
            d.ctrl[self._arm_pos_act] = q
            d.ctrl[self._arm_vel_act] = 0.0
            self._mj.mj_forward(self.model, d)

    def set_arm_target(self, q_rad, qd_rad_s=None) -> None:
        """Joint position (and velocity feedforward) targets for the arm's servos."""
        q = np.asarray(q_rad, dtype=float).reshape(6)
        qd = np.zeros(6) if qd_rad_s is None else np.asarray(qd_rad_s, dtype=float).reshape(6)
        with self.lock:
            self.data.ctrl[self._arm_pos_act] = q
            self.data.ctrl[self._arm_vel_act] = np.clip(qd, -3.2, 3.2)

    def arm_state(self) -> tuple[np.ndarray, np.ndarray]:
        with self.lock:
            return self.data.qpos[self._arm_qadr].copy(), self.data.qvel[self._arm_dadr].copy()

    def flange_pose(self) -> np.ndarray:
        """4x4 pose of the flange (DH frame 6) in the base frame, from MuJoCo's own kinematics."""
        with self.lock:
            return self._site_pose(self._flange_site)

    def ft300_pose(self) -> np.ndarray:
        with self.lock:
            return self._site_pose(self._ft_site)

    def site_pose(self, name: str) -> np.ndarray:
        with self.lock:
            return self._site_pose(self._mj.mj_name2id(self.model, self._mj.mjtObj.mjOBJ_SITE, name))

    def site_velocity(self, name: str) -> np.ndarray:
        """Linear velocity (m/s, world axes) of a site."""
        with self.lock:
            sid = self._mj.mj_name2id(self.model, self._mj.mjtObj.mjOBJ_SITE, name)
            v6 = np.zeros(6)
            self._mj.mj_objectVelocity(self.model, self.data, self._mj.mjtObj.mjOBJ_SITE, sid, v6, 0)
            return v6[3:].copy()

    def _site_pose(self, sid: int) -> np.ndarray:
        t = np.eye(4)
        t[:3, :3] = self.data.site_xmat[sid].reshape(3, 3)
        t[:3, 3] = self.data.site_xpos[sid]
        return t

    # -- hand (RH56 register units: 0 closed .. 1000 open) -----------------------------------
    def set_hand_targets(self, values) -> None:
        """Six actuator targets in RH56 angle units (little, ring, middle, index, thumb bend, thumb rotation)."""
        v = np.clip(np.asarray(values, dtype=float).reshape(6), 0.0, 1000.0)
        with self.lock:
            self.data.ctrl[self._hand_act] = (1000.0 - v) / 1000.0 * self._hand_qmax

    def hand_angles(self) -> np.ndarray:
        """Measured DOF angles in RH56 units (the actuated joint of each DOF)."""
        with self.lock:
            q = self.data.qpos[self._hand_qadr].copy()
        return np.clip(1000.0 - q / self._hand_qmax * 1000.0, 0.0, 1000.0)

    def pad_forces_n(self) -> dict[str, float]:
        """Normal force (N) of the contacts inside each fingertip pad (MuJoCo touch sensors)."""
        with self.lock:
            return {p: float(self.data.sensordata[a]) for p, a in self._pad_adr.items()}

    # -- FT300 -------------------------------------------------------------------------------
    def ft_wrench(self) -> np.ndarray:
        """What the FT300 measures, in its frame and sign: the load the tool side puts on the sensor.

        MuJoCo's force/torque sensors give the force and torque the parent exerts on the child
        (the support), in the site frame; the sensor reports the opposite, the load (a hanging
        payload reads +m*g along gravity). No bias, no noise: the FT300 twin adds those.
        """
        with self.lock:
            return -self.data.sensordata[self._ft_adr : self._ft_adr + 6].copy()

    def gravity_in_ft(self) -> np.ndarray:
        """Gravity (m/s^2) in the FT300 frame, what `paths.tare` calls gravity_in_sensor."""
        with self.lock:
            r = self.data.site_xmat[self._ft_site].reshape(3, 3)
            return r.T @ self.model.opt.gravity

    def payload_truth(self) -> tuple[float, np.ndarray]:
        """Mass (kg) below the FT300's measuring origin and its centre of mass in the FT300 frame (m)."""
        with self.lock:
            m = float(self.model.body_subtreemass[self._ft_tool_body])
            c = self.data.subtree_com[self._ft_tool_body].copy()
            t = self._site_pose(self._ft_site)
        return m, t[:3, :3].T @ (c - t[:3, 3])

    # -- contacts ----------------------------------------------------------------------------
    def _contact_force_world(self, i: int) -> np.ndarray:
        """Force (world axes) that contact i's geom1 body exerts on its geom2 body."""
        d = self.data
        f6 = np.zeros(6)
        self._mj.mj_contactForce(self.model, d, i, f6)
        # rows of the contact frame: the normal (from geom1 toward geom2), then two tangents;
        # mj_contactForce's force in that frame is the one geom1 exerts on geom2 (checked numerically)
        frame = d.contact.frame[i].reshape(3, 3)
        return frame.T @ f6[:3]

    def external_wrench(self, point_m=None, tool_only: bool = False) -> tuple[np.ndarray, float]:
        """Sum of contact forces on the robot (world axes) and their torque about point_m (default: the
        flange), plus the largest single contact force (N). tool_only: the FT300/hand only."""
        with self.lock:
            d = self.data
            n = d.ncon
            if point_m is None:
                point_m = d.site_xpos[self._flange_site].copy()
            f = np.zeros(3)
            tau = np.zeros(3)
            peak = 0.0
            if n:
                g = d.contact.geom[:n]
                mask = self._is_tool_geom if tool_only else self._is_robot_geom
                on1, on2 = mask[g[:, 0]], mask[g[:, 1]]
                for i in np.nonzero(on1 ^ on2)[0]:
                    fw = self._contact_force_world(int(i))
                    # force on the robot: +fw if the robot is geom2, -fw if geom1
                    fr = fw if on2[i] else -fw
                    p = d.contact.pos[i]
                    f += fr
                    tau += np.cross(p - point_m, fr)
                    peak = max(peak, float(np.linalg.norm(fr)))
        return np.concatenate([f, tau]), peak

    def contacts(self) -> tuple[Contact, ...]:
        with self.lock:
            d, m = self.data, self.model
            out = []
            for i in range(d.ncon):
                fw = self._contact_force_world(i)
                g1, g2 = (int(x) for x in d.contact.geom[i])
                out.append(
                    Contact(
                        geom1=self._geom_names[g1],
                        geom2=self._geom_names[g2],
                        body1=self._body_names[int(m.geom_bodyid[g1])],
                        body2=self._body_names[int(m.geom_bodyid[g2])],
                        pos_m=d.contact.pos[i].copy(),
                        force_n=fw,
                        normal_n=float(abs(d.contact.frame[i][:3] @ fw)),
                    )
                )
        return tuple(out)

    # -- snapshot ----------------------------------------------------------------------------
    def body_pose(self, name: str) -> BodyPose:
        with self.lock:
            b = self._mj.mj_name2id(self.model, self._mj.mjtObj.mjOBJ_BODY, name)
            if b < 0:
                raise KeyError(f"world has no body {name!r}; bodies: {', '.join(self.body_names)}")
            return BodyPose(self.data.xpos[b].copy(), self.data.xquat[b].copy())

    def snapshot(self, with_contacts: bool = True) -> WorldSnapshot:
        with self.lock:
            d = self.data
            xpos = d.xpos.copy()
            xquat = d.xquat.copy()
            q, qd = self.arm_state()
            snap = WorldSnapshot(
                time_s=float(d.time),
                wall_s=time.monotonic(),
                bodies={n: BodyPose(xpos[i], xquat[i]) for i, n in self._body_names.items() if i > 0},
                arm_q_rad=q,
                arm_qd_rad_s=qd,
                hand_angles=self.hand_angles(),
                pad_forces_n=self.pad_forces_n(),
                ft300_wrench=self.ft_wrench(),
                flange_pose=self._site_pose(self._flange_site),
                contacts=self.contacts() if with_contacts else (),
                task=self.detector.status(),
            )
        return snap

    def task_status(self) -> dict:
        return self.detector.status()

    def __enter__(self) -> World:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()
