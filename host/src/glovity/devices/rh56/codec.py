"""Inspire RH56 RS-485 "custom protocol" codec: bytes in, values out, no I/O, no clocks.

Frame (devices.md section 6.2, RH56DFX serial protocol, 115 200 8N1)::

    request  EB 90 | id | len | cmd | addrL addrH | payload... | cs
    reply    90 EB | id | len | cmd | addrL addrH | payload... | cs

``len`` counts the bytes after it excluding the checksum (payload + 3); ``cs``
is the low byte of the sum of every byte from ``id`` through the last payload
byte. ``cmd`` is 0x11 (read; payload = number of bytes to read) or 0x12
(write; payload = data, int16 values little-endian). Register addresses are
byte addresses, little-endian on the wire.

The write acknowledge is UNCONFIRMED (devices.md 6.2: the ROS node only checks
byte 7 == 0x01; the assumed frame is ``90 EB id 04 12 addrL addrH 01 cs``).
`FrameParser` therefore trusts each frame's own length byte, or a fixed total
length per command when configured (``fixed_len``), and `ack_ok` checks the
success byte only when one is configured.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from collections.abc import Iterable, Sequence

REQUEST_HEADER = b"\xeb\x90"
REPLY_HEADER = b"\x90\xeb"
CMD_READ = 0x11
CMD_WRITE = 0x12

N_DOF = 6
# Index order of every per-DOF register group (devices.md 6.1).
DOF_NAMES = ("little", "ring", "middle", "index", "thumb_bend", "thumb_rotation")
ANGLE_OPEN = 1000
ANGLE_CLOSED = 0
ANGLE_KEEP = -1  # "leave this DOF unchanged" in a *_SET register

# Frame overhead: 2 header + id + len + cmd + 2 addr + cs.
FRAME_OVERHEAD = 8
MIN_LEN_BYTE = 3  # cmd + addr, no payload
MAX_READ_BYTES = 0xFF - 3


@dataclass(frozen=True)
class Register:
    """One register group: `count` values of `width` bytes starting at byte address `addr`."""

    name: str
    addr: int
    count: int
    width: int  # 1 or 2 bytes per value
    signed: bool = False
    writable: bool = False
    lo: int = 0  # valid value range for writes
    hi: int = 1000
    # Values a read reply may plausibly carry; a reply outside is dropped as corrupt
    # (None: any value of the type). Wider than the manual's ranges on purpose: this only
    # has to tell line noise that passed the 8-bit checksum from a hand's real readings.
    plausible: tuple[int, int] | None = None

    @property
    def nbytes(self) -> int:
        return self.count * self.width


# devices.md 6.3 register map (serial protocol byte addresses).
HAND_ID = Register("HAND_ID", 1000, 1, 1, writable=True, lo=1, hi=254)
CLEAR_ERROR = Register("CLEAR_ERROR", 1004, 1, 1, writable=True, lo=0, hi=1)
SAVE = Register("SAVE", 1005, 1, 1, writable=True, lo=0, hi=1)
RESET_PARA = Register("RESET_PARA", 1006, 1, 1, writable=True, lo=0, hi=1)
GESTURE_FORCE_CLB = Register("GESTURE_FORCE_CLB", 1009, 1, 1, writable=True, lo=0, hi=1)
CURRENT_LIMIT = Register("CURRENT_LIMIT", 1020, N_DOF, 2, writable=True, lo=0, hi=1500)
DEFAULT_SPEED_SET = Register("DEFAULT_SPEED_SET", 1032, N_DOF, 2, writable=True)
DEFAULT_FORCE_SET = Register("DEFAULT_FORCE_SET", 1044, N_DOF, 2, writable=True, hi=1500)
VOLTAGE = Register("VOLTAGE", 1472, 1, 2)
POS_SET = Register("POS_SET", 1474, N_DOF, 2, signed=True, writable=True, lo=-1, hi=2000)
ANGLE_SET = Register("ANGLE_SET", 1486, N_DOF, 2, signed=True, writable=True, lo=-1, hi=1000, plausible=(-1, 1000))
FORCE_SET = Register("FORCE_SET", 1498, N_DOF, 2, signed=True, writable=True, lo=-1, hi=1000, plausible=(-1, 1500))
SPEED_SET = Register("SPEED_SET", 1522, N_DOF, 2, signed=True, writable=True, lo=-1, hi=1000, plausible=(-1, 1000))
POS_ACT = Register("POS_ACT", 1534, N_DOF, 2, signed=True, plausible=(-100, 2100))
ANGLE_ACT = Register("ANGLE_ACT", 1546, N_DOF, 2, signed=True, plausible=(-50, 1050))
# Signed (the ROS node casts to int16); 0..1000 g (thumb 1500) in the manual, negative with a sensor offset.
FORCE_ACT = Register("FORCE_ACT", 1582, N_DOF, 2, signed=True, plausible=(-1500, 3000))
CURRENT = Register("CURRENT", 1594, N_DOF, 2, signed=True, plausible=(-500, 2000))
ERROR = Register("ERROR", 1606, N_DOF, 1)  # unknown bits are reported, not dropped
STATUS = Register("STATUS", 1612, N_DOF, 1, plausible=(0, 7))
TEMP = Register("TEMP", 1618, N_DOF, 1, plausible=(0, 150))

REGISTERS: dict[str, Register] = {
    r.name: r
    for r in (
        HAND_ID,
        CLEAR_ERROR,
        SAVE,
        RESET_PARA,
        GESTURE_FORCE_CLB,
        CURRENT_LIMIT,
        DEFAULT_SPEED_SET,
        DEFAULT_FORCE_SET,
        VOLTAGE,
        POS_SET,
        ANGLE_SET,
        FORCE_SET,
        SPEED_SET,
        POS_ACT,
        ANGLE_ACT,
        FORCE_ACT,
        CURRENT,
        ERROR,
        STATUS,
        TEMP,
    )
}


def baud_register(addr: int) -> Register:
    """The RS-485 baud code register. Its address is UNCONFIRMED (1002 in the manual, 1001 in
    Inspire's Python demo), so callers pass the address from config."""
    return Register("BAUD", addr, 1, 1, writable=True, lo=0, hi=2)


BAUD_CODES = {0: 115200, 1: 57600, 2: 19200}

# ERROR register bits (devices.md 6.3).
ERR_STALL = 0x01
ERR_OVER_TEMP = 0x02
ERR_OVER_CURRENT = 0x04
ERR_MOTOR = 0x08
ERR_COMM = 0x10
ERROR_BITS = {
    ERR_STALL: "stall",
    ERR_OVER_TEMP: "over-temperature",
    ERR_OVER_CURRENT: "over-current",
    ERR_MOTOR: "motor abnormal",
    ERR_COMM: "communication fault",
}

# STATUS register codes (devices.md 6.3).
STATUS_NAMES = {
    0: "releasing",
    1: "grasping",
    2: "position reached",
    3: "force reached",
    5: "current protection stop",
    6: "stall stop",
    7: "actuator fault stop",
}


def describe_error(bits: int) -> str:
    """'stall, over-current' for bits 0x05; 'none' for 0."""
    names = [name for bit, name in ERROR_BITS.items() if bits & bit]
    unknown = bits & ~sum(ERROR_BITS)
    if unknown:
        names.append(f"unknown bits 0x{unknown:02x}")
    return ", ".join(names) or "none"


def describe_status(code: int) -> str:
    return STATUS_NAMES.get(code, f"unknown status {code}")


def checksum(body: bytes | bytearray | memoryview) -> int:
    """Low byte of the sum of `body` (the bytes from the id through the last payload byte)."""
    return sum(body) & 0xFF


def _frame(header: bytes, hand_id: int, cmd: int, addr: int, payload: bytes) -> bytes:
    if not 0 <= hand_id <= 0xFF:
        raise ValueError(f"hand id {hand_id} out of 0..255")
    if not 0 <= addr <= 0xFFFF:
        raise ValueError(f"register address {addr} out of 0..65535")
    length = len(payload) + 3
    if length > 0xFF:
        raise ValueError(f"payload of {len(payload)} bytes does not fit one frame")
    body = bytes((hand_id, length, cmd, addr & 0xFF, addr >> 8)) + bytes(payload)
    return header + body + bytes((checksum(body),))


def build_read(hand_id: int, addr: int, nbytes: int) -> bytes:
    """Request to read `nbytes` bytes from byte address `addr`."""
    if not 1 <= nbytes <= MAX_READ_BYTES:
        raise ValueError(f"read length {nbytes} out of 1..{MAX_READ_BYTES}")
    return _frame(REQUEST_HEADER, hand_id, CMD_READ, addr, bytes((nbytes,)))


def build_write(hand_id: int, addr: int, data: bytes) -> bytes:
    """Request to write raw `data` bytes at byte address `addr`."""
    if not data:
        raise ValueError("a write needs at least one data byte")
    return _frame(REQUEST_HEADER, hand_id, CMD_WRITE, addr, data)


def build_reply(hand_id: int, cmd: int, addr: int, payload: bytes) -> bytes:
    """Reply frame (what the hand sends); used by the twin and by tests."""
    return _frame(REPLY_HEADER, hand_id, cmd, addr, payload)


def encode_values(reg: Register, values: Sequence[int]) -> bytes:
    """Pack `values` for `reg` (little-endian), checking count and range.

    Writable registers are checked against their documented range, read-only
    ones (packed by the twin) against their type's range.
    """
    if len(values) != reg.count:
        raise ValueError(f"{reg.name} takes {reg.count} values, got {len(values)}")
    if reg.writable:
        lo, hi = reg.lo, reg.hi
    elif reg.width == 1:
        lo, hi = 0, 0xFF
    else:
        lo, hi = (-0x8000, 0x7FFF) if reg.signed else (0, 0xFFFF)
    out = bytearray()
    for i, v in enumerate(values):
        v = int(v)
        if not lo <= v <= hi:
            raise ValueError(f"{reg.name}[{i}] = {v} out of {lo}..{hi}")
        if reg.width == 1:
            out.append(v & 0xFF)
        else:
            out += struct.pack("<h" if reg.signed else "<H", v)
    return bytes(out)


def decode_values(reg: Register, data: bytes | bytearray | memoryview) -> tuple[int, ...]:
    """Unpack the data bytes of a read reply of `reg`."""
    if len(data) != reg.nbytes:
        raise ValueError(f"{reg.name} needs {reg.nbytes} data bytes, got {len(data)}")
    if reg.width == 1:
        return tuple(data)
    fmt = "<" + ("h" if reg.signed else "H") * reg.count
    return struct.unpack(fmt, bytes(data))


def build_read_register(hand_id: int, reg: Register) -> bytes:
    return build_read(hand_id, reg.addr, reg.nbytes)


def build_write_register(hand_id: int, reg: Register, values: Sequence[int]) -> bytes:
    if not reg.writable:
        raise ValueError(f"{reg.name} is read-only")
    return build_write(hand_id, reg.addr, encode_values(reg, values))


def reply_len_for_read(nbytes: int) -> int:
    return FRAME_OVERHEAD + nbytes


@dataclass(frozen=True)
class Frame:
    hand_id: int
    cmd: int
    addr: int
    payload: bytes

    @property
    def is_read(self) -> bool:
        return self.cmd == CMD_READ

    @property
    def is_write(self) -> bool:
        return self.cmd == CMD_WRITE


def ack_ok(frame: Frame, success_byte: int | None = 0x01) -> bool:
    """Whether a write acknowledge reports success.

    The ack layout is UNCONFIRMED: with `success_byte` set, the first payload
    byte (frame byte 7, as the ROS node checks) must equal it; an ack with no
    payload is accepted. With `success_byte=None` any well-formed ack counts.
    """
    if frame.cmd != CMD_WRITE:
        return False
    if success_byte is None or not frame.payload:
        return True
    return frame.payload[0] == success_byte


class FrameParser:
    """Stream parser for one direction: feed bytes, get whole frames with valid checksums.

    Garbage before a header and frames with a bad checksum are dropped and
    counted (`dropped_bytes`, `bad_checksums`); they are never returned.
    `fixed_len` optionally forces the total frame length for a command (for
    the UNCONFIRMED write ack), otherwise the frame's length byte is used.
    """

    def __init__(self, header: bytes = REPLY_HEADER, fixed_len: dict[int, int] | None = None, max_len_byte: int = 0xFF):
        self.header = header
        self.fixed_len = dict(fixed_len or {})
        self.max_len_byte = max_len_byte
        self._buf = bytearray()
        self.frames = 0
        self.bad_checksums = 0
        self.dropped_bytes = 0

    def reset(self) -> None:
        self.dropped_bytes += len(self._buf)
        self._buf.clear()

    @property
    def pending(self) -> int:
        return len(self._buf)

    def feed(self, data: bytes | bytearray | memoryview) -> list[Frame]:
        self._buf += data
        out: list[Frame] = []
        buf = self._buf
        while True:
            start = buf.find(self.header)
            if start < 0:
                # Keep a possible first header byte at the end.
                keep = 1 if buf[-1:] == self.header[:1] else 0
                self.dropped_bytes += len(buf) - keep
                del buf[: len(buf) - keep]
                break
            if start:
                self.dropped_bytes += start
                del buf[:start]
            if len(buf) < 5:
                break
            length = buf[3]
            total = length + 5  # header 2 + id + len byte + (len) + cs
            if buf[4] in self.fixed_len:
                total = max(FRAME_OVERHEAD, self.fixed_len[buf[4]])
            elif length < MIN_LEN_BYTE or length > self.max_len_byte:
                self.dropped_bytes += 1
                del buf[:1]
                continue
            if len(buf) < total:
                break
            body = bytes(buf[2 : total - 1])
            if checksum(body) != buf[total - 1]:
                self.bad_checksums += 1
                # Resync one byte further: the real frame may start inside.
                self.dropped_bytes += 1
                del buf[:1]
                continue
            out.append(Frame(body[0], body[2], body[3] | (body[4] << 8), bytes(body[5:])))
            self.frames += 1
            del buf[:total]
        return out


@dataclass(frozen=True)
class Expect:
    """What the reply to the outstanding request must look like: the hand id, the command and
    the register address of the request, a payload length in ``payload_len`` (inclusive), and
    for reads of a known register, values within its plausible range."""

    hand_id: int
    cmd: int
    addr: int
    payload_len: tuple[int, int]
    reg: Register | None = None
    what: str = ""

    @staticmethod
    def read(hand_id: int, reg: Register) -> Expect:
        return Expect(hand_id, CMD_READ, reg.addr, (reg.nbytes, reg.nbytes), reg, f"read {reg.name}")

    @staticmethod
    def ack(hand_id: int, addr: int, nbytes_written: int, ack_len: int | None = None, what: str = "") -> Expect:
        """The write acknowledge. Its layout is UNCONFIRMED: with ``ack_len`` (total frame bytes)
        its payload has exactly ``ack_len - 8`` bytes, otherwise 0 up to the bytes written (an echo)."""
        if ack_len is not None:
            n = max(0, ack_len - FRAME_OVERHEAD)
            return Expect(hand_id, CMD_WRITE, addr, (n, n), None, what)
        return Expect(hand_id, CMD_WRITE, addr, (0, max(1, nbytes_written)), None, what)

    def mismatch(self, frame: Frame) -> str | None:
        """Why `frame` does not answer this request ("id", "cmd", "addr", "length", "values"), or None."""
        if frame.hand_id != self.hand_id:
            return "id"
        if frame.cmd != self.cmd:
            return "cmd"
        if frame.addr != self.addr:
            return "addr"
        lo, hi = self.payload_len
        if not lo <= len(frame.payload) <= hi:
            return "length"
        reg = self.reg
        if reg is not None and reg.plausible is not None:
            vlo, vhi = reg.plausible
            if any(not vlo <= v <= vhi for v in decode_values(reg, frame.payload)):
                return "values"
        return None


class ReplyMatcher:
    """The reply path of one transaction: parse the reply stream and return only the frame that
    answers the outstanding request (`Expect`). Frames with a good checksum that answer something
    else (another id, command, register or length, or impossible values: an 8-bit checksum passes
    1 in 256 corrupt frames) are dropped and counted in `mismatched` by reason. Pure: no I/O, no clock.
    """

    def __init__(self, fixed_len: dict[int, int] | None = None):
        self.parser = FrameParser(REPLY_HEADER, fixed_len=fixed_len)
        self.expect: Expect | None = None
        self.mismatched: dict[str, int] = {"id": 0, "cmd": 0, "addr": 0, "length": 0, "values": 0}
        self.accepted = 0

    def start(self, expect: Expect) -> None:
        """A new request went out: forget the bytes of the previous one."""
        self.parser.reset()
        self.expect = expect

    def feed(self, data: bytes | bytearray | memoryview) -> Frame | None:
        """The reply, once it is complete; None until then (and after it, until the next start())."""
        if self.expect is None:
            return None
        for frame in self.parser.feed(data):
            reason = self.expect.mismatch(frame)
            if reason is None:
                self.expect = None
                self.accepted += 1
                return frame
            self.mismatched[reason] += 1
        return None

    @property
    def dropped(self) -> int:
        """Frames with a good checksum that did not answer the request."""
        return sum(self.mismatched.values())


def parse_frame(data: bytes, header: bytes = REPLY_HEADER) -> Frame:
    """Parse exactly one whole frame; ValueError saying why if `data` is not one."""
    if data[:2] != header:
        raise ValueError(f"frame does not start with {header.hex(' ')}: {data[:2].hex(' ')}")
    if len(data) < FRAME_OVERHEAD:
        raise ValueError(f"frame of {len(data)} bytes is shorter than {FRAME_OVERHEAD}")
    if data[3] + 5 != len(data):
        raise ValueError(f"length byte {data[3]} does not match a {len(data)}-byte frame")
    if checksum(data[2:-1]) != data[-1]:
        raise ValueError(f"bad checksum {data[-1]:02x}, expected {checksum(data[2:-1]):02x}")
    return Frame(data[2], data[4], data[5] | (data[6] << 8), bytes(data[7:-1]))


def wire_time_s(nbytes: int, baud: int) -> float:
    """Seconds `nbytes` take on an 8N1 line (10 bits per byte)."""
    return nbytes * 10.0 / baud


def iter_registers() -> Iterable[Register]:
    return REGISTERS.values()
