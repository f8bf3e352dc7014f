"""CLI: `glovity ft monitor`, `glovity twin ft300`, `glovity wrench tare`, `glovity wrench preview`."""

from __future__ import annotations

import argparse
import json
import sys
import time


def _floats(text: str, n: int, what: str) -> list[float]:
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{what}: expected {n} comma-separated numbers, got {text!r}") from None
    if len(vals) != n:
        raise argparse.ArgumentTypeError(f"{what}: expected {n} comma-separated numbers, got {len(vals)}")
    return vals


def _vec(n: int, what: str):
    return lambda text: _floats(text, n, what)


SENSOR_DOWN_RPY = "180,0,0"

FT_EPILOG = """\
The sensor is found by USB VID:PID (FTDI USB-RS485 adapter) unless --port is given.
Try it without hardware: `glovity twin ft300` in one shell, then
`glovity ft monitor --port <port printed by the twin>`.
"""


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
        type=_vec(3, "--orientation-rpy-deg"),
        default=SENSOR_DOWN_RPY,
        help="sensor orientation in the arm base frame for payload compensation, roll,pitch,yaw "
        f"degrees (default {SENSOR_DOWN_RPY}: tool pointing down)",
    )
    p.add_argument("--tare-file", help="tare JSON to use (default: the one saved for this sensor's serial)")
    p.set_defaults(func=_monitor)

    p = cli.add(
        "twin",
        "ft300",
        help="serve an emulated Robotiq FT300 (Modbus + 100 Hz stream) on a pseudo-terminal",
        description="Start an FT300 twin on a pty and print one JSON line with its port, baud (19200),\n"
        "Modbus slave id (9) and serial number; serve until Ctrl-C/SIGTERM. It answers the ROS\n"
        "driver's start-up sequence and can simulate a payload (the hand) and noise.",
    )
    p.add_argument("--serial", default="TWN-0001", help="serial number the twin reports (ABC-1234 form)")
    p.add_argument(
        "--wrench", type=_vec(6, "--wrench"), default=None, help="constant contact wrench fx,fy,fz,tx,ty,tz (N, N*m)"
    )
    p.add_argument("--payload-mass-kg", type=float, default=0.0, help="simulated payload under the sensor")
    p.add_argument(
        "--payload-com-m",
        type=_vec(3, "--payload-com-m"),
        default=[0.0, 0.0, 0.0],
        help="payload centre of mass x,y,z in the sensor frame (m)",
    )
    p.add_argument("--bias", type=_vec(6, "--bias"), default=[0.0] * 6, help="simulated sensor bias")
    p.add_argument("--noise-force-n", type=float, default=0.0, help="Gaussian noise per force axis (N)")
    p.add_argument("--noise-torque-nm", type=float, default=0.0, help="Gaussian noise per torque axis (N*m)")
    p.add_argument("--streaming", action="store_true", help="start already streaming (as after a host crash)")
    p.set_defaults(func=_twin)

    p = cli.add(
        "wrench",
        "tare",
        help="fit the FT300 bias and the payload's mass and centre of mass; save per sensor",
        description="Take FT300 readings at several wrist orientations, fit bias, payload mass and centre of\n"
        "mass by least squares, print the residual and save the result for the sensor's serial number\n"
        "(used by `glovity ft monitor` and `glovity wrench run`).\n\n"
        "Where the orientations come from:\n"
        "  --twin          an in-process FT300 twin with a simulated payload; the scripted orientations\n"
        "                  (or --orientations) are applied to it. No hardware needed.\n"
        "  --port/auto     a real sensor: the arm is not driven by this command yet, so for each\n"
        "                  orientation it prints the target (sensor roll,pitch,yaw in the arm base frame)\n"
        "                  and waits for Enter once the wrist is there (jog the UR5e on the pendant).\n"
        "Keep the hand free of contact and still while the readings are taken.",
        epilog='Orientations file (JSON): {"orientations_rpy_deg": [[180, 0, 0], [135, 0, 0], ...]}\n'
        "with at least three clearly different tilts (30 degrees or more apart).",
    )
    p.add_argument("--port", help="serial port of the FT300 (default: find by VID:PID)")
    p.add_argument("--twin", action="store_true", help="use an in-process FT300 twin with a simulated payload")
    p.add_argument("--orientations", help="JSON file with orientations_rpy_deg (default: the scripted set)")
    p.add_argument("--samples", type=int, default=50, help="readings averaged per orientation (default 50)")
    p.add_argument("--settle-s", type=float, default=0.5, help="wait after reaching an orientation (default 0.5)")
    p.add_argument("--sim-mass-kg", type=float, default=0.6, help="--twin: payload mass (default 0.6)")
    p.add_argument(
        "--sim-com-m",
        type=_vec(3, "--sim-com-m"),
        default=[0.0, 0.0, 0.08],
        help="--twin: payload centre of mass in the sensor frame (default 0,0,0.08)",
    )
    p.add_argument(
        "--sim-bias", type=_vec(6, "--sim-bias"), default=[2.0, -1.0, 5.0, 0.1, -0.05, 0.02], help="--twin: sensor bias"
    )
    p.add_argument("--sim-noise-force-n", type=float, default=0.1, help="--twin: force noise (N)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--no-save", action="store_true", help="do not save the result")
    p.set_defaults(func=_tare)

    p = cli.add(
        "wrench",
        "preview",
        help="servo angles a wrench produces under the mapping config (for tuning)",
        description="Apply the FT->hand rotation and the paper's Eq. 1-2 to one wrench and print the hand-frame\n"
        "wrench, the weights w_j, the coefficients c_ji and the four servo angles (clamped to the safe\n"
        "range). No device is needed.",
        epilog="Example: glovity wrench preview --wrench 0,5,0,0.2,0,0 --json",
    )
    p.add_argument(
        "--wrench", required=True, type=_vec(6, "--wrench"), help="fx,fy,fz,tx,ty,tz in the FT300 frame (N, N*m)"
    )
    p.add_argument("--config", help="mapping config JSON/TOML (default: the packaged wrench_default.json)")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=_preview)


