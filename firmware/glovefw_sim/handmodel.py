# Hand-motion model: true joint angles and wrist motion -> what each JY61P
# and the Hall sensor would read.
#
# Frames follow firmware/glovefw/fusion.py: x distal, z dorsal, y = z x x.
# A finger is a hinge chain about its y axis (MCP, PIP, DIP share the bend as
# 45/35/20 %); the fingertip IMU sits on the distal phalanx, so fast flexion
# gives it real tangential and centripetal acceleration. The thumb IMU's
# orientation is R_hand * R_z(rot) * R_y(bend). Each IMU's specific force is
# R^T (a_point + g) (a_point by central differences of its world position) and
# its body rate comes from R^T dR/dt; then bias, white noise, rounding to the
# JY61P's int16 LSB (16 g / 2000 deg/s full scale) and saturation.
#
# Hall: 49E on the thumb pad at 3.3 V, magnet on the index tip. Field
# B = b_contact_g * (d0 / (d + d0))**3 for a magnet-pad distance d (mm);
# output = quiescent + sensitivity * B, then ADC noise and 1 mV rounding.
import math

from glovefw_sim.rng import Rng

G = 9.80665
ACC_LSB_PER_G = 2048.0
GYRO_LSB_PER_DPS = 32768.0 / 2000.0
_D2R = math.pi / 180.0

FINGER_BASE = ((0.092, 0.028, 0.0), (0.095, 0.008, 0.0), (0.090, -0.012, 0.0), (0.082, -0.030, 0.0))
FINGER_SEG = ((0.045, 0.026, 0.021), (0.050, 0.030, 0.022), (0.047, 0.028, 0.021), (0.038, 0.022, 0.019))
JOINT_SPLIT = (0.45, 0.35, 0.20)
HAND_IMU = (0.055, 0.0, 0.022)
THUMB_BASE = (0.030, 0.040, -0.015)
THUMB_TIP = (0.045, 0.0, 0.008)
IMU_Z_OFFSET = 0.007


def rx(a):
    c, s = math.cos(a), math.sin(a)
    return ((1.0, 0.0, 0.0), (0.0, c, -s), (0.0, s, c))


def ry(a):
    c, s = math.cos(a), math.sin(a)
    return ((c, 0.0, s), (0.0, 1.0, 0.0), (-s, 0.0, c))


def rz(a):
    c, s = math.cos(a), math.sin(a)
    return ((c, -s, 0.0), (s, c, 0.0), (0.0, 0.0, 1.0))


def mm(a, b):
    # written out (not sum() over generators): the model runs for minutes of samples in the bench
    a0, a1, a2 = a
    b0, b1, b2 = b
    return (
        (
            a0[0] * b0[0] + a0[1] * b1[0] + a0[2] * b2[0],
            a0[0] * b0[1] + a0[1] * b1[1] + a0[2] * b2[1],
            a0[0] * b0[2] + a0[1] * b1[2] + a0[2] * b2[2],
        ),
        (
            a1[0] * b0[0] + a1[1] * b1[0] + a1[2] * b2[0],
            a1[0] * b0[1] + a1[1] * b1[1] + a1[2] * b2[1],
            a1[0] * b0[2] + a1[1] * b1[2] + a1[2] * b2[2],
        ),
        (
            a2[0] * b0[0] + a2[1] * b1[0] + a2[2] * b2[0],
            a2[0] * b0[1] + a2[1] * b1[1] + a2[2] * b2[1],
            a2[0] * b0[2] + a2[1] * b1[2] + a2[2] * b2[2],
        ),
    )


def mv(a, v):
    return (
        a[0][0] * v[0] + a[0][1] * v[1] + a[0][2] * v[2],
        a[1][0] * v[0] + a[1][1] * v[1] + a[1][2] * v[2],
        a[2][0] * v[0] + a[2][1] * v[1] + a[2][2] * v[2],
    )


