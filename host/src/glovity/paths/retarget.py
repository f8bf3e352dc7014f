"""Glove -> robot hand retargeting: per-user calibration, linear mapping, Hall pinch override.

Pure (no I/O apart from the explicit calibration load/save helpers, no clocks:
time comes from the glove frames).

Mapping. Each robot DOF in the hand profile (``glovity/data/hands/*.json``)
names its glove source: a finger bend (``index``, ``middle``, ``ring``,
``little``), ``thumb_bend`` or ``thumb_rot``. The source is normalised with
the user's calibration, ``t = (x - open) / (closed - open)`` clamped to 0..1,
and mapped linearly onto the DOF's range: with ``direction -1`` (RH56: 1000 =
open) ``value = hi - t * (hi - lo)``.

Pinch override. Let ``w = clamp((pinch - pinch_start) / (pinch_full - pinch_start), 0, 1)``
with ``pinch_full <= 1``. Every DOF named in the profile's ``pinch_pose``
(RH56: thumb bend, thumb rotation, index) becomes ``(1 - w) * mapped + w * pose``:
unchanged below ``pinch_start``, continuous through both thresholds, and exactly
the pinch pose from ``pinch_full`` (so at level 1). The pinch pose is where this
robot's thumb and index tips touch, so when the operator's tips meet (the Hall
sensor reads 1) the robot's meet too, whatever the bend sensors say.

Smoothing. `LowPass` is a first-order low-pass per DOF with cutoff
``cutoff_hz`` (default 10 Hz: -3 dB at 10 Hz, 63 % of a step in 16 ms),
applied to the mapped values at the glove's frame rate, with
``alpha = 1 - exp(-2 pi fc dt)`` computed from the glove's own timestamps, so
the cutoff holds whatever the frame rate. A gap longer than ``reset_gap_s``
restarts the filter at the new value.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Literal
from collections.abc import Sequence

from glovity import storage
from glovity.config import bounded, check_fields, from_mapping, to_mapping
from glovity.errors import ConfigError

CALIBRATION_KIND = "glove-retarget"
FINGERS = ("index", "middle", "ring", "little")  # glove bend_deg order
Source = Literal["index", "middle", "ring", "little", "thumb_bend", "thumb_rot"]
MIN_SPAN_DEG = 5.0


# ---------------------------------------------------------------------------
# Hand profiles (data)
# ---------------------------------------------------------------------------


@dataclass
class DofProfile:
    name: str
    source: Source
    range: tuple[int, int]  # (lo, hi) device values
    direction: int  # -1: value falls from hi to lo as the human joint closes; +1: rises

    def validate(self) -> None:
        check_fields(self)
        lo, hi = self.range
        if lo >= hi:
            raise ConfigError(f"range: lo {lo} must be below hi {hi}")
        if self.direction not in (-1, 1):
            raise ConfigError(f"direction: must be -1 or 1, got {self.direction}")


@dataclass
class HandProfile:
    name: str
    dofs: list[DofProfile]
    pinch_pose: dict[str, int]  # DOF name -> value at which thumb and index tips touch
    description: str = ""
    device: str = "rh56"
    value_min: int = bounded(0, -32768, 32767)  # what the device accepts
    value_max: int = bounded(1000, -32768, 32767)

    def validate(self) -> None:
        check_fields(self)
        if not self.dofs:
            raise ConfigError("dofs: a hand profile needs at least one DOF")
        names = [d.name for d in self.dofs]
        if len(set(names)) != len(names):
            raise ConfigError(f"dofs: duplicate DOF names in {names}")
        for i, d in enumerate(self.dofs):
            lo, hi = d.range
            if lo < self.value_min or hi > self.value_max:
                raise ConfigError(f"dofs[{i}].range: {d.range} outside the device's {self.value_min}..{self.value_max}")
        by_name = {d.name: d for d in self.dofs}
        for k, v in self.pinch_pose.items():
            if k not in by_name:
                raise ConfigError(f"pinch_pose.{k}: no DOF of that name (DOFs: {', '.join(names)})")
            lo, hi = by_name[k].range
            if not lo <= v <= hi:
                raise ConfigError(f"pinch_pose.{k}: {v} outside the DOF range {lo}..{hi}")

    @property
    def dof_names(self) -> tuple[str, ...]:
        return tuple(d.name for d in self.dofs)

    def pinch_vector(self) -> tuple[int | None, ...]:
        return tuple(self.pinch_pose.get(d.name) for d in self.dofs)


def available_profiles() -> list[str]:
    root = resources.files("glovity") / "data" / "hands"
    return sorted(p.name[:-5] for p in root.iterdir() if p.name.endswith(".json"))


def load_profile(name_or_path: str) -> HandProfile:
    """A bundled profile by name (``rh56_right``) or a JSON file path."""
    p = Path(name_or_path)
    if p.suffix == ".json" and p.exists():
        text, where = p.read_text(), str(p)
    else:
        res = resources.files("glovity") / "data" / "hands" / f"{name_or_path}.json"
        if not res.is_file():
            raise ConfigError(
                f"no hand profile {name_or_path!r}; bundled profiles: "
                f"{', '.join(available_profiles())}, or pass a .json path"
            )
        text, where = res.read_text(), f"hand profile {name_or_path}"
    try:
        data = json.loads(text)
    except ValueError as exc:
        raise ConfigError(f"{where} is not valid JSON: {exc}") from exc
    try:
        return from_mapping(HandProfile, data)
    except ConfigError as exc:
        raise ConfigError(f"{where}: {exc}") from exc


# ---------------------------------------------------------------------------
# Per-user calibration
# ---------------------------------------------------------------------------


# Glove angles are reported within +-180 deg; a calibration outside is a broken file.
_DEG = (-180.0, 180.0, "deg")


@dataclass
class RetargetCalibration:
    glove_id: str = "default"
    open_bend_deg: tuple[float, float, float, float] = bounded((0.0, 0.0, 0.0, 0.0), *_DEG)  # index..little
    fist_bend_deg: tuple[float, float, float, float] = bounded((90.0, 95.0, 95.0, 90.0), *_DEG)
    thumb_bend_open_deg: float = bounded(0.0, *_DEG)
    thumb_bend_closed_deg: float = bounded(50.0, *_DEG)
    thumb_rot_open_deg: float = bounded(0.0, *_DEG)  # thumb alongside the index
    thumb_rot_opposed_deg: float = bounded(60.0, *_DEG)  # thumb across the palm
    pinch_start: float = bounded(0.3, 0.0, 1.0)  # pinch level where the override starts
    pinch_full: float = bounded(0.9, 0.0, 1.0)  # pinch level where the pinch pose is reached (<= 1)
    version: int = 1

    def validate(self) -> None:
        check_fields(self)
        for i, (o, f) in enumerate(zip(self.open_bend_deg, self.fist_bend_deg)):
            if abs(f - o) < MIN_SPAN_DEG:
                raise ConfigError(
                    f"fist_bend_deg[{i}] ({FINGERS[i]}): {f} is within "
                    f"{MIN_SPAN_DEG} deg of the open hand {o}; recalibrate"
                )
        if abs(self.thumb_bend_closed_deg - self.thumb_bend_open_deg) < MIN_SPAN_DEG:
            raise ConfigError("thumb_bend_closed_deg: within 5 deg of thumb_bend_open_deg")
        if abs(self.thumb_rot_opposed_deg - self.thumb_rot_open_deg) < MIN_SPAN_DEG:
            raise ConfigError("thumb_rot_opposed_deg: within 5 deg of thumb_rot_open_deg")
        if not 0.0 <= self.pinch_start < self.pinch_full <= 1.0:
            raise ConfigError(
                f"pinch_start/pinch_full: need 0 <= start < full <= 1, got {self.pinch_start}, {self.pinch_full}"
            )

    def __post_init__(self) -> None:
        self.open_bend_deg = tuple(float(x) for x in self.open_bend_deg)
        self.fist_bend_deg = tuple(float(x) for x in self.fist_bend_deg)
        self.validate()

    def span(self, source: str) -> tuple[float, float]:
        """(value at open, value at closed) of a glove source."""
        if source in FINGERS:
            i = FINGERS.index(source)
            return self.open_bend_deg[i], self.fist_bend_deg[i]
        if source == "thumb_bend":
            return self.thumb_bend_open_deg, self.thumb_bend_closed_deg
        if source == "thumb_rot":
            return self.thumb_rot_open_deg, self.thumb_rot_opposed_deg
        raise KeyError(source)


def save_calibration(cal: RetargetCalibration) -> Path:
    path = storage.calibration_path(CALIBRATION_KIND, cal.glove_id)
    return storage.save_json(path, to_mapping(cal))


def load_calibration(glove_id: str) -> RetargetCalibration | None:
    """The saved calibration of this glove, or None if there is none."""
    path = storage.calibration_path(CALIBRATION_KIND, glove_id)
    if not path.exists():
        return None
    try:
        data = storage.load_json(path)
    except ValueError as exc:
        raise ConfigError(
            f"calibration file {path} is not valid JSON ({exc}); run `glovity glove calibrate` again"
        ) from exc
    try:
        return from_mapping(RetargetCalibration, data)
    except ConfigError as exc:
        raise ConfigError(f"calibration file {path}: {exc}; run `glovity glove calibrate` again") from exc


# ---------------------------------------------------------------------------
# Mapping
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class HandInputs:
    bend_deg: tuple[float, float, float, float]  # index, middle, ring, little
    thumb_bend_deg: float
    thumb_rot_deg: float
    pinch: float  # 0..1

    @staticmethod
    def from_state(state) -> HandInputs:
        """From a glovity.devices.glove.link.GloveState (or anything with those fields)."""
        return HandInputs(tuple(state.bend_deg), state.thumb_bend_deg, state.thumb_rot_deg, state.pinch)

    def source(self, name: str) -> float:
        if name in FINGERS:
            return self.bend_deg[FINGERS.index(name)]
        if name == "thumb_bend":
            return self.thumb_bend_deg
        if name == "thumb_rot":
            return self.thumb_rot_deg
        raise KeyError(name)


def _unit(x: float) -> float:
    if x != x:  # NaN from a broken sensor: treat as open, never as a closing command
        return 0.0
    return 0.0 if x < 0.0 else 1.0 if x > 1.0 else x


def pinch_weight(pinch: float, cal: RetargetCalibration) -> float:
    """0 below pinch_start, 1 from pinch_full, linear in between."""
    return _unit((pinch - cal.pinch_start) / (cal.pinch_full - cal.pinch_start))


def map_linear(inputs: HandInputs, cal: RetargetCalibration, profile: HandProfile) -> tuple[float, ...]:
    """Calibrated linear mapping without the pinch override, in profile DOF order."""
    out = []
    for d in profile.dofs:
        x_open, x_closed = cal.span(d.source)
        t = _unit((inputs.source(d.source) - x_open) / (x_closed - x_open))
        lo, hi = d.range
        out.append(hi - t * (hi - lo) if d.direction < 0 else lo + t * (hi - lo))
    return tuple(out)


def retarget(inputs: HandInputs, cal: RetargetCalibration, profile: HandProfile) -> tuple[float, ...]:
    """Device values (floats within each DOF range), pinch override applied."""
    base = map_linear(inputs, cal, profile)
    w = pinch_weight(inputs.pinch, cal)
    if w <= 0.0:
        return base
    out = []
    for b, p, d in zip(base, profile.pinch_vector(), profile.dofs):
        if p is None:
            out.append(b)
        else:  # clamp: float rounding of the blend must not step outside the range
            out.append(min(d.range[1], max(d.range[0], (1.0 - w) * b + w * p)))
    return tuple(out)


class LowPass:
    """First-order low-pass per channel; alpha from the cutoff and each sample's dt."""

    def __init__(self, cutoff_hz: float = 10.0, reset_gap_s: float = 0.25):
        if not (isinstance(cutoff_hz, (int, float)) and 0 < cutoff_hz <= 1000):  # also refuses NaN
            raise ConfigError(f"cutoff_hz: {cutoff_hz!r} is out of range (allowed: 0 < cutoff_hz <= 1000 Hz)")
        if not (isinstance(reset_gap_s, (int, float)) and 0 < reset_gap_s <= 10):
            raise ConfigError(f"reset_gap_s: {reset_gap_s!r} is out of range (allowed: 0 < reset_gap_s <= 10 s)")
        self.cutoff_hz = cutoff_hz
        self.reset_gap_s = reset_gap_s
        self._y: list[float] | None = None
        self._t: float | None = None

    def reset(self) -> None:
        self._y = self._t = None

    def alpha(self, dt_s: float) -> float:
        return 1.0 - math.exp(-2.0 * math.pi * self.cutoff_hz * dt_s)

    def update(self, x: Sequence[float], t_s: float) -> tuple[float, ...]:
        if self._y is None or self._t is None or not 0.0 < t_s - self._t <= self.reset_gap_s:
            self._y = list(x)
        else:
            a = self.alpha(t_s - self._t)
            self._y = [y + a * (v - y) for y, v in zip(self._y, x)]
        self._t = t_s
        return tuple(self._y)


