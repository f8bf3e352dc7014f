"""`glovity arm monitor | fk | ik | calibrate-frame | unlock` (the UR5e). `glovity twin ur` is in twin.py."""

from __future__ import annotations

import json
import math
import sys
import time

from glovity.cli import _args as A
from glovity.cli._view import show

UNITS = "Metres and radians; orientations are UR rotation vectors [rx, ry, rz] (axis * angle)."
HOME_Q = "0,-1.5708,1.5708,-1.5708,-1.5708,0"

TWO_PI = 2 * math.pi
# UR5e joints turn +-360 deg; poses within 2 m of the base (the reach is 0.85 m: IK names what is
# unreachable); rotation-vector components within one turn; a tool within 1 m of the flange.
JOINTS = A.float_vector(6, lo=-TWO_PI, hi=TWO_PI, unit="rad")
POSE = A.float_vector(6, lo=[-2.0] * 3 + [-TWO_PI] * 3, hi=[2.0] * 3 + [TWO_PI] * 3, unit="m / rad")
TOOL = A.float_vector(6, lo=[-1.0] * 3 + [-TWO_PI] * 3, hi=[1.0] * 3 + [TWO_PI] * 3, unit="m / rad")
HOST = A.text(253)


def _configs(args):
    from glovity.paths.arm import load_arm_config

    drv, path = load_arm_config(getattr(args, "config", None))
    if getattr(args, "host", None):
        drv.host = args.host
    if getattr(args, "tcp_offset", None) is not None:
        drv.tcp_offset = tuple(args.tcp_offset)
        path.tcp_offset = tuple(args.tcp_offset)
    drv.validate()
    return drv, path


def _fmt(v, prec=4) -> str:
    return "[" + ", ".join(f"{x:+.{prec}f}" for x in v) + "]"


