"""`glovity hand run|monitor`: glove -> RH56 retargeting with force -> ERM haptics back, and the RH56 monitor."""

from __future__ import annotations


import json
import sys
import time
from contextlib import ExitStack

from glovity.cli import _args as A
from glovity.cli._view import show


DOFS = ("little", "ring", "middle", "index", "thumb_bend", "thumb_rotation")


ERMS = ("thumb", "index", "middle", "ring", "little")


OBJECTS = ("none", "cylinder", "card")


def _hand_config(port, hand_id, baud):
    from glovity.devices.rh56.driver import RH56Config

    return A.config_from_flags(RH56Config, "hand", port=port, hand_id=hand_id, baud=baud)


def _add_hand_args(p, flag: str) -> None:
    p.add_argument(
        flag,
        dest="hand_port",
        type=A.PORT,
        help="RS-485 adapter port of the RH56 (default: find an FTDI/CH340/CP210x adapter by USB VID:PID)",
    )
    p.add_argument("--hand-id", type=A.integer(1, 254), default=1, help="RH56 hand id, 1..254 (default 1)")
    p.add_argument(
        "--baud", type=A.rh56_baud(), default=115200, help="RS-485 baud: 19200, 57600 or 115200 (default 115200)"
    )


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


class _HandView:
    """`hand run`'s live view: the hand path's status (JSON lines with --json, else the table)."""

    def __init__(self, args, out) -> None:
        self.args, self.out, self.rt = args, out, None

    def start(self, runtime) -> None:
        self.rt = runtime

    def update(self, status: dict) -> None:
        path, link = self.rt.hand_path, self.rt.glove
        st = path.status()
        if self.args.json:
            self.out.write(json.dumps(st) + "\n")
            self.out.flush()
            return
        gs = link.stats
        extra = {
            "ERM duty": "  ".join(f"{n}:{d:4.2f}" for n, d in zip(ERMS, path.last_duty)),
            "rates": f"glove {gs['rate_hz']} Hz   hand writes {st['bus_write_hz']} Hz   "
            f"force reads {st['bus_force_read_hz']} Hz   haptics {st['haptics_hz']} Hz",
            "glove": f"{link.glove_id} on {link.port} {'STALE' if link.is_stale() else 'live'}",
        }
        show(render_hand(path.bus.feedback(), extra), self.out)

    def stop(self) -> None:
        pass


def _cmd_run(args) -> int:
    from glovity import config as cfgmod
    from glovity.paths.hand_path import HandPathConfig
    from glovity.runtime.subsets import hand_run_config
    from glovity.runtime.teleop import TeleopOptions, run_teleop

    pcfg = cfgmod.load(HandPathConfig, args.config) if args.config else HandPathConfig()
    if args.profile:
        pcfg.profile = args.profile
    cfg = hand_run_config(
        args.glove_port, args.hand_port, args.hand_id, args.baud, args.twin, args.object, pcfg, "glovity hand run"
    )
    out = sys.stdout
    opts = TeleopOptions(duration_s=args.duration_s, status_period_s=1.0 / args.print_hz)
    res = run_teleop(opts, _HandView(args, out), out, config=cfg)
    path = res.runtime.hand_path
    final = path.status()
    summary = path.summary()  # the hand's health as it was when its path stopped
    if not args.json:
        print("\n".join(res.summary[1:]))
        print(
            f"\n{final['glove_frames']} glove frames, {final['bus_writes']} hand writes, "
            f"{final['bus_force_reads']} force reads, haptics {final['haptics_hz']} Hz"
        )
    print(summary, file=sys.stderr if args.json else sys.stdout)
    for p in res.problems:
        print(f"glovity: error: {p}", file=sys.stderr)
    return res.exit_code


def _cmd_monitor(args) -> int:
    from glovity.devices.rh56.bus import HandFeedback
    from glovity.devices.rh56.driver import RH56, RH56Error
    from glovity.errors import DeviceNotFound
    from glovity.devices.rh56.twin import RH56Twin
    from glovity.runtime.readback import unrecovered

    out = sys.stdout
    with ExitStack() as stack:
        port = args.hand_port
        if args.twin:
            port = stack.enter_context(RH56Twin(hand_id=args.hand_id, obj=_virtual_object(args.object))).path
        hand = stack.enter_context(RH56(_hand_config(port, args.hand_id, args.baud)))
        if args.clear_error:
            hand.clear_error()
        t_end = None if args.duration_s is None else time.monotonic() + args.duration_s
        period = 1.0 / args.print_hz
        fault = None
        interrupted = False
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
                    show(render_hand(fb, extra), out)
                out.flush()
                time.sleep(max(0.0, period - (time.monotonic() - t0)))
        except KeyboardInterrupt:
            interrupted = True
        problems = unrecovered(hand)
    return A.exit_code(problems, interrupted)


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
    p.add_argument("--glove-port", type=A.PORT, help="glove port (default: find by USB VID:PID 303a:4001)")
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
    p.add_argument("--profile", type=A.text(), help="hand profile name or .json (default rh56_right)")
    p.add_argument("--config", type=A.existing_file, help="JSON/TOML file with HandPathConfig fields")
    A.add_duration(p)
    A.add_print_hz(p, 10.0)
    p.add_argument("--json", action="store_true", help="one JSON status object per line (at --print-hz)")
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
    A.add_print_hz(p, 20.0, "poll and display rate")
    A.add_duration(p)
    p.add_argument("--json", action="store_true", help="one JSON object per poll")
    p.set_defaults(func=_cmd_monitor)
