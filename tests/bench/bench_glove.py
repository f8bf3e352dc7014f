#!/usr/bin/env python3
"""Glove benchmark: fusion accuracy, twin stream rate, firmware loop cost.

1. Accuracy over scripted motions with JY61P-class noise (bias, white noise,
   int16 quantisation) from the hand model: slow flexion, fast flexion,
   whole-hand rotation with fingers still, pinch-and-release. The same
   recorded sensor data runs through gyro-only, accelerometer-only,
   fixed-alpha and our adaptive complementary filter (the firmware's own
   fixed-point code, 100 Hz, with the ZERO procedure at the start).
2. The glove twin's stream through GloveLink at 100 Hz and 200 Hz for
   --duration-s (default 60 s): rate, drops, CRC errors, sequence gaps.
3. The firmware loop on the MicroPython unix port and the 32-bit wasm port:
   allocations per iteration (heap_lock and gc.mem_alloc) and time per iteration.

usage: bench_glove.py [--duration-s 60] [--motion-s 180] [--seeds 3,5,11] [--skip-stream] [--skip-mp]
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "firmware"))
sys.path.insert(0, str(REPO / "tests" / "firmware"))

from glovefw import filters as F  # noqa: E402
from glovefw.defaults import DEFAULTS  # noqa: E402
from glovefw.fusion import Fusion  # noqa: E402
from glovefw_sim.handmodel import MOTIONS, HandModel, Noise, Pose, _smooth  # noqa: E402

HZ = 100
T_REST = 1.0  # flat hand, still: ZERO runs here
T_BLEND = 1.0  # flat -> the motion's first pose
SETTLE = 0.5
MODES = (
    ("gyro-only", F.MODE_GYRO),
    ("acc-only", F.MODE_ACC),
    ("fixed-alpha", F.MODE_FIXED),
    ("adaptive", F.MODE_ADAPTIVE),
)


def with_lead_in(motion):
    def f(t, p):
        if t < T_REST:
            return
        if t < T_REST + T_BLEND:
            q = Pose()
            motion(0.0, q)
            c = _smooth((t - T_REST) / T_BLEND)
            p.bends_deg = [c * b for b in q.bends_deg]
            p.thumb_bend_deg = c * q.thumb_bend_deg
            p.thumb_rot_deg = c * q.thumb_rot_deg
            p.pinch_mm = 40.0 + c * (q.pinch_mm - 40.0)
            return
        motion(t - T_REST - T_BLEND, p)

    return f


class _Imu:
    def __init__(self):
        self.v = [0] * 6
        self.ok = True


def record(name, seconds, seed):
    m = HandModel(with_lead_in(MOTIONS[name]), seed=seed, noise=Noise())
    n = int((T_REST + T_BLEND + seconds) * HZ)
    raw, truth = [], []
    for i in range(n):
        r = m.sample(i / HZ)
        raw.append([list(x) for x in r])
        p = m.pose
        truth.append(list(p.bends_deg) + [p.thumb_bend_deg, p.thumb_rot_deg])
    return raw, truth


# The baselines are the plain methods. Every filter starts from the same ZERO
# (flat hand, 50 loops: the measured gyro biases and accelerometer offsets, as a
# user would run it); after that:
#   gyro-only    integrate the relative gyro (minus the ZERO bias) from the initial angle;
#                no deadband, no rest calibration, no bias estimate
#   acc-only     the relative accelerometer angle, nothing else
#   fixed-alpha  theta = alpha*(theta + d_theta_gyro) + (1 - alpha)*theta_acc with the
#                constant alpha_min; no deadband, no rest calibration, no bias estimate
#   adaptive     ours, as shipped (DEFAULTS): adaptive alpha, the gyro_deadband_dps
#                deadband, the online bias integral and the rest calibration
# Thumb rotation is gyro-only in every baseline (gravity cannot observe it with a
# flat hand); only the adaptive filter adds the gravity correction.
BASELINE_OFF = {"gyro_deadband_dps": 0.0, "rest_loops": 0, "bias_time_constant_s": 0.0}


def run_filter(raw, mode):
    cfg = dict(DEFAULTS["fusion"])
    if mode != F.MODE_ADAPTIVE:
        cfg.update(BASELINE_OFF)
    fu = Fusion(cfg)
    fu.set_mode(mode)
    imus = [_Imu() for _ in range(6)]
    out = []
    beta = []
    for i, r in enumerate(raw):
        for k in range(6):
            imus[k].v = r[k]
        if i == 5:
            fu.start_zero()
        fu.update(imus, 1_000_000 // HZ)
        out.append(
            [b / 1e4 for b in fu.bend_e4]
            + [fu.thumb_bend_e4 / 1e4, fu.thumb_rot_e4 / 1e4]
            + [f.theta / 1e4 for f in fu.filt[1:]]
        )
        beta.append(sum(f.beta for f in fu.filt[1:]) / (4 * 32768.0))
    return out, beta


NOISE_NOTE = """   sensor model (glovefw_sim/handmodel.py Noise(), per axis, per IMU; "JY61P-class"):
     gyro    white 0.08 deg/s rms at 100 Hz, initial bias N(0, 0.8 deg/s), bias random walk
             0.02 deg/s/sqrt(s), 2000 deg/s full scale (0.061 deg/s LSB), int16
     acc     white 0.004 g rms at 100 Hz, bias N(0, 0.01 g), 16 g full scale (1/2048 g LSB), int16
   sources/assumptions: no JY61P datasheet (its chip is UNCONFIRMED); figures of the MPU-6050 class
   (InvenSense PS-MPU-6000A-00: gyro noise density 0.005 deg/s/sqrt(Hz), total 0.05 deg/s rms at
   100 Hz; acc noise density 400 ug/sqrt(Hz) = 4 mg rms at 100 Hz; gyro ZRO over temperature
   +-20 deg/s over -40..85 degC, i.e. ~0.16 deg/s/degC). Gyro white noise rounded up to 0.08 deg/s;
   the bias random walk stands in for a glove warming by a few degC during a session (assumption,
   0.22 deg/s per axis after 2 min, UNCONFIRMED); acc bias 0.01 g = after the WIT calibration
   (assumption). Initial biases are removed by ZERO at the start; the walk is not."""


def accuracy(motion_s, seeds):
    print(
        "== 1. bend accuracy (deg) on the same JY61P-class data, %d Hz, %.0f s per motion, mean over seeds %s"
        % (HZ, motion_s, ",".join(map(str, seeds)))
    )
    print(NOISE_NOTE)
    print("   baselines are the plain methods (no deadband, no rest calibration, no bias estimate); the adaptive")
    print(
        "   filter as shipped uses a %.1f deg/s deadband, the online bias integral and the rest calibration;"
        % DEFAULTS["fusion"]["gyro_deadband_dps"]
    )
    print(
        "   all start from the same ZERO. rms/max = output (after the 6-sample moving average) over the four fingers;"
    )
    print("   pre-MA = rms of the complementary filter itself, before the moving average; thumb bend/rot = rms;")
    print(
        "   acc w = mean accelerometer weight 1 - alpha per step over the motion (fixed-alpha: 1 - alpha_min = %.3f)"
        % (1.0 - DEFAULTS["fusion"]["alpha_min"])
    )
    hdr = "%-14s %-12s %8s %8s %8s %10s %9s %7s %11s" % (
        "motion",
        "filter",
        "rms",
        "max",
        "pre-MA",
        "thumb bend",
        "thumb rot",
        "acc w",
        "change max",
    )
    print(hdr)
    print("-" * len(hdr))
    start = int((T_REST + T_BLEND + SETTLE) * HZ)
    t0 = int((T_REST + T_BLEND) * HZ)
    results = {}
    for name in ("slow_flexion", "fast_flexion", "hand_rotation", "pinch"):
        acc = {label: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0] for label, _ in MODES}
        for seed in seeds:
            raw, truth = record(name, motion_s, seed)
            for label, mode in MODES:
                out, beta = run_filter(raw, mode)
                errs = [out[i][k] - truth[i][k] for i in range(start, len(out)) for k in range(4)]
                terr = [out[i][4] - truth[i][4] for i in range(start, len(out))]
                rerr = [out[i][5] - truth[i][5] for i in range(start, len(out))]
                a = acc[label]
                n = len(seeds)
                a[0] += math.sqrt(sum(e * e for e in errs) / len(errs)) / n
                a[1] = max(a[1], max(abs(e) for e in errs))
                a[2] += math.sqrt(sum(e * e for e in terr) / len(terr)) / n
                a[3] = max(a[3], max(abs(out[i][k] - out[t0][k]) for i in range(t0, len(out)) for k in range(4)))
                a[4] += math.sqrt(sum(e * e for e in rerr) / len(rerr)) / n
                a[5] += sum(beta[start:]) / len(beta[start:]) / n
                perr = [out[i][6 + k] - truth[i][k] for i in range(start, len(out)) for k in range(4)]
                a[6] += math.sqrt(sum(e * e for e in perr) / len(perr)) / n
        for label, _ in MODES:
            rms, mx, trms, change, rrms, bmean, prms = acc[label]
            results[(name, label)] = (rms, mx, change, trms, rrms)
            print(
                "%-14s %-12s %8.2f %8.2f %8.2f %10.2f %9.2f %7.4f %11s"
                % (name, label, rms, mx, prms, trms, rrms, bmean, "%.2f" % change if name == "hand_rotation" else "-")
            )
        print()
    ok = True
    for name in ("fast_flexion", "hand_rotation", "pinch", "slow_flexion"):
        a = results[(name, "adaptive")][0]
        best_other = min(results[(name, lab)][0] for lab, _ in MODES if lab != "adaptive")
        if a < best_other - 0.005:
            verdict = "PASS"
        elif a <= best_other + 0.01:
            verdict = "TIE"
        else:
            verdict = "FAIL"
        if name in ("fast_flexion", "hand_rotation", "pinch"):
            ok &= verdict == "PASS"
        print(
            "target: adaptive beats every baseline on %-13s: %s (adaptive %.3f, best baseline %.3f)%s"
            % (name, verdict, a, best_other, "" if name != "slow_flexion" else " [not a dynamic set]")
        )
    for name, lim in (("slow_flexion", 3.0), ("fast_flexion", 6.0)):
        r = results[(name, "adaptive")][0]
        ok &= r <= lim
        print("target: adaptive RMS <= %.0f deg on %-13s: %s (%.2f)" % (lim, name, "PASS" if r <= lim else "FAIL", r))
    ch = results[("hand_rotation", "adaptive")][2]
    ok &= ch <= 3.0
    print(
        "target: whole-hand rotation changes the bend by <= 3 deg: %s (max change %.2f deg over all seeds)"
        % ("PASS" if ch <= 3.0 else "FAIL", ch)
    )
    worst = max(
        max(results[(n, "adaptive")][3], results[(n, "adaptive")][4])
        for n in ("slow_flexion", "fast_flexion", "hand_rotation", "pinch")
    )
    ok &= worst <= 5.0
    print(
        "target: adaptive thumb bend and rotation RMS <= 5 deg on every motion: %s (worst %.2f)"
        % ("PASS" if worst <= 5.0 else "FAIL", worst)
    )
    return ok


def stream(duration_s):
    from glovity.devices.glove.link import GloveLink, GloveLinkConfig
    from glovity.devices.glove.twin import GloveTwin

    print("\n== 2. glove twin -> pty -> GloveLink, %.0f s per rate" % duration_s)
    print(
        "%-8s %10s %8s %7s %7s %6s %8s %9s"
        % ("loop_hz", "rate_hz", "states", "drops", "crc", "gaps", "missing", "overruns")
    )
    ok = True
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
                st0 = _stats(link)
                t_end = time.monotonic() + duration_s
                while time.monotonic() < t_end:
                    time.sleep(0.5)
                s1 = link.latest()
                link.remove_listener(on_state)
                st = _stats(link)
                rate = (s1.seq - s0.seq) / (s1.t_device_s - s0.t_device_s)
                drops = st["drops"] - st0["drops"]
                crc = st["crc_errors"] - st0["crc_errors"]
                gaps = st["gaps"] - st0["gaps"] + seen["gaps"]
                good = drops == 0 and crc == 0 and gaps == 0 and abs(rate - hz) < 0.02 * hz
                ok &= good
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
    return ok


def _stats(link):
    """GloveLink.stats: one consistent copy, taken under the link's lock (public API only)."""
    return link.stats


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


