"""`glovity hand run|monitor`, `glovity glove haptics-test|calibrate`, `glovity twin rh56`."""

from __future__ import annotations

import json
import sys
import time
from contextlib import ExitStack
from types import SimpleNamespace

DOFS = ("little", "ring", "middle", "index", "thumb_bend", "thumb_rotation")
ERMS = ("thumb", "index", "middle", "ring", "little")
OBJECTS = ("none", "cylinder", "card")


def _hand_config(port, hand_id, baud):
    from glovity.devices.rh56.driver import RH56Config

    return RH56Config(port=port, hand_id=hand_id, baud=baud)


def _add_hand_args(p, flag: str) -> None:
    p.add_argument(
        flag,
        dest="hand_port",
        help="RS-485 adapter port of the RH56 (default: find an FTDI/CH340/CP210x adapter by USB VID:PID)",
    )
    p.add_argument("--hand-id", type=int, default=1, help="RH56 hand id (default 1)")
    p.add_argument("--baud", type=int, default=115200, help="RS-485 baud (default 115200)")


def _virtual_object(name: str):
    from glovity.devices.rh56.twin import VirtualObject

    return {"none": None, "cylinder": VirtualObject.cylinder(), "card": VirtualObject.card()}[name]


def _fmt(v, width=6):
    return f"{'-':>{width}}" if v is None else f"{v:>{width}}"


def render_hand(fb, extra: dict | None = None) -> str:
    from glovity.devices.rh56 import codec as c

    lines = ["DOF              cmd    act  force_g  status               error"]
    for i, name in enumerate(DOFS):

        def at(seq, i=i):
            return None if seq is None else seq[i]

        st = at(fb.status)
        err = at(fb.error)
        lines.append(
            f"{name:<15} {_fmt(at(fb.commanded))} {_fmt(at(fb.angles))} {_fmt(at(fb.forces_g), 8)}  "
            f"{(c.describe_status(st) if st is not None else '-'):<20} "
            f"{(c.describe_error(err) if err is not None else '-')}"
        )
    state = "LOST" if fb.lost else "HOLDING (fault)" if fb.holding else "ok"
    lines.append(f"hand: {state}")
    if fb.fault:
        lines.append(f"last fault: {fb.fault}")
    for k, v in (extra or {}).items():
        lines.append(f"{k}: {v}")
    return "\n".join(lines)


# -- hand run -------------------------------------------------------------------------


def _cmd_run(args) -> int:
    from glovity import config as cfgmod
    from glovity.cli.glove import open_link
    from glovity.devices.rh56.driver import RH56, HandBus
    from glovity.devices.rh56.twin import RH56Twin
    from glovity.paths.hand_path import HandPath, HandPathConfig
    from glovity.paths.retarget import Retargeter, RetargetCalibration, load_calibration, load_profile

    pcfg = cfgmod.load(HandPathConfig, args.config) if args.config else HandPathConfig()
    if args.profile:
        pcfg.profile = args.profile
    profile = load_profile(pcfg.profile)
    out = sys.stdout
    with ExitStack() as stack:
        hand_port = args.hand_port
        if args.twin:
            twin = stack.enter_context(RH56Twin(hand_id=args.hand_id, obj=_virtual_object(args.object)))
            hand_port = twin.path
        link = stack.enter_context(open_link(SimpleNamespace(port=args.glove_port, twin=args.twin)))
        glove_id = link.glove_id
        cal = load_calibration(glove_id)
        if cal is None:
            print(
                f"glovity: no retarget calibration for glove {glove_id!r}; using defaults "
                f"(run `glovity glove calibrate`)",
                file=sys.stderr,
            )
            cal = RetargetCalibration(glove_id=glove_id)
        hand = RH56(_hand_config(hand_port, args.hand_id, args.baud))
        stack.callback(hand.close)
        hand.connect()
        path = HandPath(link, HandBus(hand, pcfg.bus), Retargeter(profile, cal, pcfg.cutoff_hz), pcfg)
        stack.enter_context(path)
        t_end = None if args.duration_s is None else time.monotonic() + args.duration_s
        try:
            while t_end is None or time.monotonic() < t_end:
                time.sleep(0.1)
                st = path.status()
                if args.json:
                    out.write(json.dumps(st) + "\n")
                else:
                    gs = link.stats
                    extra = {
                        "ERM duty": "  ".join(f"{n}:{d:4.2f}" for n, d in zip(ERMS, path.last_duty)),
                        "rates": f"glove {gs['rate_hz']} Hz   hand writes {st['bus_write_hz']} Hz   "
                        f"force reads {st['bus_force_read_hz']} Hz   haptics "
                        f"{st['haptics_hz']} Hz",
                        "glove": f"{glove_id} on {link.port} {'STALE' if link.is_stale() else 'live'}",
                    }
                    out.write("\x1b[H\x1b[2J" + render_hand(path.bus.feedback(), extra) + "\n")
                out.flush()
        except KeyboardInterrupt:
            pass
        final = path.status()
    if not args.json:
        print(
            f"\n{final['glove_frames']} glove frames, {final['bus_writes']} hand writes, "
            f"{final['bus_force_reads']} force reads, haptics {final['haptics_hz']} Hz"
        )
    return 0


