"""What a recorded stream holds: fields with shape, dtype, unit and frame; the standard streams.

A stream is one source of samples at its own (native) rate: each sample is one
monotonic timestamp (float64 seconds, `time.monotonic()` on this host) plus the
values of its fields. The schemas here are the single source of truth for the
key table in record/README.md (a test checks that the table matches).

Values are passed to `Stream.append` either flat (one number per element, fields
in order) or as one entry per field; the recorder converts them on its own
thread, never on the caller's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from glovity.errors import ConfigError

KINDS = ("lowdim", "image")
RESAMPLE = ("hold", "linear")
DTYPES = ("float64", "float32", "int64", "int32", "int16", "uint8", "bool")


@dataclass(frozen=True)
class Field:
    """One named part of a sample."""

    name: str
    shape: tuple[int, ...] = ()  # per-sample shape; () is a scalar
    dtype: str = "float64"  # stored dtype of the native array
    unit: str = ""
    frame: str = ""  # coordinate frame, element order or meaning of the axes
    # |value| limits: a sample with any element at or beyond lo/hi counts as saturated
    # (scalars or one value per element); None: not checked.
    saturation: tuple | None = None
    table: bool = True  # also resampled into the fixed-rate table

    @property
    def size(self) -> int:
        return int(math.prod(self.shape)) if self.shape else 1


@dataclass(frozen=True)
class StreamSchema:
    """A stream's fields, its nominal rate and how it is resampled."""

    fields: tuple[Field, ...]
    rate_hz: float  # nominal native rate: cadence and missed-frame checks use it
    kind: str = "lowdim"  # "lowdim" (numbers) or "image" (one uint8 H x W x 3 array per sample)
    resample: str = "hold"  # table value at t: last sample at or before t ("hold") or interpolated ("linear")
    stale_after_s: float | None = None  # a gap longer than this is a stale stream; None: max(0.1, 5 / rate_hz)
    description: str = ""
    # sampled only while its path acts (the arm's targets: only while the clutch is engaged): its silences
    # are the operator's, so the stale and cadence gates pass over it (dropped and bad samples still count)
    event: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "fields", tuple(self.fields))

    def validate(self, name: str = "stream") -> None:
        if not self.fields:
            raise ConfigError(f"{name}.fields: a stream needs at least one field")
        if self.kind not in KINDS:
            raise ConfigError(f"{name}.kind: must be one of {', '.join(KINDS)}, got {self.kind!r}")
        if self.resample not in RESAMPLE:
            raise ConfigError(f"{name}.resample: must be one of {', '.join(RESAMPLE)}, got {self.resample!r}")
        if not (isinstance(self.rate_hz, (int, float)) and 0.01 <= self.rate_hz <= 100_000):
            raise ConfigError(f"{name}.rate_hz: {self.rate_hz!r} out of 0.01..100000")
        if self.stale_after_s is not None and not 0 < self.stale_after_s <= 3600:
            raise ConfigError(f"{name}.stale_after_s: {self.stale_after_s!r} out of 0..3600 (or null)")
        seen = set()
        for f in self.fields:
            where = f"{name}.fields.{f.name}"
            if not f.name.isidentifier() or f.name == "t_s":
                raise ConfigError(f"{where}: field names are identifiers other than 't_s', got {f.name!r}")
            if f.name in seen:
                raise ConfigError(f"{where}: duplicate field name")
            seen.add(f.name)
            if f.dtype not in DTYPES:
                raise ConfigError(f"{where}.dtype: must be one of {', '.join(DTYPES)}, got {f.dtype!r}")
            if any((not isinstance(d, int)) or d < 1 for d in f.shape):
                raise ConfigError(f"{where}.shape: dimensions must be integers >= 1, got {f.shape!r}")
            if f.saturation is not None:
                if len(f.saturation) != 2:
                    raise ConfigError(f"{where}.saturation: expected (lo, hi), got {f.saturation!r}")
                lo, hi = (np.broadcast_to(np.asarray(v, dtype=float), f.shape or (1,)) for v in f.saturation)
                if np.any(lo >= hi):
                    raise ConfigError(f"{where}.saturation: lo must be below hi, got {f.saturation!r}")
        if self.kind == "image":
            f = self.fields[0]
            if len(self.fields) != 1 or f.dtype != "uint8" or len(f.shape) != 3 or f.shape[2] != 3:
                raise ConfigError(f"{name}: an image stream has exactly one uint8 field of shape (H, W, 3)")
            if self.resample != "hold":
                raise ConfigError(f"{name}.resample: images are resampled with 'hold' only")

    @property
    def width(self) -> int:
        """Numbers per low-dim sample (all fields flattened)."""
        return sum(f.size for f in self.fields)

    @property
    def stale_s(self) -> float:
        return self.stale_after_s if self.stale_after_s is not None else max(0.1, 5.0 / self.rate_hz)

    def with_rate(self, rate_hz: float) -> StreamSchema:
        return replace(self, rate_hz=rate_hz)

    def with_saturation(self, field_name: str, lo, hi) -> StreamSchema:
        """The same schema with saturation limits on one field (e.g. the servos' calibrated range)."""
        names = [f.name for f in self.fields]
        if field_name not in names:
            raise ConfigError(f"no field {field_name!r} (fields: {', '.join(names)})")
        lo_t = tuple(np.ravel(lo).tolist()) if np.ndim(lo) else float(lo)
        hi_t = tuple(np.ravel(hi).tolist()) if np.ndim(hi) else float(hi)
        return replace(
            self,
            fields=tuple(replace(f, saturation=(lo_t, hi_t)) if f.name == field_name else f for f in self.fields),
        )

    def as_dict(self) -> dict:
        return {
            "kind": self.kind,
            "rate_hz": self.rate_hz,
            "resample": self.resample,
            "stale_after_s": self.stale_s,
            "event": self.event,
            "description": self.description,
            "fields": [
                {
                    "name": f.name,
                    "shape": list(f.shape),
                    "dtype": f.dtype,
                    "unit": f.unit,
                    "frame": f.frame,
                    "saturation": None if f.saturation is None else [list(np.ravel(v)) for v in f.saturation],
                    "table": f.table,
                }
                for f in self.fields
            ],
        }

    @classmethod
    def from_dict(cls, d: dict) -> StreamSchema:
        fields = []
        for fd in d["fields"]:
            sat = fd.get("saturation")
            if sat is not None:
                sat = tuple(v[0] if len(v) == 1 else tuple(v) for v in sat)
            fields.append(
                Field(
                    fd["name"],
                    tuple(fd["shape"]),
                    fd["dtype"],
                    fd.get("unit", ""),
                    fd.get("frame", ""),
                    sat,
                    fd.get("table", True),
                )
            )
        return cls(
            tuple(fields),
            d["rate_hz"],
            d.get("kind", "lowdim"),
            d.get("resample", "hold"),
            d.get("stale_after_s"),
            d.get("description", ""),
            bool(d.get("event", False)),
        )