def register(cli) -> None:
    p = cli.add(
        "arm",
        "monitor",
        help="live UR5e state over RTDE: joints, TCP pose, speed of the joints, TCP force, modes, faults",
        description="Connect to the UR5e's RTDE interface (state only: nothing moves) and print the joints,\n"
        "the TCP pose in the base frame, the TCP force the controller reports, the robot and safety\n"
        "modes, the safety status bits and the runtime state. " + UNITS,
        epilog="Without hardware: `glovity twin ur --address 127.0.0.2 &` then `glovity arm monitor --host 127.0.0.2`.",
    )
    p.add_argument("--host", type=HOST, default=None, help="controller address (default: the config's, 127.0.0.1)")
    p.add_argument(
        "--config", type=A.existing_file, help="arm config JSON/TOML ({tcp_offset, driver: {...}, path: {...}})"
    )
    p.add_argument("--json", action="store_true", help="one JSON object per line")
    A.add_duration(p)
    A.add_print_hz(p, 10.0)
    p.set_defaults(func=_monitor)

    p = cli.add(
        "arm",
        "fk",
        help="forward kinematics: joints -> flange (or TCP) pose in the base frame",
        description="Our UR5e forward kinematics from the DH table. " + UNITS,
        epilog=f"Example: glovity arm fk --joints {HOME_Q} --json",
    )
    p.add_argument("--joints", required=True, type=JOINTS, help="q1,...,q6 (rad, each within +-2 pi)")
    p.add_argument("--tcp-offset", type=TOOL, default=None, help="TCP in the flange frame x,y,z,rx,ry,rz")
    p.add_argument("--config", type=A.existing_file, help="arm config whose tcp_offset --tcp uses")
    p.add_argument(
        "--tcp", action="store_true", help="report the TCP (the configured tool offset) instead of the flange"
    )
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=_fk)

    p = cli.add(
        "arm",
        "ik",
        help="inverse kinematics: a pose -> the solution nearest --near (and all 8 branches)",
        description="Our closed-form UR5e inverse kinematics: all 8 solutions, the one nearest --near\n"
        "(each angle wrapped by whole turns into the joint range), and the reason when it is refused\n"
        "(unreachable, near the shoulder, elbow or wrist singularity, a joint limit). The pose is the\n"
        "flange in the base frame; --tcp makes it the TCP (the configured tool offset). " + UNITS,
        epilog=f"Example: glovity arm ik --pose -0.49,-0.13,0.49,2.2214,2.2214,0 --near {HOME_Q}",
    )
    p.add_argument("--pose", required=True, type=POSE, help="x,y,z,rx,ry,rz (m within +-2, rad)")
    p.add_argument("--near", type=JOINTS, default=None, help=f"joints to stay near (default {HOME_Q})")
    p.add_argument("--tcp", action="store_true", help="--pose is the TCP (the configured tool offset), not the flange")
    p.add_argument("--tcp-offset", type=TOOL, default=None, help="the tool offset (overrides --config)")
    p.add_argument("--config", type=A.existing_file, help="arm config with the tcp_offset")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=_ik)

    p = cli.add(
        "arm",
        "calibrate-frame",
        help="align the wrist tracker's world frame to the robot base; save it per tracker",
        description="Moves the TCP through seven stations (the start, then +-x, +-y, +-z by --step-m in the base\n"
        "frame, orientation held) with the tracker rigid on the tool, averages the tracker at each,\n"
        "and fits rotation + translation (Kabsch). The result is saved for the tracker (glovity.storage)\n"
        "and the arm path uses it to map hand motion into the base frame.\n\n"
        "  --twin   a UR twin of its own and a simulated tracker on its tool with a random, known\n"
        "           alignment: shows the procedure and checks the fit against the truth\n"
        "  --host   a real arm (it moves: --yes to skip the confirmation) and a real tracker\n"
        "           (--source vive --serial LHR-..., or survive --name T20) strapped rigidly to the tool",
    )
    p.add_argument("--twin", action="store_true", help="use a UR twin and a simulated tracker (no hardware)")
    p.add_argument("--host", type=HOST, default=None, help="controller address of a real arm")
    p.add_argument(
        "--source",
        default="sim",
        choices=["sim", "vive", "survive"],
        help="pose source (sim: a simulated tracker on the tool; vive, survive: as `glovity tracker monitor`)",
    )
    p.add_argument("--serial", type=A.text(64), help="vive: the tracker's serial number")
    p.add_argument("--name", type=A.text(64), help="survive: libsurvive's object name")
    p.add_argument("--config", type=A.existing_file, help="arm config JSON/TOML")
    step, speed, noise = A.number(0.005, 0.2, "m"), A.number(0.001, 0.25, "m/s"), A.number(0.0, 0.01, "m")
    p.add_argument("--step-m", type=step, default=0.05, help="station distance from the start (default 0.05 m)")
    p.add_argument("--samples", type=A.integer(1, 1000), default=20, help="tracker samples per station (default 20)")
    p.add_argument("--speed-m-s", type=speed, default=0.05, help="TCP speed between stations (default 0.05 m/s)")
    p.add_argument("--seed", type=A.integer(0, 2**32 - 1), default=1, help="--twin: seed of the alignment and noise")
    p.add_argument("--noise-m", type=noise, default=0.0002, help="--twin: tracker position noise (default 0.2 mm)")
    A.add_yes(p, "do not ask before moving a real arm")
    p.add_argument("--no-save", action="store_true", help="do not save the result")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(func=_calibrate)

    p = cli.add(
        "arm",
        "unlock",
        help="unlock a protective stop through the dashboard server (after finding its cause)",
        description="Sends `unlock protective stop` to the controller's dashboard (port 29999). The e-Series\n"
        "refuses it for 5 s after the stop. The driver then uploads its script again; the arm path\n"
        "moves only after the operator re-engages.",
    )
    p.add_argument("--host", type=HOST, required=True, help="controller address")
    p.set_defaults(func=_unlock)


# -- handlers -------------------------------------------------------------------------------


