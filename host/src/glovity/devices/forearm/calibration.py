"""Per-device forearm calibration: neutral and safe min/max angle of each servo.

Angles are absolute servo angles in degrees (pulse x 360/4096; 180 deg = pulse
2048, the XL330 centre). Saved as JSON at
``glovity.storage.calibration_path("forearm", device_id)``, where device_id is
the USB serial number of the adapter (U2D2) so two rigs never share one file.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field

from glovity import storage
from glovity.config import from_mapping, to_mapping
from glovity.errors import ConfigError

log = logging.getLogger(__name__)

# Conservative default until the wearer calibrates: +-30 deg around the centre.
DEFAULT_NEUTRAL_DEG = 180.0
DEFAULT_HALF_RANGE_DEG = 30.0
# Widest range one servo may be given (deg): the pads slide on the skin; a typo such as a 500 deg half
# range must not hand them the whole turn.
MAX_RANGE_DEG = 180.0
MAX_HALF_RANGE_DEG = MAX_RANGE_DEG / 2


def check_half_range_deg(value: float, where: str = "--half-range-deg") -> float:
    """The half range of `glovity wrench calibrate --non-interactive`: finite, 1..90 deg (ConfigError else)."""
    import math

    from glovity.errors import ConfigError

    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ConfigError(f"{where}: must be a finite number of degrees, got {value!r}")
    if not 1.0 <= value <= MAX_HALF_RANGE_DEG:
        raise ConfigError(f"{where}: {value:g} is out of range (allowed: 1..{MAX_HALF_RANGE_DEG:g} deg)")
    return float(value)


@dataclass
class ServoCalibration:
    servo_id: int
    neutral_deg: float = DEFAULT_NEUTRAL_DEG
    min_deg: float = DEFAULT_NEUTRAL_DEG - DEFAULT_HALF_RANGE_DEG
    max_deg: float = DEFAULT_NEUTRAL_DEG + DEFAULT_HALF_RANGE_DEG

    def validate(self) -> None:
        import math

        for name in ("neutral_deg", "min_deg", "max_deg"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ConfigError(f"servo {self.servo_id}: {name} must be a finite angle, got {v!r}")
        if not 0.0 <= self.min_deg < self.max_deg <= 360.0:
            raise ConfigError(
                f"servo {self.servo_id}: need 0 <= min_deg < max_deg <= 360, got min {self.min_deg} max {self.max_deg}"
            )
        if self.max_deg - self.min_deg > MAX_RANGE_DEG:
            raise ConfigError(
                f"servo {self.servo_id}: range {self.min_deg:g}..{self.max_deg:g} deg is "
                f"{self.max_deg - self.min_deg:g} deg wide (allowed: at most {MAX_RANGE_DEG:g} deg); "
                "run `glovity wrench calibrate` again"
            )
        if not self.min_deg <= self.neutral_deg <= self.max_deg:
            raise ConfigError(
                f"servo {self.servo_id}: neutral_deg {self.neutral_deg} is outside [{self.min_deg}, {self.max_deg}]"
            )


@dataclass
class ForearmCalibration:
    device_id: str = "default"
    servos: list[ServoCalibration] = field(default_factory=list)

    def validate(self) -> None:
        ids = [s.servo_id for s in self.servos]
        if len(set(ids)) != len(ids):
            raise ConfigError(f"servos: duplicate servo ids {ids}")
        for s in self.servos:  # a saved file is checked as strictly as a new calibration
            s.validate()

    def for_ids(self, servo_ids: list[int]) -> list[ServoCalibration]:
        """Entries in `servo_ids` order; ids without an entry get the default range."""
        by_id = {s.servo_id: s for s in self.servos}
        missing = [i for i in servo_ids if i not in by_id]
        if missing:
            log.warning(
                "forearm calibration %s has no entry for servo(s) %s; using the default "
                "%.0f +- %.0f deg. Run `glovity wrench calibrate`.",
                self.device_id,
                missing,
                DEFAULT_NEUTRAL_DEG,
                DEFAULT_HALF_RANGE_DEG,
            )
        return [by_id.get(i) or ServoCalibration(i) for i in servo_ids]


def default_calibration(servo_ids: list[int], device_id: str = "default") -> ForearmCalibration:
    return ForearmCalibration(device_id, [ServoCalibration(i) for i in servo_ids])


def device_id_for_port(port: str) -> str:
    """USB serial number of the adapter behind `port`; 'default' when there is none (ptys)."""
    try:
        from serial.tools import list_ports

        real = os.path.realpath(port)
        for p in list_ports.comports():
            if os.path.realpath(p.device) == real and p.serial_number:
                return str(p.serial_number)
    except Exception:  # pragma: no cover - platform dependent
        log.debug("cannot list ports to find the serial number of %s", port, exc_info=True)
    return "default"


def save(cal: ForearmCalibration):
    for s in cal.servos:
        s.validate()
    return storage.save_json(storage.calibration_path("forearm", cal.device_id), to_mapping(cal))


def load(device_id: str, servo_ids: list[int] | None = None) -> ForearmCalibration:
    """The saved calibration of `device_id`, or the default range (with a warning) if none is saved."""
    path = storage.calibration_path("forearm", device_id)
    if not path.exists():
        log.warning(
            "no forearm calibration for device %s (%s); using the default %.0f +- %.0f deg. "
            "Run `glovity wrench calibrate`.",
            device_id,
            path,
            DEFAULT_NEUTRAL_DEG,
            DEFAULT_HALF_RANGE_DEG,
        )
        return default_calibration(list(servo_ids or [1, 2, 3, 4]), device_id)
    try:
        return from_mapping(ForearmCalibration, storage.load_json(path))
    except (ValueError, ConfigError) as exc:
        raise ConfigError(
            f"forearm calibration {path} is invalid: {exc}. Delete it and run `glovity wrench calibrate` again"
        ) from exc
