"""`glovity glove ...`: the glove through GloveLink (monitor, selftest, config, repl, calibrate,
calibrate-hall, haptics-test) and the one-time IMU re-addressing."""

from __future__ import annotations


import json
import shlex
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path


from glovity.cli import _args as A
from glovity.cli._view import show
from glovity.protocol.spec import ERM_NAMES as ERMS
from glovity.protocol.spec import IMU_NAMES as IMUS

FINGERS = ("index", "middle", "ring", "little")


def add_port_args(p) -> None:
    p.add_argument(
        "--port", type=A.PORT, help="glove serial port or pyserial URL (default: find by USB VID:PID 303a:4001)"
    )
    p.add_argument(
        "--twin",
        action="store_true",
        help="start the glove twin (real firmware on emulated sensors) in-process and use it",
    )


@contextmanager
def open_glove(args, twin_motion: str = "demo", **cfg):
    """(GloveLink, twin) on --port, or on an in-process glove twin with --twin (twin None otherwise).

    A glove that was lost (or faulted) and had not come back when the command's
    work ended makes the command fail with the link's message (exit 1).
    """
    from glovity.devices.glove.link import GloveLink, GloveLinkConfig
    from glovity.errors import DeviceError

    twin = None
    port = args.port
    if getattr(args, "twin", False):
        from glovity.devices.glove.twin import GloveTwin

        twin = GloveTwin(motion=twin_motion)
        port = twin.start()
    try:
        link = GloveLink(A.config_from_flags(GloveLinkConfig, "glove", port=port, **cfg))
        try:
            link.connect()
            yield link, twin
            snap = link.final_health
            if snap.unrecovered:
                raise DeviceError(f"{snap.message} (not recovered)")
        finally:
            link.close()
    finally:
        if twin is not None:
            twin.stop()


@contextmanager
def open_link(args, **cfg):
    """GloveLink on --port, or on an in-process glove twin with --twin."""
    with open_glove(args, **cfg) as (link, _twin):
        yield link


def render_table(state, stats) -> str:
    lines = []
    lines.append(
        f"glove on {stats['port']}   rate {stats['rate_hz']:7.1f} Hz   frames {stats['frames']}   "
        f"drops {stats['drops']} (crc {stats['crc_errors']})   gaps {stats['gaps']}   "
        f"reconnects {stats['reconnects']}"
    )
    lat = stats.get("latency_ms_p99")
    lines.append(
        f"arrival jitter p50/p99 {stats.get('latency_ms_p50')}/{lat} ms   {'STALE' if stats['stale'] else 'live'}"
    )
    if state is None:
        lines.append("(no state yet)")
        return "\n".join(lines)
    lines.append("")
    lines.append("finger     bend_deg")
    for name, b in zip(FINGERS, state.bend_deg):
        lines.append(f"  {name:<8} {b:8.2f}")
    lines.append(
        f"  thumb    bend {state.thumb_bend_deg:8.2f}   rotation {state.thumb_rot_deg:8.2f}"
        f"   drift <= {state.thumb_rot_drift_deg:5.2f}"
    )
    bar = "#" * int(round(state.pinch * 20))
    lines.append(f"pinch {state.pinch:5.3f} [{bar:<20}]   hall {state.hall_uv / 1000:8.1f} mV")
    lines.append("imu   " + "  ".join(f"{n}:{'ok' if ok else 'FAIL'}" for n, ok in zip(IMUS, state.imu_ok)))
    lines.append("erm   " + "  ".join(f"{n}:{d:4.2f}" for n, d in zip(ERMS, state.erm_duty)))
    lines.append(
        f"loop {state.loop_us} us   overruns {state.overruns}   flags 0x{state.flags:02x}   "
        f"device t {state.t_device_s:10.3f} s"
    )
    return "\n".join(lines)


