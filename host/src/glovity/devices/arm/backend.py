"""What the UR controller twin moves: a kinematic arm, or the MuJoCo world's arm.

The twin (RTDE, dashboard and script ports) turns the control script's
commands into limited joint targets every controller period and hands them
to a backend; it reads the joint state and the wrench back from it. The
kinematic backend integrates the targets; the world backend sets MuJoCo
actuator targets and reads the simulated joints and contacts.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np


@dataclass(frozen=True)
class ArmBackendState:
    q_rad: np.ndarray  # (6,) joint positions
    qd_rad_s: np.ndarray  # (6,) joint velocities
    # (6,) [fx, fy, fz, tx, ty, tz] N and N m: the wrench the arm's own flange F/T
    # would report (UR's actual_TCP_force: at the TCP, in base axes); zeros without contacts.
    tcp_wrench_base: np.ndarray
    # Largest contact force on the robot (N): the twin's protective stop compares it with the limit.
    contact_force_n: float = 0.0


class ArmBackend(Protocol):
    def read(self) -> ArmBackendState: ...

    def command(self, q_rad: np.ndarray, qd_rad_s: np.ndarray) -> None:
        """Joint position and velocity targets, already limited by the twin's controller."""
        ...

    def step(self, dt_s: float) -> None:
        """Advance by dt_s (the kinematic model integrates; a world that steps itself does nothing)."""
        ...