def mtv(a, v):
    """a^T v"""
    return (
        a[0][0] * v[0] + a[1][0] * v[1] + a[2][0] * v[2],
        a[0][1] * v[0] + a[1][1] * v[1] + a[2][1] * v[2],
        a[0][2] * v[0] + a[1][2] * v[1] + a[2][2] * v[2],
    )


def add(a, b):
    return (a[0] + b[0], a[1] + b[1], a[2] + b[2])


class Pose:
    """True state of the hand at one instant (degrees, metres, mm)."""

    def __init__(self):
        self.roll_deg = 0.0  # hand orientation: R_hand = Rz(yaw) Ry(pitch) Rx(roll)
        self.pitch_deg = 0.0
        self.yaw_deg = 0.0
        self.wrist = [0.0, 0.0, 0.0]
        self.bends_deg = [0.0, 0.0, 0.0, 0.0]  # index, middle, ring, little
        self.thumb_bend_deg = 0.0
        self.thumb_rot_deg = 0.0
        self.pinch_mm = 40.0  # magnet (index tip) to Hall (thumb pad)

    def copy_from(self, o):
        self.roll_deg, self.pitch_deg, self.yaw_deg = o.roll_deg, o.pitch_deg, o.yaw_deg
        self.wrist = list(o.wrist)
        self.bends_deg = list(o.bends_deg)
        self.thumb_bend_deg, self.thumb_rot_deg, self.pinch_mm = o.thumb_bend_deg, o.thumb_rot_deg, o.pinch_mm


def _smooth(x):
    if x <= 0:
        return 0.0
    if x >= 1:
        return 1.0
    return x * x * (3 - 2 * x)


def _clench(t, period, ramp):
    """0 -> 1 in `ramp` s, hold, 1 -> 0 in `ramp` s, hold; period `period` s."""
    u = t % period
    half = period / 2
    if u < half:
        return _smooth(u / ramp)
    return 1.0 - _smooth((u - half) / ramp)


def m_rest(t, p):
    pass


def m_slow_flexion(t, p):
    for k in range(4):
        p.bends_deg[k] = 45.0 * (1 - math.cos(2 * math.pi * t / 4.0 + 0.4 * k))
    p.thumb_bend_deg = 20.0 * (1 - math.cos(2 * math.pi * t / 5.0))
    p.thumb_rot_deg = 15.0 * (1 - math.cos(2 * math.pi * t / 6.0))


def m_fast_flexion(t, p):
    c = _clench(t, 2.0, 0.35)
    for k in range(4):
        p.bends_deg[k] = 90.0 * c
    p.thumb_bend_deg = 50.0 * c
    p.thumb_rot_deg = 30.0 * c


def m_hand_rotation(t, p):
    p.bends_deg = [30.0, 40.0, 50.0, 60.0]
    p.thumb_bend_deg = 20.0
    p.thumb_rot_deg = 10.0
    p.roll_deg = 70.0 * math.sin(2 * math.pi * t / 2.5)
    p.pitch_deg = 40.0 * math.sin(2 * math.pi * t / 3.1)
    p.yaw_deg = 30.0 * math.sin(2 * math.pi * t / 3.7)
    p.wrist = [0.05 * math.sin(2 * math.pi * t / 2.0), 0.03 * math.sin(2 * math.pi * t / 1.7), 0.0]


def m_pinch(t, p):
    c = _clench(t, 3.0, 0.5)
    p.bends_deg = [10.0 + 35.0 * c, 5.0, 5.0, 5.0]
    p.thumb_bend_deg = 10.0 + 25.0 * c
    p.thumb_rot_deg = 5.0 + 35.0 * c
    p.pinch_mm = 40.0 * (1.0 - c)


