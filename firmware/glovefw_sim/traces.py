# Recorded sensor traces with ground truth, and their replay through the firmware App.
#
# record() samples the hand model at a fixed rate and keeps, per sample, the six
# IMUs' raw words, the Hall reading, the true pose and the true gyro biases; the
# same recording then runs through any filter (the firmware, the benchmark's
# baselines). Replay stands in for HandModel in a Rig, so the firmware runs
# exactly as on the glove (App.step per loop). Pure Python (no numpy).
from glovefw.config import Config
from glovefw_sim.handmodel import HandModel, Noise, Pose, _smooth, motion_by_name

BLEND_S = 1.0


def with_rest(motion, rest_s):
    """rest_s of a flat, still hand, then a 1 s blend into the motion; rest_s = 0: the motion from t = 0
    (a cold start: the glove is switched on while the hand moves)."""
    if rest_s <= 0:
        return motion

    def f(t, p):
        if t < rest_s:
            return
        if t < rest_s + BLEND_S:
            q = Pose()
            motion(0.0, q)
            c = _smooth((t - rest_s) / BLEND_S)
            p.bends_deg = [c * b for b in q.bends_deg]
            p.thumb_bend_deg = c * q.thumb_bend_deg
            p.thumb_rot_deg = c * q.thumb_rot_deg
            p.pinch_mm = 40.0 + c * (q.pinch_mm - 40.0)
            p.roll_deg, p.pitch_deg, p.yaw_deg = c * q.roll_deg, c * q.pitch_deg, c * q.yaw_deg
            return
        motion(t - rest_s - BLEND_S, p)

    return f


class Recording:
    """raw[i]: six [ax, ay, az, gx, gy, gz]; truth[i]: index, middle, ring, little, thumb bend,
    thumb rotation (deg); hall[i] (uV); gyro_bias[i]: six [x, y, z] true biases (raw LSB).
    t0_s: when the motion itself starts (after the rest and blend)."""

    def __init__(self, motion, hz, seconds, seed, rest_s=0.0, noise=None):
        fn = motion_by_name(motion) if isinstance(motion, str) else motion
        self.name = motion if isinstance(motion, str) else getattr(motion, "__name__", "motion")
        self.hz = hz
        self.seed = seed
        self.rest_s = rest_s
        self.t0_s = rest_s + BLEND_S if rest_s > 0 else 0.0
        m = HandModel(with_rest(fn, rest_s), seed=seed, noise=noise if noise is not None else Noise())
        n = int(round((self.t0_s + seconds) * hz))
        self.raw, self.truth, self.hall, self.gyro_bias = [], [], [], []
        for i in range(n):
            r = m.sample(i / hz)
            self.raw.append([list(x) for x in r])
            p = m.pose
            self.truth.append(list(p.bends_deg) + [p.thumb_bend_deg, p.thumb_rot_deg])
            self.hall.append(m.hall_uv)
            self.gyro_bias.append([list(b) for b in m.gyro_bias])

    def __len__(self):
        return len(self.raw)


class Replay:
    """A HandModel stand-in for Rig: sample(t) returns the recorded sample nearest t."""

    def __init__(self, rec):
        self.rec = rec
        self.hall_uv = rec.hall[0]

    def sample(self, t):
        rec = self.rec
        i = int(t * rec.hz + 0.5)
        if i >= len(rec.raw):
            i = len(rec.raw) - 1
        self.hall_uv = rec.hall[i]
        return rec.raw[i]


def run_app(rec, overrides=None, probe=None, link=None):
    """The firmware App over a recording, one App.step per sample at the recording's rate.

    overrides: {"fusion.key": value} applied before validation (all at once). Returns
    (outputs, probes): per sample [index, middle, ring, little, thumb bend, thumb rotation] in
    deg from the fusion, and probe(app) per sample when given."""
    from glovefw.config import validate
    from glovefw.link import Link
    from glovefw_sim.fakes import NullTx, QueueRx
    from glovefw_sim.rig import Rig

    cfg = Config("/nonexistent/config.json")
    cfg.data["loop_hz"] = rec.hz
    for k, v in (overrides or {}).items():
        sec, key = k.split(".", 1)
        cfg.data[sec][key] = v
    validate(cfg.data)
    rig = Rig(link or Link(NullTx(), QueueRx()), model=Replay(rec), cfg=cfg, collect=False)
    app = rig.app
    app.on_tick = None
    fu = app.fusion
    period = 1000000 // rec.hz
    out = []
    probes = []
    now = 0
    for i in range(len(rec.raw)):
        rig.push(i / rec.hz)
        now += period
        app.step(now)
        b = fu.bend_e4
        out.append([b[0] / 1e4, b[1] / 1e4, b[2] / 1e4, b[3] / 1e4, fu.thumb_bend_e4 / 1e4, fu.thumb_rot_e4 / 1e4])
        if probe is not None:
            probes.append(probe(app))
    return out, probes
