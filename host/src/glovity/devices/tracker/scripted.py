"""A scripted wrist pose source for the twin: a function of time sampled at a fixed rate."""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import numpy as np

from glovity.devices.tracker.common import PoseSourceBase


class ScriptedPoseSource(PoseSourceBase):
    """Publishes fn(t) at rate_hz, t = seconds since connect(). fn returns (position, quat) or
    (position, quat, valid); `valid` False emulates lost tracking."""

    def __init__(
        self, fn: Callable, rate_hz: float = 250.0, stale_after_s: float = 0.1, name: str = "scripted"
    ) -> None:
        super().__init__(rate_hz, stale_after_s)
        self.fn = fn
        self.name = name
        self._t0 = 0.0

    def _open(self) -> None:
        self._t0 = time.monotonic()

    def _poll(self):
        now = time.monotonic()
        out = self.fn(now - self._t0)
        if out is None:
            return None
        pos, quat = out[0], out[1]
        valid = bool(out[2]) if len(out) > 2 else True
        return pos, quat, valid, now


def circle(radius_m: float = 0.05, period_s: float = 4.0, centre_m=(0.0, 1.0, 0.0)):
    """A demo motion: a horizontal circle in OpenVR space (+Y up), constant orientation."""
    c = np.asarray(centre_m, dtype=float)

    def fn(t: float):
        a = 2 * math.pi * t / period_s
        return c + radius_m * np.array([math.cos(a), 0.0, math.sin(a)]), np.array([1.0, 0.0, 0.0, 0.0])

    return fn
