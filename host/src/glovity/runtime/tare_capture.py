"""The tare capture: the I/O half of `paths.tare` (readings are waited for here; the fit is pure there).

- `collect_readings(ft, poses, move_to)`: at each orientation, let the wrist settle, then average
  `samples_per_pose` FT samples; returns the means and gravity in the sensor frame, for
  `paths.tare.fit_tare` (`glovity wrench tare`).
- `rest_readings(ft, n)`: `n` samples at one orientation, for `paths.tare.bias_tare` (the teleop
  runtime's `tare = "rest"`: the bias at rest before the run, the hand's weight included).
"""

from __future__ import annotations

import numpy as np

from glovity.errors import StaleStream
from glovity.paths.tare import gravity_in_sensor
from glovity.runtime.clock import now


def _no_sample(timeout_s: float) -> StaleStream:
    return StaleStream(
        f"FT300: no sample for {timeout_s} s during the tare; check the sensor stream (glovity ft monitor)"
    )


def collect_readings(
    ft, poses, move_to, samples_per_pose: int = 20, settle_s: float = 0.2, sample_timeout_s: float = 0.5
):
    """Average `samples_per_pose` FT samples at each pose.

    `ft` is an FT300 (anything with wait_sample(timeout_s) -> sample with .wrench).
    `poses` are R_base_sensor matrices; `move_to(R)` brings the wrist there and
    returns when it is at rest (a twin: sets its gravity; a person: waits for
    Enter; an arm: moves and waits). Returns (N x 6 mean wrenches, N x 3 gravity
    in the sensor frame).
    """
    means, gravs = [], []
    for r in poses:
        move_to(r)
        t_end = now() + settle_s
        while now() < t_end:
            ft.wait_sample(min(sample_timeout_s, max(0.0, t_end - now())))
        got = []
        while len(got) < samples_per_pose:
            s = ft.wait_sample(sample_timeout_s)
            if s is None:
                raise _no_sample(sample_timeout_s)
            got.append(s.wrench)
        means.append(np.mean(got, axis=0))
        gravs.append(gravity_in_sensor(r))
    return np.array(means), np.array(gravs)


def rest_readings(ft, n: int = 50, sample_timeout_s: float = 1.0) -> np.ndarray:
    """`n` consecutive FT samples (N x 6) with the sensor at rest."""
    got = []
    while len(got) < n:
        s = ft.wait_sample(sample_timeout_s)
        if s is None:
            raise _no_sample(sample_timeout_s)
        got.append(np.asarray(s.wrench, dtype=float))
    return np.array(got)
