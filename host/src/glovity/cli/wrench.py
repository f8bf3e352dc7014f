"""`glovity wrench ...`: wrench feedback on the forearm (run, preview, tare, calibrate, setup-servo)."""

from __future__ import annotations


import json
import sys
import time

from glovity.cli import _args as A
from glovity.cli._view import show
from glovity.cli.ft import _fmt as _fmt6
from glovity.cli.ft import WRENCH, add_orientation, add_payload_sim


RUN_EPILOG = """\
Config file (--config, JSON or TOML): the top-level keys are the mapping's fields (as in
glovity/data/wrench_default.json, see `glovity wrench preview`); two optional sections:
  "forearm": ForearmConfig fields (baud, servo_ids, operating_mode, goal_current_ma,
             slew_deg_per_s, ramp_s, read_period_s, fast_sync_read, return_delay_time_us, ...)
  "path":    WrenchPathConfig fields (stale_after_s, watchdog_period_s, ...)
The servo neutral is the forearm calibration's (`glovity wrench calibrate`); the safe range is
the tighter of the calibration and the mapping's safe_min_deg/safe_max_deg.

Safety: the first command ramps from where the servos are; a stale FT stream (no valid
frame for stale_after_s, default 50 ms) sends them to neutral until it resumes; on exit,
error, Ctrl-C or SIGTERM they go to neutral and torque goes off.

Without hardware: glovity wrench run --twin --duration-s 10
"""


def _fmt(v, width=8, prec=2) -> str:
    if v is None:
        return "-"
    return " ".join(f"{x:{width}.{prec}f}" for x in v)


def _run(args) -> int:
    from glovity.runtime.wrench_run import WrenchRunOptions, run_wrench

    opts = WrenchRunOptions(
        ft_port=args.ft_port,
        forearm_port=args.forearm_port,
        config=args.config,
        twin=args.twin,
        baud=args.baud,
        tare_file=args.tare_file,
        no_tare=args.no_tare,
        orientation_rpy_deg=tuple(args.orientation_rpy_deg),
        duration_s=args.duration_s,
        print_hz=args.print_hz,
    )
    header = [""]

    def on_start(text, warnings):
        header[0] = text  # the warnings were logged by the driver when they arose: printed once, by the log

    def on_row(row):
        if args.json:
            print(json.dumps(row), flush=True)
        else:
            _print_table(header[0], row)

    res = run_wrench(opts, on_start=on_start, on_row=on_row)
    if args.json:
        print(json.dumps({"summary": res.as_dict()}), flush=True)
    out = sys.stderr if res.exit_code == 1 else sys.stdout
    for line in res.summary:
        print(line, file=out)
    return res.exit_code


def _print_table(header: str, r: dict) -> None:
    lat = "-" if r["latency_p50_ms"] is None else f"{r['latency_p50_ms']:.2f} / {r['latency_p99_ms']:.2f} ms"
    lines = [
        header,
        "",
        "wrench (filtered, N / N*m)      fx       fy       fz       tx       ty       tz",
        f"                          {_fmt(r['wrench'], 8, 3)}",
        "",
        "servo                            1        2        3        4",
        f"  target   deg            {_fmt(r['target_deg'])}",
        f"  command  deg            {_fmt(r['command_deg'])}",
        f"  present  deg            {_fmt(r['present_deg'])}",
        f"  current  mA             {_fmt(r['current_ma'], 8, 0)}",
        "",
        f"rate {r['rate_hz']:6.1f} Hz   latency p50/p99 {lat}   late {r['late_cycles']}   "
        f"stale {'YES' if r['stale'] else 'no'} (events {r['stale_events']})",
        f"FT {r['ft_rate_hz']:6.1f} Hz   crc errors {r['ft_crc_errors']}   restarts {r['ft_restarts']}   "
        f"t {r['t_s']:.1f} s   (Ctrl-C: neutral, torque off, exit)",
        f"FT300 {_health_text(r['ft_health'])}   forearm {_health_text(r['forearm_health'])}",
    ]
    if r["safe"]:
        lines.append(f"SAFE STATE (servos to neutral): {r['safe_reason']}")
    show("\n".join(lines))


def _health_text(h) -> str:
    if h is None:
        return "-"
    extra = f" (losses {h['losses']}, recoveries {h['recoveries']})" if h["losses"] else ""
    return h["state"].upper() + extra


def _read_orientations(path):
    import math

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
        or not all(
            isinstance(r, list)
            and len(r) == 3
            and all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in r)
            for r in rpys
        )
    ):
        raise ConfigError(f"{path}: orientations_rpy_deg must be a list of [roll, pitch, yaw] in degrees")
    return [rotation_from_rpy_deg(r) for r in rpys]


