"""Property tests of the glove's fixed-point filters (CPython, hypothesis + numpy).

The same code runs on the glove; tests/firmware/mp/test_filters.py repeats the
deterministic checks on the MicroPython ports, and test_fixedpoint_exact.py
proves the three interpreters give identical bits.
"""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from glovefw import filters as F
from glovefw.defaults import DEFAULTS
from glovefw.fusion import Fusion

ANGLE = st.integers(-1_799_999, 1_800_000)  # 1e-4 deg
RATE = st.integers(-65535, 65535)  # gyro LSB
DT = st.integers(0, 50_000)  # us
Q15 = st.integers(0, 32768)

# Stated in firmware/README.md ("Fixed point vs float64"): the firmware's bend
# stays within this of a float64 implementation of the same equations over a
# 10-minute run with JY61P-class noise and fast-motion bursts.
FIXED_VS_FLOAT_BOUND_DEG = 0.05


@given(st.integers(-(2**40), 2**40), st.integers(-(2**40), 2**40))
def test_atan2_is_within_a_thousandth_of_a_degree_of_math_atan2(y, x):
    if x == 0 and y == 0:
        assert F.atan2_e4(0, 0) == 0
        return
    got = F.atan2_e4(y, x) / 1e4
    ref = math.degrees(math.atan2(y, x))
    d = abs(got - ref) % 360
    assert min(d, 360 - d) < 0.001
    assert -180 < got <= 180


@given(st.integers(0, 32768), st.integers(-(2**25) + 1, 2**25 - 1))
def test_mul_q15_is_exact_round_half_up(w, v):
    assert F.mul_q15(w, v) == (w * v + 16384) >> 15


@given(st.lists(st.tuples(RATE, DT), min_size=1, max_size=200))
def test_gyro_integration_has_no_rounding_drift(steps):
    g = F.GyroIntegrator()
    total = sum(g.step(r, dt) for r, dt in steps)
    exact = sum(r * dt for r, dt in steps) * 5  # in 1/8192 of 1e-4 deg
    assert total == exact // 8192  # floor of the exact sum: the carry loses nothing


@given(
    ANGLE, st.lists(st.tuples(st.integers(-900_000, 900_000), st.integers(-2000, 2000), Q15), min_size=1, max_size=300)
)
def test_comp_filter_output_is_bounded_for_bounded_input(theta0, steps):
    beta_max = 655
    f = F.CompFilter(beta_max, 0)
    f.reset(theta0)
    for acc, rate, rel in steps:
        th = f.update(rate, 10_000, acc, rel)
        assert -1_800_000 < th <= 1_800_000


@given(st.integers(-900_000, 900_000), st.integers(-900_000, 900_000))
def test_comp_filter_at_rest_converges_to_the_accelerometer_angle(theta0, acc):
    f = F.CompFilter(655, 8)
    f.reset(theta0)
    for _ in range(2500):  # 25 s at 100 Hz; time constant 0.5 s
        f.update(5, 10_000, acc, 32768)  # gyro reads bias inside the deadband
    assert abs(f.theta - acc) <= 30  # 0.003 deg


@given(ANGLE, st.integers(0, 32768), ANGLE, st.integers(1, 2000))
def test_zero_gyro_with_untrusted_accelerometer_gives_no_drift(theta0, beta_max, acc, n):
    f = F.CompFilter(beta_max, 0)
    f.reset(theta0)
    for _ in range(n):
        f.update(0, 10_000, acc, 0)
    assert f.theta == theta0


@given(st.integers(1, 32), st.integers(-3_600_000, 3_600_000), st.integers(-3_600_000, 3_600_000))
def test_moving_average_of_a_constant_is_that_constant(n, start, c):
    m = F.MovingAverage(n, start)
    out = [m.update(c) for _ in range(2 * n)]
    assert out[n - 1 :] == [c] * (n + 1)


@given(st.integers(1, 32), st.lists(st.integers(-3_600_000, 3_600_000), min_size=1, max_size=100))
def test_moving_average_stays_within_the_window_range(n, xs):
    m = F.MovingAverage(n, xs[0])
    hist = [xs[0]] * n
    for x in xs:
        hist = hist[1:] + [x]
        y = m.update(x)
        assert min(hist) <= y <= max(hist)


