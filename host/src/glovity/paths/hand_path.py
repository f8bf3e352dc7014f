"""The dexterous hand paths, pure: their config and the decisions they make (no threads, no I/O,
no clocks: times are passed in). The runtime that runs them is `glovity.runtime.hand`.

- glove -> RH56: `paths.retarget.Retargeter.update(state)` (calibrated linear map, Hall pinch
  override, low-pass on the glove's clock); the result goes to the RH56 bus.
- RH56 forces -> glove ERMs: `haptics_duty(...)`: the haptics mapping of the newest force
  reading, or all off while the hand is not OK, the glove is stale, or the forces are older than
  `hand_stale_s`.

`HandPathConfig` bounds: `cutoff_hz` 0.5..100, `haptics_rate_hz` 50..1000 (the haptics path's
watchdog rate: how often the ERM duty is checked against stale inputs; the duty itself is sent on
every new force reading), `glove_stale_s` 0.01..1 s, `hand_stale_s` 0.02..1 s, `speed` 1..1000,
`force_threshold_g` 1..1000 g and above `haptics.dead_zone_g` (refused, never clamped: the hand
keeps it).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from glovity.config import bounded, check_fields
from glovity.devices.rh56.bus import HandBusConfig
from glovity.errors import ConfigError
from glovity.paths.haptics import OFF, HapticsConfig, rh56_forces_to_erm
from glovity.paths.stale import is_stale


@dataclass
class HandPathConfig:
    profile: str = "rh56_right"  # bundled hand profile name or a .json path
    cutoff_hz: float = bounded(10.0, 0.5, 100.0, "Hz")  # retargeting low-pass cutoff
    haptics_rate_hz: float = bounded(60.0, 50.0, 1000.0, "Hz")  # the haptics watchdog rate (stale -> ERMs off)
    glove_stale_s: float = bounded(0.1, 0.01, 1.0, "s")  # no glove frame for this long: hand holds, ERMs off
    hand_stale_s: float = bounded(0.2, 0.02, 1.0, "s")  # no RH56 force reading for this long: ERMs off
    speed: int | None = bounded(1000, 1, 1000)  # SPEED_SET written at start (None: leave the hand's)
    # FORCE_SET written at start (None: leave the hand's). The hand keeps it, so a bad value
    # would outlive this run: it is refused, never clamped.
    force_threshold_g: int | None = bounded(None, 1, 1000, "g")
    haptics: HapticsConfig = field(default_factory=HapticsConfig)
    bus: HandBusConfig = field(default_factory=HandBusConfig)

    def validate(self) -> None:
        check_fields(self)
        for name in ("haptics", "bus"):
            try:
                getattr(self, name).validate()
            except ConfigError as exc:
                raise ConfigError(f"{name}.{exc}") from exc
        if self.force_threshold_g is not None and self.force_threshold_g <= self.haptics.dead_zone_g:
            raise ConfigError(
                f"force_threshold_g: {self.force_threshold_g} g is not above haptics.dead_zone_g "
                f"({self.haptics.dead_zone_g:g} g): the fingers would stop before any force reaches the ERMs "
                f"(allowed: {self.haptics.dead_zone_g:g} < force_threshold_g <= 1000 g, or null)"
            )

    def __post_init__(self) -> None:
        self.validate()


def haptics_duty(
    t_now_s: float,
    forces_g,
    t_forces_s: float | None,
    config: HandPathConfig,
    hand_ok: bool = True,
    glove_fresh: bool = True,
) -> tuple[tuple[float, ...], str]:
    """The ERM duties to send now and, when they are all off for safety, why ("" when mapped).

    Off while the hand is not OK, the glove is stale, or the newest force reading is missing or
    older than `hand_stale_s`; otherwise the haptics mapping of the forces."""
    if not hand_ok:
        return OFF, "RH56 not OK"
    if not glove_fresh:
        return OFF, "glove stale"
    if forces_g is None or is_stale(t_forces_s, t_now_s, config.hand_stale_s):
        return OFF, f"no RH56 force reading for {config.hand_stale_s:g} s"
    return rh56_forces_to_erm(forces_g, config.haptics), ""
