"""Benchmark of the dexterous hand path: glove frame arrival -> RH56 ANGLE_SET bytes.

Prints p50/p99/max of the host-side latency from a glove frame's arrival
(GloveState.t_host_s) to the moment its ANGLE_SET frame is handed to the
serial port, plus the achieved hand write, force-read and haptics rates.

The RH56 side is real: the RH56 driver and bus scheduler talk to the RH56 twin
on a pty, and the twin delays each reply by the 115 200 bps wire time, so the
bus rates are wire-limited like hardware (hand processing time UNCONFIRMED,
not modelled). The glove side: with --glove twin (default when
glovity.devices.glove.twin exists) frames come from the glove twin through
the real GloveLink; with --glove synthetic GloveState objects are fed to the
path's listener at --glove-hz from a reader-like thread, t_host_s stamped just
before the listener call (GloveLink decode time is then not included).

Then the faults (``--faults N`` rounds each; 0 skips): the RH56 twin's port vanishes and comes
back (unplug/replug on a stable path), and it stalls and answers again. For each: fault -> the
hand path's safe action (all-off sent to the glove), fault -> the glove's ERMs reported off (its
STATE frames carry the applied duty; glove twin only), and the return -> the hand's health OK again.

Targets (checked with targets.Report; exit 1 on a miss): p99 arrival -> ANGLE_SET bytes < 1 ms
(issue 5; not met when both cores are saturated), hand writes >= 95 % of the glove rate, >= 40
force reads/s, >= 55 haptics/s, fault -> safe <= 100 ms, return -> OK <= 1 s.

    .venv/bin/python tests/bench/bench_hand.py [--duration-s 60] [--glove synthetic|twin] [--faults 5]
"""

from __future__ import annotations

import argparse
import math
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "host" / "src"))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from targets import Report  # noqa: E402

from glovity.devices.health import LinkState  # noqa: E402
from glovity.devices.rh56.bus import HandBus, HandBusConfig  # noqa: E402
from glovity.devices.rh56.driver import RH56, RH56Config  # noqa: E402
from glovity.devices.rh56.twin import RH56Twin, VirtualObject  # noqa: E402
from glovity.paths.hand_path import HandPathConfig  # noqa: E402
from glovity.runtime.hand import HandPath  # noqa: E402
from glovity.paths.retarget import RetargetCalibration, Retargeter, load_profile  # noqa: E402


def pct(xs, q):
    if not xs:
        return float("nan")
    s = sorted(xs)
    return s[min(len(s) - 1, int(q * len(s)))]


