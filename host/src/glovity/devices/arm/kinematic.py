"""The kinematic ArmBackend: ideal joint servos (actual = commanded), no contacts unless injected.

`glovity twin ur` runs the controller twin on this backend; the MuJoCo world provides the other one.
"""

from __future__ import annotations

import threading

import numpy as np

from glovity.devices.arm.backend import ArmBackendState


class KinematicArm:
    """Follows the commanded joints exactly. `set_contact` injects a wrench and contact force
    (the fault injection for a collision: the twin protective-stops above its limit)."""

    def __init__(self, q0_rad) -> None:
        self._q = np.array(q0_rad, dtype=float).reshape(6)
        self._qd = np.zeros(6)
        self._q_cmd = self._q.copy()
        self._qd_cmd = np.zeros(6)
        self._wrench = np.zeros(6)
        self._contact_n = 0.0
        self._lock = threading.Lock()

    def read(self) -> ArmBackendState:
        with self._lock:
            return ArmBackendState(self._q.copy(), self._qd.copy(), self._wrench.copy(), self._contact_n)

    def command(self, q_rad: np.ndarray, qd_rad_s: np.ndarray) -> None:
        self._q_cmd = np.array(q_rad, dtype=float)
        self._qd_cmd = np.array(qd_rad_s, dtype=float)

    def step(self, dt_s: float) -> None:
        with self._lock:
            self._q = self._q_cmd.copy()
            self._qd = self._qd_cmd.copy()

    def set_contact(self, tcp_wrench_base=None, contact_force_n: float | None = None) -> None:
        """Inject a contact: the TCP wrench (base axes, N and N m) and the contact force (N).
        Without `contact_force_n` it is the norm of the wrench's force part."""
        w = np.zeros(6) if tcp_wrench_base is None else np.array(tcp_wrench_base, dtype=float).reshape(6)
        with self._lock:
            self._wrench = w
            self._contact_n = float(np.linalg.norm(w[:3])) if contact_force_n is None else float(contact_force_n)