def _tare(args) -> int:
    import numpy as np

    from glovity import storage
    from glovity.devices.ft300.driver import FT300, FT300Config
    from glovity.paths.tare import fit_tare, gravity_in_sensor
    from glovity.runtime.tare_capture import collect_readings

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
    elif args.world:
        from glovity.world.scripts import TareWorld

        twin = TareWorld()  # the MuJoCo world's arm holds the FT300 at each orientation
        port = twin.start()
        move_to = twin.move_to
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
        "source": "twin" if args.twin else ("world" if args.world else "manual"),
        "created_unix_s": time.time(),
    }
    path = None
    if not args.no_save:
        path = storage.save_json(storage.calibration_path("ft300", serial), res.to_dict())
    truth = twin.truth() if args.world else None
    if args.json:
        print(json.dumps({**res.to_dict(), "saved_to": str(path) if path else None, "world_truth": truth}))
    else:
        print(f"FT300 {serial}: tare from {len(poses)} orientations x {args.samples} samples")
        print(f"  bias        {_fmt6(res.bias)}")
        print(f"  mass        {res.mass_kg:.4f} kg")
        print(f"  COM         {_fmt6(res.com_m)} m")
        print(f"  residual    {res.residual_rms_force_n:.4f} N rms, {res.residual_rms_torque_nm:.5f} N*m rms")
        if truth is not None:
            print(f"  (world model: mass {truth['mass_kg']:.4f} kg, COM {_fmt6(truth['com_m'])} m)")
        elif twin is not None:
            print(
                f"  (twin truth: bias {_fmt6(args.sim_bias)}, mass {args.sim_mass_kg} kg, COM {_fmt6(args.sim_com_m)} m)"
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
    from glovity.paths.wrench_map import COMPONENTS, WrenchMapper
    from glovity.paths.wrench_path import load_run_config

    cfg, _, _ = load_run_config(args.config)  # the same files `wrench run --config` takes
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
    print(f"wrench (FT)   {_fmt6(args.wrench)}")
    print(f"wrench (hand) {_fmt6(hand)}")
    print("weights       " + "  ".join(f"{k}={v:.3f}" for k, v in out["weights"].items()))
    for i in range(4):
        c = out["coefficients"][i]
        flag = "  (clamped)" if out["clamped"][i] else ""
        print(
            f"servo {i + 1}: {theta[i]:8.2f} deg  (neutral {cfg.theta_init_deg[i]:.1f}, "
            f"c fy={c['fy']:.3f} fx={c['fx']:.3f}){flag}"
        )
    return 0


def _capture(fa, prompt: str, interactive: bool):
    if interactive:
        input(prompt + " Press Enter to capture. ")
    st = None
    for _ in range(5):
        st = fa.read_status(check=True)
        if st is not None:
            break
        time.sleep(0.02)
    if st is None:
        from glovity.errors import DeviceError

        raise DeviceError(f"forearm on {fa.port}: no status reply while capturing; check the bus")
    return st.position_deg.copy()


def _calibrate(args) -> int:
    import numpy as np

    from glovity.devices.forearm import calibration as calib
    from glovity.devices.forearm.bus import Forearm, ForearmConfig, min_watchdog_ms
    from glovity.errors import GlovityError

    ids = list(args.servo_ids)
    half_range = calib.check_half_range_deg(args.half_range_deg)
    cfg = A.config_from_flags(
        ForearmConfig,
        "forearm",
        port=args.port,
        baud=args.baud,
        servo_ids=ids,
        operating_mode="position",
        rx_timeout_floor_ms=args.rx_timeout_ms,
        bus_watchdog_ms=min_watchdog_ms(args.rx_timeout_ms),
    )
    # Limits wide open while calibrating: the old calibration must not constrain the new one.
    wide = calib.ForearmCalibration("calibrating", [calib.ServoCalibration(i, 180.0, 0.0, 360.0) for i in ids])
    interactive = not args.yes
    fa = Forearm(cfg, calibration=wide)
    fa.connect(enable_torque=False)
    try:
        device_id = args.device_id or calib.device_id_for_port(fa.port)
        if interactive:
            print(f"Calibrating the forearm on {fa.port} (device {device_id}); torque is OFF on servos {ids}.")
        neutral = _capture(fa, "Move all servos to NEUTRAL (pads just touching the forearm).", interactive)
        if interactive:
            a = _capture(fa, "Move each servo to ONE END of its comfortable range.", interactive)
            b = _capture(fa, "Move each servo to the OTHER END of its range.", interactive)
            lo, hi = np.minimum(a, b), np.maximum(a, b)
        else:
            lo = np.clip(neutral - half_range, 0.0, 360.0)
            hi = np.clip(neutral + half_range, 0.0, 360.0)
    finally:
        fa.close()
    servos = []
    for sid, n, a, b in zip(ids, neutral, lo, hi):
        if not a + 1.0 <= n <= b - 1.0:
            raise GlovityError(  # a capture that went wrong, not bad input: exit 1
                f"servo {sid}: neutral {n:.1f} deg is not inside its captured range "
                f"[{a:.1f}, {b:.1f}] deg (need 1 deg on each side); run the calibration again"
            )
        servos.append(calib.ServoCalibration(sid, round(float(n), 2), round(float(a), 2), round(float(b), 2)))
    cal = calib.ForearmCalibration(device_id, servos)
    path = calib.save(cal)
    if args.json:
        from glovity.config import to_mapping

        print(json.dumps({"path": str(path), **to_mapping(cal)}))
    else:
        print(f"saved {path}")
        print("servo   neutral_deg   min_deg   max_deg")
        for s in servos:
            print(f"{s.servo_id:5d}   {s.neutral_deg:11.2f}   {s.min_deg:7.2f}   {s.max_deg:7.2f}")
    return 0


SETUP_DESCRIPTION = """\
Set a new Dynamixel XL330-M288-T up for the forearm, ONE SERVO AT A TIME. A new servo answers
as id 1 at 57600 bps; the forearm driver wants ids 1..4 at 1000000 bps (or the baud in its config).

Procedure, for each of the four servos:
  1. connect ONLY this servo to the U2D2 (unplug the others; the daisy chain shares one bus,
     and several new servos all answer as id 1) and power it (5 V);
  2. run  glovity wrench setup-servo --id N   (N = 1, 2, 3, 4; --baud if your config differs);
  3. label the servo with its id, unplug it, go on with the next one.

The command scans the seven XL330 bauds (9600, 57600, 115200, 1M, 2M, 3M, 4M), refuses if it
finds no servo, more than one, or a model other than XL330-M288 (1200), turns torque off,
writes ID (register 7) and then Baud Rate (register 8), re-opens the port at the new baud
and checks that the servo answers there with its new id. Nothing else in the servo changes."""


SETUP_EPILOG = """\
Examples:
  glovity wrench setup-servo --scan                    list every servo at every baud
  glovity wrench setup-servo --id 3 --dry-run          show what would be written
  glovity wrench setup-servo --id 3 --baud 1000000 --port /dev/ttyUSB0

Without hardware: `glovity twin forearm --servo-ids 1 --baud 57600` (a servo out of the box)
in one shell, then `glovity wrench setup-servo --id 3 --port <port printed by the twin>`."""


def _setup_servo(args) -> int:
    from glovity.devices.forearm import setup as fs
    from glovity.errors import ConfigError

    if not args.scan and args.servo_id is None:
        raise ConfigError("setup-servo: give --id N (the forearm uses 1..4), or --scan to only list the servos")
    if not args.scan:
        fs.validate_target(args.servo_id, args.baud)
    bauds = tuple(args.scan_bauds) if args.scan_bauds else fs.SCAN_BAUDS
    with fs.ServoSetup(args.port, scan_ids=args.scan_ids, bauds=bauds, rx_timeout_floor_ms=args.rx_timeout_ms) as su:
        if not args.json:
            how = "a broadcast ping" if args.scan_ids is None else "pings of ids " + fs.describe_ids(args.scan_ids)
            print(f"scanning {su.port} with {how} at {', '.join(str(b) for b in bauds)} bps ...", flush=True)
        scan = su.scan()
        # scan.warnings were logged by the scan itself: printed once, by the log
        if args.scan:
            if args.json:
                print(
                    json.dumps(
                        {
                            "port": su.port,
                            "bauds": list(bauds),
                            "duration_s": round(scan.duration_s, 3),
                            "servos": [s.as_dict() for s in scan.servos],
                        }
                    )
                )
            else:
                _print_scan(scan)
            return 0
        res = su.setup(args.servo_id, args.baud, dry_run=args.dry_run, scan=scan)
    if args.json:
        print(json.dumps(res.as_dict()))
        return 0
    f = res.found
    print(f"found servo {f.servo_id} ({f.model_name}, firmware {f.firmware_version}) at {f.baud} bps")
    if res.dry_run:
        print("dry run: nothing written. The plan:")
    for k, step in enumerate(res.steps, 1):
        print(f"  {k}. {step}" + ("" if res.dry_run else "  [done]"))
    if not res.dry_run and res.verified is not None:
        v = res.verified
        print(
            f"servo {v.servo_id} answers at {v.baud} bps (model {v.model_number}). Label it '{v.servo_id}', "
            "unplug it and connect the next servo."
        )
    return 0


def _print_scan(scan) -> None:
    if not scan.servos:
        print(f"no servo answered ({scan.how()}, {scan.duration_s:.1f} s)")
        return
    print("   id   model              firmware   baud (code)")
    for s in scan.servos:
        code = s.as_dict()["baud_code"]
        fw = "-" if s.firmware_version is None else str(s.firmware_version)
        print(f"  {s.servo_id:3d}   {s.model_number:5d} {s.model_name:<12s} {fw:>8s}   {s.baud} ({code})")
    print(f"{len(scan.servos)} servo(s) ({scan.how()}, {scan.duration_s:.1f} s)")


SERVO_IDS = A.int_list_of(0, 252)


def add_rx_timeout(p) -> None:
    p.add_argument(
        "--rx-timeout-ms",
        type=A.number(0.0, 5000.0, "ms", lo_open=True),
        default=None,
        help="floor of the servo reply timeout, up to 5000 ms (default: the SDK's ~34 ms; raise on a loaded host)",
    )


def register(cli) -> None:
    p = cli.add(
        "wrench",
        "run",
        help="FT300 -> mapping -> forearm servos, with a live view of wrench and angles",
        description="Render the measured wrench on the forearm: every valid FT300 frame is tare-compensated,\n"
        "filtered (dynamic time window), mapped to four servo angles (the paper's Eq. 1-2) and sent to\n"
        "the four XL330 servos in one sync write. Shows the wrench, target/commanded/present angles,\n"
        "servo currents, the rate and the arrival -> sync-write latency (p50/p99).",
        epilog=RUN_EPILOG,
    )
    p.add_argument("--ft-port", type=A.PORT, help="serial port of the FT300 (default: find by USB VID:PID)")
    p.add_argument("--forearm-port", type=A.PORT, help="serial port of the U2D2 (default: find by USB VID:PID)")
    p.add_argument(
        "--config", type=A.existing_file, help="mapping config (+ optional forearm/path sections), JSON or TOML"
    )
    p.add_argument(
        "--twin",
        action="store_true",
        help="run the FT300 and forearm twins in-process with a scripted contact wrench (no hardware)",
    )
    p.add_argument(
        "--baud", type=A.xl330_baud(), default=None, help="forearm baud, an XL330 baud (default 1000000; up to 4000000)"
    )
    p.add_argument(
        "--tare-file", type=A.existing_file, help="FT300 tare JSON (default: the one saved for the sensor's serial)"
    )
    p.add_argument("--no-tare", action="store_true", help="use the raw wrench (no bias/payload compensation)")
    add_orientation(p)
    A.add_duration(p)
    A.add_print_hz(p, 10.0)
    p.add_argument("--json", action="store_true", help="one JSON object per line instead of the table")
    p.set_defaults(func=_run)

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
        "--wrench",
        required=True,
        type=WRENCH,
        help="fx,fy,fz,tx,ty,tz in the FT300 frame (N, N*m; forces within +-300 N, torques +-30 N*m)",
    )
    p.add_argument(
        "--config",
        type=A.existing_file,
        help="mapping config JSON/TOML, or a `wrench run` config (its forearm/path sections are ignored here); "
        "default: the packaged wrench_default.json",
    )
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=_preview)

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
        "  --world         the FT300 twin on the MuJoCo world: the simulated UR5e holds the RH56 at each\n"
        "                  orientation; the fit should give the model's hand mass and centre of mass.\n"
        "  --port/auto     a real sensor: the arm is not driven by this command yet, so for each\n"
        "                  orientation it prints the target (sensor roll,pitch,yaw in the arm base frame)\n"
        "                  and waits for Enter once the wrist is there (jog the UR5e on the pendant).\n"
        "Keep the hand free of contact and still while the readings are taken.",
        epilog='Orientations file (JSON): {"orientations_rpy_deg": [[180, 0, 0], [135, 0, 0], ...]}\n'
        "with at least three clearly different tilts (30 degrees or more apart).",
    )
    p.add_argument("--port", type=A.PORT, help="serial port of the FT300 (default: find by VID:PID)")
    p.add_argument("--twin", action="store_true", help="use an in-process FT300 twin with a simulated payload")
    p.add_argument(
        "--world", action="store_true", help="the MuJoCo world's arm holds the hand at each orientation (no hardware)"
    )
    p.add_argument(
        "--orientations",
        type=A.existing_file,
        help="JSON file with orientations_rpy_deg (default: the scripted set)",
    )
    p.add_argument(
        "--samples", type=A.integer(1, 10_000), default=50, help="readings averaged per orientation (default 50)"
    )
    p.add_argument(
        "--settle-s",
        type=A.number(0.0, 60.0, "s"),
        default=0.5,
        help="wait after reaching an orientation, 0..60 s (default 0.5)",
    )
    add_payload_sim(
        p,
        ("--sim-mass-kg", "--sim-com-m", "--sim-bias", "--sim-noise-force-n"),
        (0.6, [0.0, 0.0, 0.08], [2.0, -1.0, 5.0, 0.1, -0.05, 0.02], 0.1),
        "--twin: ",
    )
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--no-save", action="store_true", help="do not save the result")
    p.set_defaults(func=_tare)

    p = cli.add(
        "wrench",
        "calibrate",
        help="set each forearm servo's neutral and safe limits by hand; saved per device",
        description="Torque goes off; the wearer moves the servos by hand and presses Enter to capture:\n"
        "  1. all four servos at NEUTRAL (pads just touching the forearm),\n"
        "  2. each servo at one end of its comfortable range,\n"
        "  3. each servo at the other end.\n"
        "The result is saved for this adapter's USB serial number and used by `glovity wrench run`\n"
        "(host clamp and the servos' Min/Max Position Limit registers).\n"
        "--yes captures the present positions as neutral and sets the limits to\n"
        "neutral +- --half-range-deg (for scripts and tests).",
        epilog="Without hardware: `glovity twin forearm` in one shell, then\n"
        "`glovity wrench calibrate --port <port printed by the twin> --yes`.",
    )
    p.add_argument("--port", type=A.PORT, help="serial port of the U2D2 (default: find by USB VID:PID)")
    p.add_argument("--baud", type=A.xl330_baud(), default=1_000_000, help="bus baud (default 1000000)")
    p.add_argument("--servo-ids", type=SERVO_IDS, default=[1, 2, 3, 4], help="servo ids, 0..252 (default 1,2,3,4)")
    p.add_argument(
        "--device-id", type=A.identifier, help="save under this id (default: the adapter's USB serial number)"
    )
    A.add_yes(
        p, "no prompts: neutral = present positions, limits = neutral +- --half-range-deg", old="--non-interactive"
    )
    p.add_argument(
        "--half-range-deg",
        type=A.number(1.0, 90.0, "deg"),
        default=30.0,
        help="with --yes: the safe range each side of neutral, 1..90 deg (default 30)",
    )
    add_rx_timeout(p)
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(func=_calibrate)

    p = cli.add(
        "wrench",
        "setup-servo",
        help="first-time setup of one XL330 servo: give it its forearm id and the bus baud",
        description=SETUP_DESCRIPTION,
        epilog=SETUP_EPILOG,
    )
    p.add_argument(
        "--id",
        type=A.integer(0, 252),
        dest="servo_id",
        default=None,
        help="id to give the servo (the forearm uses 1, 2, 3, 4); required unless --scan",
    )
    p.add_argument(
        "--baud",
        type=A.xl330_baud(),
        default=1_000_000,
        help="baud to set, bps (default 1000000, the forearm default; 2000000/3000000/4000000 allowed)",
    )
    p.add_argument("--port", type=A.PORT, help="serial port of the U2D2 (default: find by USB VID:PID)")
    p.add_argument(
        "--scan",
        action="store_true",
        help="only list every servo found at every baud (id, model, firmware, baud); writes nothing",
    )
    p.add_argument("--dry-run", action="store_true", help="change nothing: scan and print the plan, write nothing")
    p.add_argument(
        "--scan-ids",
        type=A.id_set,
        default=None,
        help="ping only these ids, e.g. 1-4 or 1,3 (about 34 ms per silent id and baud); "
        "default: a broadcast ping, which finds any id (about 10 s for the 7 bauds)",
    )
    p.add_argument(
        "--scan-bauds",
        type=A.bauds_list(A.xl330_baud()),
        default=None,
        help="bauds to scan, comma-separated (default all XL330 bauds: 9600,57600,115200,"
        "1000000,2000000,3000000,4000000)",
    )
    add_rx_timeout(p)
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    p.set_defaults(func=_setup_servo)
