"""Benchmark: UR5e IK solve time, the servoJ period over RTDE to the UR twin, the twin's package rate.

1. IK: `kinematics.ik` (all 8 branches, nearest, checks) on 20 000 generated reachable poses; median
   and p99 of the solve time. Target: median < 50 us.
2. The twin's RTDE output: a raw RTDE client subscribes to `timestamp` at 500 Hz for --duration-s
   while the driver servos (so the twin serves two clients and the servo inputs): packages received
   per second and controller periods skipped. Target: >= 475 packages/s (95 % of 500).
3. servoJ period: the real driver (its servo process, ur_rtde's RTDEControlInterface.servoJ) follows
   a 100 Hz target stream for --duration-s; the servo loop's measured periods. Targets: p50 within
   2.0 +- 0.1 ms, p99 < 4 ms (two periods). Everything shares the machine: the load average is printed.

Usage: .venv/bin/python tests/bench/bench_arm.py [--duration-s 10]
"""

from __future__ import annotations

import argparse
import math
import os
import socket
import struct
import sys
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "host" / "src"))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from targets import Report  # noqa: E402

from glovity.devices.arm import kinematics as kin  # noqa: E402
from glovity.devices.arm import rtde_wire as w  # noqa: E402


def bench_ik(rep: Report, n: int = 20000) -> None:
    rng = np.random.default_rng(7)
    poses, nears = [], []
    cfg = kin.IKConfig()
    while len(poses) < n:
        q = rng.uniform([-3, -3, -2.8, -3, -3, -3], [3, 3, 2.8, 3, 3, 3])
        sh, el, wr = kin.singularity_factors(q)
        if sh < 2 * cfg.shoulder_min_m or el < 2 * cfg.elbow_min_sin or wr < 2 * cfg.wrist_min_sin:
            continue
        poses.append(kin.fk_pose(q))
        nears.append(q + rng.normal(0, 0.01, 6))
    times = np.empty(n)
    for i, (p, near) in enumerate(zip(poses, nears)):
        t0 = time.perf_counter_ns()
        kin.ik(p, near)
        times[i] = time.perf_counter_ns() - t0
    us = times / 1000.0
    rep.check("IK median", float(np.median(us)), "<", 50.0, "us")
    rep.figure("IK p99", float(np.percentile(us, 99)), "us")


class RateProbe(threading.Thread):
    """A raw RTDE client counting data packages and the controller periods between them."""

    def __init__(self, host: str):
        super().__init__(daemon=True)
        self.s = socket.create_connection((host, 30004), timeout=3.0)
        self.reader = w.MessageReader()
        self.stamps: list[tuple[float, float]] = []
        self.stop = threading.Event()
        self._req(w.REQUEST_PROTOCOL_VERSION, struct.pack(">H", 2))
        self._req(w.SETUP_OUTPUTS, struct.pack(">d", 500.0) + b"timestamp")
        self.s.sendall(w.pack_message(w.START))

    def _req(self, t, payload):
        self.s.sendall(w.pack_message(t, payload))
        while True:
            for typ, _ in self.reader.feed(self.s.recv(4096)):
                if typ == t:
                    return

    def run(self) -> None:
        self.s.settimeout(0.5)
        while not self.stop.is_set():
            try:
                data = self.s.recv(65536)
            except TimeoutError:
                continue
            if not data:
                return
            now = time.monotonic()
            for typ, p in self.reader.feed(data):
                if typ == w.DATA_PACKAGE and len(p) == 9:
                    self.stamps.append((now, struct.unpack(">d", p[1:])[0]))


def bench_servo(rep: Report, duration_s: float) -> None:
    from glovity.devices.arm.driver import URDriver, URDriverConfig
    from glovity.devices.arm.twin import URTwinProcess

    with URTwinProcess("auto") as twin:
        probe = RateProbe(twin.address)
        with URDriver(URDriverConfig(host=twin.address)) as arm:
            st = arm.wait_for(lambda s: s.state in ("holding", "running") and s.q_rad is not None, 15.0)
            q0 = st.q_rad.copy()
            probe.start()
            arm.servo_stats()  # the periods from here on
            t0 = time.monotonic()
            n0 = len(probe.stamps)
            while (now := time.monotonic()) - t0 < duration_s:
                q = q0.copy()
                q[0] += 0.2 * math.sin(2 * math.pi * 0.3 * (now - t0))
                arm.set_target_q(q, now)
                time.sleep(0.01)
            stats = arm.servo_stats()
            probe.stop.set()
            got = probe.stamps[n0:]
        probe.join(2.0)
    periods_ms = np.array(stats["periods"][-int(duration_s * 500) :]) * 1000.0
    rep.check("servoJ period p50", float(np.median(periods_ms)), "<=", 2.1, "ms")
    rep.check("servoJ period p50 (lower)", float(np.median(periods_ms)), ">=", 1.9, "ms")
    rep.check("servoJ period p99", float(np.percentile(periods_ms, 99)), "<", 4.0, "ms")
    rep.figure("servoJ period max", float(np.max(periods_ms)), "ms")
    rep.figure("servo late ticks (> 1 period behind)", stats["late_ticks"], "")
    if len(got) > 2:
        span = got[-1][0] - got[0][0]
        rate = (len(got) - 1) / span
        ctrl = np.diff([c for _, c in got])
        skipped = int(np.sum(np.round(ctrl / 0.002) - 1))
        rep.check("twin RTDE packages", rate, ">=", 475.0, "/s")
        rep.figure("twin controller periods not sent (late twin)", skipped, "")
    else:
        rep.check("twin RTDE packages", None, ">=", 475.0, "/s")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration-s", type=float, default=10.0)
    args = ap.parse_args()
    rep = Report("arm: IK, servoJ over RTDE, UR twin")
    rep.figure("load average (1 min)", os.getloadavg()[0], "")
    rep.figure("CPUs", os.cpu_count() or 0, "")
    bench_ik(rep)
    bench_servo(rep, args.duration_s)
    return rep.finish()


if __name__ == "__main__":
    sys.exit(main())
