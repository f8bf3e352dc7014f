"""Staleness of a stream, pure: the one rule every path's safety check uses."""

from __future__ import annotations


def is_stale(t_last_s: float | None, t_now_s: float, budget_s: float) -> bool:
    """No input yet, or the newest is older than the budget (a stamp from the future is a clock error:
    stale too)."""
    if t_last_s is None:
        return True
    age = t_now_s - t_last_s
    return age > budget_s or age < -1.0
