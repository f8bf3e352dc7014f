"""The fixed-point fusion gives the same bits on CPython, the unix port and the
32-bit WebAssembly port (same int16 input -> same output)."""

from __future__ import annotations

import pytest

import run_mp

SCRIPT = r"""
from glovefw.fusion import Fusion
from glovefw.filters import Pinch, atan2_e4
from glovefw.defaults import DEFAULTS

class Imu:
    def __init__(self):
        self.v = [0, 0, 2048, 0, 0, 0]
        self.ok = True

s = 12345
def rnd(n):
    global s
    s = (s * 1103515245 + 12345) & 0x7FFFFFFF
    return (s >> 8) % n

fu = Fusion(DEFAULTS["fusion"], 100)
pinch = Pinch(1690000, 1900000, 9830)
imus = [Imu() for _ in range(6)]
acc = 0
for step in range(1500):
    for i in range(6):
        v = imus[i].v
        # tilted gravity-ish vectors with large jumps now and then, gyro in full scale
        v[0] = rnd(4096) - 2048 + (rnd(60000) - 30000 if rnd(50) == 0 else 0)
        v[1] = rnd(800) - 400
        v[2] = 2048 - rnd(1500)
        v[3] = rnd(65536) - 32768 if rnd(20) == 0 else rnd(400) - 200
        v[4] = rnd(6000) - 3000
        v[5] = rnd(2000) - 1000
        if 700 <= step < 950:
            # a still, tilted glove (rest calibration, gravity-corrected thumb rotation)
            v[0] = 700 + 37 * i + rnd(5)
            v[1] = -900 + 11 * i + rnd(5)
            v[2] = 1500 + rnd(5)
            v[3] = 20 - 3 * i + rnd(3)
            v[4] = -15 + 2 * i + rnd(3)
            v[5] = 9 + i + rnd(3)
        for k in range(6):
            if v[k] > 32767: v[k] = 32767
            if v[k] < -32768: v[k] = -32768
    imus[3].ok = rnd(10) != 0 or 700 <= step < 950
    if step == 300:
        fu.start_zero()
    p = pinch.update(1600000 + rnd(400000) + (400000 if 400 <= step % 500 < 460 else 0))
    fu.update(imus, 8000 + rnd(4000), p)  # contact now and then: the pinch anchor runs
    out = fu.bend_e4 + [fu.thumb_bend_e4, fu.thumb_rot_e4, p, atan2_e4(v[0] * 3000, v[2] * 3000),
                        fu.rest_count, fu.rot_rel, fu.bias[1][2], fu.thumb_drift_e4, fu.rot_bias,
                        fu.anchors, fu.hbx, fu.dig[2].bz, fu.filt[3].bias]
    for x in out:
        acc = (acc * 31 + x) & 0xFFFFFFF
    if step % 250 == 0 or step == 1499:
        print("S", step, out)
print("HASH", acc)
"""


@pytest.mark.micropython
def test_fusion_is_bit_exact_on_cpython_unix_and_wasm(compiled_lib):
    outs = {}
    for interp in ("cpython", "unix", "wasm"):
        r = run_mp.run_code(SCRIPT, interp, compiled_lib, timeout_s=120)
        assert r.returncode == 0 and "HASH" in r.stdout, f"{interp}:\n{r.stdout}\n{r.stderr}"
        outs[interp] = [ln for ln in r.stdout.splitlines() if ln.startswith(("S ", "HASH"))]
    assert len(outs["cpython"]) == 8
    assert outs["unix"] == outs["cpython"]
    assert outs["wasm"] == outs["cpython"]