PINCH = st.tuples(st.integers(0, 3_500_000), st.integers(1000, 3_000_000))


@given(PINCH, st.integers(0, 3_600_000), st.integers(0, 3_600_000))
def test_pinch_level_is_monotone_in_h(lh, h1, h2):
    lo, span = lh
    p = F.Pinch(lo, lo + span, 32768)
    a, b = sorted((h1, h2))
    assert p.static_level(a) <= p.static_level(b)


@given(PINCH, st.integers(0, 3_600_000))
def test_pinch_is_zero_below_h_low_and_full_from_h_high(lh, h):
    lo, span = lh
    hi = lo + span
    p = F.Pinch(lo, hi, 32768)
    lv = p.static_level(h)
    assert 0 <= lv <= 10000
    if h <= lo:
        assert lv == 0
    if h >= hi:
        assert lv == 10000
    assert p.static_level(hi) == 10000 and p.static_level(lo) == 0


@given(PINCH, st.integers(0, 3_600_000), st.integers(1, 5000))
def test_pinch_level_is_continuous(lh, h, dh):
    lo, span = lh
    p = F.Pinch(lo, lo + span, 32768)
    step = abs(p.static_level(h + dh) - p.static_level(h))
    # Lipschitz: the jump is at most the interpolation slope times dh (+ rounding)
    assert step <= math.ceil(dh * 10000 / span * (1 + 2**-10)) + 2


