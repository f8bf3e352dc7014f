"""Safe is read back, not assumed: the values a summary prints after the devices were made safe.

The glove reports its applied (capped) ERM duty in every STATE frame (`glove_erms_after_off`); the
forearm driver reads every servo back itself when it closes (`Forearm.last_readback`, `safe_error`);
`unrecovered` names the drivers whose health ended LOST or FAULT.
"""

from __future__ import annotations

import time


def glove_erms_after_off(link, timeout_s: float = 0.5) -> tuple[float, ...] | None:
    """Wait for a STATE frame reporting every ERM at 0 (the glove applies a HAPTICS command in its next
    loop); returns the applied duties of the last frame seen (all 0 when confirmed), or None when no
    frame arrived."""
    deadline = time.monotonic() + timeout_s
    last = None
    while True:
        left = deadline - time.monotonic()
        if left <= 0:
            return last
        s = link.wait_state(min(left, 0.1))
        if s is None:
            continue
        last = tuple(float(d) for d in s.erm_duty)
        if not any(last):
            return last


def unrecovered(*devices) -> list[str]:
    """One line per device whose health ended LOST or FAULT (drivers with a `health` property; take this
    before close(), which moves the health to CLOSED)."""
    out = []
    for dev in devices:
        health = getattr(dev, "health", None)
        if health is None:
            continue
        snap = health.snapshot()
        if snap.unrecovered:
            out.append(f"{snap.device} on {snap.port}: {snap.state.value}: {snap.message or snap.last_problem}")
    return out
