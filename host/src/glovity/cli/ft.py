"""`glovity ft monitor`: the Robotiq FT300's live wrench, raw and tare-compensated."""

from __future__ import annotations


import json
import time

from glovity.cli._args import SENSOR_DOWN_RPY, float_vector


FT_EPILOG = """\
The sensor is found by USB VID:PID (FTDI USB-RS485 adapter) unless --port is given.
Try it without hardware: `glovity twin ft300` in one shell, then
`glovity ft monitor --port <port printed by the twin>`.
"""


def _load_tare(serial: str, path: str | None):
    from glovity import storage
    from glovity.paths.tare import TareResult

    p = storage.calibration_path("ft300", serial) if path is None else path
    try:
        return TareResult.from_dict(storage.load_json(p)), str(p)
    except FileNotFoundError:
        if path is not None:
            raise
        return None, None


def _fmt(v) -> str:
    return " ".join(f"{x:+9.3f}" for x in v)


def _monitor(args) -> int:
    import numpy as np

    from glovity.devices.ft300.driver import FT300, FT300Config
    from glovity.paths.tare import compensate, gravity_in_sensor, rotation_from_rpy_deg

    g = gravity_in_sensor(rotation_from_rpy_deg(args.orientation_rpy_deg))
    t_end = None if args.duration_s is None else time.monotonic() + args.duration_s
    period = 1.0 / max(args.print_hz, 0.1)
    with FT300(FT300Config(port=args.port)) as ft:
        tare, tare_path = _load_tare(ft.serial_number, args.tare_file)
        if not args.json:
            print(
                f"FT300 {ft.serial_number} firmware {ft.firmware} on {ft.port}; "
                f"tare: {tare_path or 'none (run glovity wrench tare)'}",
                flush=True,
            )
        next_print = time.monotonic()
        while t_end is None or time.monotonic() < t_end:
            ft.wait_sample(period)
            now = time.monotonic()
            if now < next_print:
                continue
            next_print = now + period
            s = ft.latest()
            st = ft.stats
            raw = s.wrench if s is not None else np.full(6, np.nan)
            comp = compensate(raw, g, tare) if tare is not None else None
            if args.json:
                rec = {
                    "t_s": now,
                    "seq": s.seq if s else 0,
                    "raw": [float(v) for v in raw],
                    "compensated": None if comp is None else [float(v) for v in comp],
                    "saturated": bool(s.saturated) if s else False,
                    "age_ms": None if s is None else 1000.0 * (now - s.t_s),
                    **st,
                }
                print(json.dumps(rec), flush=True)
            else:
                lines = [
                    "\x1b[H\x1b[2J" + f"FT300 {ft.serial_number} on {ft.port}   Ctrl-C to stop",
                    f"{'':14}{'fx_n':>9} {'fy_n':>9} {'fz_n':>9} {'tx_nm':>9} {'ty_nm':>9} {'tz_nm':>9}",
                    f"{'raw':14}{_fmt(raw)}",
                    f"{'compensated':14}{_fmt(comp) if comp is not None else '(no tare saved for this serial)'}",
                    f"rate {st['rate_hz']:6.1f} Hz  frames {st['frames']}  crc errors {st['crc_errors']}  "
                    f"resyncs {st['resyncs']}  dropped bytes {st['dropped_bytes']}  restarts {st['restarts']}",
                    ("STALE" if st["stale"] else "ok") + ("  SATURATED" if s is not None and s.saturated else ""),
                ]
                print("\n".join(lines), flush=True)
    return 0


def register(cli) -> None:
    p = cli.add(
        "ft",
        "monitor",
        help="live FT300 wrench: raw, tare-compensated, frame rate and fault counters",
        description="Stream the Robotiq FT300 and show the raw wrench (sensor frame), the wrench with bias\n"
        "and payload gravity removed (the tare saved for this sensor's serial by `glovity wrench tare`),\n"
        "the frame rate and the parser's fault counters (CRC errors, resyncs, dropped bytes, restarts).",
        epilog=FT_EPILOG,
    )
    p.add_argument("--port", help="serial port of the FT300 (default: find the FTDI adapter by VID:PID)")
    p.add_argument("--json", action="store_true", help="print one JSON object per line instead of a table")
    p.add_argument("--duration-s", type=float, default=None, help="stop after this many seconds (default: Ctrl-C)")
    p.add_argument("--print-hz", type=float, default=10.0, help="display/JSON rate (default 10)")
    p.add_argument(
        "--orientation-rpy-deg",
        type=float_vector(3, "--orientation-rpy-deg"),
        default=list(SENSOR_DOWN_RPY),
        help="sensor orientation in the arm base frame for payload compensation, roll,pitch,yaw "
        "degrees (default 180,0,0: tool pointing down)",
    )
    p.add_argument("--tare-file", help="tare JSON to use (default: the one saved for this sensor's serial)")
    p.set_defaults(func=_monitor)
