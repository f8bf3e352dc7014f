# Integer fixed-point filters of the glove (allocation-free in steady state).
#
# On the ESP32 every float result is a heap object, so the per-loop maths is
# all small ints (|x| < 2**30 on a 32-bit MicroPython). Units:
#   angles      1e-4 deg ("e4"), e.g. 90 deg = 900000
#   gyro rates  JY61P raw LSB (2000/32768 deg/s per LSB)
#   weights     Q15 (32768 = 1.0); sin/cos Q14 (16384 = 1.0)
#   pinch       0..10000 (10000 = full pinch)
# Every function gives the same bits on CPython, the unix port and the
# WebAssembly port (integer ops with floor semantics only).
# The equations are documented in firmware/README.md.

from glovefw.compat import const

ONE_Q15 = const(32768)
ONE_Q14 = const(16384)
DEG_E4 = const(10000)
_HALF_TURN = const(1800000)
_FULL_TURN = const(3600000)
_QUARTER = const(900000)
_NORM_HI = const(0x8000000)  # 2**27: CORDIC input magnitude bound
_NORM_LO = const(0x1000000)  # 2**24: inputs are scaled up to at least this
_CORDIC_N = const(18)
_KINV_Q28 = const(163008219)  # 2**28 / prod(sqrt(1 + 2**-2i)), i < 18

# atan(2**-i) in 1e-4 deg, i = 0.._CORDIC_N-1
_ATAN = (450000, 265651, 140362, 71250, 35763, 17899, 8952, 4476, 2238, 1119, 560, 280, 140, 70, 35, 17, 9, 4)

# Gyro LSB * microsecond -> 1e-4 deg: 2000/32768 deg/s * 1e-6 * 1e4 = 5/8192.
_G_NUM = const(5)
_G_SHIFT = const(13)
_G_MASK = const(8191)
_DT_CHUNK_US = const(16000)  # |rate| <= 65535 and dt <= 16000 keep rate*dt < 2**30
_RATE_MAX = const(65535)

MODE_ADAPTIVE = const(0)
MODE_FIXED = const(1)
MODE_GYRO = const(2)
MODE_ACC = const(3)


def atan2_e4(y, x):
    """atan2(y, x) in 1e-4 deg, (-1800000, 1800000], by integer CORDIC.

    Any int inputs (they are rescaled); error below 0.001 deg.
    """
    if x == 0 and y == 0:
        return 0
    ax = x if x >= 0 else -x
    ay = y if y >= 0 else -y
    m = ax if ax > ay else ay
    while m >= _NORM_HI:
        x >>= 1
        y >>= 1
        m >>= 1
    while m < _NORM_LO:
        x <<= 1
        y <<= 1
        m <<= 1
    ang = 0
    if x < 0:
        if y >= 0:
            x, y = y, -x
            ang = _QUARTER
        else:
            x, y = -y, x
            ang = -_QUARTER
    tab = _ATAN
    for i in range(_CORDIC_N):
        if y > 0:
            x, y = x + (y >> i), y - (x >> i)
            ang += tab[i]
        else:
            x, y = x - (y >> i), y + (x >> i)
            ang -= tab[i]
    if ang > _HALF_TURN:
        ang -= _FULL_TURN
    elif ang <= -_HALF_TURN:
        ang += _FULL_TURN
    return ang


def sincos_q14(angle_e4, out):
    """out[0] = cos, out[1] = sin of angle (1e-4 deg) in Q14; no allocation."""
    a = wrap_e4(angle_e4)
    neg = False
    if a > _QUARTER:
        a -= _HALF_TURN
        neg = True
    elif a < -_QUARTER:
        a += _HALF_TURN
        neg = True
    x = _KINV_Q28  # Q28 inside (|x|, |y| < 2**29), Q14 out
    y = 0
    tab = _ATAN
    for i in range(_CORDIC_N):
        if a >= 0:
            x, y = x - (y >> i), y + (x >> i)
            a -= tab[i]
        else:
            x, y = x + (y >> i), y - (x >> i)
            a += tab[i]
    x = (x + 8192) >> 14
    y = (y + 8192) >> 14
    if neg:
        x = -x
        y = -y
    out[0] = x
    out[1] = y


def wrap_e4(a):
    """Wrap an angle in 1e-4 deg into (-180, 180] deg."""
    while a > _HALF_TURN:
        a -= _FULL_TURN
    while a <= -_HALF_TURN:
        a += _FULL_TURN
    return a


