# Hand pose from six IMUs: four finger bends, thumb bend and thumb rotation.
#
# Every IMU is mounted with x distal (towards the fingertip), z dorsal (out
# of the back of the hand) and y = z cross x, so with a flat hand all frames
# agree. A finger is a hinge about its y axis: R_tip = R_hand * R_y(theta).
# Bends are RELATIVE to the back-of-hand IMU, so moving the whole hand does
# not change them:
#   gyro:  d theta/dt = w_tip.y - w_hand.y                (exact for a hinge)
#   acc:   theta_acc  = atan2(h.x*t.z - h.z*t.x, h.x*t.x + h.z*t.z)
#          (the gravity projections on the x-z plane of hand h and tip t)
# Thumb: R_thumb = R_hand * R_z(rot) * R_y(bend), with cross-axis correction:
#   d bend/dt = w_thumb.y - (R_z(rot)^T w_hand).y
#   d rot/dt  = (R_y(bend) w_thumb).z - w_hand.z
#   theta_acc from the hand vector rotated by R_z(rot)^T.
#   Gravity fixes the rotation only when the hand is tilted: the thumb's y
#   component equals that of R_z(rot)^T g_hand whatever the bend, so the
#   rotation is corrected towards the gravity solution, weighted by how well
#   it is observable (a flat hand: not at all, gyro only).
# Rest calibration: whenever every IMU is still for fusion.rest_loops loops,
# each IMU's gyro bias is re-measured (no ZERO needed for a drift-free gyro).
# All integer fixed point (see filters.py for units); README has the details.

from glovefw.compat import const
from glovefw import filters as F

HAND = const(0)
THUMB = const(1)
N_IMU = const(6)
N_FINGER = const(4)  # index, middle, ring, little = IMUs 2..5
_ACC1G_SQ = const(65536)  # (2048 >> 3)**2: acc magnitude test in 1/256 g
_ZERO_MAX = const(256)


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


