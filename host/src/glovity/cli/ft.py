"""`glovity ft monitor`: the Robotiq FT300's live wrench, raw and tare-compensated."""

from __future__ import annotations


import json
import time

from glovity.cli import _args as A
from glovity.cli._args import SENSOR_DOWN_RPY
from glovity.cli._view import paced, show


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
    from glovity.runtime.readback import unrecovered

    g = gravity_in_sensor(rotation_from_rpy_deg(args.orientation_rpy_deg))
    t_end = None if args.duration_s is None else time.monotonic() + args.duration_s
    period = 1.0 / args.print_hz
    with FT300(A.config_from_flags(FT300Config, "ft300", port=args.port)) as ft:
        tare, tare_path = _load_tare(ft.serial_number, args.tare_file)
        if not args.json:
            print(
                f"FT300 {ft.serial_number} firmware {ft.firmware} on {ft.port}; "
                f"tare: {tare_path or 'none (run glovity wrench tare)'}",
                flush=True,
            )
        interrupted = False
        try:
            for now in paced(ft.wait_sample, period, t_end):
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
                        f"FT300 {ft.serial_number} on {ft.port}   Ctrl-C to stop",
                        f"{'':14}{'fx_n':>9} {'fy_n':>9} {'fz_n':>9} {'tx_nm':>9} {'ty_nm':>9} {'tz_nm':>9}",
                        f"{'raw':14}{_fmt(raw)}",
                        f"{'compensated':14}{_fmt(comp) if comp is not None else '(no tare saved for this serial)'}",
                        f"rate {st['rate_hz']:6.1f} Hz  frames {st['frames']}  crc errors {st['crc_errors']}  "
                        f"resyncs {st['resyncs']}  dropped bytes {st['dropped_bytes']}  restarts {st['restarts']}",
                        ("STALE" if st["stale"] else "ok") + ("  SATURATED" if s is not None and s.saturated else ""),
                    ]
                    show("\n".join(lines))
        except KeyboardInterrupt:  # Ctrl-C or SIGTERM: the sensor is closed below, then 130
            interrupted = True
        problems = unrecovered(ft)
    return A.exit_code(problems, interrupted)


# Forces within the FT300's +-300 N and torques within its +-30 N*m: the most the sensor can report.
WRENCH = A.float_vector(6, lo=[-300.0] * 3 + [-30.0] * 3, hi=[300.0] * 3 + [30.0] * 3, unit="N / N*m")


def add_payload_sim(p, flags: tuple[str, str, str, str], defaults: tuple, what: str = "") -> None:
    """The FT300 twin's simulated payload mass, centre of mass, bias and force noise (flags in that order;
    used by `twin ft300` and `wrench tare --twin`)."""
    mass, com, bias, noise = defaults
    kg, m, n = A.number(0.0, 10.0, "kg"), A.float_vector(3, lo=-1.0, hi=1.0, unit="m"), A.number(0.0, 50.0, "N")
    p.add_argument(flags[0], type=kg, default=mass, help=f"{what}simulated payload mass, 0..10 kg (default {mass:g})")
    p.add_argument(flags[1], type=m, default=com, help=f"{what}payload centre of mass x,y,z in the sensor frame (m)")
    p.add_argument(flags[2], type=WRENCH, default=bias, help=f"{what}simulated sensor bias fx,fy,fz,tx,ty,tz")
    p.add_argument(flags[3], type=n, default=noise, help=f"{what}Gaussian noise per force axis, 0..50 N")


def add_orientation(p) -> None:
    p.add_argument(
        "--orientation-rpy-deg",
        type=A.float_vector(3, lo=-360.0, hi=360.0, unit="deg"),
        default=list(SENSOR_DOWN_RPY),
        help="sensor orientation in the arm base frame for payload compensation, roll,pitch,yaw "
        "degrees, each -360..360 (default 180,0,0: tool pointing down)",
    )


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
    p.add_argument("--port", type=A.PORT, help="serial port of the FT300 (default: find the FTDI adapter by VID:PID)")
    p.add_argument("--json", action="store_true", help="print one JSON object per line instead of a table")
    A.add_duration(p)
    A.add_print_hz(p, 10.0)
    add_orientation(p)
    p.add_argument(
        "--tare-file",
        type=A.existing_file,
        help="tare JSON to use (default: the one saved for this sensor's serial)",
    )
    p.set_defaults(func=_monitor)
