"""The wrench-feedback path, pure: FT sample -> tare -> dynamic-window filter -> Eq. 1-2 -> four servo
targets, and the decision of when the path must be in its safe state. No threads, no I/O, no
clocks (times are passed in); the runtime that runs it is `glovity.runtime.wrench.WrenchPath`.

    pipe = WrenchPipeline(mapper, DynamicWindowFilter(cfg.filter), tare)
    compensated, filtered, target_deg = pipe.step(raw_wrench, t_arrival_s, gravity_in_sensor)
    reasons = safe_reasons(t_now_s, last_sample_t_s, cfg.stale_after_s, ft_state, ft_msg, fa_state, fa_msg)

`WrenchPathConfig`: `stale_after_s` 0.015..0.5 s, `watchdog_period_s` 0.001..0.05 s (and at most
`stale_after_s`), `frame_period_s`, `gravity_in_sensor_mps2`, `latency_window`, `verify_neutral`.
`load_run_config(path)` splits a `glovity wrench run --config` file into the mapping, the
`[forearm]` and the `[path]` sections.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from glovity.config import bounded, check_fields
from glovity.errors import ConfigError

STANDARD_GRAVITY_MPS2 = 9.80665


@dataclass
class WrenchPathConfig:
    stale_after_s: float = bounded(0.05, 0.015, 0.5, "s")  # no valid FT frame for this long => neutral
    watchdog_period_s: float = bounded(0.01, 0.001, 0.05, "s")
    frame_period_s: float = bounded(0.01, 0.001, 0.1, "s")  # FT300 stream period; a slower cycle is "late"
    gravity_in_sensor_mps2: tuple[float, float, float] = bounded((0.0, 0.0, -STANDARD_GRAVITY_MPS2), -20.0, 20.0)
    latency_window: int = bounded(6000, 10, 1_000_000)  # 60 s at 100 Hz
    verify_neutral: bool = True  # read the goal registers back after the neutral command
    # How long a command may wait for the forearm's bus (its status read in progress) before it is skipped:
    # the FT reader thread that writes it must stay well inside stale_after_s on a silent or babbling bus.
    bus_wait_s: float = bounded(0.02, 0.001, 0.25, "s")

    def validate(self) -> None:
        check_fields(self)
        if self.watchdog_period_s > self.stale_after_s:
            raise ConfigError(
                f"watchdog_period_s ({self.watchdog_period_s}) must not exceed stale_after_s ({self.stale_after_s})"
            )
        if self.bus_wait_s >= self.stale_after_s:
            raise ConfigError(
                f"bus_wait_s ({self.bus_wait_s}) must be below stale_after_s ({self.stale_after_s}): a command "
                "waiting that long for the bus would make the FT stream look stale"
            )


class WrenchPipeline:
    """raw FT300 wrench (sensor frame) -> tare (bias and payload gravity, optional) -> dynamic-window
    filter (optional) -> Eq. 1-2 -> the four servo targets, clamped to the safe ranges."""

    def __init__(self, mapper, wrench_filter=None, tare=None) -> None:
        self.mapper = mapper
        self.filter = wrench_filter
        self.tare = tare

    def step(self, wrench_raw, t_s: float, gravity_in_sensor) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(compensated, filtered, target_deg) for one valid sample arriving at t_s."""
        raw = np.asarray(wrench_raw, dtype=float).reshape(6)
        w = raw
        if self.tare is not None:
            from glovity.paths.tare import compensate

            w = compensate(raw, gravity_in_sensor, self.tare)
        f = self.filter.update(w, t_s) if self.filter is not None else w
        return w, f, self.mapper.map(f)

    def reset(self) -> None:
        """Forget the filter's history (after a safe-state episode: the next sample starts afresh)."""
        if self.filter is not None:
            self.filter.reset()


def safe_reasons(
    t_now_s: float,
    last_sample_t_s: float | None,
    stale_after_s: float,
    ft_state=None,
    ft_message: str = "",
    forearm_state=None,
    forearm_message: str = "",
) -> list[tuple[str, str]]:
    """Why the wrench path must be safe now: (device, message) pairs; empty when it may drive the servos.

    `*_state` are the devices' `LinkState` (None: a device without a health record). The FT300 is a
    reason when its health is not OK (CONNECTING counts as OK: it has not failed yet), or when no valid
    frame arrived for `stale_after_s`; the forearm when its health is not OK."""
    from glovity.devices.health import LinkState

    out: list[tuple[str, str]] = []
    if ft_state is not None and ft_state not in (LinkState.OK, LinkState.CONNECTING):
        out.append(("ft300", ft_message or f"FT300 {ft_state.value}"))
    if last_sample_t_s is not None and t_now_s - last_sample_t_s > stale_after_s and not out:
        out.append(("ft300", f"no valid FT frame for {1000 * (t_now_s - last_sample_t_s):.0f} ms (stream stale)"))
    if forearm_state is not None and forearm_state is not LinkState.OK:
        out.append(("forearm", forearm_message or f"forearm {forearm_state.value}"))
    return out


def load_run_config(path: str | None):
    """(WrenchMapConfig, forearm section dict, path section dict) from one file."""
    from glovity.config import from_mapping, load_file
    from glovity.errors import ConfigError
    from glovity.paths.wrench_map import WrenchMapConfig, load_map_config
    from glovity.paths.wrench_path import WrenchPathConfig

    if path is None:
        return load_map_config(), {}, WrenchPathConfig()
    data = dict(load_file(path))
    fa = data.pop("forearm", {})
    pa = data.pop("path", {})
    try:
        map_cfg = from_mapping(WrenchMapConfig, data)
        path_cfg = from_mapping(WrenchPathConfig, pa, "path")
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from exc
    if not isinstance(fa, dict):
        raise ConfigError(f"{path}: forearm: expected a table/object")
    return map_cfg, fa, path_cfg
