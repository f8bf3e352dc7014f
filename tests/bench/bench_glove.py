#!/usr/bin/env python3
"""Glove benchmark: finger fusion against two baselines, twin stream rate, firmware loop cost.

1. Accuracy on synthetic traces with ground truth (firmware/glovefw_sim: JY61P-class
   noise, gyro bias and its random walk, int16 quantisation) of five motion classes:
   slow flexion, continuous fast flexion (2 Hz +-40 deg, no holds), whole-hand rotation
   with still fingers, pinch and release, and a 3-minute thumb session (the thumb rotating
   with a nearly flat hand, a pinch every 10 s). Each at 100 and 200 Hz, from a cold start
   (switched on while moving) and after a 2 s rest, over several seeds (mean and worst).
   Filters on the same recording:
     ours         the firmware App, one App.step per sample exactly as on the glove (DEFAULTS)
     fixed-alpha  relative complementary filter, tau 0.5 s, float64; gyro biases from the rest
                  (none at a cold start); thumb rotation by gyro integration
     imufusion    x-io Fusion AHRS (PyPI imufusion) per IMU with its gyro-bias estimator; bends
                  from the relative rotations (the best setting of a small grid, see IMUFUSION)
   Targets: ours beats both baselines on every row; continuous fast flexion <= 3 deg and
   slow flexion <= 0.5 deg finger-bend RMS; thumb session thumb-rotation RMS <= 3 deg;
   cold start converged within 1 s; no bias wind-up.
2. Ablations on the firmware (what each part buys): no lever-arm compensation, gating
   instead of compensation, the paper's 6-sample moving average.
3. The glove twin's stream through GloveLink at 100 and 200 Hz (--duration-s each).
4. The firmware loop on the MicroPython unix and 32-bit wasm ports: allocations and time.

Needs imufusion (bench-only): `make bench` installs the `bench` extra of host/.
The targets end in one targets.Report table; exits 1 when one is missed.

usage: bench_glove.py [--seeds 3,5,11] [--motion-s 60] [--session-s 180] [--duration-s 30]
                      [--skip-ablations] [--skip-stream] [--skip-mp]
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "firmware"))
sys.path.insert(0, str(REPO / "tests" / "firmware"))
sys.path.insert(0, str(REPO / "host" / "src"))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from glovefw.defaults import DEFAULTS  # noqa: E402
from targets import Report  # noqa: E402
from glovefw_sim.handmodel import NO_NOISE  # noqa: E402
from glovefw_sim.traces import Recording, run_app  # noqa: E402

LSB_G = 2048.0
LSB_DPS = 32768.0 / 2000.0
CLASSES = ("slow_flexion", "fast_flexion_continuous", "hand_rotation", "pinch", "thumb_session")
SHORT = {
    "slow_flexion": "slow flexion",
    "fast_flexion_continuous": "fast flex 2Hz",
    "hand_rotation": "hand rotation",
    "pinch": "pinch",
    "thumb_session": "thumb session",
}
REST_S = 2.0
SKIP_S = 1.0  # the convergence allowance after power-up or the end of the rest blend
FIXED_TAU_S = 0.5
# imufusion: gain 1.0 without acceleration rejection was the best mean over these motion
# classes of gain {0.2, 0.5, 1, 2} x rejection {off, 10 deg, 20 deg} (rejection with its
# 5 s timeout made fast flexion much worse: 19 deg)
IMUFUSION = dict(gain=1.0, acceleration_rejection=0, rejection_timeout=0)
TARGETS = {"fast_flexion_continuous": 3.0, "slow_flexion": 0.5, "thumb_session": 3.0}

NOISE_NOTE = """sensor model (glovefw_sim Noise(), per axis and IMU, "JY61P-class"): gyro white 0.08 deg/s rms,
bias N(0, 0.8 deg/s) + random walk 0.02 deg/s/sqrt(s), 2000 deg/s full scale; acc white 0.004 g rms,
bias N(0, 0.01 g), 16 g full scale; int16. No JY61P datasheet: MPU-6050-class figures (InvenSense
PS-MPU-6000A-00), the walk and the acc bias are assumptions (UNCONFIRMED)."""


def rms(x):
    return float(np.sqrt(np.mean(np.square(x))))


def metric(cls):
    return "thumb rot" if cls == "thumb_session" else "fingers"


def errors(rec, out):
    """RMS errors from SKIP_S after the motion starts: fingers (all four), thumb bend, thumb rotation."""
    truth = np.asarray(rec.truth)
    out = np.asarray(out)
    i0 = int((rec.t0_s + SKIP_S) * rec.hz)
    e = out[i0:] - truth[i0:]
    return {
        "fingers": rms(e[:, :4]),
        "fingers_max": float(np.abs(e[:, :4]).max()),
        "thumb bend": rms(e[:, 4]),
        "thumb rot": rms(e[:, 5]),
    }


def convergence(rec, out):
    """Cold start: RMS over the second after the 1 s allowance vs the RMS of the rest of the run."""
    truth = np.asarray(rec.truth)
    out = np.asarray(out)
    hz = rec.hz
    e = out[:, :4] - truth[:, :4]
    return rms(e[hz : 2 * hz]), rms(e[2 * hz :])


# -- baselines ---------------------------------------------------------------------
def rest_bias(rec):
    if rec.rest_s <= 0:
        return np.zeros((6, 3))
    k = int(rec.rest_s * rec.hz)
    return np.asarray(rec.raw[5:k], dtype=float)[:, :, 3:].mean(axis=0)


def run_fixed_alpha(rec):
    """theta = alpha*(theta + w*dt) + (1 - alpha)*theta_acc with alpha = tau/(tau + dt), float64."""
    dt = 1.0 / rec.hz
    alpha = FIXED_TAU_S / (FIXED_TAU_S + dt)
    raw = np.asarray(rec.raw, dtype=float)
    acc = (raw[:, :, :3] / LSB_G).tolist()
    gyr = ((raw[:, :, 3:] - rest_bias(rec)) / LSB_DPS).tolist()
    out = []
    th = [0.0] * 5
    rot = 0.0
    d2r = math.pi / 180
    for i in range(len(raw)):
        h = acc[i][0]
        hg = gyr[i][0]
        row = [0.0] * 6
        for k in range(4):
            t = acc[i][2 + k]
            a = math.degrees(math.atan2(h[0] * t[2] - h[2] * t[0], h[0] * t[0] + h[2] * t[2]))
            th[k] = alpha * (th[k] + (gyr[i][2 + k][1] - hg[1]) * dt) + (1 - alpha) * a
            row[k] = th[k]
        cr, sr = math.cos(rot * d2r), math.sin(rot * d2r)
        cb, sb = math.cos(th[4] * d2r), math.sin(th[4] * d2r)
        tg = gyr[i][1]
        t = acc[i][1]
        hxr = cr * h[0] + sr * h[1]
        a = math.degrees(math.atan2(hxr * t[2] - h[2] * t[0], hxr * t[0] + h[2] * t[2]))
        th[4] = alpha * (th[4] + (tg[1] - (cr * hg[1] - sr * hg[0])) * dt) + (1 - alpha) * a
        rot += (cb * tg[2] - sb * tg[0] - hg[2]) * dt
        row[4] = th[4]
        row[5] = rot
        out.append(row)
    return out


def run_imufusion(rec):
    import imufusion

    ahrs, bias = [], []
    for _ in range(6):
        a = imufusion.Ahrs()
        a.set_settings(
            imufusion.AhrsSettings(
                sample_rate=rec.hz,
                convention=imufusion.CONVENTION_NWU,
                gyroscope_range=2000,
                magnetic_rejection=0,
                **IMUFUSION,
            )
        )
        ahrs.append(a)
        b = imufusion.Bias()
        b.set_settings(imufusion.BiasSettings(sample_rate=rec.hz))
        bias.append(b)
    raw = np.asarray(rec.raw, dtype=float)
    acc = raw[:, :, :3] / LSB_G
    gyr = raw[:, :, 3:] / LSB_DPS
    out = np.empty((len(raw), 6))
    R = [None] * 6
    for i in range(len(raw)):
        for k in range(6):
            ahrs[k].update_no_magnetometer(bias[k].update(gyr[i, k]), acc[i, k])
            R[k] = imufusion.quaternion_to_matrix(ahrs[k].get_quaternion())
        rh = R[0].T
        for k in range(4):
            m = rh @ R[2 + k]  # = R_y(bend)
            out[i, k] = math.degrees(math.atan2(m[0, 2], m[0, 0]))
        m = rh @ R[1]  # = R_z(rot) R_y(bend)
        out[i, 4] = math.degrees(math.atan2(-m[2, 0], m[2, 2]))
        out[i, 5] = math.degrees(math.atan2(-m[0, 1], m[1, 1]))
    return out


def _bias_probe(app):
    return [f.bias / 64.0 / LSB_DPS for f in app.fusion.filt[1:]]


# -- 1. accuracy ---------------------------------------------------------------------
def accuracy(rep, seeds, motion_s, session_s):
    print(
        "== 1. bend accuracy, deg RMS from %.0f s after the motion starts; mean (worst) over seeds %s" % (SKIP_S, seeds)
    )
    print(NOISE_NOTE)
    print(
        "   metric: 'fingers' = the four finger bends; 'thumb rot' = thumb rotation. Columns after 'imufusion':\n"
        "   our thumb bend / thumb rotation RMS (mean). cold = switched on while moving; rest = 2 s still first."
    )
    hdr = "%-14s %4s %-5s %-9s | %-13s %-13s %-13s | %5s %5s | %-7s %s" % (
        "motion",
        "Hz",
        "start",
        "metric",
        "ours",
        "fixed-alpha",
        "imufusion",
        "tbend",
        "trot",
        "target",
        "verdict",
    )
    print(hdr)
    print("-" * len(hdr))
    cold = []
    windup = []
    t_start = time.monotonic()
    for cls in CLASSES:
        seconds = session_s if cls == "thumb_session" else motion_s
        for hz in (100, 200):
            for rest in (0.0, REST_S):
                res = {"ours": [], "fixed-alpha": [], "imufusion": []}
                extra = []
                for seed in seeds:
                    rec = Recording(cls, hz, seconds, seed, rest)
                    out, probes = run_app(rec, probe=_bias_probe if rest == 0 else None)
                    e = errors(rec, out)
                    res["ours"].append(e[metric(cls)])
                    extra.append((e["thumb bend"], e["thumb rot"]))
                    if rest == 0 and cls != "thumb_session":
                        cold.append((cls, hz, seed) + convergence(rec, out))
                        est = np.asarray(probes)
                        gb = np.asarray(rec.gyro_bias)
                        tru = (gb[:, 2:, 1] - gb[:, 0:1, 1]) / LSB_DPS
                        windup.append((cls, hz, seed, float(np.abs(est - tru).max()), float(np.abs(tru).max())))
                    res["fixed-alpha"].append(errors(rec, run_fixed_alpha(rec))[metric(cls)])
                    res["imufusion"].append(errors(rec, run_imufusion(rec))[metric(cls)])
                mean = {k: float(np.mean(v)) for k, v in res.items()}
                worst = {k: float(np.max(v)) for k, v in res.items()}
                best_base = min(mean["fixed-alpha"], mean["imufusion"])
                verdict = []
                tag = "%s %d Hz %s" % (SHORT[cls], hz, "cold" if rest == 0 else "rest")
                good = rep.check(tag + ": ours minus the best baseline", mean["ours"] - best_base, "<", 0.0, "deg")
                verdict.append("beats" if good else "LOSES")
                lim = TARGETS.get(cls)
                if lim is not None:
                    met = rep.check(tag + ": ours " + metric(cls) + " RMS", mean["ours"], "<=", lim, "deg")
                    good &= met
                    verdict.append("target %s" % ("met" if met else "MISSED"))
                print(
                    "%-14s %4d %-5s %-9s | %-13s %-13s %-13s | %5.2f %5.2f | %-7s %s"
                    % (
                        SHORT[cls],
                        hz,
                        "cold" if rest == 0 else "rest",
                        metric(cls),
                        "%.2f (%.2f)" % (mean["ours"], worst["ours"]),
                        "%.2f (%.2f)" % (mean["fixed-alpha"], worst["fixed-alpha"]),
                        "%.2f (%.2f)" % (mean["imufusion"], worst["imufusion"]),
                        float(np.mean([x[0] for x in extra])),
                        float(np.mean([x[1] for x in extra])),
                        "<= %.1f" % lim if lim is not None else "-",
                        ", ".join(verdict) + ("" if good else "  FAIL"),
                    ),
                    flush=True,
                )
    # cold start: converged within 1 s (the second after it is no worse than the run), no wind-up
    worst_conv = max(cold, key=lambda c: c[3] - 1.5 * c[4] - 0.5)
    conv_ok = rep.check(
        "cold start: worst (RMS 1..2 s) - (1.5 x RMS after + 0.5 deg)",
        worst_conv[3] - 1.5 * worst_conv[4] - 0.5,
        "<=",
        0.0,
        "deg",
    )
    print(
        "target: cold start converged within 1 s (fingers RMS over 1..2 s <= 1.5 x the rest of the run + 0.5 deg): "
        "%s (worst %s %d Hz seed %d: %.2f vs %.2f deg)"
        % (
            "PASS" if conv_ok else "FAIL",
            SHORT[worst_conv[0]],
            worst_conv[1],
            worst_conv[2],
            worst_conv[3],
            worst_conv[4],
        )
    )
    w = max(windup, key=lambda x: x[3] - x[4])
    wind_ok = rep.check("cold start: worst bias error beyond the true bias", w[3] - w[4], "<=", 0.25, "deg/s")
    print(
        "target: no bias wind-up from a cold start (online relative-bias error never beyond the true bias + 0.25 deg/s): "
        "%s (worst %s %d Hz seed %d: error %.2f, true %.2f deg/s)"
        % ("PASS" if wind_ok else "FAIL", SHORT[w[0]], w[1], w[2], w[3], w[4])
    )
    print("   (section 1 took %.0f s)" % (time.monotonic() - t_start))


# -- lever-arm fit (the measured default of fusion.imu_distance_m / imu_height_m) -----------
def lever_fit():
    """Least squares of the fingertip's own acceleration against the flexion rate and its
    derivative on noiseless hand-model traces: IMU at (r, h) from the effective flexion axis."""
    recs = [Recording(m, 200, 8, 1, 0.0, noise=NO_NOISE) for m in ("fast_flexion_continuous", "slow_flexion")]
    rows = []
    for col, imu in ((4, 1), (0, 2), (1, 3), (2, 4), (3, 5)):
        M, y = [], []
        for rec in recs:
            raw = np.asarray(rec.raw, dtype=float)
            th = np.radians(np.asarray(rec.truth)[:, col])
            w = np.gradient(th, 1 / rec.hz)
            al = np.gradient(w, 1 / rec.hz)
            h = raw[:, 0, :3] / LSB_G
            t = raw[:, imu, :3] / LSB_G
            c, s = np.cos(th), np.sin(th)
            rx = (t[:, 0] - (c * h[:, 0] - s * h[:, 2])) * 9.80665
            rz = (t[:, 2] - (s * h[:, 0] + c * h[:, 2])) * 9.80665
            sl = slice(20, -20)
            M += [np.stack([-(w[sl] ** 2), al[sl]], 1), np.stack([-al[sl], -(w[sl] ** 2)], 1)]
            y += [rx[sl], rz[sl]]
        M = np.concatenate(M)
        y = np.concatenate(y)
        sol = np.linalg.lstsq(M, y, rcond=None)[0]
        rows.append((sol[0], sol[1], 1 - np.std(y - M @ sol) / np.std(y)))
    names = ("thumb", "index", "middle", "ring", "little")
    print("\n   lever-arm fit on the hand model (thumb..little): distance r / height h (m), share of the")
    print("   fingertip acceleration the model removes; DEFAULTS imu_distance_m / imu_height_m:")
    for n, (r, h, share), r0, h0 in zip(
        names, rows, DEFAULTS["fusion"]["imu_distance_m"], DEFAULTS["fusion"]["imu_height_m"]
    ):
        print("     %-7s fit %.4f / %.4f  (%.0f %%)   default %.3f / %.3f" % (n, r, h, 100 * share, r0, h0))


# -- 2. ablations ----------------------------------------------------------------------
ABLATIONS = (
    ("as shipped", {}),
    ("no lever-arm compensation", {"fusion.imu_distance_m": [0.0] * 5, "fusion.imu_height_m": [0.0] * 5}),
    (
        "gating instead (no compensation, weight 0 above 150 deg/s or 1500 deg/s^2, no floor)",
        {
            "fusion.imu_distance_m": [0.0] * 5,
            "fusion.imu_height_m": [0.0] * 5,
            "fusion.acc_weight_floor": 0.0,
            "fusion.rate_low_dps": 60.0,
            "fusion.rate_high_dps": 150.0,
            "fusion.rate_accel_low_dps2": 500.0,
            "fusion.rate_accel_high_dps2": 1500.0,
        },
    ),
    ("moving average 0.06 s (the paper's 6 samples at 100 Hz)", {"fusion.moving_average_s": 0.06}),
)


def ablations(seeds, motion_s):
    print("\n== 2. ablations: finger-bend RMS (deg, mean over seeds), after rest")
    cols = [(c, hz) for c in ("slow_flexion", "fast_flexion_continuous") for hz in (100, 200)]
    print("%-82s " % "firmware variant" + " ".join("%14s" % ("%s %d" % (SHORT[c], hz)) for c, hz in cols))
    recs = {(c, hz, s): Recording(c, hz, motion_s, s, REST_S) for c, hz in cols for s in seeds}
    for label, over in ABLATIONS:
        vals = [
            float(np.mean([errors(recs[(c, hz, s)], run_app(recs[(c, hz, s)], over)[0])["fingers"] for s in seeds]))
            for c, hz in cols
        ]
        print("%-82s " % label + " ".join("%14.2f" % v for v in vals), flush=True)
    print(
        "   moving average lag: (n - 1) / 2 samples = 25 ms for 6 samples at 100 Hz, 27.5 ms for 12 at 200 Hz; off: 0"
    )


# -- 3. stream ---------------------------------------------------------------------------
def stream(rep, duration_s):
    from glovity.devices.glove.link import GloveLink, GloveLinkConfig
    from glovity.devices.glove.twin import GloveTwin

    print("\n== 3. glove twin -> pty -> GloveLink, %.0f s per rate" % duration_s)
    print(
        "%-8s %10s %8s %7s %7s %6s %8s %9s"
        % ("loop_hz", "rate_hz", "states", "drops", "crc", "gaps", "missing", "overruns")
    )
    for hz in (100, 200):
        with GloveTwin(motion="demo", loop_hz=hz) as twin:
            with GloveLink(GloveLinkConfig(port=twin.path)) as link:
                time.sleep(1.0)
                seen = {"n": 0, "gaps": 0, "last": None}

                def on_state(s, seen=seen):  # our own count, independent of GloveLink.stats
                    if seen["last"] is not None and s.seq != seen["last"] + 1:
                        seen["gaps"] += 1
                    seen["last"] = s.seq
                    seen["n"] += 1

                link.add_listener(on_state)
                s0 = link.latest()
                st0 = link.stats
                t_end = time.monotonic() + duration_s
                while time.monotonic() < t_end:
                    time.sleep(0.5)
                s1 = link.latest()
                link.remove_listener(on_state)
                st = link.stats
                rate = (s1.seq - s0.seq) / (s1.t_device_s - s0.t_device_s)
                drops = st["drops"] - st0["drops"]
                crc = st["crc_errors"] - st0["crc_errors"]
                gaps = st["gaps"] - st0["gaps"] + seen["gaps"]
                good = rep.check("stream %d Hz: drops + CRC errors + gaps" % hz, drops + crc + gaps, "==", 0)
                good &= rep.check("stream %d Hz: rate error" % hz, abs(rate - hz) / hz, "<", 0.02)
                print(
                    "%-8d %10.2f %8d %7d %7d %6d %8d %9d   %s"
                    % (
                        hz,
                        rate,
                        seen["n"],
                        drops,
                        crc,
                        gaps,
                        st["missing_frames"] - st0["missing_frames"],
                        s1.overruns,
                        "PASS" if good else "FAIL",
                    )
                )


MP_SNIPPET = r"""
import gc, micropython, time
from glovefw.link import Link
from glovefw_sim.fakes import NullTx, QueueRx
from glovefw_sim.rig import Rig
rig = Rig(Link(NullTx(), QueueRx()), motion="slow_flexion", collect=False)
app = rig.app
app.on_tick = None
now = [0]
def it():
    app.step(now[0])
