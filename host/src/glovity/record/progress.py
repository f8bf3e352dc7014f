"""A live counter for steps that take more than a few seconds (saving a long episode, replay, recording).

On a terminal it rewrites one line in place (`\\r`); otherwise (a log, a pipe) it prints a line at most
every `every_s` and one at the end, so a log stays readable. Thread-safe: `update` may come from a
writer thread."""

from __future__ import annotations

import sys
import threading
import time


class Progress:
    def __init__(self, desc: str, total: int | None = None, unit: str = "", out=None, every_s: float = 2.0) -> None:
        self.desc = desc
        self.total = total
        self.unit = unit
        self.out = out or sys.stderr
        self.every_s = every_s
        self._tty = bool(getattr(self.out, "isatty", lambda: False)())
        self._last = 0.0
        self._t0 = time.monotonic()
        self._lock = threading.Lock()
        self._shown = False
        self.done = 0

    def line(self, done: int, total: int | None, extra: str = "") -> str:
        el = time.monotonic() - self._t0
        unit = f" {self.unit}" if self.unit else ""
        if total:
            pct = 100.0 * done / total
            return f"{self.desc}: {done}/{total}{unit} ({pct:3.0f} %) {el:5.1f} s{extra}"
        return f"{self.desc}: {done}{unit} {el:5.1f} s{extra}"

    def update(self, done: int, total: int | None = None, extra: str = "") -> None:
        with self._lock:
            self.done = done
            if total is not None:
                self.total = total
            t = time.monotonic()
            if self._tty:
                if t - self._last < 0.1:
                    return
                self.out.write("\r" + self.line(done, self.total, extra) + "\033[K")
            else:
                if t - self._last < self.every_s:
                    return
                self.out.write(self.line(done, self.total, extra) + "\n")
            self._last = t
            self._shown = True
            self.out.flush()

    def close(self, extra: str = "") -> None:
        with self._lock:
            if not self._shown:
                return
            text = self.line(self.done, self.total, extra)
            self.out.write(("\r" + text + "\033[K\n") if self._tty else text + "\n")
            self.out.flush()
