"""Dynamixel Protocol 2.0 codec: packets, byte stuffing, CRC-16. Pure: bytes in, values out.

Wire layout (devices.md 1.1): ``FF FF FD 00 | ID | LEN_L LEN_H | INST | params | CRC_L CRC_H``
where LEN counts INST + params + CRC. Status packets use INST 0x55 and start
their params with the error byte.

Byte stuffing (devices.md 1.2): inside INST..last param every ``FF FF FD`` gets an
extra ``FD``; LEN includes the stuffed bytes and the CRC covers the stuffed packet.
CRC-16: polynomial 0x8005, init 0, not reflected, no final XOR.

This module is used by the forearm twin and by the tests as an independent
check of what dynamixel-sdk puts on the wire; the driver itself uses the SDK.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field

HEADER = b"\xff\xff\xfd"
RESERVED = 0x00
BROADCAST_ID = 0xFE
MAX_ID = 252
MAX_LENGTH = 1024  # the SDK rejects longer packets (RXPACKET_MAX_LEN)

INST_PING = 0x01
INST_READ = 0x02
INST_WRITE = 0x03
INST_REG_WRITE = 0x04
INST_ACTION = 0x05
INST_FACTORY_RESET = 0x06
INST_REBOOT = 0x08
INST_CLEAR = 0x10
INST_STATUS = 0x55
INST_SYNC_READ = 0x82
INST_SYNC_WRITE = 0x83
INST_FAST_SYNC_READ = 0x8A
INST_BULK_READ = 0x92
INST_BULK_WRITE = 0x93
INST_FAST_BULK_READ = 0x9A

INSTRUCTION_NAMES = {
    INST_PING: "ping",
    INST_READ: "read",
    INST_WRITE: "write",
    INST_REG_WRITE: "reg write",
    INST_ACTION: "action",
    INST_FACTORY_RESET: "factory reset",
    INST_REBOOT: "reboot",
    INST_CLEAR: "clear",
    INST_STATUS: "status",
    INST_SYNC_READ: "sync read",
    INST_SYNC_WRITE: "sync write",
    INST_FAST_SYNC_READ: "fast sync read",
    INST_BULK_READ: "bulk read",
    INST_BULK_WRITE: "bulk write",
    INST_FAST_BULK_READ: "fast bulk read",
}

# Status error byte (devices.md 1.4): bit 7 Alert, bits 6..0 error number.
ERR_ALERT = 0x80
ERR_RESULT_FAIL = 0x01
ERR_INSTRUCTION = 0x02
ERR_CRC = 0x03
ERR_DATA_RANGE = 0x04
ERR_DATA_LENGTH = 0x05
ERR_DATA_LIMIT = 0x06
ERR_ACCESS = 0x07

ERROR_NAMES = {
    0: "ok",
    ERR_RESULT_FAIL: "Result Fail",
    ERR_INSTRUCTION: "Instruction Error",
    ERR_CRC: "CRC Error",
    ERR_DATA_RANGE: "Data Range Error",
    ERR_DATA_LENGTH: "Data Length Error",
    ERR_DATA_LIMIT: "Data Limit Error",
    ERR_ACCESS: "Access Error",
}


def error_text(error: int) -> str:
    """Human text of a status error byte, e.g. 'Access Error + Alert'."""
    base = ERROR_NAMES.get(error & 0x7F, f"error 0x{error & 0x7F:02x}")
    return (
        base + (" + Alert" if error & ERR_ALERT else "") if error & 0x7F else ("Alert" if error & ERR_ALERT else "ok")
    )


def _make_table() -> list[int]:
    table = []
    for i in range(256):
        crc = i << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x8005) if crc & 0x8000 else (crc << 1)
        table.append(crc & 0xFFFF)
    return table


_CRC_TABLE = _make_table()


def crc16(data: bytes | bytearray | memoryview, crc: int = 0) -> int:
    """CRC-16/UMTS (poly 0x8005, init 0, no reflection, no final XOR); `crc` continues a running CRC."""
    t = _CRC_TABLE
    for b in data:
        crc = ((crc << 8) & 0xFFFF) ^ t[((crc >> 8) ^ b) & 0xFF]
    return crc


def stuff(data: bytes) -> bytes:
    """Insert an extra 0xFD after every FF FF FD in `data` (the INST..params region)."""
    if HEADER not in data:
        return bytes(data)
    out = bytearray()
    ff_run = 0
    for b in data:
        out.append(b)
        if b == 0xFD and ff_run >= 2:
            out.append(0xFD)
        ff_run = ff_run + 1 if b == 0xFF else 0
    return bytes(out)


def destuff(data: bytes) -> bytes:
    """Inverse of `stuff`: every FF FF FD FD becomes FF FF FD."""
    if b"\xff\xff\xfd\xfd" not in data:
        return bytes(data)
    out = bytearray()
    ff_run = 0
    i = 0
    n = len(data)
    while i < n:
        b = data[i]
        out.append(b)
        if b == 0xFD and ff_run >= 2 and i + 1 < n and data[i + 1] == 0xFD:
            i += 1  # skip the stuffed FD
            ff_run = 0
        else:
            ff_run = ff_run + 1 if b == 0xFF else 0
        i += 1
    return bytes(out)


def _frame(packet_id: int, body: bytes, do_stuff: bool = True) -> bytes:
    if not 0 <= packet_id <= 0xFF:
        raise ValueError(f"packet id {packet_id} out of range 0..255")
    body = stuff(body) if do_stuff else bytes(body)
    length = len(body) + 2
    if length > MAX_LENGTH:
        raise ValueError(f"packet length {length} exceeds {MAX_LENGTH}")
    head = HEADER + bytes((RESERVED, packet_id, length & 0xFF, length >> 8))
    pkt = head + body
    return pkt + struct.pack("<H", crc16(pkt))


def build_instruction(packet_id: int, instruction: int, params: bytes = b"") -> bytes:
    """An instruction packet (host -> servo), stuffed, with CRC."""
    return _frame(packet_id, bytes((instruction,)) + bytes(params))


def build_status(packet_id: int, error: int, params: bytes = b"") -> bytes:
    """A status packet (servo -> host), stuffed, with CRC."""
    return _frame(packet_id, bytes((INST_STATUS, error & 0xFF)) + bytes(params))


def build_fast_sync_read_status(blocks: list[tuple[int, int, bytes]], intermediate_crc: str = "running") -> bytes:
    """The single combined reply of Fast Sync Read (devices.md 1.5).

    ``blocks`` are (error, id, data) per requested id, in request order. Layout:
    ``FF FF FD 00 FE LEN 55`` then per id ``ERR ID data CRC_L CRC_H``; the last
    block's CRC is the packet CRC. What real firmware puts in the intermediate
    CRCs is UNCONFIRMED: "running" = CRC of every byte before it (what the SDK
    was checked against), "block" = CRC of that block's ERR ID data only.
    The SDK does not de-stuff this packet, so it is not stuffed here either.
    """
    if intermediate_crc not in ("running", "block"):
        raise ValueError("intermediate_crc must be 'running' or 'block'")
    if not blocks:
        raise ValueError("fast sync read reply needs at least one block")
    length = 1 + sum(len(d) + 4 for _, _, d in blocks)
    pkt = bytearray(HEADER + bytes((RESERVED, BROADCAST_ID, length & 0xFF, length >> 8, INST_STATUS)))
    for k, (err, sid, data) in enumerate(blocks):
        start = len(pkt)
        pkt += bytes((err & 0xFF, sid)) + bytes(data)
        if k == len(blocks) - 1 or intermediate_crc == "running":
            crc = crc16(pkt)
        else:
            crc = crc16(pkt[start:])
        pkt += struct.pack("<H", crc)
    return bytes(pkt)


def parse_fast_sync_read_params(params: bytes, data_length: int) -> list[tuple[int, int, bytes]]:
    """Split a fast sync read reply body into (error, id, data) blocks.

    ``params`` runs from the first block's ERR byte to just before the final
    packet CRC (what `PacketParser` returns as `params` for a broadcast status)."""
    step = data_length + 4
    blocks = []
    i = 0
    while i + 2 + data_length <= len(params):
        blocks.append((params[i], params[i + 1], bytes(params[i + 2 : i + 2 + data_length])))
        i += step
    return blocks


@dataclass(frozen=True)
class Packet:
    """One parsed packet. For status packets `error` is set and `params` excludes it, except a
    broadcast-id status (Fast Sync Read reply): there `params` runs from the first block's ERR byte
    to before the packet CRC (see parse_fast_sync_read_params) and `error` is that first ERR."""

    packet_id: int
    instruction: int
    params: bytes
    error: int | None = None

    @property
    def is_status(self) -> bool:
        return self.instruction == INST_STATUS


def _shift_columns(max_n: int) -> list[list[int]]:
    """cols[n][b] = the CRC register after n zero bytes, starting from 1 << b.

    The register update is linear over GF(2) (init 0, no final XOR): feeding byte x from state s gives
    A(s) ^ T[x], with A(s) the update for a zero byte. So after bytes M, starting from s, the state is
    A^|M|(s) ^ crc(M), and the CRC of any slice follows from two running-CRC values:
    crc(data[i:j]) = S_j ^ A^(j - i)(S_i)."""
    t = _CRC_TABLE
    cols = [[1 << b for b in range(16)]]
    for _ in range(max_n):
        cols.append([((c << 8) & 0xFFFF) ^ t[(c >> 8) & 0xFF] for c in cols[-1]])
    return cols


_SHIFT_COLS = _shift_columns(MAX_LENGTH + 8)
_SHIFT_TABLES: dict[int, tuple[list[int], list[int]]] = {}


def _shift(s: int, n: int) -> int:
    """A^n(s): the CRC register after n zero bytes from state s, in two table lookups."""
    tabs = _SHIFT_TABLES.get(n)
    if tabs is None:
        cols = _SHIFT_COLS[n]
        lo, hi = [0] * 256, [0] * 256
        for v in range(1, 256):
            low = v & -v
            b = low.bit_length() - 1
            lo[v] = lo[v ^ low] ^ cols[b]
            hi[v] = hi[v ^ low] ^ cols[b + 8]
        tabs = _SHIFT_TABLES[n] = (lo, hi)
    return tabs[0][s & 0xFF] ^ tabs[1][s >> 8]


@dataclass
class PacketParser:
    """Streaming parser: feed bytes, get whole packets; garbage and bad CRCs are dropped and counted.

    Broadcast-id status packets are Fast Sync Read replies (not de-stuffed, as the SDK does).

    Linear time on any input: a header candidate that fails (a false ``FF FF FD 00`` inside garbage,
    claiming up to `max_length` bytes) costs one byte of resync, and its CRC comes from a running CRC
    kept once per byte (see `_shift_columns`) instead of a pass over the bytes it claims. Before, a
    stream full of false headers made every candidate re-read up to 1 KB: 0.14 MB/s, near the 1 Mbps
    bus rate (tests/bench/bench_fuzz_wrench.py measures it).
    """

    max_length: int = MAX_LENGTH
    crc_errors: int = 0
    dropped_bytes: int = 0
    packets: int = 0
    _buf: bytearray = field(default_factory=bytearray, repr=False)
    _pref: list = field(default_factory=lambda: [0], repr=False)  # running CRC after buf[:k], k = 0..
    last_bad: tuple[int, int] | None = None  # (id, instruction) of the last bad-CRC packet

    def __post_init__(self) -> None:
        if not 3 <= self.max_length <= MAX_LENGTH:
            raise ValueError(f"max_length must be 3..{MAX_LENGTH}, got {self.max_length}")

    def _slice_crc(self, i: int, j: int) -> int:
        """CRC of buf[i:j], extending the running CRC up to j first."""
        pref = self._pref
        k = len(pref) - 1
        if k < j:
            t = _CRC_TABLE
            crc = pref[k]
            append = pref.append
            for b in self._buf[k:j]:
                crc = ((crc & 0xFF) << 8) ^ t[(crc >> 8) ^ b]
                append(crc)
        return pref[j] ^ _shift(pref[i], j - i)

    def feed(self, data: bytes) -> list[Packet]:
        buf = self._buf
        buf += data
        out: list[Packet] = []
        n = len(buf)
        pos = 0
        dropped = crc_errors = 0  # counted locally: this loop runs once per candidate header
        find = buf.find
        max_length = self.max_length
        slice_crc = self._slice_crc
        while True:
            idx = find(HEADER, pos)
            while idx >= 0 and idx + 3 < n and buf[idx + 3] == 0xFD:
                idx = find(HEADER, idx + 1)  # FF FF FD FD is stuffed data, not a header
            if idx < 0:
                # keep up to 2 trailing bytes that may start a header
                keep = 0
                for k in (2, 1):
                    if n - pos >= k and buf[n - k : n] == HEADER[:k]:
                        keep = k
                        break
                dropped += n - keep - pos
                pos = n - keep
                break
            dropped += idx - pos
            pos = idx
            if n - pos < 7:
                break
            length = buf[pos + 5] | (buf[pos + 6] << 8)
            if buf[pos + 3] != RESERVED or length < 3 or length > max_length:
                dropped += 1
                pos += 1
                continue
            end = pos + 7 + length
            if end > n:
                break
            if slice_crc(pos, end - 2) != buf[end - 2] | (buf[end - 1] << 8):
                crc_errors += 1
                self.last_bad = (buf[pos + 4], buf[pos + 7])
                # resync: the header may have been a false start inside data
                dropped += 1
                pos += 1
                continue
            pkt = bytes(buf[pos:end])
            pos = end
            self.packets += 1
            pid, inst = pkt[4], pkt[7]
            if inst == INST_STATUS and pid == BROADCAST_ID:
                body = pkt[8:-2]  # fast sync read: not stuffed, blocks start with ERR
                out.append(Packet(pid, inst, body, body[0] if body else 0))
                continue
            body = destuff(pkt[7:-2])
            if inst == INST_STATUS:
                if len(body) < 2:
                    continue
                out.append(Packet(pid, inst, body[2:], body[1]))
            else:
                out.append(Packet(pid, inst, body[1:]))
        self.dropped_bytes += dropped
        self.crc_errors += crc_errors
        if pos:
            del buf[:pos]
            pref = self._pref
            if pos < len(pref):
                del pref[:pos]  # the running CRC is relative: any common origin gives the same slices
            else:
                self._pref = [0]
        return out

    @staticmethod
    def _find_header(buf: bytearray, start: int = 0) -> int:
        while True:
            idx = buf.find(HEADER, start)
            if idx < 0:
                return -1
            if idx + 3 < len(buf) and buf[idx + 3] == 0xFD:
                start = idx + 1  # FF FF FD FD is stuffed data, not a header
                continue
            return idx


def parse_packet(data: bytes) -> Packet:
    """Parse exactly one packet; ValueError if it is not a whole valid packet."""
    parser = PacketParser()
    pkts = parser.feed(data)
    if len(pkts) != 1 or parser._buf:
        raise ValueError(f"not one valid packet (crc errors {parser.crc_errors}, dropped {parser.dropped_bytes})")
    return pkts[0]


# -- instruction params ----------------------------------------------------


def read_params(address: int, length: int) -> bytes:
    return struct.pack("<HH", address, length)


def write_params(address: int, data: bytes) -> bytes:
    return struct.pack("<H", address) + bytes(data)


def sync_read_params(address: int, length: int, ids: list[int]) -> bytes:
    return struct.pack("<HH", address, length) + bytes(ids)


def sync_write_params(address: int, length: int, items: dict[int, bytes] | list[tuple[int, bytes]]) -> bytes:
    out = bytearray(struct.pack("<HH", address, length))
    pairs = items.items() if isinstance(items, dict) else items
    for sid, data in pairs:
        if len(data) != length:
            raise ValueError(f"sync write data for id {sid} has {len(data)} bytes, expected {length}")
        out.append(sid)
        out += data
    return bytes(out)


def parse_sync_write_params(params: bytes) -> tuple[int, int, list[tuple[int, bytes]]]:
    """(address, length, [(id, data), ...]); ValueError on a malformed parameter block."""
    if len(params) < 4:
        raise ValueError("sync write params shorter than 4 bytes")
    address, length = struct.unpack_from("<HH", params)
    rest = params[4:]
    step = length + 1
    if length == 0 or len(rest) % step:
        raise ValueError(f"sync write params: {len(rest)} bytes is not a multiple of {step}")
    return address, length, [(rest[i], bytes(rest[i + 1 : i + step])) for i in range(0, len(rest), step)]


def parse_sync_read_params(params: bytes) -> tuple[int, int, list[int]]:
    if len(params) < 4:
        raise ValueError("sync read params shorter than 4 bytes")
    address, length = struct.unpack_from("<HH", params)
    return address, length, list(params[4:])