def mul_q15(w, v):
    """round(w * v / 32768) for 0 <= w <= 32768 and |v| < 2**25, exact, small ints only."""
    hi = v >> 10
    lo = v & 1023
    p = w * hi
    return (p >> 5) + (((p & 31) << 10) + w * lo + 16384 >> 15)


def ramp_q15(x, lo, hi):
    """1.0 (Q15) for x <= lo, 0 for x >= hi, linear between (lo < hi, hi - lo < 32768)."""
    if x <= lo:
        return ONE_Q15
    if x >= hi:
        return 0
    span = hi - lo
    # shift so (hi - x) * 32768 stays a small int
    d = hi - x
    while span >= 32768:
        span >>= 1
        d >>= 1
    if span <= 0:
        return 0
    return (d << 15) // span


class GyroIntegrator:
    """Integrates a rate (gyro LSB / 2**frac_bits) over dt (us) into 1e-4 deg, exactly.

    The sub-unit remainder is carried to the next step, so a constant rate
    integrates without rounding bias over any duration. |rate| <= 65535 for
    frac_bits 0; with frac_bits 6 (bias estimates) |rate| <= 65535 as well.
    """

    def __init__(self, frac_bits=0):
        self.carry = 0  # in units of 2**-(13 + frac_bits) of 1e-4 deg
        self.shift = _G_SHIFT + frac_bits
        self.mask = (1 << self.shift) - 1

    def step(self, rate, dt_us):
        """Angle increment in 1e-4 deg for `rate` during `dt_us` us."""
        if rate > _RATE_MAX:
            rate = _RATE_MAX
        elif rate < -_RATE_MAX:
            rate = -_RATE_MAX
        d = 0
        c = self.carry
        sh = self.shift
        m = self.mask
        while dt_us > 0:
            dt = dt_us if dt_us < _DT_CHUNK_US else _DT_CHUNK_US
            dt_us -= dt
            a = rate * dt
            r = (a & m) * _G_NUM + c
            d += (a >> sh) * _G_NUM + (r >> sh)
            c = r & m
        self.carry = c
        return d

    def reset(self):
        self.carry = 0


_BIAS_MAX_Q6 = const(20972)  # 20 deg/s in 1/64 LSB


class CompFilter:
    """theta = theta + d_theta_gyro + beta * (theta_acc - theta), in 1e-4 deg.

    beta (Q15) is this step's accelerometer weight: beta_max (set by the caller
    every step from dt and the time constant, beta = dt / tau) times the
    reliability (Q15) of the accelerometer angle. theta_acc is the angle at
    the previous sample (the caller compensates it with the rate history, so it
    lags one sample); it is compared with the estimate of that sample.
    Adaptive mode keeps an online estimate of the rate bias (1/64 LSB) fed by
    the accelerometer corrections (bias_k_q16 = 0 or learn = False: off).
    Other modes (the benchmark's reference modes): fixed beta_max, gyro only
    (beta 0), accelerometer only (beta 1); they keep no bias estimate.
    """

    def __init__(self, beta_max_q15, deadband_lsb=0, mode=MODE_ADAPTIVE, bias_k_q16=0):
        self.theta = 0
        self.beta_max = beta_max_q15
        self.deadband = deadband_lsb
        self.mode = mode
        self.beta = 0
        self.bias_k = bias_k_q16
        self.learn = True
        self.bias = 0  # rate bias estimate, 1/64 LSB
        self.bias_carry = 0
        self.gyro = GyroIntegrator()
        self.bint = GyroIntegrator(6)
        self.half = GyroIntegrator(1)  # trapezoid correction: half the rate change over the step
        self.w_prev = 0
        self.moving = False  # the previous rate was outside the deadband

    def update(self, rate, dt_us, theta_acc, reliability_q15):
        db = self.deadband
        b = self.bias
        th0 = self.theta
        r0 = rate - (b >> 6)
        if -db <= r0 <= db:
            pred = th0
            self.moving = False
        else:
            # trapezoid rule (w_k + w_k-1)/2 * dt = rectangle - (w_k - w_k-1) * dt/2: the
            # rectangle alone runs half a step ahead (2.5 deg at 500 deg/s and 100 Hz)
            pred = th0 + self.gyro.step(rate, dt_us) - self.bint.step(b, dt_us)
            if self.moving:
                pred -= self.half.step(rate - self.w_prev, dt_us)
            self.moving = True
        self.w_prev = rate
        mode = self.mode
        if mode == MODE_ADAPTIVE:
            beta = mul_q15(reliability_q15, self.beta_max)
        elif mode == MODE_FIXED:
            beta = self.beta_max
        elif mode == MODE_GYRO:
            beta = 0
        else:
            beta = ONE_Q15
        self.beta = beta
        corr = mul_q15(beta, wrap_e4(theta_acc - th0))
        th = wrap_e4(pred + corr)
        self.theta = th
        if self.learn and self.bias_k > 0 and mode == MODE_ADAPTIVE:
            # integral term: the bias absorbs corrections with time constant T_i (PI filter);
            # corr already carries the reliability, so unreliable samples teach little
            c = corr if -65535 <= corr <= 65535 else (65535 if corr > 0 else -65535)  # keeps x a small int
            x = c * self.bias_k + self.bias_carry
            self.bias_carry = x & 0xFFFF
            b -= x >> 16
            if b > _BIAS_MAX_Q6:
                b = _BIAS_MAX_Q6
            elif b < -_BIAS_MAX_Q6:
                b = -_BIAS_MAX_Q6
            self.bias = b
        return th

    def reset(self, theta=0):
        self.theta = theta
        self.bias = 0
        self.bias_carry = 0
        self.gyro.reset()
        self.bint.reset()
        self.half.reset()
        self.moving = False


