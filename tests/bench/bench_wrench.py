"""Benchmark: FT frame arrival -> forearm sync-write bytes written, with the twins.

The FT300 and forearm twins run in their own processes (`glovity twin ft300`,
`glovity twin forearm`), as hardware would, so they do not share the GIL with
the path under test. For each baud it runs the real FT300 driver, the real
Forearm driver (dynamixel-sdk) and the wrench path for --duration-s and prints
p50/p99/max latency from frame arrival (the FT driver's parse time stamp) to
the sync-write bytes handed to the OS, the processed rate, late cycles
(latency > one 10 ms frame) and frames missed by the path (backlog).

What this does NOT measure: a pty has no baud rate, so the time the 34-byte
sync write spends on the wire (computed: 0.34 ms at 1 Mbps, 0.085 ms at
4 Mbps, devices.md section 13) and the U2D2's USB latency are added as
computed figures, not measured.

Targets (tests/bench/targets.py; exit 1 on a miss): p99 < 1 ms, >= 99 Hz processed, no missed frames,
no late cycles, no safe-state episode, per baud.

Usage: .venv/bin/python tests/bench/bench_wrench.py [--duration-s 60] [--bauds 1000000,4000000]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "host" / "src"))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from targets import Report  # noqa: E402

SYNC_WRITE_BYTES = 34  # 7 header + 1 inst + 4 + 4 x (1 + 4) + 2 CRC


def cpu_split() -> tuple[set[int], set[int]] | None:
    """(CPUs for the path, CPUs for the twins) when there are at least 2; None otherwise."""
    try:
        cpus = sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return None
    if len(cpus) < 2:
        return None
    return set(cpus[:-1]), {cpus[-1]}


def spawn_twin(args: list[str], cpus: set[int] | None = None):
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        [sys.executable, "-m", "glovity", "twin", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        cwd=str(REPO),
    )
    if cpus:
        try:
            os.sched_setaffinity(proc.pid, cpus)  # the emulated devices do not compete with the host path
        except OSError:
            pass
    line = proc.stdout.readline()
    if not line:
        err = proc.stderr.read()
        raise RuntimeError(f"twin {args} did not start: {err}")
    return proc, json.loads(line)


def stop_twin(proc) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()


def run_one(baud: int, duration_s: float, fast_sync_read: bool, pin: bool = True) -> dict:
    from glovity.devices.forearm.bus import Forearm, ForearmConfig
    from glovity.devices.forearm.calibration import default_calibration
    from glovity.devices.ft300 import FT300, FT300Config
    from glovity.paths.wrench_filter import DynamicWindowFilter
    from glovity.paths.wrench_map import WrenchMapper, load_map_config
    from glovity.paths.wrench_path import WrenchPathConfig
    from glovity.runtime.wrench import WrenchPath

    split = cpu_split() if pin else None
    if split:
        os.sched_setaffinity(0, split[0])
    twin_cpus = split[1] if split else None
    ft_proc, ft_info = spawn_twin(["ft300", "--wrench", "4,2,3,0.1,0.05,0.3", "--noise-force-n", "0.3"], twin_cpus)
    fa_proc, fa_info = spawn_twin(["forearm", "--baud", str(baud), "--return-delay-time", "0"], twin_cpus)
    try:
        ft = FT300(FT300Config(port=ft_info["port"]))
        fa = Forearm(
            ForearmConfig(port=fa_info["port"], baud=baud, ramp_s=0.5, fast_sync_read=fast_sync_read),
            calibration=default_calibration([1, 2, 3, 4], "bench"),
        )
        ft.connect()
        fa.connect()
        cfg = load_map_config()
        mapper = WrenchMapper(cfg.with_servo_limits(fa.neutral_deg, fa.min_deg, fa.max_deg))
        n_window = int(duration_s * 110) + 100
        path = WrenchPath(
            ft, fa, mapper, DynamicWindowFilter(cfg.filter), config=WrenchPathConfig(latency_window=n_window)
        )
        frames0 = ft.stats["frames"]
        t0 = time.monotonic()
        path.start()
        time.sleep(duration_s)
        path.stop()
        elapsed = time.monotonic() - t0
        frames = ft.stats["frames"] - frames0
        lat = path.latencies_s() * 1000.0
        st = path.stats()
        status_fail = fa.status_read_failures
        fa.close()
        ft.close()
    finally:
        stop_twin(ft_proc)
        stop_twin(fa_proc)
    wire_ms = SYNC_WRITE_BYTES * 10.0 / baud * 1000.0
    return {
        "baud": baud,
        "read": "fast sync read" if fast_sync_read else "sync read",
        "duration_s": round(elapsed, 1),
        "cycles": int(lat.size),
        "rate_hz": round(lat.size / elapsed, 2),
        "ft_frames": frames,
        "missed_frames": st["missed_frames"],  # gaps in the FT driver's frame sequence numbers
        "p50_ms": round(float(np.percentile(lat, 50)), 3) if lat.size else None,
        "p99_ms": round(float(np.percentile(lat, 99)), 3) if lat.size else None,
        "max_ms": round(float(lat.max()), 3) if lat.size else None,
        "late_cycles": st["late_cycles"],
        "stale_events": st["stale_events"],
        "status_read_failures": status_fail,
        "safe_events": st["safe_events"],
        "wire_ms_computed": round(wire_ms, 3),
        "pinned": bool(split),
        "loadavg_1min": round(os.getloadavg()[0], 2),
        "cpus": os.cpu_count(),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration-s", type=float, default=60.0, help="seconds per baud (default 60)")
    ap.add_argument("--bauds", default="1000000,4000000", help="comma-separated bauds (default 1000000,4000000)")
    ap.add_argument("--sync-read", action="store_true", help="status by plain sync read instead of fast sync read")
    ap.add_argument(
        "--no-pin", action="store_true", help="do not pin the twins to the last CPU and the path to the others"
    )
    ap.add_argument("--json", action="store_true", help="print one JSON object per baud")
    args = ap.parse_args(argv)
    bauds = [int(b) for b in args.bauds.split(",")]
    if len(bauds) == 1:
        rows = [run_one(bauds[0], args.duration_s, not args.sync_read, not args.no_pin)]
    else:
        rows = []  # each baud in a fresh process, so one run's leftovers cannot colour the next
        for b in bauds:
            cmd = [sys.executable, __file__, "--bauds", str(b), "--duration-s", str(args.duration_s), "--json"]
            cmd += ["--sync-read"] if args.sync_read else []
            cmd += ["--no-pin"] if args.no_pin else []
            out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
            rows += [json.loads(line) for line in out.splitlines() if line.startswith("{")]
    if args.json:
        for r in rows:
            print(json.dumps(r))
        return 0
    print(
        f"wrench path: FT frame arrival -> sync-write bytes written (host side, twins in separate "
        f"processes, {args.duration_s:g} s per baud)"
    )
    print(
        f"{'baud':>9} {'status read':>15} {'cycles':>7} {'rate Hz':>8} {'missed':>6} {'p50 ms':>7} "
        f"{'p99 ms':>7} {'max ms':>7} {'late':>5} {'stale':>5} {'+wire ms':>8}  p99<1ms  100Hz"
    )
    for r in rows:
        ok_lat = "yes" if r["p99_ms"] is not None and r["p99_ms"] < 1.0 else "NO"
        ok_rate = "yes" if r["rate_hz"] >= 99.0 and r["missed_frames"] == 0 and r["late_cycles"] == 0 else "NO"
        print(
            f"{r['baud']:>9} {r['read']:>15} {r['cycles']:>7} {r['rate_hz']:>8.2f} {r['missed_frames']:>6} "
            f"{r['p50_ms']:>7.3f} {r['p99_ms']:>7.3f} {r['max_ms']:>7.3f} {r['late_cycles']:>5} "
            f"{r['stale_events']:>5} {r['wire_ms_computed']:>8.3f}  {ok_lat:>7}  {ok_rate:>5}"
        )
    r0 = rows[0]
    print(
        f"host: {r0['cpus']} CPUs, twins {'pinned to the last CPU' if r0['pinned'] else 'not pinned'}, "
        f"1-min load average at the end {', '.join(str(r['loadavg_1min']) for r in rows)} "
        "(other work on the machine shows up in p99/max)"
    )
    print("late = cycles slower than one 10 ms frame; missed = FT frames the path did not process;")
    print("+wire = computed time of the 34-byte sync write on the wire (a pty has no baud), not included in p50/p99.")
    rep = Report("wrench path: FT frame arrival -> sync-write bytes written")
    for r in rows:
        b = f"{r['baud'] // 1000} kbps"
        rep.figure(f"{b}: p50", r["p50_ms"], "ms")
        rep.figure(f"{b}: max", r["max_ms"], "ms")
        rep.figure(f"{b}: wire time of the sync write (computed)", r["wire_ms_computed"], "ms")
        rep.check(f"{b}: p99", r["p99_ms"], "<", 1.0, "ms")
        rep.check(f"{b}: processed rate", r["rate_hz"], ">=", 99.0, "Hz")
        rep.check(f"{b}: FT frames the path missed", r["missed_frames"], "==", 0)
        rep.check(f"{b}: late cycles (> 10 ms)", r["late_cycles"], "==", 0)
        rep.check(f"{b}: safe-state episodes", r["safe_events"], "==", 0)
    return rep.finish()


if __name__ == "__main__":
    raise SystemExit(main())
