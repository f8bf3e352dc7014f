"""Fuzz benchmark of the wrench-feedback decoders (FT300 and forearm), >= 10^6 inputs each.

Inputs (tests/bench/fuzzlib.py): random bytes, mutations of valid frames and valid
frames inside garbage, fed in random chunk sizes. Decoders, each through the code
that really runs:

1. FT300 stream parser (`codec.StreamParser.feed`, what the reader thread runs).
2. FT300 Modbus replies through the driver (`FT300._read_regs`: wait for the reply,
   parse, check, notice stream frames), with an in-memory port and a fast clock.
3. Dynamixel status packets through the forearm driver and dynamixel-sdk's own
   parsing: fast sync read and plain sync read of the status block, and a 4-byte
   register read (`Forearm._group_read` / `_read`, which wrap every SDK call). An
   in-memory PortHandler replays the bytes. Whatever the SDK lets through must be
   counted and handled: an exception escaping the driver is a crash.
4. Instruction packets on the forearm twin (`ForearmTwin.on_rx`: parser + handler).

It prints inputs, crashes, hangs (an input slower than 0.5 s), corrupt frames
accepted and the rate for each, and exits non-zero on any crash or hang. It also
measures the Dynamixel packet parser's throughput on garbage full of false headers
(the input that made the previous parser crawl at 0.14 MB/s, near the 1 Mbps bus
rate), against a per-candidate-CRC reference implementation in the same run.

Usage: .venv/bin/python tests/bench/bench_fuzz_wrench.py [--inputs 1000000] [--only NAME]
"""

from __future__ import annotations

import argparse
import math
import random
import struct
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
sys.path.insert(0, str(REPO / "host" / "src"))
sys.path.insert(0, str(HERE))

import fuzzlib  # noqa: E402
from targets import Report  # noqa: E402

IDS = [1, 2, 3, 4]
BUS_4MBPS_BYTES_PER_S = 4_000_000 / 10  # 8N1: 10 bits per byte


# -- 1. FT300 stream ------------------------------------------------------------------
def fuzz_ft300_stream(n: int, seed: int):
    from glovity.devices.ft300 import codec

    rng = random.Random(seed)
    valid = [
        codec.encode_stream_frame([rng.uniform(-300, 300) for _ in range(3)] + [rng.uniform(-30, 30) for _ in range(3)])
        for _ in range(64)
    ]
    valid.append(codec.encode_stream_frame([200.0, 0, 0, 0, 0, 0]))  # Fx = 200 N encodes as 20 4E: a false header
    state = {"p": codec.StreamParser(), "checks": 0}

    def reset():
        p = state["p"]
        state["checks"] += p.crc_errors + p.frames
        state["p"] = codec.StreamParser()

    def feed(chunk):
        return state["p"].feed(chunk)

    heads = {v[:14] for v in valid}

    def ok(frame, good):  # any valid frame's content (a mutation can leave a frame intact)
        return codec.STREAM_HEADER + struct.pack("<6h", *frame.counts) in heads

    res = fuzzlib.run("FT300 stream parser", n, valid, feed, reset, ok, seed=seed)
    reset()
    res.extra["CRC checks"] = state["checks"]
    return res


# -- 2. FT300 Modbus replies through the driver -----------------------------------------
class _FakeSerial:
    """The bytes that arrive after a request, chunk by chunk (reset_input_buffer runs before the request)."""

    def __init__(self):
        self.chunks: list[bytes] = []

    @property
    def in_waiting(self) -> int:
        return len(self.chunks[0]) if self.chunks else 0

    def read(self, n: int) -> bytes:
        if not self.chunks:
            return b""
        c = self.chunks[0]
        if len(c) <= n:
            self.chunks.pop(0)
            return c
        self.chunks[0] = c[n:]
        return c[:n]

    def write(self, data: bytes) -> int:
        return len(data)

    def reset_input_buffer(self) -> None:
        pass


class _FastTime:
    """Stands in for the driver's `time` module: every clock read advances 1 ms, so a reply that never
    completes times out after a few hundred reads instead of 250 ms of real time."""

    def __init__(self):
        self.t = 0.0

    def monotonic(self) -> float:
        self.t += 0.001
        return self.t

    def sleep(self, s: float) -> None:
        self.t += s


