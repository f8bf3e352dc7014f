"""The world seen by the device twins: FT300 reading, RH56 plant, UR5e arm backend.

- `WorldWrench`: the FT300Twin's `wrench_fn`; the world's FT300 reading (FT300 frame and sign),
  averaged over the physics steps since the previous frame, like the sensor's own filtering.
- `world_ft300_twin(world, ...)`: an FT300Twin fed from the world (payload gravity comes from the
  physics, so the twin's simulated payload is zero; bias and noise are the twin's).
- `WorldHand`: the RH56Twin's `plant` (devices.rh56.twin.HandPlant): actuator positions become the
  world's finger targets, ANGLE_ACT reads the joints, FORCE_ACT the pads' contact force in grams.
- `MujocoArmBackend`: the UR controller twin's `ArmBackend` (devices.arm.backend) on the world's arm.
"""

from __future__ import annotations

import threading
from collections.abc import Sequence

import numpy as np

from glovity.devices.arm.backend import ArmBackendState
from glovity.devices.arm.kinematics import fk_pose

GRAM_FORCE_N = 9.80665e-3
FORCE_ACT_MAX_G = 1500.0  # the sensor saturates here, as in the standalone twin (thumb range 0-1500 g)
# FORCE_ACT per DOF from these pads; the thumb rotation has no pad of its own (reads 0).
DOF_PADS = ("little", "ring", "middle", "index", "thumb", None)


class WorldWrench:
    """Callable wrench_fn(t) for FT300Twin, reading the world's FT300 sensor."""

    def __init__(self, world, average: bool = True) -> None:
        self.world = world
        self.average = average
        self.twin = None  # set by world_ft300_twin: its accelerometer registers follow the wrist
        self._lock = threading.Lock()
        self._sum = np.zeros(6)
        self._n = 0
        self._adr = world._ft_adr
        if average:
            world.add_step_hook(self._accumulate)

    def _accumulate(self, m, d) -> None:
        s = d.sensordata[self._adr : self._adr + 6]
        with self._lock:
            self._sum -= s  # the load on the sensor is minus MuJoCo's support (see World.ft_wrench)
            self._n += 1

    def close(self) -> None:
        if self.average:
            self.world.remove_step_hook(self._accumulate)

    def __call__(self, t_s: float) -> np.ndarray:
        with self._lock:
            n, total = self._n, self._sum.copy()
            self._sum[:] = 0.0
            self._n = 0
        w = total / n if n else self.world.ft_wrench()
        if self.twin is not None:
            self.twin.set_gravity_in_sensor(self.world.gravity_in_ft())
        return w


def world_ft300_twin(
    world,
    serial: str = "TWN-1001",
    bias: Sequence[float] | None = None,
    noise_force_n: float = 0.1,
    noise_torque_nm: float = 0.003,
    seed: int = 0,
    average: bool = True,
):
    """An FT300Twin (real Modbus + stream on a pty) whose wrench is the world's FT300 reading.

    bias None: a fixed bias drawn from the seed (within +-2 N and +-0.1 N*m, like an untared sensor).
    """
    from glovity.devices.ft300.twin import FT300Twin

    if bias is None:
        rng = np.random.default_rng(seed + 7919)
        bias = np.concatenate([rng.uniform(-2.0, 2.0, 3), rng.uniform(-0.1, 0.1, 3)])
    fn = WorldWrench(world, average=average)
    twin = FT300Twin(
        wrench_fn=fn,
        serial=serial,
        bias=bias,
        payload_mass_kg=0.0,  # the hand's gravity is in the physics
        noise_force_n=noise_force_n,
        noise_torque_nm=noise_torque_nm,
        seed=seed,
        gravity_in_sensor=world.gravity_in_ft(),
    )
    fn.twin = twin
    return twin


class WorldHand:
    """HandPlant for RH56Twin: the world's six finger DOFs."""

    def __init__(self, world) -> None:
        self.world = world

    def command(self, actuator: Sequence[float]) -> None:
        self.world.set_hand_targets(actuator)

    def read(self) -> tuple[list[float], list[float]]:
        angles = self.world.hand_angles()
        pads = self.world.pad_forces_n()
        forces = [0.0 if p is None else min(pads[p] / GRAM_FORCE_N, FORCE_ACT_MAX_G) for p in DOF_PADS]
        return [float(a) for a in angles], forces


def world_rh56_twin(world, **kw):
    """An RH56Twin (real RS-485 protocol on a pty) whose fingers are the world's."""
    from glovity.devices.rh56.twin import RH56Twin

    return RH56Twin(plant=WorldHand(world), **kw)


class MujocoArmBackend:
    """ArmBackend on the world's UR5e.

    command() sets the joint servos' position and velocity targets; read() returns the simulated
    joints, the contact wrench on the robot as UR's actual_TCP_force reports it (the external force
    and torque at the TCP, base axes, payload excluded: zeros without contacts) and the largest
    single contact force on any robot part. step(dt) advances the world only when `steps_world`
    (lockstep); a world running its own real-time thread steps itself.
    """

    def __init__(self, world, tcp_offset=None, steps_world: bool = False) -> None:
        self.world = world
        self.tcp_offset = None if tcp_offset is None else np.asarray(tcp_offset, dtype=float).reshape(6)
        self.steps_world = steps_world

    def read(self) -> ArmBackendState:
        q, qd = self.world.arm_state()
        # the scalar FK (fk_pose, tested against the DH matrix product): this runs every controller period
        # (500 Hz) inside the physics thread, where the matrix product cost ~4x as much
        tcp = fk_pose(q, self.tcp_offset)[:3]
        wrench, peak = self.world.external_wrench(point_m=tcp)
        return ArmBackendState(q_rad=q, qd_rad_s=qd, tcp_wrench_base=wrench, contact_force_n=peak)

    def command(self, q_rad: np.ndarray, qd_rad_s: np.ndarray) -> None:
        self.world.set_arm_target(q_rad, qd_rad_s)

    def step(self, dt_s: float) -> None:
        if self.steps_world:
            self.world.advance(dt_s)
