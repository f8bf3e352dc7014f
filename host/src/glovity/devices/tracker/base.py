"""The interface every wrist pose source implements.

A source owns its transport (SteamVR, libsurvive, a file, a script) and its
thread; it publishes `PoseSample`s stamped on this host's monotonic clock.
The arm path only sees this interface, so the twin's scripted operator and
a real Vive Tracker are interchangeable.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np


@dataclass(frozen=True)
class PoseSample:
    """One tracker pose in the source's own world frame (metres; unit quaternion w, x, y, z)."""

    t_s: float  # time.monotonic() at which the pose was valid on this host
    position_m: np.ndarray  # (3,)
    quat_wxyz: np.ndarray  # (4,), unit norm
    valid: bool = True  # the source reports tracking OK
    seq: int = 0  # count of samples since connect
    clutch: bool | None = None  # the operator's clutch input where the source has one (remote.py); None: none


class PoseSource(Protocol):
    """connect()/close(), the newest sample, a blocking wait, listeners, and staleness."""

    name: str  # human name for errors and the dashboard, e.g. "Vive Tracker LHR-1234ABCD"

    def connect(self) -> None: ...

    def close(self) -> None: ...

    def latest(self) -> PoseSample | None: ...

    def wait_sample(self, timeout_s: float) -> PoseSample | None: ...

    def add_listener(self, fn: Callable[[PoseSample], None]) -> None: ...

    def remove_listener(self, fn: Callable[[PoseSample], None]) -> None: ...

    def is_stale(self, now_s: float | None = None) -> bool: ...
