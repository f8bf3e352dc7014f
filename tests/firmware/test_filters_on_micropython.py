"""Filter properties checked on the real MicroPython interpreters.

Hypothesis draws batches of filter inputs on CPython; each batch runs through
the compiled firmware (mpy-cross -march=xtensawin) on the unix port and on the
32-bit WebAssembly port. The outputs must equal CPython's bit for bit, and the
properties (bounded, pinch monotone with 0 below h_low and full from h_high,
moving average of a constant, no drift for zero input) are asserted on the
MicroPython results themselves.
"""

import json

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import run_mp

INTERPS = ["unix", "wasm"]

SCRIPT = """
import json
from glovefw import filters as F
cases = json.load(open('cases.json'))
out = []
for c in cases:
    f = F.CompFilter(c['beta'], c['db'])
    f.reset(c['theta0'])
    th = [f.update(r, dt, a, rel) for r, dt, a, rel in c['steps']]
    m = F.MovingAverage(c['n'], c['theta0'])
    avg = [m.update(x) for x in th]
    const = F.MovingAverage(c['n'], 0)
    cav = [const.update(c['theta0']) for _ in range(2 * c['n'])]
    p = F.Pinch(c['lo'], c['hi'], c['pbeta'])
    stat = [p.static_level(h) for h in c['hs']]
    filt = [p.update(h) for h in c['hs']]
    z = F.CompFilter(c['beta'], 0, F.MODE_GYRO)
    z.reset(c['theta0'])
    for _ in range(50):
        z.update(0, 10000, c['theta0'] + 1000, 32768)
    at = [F.atan2_e4(y, x) for y, x in c['vec']]
    out.append([th, avg, cav, stat, filt, z.theta, at])
print('RESULT' + json.dumps(out))
"""

step = st.tuples(
    st.integers(-65535, 65535), st.integers(0, 30000), st.integers(-1_800_000, 1_800_000), st.integers(0, 32768)
)
case = st.fixed_dictionaries(
    {
        "beta": st.integers(0, 32768),
        "db": st.integers(0, 50),
        "theta0": st.integers(-1_799_999, 1_800_000),
        "steps": st.lists(step, min_size=1, max_size=40),
        "n": st.integers(1, 12),
        "lo": st.integers(0, 2_000_000),
        "hi": st.integers(2_000_001, 3_500_000),
        "pbeta": st.integers(33, 32768),
        "hs": st.lists(st.integers(0, 3_600_000), min_size=1, max_size=30),
        "vec": st.lists(st.tuples(st.integers(-(2**29), 2**29), st.integers(-(2**29), 2**29)), max_size=10),
    }
)


def _run(code, interp, lib, cases):
    res = run_mp.run_code(code, interp, lib, {"cases.json": json.dumps(cases).encode()}, timeout_s=120)
    line = [ln for ln in res.stdout.splitlines() if ln.startswith("RESULT")]
    assert line, f"{interp}: {res.stdout[-2000:]}\n{res.stderr[-2000:]}"
    return json.loads(line[0][6:])


@pytest.mark.micropython
@pytest.mark.parametrize("interp", INTERPS)
@settings(max_examples=3, deadline=None)
@given(batch=st.lists(case, min_size=25, max_size=25))
def test_filters_on_micropython_equal_cpython_and_keep_their_properties(interp, compiled_lib, batch):
    ref = _run(SCRIPT, "cpython", compiled_lib, batch)
    got = _run(SCRIPT, interp, compiled_lib, batch)
    assert got == ref
    for c, (th, _avg, cav, stat, filt, z, at) in zip(batch, got):
        assert all(-1_800_000 < x <= 1_800_000 for x in th)  # bounded (wrapped angle)
        assert cav[c["n"] - 1 :] == [c["theta0"]] * (c["n"] + 1)  # moving average of a constant
        assert z == c["theta0"]  # gyro-only, zero rate: no drift
        assert all(0 <= x <= 10000 for x in filt)
        pairs = sorted(zip(c["hs"], stat))
        assert all(a[1] <= b[1] for a, b in zip(pairs, pairs[1:]))  # monotone in h
        for h, lv in zip(c["hs"], stat):
            if h <= c["lo"]:
                assert lv == 0
            if h >= c["hi"]:
                assert lv == 10000
        assert all(-1_800_000 < a <= 1_800_000 for a in at)
