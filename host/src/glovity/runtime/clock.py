"""The one clock of the runtime, and the per-path meter of rates and latencies.

Every timestamp in the runtime is `now()` (= `time.monotonic()`, CLOCK_MONOTONIC): the drivers
stamp arrivals with it (GloveState.t_host_s, WrenchSample.t_s, PoseSample.t_s, HandFeedback
.t_forces_s), the drivers stamp the moment command bytes were handed to the OS with it
(RH56.last_tx_t_s, Forearm.last_write_t), and the twin process uses the same clock (one
CLOCK_MONOTONIC per machine), so a hop from a device's arrival to the bytes of the command it
caused is one subtraction.

`PathMeter` keeps, for one path, the times of its inputs and of its outputs and the latency of
each output (arrival of the input that caused it -> command bytes written), under a lock: the
path's I/O thread writes, `status()` reads from any thread.
"""

from __future__ import annotations

import threading
import time
from collections import deque

import numpy as np

now = time.monotonic


class PathMeter:
    """Inputs, outputs and arrival -> command-bytes latency of one path."""

    def __init__(self, name: str, latency_window: int = 6000, rate_window_s: float = 2.0) -> None:
        self.name = name
        self.rate_window_s = rate_window_s
        self._lock = threading.Lock()
        self._lat: deque[float] = deque(maxlen=latency_window)
        self._in: deque[float] = deque(maxlen=4096)
        self._out: deque[float] = deque(maxlen=4096)
        self.inputs = 0  # input events seen (frames, samples, force readings)
        self.outputs = 0  # commands written that an input caused
        self.skipped = 0  # inputs that produced no command (the path was safe or faulted)
        self.errors = 0  # cycles that raised
        self.t_first_s: float | None = None
        self.t_last_in_s: float | None = None
        self.t_last_out_s: float | None = None

    def note_input(self, t_in_s: float) -> None:
        with self._lock:
            self.inputs += 1
            self._in.append(t_in_s)
            self.t_last_in_s = t_in_s
            if self.t_first_s is None:
                self.t_first_s = t_in_s

    def note_output(self, t_in_s: float | None, t_out_s: float) -> None:
        """A command caused by the input that arrived at t_in_s was written at t_out_s."""
        with self._lock:
            self.outputs += 1
            self._out.append(t_out_s)
            self.t_last_out_s = t_out_s
            if t_in_s is not None:
                self._lat.append(t_out_s - t_in_s)

    def note_skipped(self) -> None:
        with self._lock:
            self.skipped += 1

    def note_error(self) -> None:
        with self._lock:
            self.errors += 1

    def latencies_s(self) -> np.ndarray:
        with self._lock:
            return np.array(self._lat, dtype=float)

    def clear(self) -> None:
        with self._lock:
            self._lat.clear()

    @staticmethod
    def _rate(times: deque, t_now: float, span_s: float) -> float:
        # newest first, stopping at the first one older than the span: a 2 s span at 100 Hz walks 200
        # entries, not the whole window (this runs under the lock the path's thread takes per command)
        n, newest, oldest = 0, None, None
        for t in reversed(times):
            if t_now - t > span_s:
                break
            if newest is None:
                newest = t
            oldest = t
            n += 1
        if n < 2 or newest <= oldest:
            return 0.0
        return (n - 1) / (newest - oldest)

    def snapshot(self, t_now: float | None = None) -> dict:
        """JSON-ready: rates over the last `rate_window_s`, latency percentiles over the window."""
        t = now() if t_now is None else t_now
        # under the lock only what the path's thread must not change meanwhile: a list copy is ~50x cheaper
        # than building the array there, and the percentiles are taken outside it
        with self._lock:
            lat_list = list(self._lat)
            in_hz = self._rate(self._in, t, self.rate_window_s)
            out_hz = self._rate(self._out, t, self.rate_window_s)
            counts = (self.inputs, self.outputs, self.skipped, self.errors)
            first, last_out = self.t_first_s, self.t_last_out_s
        lat = np.array(lat_list, dtype=float)
        p50 = p99 = None
        if lat.size:
            p50, p99 = (round(float(v) * 1e3, 4) for v in np.percentile(lat, (50, 99)))
        span = (last_out - first) if (first is not None and last_out is not None) else 0.0
        return {
            "input_hz": round(in_hz, 2),
            "rate_hz": round(out_hz, 2),
            "mean_rate_hz": round((counts[1] - 1) / span, 2) if span > 0 and counts[1] > 1 else 0.0,
            "latency_p50_ms": p50,
            "latency_p99_ms": p99,
            "latency_max_ms": round(float(lat.max()) * 1e3, 4) if lat.size else None,
            "latency_samples": int(lat.size),
            "inputs": counts[0],
            "outputs": counts[1],
            "skipped": counts[2],
            "errors": counts[3],
        }
