"""Host codec for the glove protocol: bytes in, values out, no I/O.

Built at import from the generated `spec.py` (itself generated from
protocol/glove_protocol.json), so message layouts are never written by hand.

Values on this layer are raw wire integers (e.g. centidegrees); `physical()`
applies the spec's scales.
"""

from __future__ import annotations

import binascii
import struct
from dataclasses import dataclass
from typing import Any
from collections.abc import Iterator

from cobs import cobs

from glovity.protocol.spec import (
    ERM_NAMES,
    IMU_NAMES,
    PROTO_MAJOR,
    PROTO_MINOR,
    RESULT_TEXT,
    SPEC,
    CalibrateStep,
    Result,
    StateFlag,
    StatusReason,
)

_TYPES = {"u8": ("B", 1), "i8": ("b", 1), "u16": ("H", 2), "i16": ("h", 2), "u32": ("I", 4), "i32": ("i", 4)}
HEADER = struct.Struct("<BBH")
HEADER_LEN = HEADER.size
CRC_LEN = 2
MAX_FRAME = SPEC["framing"]["max_frame_bytes"]
ESC = SPEC["framing"]["escape"]["byte"]
ESC_XOR = SPEC["framing"]["escape"]["xor"]
_CRC_INIT = SPEC["integrity"]["init"]
CONSTANTS = dict(SPEC.get("constants", {}))
WRAP_US = SPEC["time"]["wrap_period"]
# Host frames start with a delimiter too since protocol 1.1: it ends any line noise
# the glove received since the last 0x00, so noise never costs the next command.
_H2D_LEAD = b"\x00" if SPEC["framing"]["leading_delimiter"]["host_to_device"] else b""


class FrameError(ValueError):
    """A frame was rejected; `kind` is one of: cobs, short, crc, version, type, length."""

    def __init__(self, kind: str, detail: str = ""):
        super().__init__(f"{kind}: {detail}" if detail else kind)
        self.kind = kind


@dataclass(frozen=True)
class Field:
    name: str
    type: str
    unit: str
    scale: float
    min: int
    max: int
    max_len: int = 0


@dataclass(frozen=True)
class Message:
    name: str
    id: int
    dir: str
    fields: tuple[Field, ...]
    struct: struct.Struct  # header + fixed fields
    text: Field | None

    @property
    def fixed_len(self) -> int:
        return self.struct.size

    @property
    def field_names(self) -> tuple[str, ...]:
        return tuple(f.name for f in self.fields)


def _build() -> tuple[dict[str, Message], dict[int, Message]]:
    by_name: dict[str, Message] = {}
    for m in SPEC["messages"]:
        fixed, text = [], None
        for f in m["fields"]:
            if f["type"] == "text":
                text = Field(f["name"], "text", "utf-8", 1, 0, 0, f["max_len"])
            else:
                fixed.append(Field(f["name"], f["type"], f["unit"], f["scale"], f["min"], f["max"]))
        fmt = "<BBH" + "".join(_TYPES[f.type][0] for f in fixed)
        by_name[m["name"]] = Message(m["name"], m["id"], m["dir"], tuple(fixed), struct.Struct(fmt), text)
    return by_name, {m.id: m for m in by_name.values()}


MESSAGES, BY_ID = _build()