# -- hand monitor ----------------------------------------------------------------------


def _cmd_monitor(args) -> int:
    from glovity.devices.rh56.driver import RH56, HandFeedback, RH56Error
    from glovity.devices.rh56.twin import RH56Twin

    out = sys.stdout
    with ExitStack() as stack:
        port = args.hand_port
        if args.twin:
            port = stack.enter_context(RH56Twin(hand_id=args.hand_id, obj=_virtual_object(args.object))).path
        hand = stack.enter_context(RH56(_hand_config(port, args.hand_id, args.baud)))
        if args.clear_error:
            hand.clear_error()
        t_end = None if args.duration_s is None else time.monotonic() + args.duration_s
        fault = None
        try:
            while t_end is None or time.monotonic() < t_end:
                t0 = time.monotonic()
                try:
                    angles, forces = hand.read_angles(), hand.read_forces()
                    status, error, temp = hand.read_status(), hand.read_error(), hand.read_temp()
                    fault = None
                except RH56Error as exc:  # keep monitoring: a monitor shows faults, it does not die
                    fault = str(exc)
                    angles = forces = status = error = temp = None
                if args.json:
                    out.write(
                        json.dumps(
                            {
                                "t_s": round(t0, 4),
                                "port": hand.port,
                                "hand_id": args.hand_id,
                                "angles": angles,
                                "forces_g": forces,
                                "status": status,
                                "error": error,
                                "temp_c": temp,
                                "fault": fault,
                            }
                        )
                        + "\n"
                    )
                else:
                    fb = HandFeedback(angles, forces, status, error, None, None, None, False, fault is not None, fault)
                    extra = {"temp_c": temp, "hand": f"id {args.hand_id} on {hand.port}"}
                    out.write("\x1b[H\x1b[2J" + render_hand(fb, extra) + "\n")
                out.flush()
                time.sleep(max(0.0, args.period_s - (time.monotonic() - t0)))
        except KeyboardInterrupt:
            pass
    return 0


# -- glove haptics-test ----------------------------------------------------------------


def _cmd_haptics_test(args) -> int:
    from glovity.cli.glove import open_link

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
            link.send_haptics(off)
    print("all ERMs off")
    return 0


# -- glove calibrate -------------------------------------------------------------------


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
    from glovity.cli.glove import open_link
    from glovity.config import to_mapping
    from glovity.paths.retarget import CALIBRATION_STEPS, save_calibration

    def before_step(step, text):
        if args.no_prompt:
            time.sleep(args.wait_s)
        else:
            input("    press Enter when you hold the pose... ")

    with open_link(args) as link:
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


# -- twin rh56 -------------------------------------------------------------------------


def _cmd_twin(args) -> int:
    from glovity.devices.rh56.twin import RH56Twin
    from glovity.devices.twinport import serve_forever

    twin = RH56Twin(hand_id=args.hand_id, obj=_virtual_object(args.object), wire_time=not args.no_wire_time)
    return serve_forever(twin)


