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

    .venv/bin/python tests/bench/bench_hand.py [--duration-s 60] [--glove synthetic|twin]
"""

from __future__ import annotations

import argparse
import math
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "host" / "src"))

from glovity.devices.rh56.bus import HandBus, HandBusConfig  # noqa: E402
from glovity.devices.rh56.driver import RH56, RH56Config  # noqa: E402
from glovity.devices.rh56.twin import RH56Twin, VirtualObject  # noqa: E402
from glovity.paths.hand_path import HandPath, HandPathConfig  # noqa: E402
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
    args = ap.parse_args()

    mode = args.glove
    if mode == "auto":
        try:
            import glovity.devices.glove.twin  # noqa: F401

            mode = "twin"
        except ImportError:
            mode = "synthetic"

    with RH56Twin(wire_time=True, obj=VirtualObject.cylinder()) as twin:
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
            bus.latencies_s.clear()
            bus.bus_wait_s.clear()
            bus.bus_wait_during.clear()
            w0, f0, h0, t0 = bus.stats["writes"], bus.stats["force_reads"], path.haptics_sent, time.monotonic()
            time.sleep(args.duration_s)
            st = bus.stats
            dt = time.monotonic() - t0
            lat = list(bus.latencies_s)
            wait = list(bus.bus_wait_s)
            during = list(bus.bus_wait_during)
            offsets = list(link._stats.offsets) if link else []
            writes, forces, hap = st["writes"] - w0, st["force_reads"] - f0, path.haptics_sent - h0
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
    if offsets:
        late = [o - min(offsets) for o in offsets]
        print(
            f"  glove frames' arrival after their device time, above the fastest (pty transport and "
            f"reader thread; a reader busy writing shows here): p50 {pct(late, 0.5) * 1e3:.3f} ms  "
            f"p99 {pct(late, 0.99) * 1e3:.3f} ms"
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
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
