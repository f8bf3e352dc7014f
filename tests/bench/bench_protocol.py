#!/usr/bin/env python3
"""Benchmark: host decode throughput of the STATE frame, and the firmware
encode/parse path's allocations on the real MicroPython ports.

Targets (issue 2): >= 100,000 STATE frames/s decoded on one core (under 0.2 %
of a core at 200 Hz); 0 bytes allocated per firmware encode.
"""

import argparse
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "tests" / "firmware"))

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
print("RESULT", a_enc, a_parse, dt / N)
"""


def host_decode(n_frames: int, repeats: int) -> tuple[float, float]:
    vals = {"t_us": 123456, "bend_index": 4512, "pinch": 2500, "hall_uv": 1650000, "imu_ok": 63}
    frames = [codec.frame_device(codec.pack("STATE", i & 0xFFFF, {**vals, "t_us": 1000 * i})) for i in range(n_frames)]
    blob = b"".join(frames)
    best_stream = best_state = 0.0
    for _ in range(repeats):
        dec = codec.StreamDecoder()
        t0 = time.perf_counter()
        for i in range(0, len(blob), 4096):  # as a serial port delivers chunks
            dec.feed(blob[i : i + 4096])
        dt = time.perf_counter() - t0
        assert dec.frames == n_frames and dec.dropped == 0
        best_stream = max(best_stream, n_frames / dt)
        dec = codec.StreamDecoder()
        t0 = time.perf_counter()
        for i in range(0, len(blob), 4096):
            for j, d in enumerate(dec.feed(blob[i : i + 4096])):
                state_from_decoded(d, j, 0.0, 0.0)
        dt = time.perf_counter() - t0
        best_state = max(best_state, n_frames / dt)
    return best_stream, best_state


def firmware(interp: str) -> tuple[int, int, float] | None:
    import run_mp

    hap = [
        v
        for v in __import__("json").loads((REPO / "protocol/vectors/frames.json").read_text())["vectors"]
        if v["name"] == "haptics"
    ][0]["wire_hex"]
    with tempfile.TemporaryDirectory() as tmp:
        lib = run_mp.compile_tree(Path(tmp) / "lib")
        res = run_mp.run_code(_MP.replace("HAPTICS", repr(hap)), interp, lib, timeout_s=300)
    for line in res.stdout.splitlines():
        if line.startswith("RESULT"):
            _, a, b, t = line.split()
            return int(a), int(b), float(t)
    print(res.stdout, res.stderr)
    return None


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frames", type=int, default=200_000)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    stream, state = host_decode(args.frames, args.repeats)
    print("glove protocol benchmark")
    print(f"  host decode, STATE frames (COBS + CRC + unpack)   {stream:12,.0f} frames/s   target >= 100,000")
    print(f"  host decode + GloveState objects                 {state:12,.0f} frames/s")
    print(f"  share of one core at 200 Hz                      {100 * 200 / stream:12.4f} %       target < 0.2 %")
    for interp in ("unix", "wasm"):
        r = firmware(interp)
        if r is None:
            print(f"  firmware on {interp}: FAILED")
            return 1
        a_enc, a_parse, us = r
        print(
            f"  firmware {interp:4}: bytes allocated per 200 send_state {a_enc}, per 50 command parses {a_parse} "
            f"(target 0); send_state {us:.1f} us/frame on this host"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