def m_fast_flexion_continuous(t, p):
    """2 Hz +-40 deg about 45 deg, no holds (peak 503 deg/s, 6300 deg/s^2): the fingertip IMU
    never sees gravity alone. Thumb bend at 2 Hz too; thumb rotation a slow sweep from 0."""
    w = 2 * math.pi * 2.0
    for k in range(4):
        p.bends_deg[k] = 45.0 + 40.0 * math.sin(w * t + 0.3 * k)
    p.thumb_bend_deg = 25.0 + 15.0 * math.sin(w * t)
    p.thumb_rot_deg = 12.0 * (1 - math.cos(2 * math.pi * t / 3.0))


# The thumb-index pinch pose of the modelled user (what a per-user calibration measures)
PINCH_THUMB_ROT_DEG = 40.0
PINCH_THUMB_BEND_DEG = 35.0
PINCH_INDEX_DEG = 45.0
THUMB_SESSION_PERIOD_S = 10.0


def m_thumb_session(t, p):
    """Minutes of thumb work with the hand nearly flat (gravity cannot see the rotation):
    the thumb rotates continuously (two incommensurate sweeps), the fingers flex slowly,
    and every THUMB_SESSION_PERIOD_S the thumb and index close to the pinch pose, touch
    (Hall contact) for 0.8 s and open again. Each pinch lands within +-2 deg of the
    calibrated rotation (a real hand does not repeat exactly)."""
    rot = 22.0 * (1 - math.cos(2 * math.pi * t / 5.3)) + 6.0 * math.sin(2 * math.pi * t / 2.1)
    bend = 20.0 + 10.0 * math.sin(2 * math.pi * t / 3.7)
    for k in range(4):
        p.bends_deg[k] = 20.0 + 15.0 * math.sin(2 * math.pi * t / (4.1 + 0.7 * k) + k)
    p.roll_deg = 6.0 * math.sin(2 * math.pi * t / 7.3)
    p.pitch_deg = 5.0 * math.sin(2 * math.pi * t / 9.1)
    n = int(t // THUMB_SESSION_PERIOD_S)
    u = t - n * THUMB_SESSION_PERIOD_S
    c = _smooth((u - 7.0) / 0.8) - _smooth((u - 8.8) / 0.8)  # close 7.0-7.8 s, touch to 8.8 s, open
    pr = PINCH_THUMB_ROT_DEG + 2.0 * math.sin(1.7 * n + 0.5)
    p.thumb_rot_deg = rot + (pr - rot) * c
    p.thumb_bend_deg = bend + (PINCH_THUMB_BEND_DEG - bend) * c
    p.bends_deg[0] = p.bends_deg[0] + (PINCH_INDEX_DEG - p.bends_deg[0]) * c
    p.pinch_mm = 40.0 * (1.0 - c)


def m_demo(t, p):
    seg = int(t // 8.0) % 4
    u = t % 8.0
    (m_slow_flexion, m_pinch, m_fast_flexion, m_hand_rotation)[seg](u, p)


MOTIONS = {
    "rest": m_rest,
    "slow_flexion": m_slow_flexion,
    "fast_flexion": m_fast_flexion,
    "hand_rotation": m_hand_rotation,
    "pinch": m_pinch,
    "fast_flexion_continuous": m_fast_flexion_continuous,
    "thumb_session": m_thumb_session,
    "demo": m_demo,
}


class Trace:
    """Replay recorded poses: rows (t_s, index, middle, ring, little, thumb_bend, thumb_rot, pinch_mm
    [, roll, pitch, yaw]) in degrees/mm, linearly interpolated, looping."""

    def __init__(self, rows):
        if not rows:
            raise ValueError("empty trace")
        self.rows = [tuple(float(x) for x in r) for r in rows]
        self.t_end = self.rows[-1][0]

    def __call__(self, t, p):
        rows = self.rows
        if self.t_end > 0:
            t = t % self.t_end
        j = 0
        while j + 1 < len(rows) and rows[j + 1][0] <= t:
            j += 1
        a = rows[j]
        b = rows[j + 1] if j + 1 < len(rows) else a
        f = 0.0 if b[0] == a[0] else (t - a[0]) / (b[0] - a[0])
        v = [a[i] + (b[i] - a[i]) * f for i in range(len(a))]
        p.bends_deg = v[1:5]
        p.thumb_bend_deg, p.thumb_rot_deg, p.pinch_mm = v[5], v[6], v[7]
        if len(v) >= 11:
            p.roll_deg, p.pitch_deg, p.yaw_deg = v[8], v[9], v[10]


def motion_by_name(name):
    try:
        return MOTIONS[name]
    except KeyError:
        raise ValueError("unknown motion %r; choose one of %s" % (name, ", ".join(sorted(MOTIONS))))


class Noise:
    """JY61P-class sensor errors (the defaults are the benchmark's 'JY61P-class' set)."""

    def __init__(
        self,
        acc_sigma_g=0.004,
        gyro_sigma_dps=0.08,
        acc_bias_g=0.01,
        gyro_bias_dps=0.8,
        hall_sigma_uv=2000,
        gyro_bias_walk_dps_rt_s=0.02,
    ):
        self.acc_sigma_g = acc_sigma_g
        self.gyro_sigma_dps = gyro_sigma_dps
        self.acc_bias_g = acc_bias_g
        self.gyro_bias_dps = gyro_bias_dps
        self.hall_sigma_uv = hall_sigma_uv
        # gyro bias instability as a random walk (deg/s per sqrt(s)). MPU6050-class
        # gyros drift ~0.1-0.2 deg/s per degC; a glove warming by a few degC over
        # minutes moves the bias ~0.1 deg/s in 20 s, which 0.02 deg/s/sqrt(s)
        # matches (an assumption, UNCONFIRMED for the JY61P)
        self.gyro_bias_walk_dps_rt_s = gyro_bias_walk_dps_rt_s


NO_NOISE = Noise(0.0, 0.0, 0.0, 0.0, 0, 0.0)


class HandModel:
    """Evaluates a motion and produces raw sensor samples.

    motion: name or callable f(t_s, pose). sample(t) returns a list of six
    [ax, ay, az, gx, gy, gz] raw int lists (hand, thumb, index, middle, ring,
    little) and sets self.hall_uv; self.pose is the true pose at t.
    """

    H = 1e-3

    def __init__(
        self,
        motion="rest",
        seed=1,
        noise=None,
        mount_pitch_deg=None,
        hall_quiescent_uv=1650000,
        hall_uv_per_g=900,
        hall_b_contact_g=450.0,
        hall_d0_mm=6.0,
    ):
        self.motion = motion_by_name(motion) if isinstance(motion, str) else motion
        self.rng = Rng(seed)
        self.noise = noise if noise is not None else Noise()
        n = self.noise
        r = self.rng
        self.acc_bias = [[r.gauss(n.acc_bias_g) * ACC_LSB_PER_G for _ in range(3)] for _ in range(6)]
        self.gyro_bias = [[r.gauss(n.gyro_bias_dps) * GYRO_LSB_PER_DPS for _ in range(3)] for _ in range(6)]
        self.mount = [ry((mount_pitch_deg[i] if mount_pitch_deg else 0.0) * _D2R) for i in range(6)]
        self.hall_q = hall_quiescent_uv
        self.hall_s = hall_uv_per_g
        self.hall_b = hall_b_contact_g
        self.hall_d0 = hall_d0_mm
        self.pose = Pose()
        self._p = [Pose(), Pose(), Pose()]
        self.raw = [[0] * 6 for _ in range(6)]
        self._t_last = None
        self.hall_uv = hall_quiescent_uv
        self.true_hall_uv = hall_quiescent_uv

    def pose_at(self, t, p=None):
        p = p or Pose()
        base = Pose()
        p.copy_from(base)
        self.motion(t, p)
        return p

    def frames(self, p):
        """World (R, position) of the six IMUs for pose p."""
        rh = mm(mm(rz(p.yaw_deg * _D2R), ry(p.pitch_deg * _D2R)), rx(p.roll_deg * _D2R))
        w = p.wrist
        out = [(mm(rh, self.mount[0]), add(w, mv(rh, HAND_IMU)))]
        rel = mm(rz(p.thumb_rot_deg * _D2R), ry(p.thumb_bend_deg * _D2R))
        pt = add(THUMB_BASE, mv(rel, THUMB_TIP))
        out.append((mm(mm(rh, rel), self.mount[1]), add(w, mv(rh, pt))))
        for k in range(4):
            th = p.bends_deg[k] * _D2R
            seg = FINGER_SEG[k]
            pos = FINGER_BASE[k]
            cum = 0.0
            for j in range(3):
                cum += th * JOINT_SPLIT[j]
                ln = seg[j] if j < 2 else seg[j] * 0.5
                pos = add(pos, mv(ry(cum), (ln, 0.0, IMU_Z_OFFSET if j == 2 else 0.0)))
            out.append((mm(mm(rh, ry(th)), self.mount[2 + k]), add(w, mv(rh, pos))))
        return out

    def hall_field_g(self, d_mm):
        d = d_mm if d_mm > 0 else 0.0
        return self.hall_b * (self.hall_d0 / (d + self.hall_d0)) ** 3

    def sample(self, t):
        h = self.H
        pm, p0, pp = self._p
        self.pose_at(t - h, pm)
        self.pose_at(t, p0)
        self.pose_at(t + h, pp)
        self.pose.copy_from(p0)
        fm, f0, fp = self.frames(pm), self.frames(p0), self.frames(pp)
        n = self.noise
        r = self.rng
        walk = n.gyro_bias_walk_dps_rt_s
        if walk and self._t_last is not None and t > self._t_last:
            sd = walk * math.sqrt(t - self._t_last) * GYRO_LSB_PER_DPS
            for gb in self.gyro_bias:
                for k in range(3):
                    gb[k] += r.gauss(sd)
        self._t_last = t
        for i in range(6):
            R, x0 = f0[i]
            Rm, xm = fm[i]
            Rp, xp = fp[i]
            acc_w = tuple((xp[k] - 2 * x0[k] + xm[k]) / (h * h) for k in range(3))
            f = mtv(R, (acc_w[0], acc_w[1], acc_w[2] + G))
            dR = tuple(tuple((Rp[a][b] - Rm[a][b]) / (2 * h) for b in range(3)) for a in range(3))
            O = mm(tuple(tuple(R[b][a] for b in range(3)) for a in range(3)), dR)  # R^T dR
            w = ((O[2][1] - O[1][2]) * 0.5, (O[0][2] - O[2][0]) * 0.5, (O[1][0] - O[0][1]) * 0.5)
            raw = self.raw[i]
            ab = self.acc_bias[i]
            gb = self.gyro_bias[i]
            for k in range(3):
                a = f[k] / G * ACC_LSB_PER_G + ab[k] + r.gauss(n.acc_sigma_g) * ACC_LSB_PER_G
                g = w[k] / _D2R * GYRO_LSB_PER_DPS + gb[k] + r.gauss(n.gyro_sigma_dps) * GYRO_LSB_PER_DPS
                raw[k] = _sat(a)
                raw[3 + k] = _sat(g)
        v = self.hall_q + self.hall_s * self.hall_field_g(p0.pinch_mm)
        self.true_hall_uv = int(v)
        v += r.gauss(n.hall_sigma_uv) if n.hall_sigma_uv else 0.0
        self.hall_uv = int(round(v / 1000.0)) * 1000  # read_uv has millivolt resolution
        return self.raw


def _sat(x):
    v = int(math.floor(x + 0.5))
    if v > 32767:
        return 32767
    if v < -32768:
        return -32768
    return v