# -- handlers --------------------------------------------------------------------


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


def _twin(args) -> int:
    from glovity.devices.ft300.twin import FT300Twin
    from glovity.devices.twinport import serve_forever

    w = args.wrench
    twin = FT300Twin(
        wrench_fn=(lambda t: w) if w is not None else None,
        serial=args.serial,
        bias=args.bias,
        payload_mass_kg=args.payload_mass_kg,
        payload_com_m=args.payload_com_m,
        noise_force_n=args.noise_force_n,
        noise_torque_nm=args.noise_torque_nm,
        streaming=args.streaming,
    )
    return serve_forever(twin)


def _read_orientations(path):
    from glovity import config
    from glovity.errors import ConfigError
    from glovity.paths.tare import rotation_from_rpy_deg, scripted_orientations

    if path is None:
        return scripted_orientations()
    data = config.load_file(path)
    rpys = data.get("orientations_rpy_deg") if isinstance(data, dict) else None
    if (
        not isinstance(rpys, list)
        or not rpys
        or not all(isinstance(r, list) and len(r) == 3 and all(isinstance(v, (int, float)) for v in r) for r in rpys)
    ):
        raise ConfigError(f"{path}: orientations_rpy_deg must be a list of [roll, pitch, yaw] in degrees")
    return [rotation_from_rpy_deg(r) for r in rpys]


