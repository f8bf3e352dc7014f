"""Live views: ANSI screen control only when stdout is a terminal."""

from __future__ import annotations

import sys

CLEAR = "\x1b[H\x1b[2J"


def is_terminal(out) -> bool:
    try:
        return bool(out.isatty())
    except (AttributeError, ValueError):
        return False


def show(text: str, out=None) -> None:
    """Redraw a live view: on a terminal the screen is cleared first; into a pipe or file each view is
    plain text followed by a blank line (no escape codes in logs)."""
    out = out or sys.stdout
    if is_terminal(out):
        out.write(CLEAR + text + "\n")
    else:
        out.write(text + "\n\n")
    out.flush()


def period_s(print_hz: float) -> float:
    return 1.0 / print_hz


def paced(wait, period_s: float, t_end: float | None):
    """Yield the time of each print until t_end (None: until Ctrl-C): `wait(period_s)` waits for new data
    (returns early when some arrives), and at most one print per period is due."""
    import time

    next_print = time.monotonic()
    while t_end is None or time.monotonic() < t_end:
        wait(period_s)
        now = time.monotonic()
        if now < next_print:
            continue
        next_print = now + period_s
        yield now
