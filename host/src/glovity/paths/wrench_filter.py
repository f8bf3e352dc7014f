"""Dynamic time-window filter for the wrench, applied before the servo mapping.

Definition (also in paths/README.md). Samples x_k (6-vector) arrive at times
t_k. The filter keeps the time t_c of the last detected sudden change and
outputs the mean of the samples inside a window of length W_k:

    W_k   = clamp(t_k - t_c, short_window_s, long_window_s)
    y_k   = mean{ x_m : t_k - W_k < t_m <= t_k }        (at least x_k itself)

A sudden change is detected at sample k when, for any component,

    |x_k[j] - y_{k-1}[j]| > threshold_j

(threshold_j = change_threshold_force_n for forces, change_threshold_torque_nm
for torques); then t_c := t_k. So right after a change the window is short
(fast response: the output reaches a new level within short_window_s), and
while the force is sustained the window grows by the elapsed time up to
long_window_s (stable: white noise is averaged over ~long_window_s * rate
samples). The first sample, a reset and time running backwards all restart
the filter with t_c := t_k.
"""

from __future__ import annotations

import logging
from collections import deque
from dataclasses import dataclass

import numpy as np

from glovity.config import bounded, check_fields
from glovity.errors import ConfigError

log = logging.getLogger(__name__)


@dataclass
class WrenchFilterConfig:
    enabled: bool = True
    short_window_s: float = bounded(0.03, 0.005, 1.0, "s")  # window right after a sudden change (3 frames)
    long_window_s: float = bounded(0.3, 0.005, 5.0, "s")  # window under sustained force (30 frames at 100 Hz)
    change_threshold_force_n: float = bounded(1.5, 0.01, 100.0, "N")  # |x - y| above this = sudden change
    change_threshold_torque_nm: float = bounded(0.15, 0.001, 10.0, "N*m")  # same for torques

    def validate(self) -> None:
        check_fields(self)
        if not self.short_window_s > 0:
            raise ConfigError(f"short_window_s: must be > 0, got {self.short_window_s}")
        if not self.long_window_s >= self.short_window_s:
            raise ConfigError(
                f"long_window_s: must be >= short_window_s ({self.short_window_s}), got {self.long_window_s}"
            )
        if not self.change_threshold_force_n > 0:
            raise ConfigError(f"change_threshold_force_n: must be > 0, got {self.change_threshold_force_n}")
        if not self.change_threshold_torque_nm > 0:
            raise ConfigError(f"change_threshold_torque_nm: must be > 0, got {self.change_threshold_torque_nm}")


class DynamicWindowFilter:
    """Moving average whose window shrinks on a sudden change and grows under sustained force.

    Implementation: prefix sums over the samples of the last long_window_s, so
    each update costs O(1) arithmetic plus a short scan for the window start
    (plain floats: a few microseconds, no numpy per-call overhead).
    """

    REBASE_EVERY = 100_000  # re-anchor the prefix sums so they never grow large

    def __init__(self, config: WrenchFilterConfig | None = None) -> None:
        self.config = config or WrenchFilterConfig()
        self.config.validate()
        c = self.config
        self._threshold = [c.change_threshold_force_n] * 3 + [c.change_threshold_torque_nm] * 3
        self.changes = 0  # sudden changes detected since construction
        self.reset()

    def reset(self) -> None:
        # entries (t, prefix sum up to and including this sample); _base is the sum before the first
        self._hist: deque[tuple[float, list[float]]] = deque()
        self._base = [0.0] * 6
        self._total = [0.0] * 6
        self._t_change: float | None = None
        self._y: list[float] | None = None
        self._since_rebase = 0

    @property
    def window_s(self) -> float:
        """Window length used for the last output (0 before the first sample)."""
        if self._t_change is None or not self._hist:
            return 0.0
        c = self.config
        return min(c.long_window_s, max(c.short_window_s, self._hist[-1][0] - self._t_change))

    def update(self, wrench, t_s: float) -> np.ndarray:
        x = [float(v) for v in wrench]
        if len(x) != 6:
            raise ValueError(f"a wrench has 6 components, got {len(x)}")
        if not self.config.enabled:
            return np.array(x)
        hist = self._hist
        if hist and t_s < hist[-1][0]:
            log.debug("wrench filter: time went backwards (%.6f < %.6f); reset", t_s, hist[-1][0])
            self.reset()
            hist = self._hist
        y_prev = self._y
        if y_prev is None:
            self._t_change = t_s
        else:
            thr = self._threshold
            for a in range(6):
                if abs(x[a] - y_prev[a]) > thr[a]:
                    self._t_change = t_s
                    self.changes += 1
                    break
        total = [p + v for p, v in zip(self._total, x)]
        self._total = total
        hist.append((t_s, total))
        c = self.config
        # drop what even the long window no longer needs
        old = t_s - c.long_window_s
        while hist[0][0] <= old:
            self._base = hist.popleft()[1]
        window = min(c.long_window_s, max(c.short_window_s, t_s - self._t_change))
        start = t_s - window
        # the newest sample at or before `start` marks the sum to subtract
        before = self._base
        n = len(hist)
        for i in range(len(hist) - 1, -1, -1):
            t_i, s_i = hist[i]
            if t_i <= start:
                before = s_i
                n = len(hist) - 1 - i
                break
        y = [(a - b) / n for a, b in zip(total, before)]  # n >= 1: x_k itself is inside
        self._y = y
        self._since_rebase += 1
        if self._since_rebase >= self.REBASE_EVERY:
            self._rebase()
        return np.array(y)

    def _rebase(self) -> None:
        b = self._base
        self._hist = deque((t, [v - o for v, o in zip(s, b)]) for t, s in self._hist)
        self._total = [v - o for v, o in zip(self._total, b)]
        self._base = [0.0] * 6
        self._since_rebase = 0