def register(cli) -> None:
    p = cli.add(
        "hand",
        "run",
        help="glove -> RH56 hand retargeting and force -> ERM haptics, live view",
        description="Stream the glove to the Inspire RH56: retarget (calibration + Hall pinch "
        "override + low-pass), write the hand every bus cycle, read its forces and "
        "drive the glove's ERMs. A stale glove or a lost hand turns the ERMs off; a "
        "hand fault holds the last safe command. Ctrl-C stops with the ERMs off.",
    )
    p.add_argument("--glove-port", help="glove port (default: find by USB VID:PID 303a:4001)")
    _add_hand_args(p, "--hand-port")
    p.add_argument(
        "--twin", action="store_true", help="run the glove twin and the RH56 twin in-process instead of hardware"
    )
    p.add_argument(
        "--object",
        choices=OBJECTS,
        default="cylinder",
        help="virtual object in the RH56 twin's hand with --twin (default cylinder)",
    )
    p.add_argument("--profile", help="hand profile name or .json (default rh56_right)")
    p.add_argument("--config", help="JSON/TOML file with HandPathConfig fields")
    p.add_argument("--duration-s", type=float, help="stop after this many seconds (default: until Ctrl-C)")
    p.add_argument("--json", action="store_true", help="one JSON status object per line (10 Hz)")
    p.set_defaults(func=_cmd_run)

    p = cli.add(
        "hand",
        "monitor",
        help="actual angles and forces per DOF, error and status of the RH56",
        description="Poll the RH56 (ANGLE_ACT, FORCE_ACT, STATUS, ERROR, TEMP) and show them.",
    )
    _add_hand_args(p, "--port")
    p.add_argument("--twin", action="store_true", help="monitor an in-process RH56 twin")
    p.add_argument("--object", choices=OBJECTS, default="none", help="virtual object for --twin")
    p.add_argument("--clear-error", action="store_true", help="write CLEAR_ERROR first")
    p.add_argument("--period-s", type=float, default=0.05, help="poll period (default 0.05)")
    p.add_argument("--duration-s", type=float, help="stop after this many seconds")
    p.add_argument("--json", action="store_true", help="one JSON object per poll")
    p.set_defaults(func=_cmd_monitor)

    p = cli.add(
        "glove",
        "haptics-test",
        help="pulse each ERM in turn (thumb, index, middle, ring, little)",
        description="Pulse every ERM motor through GloveLink.send_haptics, one after the other, "
        "then turn them all off.",
    )
    p.add_argument("--port", help="glove port (default: find by USB VID:PID 303a:4001)")
    p.add_argument("--twin", action="store_true", help="use an in-process glove twin")
    p.add_argument("--duty", type=float, default=0.8, help="pulse duty 0..1 (default 0.8)")
    p.add_argument("--pulse-s", type=float, default=0.5, help="pulse length (default 0.5 s)")
    p.add_argument("--gap-s", type=float, default=0.3, help="pause between ERMs (default 0.3 s)")
    p.set_defaults(func=_cmd_haptics_test)

    p = cli.add(
        "glove",
        "calibrate",
        help="guided retargeting calibration: open, fist, thumb, pinch",
        description="Capture five poses (open hand, fist, thumb flexed, thumb opposed, pinch) "
        "and save the retargeting calibration as JSON keyed by the glove id, under "
        "$GLOVITY_HOME (default ~/.local/share/glovity)/calibration/glove-retarget/<glove id>.json. "
        "Prints the calibration as JSON.",
    )
    p.add_argument("--port", help="glove port (default: find by USB VID:PID 303a:4001)")
    p.add_argument("--twin", action="store_true", help="use an in-process glove twin")
    p.add_argument("--glove-id", help="save under this id instead of the glove's own")
    p.add_argument("--hold-s", type=float, default=1.0, help="capture time per pose (default 1 s)")
    p.add_argument(
        "--no-prompt",
        action="store_true",
        help="do not wait for Enter: wait --wait-s before each capture (scripts, tests)",
    )
    p.add_argument("--wait-s", type=float, default=2.0, help="with --no-prompt: delay before a capture")
    p.add_argument("--dry-run", action="store_true", help="print the calibration without saving it")
    p.add_argument(
        "--skip-thumb-rotation",
        action="store_true",
        help="keep the default thumb rotation span (if the glove's thumb rotation estimate does not follow the thumb)",
    )
    p.set_defaults(func=_cmd_calibrate)

    p = cli.add(
        "twin",
        "rh56",
        help="serve an Inspire RH56 twin (RS-485 custom protocol) on a pty",
        description="Prints one JSON line with device, port, baud and hand_id, then serves until SIGINT/SIGTERM.",
    )
    p.add_argument("--hand-id", type=int, default=1, help="hand id (default 1)")
    p.add_argument("--object", choices=OBJECTS, default="none", help="virtual object in the hand")
    p.add_argument(
        "--no-wire-time", action="store_true", help="reply at once instead of after the 115 200 bps wire time"
    )
    p.set_defaults(func=_cmd_twin)