def fuzz_ft300_modbus(n: int, seed: int):
    from glovity.devices.ft300 import codec, driver
    from glovity.errors import DeviceError

    rng = random.Random(seed)
    count = 4  # the serial-number read (registers 510..513)
    answers = [[rng.randrange(65536) for _ in range(count)] for _ in range(64)]
    valid = [codec.read_reply(9, a) for a in answers]
    values_ok = {tuple(a) for a in answers}
    # well-formed replies that do not answer this request: must be refused, never used
    valid += [
        codec.exception_reply(9, codec.FC_READ_HOLDING, 2),
        codec.encode_stream_frame([1, 2, 3, 0, 0, 0]),
        codec.read_reply(9, [1, 2, 3]),  # another register count
        codec.read_reply(7, [1, 2, 3, 4]),  # another slave
        codec.write_reply(9, codec.REG_STREAM_SELECT, 1),  # the FC16 echo
    ]
    ft = driver.FT300(driver.FT300Config(port="fuzz", modbus_retries=1, reply_timeout_s=0.05))
    ser = _FakeSerial()
    ft._ser = ser
    real_time = driver.time
    driver.time = _FastTime()

    def transact(chunks):
        ser.chunks = list(chunks)
        try:
            return [tuple(ft._read_regs(codec.REG_SERIAL, count))]
        except DeviceError:  # a bad, missing or streaming reply: refused with a message
            return []

    def ok(values, good):
        return values in values_ok

    try:
        res = fuzzlib.run_transactions("FT300 Modbus replies (driver)", n, valid, transact, ok, seed=seed)
    finally:
        driver.time = real_time
    res.extra["CRC checks"] = res.inputs  # at most one whole reply checked per request (modbus_retries = 1)
    return res


# -- 3. Dynamixel status packets through the forearm driver and dynamixel-sdk -------------
def _fuzz_port_handler(sdk):
    class FuzzPortHandler(sdk.PortHandler):
        """Replays the chunks of one reply; an exhausted reply is an instant SDK timeout."""

        def __init__(self):
            super().__init__("fuzz")
            self.is_open = True
            self.baudrate = 1_000_000
            self.tx_time_per_byte = 0.01
            self.chunks: list[bytes] = []

        def openPort(self):  # noqa: N802
            return True

        def closePort(self):  # noqa: N802
            self.is_open = False

        def clearPort(self):  # noqa: N802
            pass  # the reply is what arrives after the request

        def setBaudRate(self, baudrate):  # noqa: N802
            return True

        def getBytesAvailable(self):  # noqa: N802
            return len(self.chunks[0]) if self.chunks else 0

        def readPort(self, length):  # noqa: N802
            if not self.chunks:
                return b""
            c = self.chunks[0]
            if len(c) <= length:
                self.chunks.pop(0)
                return c
            self.chunks[0] = c[length:]
            return c[:length]

        def writePort(self, packet):  # noqa: N802
            return len(packet)

        def isPacketTimeout(self):  # noqa: N802
            return not self.chunks

    return FuzzPortHandler


