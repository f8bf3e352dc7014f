#!/usr/bin/env python3
"""Benchmark: host decode throughput of the STATE frame, and the firmware
encode/parse path's allocations on the real MicroPython ports.

Targets (issue 2), checked with targets.Report (exit 1 on a miss):
- >= 100,000 STATE frames/s decoded by the host codec on one core;
- under 0.2 % of a core at 200 Hz;
- 0 bytes allocated by the firmware's send_state and command parse, on the unix
  and the 32-bit WebAssembly MicroPython ports (the .mpy files `make deploy` ships).

Public APIs only: codec.StreamDecoder, link.state_from_decoded, glovefw.link.Link.

usage: bench_protocol.py [--quick] [--frames N] [--repeats N]
  --quick   a few seconds (10,000 frames, unix port only): the gate test in
            `make test` runs it to prove that a missed target makes the exit code non-zero
"""

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
sys.path.insert(0, str(REPO / "tests" / "firmware"))
sys.path.insert(0, str(HERE))

from targets import Report  # noqa: E402

from glovity.devices.glove.link import state_from_decoded  # noqa: E402
from glovity.protocol import codec  # noqa: E402

_MP = r"""
import time, gc
import mptest
from glovefw import link as L
from glovefw import wire
class Sink:
    def __init__(self): self.n = 0
    def write(self, mv):
        self.n += len(mv)
        return len(mv)
class Rx:
    def __init__(self, b): self.b = b; self.i = 0
    def read_byte(self):
        if self.i >= len(self.b): return -1
        self.i += 1
        return self.b[self.i - 1]
lk = L.Link(Sink(), Rx(b""))
def enc():
    lk.send_state(123456, 2100, 1, 63, 0, 4512, 6020, 7000, -150, 2500, -1200, 2500, 1650000, 0, 128, 3, 0, 255, 250)
hap = bytes.fromhex(HAPTICS)
rx = Rx(hap * 4)
lk2 = L.Link(Sink(), rx)
def parse():
    rx.i = 0
    while lk2.poll():
        pass
enc(); parse()
a_enc = mptest.alloc_bytes(enc, 200)
a_parse = mptest.alloc_bytes(parse, 50)
mptest.assert_no_alloc(enc)
mptest.assert_no_alloc(parse)
N = 2000
t0 = time.ticks_us()
for _ in range(N):
    enc()
dt = time.ticks_diff(time.ticks_us(), t0)
print("RESULT", a_enc, a_parse, dt / N, lk2.rx_frames)
"""


def host_decode(n_frames: int, repeats: int) -> tuple[float, float, int]:
    vals = {"t_us": 123456, "bend_index": 4512, "pinch": 2500, "hall_uv": 1650000, "imu_ok": 63}
    frames = [codec.frame_device(codec.pack("STATE", i & 0xFFFF, {**vals, "t_us": 1000 * i})) for i in range(n_frames)]
    blob = b"".join(frames)
    best_stream = best_state = 0.0
    decoded = 0
    for _ in range(repeats):
        dec = codec.StreamDecoder()
        t0 = time.perf_counter()
        for i in range(0, len(blob), 4096):  # as a serial port delivers chunks
            dec.feed(blob[i : i + 4096])
        dt = time.perf_counter() - t0
        decoded = dec.frames if dec.dropped == 0 else 0  # a frame lost on the way is a miss, not a figure
        best_stream = max(best_stream, decoded / dt)
        dec = codec.StreamDecoder()
        t0 = time.perf_counter()
        for i in range(0, len(blob), 4096):
            for j, d in enumerate(dec.feed(blob[i : i + 4096])):
                state_from_decoded(d, j, 0.0, 0.0)
        dt = time.perf_counter() - t0
        best_state = max(best_state, n_frames / dt)
    return best_stream, best_state, decoded


def firmware(interp: str, lib: Path) -> tuple[int, int, float, int] | None:
    import run_mp

    vectors = json.loads((REPO / "protocol/vectors/frames.json").read_text())["vectors"]
    hap = [v for v in vectors if v["name"] == "haptics"][0]["wire_hex"]
    res = run_mp.run_code(_MP.replace("HAPTICS", repr(hap)), interp, lib, timeout_s=300)
    for line in res.stdout.splitlines():
        if line.startswith("RESULT"):
            _, a, b, t, n = line.split()
            return int(a), int(b), float(t), int(n)
    print(res.stdout, res.stderr)
    return None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="a few seconds: 10,000 frames, unix port only")
    ap.add_argument("--frames", type=int, default=None)
    ap.add_argument("--repeats", type=int, default=None)
    args = ap.parse_args(argv)
    n_frames = args.frames or (10_000 if args.quick else 200_000)
    repeats = args.repeats or 3  # best of three: a loaded machine slows one run, not all
    interps = ("unix",) if args.quick else ("unix", "wasm")

    rep = Report("glove protocol" + (" (--quick)" if args.quick else ""))
    stream, state, decoded = host_decode(n_frames, repeats)
    rep.check("host decode, STATE frames (COBS + CRC + unpack)", stream, ">=", 100_000, "frames/s")
    rep.check("frames decoded intact", decoded, "==", n_frames, "frames")
    rep.figure("host decode + GloveState objects", state, "frames/s")
    share = 100 * 200 / stream if stream > 0 else None
    rep.check("share of one core at 200 Hz", share, "<", 0.2, "%")
    import run_mp

    with tempfile.TemporaryDirectory() as tmp:
        lib = run_mp.compile_tree(Path(tmp) / "lib")
        for interp in interps:
            r = firmware(interp, lib)
            a_enc, a_parse, us, parsed = r if r is not None else (None, None, None, None)
            rep.check(f"firmware {interp}: bytes allocated by 200 send_state", a_enc, "==", 0, "B")
            rep.check(f"firmware {interp}: bytes allocated by 50 command parses", a_parse, "==", 0, "B")
            rep.check(f"firmware {interp}: commands parsed", parsed, ">=", 200, "frames")
            rep.figure(f"firmware {interp}: send_state on this host", us, "us/frame")
    return rep.finish()


if __name__ == "__main__":
    sys.exit(main())
