"""`make demo`: the Glovity rig end to end on its twins, no hardware.

Every device is a twin speaking its real wire protocol on a pseudo-terminal:
the glove twin runs the real firmware main loop on emulated IMUs, Hall sensor
and ERMs; the RH56 twin closes its fingers on a virtual card; the FT300 twin
streams a scripted contact wrench; the forearm twin is four XL330s behind a
U2D2 that the real dynamixel-sdk talks to. The host runs what it runs on the
rig: GloveLink -> retargeting with Hall pinch -> RH56, RH56 forces -> glove
ERMs, and FT300 -> filter -> Eq. 1-2 -> forearm servos. A live view runs for
a few seconds, then a summary of every path.

--glove-only shows just the glove link (glove twin -> GloveLink -> monitor).
"""

from __future__ import annotations

import argparse
import json
import sys
import time


def _glove_only(args) -> int:
    from glovity.cli.glove import monitor
    from glovity.devices.glove.link import GloveLink, GloveLinkConfig
    from glovity.devices.glove.twin import GloveTwin

    twin = GloveTwin(loop_hz=args.loop_hz)
    port = twin.start()
    print(f"glove twin (real firmware on emulated sensors) serving on {port}", file=sys.stderr)
    try:
        with GloveLink(GloveLinkConfig(port=port)) as link:
            info = link.info
            print(
                f"connected: glove {info.glove_id}, protocol {info.proto[0]}.{info.proto[1]}, "
                f"firmware {'.'.join(map(str, info.firmware))}",
                file=sys.stderr,
            )
            stats = monitor(link, args.duration_s, args.json)
            health = link.final_health
    finally:
        twin.stop()
    print()
    print("summary")
    print(f"  frames      {stats['frames']} ({stats['states']} state frames)")
    print(f"  rate        {stats['rate_hz']} Hz (configured {args.loop_hz} Hz)")
    print(f"  drops       {stats['drops']} (crc errors {stats['crc_errors']})")
    print(f"  gaps        {stats['gaps']} ({stats['missing_frames']} frames missing)")
    print(f"  jitter p99  {stats['latency_ms_p99']} ms above the best arrival")
    print(f"  health      {health.state.value} (lost {health.losses}x, recovered {health.recoveries}x)")
    if health.unrecovered:
        print(f"glovity: {health.message} (not recovered)", file=sys.stderr)
    return 0 if stats["states"] > 0 and stats["drops"] == 0 and not health.unrecovered else 1


def _rig(args) -> int:
    from glovity.runtime.rig import Rig, render

    print("starting the twins (glove, RH56, forearm, FT300) ...", file=sys.stderr, flush=True)
    t0 = time.monotonic()
    with Rig(loop_hz=args.loop_hz) as rig:
        print(f"rig up in {time.monotonic() - t0:.1f} s", file=sys.stderr, flush=True)
        t_start = time.monotonic()
        max_duty = [0.0] * 5
        max_force = [0] * 6
        try:
            while time.monotonic() - t_start < args.duration_s:
                time.sleep(0.25)
                st = rig.status()
                for i, d in enumerate(st["hand"]["erm_duty"] or ()):
                    max_duty[i] = max(max_duty[i], d)
                for i, f in enumerate(st["hand"]["forces_g"] or ()):
                    max_force[i] = max(max_force[i], f or 0)
                if args.json:
                    print(json.dumps(st), flush=True)
                else:
                    sys.stdout.write("\x1b[H\x1b[2J" + render(st, time.monotonic() - t_start) + "\n")
                    sys.stdout.flush()
        except KeyboardInterrupt:
            pass
        st = rig.status()
    g, h, w = st["glove"], st["hand"], st["wrench"]
    print()
    print("summary")
    print(
        f"  glove    {g['states']} state frames at {g['rate_hz']} Hz (configured {args.loop_hz}), "
        f"drops {g['drops']} (crc {g['crc_errors']}), gaps {g['gaps']}"
    )
    print(
        f"  hand     {h['writes']} angle writes at {h['write_hz']} Hz, force reads {h['force_read_hz']} Hz, "
        f"haptics {h['haptics_hz']} Hz; peak fingertip force (g) {max_force}; "
        f"peak ERM duty {[round(d, 2) for d in max_duty]}"
    )
    print(
        f"  wrench   {w['samples']} FT frames mapped at {w['rate_hz']} Hz, latency p50/p99 "
        f"{w['latency_p50_ms'] and round(w['latency_p50_ms'], 3)}/{w['latency_p99_ms'] and round(w['latency_p99_ms'], 3)} ms, "
        f"stale events {w['stale_events']}"
    )
    print("  hardware left safe: ERMs off, servos at neutral with torque off, twins stopped")
    if g["health"] in ("lost", "fault"):
        print(f"glovity: the glove ended {g['health']}: {rig.glove.final_health.message}", file=sys.stderr)
    ok = (
        g["health"] not in ("lost", "fault")
        and g["states"] > 0
        and g["drops"] == 0
        and (h["writes"] or 0) > 0
        and w["samples"] > 0
        and not h["fault"]
        and not w["fault"]
    )
    return 0 if ok else 1


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m glovity.demo", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--duration-s", type=float, default=8.0, help="how long to run the live view")
    ap.add_argument("--loop-hz", type=int, default=100, help="glove loop rate (100 default, up to 200)")
    ap.add_argument("--json", action="store_true", help="print JSON lines instead of the live view")
    ap.add_argument("--glove-only", action="store_true", help="only glove twin -> GloveLink -> monitor")
    args = ap.parse_args(argv)
    return _glove_only(args) if args.glove_only else _rig(args)


if __name__ == "__main__":
    sys.exit(main())