for i in range(50):
    now[0] += 10000
    rig.push(now[0] / 1e6)
    it()
N = 300
locked_fail = 0
alloc = 0
spent = 0
for i in range(N):
    now[0] += 10000
    rig.push(now[0] / 1e6)
    gc.collect()
    gc.disable()
    a0 = gc.mem_alloc()
    t0 = time.ticks_us()
    it()
    spent += time.ticks_diff(time.ticks_us(), t0)
    alloc += gc.mem_alloc() - a0
    gc.enable()
    now[0] += 10000
    rig.push(now[0] / 1e6)
    micropython.heap_lock()
    try:
        it()
    except MemoryError:
        locked_fail += 1
    finally:
        micropython.heap_unlock()
print("RESULT", N, alloc, locked_fail, spent // N)
"""


def mp_loop(rep):
    import tempfile

    import run_mp

    print("\n== 4. firmware loop iteration (sensors read from fakes, fusion, STATE frame)")
    print("%-8s %12s %16s %14s" % ("port", "iterations", "bytes allocated", "us/iteration"))
    lib = run_mp.compile_tree(Path(tempfile.mkdtemp()) / "lib")
    for interp in ("unix", "wasm"):
        r = run_mp.run_code(MP_SNIPPET, interp, lib, timeout_s=300)
        line = [ln for ln in r.stdout.splitlines() if ln.startswith("RESULT")]
        if not line:
            print("%-8s failed: %s %s" % (interp, r.stdout[-500:], r.stderr[-500:]))
            rep.check("loop on %s: ran" % interp, None, "==", 1)
            continue
        _, n, alloc, fails, us = line[0].split()
        good = rep.check("loop on %s: bytes allocated + heap_lock failures" % interp, int(alloc) + int(fails), "==", 0)
        rep.figure("loop on %s: time per iteration" % interp, int(us), "us")
        print(
            "%-8s %12s %16s %14s   heap_lock failures %s   %s"
            % (interp, n, alloc, us, fails, "PASS" if good else "FAIL")
        )
    print("   (x86 host; the ESP32-S3 at 240 MHz is slower: time it on first hardware, UNCONFIRMED)")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", default="3,5,11", help="sensor-noise seeds (default 3,5,11)")
    ap.add_argument("--motion-s", type=float, default=60.0, help="length of each motion class (default 60 s)")
    ap.add_argument("--session-s", type=float, default=180.0, help="length of the thumb session (default 180 s)")
    ap.add_argument("--duration-s", type=float, default=30.0, help="stream test length per rate (default 30 s)")
    ap.add_argument("--skip-ablations", action="store_true")
    ap.add_argument("--skip-stream", action="store_true")
    ap.add_argument("--skip-mp", action="store_true")
    args = ap.parse_args(argv)
    try:
        import imufusion  # noqa: F401
    except ImportError:
        print("error: the imufusion baseline is missing; run `make bench` or .venv/bin/pip install -e 'host[bench]'")
        return 2
    seeds = [int(x) for x in args.seeds.split(",")]
    t0 = time.monotonic()
    rep = Report("glove: fusion targets, stream, loop")
    accuracy(rep, seeds, args.motion_s, args.session_s)
    lever_fit()
    if not args.skip_ablations:
        ablations(seeds, args.motion_s)
    if not args.skip_stream:
        stream(rep, args.duration_s)
    if not args.skip_mp:
        mp_loop(rep)
    print("\n(%.0f s in all, %.0f s of CPU)" % (time.monotonic() - t0, time.process_time()))
    return rep.finish()


if __name__ == "__main__":
    raise SystemExit(main())