class SyntheticGlove:
    """Feeds GloveState objects to listeners at a fixed rate (a GloveLink stand-in)."""

    def __init__(self, hz: float):
        from glovity.devices.glove.link import GloveState

        self.GloveState = GloveState
        self.hz = hz
        self.listeners = []
        self.sent = 0
        self.last_t = None
        self.listener_s = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def add_listener(self, fn):
        self.listeners.append(fn)

    def remove_listener(self, fn):
        self.listeners.remove(fn)

    def send_haptics(self, duty):
        self.sent += 1
        self.last_duty = tuple(duty)

    def is_stale(self, now_s=None, max_age_s=0.1):
        now = time.monotonic() if now_s is None else now_s
        return self.last_t is None or now - self.last_t > max_age_s

    def start(self):
        self._thread.start()

    def stop(self):
        self._stop.set()
        self._thread.join()

    def _run(self):
        period = 1.0 / self.hz
        nxt = time.monotonic()
        seq = 0
        while not self._stop.is_set():
            t_dev = seq * period
            phase = math.sin(2 * math.pi * 0.5 * t_dev)  # open-close at 0.5 Hz
            bend = 45 + 45 * phase
            pinch = max(0.0, math.sin(2 * math.pi * 0.2 * t_dev)) ** 4
            now = time.monotonic()
            s = self.GloveState(
                seq, t_dev, now, (bend,) * 4, bend * 0.5, 20.0, pinch, 0, (True,) * 6, (0.0,) * 5, 1000, 0, 0
            )
            self.last_t = now
            for fn in list(self.listeners):
                fn(s)
            self.listener_s.append(time.monotonic() - now)
            seq += 1
            nxt += period
            time.sleep(max(0.0, nxt - time.monotonic()))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration-s", type=float, default=60.0)
    ap.add_argument("--glove-hz", type=float, default=100.0, help="synthetic glove rate (firmware default 100)")
    ap.add_argument("--fill", action="store_true", help="extra reads between glove frames (fill_idle_reads)")
    ap.add_argument("--glove", choices=["auto", "synthetic", "twin"], default="auto")
    ap.add_argument("--faults", type=int, default=5, help="rounds of each fault kind (0: none)")
    args = ap.parse_args()
    rep = Report("hand path: glove -> RH56 (bench_hand)")

    mode = args.glove
    if mode == "auto":
        try:
            import glovity.devices.glove.twin  # noqa: F401

            mode = "twin"
        except ImportError:
            mode = "synthetic"

    twin = RH56Twin(wire_time=True, obj=VirtualObject.cylinder())
    twin.use_stable_path()  # so the port can vanish and come back under the same name
    with twin:
        hand = RH56(RH56Config(port=twin.path))
        hand.connect()
        bus = HandBus(hand, HandBusConfig(ramp_s=0.2, fill_idle_reads=args.fill))
        retargeter = Retargeter(load_profile("rh56_right"), RetargetCalibration())
        link = glove_twin = synth = None
        if mode == "twin":
            from glovity.devices.glove.link import GloveLink, GloveLinkConfig
            from glovity.devices.glove.twin import GloveTwin

            glove_twin = GloveTwin()
            link = GloveLink(GloveLinkConfig(port=glove_twin.start()))
            link.connect()
            glove = link
        else:
            synth = SyntheticGlove(args.glove_hz)
            glove = synth
        path = HandPath(glove, bus, retargeter, HandPathConfig())
        with path:
            if synth:
                synth.start()
            time.sleep(0.5)  # warm-up: ramp, filter, interval estimate
            bus.clear_timing()
            w0, f0, h0, t0 = bus.stats["writes"], bus.stats["force_reads"], path.haptics_sent, time.monotonic()
            time.sleep(args.duration_s)
            st = bus.stats
            dt = time.monotonic() - t0
            timing = bus.timing()
            lat, wait, during = timing["latencies_s"], timing["bus_wait_s"], timing["bus_wait_during"]
            glove_stats = link.stats if link else {}
            glove_hz = glove_stats.get("rate_hz") if link else args.glove_hz
            writes, forces, hap = st["writes"] - w0, st["force_reads"] - f0, path.haptics_sent - h0
            faults = measure_faults(twin, path, link, args.faults) if args.faults > 0 else {}
            if synth:
                synth.stop()
        hand.close()
        if link:
            link.close()
        if glove_twin:
            glove_twin.stop()

    print(
        f"bench_hand: glove={mode}{' at %.0f Hz' % args.glove_hz if mode == 'synthetic' else ''}, "
        f"RH56 twin with 115200 bps wire time, {dt:.1f} s"
    )
    print(
        f"  glove frame arrival -> ANGLE_SET bytes: n={len(lat)}  p50 {pct(lat, 0.5) * 1e3:.3f} ms  "
        f"p99 {pct(lat, 0.99) * 1e3:.3f} ms  max {max(lat) * 1e3 if lat else float('nan'):.3f} ms  "
        f"(target p99 < 1 ms)"
    )
    host = [a - b for a, b in zip(lat, wait)]
    print(
        f"    of which host processing (arrival -> command queued): p50 {pct(host, 0.5) * 1e3:.3f} ms  "
        f"p99 {pct(host, 0.99) * 1e3:.3f} ms"
    )
    print(
        f"    and bus wait (queued -> bytes out, incl. a read in flight): p50 {pct(wait, 0.5) * 1e3:.3f} ms  "
        f"p99 {pct(wait, 0.99) * 1e3:.3f} ms  frames that waited > 1 ms: "
        f"{sum(w > 1e-3 for w in wait) / max(1, len(wait)) * 100:.1f} %"
    )
    if len(during) == len(wait):  # both appended together (unless the deque wrapped mid-read)
        for kind, label in (
            ("read", "a read in flight"),
            ("write", "a write in flight"),
            ("", "the bus idle (thread wake-up)"),
        ):
            ws = [w for w, d in zip(wait, during) if d == kind]
            slow = sum(w > 1e-3 for w in ws)
            print(
                f"      frames that came with {label}: {len(ws) / max(1, len(wait)) * 100:.1f} %, "
                f"their wait p99 {pct(ws, 0.99) * 1e3:.3f} ms, > 1 ms: {slow / max(1, len(wait)) * 100:.1f} % "
                f"of all frames"
            )
    if glove_stats:
        print(
            f"  glove frames' arrival after their device time, above the fastest (pty transport and "
            f"reader thread; a reader busy writing shows here): p50 {glove_stats['latency_ms_p50']} ms  "
            f"p99 {glove_stats['latency_ms_p99']} ms"
        )
    print(f"  ANGLE_SET writes done on the glove reader's thread (bus idle): {st.get('caller_writes', 0)}")
    print(
        f"  reads deferred to keep the bus free for the next frame: {st.get('reads_deferred', 0)} "
        f"(glove period {st.get('frame_period_ms')} ms, early-arrival margin {st.get('early_margin_ms')} ms)"
    )
    if synth:
        ls = synth.listener_s
        print(
            f"  listener (retarget + command) on the reader thread: p50 {pct(ls, 0.5) * 1e6:.1f} us  "
            f"p99 {pct(ls, 0.99) * 1e6:.1f} us"
        )
    print(f"  hand writes {writes / dt:.1f}/s   force reads {forces / dt:.1f}/s   haptics to glove {hap / dt:.1f}/s")
    errs = {
        k: v for k, v in st.items() if k.startswith("RH56") or k in ("faults", "hand_timeouts", "hand_bad_checksums")
    }
    print(f"  bus faults: {errs or 'none'}")
    busy = st.get("commands_during_transaction", 0)
    print(
        f"  glove frames that arrived while a bus transaction was in flight: {busy} "
        f"({busy / max(1, st['writes']) * 100:.1f} % of writes, whole run)"
    )
    rep.check("arrival -> ANGLE_SET bytes p99", pct(lat, 0.99) * 1e3, "<", 1.0, "ms")
    rep.figure("arrival -> ANGLE_SET bytes p50", round(pct(lat, 0.5) * 1e3, 3), "ms")
    rep.figure("glove rate", glove_hz, "Hz")
    rep.check("hand writes / glove rate", round(writes / dt / max(1e-9, glove_hz or 0.0), 3), ">=", 0.95)
    rep.check("force reads", round(forces / dt, 1), ">=", 40.0, "/s")
    rep.check("haptics to the glove", round(hap / dt, 1), ">=", 55.0, "/s")
    for kind, r in faults.items():
        print(
            f"  fault '{kind}' x{len(r['safe'])}: fault -> all-off sent p50 {pct(r['safe'], 0.5) * 1e3:.1f} / max "
            f"{max(r['safe']) * 1e3:.1f} ms; -> glove ERMs reported off max "
            f"{max(r['erm_off']) * 1e3 if r['erm_off'] else float('nan'):.1f} ms; return -> OK p50 "
            f"{pct(r['back'], 0.5) * 1e3:.0f} / max {max(r['back']) * 1e3:.0f} ms"
        )
        rep.check(f"{kind}: fault -> hand path safe (max)", round(max(r["safe"]) * 1e3, 1), "<=", 100.0, "ms")
        if r["erm_off"]:
            rep.figure(f"{kind}: fault -> glove ERMs reported off (max)", round(max(r["erm_off"]) * 1e3, 1), "ms")
        rep.check(f"{kind}: return -> health OK (max)", round(max(r["back"]) * 1e3), "<=", 1000.0, "ms")
        rep.check(f"{kind}: rounds that recovered", r["recovered"], "==", len(r["safe"]))
    return rep.finish()