def _monitor(args) -> int:
    from glovity.devices.arm.driver import URDriver

    drv, _ = _configs(args)
    period = 1.0 / args.print_hz
    with URDriver(drv, control=False) as arm:  # SIGTERM unwinds like Ctrl-C (cli.main)
        t_end = None if args.duration_s is None else time.monotonic() + args.duration_s
        first = True
        while first or t_end is None or time.monotonic() < t_end:
            first = False
            arm.wait_for(lambda s: False, period)
            st = arm.status()
            if args.json:
                print(json.dumps(st.to_dict()), flush=True)
                continue
            lines = [
                f"UR5e at {st.host}: {st.state}   Ctrl-C to stop",
                f"joints rad     {_fmt(st.q_rad) if st.q_rad is not None else '-'}",
                f"joint speed    {_fmt(st.qd_rad_s) if st.qd_rad_s is not None else '-'}",
                f"TCP pose       {_fmt(st.tcp_pose) if st.tcp_pose is not None else '-'}   (m, rotation vector)",
                f"TCP force      {_fmt(st.tcp_force, 2) if st.tcp_force is not None else '-'}   (N, N m)",
                f"robot mode {st.robot_mode}  safety mode {st.safety_mode}  safety bits {st.safety_status_bits:#06x}"
                f"  runtime {st.runtime_state}  controller time {st.controller_time_s:.3f} s",
            ]
            if st.protective_stopped or st.emergency_stopped:
                lines.append("PROTECTIVE STOP" if st.protective_stopped else "EMERGENCY STOP")
            if st.fault:
                lines.append(f"fault: {st.fault}")
            show("\n".join(lines))
    return 0 if arm.health.snapshot().state.value != "lost" else 1


def _tool(args):
    if args.tcp_offset is not None:
        return list(args.tcp_offset)
    if args.config:
        drv, _ = _configs(args)
        return list(drv.tcp_offset)
    return [0.0] * 6


def _fk(args) -> int:
    from glovity.devices.arm import kinematics as kin

    tool = _tool(args) if args.tcp else None
    pose = kin.fk_pose(args.joints, tool)
    t = kin.pose_to_matrix(pose)
    out = {
        "joints_rad": list(map(float, args.joints)),
        "frame": "tcp" if args.tcp else "flange",
        "tcp_offset": tool,
        "pose": [float(v) for v in pose],
        "matrix": [[float(v) for v in row] for row in t],
        "singularity": dict(zip(("shoulder_m", "elbow_sin_q3", "wrist_sin_q5"), kin.singularity_factors(args.joints))),
    }
    if args.json:
        print(json.dumps(out))
        return 0
    print(f"{out['frame']} pose in base: {_fmt(pose)}  (x, y, z m; rx, ry, rz rad)")
    print("rotation:\n" + "\n".join("  " + _fmt(row[:3]) for row in t[:3]))
    sh, el, wr = kin.singularity_factors(args.joints)
    print(f"singularity distance: shoulder {sh * 1000:.1f} mm, elbow |sin q3| {el:.3f}, wrist |sin q5| {wr:.3f}")
    return 0


def _ik(args) -> int:
    import numpy as np

    from glovity.devices.arm import kinematics as kin

    near = np.array(args.near if args.near is not None else [float(v) for v in HOME_Q.split(",")])
    tool = _tool(args) if args.tcp else None
    rows = []
    for i, s in enumerate(kin.ik_all(args.pose, tcp_offset=tool, q6_hint_rad=float(near[5]))):
        row = {"branch": i, "q": None, "reachable": s is not None, "singular": [], "limit": []}
        if s is not None:
            w, bad = kin.wrap_near(s, near)
            row.update(q=[float(v) for v in w], singular=kin.near_singularities(w), limit=[j + 1 for j in bad])
        rows.append(row)
    chosen, error, kinds = None, None, []
    try:
        chosen = [float(v) for v in kin.ik(args.pose, near, tcp_offset=tool)]
    except kin.IKError as exc:
        error, kinds = str(exc), list(exc.kinds)
    out = {
        "pose": list(map(float, args.pose)),
        "frame": "tcp" if args.tcp else "flange",
        "tcp_offset": tool,
        "near": [float(v) for v in near],
        "chosen": chosen,
        "error": error,
        "kinds": kinds,
        "solutions": rows,
    }
    if args.json:
        print(json.dumps(out))
    else:
        if chosen is not None:
            print(f"nearest solution (rad): {_fmt(chosen)}")
            print(f"               (deg):  {_fmt([math.degrees(v) for v in chosen], 2)}")
        print("all branches (shoulder, wrist, elbow):")
        for r in rows:
            if r["q"] is None:
                print(f"  {r['branch']}: unreachable")
                continue
            notes = [f"near {k} singularity" for k in r["singular"]] + [f"joint {j} past its limit" for j in r["limit"]]
            print(f"  {r['branch']}: {_fmt(r['q'])}  {'; '.join(notes) if notes else 'ok'}")
    if error is not None:
        print(f"glovity: error: {error}", file=sys.stderr)
        return 1
    return 0