class Fusion:
    """Call update(imus, dt_us) once per loop; read bend_e4[], thumb_*_e4."""

    def __init__(self, cfg):
        self.sc = [F.ONE_Q14, 0]
        self.bias = [[0, 0, 0] for _ in range(N_IMU)]
        self.offset = [0] * 5  # acc-angle zero of thumb, index..little (1e-4 deg)
        self.acc_raw = [0] * 5  # last accelerometer relative angle before offset
        self.rel = [0] * 5  # last reliability (Q15) per digit
        self.prev_rate = [0] * 6  # last relative rate per digit (LSB); [5] = thumb rotation
        self.prev_hand = [0, 0, 0]  # last hand gyro (LSB)
        self.bend_e4 = [0] * N_FINGER
        self.thumb_bend_e4 = 0
        self.thumb_rot_e4 = 0
        self.zero_left = 0
        self.zero_n = 0
        self.zero_gsum = [[0, 0, 0] for _ in range(N_IMU)]
        self.zero_asum = [0] * 5
        # rest calibration window: per IMU gyro sums, min and max of the six raw axes
        self.rs_n = 0
        self.rs_mask = 0
        self.rs_gsum = [[0, 0, 0] for _ in range(N_IMU)]
        self.rs_min = [[0] * 6 for _ in range(N_IMU)]
        self.rs_max = [[0] * 6 for _ in range(N_IMU)]
        self.rest_count = 0  # rest calibrations applied since boot
        self.rs_drot = 0  # gyro part of the thumb rotation change during the rest window
        self.rot_rel = 0  # last thumb-rotation reliability (Q15)
        self.mode = F.MODE_ADAPTIVE
        self.configure(cfg)

    def configure(self, cfg, mode=F.MODE_ADAPTIVE):
        """(Re)build the filters from the "fusion" config dict (floats allowed here)."""
        lsb_per_dps = 32768 / 2000
        self.beta_max = _q15(1.0 - cfg["alpha_min"])
        self.deadband = int(cfg["gyro_deadband_dps"] * lsb_per_dps + 0.5)
        one = 1 << 16
        self.mag_lo = int(((1 + cfg["acc_mag_tol_low_g"]) ** 2 - 1) * one + 0.5)
        self.mag_hi = int(((1 + cfg["acc_mag_tol_high_g"]) ** 2 - 1) * one + 0.5)
        self.rate_lo = int(cfg["rate_low_dps"] * lsb_per_dps + 0.5)
        self.rate_hi = int(cfg["rate_high_dps"] * lsb_per_dps + 0.5)
        self.hrate_lo = int(cfg["hand_rate_low_dps"] * lsb_per_dps + 0.5)
        self.hrate_hi = int(cfg["hand_rate_high_dps"] * lsb_per_dps + 0.5)
        # angular-acceleration tests: thresholds in LSB per step = (q * dt_us) >> 16
        k = lsb_per_dps * 65536 / 1e6
        self.hacc_lo = int(cfg["hand_accel_low_dps2"] * k + 0.5)
        self.hacc_hi = int(cfg["hand_accel_high_dps2"] * k + 0.5)
        self.racc_lo = int(cfg["rate_accel_low_dps2"] * k + 0.5)
        self.racc_hi = int(cfg["rate_accel_high_dps2"] * k + 0.5)
        # projection of gravity on the flexion plane, squared, in (1/256 g)**2
        self.proj_lo = int(cfg["proj_low_g"] ** 2 * one + 0.5)
        self.proj_hi = int(cfg["proj_high_g"] ** 2 * one + 0.5)
        self.rot_limit = int(cfg["thumb_rot_limit_deg"] * F.DEG_E4)
        n = int(cfg["moving_average_n"])
        # bias integral: d bias [deg/s] = correction [deg] / T_i  ->  1/64 LSB per 1e-4 deg, Q16
        ti = cfg["bias_time_constant_s"]
        self.bias_k = int(lsb_per_dps * 64 / 1e4 / ti * 65536 + 0.5) if ti > 0 else 0
        self.filt = [F.CompFilter(self.beta_max, self.deadband, mode, self.bias_k) for _ in range(5)]
        self.avg = [F.MovingAverage(n) for _ in range(6)]
        self.rot_int = F.GyroIntegrator()
        self.rot = 0
        self.zero_samples = int(cfg["zero_samples"])
        self.floor = _q15(cfg["acc_weight_floor"])
        # thumb rotation from gravity: observability of the rotated hand x component
        self.rproj_lo = int(cfg["rot_proj_low_g"] ** 2 * one + 0.5)
        self.rproj_hi = int(cfg["rot_proj_high_g"] ** 2 * one + 0.5)
        # rest calibration (0 loops = off); spans in raw LSB (acc 2048/g, gyro 16.384/(deg/s))
        self.rest_loops = int(cfg["rest_loops"])
        self.rest_gspan = int(cfg["rest_gyro_span_dps"] * lsb_per_dps + 0.5)
        self.rest_aspan = int(cfg["rest_acc_span_g"] * 2048 + 0.5)
        self.rest_bmax = int(cfg["rest_bias_max_dps"] * lsb_per_dps + 0.5)
        self.rs_n = 0
        self.mode = mode

    def set_mode(self, mode):
        """Filter mode of every digit (benchmark baselines); any mode but
        MODE_ADAPTIVE also stops the gravity correction of the thumb rotation."""
        self.mode = mode
        for f in self.filt:
            f.mode = mode

    def _rest(self, imus):
        """Rest calibration: all IMUs still for rest_loops loops -> gyro bias = window mean."""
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
        self.rs_mask = mask
        n += 1
        if n < self.rest_loops:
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
        for f in self.filt:  # the relative biases are now measured: restart their estimates
            f.bias = 0
            f.bias_carry = 0
        # the thumb was still during the window: what the gyro integrated into the
        # rotation since its start was bias (gravity cannot undo it when the hand is flat)
        self.rot -= self.rs_drot
        self.rest_count += 1

    # -- reliability of the accelerometer angle (Q15, 1 = trust) ----------
    def _mag_rel(self, v):
        x = v[0] >> 3
        y = v[1] >> 3
        z = v[2] >> 3
        d = x * x + y * y + z * z - _ACC1G_SQ
        if d < 0:
            d = -d
        return F.ramp_q15(d, self.mag_lo, self.mag_hi)

    def _rel(self, r_hand, tip, rate, digit, dt_us):
        r = self._mag_rel(tip)
        if r_hand < r:
            r = r_hand
        d = rate - self.prev_rate[digit]
        self.prev_rate[digit] = rate
        if d < 0:
            d = -d
        r2 = F.ramp_q15(d, (self.racc_lo * dt_us) >> 16, ((self.racc_hi * dt_us) >> 16) + 1)
        if r2 < r:
            r = r2
        if rate < 0:
            rate = -rate
        r2 = F.ramp_q15(rate, self.rate_lo, self.rate_hi)
        return r2 if r2 < r else r

    def start_zero(self):
        """Begin the flat-hand zero: average zero_samples loops (hand still and flat)."""
        n = self.zero_samples
        if n < 1:
            n = 1
        if n > _ZERO_MAX:
            n = _ZERO_MAX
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
            self.zero_asum[i] += self.acc_raw[i]
        self.zero_left -= 1
        if self.zero_left == 0:
            n = self.zero_n
            for i in range(N_IMU):
                s = self.zero_gsum[i]
                b = self.bias[i]
                for k in range(3):
                    b[k] = (2 * s[k] + n) // (2 * n)
            for i in range(5):
                self.offset[i] = (2 * self.zero_asum[i] + n) // (2 * n)
                self.filt[i].reset(0)
            for a in self.avg:
                a.reset(0)
            self.rot = 0
            self.rot_int.reset()
            self.rs_n = 0
            self.bend_e4[0] = self.bend_e4[1] = self.bend_e4[2] = self.bend_e4[3] = 0
            self.thumb_bend_e4 = 0
            self.thumb_rot_e4 = 0

    @property
    def zeroing(self):
        return self.zero_left > 0

    def update(self, imus, dt_us):
        hand = imus[HAND]
        if not hand.ok:
            return
        hv = hand.v
        hb = self.bias[HAND]
        hgx = hv[3] - hb[0]
        hgy = hv[4] - hb[1]
        hgz = hv[5] - hb[2]
        hx = hv[0] >> 1
        hy = hv[1] >> 1
        hz = hv[2] >> 1
        r_hand = self._mag_rel(hv)
        # whole-hand rotation: the hand and fingertip IMUs see different linear
        # accelerations (they sit at different radii), so trust the gyro then
        m = hgx if hgx >= 0 else -hgx
        a = hgy if hgy >= 0 else -hgy
        if a > m:
            m = a
        a = hgz if hgz >= 0 else -hgz
        if a > m:
            m = a
        a = F.ramp_q15(m, self.hrate_lo, self.hrate_hi)
        if a < r_hand:
            r_hand = a
        ph = self.prev_hand
        m = hgx - ph[0]
        m = m if m >= 0 else -m
        a = hgy - ph[1]
        a = a if a >= 0 else -a
        if a > m:
            m = a
        a = hgz - ph[2]
        a = a if a >= 0 else -a
        if a > m:
            m = a
        ph[0] = hgx
        ph[1] = hgy
        ph[2] = hgz
        a = F.ramp_q15(m, (self.hacc_lo * dt_us) >> 16, ((self.hacc_hi * dt_us) >> 16) + 1)
        if a < r_hand:
            r_hand = a
        pl = self.proj_lo
        ph = self.proj_hi
        p = (hx >> 2) * (hx >> 2) + (hz >> 2) * (hz >> 2)
        r_proj = F.ramp_q15(-p, -ph, -pl)
        # motion gates never cut the accelerometer below the floor (the gyro bias
        # drifts without bound, the motion's accelerometer error does not); the
        # projection gates (the accelerometer cannot see the angle) can
        fl = self.floor
        # fingers
        for k in range(N_FINGER):
            tip = imus[2 + k]
            if not tip.ok:
                continue
            tv = tip.v
            tb = self.bias[2 + k]
            rate = (tv[4] - tb[1]) - hgy
            tx = tv[0] >> 1
            tz = tv[2] >> 1
            a = F.atan2_e4(hx * tz - hz * tx, hx * tx + hz * tz)
            self.acc_raw[1 + k] = a
            r = self._rel(r_hand, tv, rate, 1 + k, dt_us)
            if r < fl:
                r = fl
            if r_proj < r:
                r = r_proj
            self.rel[1 + k] = r
            th = self.filt[1 + k].update(rate, dt_us, a - self.offset[1 + k], r)
            self.bend_e4[k] = self.avg[k].update(th)
        # thumb
        tip = imus[THUMB]
        if tip.ok:
            tv = tip.v
            tb = self.bias[THUMB]
            tgx = tv[3] - tb[0]
            tgy = tv[4] - tb[1]
            tgz = tv[5] - tb[2]
            sc = self.sc
            F.sincos_q14(self.rot, sc)
            cr = sc[0]
            sr = sc[1]
            rate_b = tgy - ((cr * hgy - sr * hgx + 8192) >> 14)
            fb = self.filt[0]
            F.sincos_q14(fb.theta, sc)
            rate_r = ((sc[0] * tgz - sc[1] * tgx + 8192) >> 14) - hgz
            hxr = (cr * hx + sr * hy + 8192) >> 14
            tx = tv[0] >> 1
            tz = tv[2] >> 1
            a = F.atan2_e4(hxr * tz - hz * tx, hxr * tx + hz * tz)
            self.acc_raw[0] = a
            r = self._rel(r_hand, tv, rate_b, 0, dt_us)
            if r < fl:
                r = fl
            p = (hxr >> 2) * (hxr >> 2) + (hz >> 2) * (hz >> 2)
            r3 = F.ramp_q15(-p, -ph, -pl)
            if r3 < r:
                r = r3
            self.rel[0] = r
            th = fb.update(rate_b, dt_us, a - self.offset[0], r)
            # thumb rotation: gyro prediction ...
            db = self.deadband
            rr = rate_r
            if -db <= rate_r <= db:
                rate_r = 0
            d = self.rot_int.step(rate_r, dt_us)
            self.rs_drot += d
            rot = self.rot + d
            # ... corrected by gravity: u = R_z(rot)^T g_hand has the thumb's y
            # component whatever the bend, and |u_xy| = |g_hand,xy|
            hyr = (cr * hy - sr * hx + 8192) >> 14
            ty = tv[1] >> 1
            q = hxr * hxr + hyr * hyr - ty * ty
            ux = isqrt(q) if q > 0 else 0
            if hxr < 0:
                ux = -ux
            # reliability: observability (|u_x|: a flat hand sees nothing), the
            # hand and thumb accelerometer tests, rotation rate and its change
            r = self._mag_rel(tv)
            if r_hand < r:
                r = r_hand
            # (the two solutions +-u_x are told apart by the prediction's sign, so
            # both |u_x| and the predicted |u_x| must be large)
            a = ux if ux >= 0 else -ux
            d = hxr if hxr >= 0 else -hxr
            if d < a:
                a = d
            p = (a >> 2) * (a >> 2)
            r3 = F.ramp_q15(-p, -self.rproj_hi, -self.rproj_lo)
            if r3 < r:
                r = r3
            d = rr - self.prev_rate[5]
            self.prev_rate[5] = rr
            if d < 0:
                d = -d
            r3 = F.ramp_q15(d, (self.racc_lo * dt_us) >> 16, ((self.racc_hi * dt_us) >> 16) + 1)
            if r3 < r:
                r = r3
            r3 = F.ramp_q15(rr if rr >= 0 else -rr, self.rate_lo, self.rate_hi)
            if r3 < r:
                r = r3
            if self.mode != F.MODE_ADAPTIVE:
                r = 0  # the benchmark's baselines: plain gyro integration
            self.rot_rel = r
            if r > 0:
                # rotation error = angle(u_pred) - angle(u_meas) (u_meas = (ux, ty))
                e = F.atan2_e4(ux * hyr - ty * hxr, ux * hxr + ty * hyr)
                rot += F.mul_q15(F.mul_q15(r, self.beta_max), e)
            lim = self.rot_limit
            if rot > lim:
                rot = lim
            elif rot < -lim:
                rot = -lim
            self.rot = rot
            self.thumb_bend_e4 = self.avg[4].update(th)
            self.thumb_rot_e4 = self.avg[5].update(rot)
        if self.zero_left > 0:
            self._zero_sample(imus)
        elif self.rest_loops > 0:
            self._rest(imus)