class Retargeter:
    """GloveState -> smoothed, rounded, clamped device values in the profile's DOF order."""

    def __init__(self, profile: HandProfile, calibration: RetargetCalibration | None = None, cutoff_hz: float = 10.0):
        self.profile = profile
        self.calibration = calibration or RetargetCalibration()
        self.filter = LowPass(cutoff_hz)
        self._lo = [d.range[0] for d in profile.dofs]
        self._hi = [d.range[1] for d in profile.dofs]

    def raw(self, state) -> tuple[float, ...]:
        return retarget(HandInputs.from_state(state), self.calibration, self.profile)

    def update(self, state) -> tuple[int, ...]:
        smooth = self.filter.update(self.raw(state), state.t_device_s)
        return tuple(max(lo, min(hi, int(round(v)))) for v, lo, hi in zip(smooth, self._lo, self._hi))


# ---------------------------------------------------------------------------
# Guided calibration capture (pure: the CLI feeds it glove states)
# ---------------------------------------------------------------------------

CALIBRATION_STEPS: tuple[tuple[str, str], ...] = (
    ("open", "Open your hand flat, fingers straight, thumb resting alongside the index"),
    ("fist", "Make a fist: curl all four fingers fully (thumb outside)"),
    ("thumb_flexed", "Open the fingers; bend the thumb fully (tip toward the base of the little finger)"),
    ("thumb_opposed", "Swing the thumb across the palm, as far as it goes, keeping it straight"),
    ("pinch", "Touch the thumb tip to the index tip firmly and hold"),
)


