"""`glovity twin glove`, `glovity glove readdress-imu`, `glovity glove calibrate-hall`."""

from __future__ import annotations

import json
import shlex
import subprocess
import sys
from pathlib import Path

MOTIONS = ("demo", "rest", "slow_flexion", "fast_flexion", "hand_rotation", "pinch")


def load_trace(path: str):
    """A replayed hand motion from CSV rows: t_s, index, middle, ring, little, thumb_bend, thumb_rot,
    pinch_mm[, roll, pitch, yaw] (degrees, mm; '#' lines and a header row are skipped)."""
    import csv

    from glovity.devices.glove.twin import _import_firmware

    _import_firmware()
    from glovefw_sim.handmodel import Trace

    rows = []
    with open(path, newline="") as f:
        for n, row in enumerate(csv.reader(f), 1):
            if not row or row[0].lstrip().startswith("#"):
                continue
            try:
                vals = [float(x) for x in row]
            except ValueError:
                if not rows:
                    continue  # header
                raise ValueError(f"{path}:{n}: not a number in {row}") from None
            if len(vals) not in (8, 11):
                raise ValueError(f"{path}:{n}: expected 8 or 11 columns, got {len(vals)}")
            rows.append(vals)
    if not rows:
        raise ValueError(f"{path}: no trace rows")
    trace = Trace(rows)
    trace.__name__ = f"trace:{path}"
    return trace


def _twin(args) -> int:
    from glovity.devices.glove.twin import GloveTwin
    from glovity.devices.twinport import serve_forever

    motion = args.motion
    if args.trace:
        try:
            motion = load_trace(args.trace)
        except (OSError, ValueError) as exc:
            print(f"glovity: cannot replay {args.trace}: {exc}", file=sys.stderr)
            return 2
    return serve_forever(GloveTwin(motion=motion, loop_hz=args.loop_hz, seed=args.seed))


def _addr(text: str) -> int:
    v = int(text, 0)
    if not 0x08 <= v <= 0x77:
        raise ValueError(f"I2C address {text} outside 0x08..0x77")
    return v


def readdress_command(port: str, old: int, new: int, bus: int) -> list[str]:
    """The mpremote command line that runs glovefw.readdress on the glove."""
    mpremote = str(Path(sys.executable).with_name("mpremote"))
    if not Path(mpremote).exists():
        mpremote = "mpremote"
    code = f"import glovefw.readdress as r; r.run(0x{old:02x}, 0x{new:02x}, {bus})"
    return [mpremote, "connect", port, "exec", code]


def _readdress(args) -> int:
    try:
        old, new = _addr(args.from_addr), _addr(args.to_addr)
    except ValueError as exc:
        print(f"glovity: {exc}", file=sys.stderr)
        return 2
    if old == new:
        print("glovity: --from and --to are the same address", file=sys.stderr)
        return 2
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


def _calibrate_hall(args) -> int:
    import time

    from glovity.devices.glove.link import GloveLink, GloveLinkConfig

    twin = None
    port = args.port
    if args.twin:
        from glovity.devices.glove.twin import GloveTwin

        twin = GloveTwin(motion="rest")  # its scripted hand follows the prompts
        port = twin.start()

    def step(prompt: str, closure: float) -> None:
        if args.yes or twin is not None:
            print(prompt)
        else:
            input(prompt + " Press Enter when ready. ")
        if twin is not None:
            twin.hold_pinch(closure)
            time.sleep(0.5)  # the scripted hand moves there in 0.3 s

    try:
        with GloveLink(GloveLinkConfig(port=port)) as link:
            step("1/2: open your hand fully (thumb away from the index finger) and hold it still.", 0.0)
            open_uv = link.calibrate_hall(1)
            print(f"   open hand reads {open_uv} uV")
            step("2/2: press the thumb pad firmly against the index fingertip and hold.", 1.0)
            pinched_uv = link.calibrate_hall(2)
            print(f"   pinch reads {pinched_uv} uV")
            link.calibrate_hall(3)
            lo = link.config_get("hall.h_low_uv")
            hi = link.config_get("hall.h_high_uv")
            if args.save:
                link.config_save()
    finally:
        if twin is not None:
            twin.stop()
    print(
        json.dumps(
            {"open_uv": open_uv, "pinched_uv": pinched_uv, "h_low_uv": lo, "h_high_uv": hi, "saved": bool(args.save)}
        )
    )
    if not args.save:
        print("thresholds applied until the glove restarts; rerun with --save to keep them", file=sys.stderr)
    return 0


def register(cli) -> None:
    p = cli.add(
        "twin",
        "glove",
        help="serve the glove twin (real firmware loop on emulated sensors) on a pty",
        description="Runs the glove firmware's real main loop (firmware/glovefw) on CPython against "
        "emulated JY61P IMUs, Hall sensor and ERMs driven by a scripted hand motion. "
        'Prints one JSON line {"device": "glove", "port": ...}, then serves until '
        "Ctrl-C. Open the port with GloveLink or `glovity glove monitor --port PORT`.",
    )
    p.add_argument("--motion", default="demo", choices=MOTIONS, help="scripted hand motion (default demo)")
    p.add_argument("--loop-hz", type=int, default=100, help="firmware loop rate, 10..200 (default 100)")
    p.add_argument(
        "--trace",
        help="replay a recorded motion instead: CSV t_s,index,middle,ring,little,"
        "thumb_bend,thumb_rot,pinch_mm[,roll,pitch,yaw] (deg, mm), looped",
    )
    p.add_argument("--seed", type=int, default=1, help="sensor noise/bias seed")
    p.set_defaults(func=_twin)

    p = cli.add(
        "glove",
        "readdress-imu",
        help="give one JY61P a new I2C address (once per IMU, before assembly)",
        description="All JY61P ship at 0x50. With ONLY the IMU to change on the glove's I2C bus, runs "
        "the WIT sequence (KEY=0xB588 unlock, IICADDR=new, SAVE) on the glove through "
        "`mpremote exec` (mpremote interrupts the streaming firmware by itself). "
        "Default plan: hand 0x50, thumb 0x51, index 0x52, middle 0x53, ring 0x54, little 0x55.",
    )
    p.add_argument("--from", dest="from_addr", default="0x50", help="current address (default 0x50)")
    p.add_argument("--to", dest="to_addr", required=True, help="new address, e.g. 0x51")
    p.add_argument("--bus", type=int, default=0, choices=(0, 1), help="I2C controller (default 0)")
    p.add_argument("--port", help="glove serial port (default: find by USB VID:PID 303a:4001)")
    p.add_argument("--dry-run", action="store_true", help="print the mpremote command instead of running it")
    p.set_defaults(func=_readdress)

    p = cli.add(
        "glove",
        "calibrate-hall",
        help="calibrate the Hall pinch thresholds for this user",
        description="Captures the Hall reading with the hand open and with thumb and index pressed "
        "together (the glove averages hall.cal_samples loops each), then the firmware "
        "derives h_low = open + cal_low_frac*(pinched-open) and h_high = open + "
        "cal_high_frac*(pinched-open). --save stores them on the glove (/config.json).",
    )
    p.add_argument("--port", help="glove serial port (default: find by USB VID:PID 303a:4001)")
    p.add_argument("--twin", action="store_true", help="calibrate an in-process glove twin (scripted pinch)")
    p.add_argument("--yes", action="store_true", help="do not wait for Enter between the steps")
    p.add_argument("--save", action="store_true", help="store the thresholds on the glove (CONFIG_SAVE)")
    p.set_defaults(func=_calibrate_hall)
