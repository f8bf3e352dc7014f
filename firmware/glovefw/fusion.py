# Hand pose from six IMUs: four finger bends, thumb bend and thumb rotation.
#
# Every IMU is mounted with x distal (towards the fingertip), z dorsal (out
# of the back of the hand) and y = z cross x, so with a flat hand all frames
# agree. A finger is a hinge about its y axis: R_tip = R_hand * R_y(theta).
# Bends are RELATIVE to the back-of-hand IMU, so moving the whole hand does
# not change them:
#   gyro:  d theta/dt = w_tip.y - w_hand.y                (exact for a hinge)
#   acc:   theta_acc  = atan2(h.x*t.z - h.z*t.x, h.x*t.x + h.z*t.z)
#          (the gravity projections on the x-z plane of hand h and tip t), after
#          removing the fingertip's own acceleration: an IMU at (r, h) from the
#          flexion axis (x distal, z dorsal) feels (h*a - r*w^2, 0, -r*a - h*w^2)
#          for a flexion rate w and angular acceleration a. a needs the rates on
#          both sides of a sample, so the accelerometer corrects the previous
#          sample's estimate (one sample late; the gyro carries the present).
# Thumb: R_thumb = R_hand * R_z(rot) * R_y(bend), with cross-axis correction:
#   d bend/dt = w_thumb.y - (R_z(rot)^T w_hand).y
#   d rot/dt  = (R_y(bend) w_thumb).z - w_hand.z
#   theta_acc from the hand vector rotated by R_z(rot)^T.
#   Gravity fixes the rotation only when the hand is tilted; otherwise it is
#   re-anchored whenever the Hall sensor confirms a pinch (the calibrated pinch
#   rotation) or the glove rests flat (rotation 0), and the anchors' errors
#   teach the rotation rate its bias. thumb_drift_e4 bounds the drift since.
# Every time constant and window is in seconds: 100 Hz and 200 Hz behave alike.
# Rest calibration: whenever every IMU is still for fusion.rest_s, each IMU's
# gyro bias is re-measured (no ZERO needed for a drift-free gyro).
# All integer fixed point (see filters.py for units); README has the details.

from glovefw.compat import const
from glovefw import filters as F

HAND = const(0)
THUMB = const(1)
N_IMU = const(6)
N_FINGER = const(4)  # index, middle, ring, little = IMUs 2..5
_ACC1G_SQ = const(65536)  # 256**2: acc magnitude test in 1/256 g
_ZERO_MAX = const(256)
_MA_MAX = const(64)
_ACC_MAX = const(16384)  # 16 g in the halved accelerometer unit (1024 LSB/g)
_DW_MAX = const(65535)
_AGE_MAX = const(0x20000000)  # us; ages saturate (~9 min)
_PINCH_FULL = const(10000)
_ROT_BIAS_MAX = const(20972)  # 20 deg/s in 1/64 LSB
_ABIAS_MAX = const(13107)  # 0.05 g in Q8 of the 1024/g unit: learnt accelerometer biases
_LEARN_MIN_US = const(2000000)  # pinch-to-pinch time below which the anchor error teaches no bias
_LSB_PER_DPS = 32768 / 2000
_RAD_PER_LSB_S = 3.141592653589793 / 180 / _LSB_PER_DPS  # rad/s per gyro LSB
_ACC_PER_MS2 = 1024 / 9.80665  # halved accelerometer LSB per m/s^2