@dataclass(frozen=True)
class Decoded:
    msg: Message
    seq: int
    values: tuple  # raw fixed-field values in spec order
    text: str | None = None

    @property
    def name(self) -> str:
        return self.msg.name

    def as_dict(self) -> dict[str, Any]:
        d = dict(zip(self.msg.field_names, self.values))
        if self.msg.text is not None:
            d[self.msg.text.name] = self.text
        return d


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF), as the firmware computes it."""
    return binascii.crc_hqx(data, _CRC_INIT)


def clamp_values(msg: Message, values: dict[str, int]) -> list[int]:
    out = []
    for f in msg.fields:
        v = int(values.get(f.name, 0))
        out.append(f.min if v < f.min else f.max if v > f.max else v)
    return out


def pack(name: str, seq: int, values: dict[str, Any] | None = None, text: str | bytes = "") -> bytes:
    """Build one frame (header, fields, text, CRC) from raw values, clamped to the spec ranges."""
    msg = MESSAGES[name]
    values = values or {}
    body = msg.struct.pack(PROTO_MAJOR, msg.id, seq & 0xFFFF, *clamp_values(msg, values))
    if msg.text is not None:
        t = values.get(msg.text.name, text)
        tb = t.encode() if isinstance(t, str) else bytes(t)
        body += tb[: msg.text.max_len]
    return body + crc16(body).to_bytes(2, "little")


def unpack(frame: bytes) -> Decoded:
    """Validate and decode one frame (COBS already removed). Raises FrameError."""
    n = len(frame)
    if n < HEADER_LEN + CRC_LEN:
        raise FrameError("short", f"{n} bytes")
    if crc16(frame[:-2]) != int.from_bytes(frame[-2:], "little"):
        raise FrameError("crc")
    major, mtype, seq = HEADER.unpack_from(frame)
    if major != PROTO_MAJOR:
        raise FrameError("version", f"frame has protocol major {major}, host speaks {PROTO_MAJOR}")
    msg = BY_ID.get(mtype)
    if msg is None:
        raise FrameError("type", f"unknown message type {mtype}")
    fixed = msg.struct.size
    if msg.text is None:
        if n != fixed + CRC_LEN:
            raise FrameError("length", f"{msg.name} must be {fixed + CRC_LEN} bytes, got {n}")
        return Decoded(msg, seq, msg.struct.unpack_from(frame)[3:])
    if not fixed + CRC_LEN <= n <= fixed + CRC_LEN + msg.text.max_len:
        raise FrameError("length", f"{msg.name} length {n} out of range")
    text = frame[fixed:-2].decode("utf-8", errors="replace")
    return Decoded(msg, seq, msg.struct.unpack_from(frame)[3:], text)


def physical(d: Decoded) -> dict[str, Any]:
    """Field values in their units (raw / scale)."""
    out: dict[str, Any] = {}
    for f, v in zip(d.msg.fields, d.values):
        out[f.name] = v / f.scale if f.scale != 1 else v
    if d.msg.text is not None:
        out[d.msg.text.name] = d.text
    return out


# -- framing --------------------------------------------------------------


def frame_device(frame: bytes) -> bytes:
    """Device -> host wire bytes: 0x00 + COBS + 0x00."""
    return b"\x00" + cobs.encode(frame) + b"\x00"


def escape(data: bytes) -> bytes:
    out = bytearray()
    for b in data:
        if b == 0x03 or b == ESC:
            out.append(ESC)
            out.append(b ^ ESC_XOR)
        else:
            out.append(b)
    return bytes(out)


def unescape(data: bytes) -> bytes:
    out = bytearray()
    esc = False
    for b in data:
        if esc:
            out.append(b ^ ESC_XOR)
            esc = False
        elif b == ESC:
            esc = True
        else:
            out.append(b)
    return bytes(out)


def frame_host(frame: bytes) -> bytes:
    """Host -> device wire bytes: 0x00 + escape(COBS(frame)) + 0x00; never contains 0x03."""
    return _H2D_LEAD + escape(cobs.encode(frame)) + b"\x00"


def unframe_host(wire: bytes) -> bytes:
    """The frame inside host -> device wire bytes (the inverse of frame_host; raises on bad COBS)."""
    return cobs.decode(unescape(wire.strip(b"\x00")))


def encode_command(name: str, seq: int, values: dict[str, Any] | None = None, text: str | bytes = "") -> bytes:
    msg = MESSAGES[name]
    if msg.dir != "host_to_device":
        raise ValueError(f"{name} is not a host->device message")
    return frame_host(pack(name, seq, values, text))


class StreamDecoder:
    """Splits a device->host byte stream into frames; survives any garbage.

    Bytes between delimiters that do not form a valid frame (REPL text,
    truncated or corrupted frames) are dropped and counted by kind; nothing
    invalid is ever returned.
    """

    def __init__(self, max_frame: int = MAX_FRAME + 8) -> None:
        self._buf = bytearray()
        self._max_encoded = max_frame + max_frame // 254 + 2
        self.frames = 0
        self.errors = {"cobs": 0, "short": 0, "crc": 0, "version": 0, "type": 0, "length": 0, "overflow": 0}
        self.skipped_bytes = 0
        self.last_version_error: str | None = None

    @property
    def dropped(self) -> int:
        return sum(self.errors.values())

    def feed(self, data: bytes) -> list[Decoded]:
        out: list[Decoded] = []
        self.feed_into(data, out)
        return out

    def feed_into(self, data: bytes, out: list) -> None:
        if not data:
            return
        buf = self._buf
        buf += data
        if 0 not in data:
            if len(buf) > self._max_encoded:
                # Runaway text without a delimiter: keep memory bounded.
                self.skipped_bytes += len(buf)
                self.errors["overflow"] += 1
                buf.clear()
            return
        parts = bytes(buf).split(b"\x00")
        buf.clear()
        buf += parts[-1]
        for chunk in parts[:-1]:
            if not chunk:
                continue
            if len(chunk) > self._max_encoded:
                self.errors["overflow"] += 1
                self.skipped_bytes += len(chunk)
                continue
            try:
                frame = cobs.decode(chunk)
            except cobs.DecodeError:
                self.errors["cobs"] += 1
                self.skipped_bytes += len(chunk)
                continue
            try:
                d = unpack(frame)
            except FrameError as exc:
                self.errors[exc.kind] += 1
                self.skipped_bytes += len(chunk)
                if exc.kind == "version":
                    self.last_version_error = str(exc)
                continue
            self.frames += 1
            out.append(d)


def iter_frames(data: bytes) -> Iterator[Decoded]:
    dec = StreamDecoder()
    yield from dec.feed(data)


def unwrap_ticks(prev_unwrapped: int | None, raw: int, period: int = WRAP_US) -> int:
    """Unwrap a modular device counter (ticks_us wraps at 2**30) against the last unwrapped value.

    Correct while consecutive samples are less than half a period apart, as
    time.ticks_diff on the device.
    """
    if prev_unwrapped is None:
        return raw
    delta = (raw - prev_unwrapped) % period
    if delta >= period // 2:
        delta -= period
    return prev_unwrapped + delta


__all__ = [
    "PROTO_MAJOR",
    "PROTO_MINOR",
    "MESSAGES",
    "BY_ID",
    "Decoded",
    "FrameError",
    "StreamDecoder",
    "pack",
    "unpack",
    "physical",
    "crc16",
    "frame_device",
    "frame_host",
    "encode_command",
    "escape",
    "unescape",
    "unwrap_ticks",
    "CONSTANTS",
    "Result",
    "RESULT_TEXT",
    "StateFlag",
    "StatusReason",
    "CalibrateStep",
    "IMU_NAMES",
    "ERM_NAMES",
    "unframe_host",
]
