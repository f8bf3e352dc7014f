# Fixed-point filters on every interpreter: CORDIC accuracy, exact gyro
# integration, complementary filter behaviour, moving average, pinch map, and
# that none of them allocates.
import math

import mptest
from glovefw import filters as F


def test_atan2_matches_math_within_a_thousandth_of_a_degree():
    worst = 0
    for k in range(-179, 181, 7):
        for r in (3, 1000, 30000, 200000000):
            a = math.radians(k + 0.37)
            y = int(r * math.sin(a))
            x = int(r * math.cos(a))
            if x == 0 and y == 0:
                continue
            ref = math.degrees(math.atan2(y, x)) * 1e4
            d = abs(F.atan2_e4(y, x) - ref)
            d = min(d, 3600000 - d)
            if r >= 1000 and d > worst:
                worst = d
    assert worst < 10, worst  # 1e-4 deg units


def test_sincos_q14_within_two_lsb():
    sc = [0, 0]
    for k in range(-180, 181, 5):
        F.sincos_q14(k * 10000, sc)
        assert abs(sc[0] - 16384 * math.cos(math.radians(k))) <= 2
        assert abs(sc[1] - 16384 * math.sin(math.radians(k))) <= 2


def test_gyro_integration_is_exact_over_many_steps():
    g = F.GyroIntegrator()
    total = 0
    for _ in range(6000):
        total += g.step(3, 9999)  # 3 LSB for 9999 us, 6000 times
    # exact: 3 * 9999 * 6000 * 5 / 8192 = 109,878.0...
    assert total == (3 * 9999 * 6000 * 5) // 8192


def test_gyro_integration_handles_long_dt_and_negative_rates():
    g = F.GyroIntegrator()
    assert g.step(-65535, 100000) + g.step(65535, 100000) in (-1, 0)


def test_zero_rate_gives_no_drift():
    f = F.CompFilter(655, 0, F.MODE_GYRO)
    for _ in range(1000):
        f.update(0, 10000, 123456, 32768)
    assert f.theta == 0


def test_comp_filter_at_rest_converges_to_accelerometer_angle():
    f = F.CompFilter(655, 8)
    for _ in range(2000):
        f.update(2, 10000, 452000, 32768)  # rate inside the deadband
    assert abs(f.theta - 452000) <= 30


def test_comp_filter_with_no_trust_follows_the_gyro_only():
    f = F.CompFilter(655, 0)
    for _ in range(100):
        f.update(1638, 10000, -900000, 0)  # ~100 deg/s, accelerometer ignored
    assert abs(f.theta - 100 * 1638 * 10000 * 5 // 8192) <= 1


def test_moving_average_of_a_constant_is_that_constant():
    for n in (1, 2, 6, 7):
        m = F.MovingAverage(n)
        for _ in range(3 * n):
            out = m.update(-12345)
        assert out == -12345


def test_pinch_static_map():
    p = F.Pinch(1700000, 1900000, 32768)
    assert p.static_level(1600000) == 0
    assert p.static_level(1700000) == 0
    assert p.static_level(1800000) == 5000
    assert p.static_level(1900000) == 10000
    assert p.static_level(2500000) == 10000
    q = F.Pinch(1700000, 1500000, 32768)  # reversed magnet polarity
    assert q.static_level(1800000) == 0 and q.static_level(1600000) == 5000 and q.static_level(1400000) == 10000


def test_filters_allocate_nothing():
    f = F.CompFilter(655, 8)
    m = F.MovingAverage(6)
    p = F.Pinch(1700000, 1900000, 9830)
    sc = [0, 0]
    s = [0]

    def work():
        th = f.update(-500, 10000, F.atan2_e4(-120000, 7777777), 20000)
        s[0] = m.update(th) + p.update(1750000)
        F.sincos_q14(th, sc)

    for _ in range(5):
        work()
        mptest.assert_no_alloc(work)


def test_adaptive_filter_learns_a_gyro_bias_at_rest():
    f = F.CompFilter(655, 8, F.MODE_ADAPTIVE, 687)  # beta 0.02, bias time constant 10 s
    for _ in range(6000):
        f.update(100, 10000, 250000, 32768)  # 6 deg/s bias, 25 deg tilt, held still
    assert abs(f.theta - 250000) <= 100
    assert abs(f.bias - 100 * 64) <= 9 * 64
    fixed = F.CompFilter(655, 8, F.MODE_FIXED, 687)
    for _ in range(6000):
        fixed.update(100, 10000, 250000, 32768)
    assert fixed.bias == 0 and fixed.theta - 250000 > 10000  # the plain filter keeps a steady offset


def test_isqrt_is_the_integer_square_root_and_allocates_nothing():
    from glovefw.fusion import isqrt

    for n in list(range(0, 300)) + [2**20 - 1, 2**20, 536870911, 999999999, 2**30 - 1]:
        r = isqrt(n)
        assert r * r <= n < (r + 1) * (r + 1), (n, r)
    assert isqrt(-5) == 0
    box = [0]

    def f():
        box[0] = isqrt(536870000)

    mptest.assert_no_alloc(f)
    assert box[0] == 23170