def _wait(pred, timeout_s=5.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.002)
    return bool(pred())


def measure_faults(twin, path, link, rounds: int) -> dict:
    """Fault -> safe and return -> OK times for the port vanishing and for a stall."""
    kinds = {"port vanishes": (twin.unplug, twin.replug), "stall": (twin.stall, lambda: twin.stall(False))}
    out = {}
    for kind, (inject, restore) in kinds.items():
        r = {"safe": [], "erm_off": [], "back": [], "recovered": 0}
        for _ in range(rounds):
            if not _wait(lambda: path.health().state is LinkState.OK and path.bus.stats["force_reads"] > 0):
                break
            time.sleep(0.3)  # forces flowing again, ERMs at their squeezing duty
            path.last_safe = None
            t0 = time.monotonic()
            inject()
            _wait(lambda t0=t0: path.last_safe is not None and path.last_safe[1] >= t0, 2.0)
            r["safe"].append((path.last_safe[1] - t0) if path.last_safe else float("inf"))
            if link is not None:
                seq0 = (link.latest().seq if link.latest() else -1) + 1
                st = None

                def off(seq0=seq0):
                    nonlocal st
                    st = link.latest()
                    return st is not None and st.seq >= seq0 and not any(st.erm_duty)

                if _wait(off, 2.0):
                    r["erm_off"].append(st.t_host_s - t0)
            time.sleep(0.4)  # the hand stays away a while
            t1 = time.monotonic()
            restore()
            if _wait(lambda: path.health().state is LinkState.OK, 5.0):
                r["back"].append(time.monotonic() - t1)
                r["recovered"] += 1
            else:
                r["back"].append(float("inf"))
        out[kind] = r
    return out


if __name__ == "__main__":
    raise SystemExit(main())