def isqrt(n):
    """floor(sqrt(n)) for 0 <= n < 2**30, small ints only."""
    if n <= 0:
        return 0
    x = 1
    m = n
    while m > 0:
        m >>= 2
        x <<= 1
    while True:
        y = (x + n // x) >> 1
        if y >= x:
            return x
        x = y


def _q15(x):
    x = int(x * 32768 + 0.5)
    return 0 if x < 0 else (32768 if x > 32768 else x)


def _kshift(c):
    """c (float >= 0) as (k, shift) with 512 <= k < 1024 (or 0): x*c ~ (x*k) >> shift."""
    if c <= 0:
        return 0, 0
    sh = 0
    while c < 512 and sh < 60:
        c *= 2
        sh += 1
    return int(c + 0.5) if c < 1023.5 else 1023, sh


def _abs(x):
    return x if x >= 0 else -x


def _shr(x, s):
    """x >> s rounded half up (s >= 0)."""
    return (x + (1 << s >> 1)) >> s


def _clamp(x, lim):
    return lim if x > lim else (-lim if x < -lim else x)


class _Digit:
    """State of one digit's bend filter (thumb, index, middle, ring, little)."""

    def __init__(self):
        self.filt = None
        self.avg = None
        self.offset = 0  # accelerometer-angle zero from ZERO (1e-4 deg)
        self.acc_raw = 0  # last accelerometer angle (previous sample) before the offset
        self.rel = 0  # last reliability (Q15)
        self.r_proj = 0  # projection test of the previous sample (Q15)
        self.n = 0  # samples of history (0, 1, 2); 0 = (re)start from the accelerometer
        self.w1 = 0  # relative rate at the previous sample, and the one before (LSB)
        self.w2 = 0
        self.dt1 = 0  # length of the previous step (us)
        self.hx1 = 0  # previous hand gravity in the flexion plane and tip accelerometer (1024/g)
        self.hz1 = 0
        self.tx1 = 0
        self.ty1 = 0
        self.tz1 = 0
        # lever arm of the IMU about the flexion axis: centripetal (w^2) and tangential (dw/dt) terms
        self.cr_k = self.cr_s = self.ch_k = self.ch_s = 0
        self.tr_k = self.th_k = 0
        self.finger = False  # fingers learn accelerometer biases from the hinge constraint
        self.bx = 0  # learnt tip accelerometer bias, x and z (Q8 of 1024/g)
        self.bz = 0

    def set_lever(self, r_m, h_m):
        # centripetal: q = w^2 / 2**12 (LSB^2), times k >> shift
        c = _RAD_PER_LSB_S**2 * 4096 * _ACC_PER_MS2
        self.cr_k, self.cr_s = _kshift(r_m * c)
        self.ch_k, self.ch_s = _kshift(h_m * c)
        # tangential: dw [LSB] over dts [us]: a = dw * K / (dts * 1e-6) rad/s^2
        t = _RAD_PER_LSB_S * 1e6 * _ACC_PER_MS2
        self.tr_k = int(r_m * t + 0.5)
        self.th_k = int(h_m * t + 0.5)


class Fusion:
    """Call update(imus, dt_us, pinch) once per loop; read bend_e4[], thumb_*_e4, thumb_drift_e4."""

    def __init__(self, cfg, loop_hz=100):
        self.sc = [F.ONE_Q14, 0]
        self.bias = [[0, 0, 0] for _ in range(N_IMU)]
        self.dig = [_Digit() for _ in range(5)]  # thumb, index, middle, ring, little
        for d in self.dig[1:]:
            d.finger = True
        self.hbx = 0  # learnt hand accelerometer bias, x and z (Q8 of 1024/g)
        self.hbz = 0
        self.prev_hand = [0, 0, 0]  # last hand gyro (LSB)
        self.bend_e4 = [0] * N_FINGER
        self.thumb_bend_e4 = 0
        self.thumb_rot_e4 = 0
        self.thumb_drift_e4 = 0  # bound of the thumb-rotation drift since its last reference
        self.zero_left = 0
        self.zero_n = 0
        self.zero_gsum = [[0, 0, 0] for _ in range(N_IMU)]
        self.zero_asum = [0] * 5
        # rest calibration window: per IMU gyro sums, min and max of the six raw axes
        self.rs_n = 0
        self.rs_t = 0
        self.rs_mask = 0
        self.rs_gsum = [[0, 0, 0] for _ in range(N_IMU)]
        self.rs_min = [[0] * 6 for _ in range(N_IMU)]
        self.rs_max = [[0] * 6 for _ in range(N_IMU)]
        self.rest_count = 0  # rest calibrations applied since boot
        self.rs_drot = 0  # gyro part of the thumb rotation change during the rest window
        self.rot_rel = 0  # last thumb-rotation gravity reliability (Q15)
        self.anchors = 0  # thumb-rotation anchors (pinch or flat hand) since boot
        self.anchoring = True  # off while the Hall calibration captures the pinch rotation itself
        self.mode = F.MODE_ADAPTIVE
        # per-step values shared by the digit steps (set by _hand_step)
        self.hgx = self.hgy = self.hgz = 0
        self.hx = self.hy = self.hz = 0
        self.r_hand = 0
        self.beta = 0
        self.configure(cfg, loop_hz)

    def configure(self, cfg, loop_hz=100, mode=F.MODE_ADAPTIVE):
        """(Re)build the filters from the "fusion" config dict (floats allowed here)."""
        lsb = _LSB_PER_DPS
        self.loop_hz = loop_hz
        self.beta_pt = F.PerTime(32768 / (cfg["time_constant_s"] * 1e6))
        self.startup_us = int(cfg["startup_s"] * 1e6)
        self.beta0_pt = F.PerTime(32768 / (cfg["startup_time_constant_s"] * 1e6))
        self.deadband = int(cfg["gyro_deadband_dps"] * lsb + 0.5)
        one = 1 << 16
        self.mag_lo = int(((1 + cfg["acc_mag_tol_low_g"]) ** 2 - 1) * one + 0.5)
        self.mag_hi = int(((1 + cfg["acc_mag_tol_high_g"]) ** 2 - 1) * one + 0.5)
        self.rate_lo = int(cfg["rate_low_dps"] * lsb + 0.5)
        self.rate_hi = int(cfg["rate_high_dps"] * lsb + 0.5)
        self.hrate_lo = int(cfg["hand_rate_low_dps"] * lsb + 0.5)
        self.hrate_hi = int(cfg["hand_rate_high_dps"] * lsb + 0.5)
        # angular-acceleration tests: thresholds are a rate change [LSB] per elapsed time
        self.hacc_lo = F.PerTime(cfg["hand_accel_low_dps2"] * lsb / 1e6)
        self.hacc_hi = F.PerTime(cfg["hand_accel_high_dps2"] * lsb / 1e6)
        self.racc_lo = F.PerTime(cfg["rate_accel_low_dps2"] * lsb / 1e6)
        self.racc_hi = F.PerTime(cfg["rate_accel_high_dps2"] * lsb / 1e6)
        # projection of gravity on the flexion plane, squared, in (1/256 g)**2
        self.proj_lo = int(cfg["proj_low_g"] ** 2 * one + 0.5)
        self.proj_hi = int(cfg["proj_high_g"] ** 2 * one + 0.5)
        self.rot_limit = int(cfg["thumb_rot_limit_deg"] * F.DEG_E4)
        tab = cfg["acc_bias_time_constant_s"]
        self.ab_pt = F.PerTime(32768 / (tab * 1e6)) if tab > 0 else None
        self.ab_rate = int(cfg["acc_bias_rate_dps"] * lsb + 0.5)
        self.ab_accel = F.PerTime(cfg["acc_bias_accel_dps2"] * lsb / 1e6)
        n = int(cfg["moving_average_s"] * loop_hz + 0.5)
        n = 1 if n < 1 else (_MA_MAX if n > _MA_MAX else n)
        self.ma_n = n
        # bias integral: d bias [deg/s] = correction [deg] / T_i  ->  1/64 LSB per 1e-4 deg, Q16
        ti = cfg["bias_time_constant_s"]
        self.bias_k = int(lsb * 64 / 1e4 / ti * 65536 + 0.5) if ti > 0 else 0
        dist = cfg["imu_distance_m"]
        height = cfg["imu_height_m"]
        for i in range(5):
            d = self.dig[i]
            d.filt = F.CompFilter(0, self.deadband, mode, self.bias_k)
            d.avg = F.MovingAverage(n)
            d.set_lever(dist[i], height[i])
            d.n = 0
        self.avg_rot = F.MovingAverage(n)
        self.rot_int = F.GyroIntegrator()
        self.rot_bint = F.GyroIntegrator(6)
        self.rot_half = F.GyroIntegrator(1)
        self.rot_w = 0
        self.rot_moving = False
        self.rot = 0
        self.rot_bias = 0  # thumb-rotation rate bias (1/64 LSB), taught by the anchors and gravity
        self.rot_bias_carry = 0
        self.age_us = 0  # since boot, ZERO or a config change (start-up weights)
        zn = int(cfg["zero_s"] * loop_hz + 0.5)
        self.zero_samples = 1 if zn < 1 else (_ZERO_MAX if zn > _ZERO_MAX else zn)
        self.floor = _q15(cfg["acc_weight_floor"])
        # thumb rotation from gravity: observability of the rotated hand x component
        self.rproj_lo = int(cfg["rot_proj_low_g"] ** 2 * one + 0.5)
        self.rproj_hi = int(cfg["rot_proj_high_g"] ** 2 * one + 0.5)
        # thumb-rotation anchors: pinch (calibrated rotation) and flat hand (rotation 0)
        self.pinch_rot = int(cfg["pinch_rot_deg"] * F.DEG_E4)
        ta = cfg["pinch_anchor_s"]
        self.anchor_pt = F.PerTime(32768 / (ta * 1e6)) if ta > 0 else None
        self.pinch_gain = _q15(cfg["pinch_bias_gain"])
        self.flat_anchor = cfg["flat_anchor"]
        self.flat_lim = int(cfg["flat_bend_deg"] * F.DEG_E4)
        self.drift_pt = F.PerTime(cfg["rot_drift_dps"] * 1e4 / 1e6)
        self.anchor_tol = int(cfg["pinch_rot_tol_deg"] * F.DEG_E4)
        self.in_pinch = False
        self.have_anchor = True  # the rotation is relative to the boot pose: boot is the first reference
        self.anchor_age = 0
        self.thumb_drift_e4 = 0
        # rest calibration (0 s = off); spans in raw LSB (acc 2048/g, gyro 16.384/(deg/s))
        self.rest_us = int(cfg["rest_s"] * 1e6)
        self.rest_gspan = int(cfg["rest_gyro_span_dps"] * lsb + 0.5)
        self.rest_aspan = int(cfg["rest_acc_span_g"] * 2048 + 0.5)
        self.rest_bmax = int(cfg["rest_bias_max_dps"] * lsb + 0.5)
        self.rs_n = 0
        self.rs_t = 0
        self.mode = mode

    @property
    def filt(self):
        """The five bend filters (thumb, index..little), for tests and the benchmark."""
        return [d.filt for d in self.dig]

    def set_mode(self, mode):
        """Filter mode of every digit (reference modes); any mode but MODE_ADAPTIVE
        also stops the gravity correction and the anchors of the thumb rotation."""
        self.mode = mode
        for d in self.dig:
            d.filt.mode = mode

    # -- rest calibration ---------------------------------------------------
    def _rest(self, imus, dt_us):
        """Rest calibration: all IMUs still for rest_s -> gyro bias = window mean."""
        n = self.rs_n
        gspan = self.rest_gspan
        aspan = self.rest_aspan
        still = True
        mask = self.rs_mask if n > 0 else 0
        bit = 1
        for i in range(N_IMU):
            imu = imus[i]
            if not imu.ok:
                if mask & bit:
                    still = False  # an IMU dropped out during the window
                bit <<= 1
                continue
            v = imu.v
            mn = self.rs_min[i]
            mx = self.rs_max[i]
            s = self.rs_gsum[i]
            if n == 0 or not (mask & bit):
                if n > 0:
                    still = False  # an IMU came back during the window
                for k in range(6):
                    mn[k] = mx[k] = v[k]
                s[0] = v[3]
                s[1] = v[4]
                s[2] = v[5]
                mask |= bit
            else:
                for k in range(6):
                    x = v[k]
                    if x < mn[k]:
                        mn[k] = x
                    elif x > mx[k]:
                        mx[k] = x
                    if mx[k] - mn[k] > (gspan if k >= 3 else aspan):
                        still = False
                s[0] += v[3]
                s[1] += v[4]
                s[2] += v[5]
            bit <<= 1
        if not still:
            self.rs_n = 0  # the next loop starts a new window
            return
        if n == 0:
            self.rs_drot = 0
            self.rs_t = 0
        self.rs_t += dt_us if dt_us < 1000000 else 1000000  # each sample stands for its step
        self.rs_mask = mask
        n += 1
        if self.rs_t < self.rest_us and n < 32000:
            self.rs_n = n
            return
        self.rs_n = 0
        if not (mask & 1):
            return  # no hand IMU: no reference that the glove is at rest
        bmax = self.rest_bmax
        bit = 1
        for i in range(N_IMU):
            if mask & bit:
                s = self.rs_gsum[i]
                for k in range(3):
                    m = (2 * s[k] + n) // (2 * n)
                    if m > bmax or m < -bmax:
                        return  # implausible bias: something turns steadily, not rest
            bit <<= 1
        bit = 1
        for i in range(N_IMU):
            if mask & bit:
                s = self.rs_gsum[i]
                b = self.bias[i]
                for k in range(3):
                    b[k] = (2 * s[k] + n) // (2 * n)
            bit <<= 1
        for d in self.dig:  # the relative biases are now measured: restart their estimates
            d.filt.bias = 0
            d.filt.bias_carry = 0
        self.rot_bias = 0
        self.rot_bias_carry = 0
        # the thumb was still during the window: what the gyro integrated into the
        # rotation since its start was bias (gravity cannot undo it when the hand is flat)
        self.rot -= self.rs_drot
        self.rest_count += 1
        if self.flat_anchor and self._flat():
            self._anchor_to(0)

    def _flat(self):
        lim = self.flat_lim
        for d in self.dig:
            if _abs(d.filt.theta) > lim:
                return False
        return True

    def _anchor_to(self, rot):
        """The thumb rotation is known (flat hand): take it, the drift bound restarts."""
        self.rot = rot
        self.have_anchor = True
        self.anchor_age = 0
        self.thumb_drift_e4 = self.anchor_tol
        self.anchors += 1

    # -- reliability of the accelerometer angle (Q15, 1 = trust) ----------
    def _mag_rel(self, x, y, z):
        """Magnitude test of an accelerometer vector in the halved unit (1024/g)."""
        x >>= 2
        y >>= 2
        z >>= 2
        d = x * x + y * y + z * z - _ACC1G_SQ
        if d < 0:
            d = -d
        return F.ramp_q15(d, self.mag_lo, self.mag_hi)

    def _proj_rel(self, x, z):
        """Projection test: gravity on the flexion plane (hand on its side: the angle is unseen)."""
        x >>= 2
        z >>= 2
        return F.ramp_q15(-(x * x + z * z), -self.proj_hi, -self.proj_lo)

    # -- ZERO -----------------------------------------------------------------
    def start_zero(self):
        """Begin the flat-hand zero: average zero_s of loops (hand still and flat)."""
        n = self.zero_samples
        self.zero_n = n
        self.zero_left = n
        for i in range(N_IMU):
            s = self.zero_gsum[i]
            s[0] = s[1] = s[2] = 0
        for i in range(5):
            self.zero_asum[i] = 0

    def _zero_sample(self, imus):
        for i in range(N_IMU):
            v = imus[i].v
            s = self.zero_gsum[i]
            s[0] += v[3]
            s[1] += v[4]
            s[2] += v[5]
        for i in range(5):
            self.zero_asum[i] += self.dig[i].acc_raw
        self.zero_left -= 1
        if self.zero_left == 0:
            n = self.zero_n
            for i in range(N_IMU):
                s = self.zero_gsum[i]
                b = self.bias[i]
                for k in range(3):
                    b[k] = (2 * s[k] + n) // (2 * n)
            for i in range(5):
                d = self.dig[i]
                d.offset = (2 * self.zero_asum[i] + n) // (2 * n)
                d.filt.reset(0)
                d.avg.reset(0)
            self.avg_rot.reset(0)
            self.rot = 0
            self.rot_int.reset()
            self.rot_bint.reset()
            self.rot_bias = 0
            self.rot_bias_carry = 0
            self.rs_n = 0
            self.age_us = self.startup_us  # the pose is known: no start-up weights
            self.thumb_drift_e4 = 0
            self.have_anchor = True
            self.anchor_age = 0
            self.bend_e4[0] = self.bend_e4[1] = self.bend_e4[2] = self.bend_e4[3] = 0
            self.thumb_bend_e4 = 0
            self.thumb_rot_e4 = 0

    @property
    def zeroing(self):
        return self.zero_left > 0

    # -- one loop -------------------------------------------------------------
    def update(self, imus, dt_us, pinch=0):
        """One loop: dt_us since the last one, pinch = Hall level 0..10000 (10000 = contact)."""
        hand = imus[HAND]
        if not hand.ok:
            return
        self._hand_step(hand.v, dt_us)
        for k in range(N_FINGER):
            tip = imus[2 + k]
            if tip.ok:
                self._finger_step(k, tip.v, dt_us)
            else:
                self.dig[1 + k].n = 0  # restart from its accelerometer when it returns
        tip = imus[THUMB]
        if tip.ok:
            self._thumb_step(tip.v, dt_us, pinch)
        else:
            self.dig[0].n = 0
        a = self.age_us + dt_us
        self.age_us = a if a < _AGE_MAX else _AGE_MAX
        if self.zero_left > 0:
            self._zero_sample(imus)
        elif self.rest_us > 0:
            self._rest(imus, dt_us)

    def _hand_step(self, hv, dt_us):
        """Hand IMU: bias-corrected gyro, gravity, the whole-hand motion tests, this step's weight."""
        hb = self.bias[HAND]
        hgx = hv[3] - hb[0]
        hgy = hv[4] - hb[1]
        hgz = hv[5] - hb[2]
        self.hgx = hgx
        self.hgy = hgy
        self.hgz = hgz
        self.hx = hv[0] >> 1
        self.hy = hv[1] >> 1
        self.hz = hv[2] >> 1
        r = self._mag_rel(self.hx, self.hy, self.hz)
        # whole-hand rotation: the hand and fingertip IMUs see different linear
        # accelerations (they sit at different radii), so trust the gyro then
        m = _abs(hgx)
        a = _abs(hgy)
        if a > m:
            m = a
        a = _abs(hgz)
        if a > m:
            m = a
        a = F.ramp_q15(m, self.hrate_lo, self.hrate_hi)
        if a < r:
            r = a
        ph = self.prev_hand
        m = _abs(hgx - ph[0])
        a = _abs(hgy - ph[1])
        if a > m:
            m = a
        a = _abs(hgz - ph[2])
        if a > m:
            m = a
        ph[0] = hgx
        ph[1] = hgy
        ph[2] = hgz
        a = F.ramp_q15(m, self.hacc_lo.value(dt_us), self.hacc_hi.value(dt_us) + 1)
        if a < r:
            r = a
        self.r_hand = r
        # accelerometer weight of this step: dt / tau, higher during the start-up
        beta = self.beta_pt.value(dt_us)
        left = self.startup_us - self.age_us
        if left > 0:
            b0 = self.beta0_pt.value(dt_us)
            if b0 > beta:
                beta += F.mul_q15(((left >> 10) << 15) // ((self.startup_us >> 10) + 1), b0 - beta)
        self.beta = beta if beta < F.ONE_Q15 else F.ONE_Q15

    def _acc_angle(self, d, w, dt_us, hx, hz, tx, ty, tz):
        """Accelerometer angle of the previous sample with its lever-arm acceleration removed
        (d.acc_raw) and the reliability the fingertip decides (returned); the history moves on.
        Returns -1 on a digit's first sample (no history: the filter starts from this sample)."""
        n = d.n
        if n == 0:
            d.acc_raw = F.atan2_e4(hx * tz - hz * tx, hx * tx + hz * tz)
            r = -1
        else:
            w1 = d.w1
            # rounded, not floored: a floor at each of the three shifts biased the angle ~0.04 deg
            q = _abs(w1)
            q = ((q if q < 65534 else 65534) + 1) >> 1
            q = (q * q + 512) >> 10  # w^2 / 2**12 (< 2**20; times a 10-bit k stays a small int)
            x = d.tx1 + _shr(q * d.cr_k, d.cr_s)
            z = d.tz1 + _shr(q * d.ch_k, d.ch_s)
            dw = 0
            dts = 0
            if n > 1:
                dts = dt_us + d.dt1
                if dts > 1000:  # central difference of the rate around the previous sample
                    dw = _clamp(w - d.w2, _DW_MAX)
                    half = dts >> 1
                    x -= (dw * d.th_k + half) // dts
                    z += (dw * d.tr_k + half) // dts
            # minus the accelerometer biases learnt from the hinge (fingers only)
            x = _clamp(x, _ACC_MAX) - (d.bx >> 8)
            z = _clamp(z, _ACC_MAX) - (d.bz >> 8)
            hx1 = d.hx1
            hz1 = d.hz1
            if d.finger:
                hx1 -= self.hbx >> 8
                hz1 -= self.hbz >> 8
            d.acc_raw = F.atan2_e4(hx1 * z - hz1 * x, hx1 * x + hz1 * z)
            # the compensated tip must read 1 g again, the flexion must be slow enough
            # (the compensation's residual grows with rate and angular acceleration)
            r = self._mag_rel(x, d.ty1, z)
            a = F.ramp_q15(_abs(w1), self.rate_lo, self.rate_hi)
            if a < r:
                r = a
            if n > 1:
                a = F.ramp_q15(_abs(dw), self.racc_lo.value(dts), self.racc_hi.value(dts) + 1)
                if a < r:
                    r = a
            d.r_proj = self._proj_rel(hx1, hz1)
            if (
                d.finger
                and r == F.ONE_Q15
                and self.r_hand == F.ONE_Q15
                and n > 1
                and _abs(w1) <= self.ab_rate
                and _abs(dw) <= self.ab_accel.value(dts)
                and self.ab_pt is not None
                and self.age_us >= self.startup_us
            ):
                self._learn_acc_bias(d, x, z, hx1, hz1, dt_us)
        d.w2 = d.w1
        d.w1 = w
        d.dt1 = dt_us
        d.hx1 = hx
        d.hz1 = hz
        d.tx1 = tx
        d.ty1 = ty
        d.tz1 = tz
        d.n = n + 1 if n < 2 else 2
        return r

    def _learn_acc_bias(self, d, x, z, hx, hz, dt_us):
        """Hinge constraint: gravity on the flexion plane has the same length in the hand and
        the fingertip frame, so |t_xz|^2 - |h_xz|^2 = 2 (t.db_t - h.db_h) for bias errors db.
        Normalised LMS on both biases (Q8 of the 1024/g unit), weight dt / acc_bias_time_constant_s.
        As the finger bends the direction t sweeps the plane and the whole tip bias becomes
        observable; the hand's only as far as the hand tilts."""
        x = _clamp(x, 2048)
        z = _clamp(z, 2048)
        hx = _clamp(hx, 2048)
        hz = _clamp(hz, 2048)
        nrm = (x * x + z * z + hx * hx + hz * hz) >> 10
        if nrm <= 0:
            return
        e = _clamp((x * x + z * z - hx * hx - hz * hz) >> 1, 1 << 21)
        q = _clamp((e << 8) // nrm, 1 << 18)
        w = self.ab_pt.value(dt_us)
        if w > F.ONE_Q15:
            w = F.ONE_Q15
        lim = _ABIAS_MAX
        d.bx = _clamp(d.bx + F.mul_q15(w, (q * x) >> 9), lim)
        d.bz = _clamp(d.bz + F.mul_q15(w, (q * z) >> 9), lim)
        # the hand's bias is shared by the four fingers: a quarter of the step from each
        self.hbx = _clamp(self.hbx - (F.mul_q15(w, (q * hx) >> 9) >> 2), lim)
        self.hbz = _clamp(self.hbz - (F.mul_q15(w, (q * hz) >> 9) >> 2), lim)

    def _bend(self, d, w, dt_us, hx, hz, tv):
        """One digit's bend: lever-arm-compensated accelerometer, weights, complementary filter."""
        r = self._acc_angle(d, w, dt_us, hx, hz, tv[0] >> 1, tv[1] >> 1, tv[2] >> 1)
        f = d.filt
        f.beta_max = self.beta
        f.learn = self.age_us >= self.startup_us  # no bias learning while the angle converges
        if r == -1:
            f.theta = d.acc_raw - d.offset  # first sample: start from the accelerometer
            d.rel = 0
            return f.theta
        if self.r_hand < r:
            r = self.r_hand
        # the motion tests never cut the accelerometer below the floor (the gyro bias
        # drifts without bound, the motion's accelerometer error does not); the
        # projection test (the accelerometer cannot see the angle) can
        if r < self.floor:
            r = self.floor
        if d.r_proj < r:
            r = d.r_proj
        d.rel = r
        return f.update(w, dt_us, d.acc_raw - d.offset, r)

    def _finger_step(self, k, tv, dt_us):
        d = self.dig[1 + k]
        tb = self.bias[2 + k]
        w = (tv[4] - tb[1]) - self.hgy
        th = self._bend(d, w, dt_us, self.hx, self.hz, tv)
        self.bend_e4[k] = d.avg.update(th)

    def _thumb_step(self, tv, dt_us, pinch):
        """Thumb bend (as a finger, in the rotated frame), then its rotation."""
        tb = self.bias[THUMB]
        tgx = tv[3] - tb[0]
        tgy = tv[4] - tb[1]
        tgz = tv[5] - tb[2]
        sc = self.sc
        F.sincos_q14(self.rot, sc)
        cr = sc[0]
        sr = sc[1]
        hx = self.hx
        hy = self.hy
        d = self.dig[0]
        w_bend = tgy - ((cr * self.hgy - sr * self.hgx + 8192) >> 14)
        F.sincos_q14(d.filt.theta, sc)
        w_rot = ((sc[0] * tgz - sc[1] * tgx + 8192) >> 14) - self.hgz
        hxr = (cr * hx + sr * hy + 8192) >> 14  # hand gravity in the thumb's rotated frame
        hyr = (cr * hy - sr * hx + 8192) >> 14
        th = self._bend(d, w_bend, dt_us, hxr, self.hz, tv)
        self.thumb_bend_e4 = d.avg.update(th)
        self._thumb_rot(tv, dt_us, w_rot, hxr, hyr, pinch)

    def _thumb_rot(self, tv, dt_us, rate, hxr, hyr, pinch):
        """Thumb rotation: gyro, gravity when the hand is tilted, pinch anchor, drift bound."""
        b = self.rot_bias
        r0 = rate - (b >> 6)
        db = self.deadband
        if -db <= r0 <= db:
            dr = 0
            self.rot_moving = False
        else:
            dr = self.rot_int.step(rate, dt_us) - self.rot_bint.step(b, dt_us)
            if self.rot_moving:  # trapezoid, as in CompFilter
                dr -= self.rot_half.step(rate - self.rot_w, dt_us)
            self.rot_moving = True
        self.rot_w = rate
        self.rs_drot += dr
        rot = self.rot + dr
        drift = self.thumb_drift_e4 + self.drift_pt.value(dt_us)
        adaptive = self.mode == F.MODE_ADAPTIVE
        # gravity: u = R_z(rot)^T g_hand has the thumb's y component whatever the bend,
        # and |u_xy| = |g_hand,xy|; measured u_x takes the predicted sign
        ty = tv[1] >> 1
        q = hxr * hxr + hyr * hyr - ty * ty
        ux = isqrt(q) if q > 0 else 0
        if hxr < 0:
            ux = -ux
        r = self._mag_rel(tv[0] >> 1, ty, tv[2] >> 1)
        if self.r_hand < r:
            r = self.r_hand
        # observability: both |u_x| and the predicted |u_x| large (the mirror pair)
        a = _abs(ux)
        m = _abs(hxr)
        if m < a:
            a = m
        a >>= 2
        m = F.ramp_q15(-(a * a), -self.rproj_hi, -self.rproj_lo)
        if m < r:
            r = m
        m = F.ramp_q15(_abs(rate), self.rate_lo, self.rate_hi)
        if m < r:
            r = m
        if not adaptive:
            r = 0  # the reference modes: plain gyro integration
        self.rot_rel = r
        if r > 0:
            # rotation error = angle(u_pred) - angle(u_meas) (u_meas = (ux, ty))
            e = F.atan2_e4(ux * hyr - ty * hxr, ux * hxr + ty * hyr)
            wq = F.mul_q15(r, self.beta)
            corr = F.mul_q15(wq, e)
            rot += corr
            drift -= F.mul_q15(wq, drift)
            if self.bias_k > 0 and self.age_us >= self.startup_us:
                x = _clamp(corr, 65535) * self.bias_k + self.rot_bias_carry
                self.rot_bias_carry = x & 0xFFFF
                self.rot_bias = _clamp(self.rot_bias - (x >> 16), _ROT_BIAS_MAX)
        # pinch anchor: at Hall contact the thumb is at the calibrated pinch rotation
        ap = self.anchor_pt
        if adaptive and ap is not None and self.anchoring and pinch >= _PINCH_FULL:
            e = self.pinch_rot - rot
            if not self.in_pinch:
                self.in_pinch = True
                self.anchors += 1
                age = self.anchor_age
                if self.have_anchor and age >= _LEARN_MIN_US:
                    # the error gathered since the last anchor is the rate bias times the time
                    db_q6 = (_clamp(e, 1800000) * 102) // (age >> 10)  # 1e-4 deg/ms -> 1/64 LSB
                    self.rot_bias = _clamp(self.rot_bias - F.mul_q15(self.pinch_gain, db_q6), _ROT_BIAS_MAX)
                self.have_anchor = True
            w = ap.value(dt_us)
            rot += F.mul_q15(w if w < F.ONE_Q15 else F.ONE_Q15, e)
            self.anchor_age = 0
            if drift > self.anchor_tol:
                drift = self.anchor_tol
        else:
            self.in_pinch = False
            a = self.anchor_age + dt_us
            self.anchor_age = a if a < _AGE_MAX else _AGE_MAX
        lim = self.rot_limit
        self.rot = _clamp(rot, lim)
        self.thumb_drift_e4 = drift if drift < 1800000 else 1800000
        self.thumb_rot_e4 = self.avg_rot.update(self.rot)