def monitor(link, duration_s: float | None, as_json: bool, out=None, refresh_s: float = 0.1) -> dict:
    """Live view until duration_s (or Ctrl-C); returns the final stats, with "interrupted": True
    when Ctrl-C (or SIGTERM) ended it."""
    out = out or sys.stdout
    t_end = None if duration_s is None else time.monotonic() + duration_s
    last_seq = None
    interrupted = False
    try:
        while t_end is None or time.monotonic() < t_end:
            if as_json:
                s = link.wait_state(0.2)
                if s is not None and s.seq != last_seq:
                    last_seq = s.seq
                    out.write(json.dumps(s.as_dict()) + "\n")
                    out.flush()
            else:
                time.sleep(refresh_s)
                show(render_table(link.latest(), link.stats), out)
    except KeyboardInterrupt:
        interrupted = True
    return {**link.stats, "interrupted": interrupted}


def _health_line(link) -> str:
    h = link.final_health
    line = f"glove health {h.state.value}: lost {h.losses}x, recovered {h.recoveries}x, stale {h.stale_events}x"
    return line + (f" (last problem: {h.last_problem})" if h.last_problem else "")


def _cmd_monitor(args) -> int:
    with open_link(args) as link:  # a glove lost and not back at the end: DeviceError, exit 1
        stats = monitor(link, args.duration_s, args.json, refresh_s=1.0 / args.print_hz)
        health = _health_line(link)
    if not args.json:
        print(f"\n{stats['states']} states at {stats['rate_hz']} Hz, drops {stats['drops']}, gaps {stats['gaps']}")
        print(health)
    return 130 if stats["interrupted"] else 0


def selftest_failures(rep: dict) -> list[str]:
    """What a STATUS report says is broken (empty: every check passed)."""
    bad = []
    for key, what in (("imu_present", "absent"), ("imu_sane", "not sane at rest")):
        missing = [n for i, n in enumerate(IMUS) if not int(rep[key]) >> i & 1]
        if missing:
            bad.append(f"IMU {', '.join(missing)} {what}")
    if not rep["hall_ok"]:
        bad.append(f"Hall sensor reads {rep['hall_uv']} uV, outside hall.min_uv..max_uv")
    missing = [n for i, n in enumerate(ERMS) if not int(rep["erm_ok"]) >> i & 1]
    if missing:
        bad.append(f"ERM {', '.join(missing)} PWM not configured")
    return bad


def _cmd_selftest(args) -> int:
    # a self-test checks the IMUs at rest (|w| < 200 deg/s): the twin's hand holds still for it
    with open_glove(args, twin_motion="rest") as (link, _twin):
        rep = link.selftest()
        port = link.port
    bad = selftest_failures(rep)
    if args.json:
        print(json.dumps({**rep, "failures": bad}))
    else:
        for k, v in rep.items():
            if k in ("imu_present", "imu_sane"):
                v = ", ".join(f"{n}:{'ok' if int(v) >> i & 1 else 'FAIL'}" for i, n in enumerate(IMUS))
            elif k == "erm_ok":
                v = ", ".join(f"{n}:{'ok' if int(v) >> i & 1 else 'FAIL'}" for i, n in enumerate(ERMS))
            print(f"{k:12} {v}")
    if bad:
        print(f"glovity: error: glove self-test on {port} FAILED: {'; '.join(bad)}", file=sys.stderr)
        return 1
    return 0


def _cmd_config(args) -> int:
    from glovity.devices.glove.link import CommandError
    from glovity.errors import ConfigError

    value = args.value  # JSON, finite: parsed by the argument type
    try:
        with open_link(args) as link:
            if args.value is not None:
                got = link.config_set(args.key, value)
                if args.save:
                    link.config_save()
            else:
                got = link.config_get(args.key)
    except CommandError as exc:
        if not exc.bad_input:
            raise
        raise ConfigError(str(exc)) from exc  # the glove refused the key or the value: bad input, exit 2
    print(json.dumps({args.key: got}))
    return 0


def _cmd_repl(args) -> int:
    with open_link(args) as link:
        link.repl()
    print("the glove left its loop; the REPL is free (e.g. `mpremote connect PORT repl`)")
    return 0