class PerTime:
    """A rate per microsecond as an integer multiplier: value(dt_us) = (dt_us * k) >> shift.

    Built outside the loop from a float `per_us` (e.g. Q15 weight per us = 32768 / tau_us);
    dt_us is clamped to `dt_max_us` and k kept below 2**13 so the product stays a small int.
    """

    def __init__(self, per_us, dt_max_us=131071):
        self.dt_max = dt_max_us
        sh = 0
        k = per_us
        while k > 0 and k * 2 < 8192 and sh < 40:
            k *= 2
            sh += 1
        self.k = int(k + 0.5) if per_us > 0 else 0
        self.shift = sh
        if self.k >= 8192:  # a very large rate: shorten the dt range instead of overflowing
            self.dt_max = (1 << 30) // self.k

    def value(self, dt_us):
        if dt_us > self.dt_max:
            dt_us = self.dt_max
        elif dt_us < 0:
            dt_us = 0
        return (dt_us * self.k) >> self.shift


class MovingAverage:
    """Mean of the last n samples (ints), rounded half up; preallocated ring."""

    def __init__(self, n, initial=0):
        if n < 1:
            n = 1
        self.n = n
        self.buf = [initial] * n
        self.sum = initial * n
        self.i = 0

    def update(self, x):
        i = self.i
        buf = self.buf
        self.sum += x - buf[i]
        buf[i] = x
        i += 1
        if i >= self.n:
            i = 0
        self.i = i
        n = self.n
        return (self.sum * 2 + n) // (2 * n)

    def reset(self, value=0):
        buf = self.buf
        for i in range(self.n):
            buf[i] = value
        self.sum = value * self.n
        self.i = 0


PINCH_FULL = const(10000)


class Pinch:
    """Hall reading (uV) -> pinch level 0..10000.

    h below h_low: 0. h at or beyond h_high: 10000 (contact). Between: the
    linear interpolation (h - h_low) / (h_high - h_low), low-pass filtered
    with weight beta (Q15) per step. Works for either magnet polarity
    (h_high < h_low means the reading falls as the magnet approaches).
    """

    def __init__(self, h_low_uv, h_high_uv, beta_q15):
        self.level = 0
        self.raw_level = 0
        self.beta = beta_q15
        self.set_thresholds(h_low_uv, h_high_uv)

    def set_thresholds(self, h_low_uv, h_high_uv):
        sign = 1 if h_high_uv >= h_low_uv else -1
        span = (h_high_uv - h_low_uv) * sign
        shift = 0
        while (span >> shift) >= 100000:
            shift += 1
        self.h_low = h_low_uv
        self.h_high = h_high_uv
        self.sign = sign
        self.shift = shift
        self.span = span >> shift
        if self.span < 1:
            self.span = 1

    def static_level(self, h_uv):
        """The unfiltered interpolated level for a reading (0..10000)."""
        d = (h_uv - self.h_low) * self.sign
        if d <= 0:
            return 0
        d >>= self.shift
        span = self.span
        if d >= span:
            return PINCH_FULL
        return (d * PINCH_FULL + (span >> 1)) // span

    def update(self, h_uv):
        lv = self.static_level(h_uv)
        self.raw_level = lv
        if lv <= 0 or lv >= PINCH_FULL:
            self.level = lv
            return lv
        cur = self.level
        cur += mul_q15(self.beta, lv - cur)
        if cur < 0:
            cur = 0
        elif cur > PINCH_FULL:
            cur = PINCH_FULL
        self.level = cur
        return cur