@given(PINCH, st.integers(33, 32768), st.lists(st.integers(0, 3_600_000), min_size=1, max_size=200))
def test_filtered_pinch_is_bounded_and_settles_on_the_static_level(lh, beta, hs):
    # beta >= 33 = the smallest hall.lowpass_beta the config accepts (0.001)
    lo, span = lh
    p = F.Pinch(lo, lo + span, beta)
    for h in hs:
        assert 0 <= p.update(h) <= 10000
    for _ in range(12 * 32768 // beta):  # 12 time constants
        p.update(hs[-1])
    # settles to within the rounding dead zone of the Q15 low-pass
    assert abs(p.level - p.static_level(hs[-1])) <= 32768 // (2 * beta) + 1


# -- fixed point vs a float64 reference over a 10-minute run --------------------


class _Imu:
    def __init__(self):
        self.v = [0, 0, 0, 0, 0, 0]
        self.ok = True


def _ten_minute_inputs(seed: int, hz: int = 100, minutes: float = 10.0):
    """Hand + index raw int16 streams: slow and fast flexion bursts, tilting hand, noise, bias."""
    rng = np.random.default_rng(seed)
    n = int(minutes * 60 * hz)
    t = np.arange(n) / hz
    theta = 45 + 40 * np.sin(2 * np.pi * t / 7.0) * np.sin(2 * np.pi * t / 53.0)
    burst = np.sin(2 * np.pi * t / 30.0) > 0.7  # fast clench episodes
    theta = theta + burst * 30 * np.sin(2 * np.pi * t / 0.5)
    pitch = 25 * np.sin(2 * np.pi * t / 41.0)
    roll = 50 * np.sin(2 * np.pi * t / 97.0)
    dtheta = np.gradient(theta, 1 / hz)
    dpitch = np.gradient(pitch, 1 / hz)
    ddtheta = np.gradient(dtheta, 1 / hz)

    def grav(p_deg, r_deg):
        p, r = np.radians(p_deg), np.radians(r_deg)
        # body-frame gravity reading (g) for R = Ry(p) Rx(r)... seen from the body
        return np.stack([-np.sin(p) * np.cos(r), np.sin(r), np.cos(p) * np.cos(r)], axis=1)

    acc_h = grav(pitch, roll)
    acc_t = np.empty_like(acc_h)
    c, s = np.cos(np.radians(theta)), np.sin(np.radians(theta))
    acc_t[:, 0] = c * acc_h[:, 0] - s * acc_h[:, 2]
    acc_t[:, 1] = acc_h[:, 1]
    acc_t[:, 2] = s * acc_h[:, 0] + c * acc_h[:, 2]
    # fingertip linear acceleration of an IMU 6 cm out along x from the flexion axis: the
    # specific force gains -r w^2 on x (centripetal) and -r a on z (tangential)
    r_m = 0.06
    acc_t[:, 0] -= r_m * np.radians(dtheta) ** 2 / 9.80665
    acc_t[:, 2] -= r_m * np.radians(ddtheta) / 9.80665
    lsb_g, lsb_dps = 2048.0, 32768 / 2000
    raw = {}
    for name, acc, gy in (("hand", acc_h, dpitch), ("tip", acc_t, dpitch + dtheta)):
        a = acc * lsb_g + rng.normal(0, 0.004 * lsb_g, acc.shape) + rng.normal(0, 0.01 * lsb_g, 3)
        g = np.zeros((n, 3))
        g[:, 1] = gy * lsb_dps
        g += rng.normal(0, 0.08 * lsb_dps, g.shape) + rng.normal(0, 0.5 * lsb_dps, 3)
        raw[name] = np.clip(np.rint(np.hstack([a, g])), -32768, 32767).astype(np.int64)
    return raw, theta, burst


def _ramp(x, lo, hi):
    return np.clip((hi - x) / (hi - lo), 0.0, 1.0)


def _float_reference(raw, cfg, hz):
    """float64 implementation of fusion.py's finger equations (same thresholds, no fixed point):
    lever-arm compensation of the previous sample, the weight dt / tau, trapezoid gyro, PI bias.
    The start-up weights and the hinge accelerometer-bias learning are off in this comparison."""
    h, t = raw["hand"].astype(float), raw["tip"].astype(float)
    n = len(h)
    dt = 1.0 / hz
    lsb_g, lsb_dps = 1024.0, 32768 / 2000  # the firmware halves the accelerometer words
    hx, hz_, tx, ty, tz = (np.floor(v / 2) for v in (h[:, 0], h[:, 2], t[:, 0], t[:, 1], t[:, 2]))
    hy = np.floor(h[:, 1] / 2)
    rate_raw = t[:, 4] - h[:, 4]
    r_m, h_m = cfg["imu_distance_m"][1], cfg["imu_height_m"][1]
    rad = math.pi / 180 / lsb_dps  # rad/s per LSB
    w2 = (rate_raw * rad) ** 2
    # central difference around each sample (the firmware's one-sample-late correction)
    al = np.zeros(n)
    al[1:-1] = (rate_raw[2:] - rate_raw[:-2]) * rad / (2 * dt)
    k = lsb_g / 9.80665
    xc = np.clip(tx + k * r_m * w2 - k * h_m * al, -16384, 16384)
    zc = np.clip(tz + k * h_m * w2 + k * r_m * al, -16384, 16384)
    acc = np.degrees(np.arctan2(hx * zc - hz_ * xc, hx * xc + hz_ * zc))

    def mag_rel(x, y, z):
        m2 = (np.floor(x / 4) ** 2 + np.floor(y / 4) ** 2 + np.floor(z / 4) ** 2) / 256.0**2
        d = np.abs(m2 - 1)
        return _ramp(d, (1 + cfg["acc_mag_tol_low_g"]) ** 2 - 1, (1 + cfg["acc_mag_tol_high_g"]) ** 2 - 1)

    proj = (np.floor(hx / 4) ** 2 + np.floor(hz_ / 4) ** 2) / 256.0**2
    hg = h[:, 3:6]
    hand = np.minimum.reduce(
        [
            mag_rel(hx, hy, hz_),
            _ramp(np.abs(hg).max(axis=1), cfg["hand_rate_low_dps"] * lsb_dps, cfg["hand_rate_high_dps"] * lsb_dps),
            _ramp(
                np.abs(np.diff(hg, axis=0, prepend=np.zeros((1, 3)))).max(axis=1),
                cfg["hand_accel_low_dps2"] * lsb_dps * dt,
                cfg["hand_accel_high_dps2"] * lsb_dps * dt,
            ),
        ]
    )
    dw = np.zeros(n)
    dw[1:-1] = np.abs(rate_raw[2:] - rate_raw[:-2])
    tip1 = np.minimum(  # the first corrected sample has no rate change yet
        mag_rel(xc, ty, zc), _ramp(np.abs(rate_raw), cfg["rate_low_dps"] * lsb_dps, cfg["rate_high_dps"] * lsb_dps)
    )
    tip = np.minimum(
        tip1, _ramp(dw, cfg["rate_accel_low_dps2"] * lsb_dps * 2 * dt, cfg["rate_accel_high_dps2"] * lsb_dps * 2 * dt)
    )
    proj_rel = 1 - _ramp(proj, cfg["proj_low_g"] ** 2, cfg["proj_high_g"] ** 2)
    beta_max = dt / cfg["time_constant_s"]
    theta = np.empty(n)
    th = math.degrees(math.atan2(hx[0] * tz[0] - hz_[0] * tx[0], hx[0] * tx[0] + hz_[0] * tz[0]))  # starts the filter
    theta[0] = th
    bias = 0.0  # deg/s, the online estimate
    ti = cfg["bias_time_constant_s"]
    db = round(cfg["gyro_deadband_dps"] * lsb_dps)
    moving = False
    for i in range(1, n):
        j = i - 1  # the accelerometer sample this step corrects with
        r = min(tip[j] if i > 1 else tip1[j], hand[i])
        r = min(max(r, cfg["acc_weight_floor"]), proj_rel[j])
        w = rate_raw[i]
        if abs(w - math.floor(bias * lsb_dps)) > db:
            wp = w if not moving else (w + rate_raw[i - 1]) / 2  # trapezoid
            pred = th + (wp / lsb_dps - bias) * dt
            moving = True
        else:
            pred = th
            moving = False
        e = (acc[j] - th + 180) % 360 - 180
        corr = beta_max * r * e
        th = pred + corr
        if ti > 0:
            bias -= corr / ti
        theta[i] = th
    return theta


def test_fixed_point_stays_within_the_stated_bound_of_float64_over_ten_minutes():
    hz = 100
    cfg = dict(DEFAULTS["fusion"])
    # the rest calibration (integer averaging of raw gyro words, no maths to compare)
    # is off here: the reference models the complementary filter only
    cfg["rest_s"] = 0.0
    cfg["startup_s"] = 0.0
    cfg["acc_bias_time_constant_s"] = 0.0
    cfg["imu_distance_m"] = [0.0, 0.06, 0.06, 0.06, 0.06]  # the synthetic tip sits 6 cm out
    cfg["imu_height_m"] = [0.0] * 5
    raw, truth, burst = _ten_minute_inputs(seed=7, hz=hz)
    ref = _float_reference(raw, cfg, hz)
    fu = Fusion(cfg, hz)
    imus = [_Imu() for _ in range(6)]
    for i in (1, 3, 4, 5):
        imus[i].ok = False  # only hand and index: the other fingers run the same code
    hand, tip = raw["hand"].tolist(), raw["tip"].tolist()
    out = np.empty(len(hand))
    dt = 1_000_000 // hz
    for i in range(len(hand)):
        imus[0].v = hand[i]
        imus[2].v = tip[i]
        fu.update(imus, dt)
        out[i] = fu.bend_e4[0] / 1e4
    err = np.abs(out - ref)
    print(f"fixed vs float64: max {err.max():.5f} deg, rms {np.sqrt(np.mean(err**2)):.5f} deg")
    assert err.max() < FIXED_VS_FLOAT_BOUND_DEG, f"max {err.max():.4f} deg at sample {err.argmax()}"
    # and the run is meaningful: the filter tracks the true bend, the 2 Hz bursts included
    assert np.sqrt(np.mean((out[200:] - truth[200:]) ** 2)) < 3.0  # no gyro-bias zeroing in this run


@settings(max_examples=20)
@given(st.integers(-300, 300), st.integers(-900_000, 900_000))
def test_adaptive_filter_learns_a_constant_gyro_bias_and_settles_on_the_accelerometer(bias_lsb, acc):
    cfg = dict(DEFAULTS["fusion"])
    fu = Fusion(cfg)
    f = F.CompFilter(fu.beta_pt.value(10_000), fu.deadband, F.MODE_ADAPTIVE, fu.bias_k)
    for _ in range(8000):  # 80 s at 100 Hz, the glove held still
        f.update(bias_lsb, 10_000, acc, 32768)
    assert abs(f.theta - acc) <= 100  # 0.01 deg
    # what the deadband does not absorb, the estimate does (to 1 LSB = 0.06 deg/s)
    assert abs(bias_lsb - f.bias / 64) <= fu.deadband + 1