@dataclass
class _Acc:
    n: int = 0
    sums: list[float] = field(default_factory=lambda: [0.0] * 7)

    def add(self, v: Sequence[float]) -> None:
        self.n += 1
        self.sums = [s + x for s, x in zip(self.sums, v)]

    def mean(self) -> list[float]:
        return [s / self.n for s in self.sums]


class CalibrationCapture:
    """Averages glove states per step and turns them into a RetargetCalibration."""

    def __init__(self) -> None:
        self._acc = {name: _Acc() for name, _ in CALIBRATION_STEPS}

    def add(self, step: str, state) -> None:
        if step not in self._acc:
            raise KeyError(f"unknown calibration step {step!r}")
        i = HandInputs.from_state(state)
        self._acc[step].add([*i.bend_deg, i.thumb_bend_deg, i.thumb_rot_deg, i.pinch])

    def samples(self, step: str) -> int:
        return self._acc[step].n

    def result(self, glove_id: str, thumb_rotation: bool = True) -> RetargetCalibration:
        """The calibration; ConfigError naming the step to repeat if a pose did not register.

        ``thumb_rotation=False`` keeps the default thumb rotation span (for a glove
        whose thumb rotation estimate is unusable) instead of refusing.
        """
        for name, _ in CALIBRATION_STEPS:
            if self._acc[name].n == 0:
                raise ConfigError(
                    f"calibration step {name!r} captured no glove frames; check the glove is streaming and repeat"
                )
        m = {name: self._acc[name].mean() for name, _ in CALIBRATION_STEPS}
        open_, fist = m["open"], m["fist"]
        for i, f in enumerate(FINGERS):
            if abs(fist[i] - open_[i]) < MIN_SPAN_DEG:
                raise ConfigError(
                    f"fist step: {f} bend {fist[i]:.1f} deg is within "
                    f"{MIN_SPAN_DEG:.0f} deg of the open hand ({open_[i]:.1f}); "
                    f"curl the fingers fully and repeat"
                )
        if abs(m["thumb_flexed"][4] - open_[4]) < MIN_SPAN_DEG:
            raise ConfigError("thumb_flexed step: the thumb bend barely changed; bend the thumb fully and repeat")
        default = RetargetCalibration()
        rot_open, rot_opposed = open_[5], m["thumb_opposed"][5]
        if not thumb_rotation:
            rot_open, rot_opposed = default.thumb_rot_open_deg, default.thumb_rot_opposed_deg
        elif abs(rot_opposed - rot_open) < MIN_SPAN_DEG:
            raise ConfigError(
                "thumb_opposed step: the thumb rotation barely changed; swing the thumb across the palm and repeat"
            )
        p_open, p_touch = open_[6], m["pinch"][6]
        if p_touch - p_open < 0.1:
            raise ConfigError(
                f"pinch step: the Hall pinch level rose only from {p_open:.2f} to "
                f"{p_touch:.2f}; check the magnet and the Hall sensor "
                f"(`glovity glove monitor`) and repeat"
            )
        full = min(1.0, p_touch)
        start = p_open + 0.25 * (full - p_open)
        return RetargetCalibration(
            glove_id=glove_id,
            open_bend_deg=tuple(round(x, 2) for x in open_[:4]),
            fist_bend_deg=tuple(round(x, 2) for x in fist[:4]),
            thumb_bend_open_deg=round(open_[4], 2),
            thumb_bend_closed_deg=round(m["thumb_flexed"][4], 2),
            thumb_rot_open_deg=round(rot_open, 2),
            thumb_rot_opposed_deg=round(rot_opposed, 2),
            pinch_start=round(start, 4),
            pinch_full=round(full, 4),
        )
