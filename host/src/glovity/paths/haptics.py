"""RH56 contact force -> glove ERM duty, per finger. Pure.

Per finger: ``duty = 0`` up to ``dead_zone_g``; then linear from ``min_duty``
at the dead zone to ``max_duty`` at ``saturation_g``; ``max_duty`` above.
Negative FORCE_ACT readings (sensor offset; the register is signed int16)
count as no contact. The thumb ERM takes the larger of the thumb bend and
thumb rotation forces.

RH56 force order: little, ring, middle, index, thumb bend, thumb rotation.
ERM order (glove): thumb, index, middle, ring, little.
"""

from __future__ import annotations

from dataclasses import dataclass
from collections.abc import Sequence

from glovity.config import bounded, check_fields
from glovity.errors import ConfigError

ERM_FINGERS = ("thumb", "index", "middle", "ring", "little")
OFF = (0.0, 0.0, 0.0, 0.0, 0.0)


@dataclass
class HapticsConfig:
    dead_zone_g: float = bounded(40.0, 0.0, 1500.0, "g")  # below: no vibration (sensor noise, light touches)
    saturation_g: float = bounded(600.0, 1.0, 3000.0, "g")  # at and above: max_duty
    # Duty just above the dead zone (raise it if the ERMs stall at low duty). Duties are
    # fractions of full drive; the glove firmware's erm.max_total_duty caps the sum on top.
    min_duty: float = bounded(0.0, 0.0, 1.0)
    max_duty: float = bounded(1.0, 0.0, 1.0)

    def validate(self) -> None:
        check_fields(self)
        if self.saturation_g <= self.dead_zone_g:
            raise ConfigError(f"saturation_g: {self.saturation_g} must exceed dead_zone_g {self.dead_zone_g}")
        if not 0.0 <= self.min_duty <= self.max_duty <= 1.0:
            raise ConfigError(f"min_duty/max_duty: need 0 <= min <= max <= 1, got {self.min_duty}, {self.max_duty}")


def force_to_duty(force_g: float, cfg: HapticsConfig) -> float:
    if not force_g > cfg.dead_zone_g:  # also catches NaN
        return 0.0
    t = (force_g - cfg.dead_zone_g) / (cfg.saturation_g - cfg.dead_zone_g)
    if t >= 1.0:
        return cfg.max_duty
    return cfg.min_duty + (cfg.max_duty - cfg.min_duty) * t


def rh56_forces_to_erm(forces_g: Sequence[float], cfg: HapticsConfig) -> tuple[float, ...]:
    """Six RH56 FORCE_ACT values (grams) -> five ERM duties (thumb, index, middle, ring, little)."""
    if len(forces_g) != 6:
        raise ValueError(f"need 6 RH56 forces, got {len(forces_g)}")
    little, ring, middle, index, thumb_bend, thumb_rot = forces_g
    per_finger = (max(thumb_bend, thumb_rot), index, middle, ring, little)
    return tuple(force_to_duty(f, cfg) for f in per_finger)
