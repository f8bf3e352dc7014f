"""Targets every benchmark checks: one table of figures, and a non-zero exit on a miss.

    from targets import Report
    rep = Report("glove link")
    rep.check("decode rate", frames_per_s, ">=", 100_000, "frames/s")
    rep.figure("p50 latency", p50_ms, "ms")          # printed, no target
    sys.exit(rep.finish())                           # prints the table; 1 if any target missed

`GLOVITY_BENCH_IMPOSSIBLE=1` turns every target into one no measurement can
meet: the gate test runs a bench that way to prove its exit code follows its checks.
"""

from __future__ import annotations

import math
import os
import sys
import time
from dataclasses import dataclass

_OPS = {
    ">=": lambda v, t: v >= t,
    ">": lambda v, t: v > t,
    "<=": lambda v, t: v <= t,
    "<": lambda v, t: v < t,
    "==": lambda v, t: v == t,
}


def machine_speed_ms(n: int = 2_000_000) -> float:
    """Wall time of a fixed pure-Python loop, best of 3: printed beside latency and CPU figures, so a run on
    a slower moment of a shared machine (the same code costing more CPU) can be told from a regression."""
    best = math.inf
    for _ in range(3):
        t0 = time.perf_counter()
        s = 0
        for i in range(n):
            s += i
        best = min(best, time.perf_counter() - t0)
    return best * 1e3


def _impossible() -> bool:
    return os.environ.get("GLOVITY_BENCH_IMPOSSIBLE", "") not in ("", "0")


@dataclass
class Row:
    name: str
    value: float | None
    unit: str
    op: str | None = None
    target: float | None = None
    passed: bool | None = None


class Report:
    def __init__(self, title: str, out=None) -> None:
        self.title = title
        self.rows: list[Row] = []
        self.out = out or sys.stdout

    def figure(self, name: str, value: float | None, unit: str = "") -> None:
        self.rows.append(Row(name, value, unit))

    def check(self, name: str, value: float | None, op: str, target: float, unit: str = "") -> bool:
        """Record a figure with its target; None or NaN counts as a miss (nothing was measured)."""
        if op not in _OPS:
            raise ValueError(f"unknown comparison {op!r}")
        t = target
        if _impossible():
            t = {">=": math.inf, ">": math.inf, "<=": -math.inf, "<": -math.inf, "==": math.nan}[op]
        ok = value is not None and not (isinstance(value, float) and math.isnan(value)) and _OPS[op](value, t)
        self.rows.append(Row(name, value, unit, op, t, ok))
        return ok

    @property
    def missed(self) -> list[Row]:
        return [r for r in self.rows if r.passed is False]

    def finish(self) -> int:
        """Print the table; return 0 when every target was met (and at least one was checked), else 1."""
        w = max([len(r.name) for r in self.rows] + [10])
        print(f"\n== {self.title}", file=self.out)
        for r in self.rows:
            v = "-" if r.value is None else (f"{r.value:.4g}" if isinstance(r.value, float) else str(r.value))
            line = f"  {r.name:<{w}}  {v:>12} {r.unit}"
            if r.op is not None:
                line += f"   target {r.op} {r.target:g} {r.unit}   {'ok' if r.passed else 'MISSED'}"
            print(line, file=self.out)
        checked = [r for r in self.rows if r.op is not None]
        if not checked:
            print("  no target was checked: a benchmark without targets is not a gate", file=self.out)
            return 1
        if self.missed:
            print(f"  {len(self.missed)} of {len(checked)} targets MISSED", file=self.out)
            return 1
        print(f"  all {len(checked)} targets met", file=self.out)
        return 0