def run_calibration(link, glove_id: str, hold_s: float, before_step, log=None, thumb_rotation: bool = True):
    """Capture every calibration step from `link` and return the RetargetCalibration.

    `before_step(step, text)` returns when the user holds the pose (the CLI
    prompts or waits; tests move the glove twin). Nothing is saved here.
    """
    from glovity.paths.retarget import CALIBRATION_STEPS, CalibrationCapture

    log = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
    cap = CalibrationCapture()
    for n, (step, text) in enumerate(CALIBRATION_STEPS, 1):
        log(f"[{n}/{len(CALIBRATION_STEPS)}] {text}")
        before_step(step, text)
        frames = []
        link.add_listener(frames.append)
        try:
            time.sleep(hold_s)
        finally:
            link.remove_listener(frames.append)
        for s in frames:
            cap.add(step, s)
        log(f"    captured {len(frames)} frames")
    return cap.result(glove_id, thumb_rotation=thumb_rotation)


def _cmd_calibrate(args) -> int:
    from glovity.config import to_mapping
    from glovity.paths.retarget import CALIBRATION_STEPS, save_calibration

    def before_step(step, text):
        if twin is not None:
            # the twin's scripted user holds each pose; wait until the glove's estimate has settled on it
            twin.hold_calibration_pose(step)
            time.sleep(args.wait_s if args.yes else 0.6)
        elif args.yes:
            time.sleep(args.wait_s)
        else:
            input("    press Enter when you hold the pose... ")

    with open_glove(args, twin_motion="rest") as (link, twin):
        glove_id = args.glove_id or link.glove_id
        print(
            f"calibrating glove {glove_id!r} on {link.port}: {len(CALIBRATION_STEPS)} poses, {args.hold_s:.1f} s each",
            file=sys.stderr,
        )
        cal = run_calibration(link, glove_id, args.hold_s, before_step, thumb_rotation=not args.skip_thumb_rotation)
    if not args.dry_run:
        path = save_calibration(cal)
        print(f"saved to {path}", file=sys.stderr)
    print(json.dumps(to_mapping(cal)))
    return 0


def _calibrate_hall(args) -> int:
    from glovity.devices.glove.link import CALIBRATE

    def step(prompt: str, closure: float) -> None:
        if args.yes or twin is not None:
            print(prompt)
        else:
            input(prompt + " Press Enter when ready. ")
        if twin is not None:  # its scripted hand follows the prompts
            twin.hold_pinch(closure)
            time.sleep(0.5)  # the scripted hand moves there in 0.3 s

    with open_glove(args, twin_motion="rest") as (link, twin):
        step("1/2: open your hand fully (thumb away from the index finger) and hold it still.", 0.0)
        open_uv = link.calibrate_hall(CALIBRATE.OPEN)
        print(f"   open hand reads {open_uv} uV")
        step("2/2: press the thumb pad firmly against the index fingertip and hold.", 1.0)
        pinched_uv = link.calibrate_hall(CALIBRATE.PINCHED)
        print(f"   pinch reads {pinched_uv} uV")
        link.calibrate_hall(CALIBRATE.APPLY)
        lo = link.config_get("hall.h_low_uv")
        hi = link.config_get("hall.h_high_uv")
        if args.save:
            link.config_save()
    print(
        json.dumps(
            {"open_uv": open_uv, "pinched_uv": pinched_uv, "h_low_uv": lo, "h_high_uv": hi, "saved": bool(args.save)}
        )
    )
    if not args.save:
        print("thresholds applied until the glove restarts; rerun with --save to keep them", file=sys.stderr)
    return 0


def _cmd_haptics_test(args) -> int:
    from glovity.errors import DeviceError
    from glovity.runtime.readback import glove_erms_after_off

    off = (0.0,) * 5
    with open_link(args) as link:
        try:
            for i, name in enumerate(ERMS):
                duty = [0.0] * 5
                duty[i] = args.duty
                print(f"ERM {name}: {args.duty:.2f} for {args.pulse_s:.1f} s", flush=True)
                t_end = time.monotonic() + args.pulse_s
                while time.monotonic() < t_end:  # keep refreshing: the glove's watchdog stops idle ERMs
                    link.send_haptics(duty)
                    time.sleep(0.02)
                link.send_haptics(off)
                time.sleep(args.gap_s)
        finally:
            try:
                link.send_haptics(off)
            except DeviceError:
                pass  # the glove is gone: its 200 ms watchdog stops the motors; the error is raised above
        applied = glove_erms_after_off(link, timeout_s=1.0)  # "off" is what the glove reports applying
        if applied is None or any(applied):
            raise DeviceError(
                f"glove on {link.port}: the ERMs were not reported off within 1 s "
                f"(applied duties {applied if applied is not None else 'unknown'}); unplug the glove"
            )
    print(f"all ERMs off (applied duties read back from the glove: {' '.join(f'{d:.2f}' for d in applied)})")
    return 0


