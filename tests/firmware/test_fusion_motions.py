"""The finger fusion on the firmware loop (App.step on replayed hand-model traces with ground truth).

Regressions for issue 14 (an independent evaluation, its numbers in the names): continuous
fast flexion read 7.9 deg RMS (the fingertip's own acceleration in the accelerometer angle,
and a gyro integration half a step ahead), 200 Hz behaved unlike 100 Hz (settings per loop
iteration), the online bias wound up from a cold start, and the thumb rotation drifted
10-19 deg RMS over minutes with a flat hand. Short single-seed runs here; the benchmark
(tests/bench/bench_glove.py) runs minutes, several seeds and the baselines.
"""

from __future__ import annotations

import math

import pytest

from glovefw.defaults import DEFAULTS
from glovefw.link import Link
from glovefw_sim.fakes import BufferTx, QueueRx
from glovefw_sim.handmodel import NO_NOISE, PINCH_THUMB_ROT_DEG, _smooth
from glovefw_sim.traces import Recording, run_app
from glovity.devices.glove.link import state_from_decoded
from glovity.protocol import codec

LSB_DPS = 32768 / 2000


def rms_from(rec, out, cols, skip_s=1.0):
    i0 = int((rec.t0_s + skip_s) * rec.hz)
    e = [out[i][k] - rec.truth[i][k] for i in range(i0, len(out)) for k in cols]
    return math.sqrt(sum(x * x for x in e) / len(e))


FINGERS = (0, 1, 2, 3)


@pytest.mark.parametrize("hz", [100, 200])
def test_continuous_fast_flexion_reads_within_3_deg_rms_not_7_9_from_a_cold_start(hz):
    rec = Recording("fast_flexion_continuous", hz, 8.0, seed=4)
    out, _ = run_app(rec)
    assert rms_from(rec, out, FINGERS) <= 3.0
    # and the fingertip's own acceleration is what had to go: without the compensation
    no_comp, _ = run_app(rec, {"fusion.imu_distance_m": [0.0] * 5, "fusion.imu_height_m": [0.0] * 5})
    assert rms_from(rec, no_comp, FINGERS) >= 2 * rms_from(rec, out, FINGERS)


def _jump(t, p):
    # the accelerometer sees a new bend between two samples, the gyro sees nothing:
    # what follows is the complementary filter's own time constant
    # (between the model's samples at both rates, so no gyro spike carries it)
    p.bends_deg = [20.0 if t >= 1.0025 else 0.0] * 4


def test_time_constant_is_in_seconds_so_100_and_200_hz_converge_alike():
    tau = {}
    for hz in (100, 200):
        rec = Recording(_jump, hz, 3.0, seed=1, noise=NO_NOISE)
        out, _ = run_app(rec, {"fusion.startup_s": 0.0, "fusion.bias_time_constant_s": 0.0})  # P only
        # time from the jump until the bend covers 1 - 1/e of it
        i = next(i for i in range(hz, len(out)) if out[i][0] >= 20.0 * (1 - math.exp(-1)))
        tau[hz] = i / hz - 1.0
    want = DEFAULTS["fusion"]["time_constant_s"]
    assert abs(tau[100] - want) <= 0.05 and abs(tau[200] - want) <= 0.05, tau
    assert abs(tau[100] - tau[200]) <= 0.02, tau  # regression: per-step alpha halved it at 200 Hz


def _bias_probe(app):
    return [f.bias / 64 / LSB_DPS for f in app.fusion.filt[1:]]


@pytest.mark.parametrize("motion", ["slow_flexion", "hand_rotation"])
def test_cold_start_converges_within_1_s_and_the_bias_does_not_wind_up(motion):
    # switched on while the hand moves: no rest, no ZERO, unknown gyro biases
    rec = Recording(motion, 100, 12.0, seed=6)
    out, probes = run_app(rec, probe=_bias_probe)
    hz = rec.hz
    first = [out[i][k] - rec.truth[i][k] for i in range(hz, 2 * hz) for k in FINGERS]
    assert math.sqrt(sum(e * e for e in first) / len(first)) <= 2.0
    # regression: the estimate ran to -0.93 deg/s against a true -0.38 while converging
    for i, est in enumerate(probes):
        gb = rec.gyro_bias[i]
        for k in range(4):
            true = (gb[2 + k][1] - gb[0][1]) / LSB_DPS
            assert abs(est[k] - true) <= abs(true) + 0.25, (i, k, est[k], true)


def _states(rec, overrides=None):
    """Decoded STATE frames (host codec) per loop, as GloveState."""
    tx = BufferTx()
    dec = codec.StreamDecoder()
    states = []

    def probe(app):
        for d in dec.feed(tx.take()):
            if d.name == "STATE":
                states.append(state_from_decoded(d, d.seq, 0.0, 0.0))
        return app.fusion.anchors

    _, anchors = run_app(rec, overrides, probe=probe, link=Link(tx, QueueRx()))
    assert len(states) == len(rec.raw)
    return states, anchors


def test_thumb_rotation_is_reanchored_at_every_pinch_instead_of_drifting():
    rec = Recording("thumb_session", 100, 40.0, seed=2)
    states, anchors = _states(rec)
    err = [s.thumb_rot_deg - rec.truth[i][5] for i, s in enumerate(states) if i >= 100]
    # 40 s from a cold start (the bias is learnt from the anchors; the benchmark's 3-minute
    # sessions meet 3 deg): well under the 10-19 deg it drifted
    assert math.sqrt(sum(e * e for e in err) / len(err)) <= 4.0
    assert anchors[-1] >= 4  # one per pinch (every 10 s)
    # the drift bound in STATE: at most the pinch tolerance at contact, growing between pinches
    drift = [s.thumb_rot_drift_deg for s in states]
    contact = [drift[i] for i in range(len(states)) if states[i].pinch >= 1.0 and i > 100]
    assert contact and max(contact) <= 2.0
    assert max(drift) >= 3.0
    without, _ = _states(rec, {"fusion.pinch_anchor_s": 0.0})
    err0 = [s.thumb_rot_deg - rec.truth[i][5] for i, s in enumerate(without) if i >= 100]
    assert math.sqrt(sum(e * e for e in err0) / len(err0)) >= 2 * math.sqrt(sum(e * e for e in err) / len(err))


def _pinch_after_rotating(t, p):
    # the user rotates the thumb to the calibrated pinch rotation and touches the index
    c = _smooth((t - 0.5) / 1.0)
    p.thumb_rot_deg = PINCH_THUMB_ROT_DEG * c
    p.thumb_bend_deg = 30.0 * c
    p.pinch_mm = 40.0 * (1 - c)


def test_a_flat_still_hand_anchors_the_thumb_rotation_to_zero():
    def flat_after_drift(t, p):
        # the thumb turns away and back while the gyro is biased, then the hand rests flat
        p.thumb_rot_deg = 30.0 * math.sin(math.pi * t / 4.0) if t < 4.0 else 0.0

    rec = Recording(flat_after_drift, 100, 8.0, seed=3)
    states, anchors = _states(rec, {"fusion.rest_s": 1.0, "fusion.flat_anchor": True})
    assert anchors[-1] >= 1
    assert abs(states[-1].thumb_rot_deg) <= 0.5 and states[-1].thumb_rot_drift_deg <= 2.5
