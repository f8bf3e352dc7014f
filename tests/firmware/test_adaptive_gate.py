"""The adaptive weight on the firmware loop: whole-hand rotation with still fingers
leans on the gyro (down to the acc_weight_floor), and the accelerometer weight comes
back once the hand stops."""

from __future__ import annotations

import math

from glovefw.defaults import DEFAULTS
from glovefw.link import Link
from glovefw_sim.fakes import NullTx, QueueRx
from glovefw_sim.handmodel import Noise, _smooth
from glovefw_sim.rig import Rig


def rotate_then_stop(t, p):
    p.bends_deg = [30.0, 40.0, 50.0, 60.0]
    if 2.0 <= t < 6.0:  # roll and pitch the whole hand, fingers still
        u = _smooth((t - 2.0) / 0.3) * (1 - _smooth((t - 5.7) / 0.3))
        p.roll_deg = 50.0 * math.sin(2 * math.pi * (t - 2.0) / 2.0) * u
        p.pitch_deg = 30.0 * math.sin(2 * math.pi * (t - 2.0) / 1.6) * u


def test_whole_hand_rotation_leans_on_the_gyro_and_the_accelerometer_returns_after_it():
    rig = Rig(Link(NullTx(), QueueRx()), motion=rotate_then_stop, seed=2, noise=Noise(), collect=False)
    rig.app.on_tick = None
    fu = rig.app.fusion
    beta_max = fu.beta_pt.value(10000)  # full weight of a 10 ms step: dt / time_constant_s
    floor = round(DEFAULTS["fusion"]["acc_weight_floor"] * beta_max)
    moving, after, bends = [], [], []
    now = 0
    for _i in range(900):
        now += 10000
        rig.push(now / 1e6)
        rig.app.step(now)
        t = rig.t_s
        w = [f.beta for f in fu.filt[1:]]
        if 2.5 <= t < 5.5:
            moving += w
        elif t >= 7.0:
            after += w
        if t >= 1.5:
            bends.append([b / 1e4 for b in fu.bend_e4])
    # rotating: nearly all steps at the floor (the gyro carries the bend)
    at_floor = sum(1 for w in moving if w <= floor + 1) / len(moving)
    assert at_floor >= 0.9, at_floor
    # still again: the accelerometer has its full weight
    assert all(w == beta_max for w in after)
    # and the rotation did not move the reported bends by more than 3 deg
    for k, ref in enumerate((30.0, 40.0, 50.0, 60.0)):
        assert max(abs(b[k] - ref) for b in bends) <= 3.0