def mp_loop():
    import run_mp

    print("\n== 3. firmware loop iteration (sensors read from fakes, fusion, STATE frame)")
    print("%-8s %12s %16s %14s" % ("port", "iterations", "bytes allocated", "us/iteration"))
    lib = run_mp.compile_tree(Path(__import__("tempfile").mkdtemp()) / "lib")
    ok = True
    for interp in ("unix", "wasm"):
        r = run_mp.run_code(MP_SNIPPET, interp, lib, timeout_s=300)
        line = [ln for ln in r.stdout.splitlines() if ln.startswith("RESULT")]
        if not line:
            print("%-8s failed: %s %s" % (interp, r.stdout[-500:], r.stderr[-500:]))
            ok = False
            continue
        _, n, alloc, fails, us = line[0].split()
        good = int(alloc) == 0 and int(fails) == 0
        ok &= good
        print(
            "%-8s %12s %16s %14s   heap_lock failures %s   %s"
            % (interp, n, alloc, us, fails, "PASS" if good else "FAIL")
        )
    print("   (x86 host; the ESP32-S3 at 240 MHz is slower: time it on first hardware, UNCONFIRMED)")
    return ok


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration-s", type=float, default=60.0, help="stream test length per rate (default 60)")
    ap.add_argument(
        "--motion-s",
        type=float,
        default=180.0,
        help="length of each scripted motion (default 180: a session of minutes, so gyro drift shows)",
    )
    ap.add_argument("--seeds", default="3,5,11", help="sensor-noise seeds averaged (default 3,5,11)")
    ap.add_argument("--skip-stream", action="store_true")
    ap.add_argument("--skip-mp", action="store_true")
    args = ap.parse_args(argv)
    ok = accuracy(args.motion_s, [int(x) for x in args.seeds.split(",")])
    if not args.skip_stream:
        ok &= stream(args.duration_s)
    if not args.skip_mp:
        ok &= mp_loop()
    print("\nall targets met" if ok else "\nSOME TARGETS MISSED (see FAIL above)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
