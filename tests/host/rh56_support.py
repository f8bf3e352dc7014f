"""Helpers shared by the RH56 and hand-path tests: condition waits and a glove stand-in."""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass


def wait_for(pred, timeout_s: float = 5.0, period_s: float = 0.005):
    """Poll `pred` until it is truthy or the deadline passes; returns its last value.

    Deadlines are generous (the machine is loaded); a passing condition returns at once."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        v = pred()
        if v:
            return v
        time.sleep(period_s)
    return pred()


@dataclass(frozen=True)
class State:  # the GloveState fields HandPath and the retargeter read
    seq: int
    t_device_s: float
    t_host_s: float
    bend_deg: tuple
    thumb_bend_deg: float
    thumb_rot_deg: float
    pinch: float


class GloveStandIn:
    """The GloveLink calls HandPath uses. `stream(bend, pinch)` emits frames at 100 Hz from a
    reader-like thread until `pause()`; every duty sent is recorded with its time."""

    def __init__(self):
        self.listeners = []
        self.sent: list[tuple[float, ...]] = []
        self.sent_t: list[float] = []
        self.last_t = None
        self.lock = threading.Lock()
        self._pose = None
        self._seq = 0
        self._stop = threading.Event()
        self._thread = None

    def add_listener(self, fn):
        self.listeners.append(fn)

    def remove_listener(self, fn):
        if fn in self.listeners:
            self.listeners.remove(fn)

    def send_haptics(self, duty):
        with self.lock:
            self.sent.append(tuple(duty))
            self.sent_t.append(time.monotonic())

    def duties(self) -> list[tuple[float, ...]]:
        with self.lock:
            return list(self.sent)

    def is_stale(self, now_s=None, max_age_s=0.1):
        now = time.monotonic() if now_s is None else now_s
        return self.last_t is None or now - self.last_t > max_age_s

    def emit(self, bend, pinch=0.0):
        t = time.monotonic()
        self.last_t = t
        s = State(self._seq, self._seq * 0.01, t, (bend,) * 4, bend * 0.5, 0.0, pinch)
        self._seq += 1
        for fn in list(self.listeners):
            fn(s)

    def stream(self, bend, pinch=0.0):
        self._pose = (bend, pinch)
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, daemon=True)
            self._thread.start()

    def pause(self):
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None

    def _run(self):
        nxt = time.monotonic()
        while not self._stop.is_set():
            self.emit(*self._pose)
            nxt += 0.01
            time.sleep(max(0.0, nxt - time.monotonic()))