def table_key(stream: str, schema: StreamSchema, f: Field) -> str:
    """Key of a field in the resampled table (`data/<key>`): the stream name for an image, else stream_field."""
    return stream if schema.kind == "image" else f"{stream}_{f.name}"


def table_shape(f: Field) -> tuple[int, ...]:
    """Per-step shape in the table: low-dim scalars become (1,), so every low-dim array is (T, D...)."""
    return f.shape if f.shape else (1,)


# -- the standard streams of the rig (issue 13) ------------------------------------------------------

WRENCH_ORDER = "[fx, fy, fz, tx, ty, tz]"
RH56_ORDER = "little, ring, middle, index, thumb bend, thumb rotation; 0..1000, 1000 = open"
ERM_ORDER = "thumb, index, middle, ring, little"
POSE6 = "[x, y, z, rx, ry, rz]: position and rotation vector"


def glove(rate_hz: float = 100.0) -> StreamSchema:
    """GloveLink STATE frames (what the operator's hand did, and the ERM duty the glove applied)."""
    return StreamSchema(
        (
            Field("bend_deg", (4,), unit="deg", frame="index, middle, ring, little flexion (firmware fusion)"),
            Field("thumb_bend_deg", unit="deg", frame="thumb flexion"),
            Field("thumb_rot_deg", unit="deg", frame="thumb rotation (opposition)"),
            Field("pinch", unit="0..1", frame="Hall pinch level: 0 open, 1 thumb and index tips touch"),
            Field("hall_uv", dtype="int32", unit="uV", frame="raw 49E Hall sensor voltage"),
            Field("erm_applied", (5,), unit="duty 0..1", frame=ERM_ORDER + "; as applied by the glove (STATE)"),
            Field("t_device_s", unit="s", frame="glove clock (unwrapped ticks_us); not synchronised", table=False),
        ),
        rate_hz,
        description="glove angles, pinch level and Hall, ERM duty applied (GloveLink STATE)",
    )


def tracker(rate_hz: float = 90.0) -> StreamSchema:
    return StreamSchema(
        (
            Field("position_m", (3,), unit="m", frame="tracker source's world frame"),
            Field("quat_wxyz", (4,), unit="1", frame="unit quaternion w, x, y, z; tracker world frame"),
            Field("valid", dtype="bool", unit="bool", frame="source reports tracking OK"),
        ),
        rate_hz,
        description="wrist tracker pose (PoseSample)",
    )


def arm(rate_hz: float = 500.0) -> StreamSchema:
    return StreamSchema(
        (
            Field("q_rad", (6,), unit="rad", frame="UR5e joints base, shoulder, elbow, wrist 1-3"),
            Field("tcp_pose", (6,), unit="m, rad", frame=POSE6 + " of the TCP in the UR base frame"),
        ),
        rate_hz,
        resample="linear",
        description="UR5e measured joints and TCP pose (RTDE actual_q, actual_TCP_pose)",
    )


def arm_cmd(rate_hz: float = 100.0) -> StreamSchema:
    return StreamSchema(
        (
            Field("tcp_target", (6,), unit="m, rad", frame=POSE6 + " TCP target in the UR base frame"),
            Field("q_target", (6,), unit="rad", frame="joint target (IK) sent with servoJ"),
        ),
        rate_hz,
        description="arm targets commanded by the arm path (after limits), while the clutch is engaged",
        event=True,
    )


