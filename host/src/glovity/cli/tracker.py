"""CLI: `glovity tracker monitor` (live wrist pose from one of the pose sources)."""

from __future__ import annotations

import json
import sys
import time

from glovity.cli import _args as A
from glovity.cli._view import is_terminal, paced

TRACKER_EPILOG = """\
Sources:
  vive      a Vive Tracker through SteamVR (extra `vive`); --serial picks it (without --serial the
            connected devices and their serials are listed)
  survive   libsurvive (pysurvive, built from source on Python 3.11+); --name is its object name
  replay    a recorded pose stream (--file, JSON Lines, format in devices/tracker/README.md)
  scripted  a circle in OpenVR space, for trying the monitor without hardware
--record FILE writes what is shown as a pose stream that `--source replay` plays back.
"""


def register(cli) -> None:
    p = cli.add(
        "tracker",
        "monitor",
        help="live wrist pose (position, orientation, rate, staleness) from a tracker source",
        description="Show the wrist tracker's pose as it arrives: position (m) and quaternion in the source's\n"
        "space and, with --zup, converted from OpenVR's +Y-up axes to z-up; the sample rate; and whether\n"
        "the stream is stale (no valid pose for stale_after_s: the arm path holds).",
        epilog=TRACKER_EPILOG,
    )
    p.add_argument("--source", choices=["vive", "survive", "replay", "scripted"], default="vive")
    p.add_argument("--serial", type=A.text(64), help="vive: the tracker's serial number (e.g. LHR-1A2B3C4D)")
    p.add_argument("--name", type=A.text(64), help="survive: libsurvive's object name (e.g. T20)")
    p.add_argument("--file", type=A.existing_file, help="replay: the pose stream file")
    p.add_argument(
        "--speed", type=A.number(0.01, 100.0), default=1.0, help="replay: playback speed, 0.01..100 (default 1)"
    )
    p.add_argument("--zup", action="store_true", help="show poses converted from OpenVR (+Y up) to z-up")
    p.add_argument("--record", type=A.text(), help="also write the samples to this pose stream file")
    p.add_argument("--json", action="store_true", help="one JSON object per line instead of a live line")
    A.add_duration(p)
    A.add_print_hz(p, 10.0)
    p.set_defaults(func=_monitor)


def _make_source(args):
    from glovity.errors import ConfigError

    if args.source == "vive":
        from glovity.devices.tracker.vive import ViveConfig, ViveTracker

        if not args.serial:
            return None
        return ViveTracker(ViveConfig(serial=args.serial))
    if args.source == "survive":
        from glovity.devices.tracker.survive import SurviveConfig, SurviveTracker

        return SurviveTracker(SurviveConfig(name=args.name or ""))
    if args.source == "replay":
        from glovity.devices.tracker.replay import ReplaySource

        if not args.file:
            raise ConfigError("--source replay needs --file PATH (a pose stream)")
        return ReplaySource(args.file, speed=args.speed)
    from glovity.devices.tracker.scripted import ScriptedPoseSource, circle

    return ScriptedPoseSource(circle())


def _list_vive() -> int:
    from glovity.devices.tracker.vive import CLASS_NAMES, list_devices
    from glovity.errors import DeviceNotFound, require_package

    openvr = require_package("openvr", "vive", "The Vive Tracker source")
    try:
        system = openvr.init(openvr.VRApplication_Other)
    except openvr.OpenVRError as exc:
        raise DeviceNotFound(f"SteamVR is not reachable ({exc}); start SteamVR first") from exc
    try:
        for d in list_devices(system):
            print(f"{d.index:3d}  {CLASS_NAMES.get(d.device_class, d.device_class):16s} {d.serial}")
    finally:
        openvr.shutdown()
    print("pick a tracker with --serial SERIAL")
    return 0


def _monitor(args) -> int:
    import numpy as np

    from glovity.devices.tracker.frames import sample_to_zup

    src = _make_source(args)
    if src is None:
        return _list_vive()
    if args.zup:
        frame = "zup"
    elif args.source == "replay":
        from glovity.devices.tracker.replay import read_pose_stream

        frame = str(read_pose_stream(args.file).header.get("frame", "unknown"))
    else:
        frame = "openvr" if args.source in ("vive", "scripted") else "libsurvive"
    writer = None
    if args.record:
        from glovity.devices.tracker.replay import PoseStreamWriter

        writer = PoseStreamWriter(args.record, frame=frame, source=src.name).open()
    t_end = None if args.duration_s is None else time.monotonic() + args.duration_s
    period = 1.0 / args.print_hz
    live = is_terminal(sys.stdout)  # a refreshing line on a terminal; one line per sample into a pipe
    count = 0
    t_start = time.monotonic()

    def on_sample(s):
        nonlocal count
        count += 1
        if writer is not None:
            writer.write(sample_to_zup(s) if args.zup else s)

    src.add_listener(on_sample)
    try:
        with src:
            for now in paced(src.wait_sample, period, t_end):
                s = src.latest()
                if s is not None and args.zup:
                    s = sample_to_zup(s)
                rate = count / max(now - t_start, 1e-6)
                stale = src.is_stale(now)
                if args.json:
                    rec = {
                        "t_s": now,
                        "source": src.name,
                        "frame": frame,
                        "seq": s.seq if s else 0,
                        "position_m": None if s is None else [float(v) for v in s.position_m],
                        "quat_wxyz": None if s is None else [float(v) for v in s.quat_wxyz],
                        "valid": bool(s.valid) if s else False,
                        "rate_hz": round(rate, 1),
                        "stale": stale,
                        "invalid_samples": src.invalid_samples,
                    }
                    print(json.dumps(rec), flush=True)
                else:
                    p = s.position_m if s is not None else np.full(3, np.nan)
                    q = s.quat_wxyz if s is not None else np.full(4, np.nan)
                    print(
                        ("\r" if live else "") + f"{src.name} [{frame}]  p {p[0]:+.4f} {p[1]:+.4f} {p[2]:+.4f} m  "
                        f"q {q[0]:+.3f} {q[1]:+.3f} {q[2]:+.3f} {q[3]:+.3f}  {rate:6.1f} Hz  "
                        + ("STALE" if stale else "ok   "),
                        end="" if live else "\n",
                        flush=True,
                    )
                if getattr(src, "finished", False):
                    break
                if src.error is not None:
                    raise src.error
    finally:
        if writer is not None:
            writer.close()
    if not args.json and live:
        print()
    return 0
