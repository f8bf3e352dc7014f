"""`glovity hand run|monitor`: glove -> RH56 retargeting with force -> ERM haptics back, and the RH56 monitor."""

from __future__ import annotations


import json
import sys
import time
from contextlib import ExitStack
from types import SimpleNamespace

from glovity.cli.glove import open_link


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


def _cmd_run(args) -> int:
    from glovity import config as cfgmod
    from glovity.devices.rh56.bus import HandBus
    from glovity.devices.rh56.driver import RH56
    from glovity.devices.rh56.twin import RH56Twin
    from glovity.paths.hand_path import HandPathConfig
    from glovity.runtime.hand import HandPath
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
    # The path keeps the hand's health as it was when it stopped (the close above marks it CLOSED).
    health = path.health()
    summary = path.summary()
    if not args.json:
        print(
            f"\n{final['glove_frames']} glove frames, {final['bus_writes']} hand writes, "
            f"{final['bus_force_reads']} force reads, haptics {final['haptics_hz']} Hz"
        )
    print(summary, file=sys.stderr if args.json else sys.stdout)
    return 1 if health.unrecovered else 0


def _cmd_monitor(args) -> int:
    from glovity.devices.rh56.bus import HandFeedback
    from glovity.devices.rh56.driver import RH56, RH56Error
    from glovity.errors import DeviceNotFound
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
                    if not hand.is_connected:
                        hand.reopen()  # the port was lost: the same path, once it is back
                    angles, forces = hand.read_angles(), hand.read_forces()
                    status, error, temp = hand.read_status(), hand.read_error(), hand.read_temp()
                    fault = None
                except (RH56Error, DeviceNotFound) as exc:  # keep monitoring: a monitor shows faults, it does not die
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
