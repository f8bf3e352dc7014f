"""A simulated wrist tracker rigidly on the arm's tool: the twin's stand-in for a Vive Tracker.

It implements devices.tracker.base.PoseSource: every 1/rate_hz it reads the TCP pose (a callable,
e.g. from the UR driver's status), and reports the tracker's pose in its own world frame:
    T_world_tracker = T_world_base @ T_base_tcp @ T_tcp_tracker   (+ Gaussian position noise)
so `glovity arm calibrate-frame --twin` can recover T_world_base's inverse and be checked against it.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import numpy as np

from glovity.devices.arm import kinematics as kin
from glovity.devices.tracker.base import PoseSample


class FlangeTracker:
    def __init__(
        self,
        tcp_pose_fn: Callable[[], np.ndarray | None],
        world_from_base: np.ndarray,
        mount: np.ndarray | None = None,
        rate_hz: float = 100.0,
        noise_m: float = 0.0,
        seed: int = 0,
        stale_s: float = 0.1,
        name: str = "flange tracker (sim)",
    ):
        self.name = name
        self._pose_fn = tcp_pose_fn
        self._world_from_base = np.asarray(world_from_base, dtype=float)
        self._mount = np.eye(4) if mount is None else np.asarray(mount, dtype=float)
        self._period = 1.0 / rate_hz
        self._noise = noise_m
        self._rng = np.random.default_rng(seed)
        self._stale_s = stale_s
        self._latest: PoseSample | None = None
        self._cond = threading.Condition()
        self._listeners: list = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._seq = 0

    def connect(self) -> None:
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="flange-tracker", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(1.0)

    def __enter__(self):
        self.connect()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _run(self) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            pose = self._pose_fn()
            if pose is not None:
                t = self._world_from_base @ kin.pose_to_matrix(pose) @ self._mount
                p = t[:3, 3] + (self._rng.normal(0.0, self._noise, 3) if self._noise > 0 else 0.0)
                self._seq += 1
                s = PoseSample(time.monotonic(), p, kin.matrix_to_quat(t[:3, :3]), True, self._seq)
                with self._cond:
                    self._latest = s
                    listeners = list(self._listeners)
                    self._cond.notify_all()
                for fn in listeners:
                    fn(s)
            next_t += self._period
            self._stop.wait(max(0.0, next_t - time.monotonic()))

    def latest(self) -> PoseSample | None:
        with self._cond:
            return self._latest

    def wait_sample(self, timeout_s: float) -> PoseSample | None:
        with self._cond:
            seq = self._latest.seq if self._latest else 0
            self._cond.wait_for(lambda: self._latest is not None and self._latest.seq > seq, timeout_s)
            return self._latest if self._latest is not None and self._latest.seq > seq else None

    def add_listener(self, fn) -> None:
        with self._cond:
            self._listeners.append(fn)

    def remove_listener(self, fn) -> None:
        with self._cond:
            if fn in self._listeners:
                self._listeners.remove(fn)

    def is_stale(self, now_s: float | None = None) -> bool:
        s = self.latest()
        now = time.monotonic() if now_s is None else now_s
        return s is None or now - s.t_s > self._stale_s