def readdress_command(port: str, old: int, new: int, bus: int) -> list[str]:
    """The mpremote command line that runs glovefw.readdress on the glove."""
    mpremote = str(Path(sys.executable).with_name("mpremote"))
    if not Path(mpremote).exists():
        mpremote = "mpremote"
    code = f"import glovefw.readdress as r; r.run(0x{old:02x}, 0x{new:02x}, {bus})"
    return [mpremote, "connect", port, "exec", code]


def _readdress(args) -> int:
    from glovity.errors import ConfigError

    old, new = args.from_addr, args.to_addr
    if old == new:
        raise ConfigError(f"--from and --to are the same address (0x{old:02x}): give the new address with --to")
    port = args.port
    if port is None and not args.dry_run:
        from glovity.devices.usb import GLOVE, find_port

        port = find_port(GLOVE, "glove", "connect the glove by USB or pass --port /dev/ttyACM0")
    cmd = readdress_command(port or "<port>", old, new, args.bus)
    if args.dry_run:
        print(shlex.join(cmd))
        return 0
    print(f"re-addressing the JY61P at 0x{old:02x} -> 0x{new:02x} on I2C bus {args.bus} via {port}")
    r = subprocess.run(cmd, capture_output=True, text=True)
    sys.stdout.write(r.stdout)
    sys.stderr.write(r.stderr)
    if r.returncode != 0 or "readdress: OK" not in r.stdout:
        print(
            "glovity: re-addressing FAILED. Only the one IMU must be on the bus, at --from; power-cycle it "
            "and retry. Then restart the firmware: mpremote connect PORT reset",
            file=sys.stderr,
        )
        return 1
    print("done: power-cycle the IMU, then restart the glove (mpremote connect PORT reset)")
    return 0