def _tare(args) -> int:
    import numpy as np

    from glovity import storage
    from glovity.devices.ft300.driver import FT300, FT300Config
    from glovity.paths.tare import collect_readings, fit_tare, gravity_in_sensor

    poses = _read_orientations(args.orientations)
    twin = None
    if args.twin:
        from glovity.devices.ft300.twin import FT300Twin

        twin = FT300Twin(
            bias=args.sim_bias,
            payload_mass_kg=args.sim_mass_kg,
            payload_com_m=args.sim_com_m,
            noise_force_n=args.sim_noise_force_n,
            noise_torque_nm=args.sim_noise_force_n / 20,
        )
        port = twin.start()

        def move_to(r):
            twin.set_gravity_in_sensor(gravity_in_sensor(r))
    else:
        port = args.port
        if not sys.stdin.isatty():
            print(
                "glovity: error: a real sensor needs the wrist moved to each orientation: run this in a "
                "terminal (or use --twin to try it without hardware)",
                file=sys.stderr,
            )
            return 2

        def move_to(r):
            rpy = _rpy_deg(r)
            input(
                f"move the sensor to roll {rpy[0]:.0f}, pitch {rpy[1]:.0f}, yaw {rpy[2]:.0f} deg "
                "(base frame), keep it still, press Enter "
            )

    try:
        with FT300(FT300Config(port=port)) as ft:
            wrenches, grav = collect_readings(ft, poses, move_to, samples_per_pose=args.samples, settle_s=args.settle_s)
            serial = ft.serial_number
    finally:
        if twin is not None:
            twin.stop()
    res = fit_tare(wrenches, grav)
    res.sensor_serial = serial
    res.meta = {
        "orientations_rpy_deg": [_rpy_deg(r) for r in poses],
        "samples_per_pose": args.samples,
        "source": "twin" if args.twin else "manual",
        "created_unix_s": time.time(),
    }
    path = None
    if not args.no_save:
        path = storage.save_json(storage.calibration_path("ft300", serial), res.to_dict())
    if args.json:
        print(json.dumps({**res.to_dict(), "saved_to": str(path) if path else None}))
    else:
        print(f"FT300 {serial}: tare from {len(poses)} orientations x {args.samples} samples")
        print(f"  bias        {_fmt(res.bias)}")
        print(f"  mass        {res.mass_kg:.4f} kg")
        print(f"  COM         {_fmt(res.com_m)} m")
        print(f"  residual    {res.residual_rms_force_n:.4f} N rms, {res.residual_rms_torque_nm:.5f} N*m rms")
        if twin is not None:
            print(
                f"  (twin truth: bias {_fmt(args.sim_bias)}, mass {args.sim_mass_kg} kg, COM {_fmt(args.sim_com_m)} m)"
            )
        print(f"  saved to {path}" if path else "  not saved (--no-save)")
    return 0 if np.isfinite(res.mass_kg) else 1


def _rpy_deg(r) -> list[float]:
    """[roll, pitch, yaw] deg of R = Rz(yaw) Ry(pitch) Rx(roll)."""
    import math

    pitch = math.asin(max(-1.0, min(1.0, -r[2][0])))
    roll = math.atan2(r[2][1], r[2][2])
    yaw = math.atan2(r[1][0], r[0][0])
    return [round(math.degrees(a), 6) for a in (roll, pitch, yaw)]


def _preview(args) -> int:
    from glovity.paths.wrench_map import COMPONENTS, WrenchMapper, load_map_config

    cfg = load_map_config(args.config)
    m = WrenchMapper(cfg)
    hand = m.to_hand(args.wrench)
    theta = m.map(args.wrench)
    unclamped = m.neutral_deg + m.offsets_deg(hand)
    out = {
        "wrench_ft": list(map(float, args.wrench)),
        "wrench_hand": [float(v) for v in hand],
        "weights": dict(zip(COMPONENTS, map(float, m.weights(hand)))),
        "coefficients": [dict(zip(COMPONENTS, map(float, row))) for row in m.coefficients(hand)],
        "servo_deg": [float(v) for v in theta],
        "unclamped_deg": [float(v) for v in unclamped],
        "clamped": [bool(abs(a - b) > 1e-9) for a, b in zip(theta, unclamped)],
        "config": args.config or "default",
    }
    if args.json:
        print(json.dumps(out))
        return 0
    print(f"config: {out['config']}")
    print(f"wrench (FT)   {_fmt(args.wrench)}")
    print(f"wrench (hand) {_fmt(hand)}")
    print("weights       " + "  ".join(f"{k}={v:.3f}" for k, v in out["weights"].items()))
    for i in range(4):
        c = out["coefficients"][i]
        flag = "  (clamped)" if out["clamped"][i] else ""
        print(
            f"servo {i + 1}: {theta[i]:8.2f} deg  (neutral {cfg.theta_init_deg[i]:.1f}, "
            f"c fy={c['fy']:.3f} fx={c['fx']:.3f}){flag}"
        )
    return 0