def _calibrate(args) -> int:
    import numpy as np

    from glovity.devices.arm import kinematics as kin
    from glovity.devices.arm.driver import URDriver
    from glovity.devices.arm.tracker_sim import FlangeTracker
    from glovity.runtime.arm_calibration import calibrate_frame, save_alignment

    if not args.twin and not args.host:
        print("glovity: error: give --twin (no hardware) or --host ADDRESS (a real arm)", file=sys.stderr)
        return 2
    drv, _ = _configs(args)
    twin = None
    rng = np.random.default_rng(args.seed)
    truth = np.eye(4)
    truth[:3, :3] = kin.rotvec_to_matrix(rng.uniform(-1.0, 1.0, 3))
    truth[:3, 3] = rng.uniform(-1.0, 1.0, 3)
    mount = kin.pose_to_matrix([0.02, -0.01, 0.06, 0.3, 0.0, 0.0])
    if args.twin:
        from glovity.devices.arm.twin import URTwinProcess

        twin = URTwinProcess("auto").start()
        drv.host = twin.address
    elif not args.yes:
        if not sys.stdin.isatty():
            print(
                "glovity: error: the arm will move 7 stations of --step-m: run in a terminal or pass --yes",
                file=sys.stderr,
            )
            return 2
        input(f"the UR5e at {drv.host} will move +-{args.step_m} m along x, y, z from where it is; Enter to go ")
    real_src = None if args.source == "sim" else _real_source(args)  # a bad source fails before the arm moves
    try:
        with URDriver(drv) as arm:  # SIGTERM unwinds like Ctrl-C (cli.main): the driver stops the arm
            if real_src is None:
                src = FlangeTracker(
                    lambda: arm.status().tcp_pose, np.linalg.inv(truth), mount, noise_m=args.noise_m, seed=args.seed
                )
            else:
                src = real_src
            with src:
                al = calibrate_frame(arm, src, step_m=args.step_m, samples=args.samples, speed_m_s=args.speed_m_s)
    finally:
        if twin is not None:
            twin.stop()
    path = None if args.no_save else save_alignment(al)
    out = {**al.to_dict(), "saved_to": str(path) if path else None}
    if args.twin:
        ang = math.degrees(math.acos(max(-1.0, min(1.0, (np.trace(truth[:3, :3].T @ al.rotation) - 1.0) / 2.0))))
        out["twin_truth"] = {"rotation": truth[:3, :3].tolist(), "rotation_error_deg": ang}
    if args.json:
        print(json.dumps(out))
    else:
        print(f"frame alignment for {al.source}: tracker world -> robot base")
        print("  rotation:\n" + "\n".join("    " + _fmt(r) for r in al.rotation))
        print(f"  translation {_fmt(al.translation_m)} m   residual {al.residual_rms_m * 1000:.2f} mm rms")
        if args.twin:
            print(
                f"  (twin: rotation error against the simulated truth {out['twin_truth']['rotation_error_deg']:.3f} deg)"
            )
        print(f"  saved to {path}" if path else "  not saved (--no-save)")
    return 0


def _real_source(args):
    from glovity.cli.tracker import _make_source
    from glovity.errors import ConfigError

    if args.source == "vive" and not args.serial:
        raise ConfigError(
            "--source vive needs --serial (list the trackers with `glovity tracker monitor --source vive`)"
        )
    args.file, args.speed = None, 1.0
    return _make_source(args)


def _unlock(args) -> int:
    from glovity.errors import DeviceError, require_package

    dc = require_package("dashboard_client", "ur", "glovity arm unlock")
    d = dc.DashboardClient(args.host)
    try:
        d.connect()
        d.unlockProtectiveStop()
    except RuntimeError as exc:  # ur_rtde: timeouts, refused connections and the controller's refusal
        raise DeviceError(f"UR5e at {args.host}: unlock failed: {exc}") from exc
    finally:
        if d.isConnected():
            d.disconnect()
    print(f"UR5e at {args.host}: protective stop released; re-engage the arm path to move again")
    return 0