def register(cli) -> None:
    p = cli.add(
        "glove",
        "monitor",
        help="live decoded glove state",
        description="Show the glove's live state: finger bends, thumb, Hall pinch, IMU health,\n"
        "ERM duties and link statistics (rate, dropped frames, CRC errors, sequence gaps).\n"
        "A refreshing table for people, or one JSON object per state frame with --json.",
    )
    add_port_args(p)
    p.add_argument("--json", action="store_true", help="one JSON object per state frame instead of the table")
    A.add_duration(p)
    A.add_print_hz(p, 10.0, "table refresh rate (--json prints every state frame)")
    p.set_defaults(func=_cmd_monitor)

    p = cli.add(
        "glove",
        "selftest",
        help="run the glove's self-test and print the report",
        description="Ask the firmware to run its self-test (IMU presence and sanity, Hall range,\n"
        "ERM channels) and print the STATUS report. Exit code 1 if any check failed (named on stderr).",
    )
    add_port_args(p)
    p.add_argument("--json", action="store_true", help="print the report (and the failed checks) as JSON")
    p.set_defaults(func=_cmd_selftest)

    p = cli.add(
        "glove",
        "config",
        help="get or set one firmware config value",
        description="Read a firmware config value by dotted key, or set it with a JSON value.\n"
        "Example: glovity glove config erm.watchdog_ms 250 --save",
    )
    add_port_args(p)
    p.add_argument("key", type=A.config_key, help="dotted key, e.g. hall.h_low_uv")
    p.add_argument(
        "value", nargs="?", type=A.json_value, help="JSON value to set: 250, 1.5, true, '\"text\"' (omit to read)"
    )
    p.add_argument("--save", action="store_true", help="persist to the glove's flash (/config.json)")
    p.set_defaults(func=_cmd_config)

    p = cli.add(
        "glove",
        "repl",
        help="stop the firmware loop and give the REPL back",
        description="Sends the REPL command: ERMs off, the firmware leaves its loop and the\n"
        "MicroPython REPL is free. (`make deploy` does not need this: mpremote's Ctrl-C\n"
        "interrupts a streaming glove, because no host frame ever contains 0x03.)",
    )
    add_port_args(p)
    p.set_defaults(func=_cmd_repl)

    p = cli.add(
        "glove",
        "calibrate",
        help="guided retargeting calibration: open, fist, thumb, pinch",
        description="Capture five poses (open hand, fist, thumb flexed, thumb opposed, pinch) "
        "and save the retargeting calibration as JSON keyed by the glove id, under "
        "$GLOVITY_HOME (default ~/.local/share/glovity)/calibration/glove-retarget/<glove id>.json. "
        "Prints the calibration as JSON.",
    )
    add_port_args(p)
    p.add_argument("--glove-id", type=A.identifier, help="save under this id instead of the glove's own")
    p.add_argument(
        "--hold-s", type=A.duration_s(60.0), default=1.0, help="capture time per pose, up to 60 s (default 1 s)"
    )
    A.add_yes(p, "do not wait for Enter: wait --wait-s before each capture (scripts, tests)", old="--no-prompt")
    p.add_argument(
        "--wait-s",
        type=A.number(0.0, 600.0, "s"),
        default=2.0,
        help="with --yes: delay before a capture, 0..600 s (default 2)",
    )
    p.add_argument("--dry-run", action="store_true", help="change nothing: print the calibration without saving it")
    p.add_argument(
        "--skip-thumb-rotation",
        action="store_true",
        help="keep the default thumb rotation span (if the glove's thumb rotation estimate does not follow the thumb)",
    )
    p.set_defaults(func=_cmd_calibrate)

    p = cli.add(
        "glove",
        "calibrate-hall",
        help="calibrate the Hall pinch thresholds for this user",
        description="Captures the Hall reading with the hand open and with thumb and index pressed "
        "together (the glove averages hall.cal_samples loops each), then the firmware "
        "derives h_low = open + cal_low_frac*(pinched-open) and h_high = open + "
        "cal_high_frac*(pinched-open). --save stores them on the glove (/config.json).",
    )
    add_port_args(p)
    A.add_yes(p, "do not wait for Enter between the steps")
    p.add_argument("--save", action="store_true", help="store the thresholds on the glove (CONFIG_SAVE)")
    p.set_defaults(func=_calibrate_hall)

    p = cli.add(
        "glove",
        "haptics-test",
        help="pulse each ERM in turn (thumb, index, middle, ring, little)",
        description="Pulse every ERM motor through GloveLink.send_haptics, one after the other, "
        "then turn them all off and confirm it from the applied duty the glove reports.",
    )
    add_port_args(p)
    p.add_argument("--duty", type=A.number(0.0, 1.0), default=0.8, help="pulse duty 0..1 (default 0.8)")
    p.add_argument("--pulse-s", type=A.duration_s(10.0), default=0.5, help="pulse length, up to 10 s (default 0.5 s)")
    p.add_argument(
        "--gap-s", type=A.number(0.0, 10.0, "s"), default=0.3, help="pause between ERMs, 0..10 s (default 0.3 s)"
    )
    p.set_defaults(func=_cmd_haptics_test)

    p = cli.add(
        "glove",
        "readdress-imu",
        help="give one JY61P a new I2C address (once per IMU, before assembly)",
        description="All JY61P ship at 0x50. With ONLY the IMU to change on the glove's I2C bus, runs "
        "the WIT sequence (KEY=0xB588 unlock, IICADDR=new, SAVE) on the glove through "
        "`mpremote exec` (mpremote interrupts the streaming firmware by itself). "
        "Default plan: hand 0x50, thumb 0x51, index 0x52, middle 0x53, ring 0x54, little 0x55.",
    )
    p.add_argument("--from", dest="from_addr", type=A.i2c_address, default=0x50, help="current address (default 0x50)")
    p.add_argument("--to", dest="to_addr", type=A.i2c_address, required=True, help="new address, 0x08..0x77, e.g. 0x51")
    p.add_argument("--bus", type=A.integer(0, 1), default=0, help="I2C controller, 0 or 1 (default 0)")
    p.add_argument("--port", type=A.PORT, help="glove serial port (default: find by USB VID:PID 303a:4001)")
    p.add_argument(
        "--dry-run", action="store_true", help="change nothing: print the mpremote command instead of running it"
    )
    p.set_defaults(func=_readdress)
