"""Robotiq FT300 wire codec: Modbus RTU (FC03/FC16) and the 16-byte data stream.

Pure: bytes in, values out; no I/O and no clocks. Facts used (device facts
sheet, FT300 section):

* Modbus RTU, slave 9; register numbers go on the wire as the address
  (register 180 -> ``00 B4``); CRC-16/MODBUS (reflected poly 0xA001, init
  0xFFFF) appended low byte first.
* Stream frame, 100 Hz: ``20 4E`` + six int16 little-endian
  (Fx*100, Fy*100, Fz*100 in N; Mx*1000, My*1000, Mz*1000 in N*m) + CRC-16
  over the first 14 bytes, low byte first.
* Stream start: FC16 one register 410 = 0x0200; stop: a burst of ``FF`` bytes.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from collections.abc import Iterable, Sequence

SLAVE_ID = 9
FC_READ_HOLDING = 0x03
FC_WRITE_MULTIPLE = 0x10

REG_FORCE_X = 180  # 180..182 Fx, Fy, Fz (N * 100); 183..185 Mx, My, Mz (N*m * 1000)
REG_ACCEL_X = 190  # 190..192 acceleration (g * 1000)
REG_STREAM_SELECT = 410
STREAM_START_VALUE = 0x0200
REG_FIRMWARE = 500  # 500..502
REG_SERIAL = 510  # 510..513
REG_PRODUCTION_YEAR = 514

STREAM_HEADER = b"\x20\x4e"
FRAME_LEN = 16
FORCE_SCALE = 100.0  # counts per N
TORQUE_SCALE = 1000.0  # counts per N*m
JAM_BYTE = 0xFF
JAM_LEN = 50  # what the ROS driver sends in one burst

INT16_MIN, INT16_MAX = -32768, 32767


class CodecError(ValueError):
    """A Modbus reply or stream frame is malformed (length, CRC, exception code)."""


def _crc_table() -> list[int]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = (crc >> 1) ^ 0xA001 if crc & 1 else crc >> 1
        table.append(crc)
    return table


_CRC_TABLE = _crc_table()


def crc16(data: bytes | bytearray | memoryview) -> int:
    """CRC-16/MODBUS of `data` (init 0xFFFF, reflected polynomial 0xA001)."""
    crc = 0xFFFF
    for b in data:
        crc = (crc >> 8) ^ _CRC_TABLE[(crc ^ b) & 0xFF]
    return crc


def with_crc(body: bytes) -> bytes:
    """`body` followed by its CRC-16, low byte first."""
    crc = crc16(body)
    return bytes(body) + bytes((crc & 0xFF, crc >> 8))


def crc_ok(frame: bytes | bytearray | memoryview) -> bool:
    """True when the last two bytes are the CRC-16 (low byte first) of the rest."""
    if len(frame) < 3:
        return False
    crc = crc16(frame[:-2])
    return frame[-2] == (crc & 0xFF) and frame[-1] == (crc >> 8)


# -- Modbus requests ---------------------------------------------------------


def read_holding_request(address: int, count: int, slave_id: int = SLAVE_ID) -> bytes:
    """FC03 request: read `count` holding registers from `address`."""
    if not 0 <= address <= 0xFFFF or not 1 <= count <= 125:
        raise ValueError(f"FC03: address {address} / count {count} out of range")
    return with_crc(struct.pack(">BBHH", slave_id, FC_READ_HOLDING, address, count))


def write_multiple_request(address: int, values: Sequence[int], slave_id: int = SLAVE_ID) -> bytes:
    """FC16 request: write `values` (uint16 each) to consecutive registers from `address`."""
    if not 1 <= len(values) <= 123:
        raise ValueError(f"FC16: {len(values)} registers is out of range 1..123")
    for v in values:
        if not 0 <= v <= 0xFFFF:
            raise ValueError(f"FC16: register value {v} is not a uint16")
    body = struct.pack(">BBHHB", slave_id, FC_WRITE_MULTIPLE, address, len(values), 2 * len(values))
    body += b"".join(struct.pack(">H", v) for v in values)
    return with_crc(body)


def start_stream_request(slave_id: int = SLAVE_ID) -> bytes:
    """FC16 write 0x0200 to register 410 (``09 10 01 9A 00 01 02 02 00 CD CA``)."""
    return write_multiple_request(REG_STREAM_SELECT, [STREAM_START_VALUE], slave_id)


def jam_signal(length: int = JAM_LEN) -> bytes:
    """The stream-stop burst of 0xFF bytes."""
    return bytes([JAM_BYTE]) * length


# -- Modbus replies ----------------------------------------------------------


def read_reply_len(count: int) -> int:
    """Length of a normal FC03 reply carrying `count` registers."""
    return 5 + 2 * count


WRITE_REPLY_LEN = 8
EXCEPTION_REPLY_LEN = 5


def _check_reply_head(data: bytes, slave_id: int, fc: int) -> None:
    if len(data) >= EXCEPTION_REPLY_LEN and data[0] == slave_id and data[1] == (fc | 0x80):
        if crc_ok(data[:EXCEPTION_REPLY_LEN]):
            raise CodecError(f"Modbus exception code {data[2]} for function {fc}")
    if len(data) < 2:
        raise CodecError(f"reply too short ({len(data)} bytes)")
    if data[0] != slave_id:
        raise CodecError(f"reply from slave {data[0]}, expected {slave_id}")
    if data[1] != fc:
        raise CodecError(f"reply function {data[1]:#04x}, expected {fc:#04x}")


def parse_read_reply(data: bytes, count: int, slave_id: int = SLAVE_ID) -> list[int]:
    """Register values (uint16) from an FC03 reply; CodecError when anything is off."""
    data = bytes(data)
    _check_reply_head(data, slave_id, FC_READ_HOLDING)
    n = read_reply_len(count)
    if len(data) != n:
        raise CodecError(f"FC03 reply is {len(data)} bytes, expected {n}")
    if data[2] != 2 * count:
        raise CodecError(f"FC03 reply byte count {data[2]}, expected {2 * count}")
    if not crc_ok(data):
        raise CodecError("FC03 reply CRC mismatch")
    return list(struct.unpack(f">{count}H", data[3 : 3 + 2 * count]))


def parse_write_reply(data: bytes, address: int, count: int, slave_id: int = SLAVE_ID) -> None:
    """Check an FC16 echo reply (8 bytes: slave, 0x10, address, count, CRC)."""
    data = bytes(data)
    _check_reply_head(data, slave_id, FC_WRITE_MULTIPLE)
    if len(data) != WRITE_REPLY_LEN:
        raise CodecError(f"FC16 reply is {len(data)} bytes, expected {WRITE_REPLY_LEN}")
    if not crc_ok(data):
        raise CodecError("FC16 reply CRC mismatch")
    addr, cnt = struct.unpack(">HH", data[2:6])
    if (addr, cnt) != (address, count):
        raise CodecError(f"FC16 echo for register {addr} x{cnt}, expected {address} x{count}")


def read_reply(slave_id: int, values: Sequence[int]) -> bytes:
    """Build a normal FC03 reply (used by the twin)."""
    body = struct.pack(">BBB", slave_id, FC_READ_HOLDING, 2 * len(values))
    body += b"".join(struct.pack(">H", v & 0xFFFF) for v in values)
    return with_crc(body)


def write_reply(slave_id: int, address: int, count: int) -> bytes:
    """Build the 8-byte FC16 echo reply (used by the twin)."""
    return with_crc(struct.pack(">BBHH", slave_id, FC_WRITE_MULTIPLE, address, count))


def exception_reply(slave_id: int, fc: int, code: int) -> bytes:
    """Build a Modbus exception reply (function | 0x80, code)."""
    return with_crc(bytes((slave_id, fc | 0x80, code)))


# -- identity registers ------------------------------------------------------


def decode_firmware(regs: Sequence[int]) -> str:
    """Regs 500..502 as ``<c><c><c>-<u8>.<u8>.<u8>`` (the ROS driver's format)."""
    r0, r1, r2 = regs[:3]
    return f"{chr(r0 >> 8)}{chr(r0 & 0xFF)}{chr(r1 >> 8)}-{r1 & 0xFF}.{r2 >> 8}.{r2 & 0xFF}"


def encode_firmware(text: str) -> list[int]:
    """Inverse of decode_firmware, e.g. 'FTS-3.0.1' -> three registers."""
    prefix, _, version = text.partition("-")
    nums = [int(x) for x in version.split(".")]
    if len(prefix) != 3 or len(nums) != 3 or not all(0 <= n <= 255 for n in nums):
        raise ValueError(f"firmware {text!r} must look like 'FTS-3.0.1'")
    c = prefix.encode("ascii")
    return [(c[0] << 8) | c[1], (c[2] << 8) | nums[0], (nums[1] << 8) | nums[2]]


def decode_serial(regs: Sequence[int]) -> str:
    """Regs 510..513: three chars (r510 hi, r510 lo, r511 hi), number = r513 << 16 | r512."""
    r0, r1, r2, r3 = regs[:4]
    number = (r3 << 16) | r2
    if number == 0:
        return "UNKNOWN"
    return f"{chr(r0 >> 8)}{chr(r0 & 0xFF)}{chr(r1 >> 8)}-{number:04d}"


def encode_serial(text: str) -> list[int]:
    """Inverse of decode_serial, e.g. 'TWN-0001' -> four registers."""
    prefix, _, num = text.partition("-")
    if len(prefix) != 3 or not num.isdigit() or not 0 < int(num) < 2**32:
        raise ValueError(f"serial {text!r} must look like 'ABC-1234'")
    c = prefix.encode("ascii")
    n = int(num)
    return [(c[0] << 8) | c[1], c[2] << 8, n & 0xFFFF, n >> 16]


# -- stream frames -----------------------------------------------------------


def wrench_to_counts(wrench: Iterable[float]) -> list[int]:
    """Wrench [N, N, N, N*m, N*m, N*m] -> int16 counts, clipped to the int16 range."""
    w = list(wrench)
    if len(w) != 6:
        raise ValueError(f"a wrench has 6 components, got {len(w)}")
    out = []
    for i, v in enumerate(w):
        scale = FORCE_SCALE if i < 3 else TORQUE_SCALE
        out.append(max(INT16_MIN, min(INT16_MAX, int(round(float(v) * scale)))))
    return out


def counts_to_wrench(counts: Sequence[int]) -> tuple[float, ...]:
    return tuple(c / (FORCE_SCALE if i < 3 else TORQUE_SCALE) for i, c in enumerate(counts))


def encode_stream_frame(wrench: Iterable[float]) -> bytes:
    """One 16-byte stream frame for `wrench` (used by the twin and the tests)."""
    return with_crc(STREAM_HEADER + struct.pack("<6h", *wrench_to_counts(wrench)))


def decode_stream_frame(frame: bytes | bytearray | memoryview) -> tuple[float, ...]:
    """Wrench (N, N*m) from one 16-byte frame; CodecError on bad length, header or CRC."""
    if len(frame) != FRAME_LEN:
        raise CodecError(f"stream frame is {len(frame)} bytes, expected {FRAME_LEN}")
    if bytes(frame[:2]) != STREAM_HEADER:
        raise CodecError("stream frame does not start with 20 4E")
    if not crc_ok(frame):
        raise CodecError("stream frame CRC mismatch")
    return counts_to_wrench(struct.unpack("<6h", bytes(frame[2:14])))


@dataclass
class StreamFrame:
    wrench: tuple[float, ...]  # fx_n, fy_n, fz_n, tx_nm, ty_nm, tz_nm
    counts: tuple[int, ...]  # raw int16 values


class StreamParser:
    """Finds valid frames in arbitrary byte chunks.

    A candidate starts at ``20 4E``; it is accepted only when its CRC matches.
    A failed candidate costs one byte: the parser moves one byte on and looks
    for the next header, because ``20 4E`` can occur inside a payload (e.g.
    Fx = 200.00 N encodes as ``20 4E``) and a lost byte shifts the frame.

    Counters: ``frames`` (valid), ``crc_errors`` (complete candidates whose
    CRC failed), ``resyncs`` (times bytes had to be skipped to find a header),
    ``dropped_bytes`` (bytes not part of any valid frame).
    """

    MAX_BUFFER = 4096

    def __init__(self) -> None:
        self._buf = bytearray()
        self.frames = 0
        self.crc_errors = 0
        self.resyncs = 0
        self.dropped_bytes = 0

    def reset(self) -> None:
        """Forget buffered bytes (counters are kept)."""
        self.dropped_bytes += len(self._buf)
        self._buf.clear()

    @property
    def buffered(self) -> int:
        return len(self._buf)

    def feed(self, chunk: bytes | bytearray | memoryview) -> list[StreamFrame]:
        """Add bytes; return the valid frames completed by them, oldest first."""
        buf = self._buf
        buf += chunk
        out: list[StreamFrame] = []
        while True:
            i = buf.find(STREAM_HEADER)
            if i < 0:
                # keep a trailing 0x20: it may be the first header byte
                keep = 1 if buf and buf[-1] == STREAM_HEADER[0] else 0
                n = len(buf) - keep
                if n:
                    self.dropped_bytes += n
                    self.resyncs += 1
                    del buf[:n]
                break
            if i:
                self.dropped_bytes += i
                self.resyncs += 1
                del buf[:i]
            if len(buf) < FRAME_LEN:
                break
            if crc_ok(memoryview(buf)[:FRAME_LEN]):
                counts = struct.unpack("<6h", bytes(buf[2:14]))
                out.append(StreamFrame(counts_to_wrench(counts), counts))
                self.frames += 1
                del buf[:FRAME_LEN]
            else:
                self.crc_errors += 1
                self.dropped_bytes += 1
                del buf[:1]
        if len(buf) > self.MAX_BUFFER:  # cannot happen with the logic above; guard anyway
            self.dropped_bytes += len(buf)
            buf.clear()
        return out