def fuzz_dynamixel_status(n: int, seed: int):
    import dynamixel_sdk as sdk

    from glovity.devices.forearm import bus, xl330
    from glovity.devices.forearm import protocol2 as p2
    from glovity.errors import DeviceError

    rng = random.Random(seed)
    size = bus._STATUS_LEN
    fa = bus.Forearm(bus.ForearmConfig(port="fuzz"))
    ph = _fuzz_port_handler(sdk)()
    pk = sdk.PacketHandler(2.0)
    crc_calls = {"n": 0, "tx": 0}
    real_crc, real_tx = pk.updateCRC, pk.txPacket

    def counting_crc(*a):  # the SDK checks every received candidate with it (and signs what it sends)
        crc_calls["n"] += 1
        return real_crc(*a)

    def counting_tx(*a):
        crc_calls["tx"] += 1
        return real_tx(*a)

    pk.updateCRC, pk.txPacket = counting_crc, counting_tx
    fa.attach(ph, pk, sdk)
    group = fa._gsr_status

    def blocks():
        return [(0, sid, rng.randbytes(size)) for sid in IDS]

    fast_valid, plain_valid, reg_valid = [], [], []
    for _ in range(24):
        b = blocks()
        fast_valid.append(p2.build_fast_sync_read_status(b))
        plain_valid.append(b"".join(p2.build_status(sid, 0, data) for _, sid, data in b))
        reg_valid.append(p2.build_status(2, 0, rng.randbytes(4)))
    expected = {}
    for pkt in fast_valid:
        expected[pkt] = tuple(blk[2] for blk in p2.parse_fast_sync_read_params(pkt[8:-2], size))
    for pkt in plain_valid:
        parser = p2.PacketParser()
        expected[pkt] = tuple(p.params for p in parser.feed(pkt))
    for pkt in reg_valid:
        expected[pkt] = (p2.parse_packet(pkt).params,)
    # Well-formed packets (CRC right) that do not answer the request: fewer or duplicated or foreign ids,
    # short data, a status from the broadcast id. dynamixel-sdk raises IndexError on some of them
    # (fastSyncRead on a short reply, read4ByteTxRx on a short status); the driver must refuse them all.
    b = blocks()
    short = [(e, sid, d[:-1]) for e, sid, d in b]
    fast_valid += [
        p2.build_fast_sync_read_status(b[:3]),
        p2.build_fast_sync_read_status(b[:1]),
        p2.build_fast_sync_read_status([b[0], b[0], b[2], b[3]]),
        p2.build_fast_sync_read_status(b[:3] + [(0, 9, b[3][2])]),
        p2.build_fast_sync_read_status(short),
        p2.build_status(p2.BROADCAST_ID, 0, b""),
        p2.build_status(p2.BROADCAST_ID, 0, rng.randbytes(3)),
    ]
    plain_valid += [
        b"".join(p2.build_status(sid, 0, d) for _, sid, d in b[:3]),
        b"".join(p2.build_status(sid, 0, d) for _, sid, d in (b[1], b[0], b[2], b[3])),
        b"".join(p2.build_status(sid, 0, d) for _, sid, d in short),
    ]
    reg_valid += [p2.build_status(2, 0, rng.randbytes(2)), p2.build_status(2, 0, b""), p2.build_status(3, 0, b"1234")]

    def group_transact(fast):
        def transact(chunks):
            ph.chunks = list(chunks)
            fa._use_fast = fast
            fa._fast_failures = 0
            try:
                if not fa._group_read(group, size):
                    return []  # a lost or malformed reply: counted by the driver, never used
            except DeviceError:
                return []
            return [tuple(bytes(group.data_dict[sid]) for sid in IDS)]

        return transact

    def reg_transact(chunks):
        ph.chunks = list(chunks)
        try:
            return [(fa._read_once(2, xl330.ADDR_PRESENT_POSITION, 4, check_alert=False).to_bytes(4, "little"),)]
        except DeviceError:
            return []

    values_ok = set(expected.values())
    # A plain sync read gets one status packet per servo, each its own frame with its own CRC, and
    # Protocol 2.0 carries no request number: packets of two genuine reply sets (a late reply) can follow
    # each other in the right id order and are indistinguishable from one set. Each packet is checked.
    per_id = [{v[k] for v in (expected[p] for p in plain_valid[:24])} for k in range(len(IDS))]

    def ok(values, good):
        return values in values_ok

    def ok_per_packet(values, good):
        return values in values_ok or all(v in per_id[k] for k, v in enumerate(values))

    out = []
    for name, valid, transact, k, check in (
        ("Dynamixel fast sync read status (driver + SDK)", fast_valid, group_transact(True), n // 3 + n % 3, ok),
        ("Dynamixel sync read status (driver + SDK)", plain_valid, group_transact(False), n // 3, ok_per_packet),
        ("Dynamixel register read (driver + SDK)", reg_valid, reg_transact, n // 3, ok),
    ):
        before = fa.stats()["malformed_replies"]
        crc_calls["n"] = crc_calls["tx"] = 0
        res = fuzzlib.run_transactions(name, k, valid, transact, check, seed=seed, max_len=384)
        res.extra["CRC checks"] = crc_calls["n"] - crc_calls["tx"]
        res.extra["replies refused (counted, never used)"] = res.inputs - res.accepted_good - res.accepted_bad
        res.extra["of them: status packets that do not answer the read"] = fa.stats()["malformed_replies"] - before
        out.append(res)
    return out


# -- 4. instruction packets on the forearm twin ---------------------------------------------
class _SinkPort:
    is_open = True

    def __init__(self):
        self.bytes_out = 0

    def write(self, data: bytes) -> int:
        self.bytes_out += len(data)
        return len(data)

    def fileno(self):  # the twin reads the client's baud from termios: there is none here
        raise OSError("no tty")

    def close(self):
        pass


def fuzz_forearm_twin(n: int, seed: int):
    from glovity.devices.forearm import protocol2 as p2
    from glovity.devices.forearm import xl330
    from glovity.devices.forearm.twin import ForearmTwin

    rng = random.Random(seed)
    valid = [
        p2.build_instruction(1, p2.INST_PING),
        p2.build_instruction(3, p2.INST_READ, p2.read_params(xl330.ADDR_PRESENT_POSITION, 4)),
        p2.build_instruction(2, p2.INST_WRITE, p2.write_params(xl330.ADDR_BUS_WATCHDOG, bytes([5]))),
        p2.build_instruction(4, p2.INST_WRITE, p2.write_params(xl330.ADDR_TORQUE_ENABLE, bytes([1]))),
        p2.build_instruction(p2.BROADCAST_ID, p2.INST_SYNC_READ, p2.sync_read_params(126, 21, IDS)),
        p2.build_instruction(p2.BROADCAST_ID, p2.INST_FAST_SYNC_READ, p2.sync_read_params(70, 1, IDS)),
        p2.build_instruction(1, p2.INST_REBOOT),
    ]
    for _ in range(32):
        goals = {sid: struct.pack("<i", rng.randrange(1500, 2600)) for sid in IDS}
        valid.append(p2.build_instruction(p2.BROADCAST_ID, p2.INST_SYNC_WRITE, p2.sync_write_params(116, 4, goals)))
    packets_ok = {p2.parse_packet(v) for v in valid}
    twin = ForearmTwin(return_delay_time=0)
    twin.port = _SinkPort()
    twin.check_baud = False
    handled = []
    real = twin._handle

    def handle(pkt, now):
        handled.append(pkt)
        real(pkt, now)

    twin._handle = handle

    def feed(chunk):  # one twin for every input: its parser must also recover from what came before
        handled.clear()
        twin.on_rx(chunk, time.monotonic())
        return list(handled)

    def ok(pkt, good):
        return pkt in packets_ok

    res = fuzzlib.run("forearm twin instruction packets", n, valid, feed, None, ok, seed=seed)
    res.extra["CRC checks"] = twin.crc_errors + res.accepted_good + res.accepted_bad
    return res


# -- throughput of the packet parser on false headers ------------------------------------------
class _PerCandidateParser:
    """The previous algorithm, for the ratio: every header candidate's CRC computed over its bytes."""

    def __init__(self):
        self.buf = bytearray()

    def feed(self, data):
        from glovity.devices.forearm import protocol2 as p2

        buf = self.buf
        buf += data
        out = 0
        while True:
            idx = buf.find(p2.HEADER)
            if idx < 0:
                del buf[: max(0, len(buf) - 2)]
                return out
            del buf[:idx]
            if len(buf) < 7:
                return out
            length = buf[5] | (buf[6] << 8)
            if buf[3] != 0 or length < 3 or length > p2.MAX_LENGTH:
                del buf[:1]
                continue
            if len(buf) < 7 + length:
                return out
            if p2.crc16(bytes(buf[: 5 + length])) == buf[5 + length] | (buf[6 + length] << 8):
                out += 1
                del buf[: 7 + length]
            else:
                del buf[:1]


def false_headers(rng: random.Random, n_bytes: int) -> bytes:
    """Garbage full of plausible headers: reserved 00, lengths the parser must wait for and check."""
    out = bytearray()
    while len(out) < n_bytes:
        out += b"\xff\xff\xfd\x00" + bytes([rng.randrange(253)]) + rng.randrange(3, 1025).to_bytes(2, "little")
        out += rng.randbytes(rng.randrange(0, 8))
    return bytes(out[:n_bytes])


def parser_throughput(seed: int, total_bytes: int = 2_000_000) -> tuple[float, float]:
    from glovity.devices.forearm import protocol2 as p2

    rng = random.Random(seed)
    blobs = [false_headers(rng, 65536) for _ in range(4)]
    p2.PacketParser().feed(blobs[0])  # warm the shift tables once, as a long-running twin has them

    def rate(make):
        parser, fed = make(), 0
        t0 = time.perf_counter()
        while fed < total_bytes:
            b = blobs[(fed // 65536) % len(blobs)]
            parser.feed(b)
            fed += len(b)
        return fed / (time.perf_counter() - t0)

    new = rate(p2.PacketParser)
    old = rate(_PerCandidateParser) if total_bytes <= 4_000_000 else float("nan")
    return new, old


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--inputs", type=int, default=1_000_000, help="inputs per decoder (default 10^6)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--only", help="run only the decoders whose name contains this text")
    args = ap.parse_args(argv)
    n = args.inputs

    def say(msg):
        print(msg, file=sys.stderr, flush=True)

    results = []
    for fn in (fuzz_ft300_stream, fuzz_ft300_modbus, fuzz_dynamixel_status, fuzz_forearm_twin):
        if args.only and args.only.lower() not in fn.__name__:
            continue
        t0 = time.perf_counter()
        got = fn(n, args.seed)
        for r in got if isinstance(got, list) else [got]:
            results.append(r)
            say(f"{r.name}: {r.inputs} inputs in {time.perf_counter() - t0:.0f} s")
    rep = Report("wrench decoders under fuzzing (inputs: random bytes, mutated frames, frames in garbage)")
    for r in results:
        rep.figure(f"{r.name}: inputs", r.inputs)
        rep.figure(f"{r.name}: rate", round(r.rate), "inputs/s")
        rep.figure(f"{r.name}: valid frames accepted", r.accepted_good)
        rep.figure(f"{r.name}: slowest input", round(r.slowest_s * 1000, 2), "ms")
        for k, v in r.extra.items():
            rep.figure(f"{r.name}: {k}", v)
        rep.check(f"{r.name}: crashes", r.crashes, "==", 0)
        rep.check(f"{r.name}: hangs (> 0.5 s)", r.hangs, "==", 0)
        # A CRC-16 passes a damaged frame with probability 2^-16 (every error of 16 bits or fewer is caught):
        # the protocols allow no better. The target is that chance, with room for its spread.
        chance = r.extra.get("CRC checks", r.inputs) / 65536.0
        rep.figure(f"{r.name}: corrupt frames a CRC-16 passes by chance (expected)", round(chance, 1))
        rep.check(f"{r.name}: corrupt frames accepted", r.accepted_bad, "<=", math.floor(3 * chance + 3))
    dynamixel_groups = [r for r in results if "Dynamixel" in r.name]
    if dynamixel_groups:
        rep.check("Dynamixel inputs (all three reads)", sum(r.inputs for r in dynamixel_groups), ">=", n)
    for r in results:
        if "Dynamixel" not in r.name:
            rep.check(f"{r.name}: inputs", r.inputs, ">=", n)
    if not args.only or "throughput" in args.only or "dynamixel" in args.only.lower():
        new, old = parser_throughput(args.seed)
        rep.figure("packet parser, false headers: per-candidate CRC (before)", round(old / 1e6, 3), "MB/s")
        rep.check("packet parser, false headers: throughput", round(new / 1e6, 3), ">=", 0.8, "MB/s")
        rep.check(
            "packet parser, false headers: x the 4 Mbps bus byte rate", round(new / BUS_4MBPS_BYTES_PER_S, 2), ">=", 2.0
        )
        rep.figure("packet parser, false headers: speed-up over before", round(new / old, 1), "x")
    for r in results:
        if r.first_crash:
            print(f"\nfirst crash in {r.name}:\n{r.first_crash}")
    return rep.finish()


if __name__ == "__main__":
    sys.exit(main())
