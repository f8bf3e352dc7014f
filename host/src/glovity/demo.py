"""`make demo`: the Glovity rig end to end on its twins, no hardware.

Every device is a twin speaking its real wire protocol on a pseudo-terminal:
the glove twin runs the real firmware main loop on emulated IMUs, Hall sensor
and ERMs; the RH56 twin closes its fingers on a virtual card; the FT300 twin
streams a scripted contact wrench; the forearm twin is four XL330s behind a
U2D2 that the real dynamixel-sdk talks to. The host runs what it runs on the
rig: GloveLink -> retargeting with Hall pinch -> RH56, RH56 forces -> glove
ERMs, and FT300 -> filter -> Eq. 1-2 -> forearm servos. A live view runs for
a few seconds, then a summary of every path and of what was read back from
the devices after stopping (the glove's applied ERM duty, each servo's Torque
Enable and position). Ctrl-C or SIGTERM stops it the same way (exit 130); it
exits 1, naming why, when a twin died, a device was lost and not recovered, or
a device could not be confirmed safe; the twin processes are stopped on every
exit path (and get SIGTERM if the demo itself is killed).

--glove-only shows just the glove link (glove twin -> GloveLink -> monitor).
"""

from __future__ import annotations

import json
import sys
import time

from glovity.cli import _args as A
from glovity.cli._view import show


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
            stats = monitor(link, args.duration_s, args.json, refresh_s=1.0 / args.print_hz)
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
    problems = [f"{health.message} (not recovered)"] if health.unrecovered else []
    if not stats["states"]:
        problems.append(f"glove on {port}: no state frame arrived")
    if stats["drops"]:
        problems.append(f"glove on {port}: {stats['drops']} frames dropped")
    return _verdict(problems, stats["interrupted"])


def _verdict(problems: list[str], interrupted: bool) -> int:
    """1 with every reason named when something failed; else 130 when interrupted; else 0."""
    for p in dict.fromkeys(problems):
        print(f"glovity demo: FAILED: {p}", file=sys.stderr)
    if problems:
        return 1
    return 130 if interrupted else 0


def _rig(args) -> int:
    from glovity.runtime.rig import Rig, render, run_problems, summary_lines

    print("starting the twins (glove, RH56, forearm, FT300) ...", file=sys.stderr, flush=True)
    t0 = time.monotonic()
    rig = Rig(loop_hz=args.loop_hz)
    problems: list[str] = []
    interrupted = False
    max_duty = [0.0] * 5
    max_force = [0] * 6
    with rig:
        print(f"rig up in {time.monotonic() - t0:.1f} s", file=sys.stderr, flush=True)
        t_start = time.monotonic()
        st = rig.status()
        try:
            while time.monotonic() - t_start < args.duration_s:
                time.sleep(1.0 / args.print_hz)
                died = rig.problems_now()
                if died:  # a twin is gone: stop now, and say which
                    problems += died
                    break
                st = rig.status()
                for i, d in enumerate(st["hand"]["erm_duty"] or ()):
                    max_duty[i] = max(max_duty[i], d)
                for i, f in enumerate(st["hand"]["forces_g"] or ()):
                    max_force[i] = max(max_force[i], f or 0)
                if args.json:
                    print(json.dumps(st), flush=True)
                else:
                    show(render(st, time.monotonic() - t_start))
        except KeyboardInterrupt:  # Ctrl-C or SIGTERM: stop the rig below, then exit 130
            interrupted = True
        try:
            st = rig.status()
        except Exception as exc:  # noqa: BLE001 - a dead device may not answer; keep the last status
            problems.append(f"reading the final status failed: {type(exc).__name__}: {exc}")
        problems += rig.unrecovered()
    report = rig.report
    print()
    print("\n".join(summary_lines(st, report, args.loop_hz, max_force, max_duty)))
    return _verdict(problems + report.problems + run_problems(st), interrupted)


def build_parser():
    ap = A.GlovityArgumentParser(prog="python -m glovity.demo", description=__doc__, formatter_class=_raw())
    A.add_duration(ap, "how long to run the live view (default 8 s)")
    ap.set_defaults(duration_s=8.0)
    ap.add_argument(
        "--loop-hz", type=A.integer(10, 200, "Hz"), default=100, help="glove loop rate, 10..200 (default 100)"
    )
    A.add_print_hz(ap, 4.0)
    ap.add_argument("--json", action="store_true", help="print JSON lines instead of the live view")
    ap.add_argument("--glove-only", action="store_true", help="only glove twin -> GloveLink -> monitor")
    ap.add_argument("-v", "--verbose", action="count", default=0, help="more log output and tracebacks")
    return ap


def _raw():
    import argparse

    return argparse.RawDescriptionHelpFormatter


def main(argv: list[str] | None = None) -> int:
    from glovity.cli.main import run, setup_logging

    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:
        if exc.code in (0, None):
            raise
        return int(exc.code) if isinstance(exc.code, int) else 2
    setup_logging(args.verbose)
    return run(_glove_only if args.glove_only else _rig, args, args.verbose)


if __name__ == "__main__":
    sys.exit(main())