def ft(rate_hz: float = 100.0, saturation_force_n: float = 300.0, saturation_torque_nm: float = 30.0) -> StreamSchema:
    lim = (saturation_force_n,) * 3 + (saturation_torque_nm,) * 3
    neg = tuple(-v for v in lim)
    return StreamSchema(
        (
            Field(
                "wrench_raw",
                (6,),
                unit="N, N m",
                frame=WRENCH_ORDER + " FT300 sensor frame, as measured",
                saturation=(neg, lim),
            ),
            Field(
                "wrench", (6,), unit="N, N m", frame=WRENCH_ORDER + " sensor frame, bias and payload gravity removed"
            ),
        ),
        rate_hz,
        description="FT300 raw and compensated wrench (what the robot sensed)",
    )


def hand_cmd(rate_hz: float = 100.0) -> StreamSchema:
    return StreamSchema(
        (Field("angles", (6,), unit="RH56 units", frame=RH56_ORDER + "; ANGLE_SET as commanded"),),
        rate_hz,
        description="RH56 commanded angles (retargeted glove)",
    )


def hand(rate_hz: float = 25.0) -> StreamSchema:
    return StreamSchema(
        (
            Field("angles", (6,), unit="RH56 units", frame=RH56_ORDER + "; ANGLE_ACT, newest read"),
            Field("forces_g", (6,), unit="g", frame="FORCE_ACT per DOF, same order"),
        ),
        rate_hz,
        description="RH56 actual angles and fingertip forces (one sample per force read)",
    )


def forearm_cmd(rate_hz: float = 100.0, min_deg=None, max_deg=None) -> StreamSchema:
    s = StreamSchema(
        (Field("goal_deg", (4,), unit="deg", frame="XL330 goal positions, servos 1-4 (180 = centre)"),),
        rate_hz,
        description="forearm servo commands (the wrench the operator felt)",
    )
    if min_deg is not None and max_deg is not None:
        s = s.with_saturation("goal_deg", min_deg, max_deg)
    return s


def erm_cmd(rate_hz: float = 60.0) -> StreamSchema:
    return StreamSchema(
        (Field("duty", (5,), unit="duty 0..1", frame=ERM_ORDER + "; sent to the glove by the haptics path"),),
        rate_hz,
        description="ERM duty commanded (the finger forces the operator felt)",
    )


def camera(height: int = 480, width: int = 640, fps: float = 30.0) -> StreamSchema:
    return StreamSchema(
        (Field("rgb", (height, width, 3), dtype="uint8", unit="8-bit RGB", frame="row 0 at the top"),),
        fps,
        kind="image",
        description="camera frames",
    )


# name -> schema factory, for the documentation table and the runtime
STANDARD = {
    "glove": glove,
    "tracker": tracker,
    "arm": arm,
    "arm_cmd": arm_cmd,
    "ft": ft,
    "hand_cmd": hand_cmd,
    "hand": hand,
    "forearm_cmd": forearm_cmd,
    "erm_cmd": erm_cmd,
    "camera_0": camera,
}

# The paper's DP-R3M observation and action (12-D each), as concatenations of table fields;
# built only when every part was recorded.
PAPER_ALIASES: dict[str, tuple[str, ...]] = {
    "agent_pose": ("arm.tcp_pose", "hand.angles"),
    "action": ("arm_cmd.tcp_target", "hand_cmd.angles"),
}


def key_table_markdown() -> str:
    """The key table of record/README.md, generated from the standard schemas (a test checks the README)."""
    lines = [
        "| table key `data/<key>` | per step | native `native/episode_N/<stream>/<field>` | per sample | dtype"
        " | unit | frame, order |",
        "|---|---|---|---|---|---|---|",
        "| `t_s` | () | `<stream>/t_s` | () | float64 | s | monotonic clock of this host (time.monotonic) |",
        "| `timestamp` | () | | | float64 | s | Unix time: the episode's wall-clock anchor + (t_s - anchor) |",
    ]
    refs = {}
    for name, factory in STANDARD.items():
        sch = factory()
        for f in sch.fields:
            shape = "(H, W, 3)" if sch.kind == "image" else str(f.shape)
            tkey = f"`{table_key(name, sch, f)}`" if f.table else "(native only)"
            tshape = "(H, W, 3)" if sch.kind == "image" else str(table_shape(f))
            dtype = f.dtype if sch.kind == "image" or not f.table else f"{f.dtype} (table float32)"
            lines.append(
                f"| {tkey} | {tshape if f.table else ''} | `{name}/{f.name}` | {shape} | {dtype} | {f.unit} | {f.frame} |"
            )
            refs[f"{name}.{f.name}"] = f
    for alias, parts in PAPER_ALIASES.items():
        width = sum(refs[p].size for p in parts)
        lines.append(
            f"| `{alias}` | ({width},) | | | float32 | | concatenation of {' + '.join(f'`{p}`' for p in parts)} |"
        )
    return "\n".join(lines) + "\n"
