"""What every pose source shares: the newest sample, listeners, a blocking wait, staleness.

A source subclasses `PoseSourceBase`, implements `_open()`, `_poll()` (returns the next
(position, quat, valid) or None) and `_close()`, and gets a polling thread at `rate_hz`.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

import numpy as np

from glovity.devices.tracker.base import PoseSample
from glovity.errors import ConfigError

log = logging.getLogger(__name__)


class PoseSourceBase:
    name = "pose source"

    def __init__(self, rate_hz: float = 250.0, stale_after_s: float = 0.1) -> None:
        if not 1.0 <= rate_hz <= 2000.0:
            raise ConfigError(f"tracker.rate_hz: must be 1..2000, got {rate_hz}")
        if not stale_after_s > 0:
            raise ConfigError(f"tracker.stale_after_s: must be > 0, got {stale_after_s}")
        self.rate_hz = rate_hz
        self.stale_after_s = stale_after_s
        self._latest: PoseSample | None = None
        self._cond = threading.Condition()
        self._listeners: list[Callable[[PoseSample], None]] = []
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._seq = 0
        self.invalid_samples = 0
        self.error: BaseException | None = None

    # -- subclass hooks ------------------------------------------------------------------
    def _open(self) -> None:  # pragma: no cover - hook
        pass

    def _poll(self):  # pragma: no cover - hook
        """(position_m, quat_wxyz, valid, t_s or None) or None when nothing new."""
        return None

    def _close(self) -> None:  # pragma: no cover - hook
        pass

    # -- lifecycle -------------------------------------------------------------------------
    def connect(self) -> None:
        if self._thread is not None:
            return
        self._open()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=f"tracker-{self.name}", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        self._close()

    def __enter__(self):
        self.connect()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _run(self) -> None:
        period = 1.0 / self.rate_hz
        next_t = time.monotonic()
        try:
            while not self._stop.is_set():
                got = self._poll()
                if got is not None:
                    pos, quat, valid, t_s = got
                    self.publish(pos, quat, valid, t_s)
                next_t += period
                delay = next_t - time.monotonic()
                if delay < -period:
                    next_t = time.monotonic()  # fell behind: do not burst
                    delay = 0.0
                if self._stop.wait(max(0.0, delay)):
                    break
        except BaseException as exc:  # surfaced through .error and staleness
            self.error = exc
            log.exception("%s: polling failed", self.name)

    # -- publishing and reading -------------------------------------------------------------
    def publish(
        self, position_m, quat_wxyz, valid: bool = True, t_s: float | None = None, clutch: bool | None = None
    ) -> PoseSample:
        q = np.asarray(quat_wxyz, dtype=float).reshape(4)
        n = float(np.linalg.norm(q))
        if not valid or not np.isfinite(n) or n < 1e-9:
            valid = False
            q = np.array([1.0, 0.0, 0.0, 0.0])
        else:
            q = q / n
        p = np.asarray(position_m, dtype=float).reshape(3)
        if not np.isfinite(p).all():
            valid = False
        self._seq += 1
        s = PoseSample(time.monotonic() if t_s is None else t_s, p, q, bool(valid), self._seq, clutch)
        if not s.valid:
            self.invalid_samples += 1
        with self._cond:
            self._latest = s
            self._cond.notify_all()
        for fn in list(self._listeners):
            fn(s)
        return s

    def latest(self) -> PoseSample | None:
        with self._cond:
            return self._latest

    def wait_sample(self, timeout_s: float) -> PoseSample | None:
        """The next sample published after this call, or None after timeout_s."""
        with self._cond:
            seq = self._latest.seq if self._latest is not None else 0
            self._cond.wait_for(lambda: self._latest is not None and self._latest.seq > seq, timeout=timeout_s)
            if self._latest is None or self._latest.seq <= seq:
                return None
            return self._latest

    def add_listener(self, fn: Callable[[PoseSample], None]) -> None:
        self._listeners.append(fn)

    def remove_listener(self, fn: Callable[[PoseSample], None]) -> None:
        if fn in self._listeners:
            self._listeners.remove(fn)

    def is_stale(self, now_s: float | None = None) -> bool:
        """True when no *valid* pose arrived within stale_after_s (a lost tracker makes the arm hold)."""
        s = self.latest()
        if s is None or not s.valid:
            return True
        now = time.monotonic() if now_s is None else now_s
        return now - s.t_s > self.stale_after_s
