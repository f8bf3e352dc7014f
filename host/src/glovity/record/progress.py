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
        self._last: float | None = None  # the first update always shows (monotonic time starts near boot)
        self._t0 = time.monotonic()
        self._lock = threading.Lock()
        self._shown = False
        self.done = 0
        self._text: str | None = None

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
            self._show(lambda: self.line(done, self.total, extra))

    def note(self, text: str) -> None:
        """A counter line of the caller's own (`recording episode 3: 4.0 of 13 s`), rate-limited the same way."""
        with self._lock:
            self._text = text
            self._show(lambda: f"{self.desc}{text}")

    def _show(self, make) -> None:
        t = time.monotonic()
        if self._last is not None and t - self._last < (0.1 if self._tty else self.every_s):
            return
        text = make()
        self.out.write(("\r" + text + "\033[K") if self._tty else text + "\n")
        self._last = t
        self._shown = True
        self.out.flush()

    def close(self, extra: str = "") -> None:
        with self._lock:
            if not self._shown:
                return
            text = f"{self.desc}{self._text}" if self._text is not None else self.line(self.done, self.total, extra)
            self.out.write(("\r" + text + "\033[K\n") if self._tty else text + "\n")
            self.out.flush()
