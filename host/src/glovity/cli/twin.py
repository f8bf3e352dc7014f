"""`glovity twin <device>`: serve an emulated device on a pseudo-terminal; each prints one JSON line
with its port and the settings a client needs, then serves until SIGINT/SIGTERM."""

from __future__ import annotations


from glovity.cli import _args as A
from glovity.cli.arm import JOINTS
from glovity.cli.hand import OBJECTS, _virtual_object
from glovity.cli.ft import WRENCH, add_payload_sim
from glovity.cli.wrench import SERVO_IDS
from glovity.priority import PRIORITIES


MOTIONS = (
    "demo",
    "rest",
    "slow_flexion",
    "fast_flexion",
    "fast_flexion_continuous",
    "hand_rotation",
    "pinch",
    "thumb_session",
)


def _twin_glove(args) -> int:
    from glovity.devices.glove.twin import GloveTwin, load_trace
    from glovity.devices.twinport import serve_forever

    from glovity.errors import ConfigError

    motion = args.motion
    if args.trace:
        try:
            motion = load_trace(args.trace)
        except (OSError, ValueError) as exc:
            raise ConfigError(f"--trace {args.trace}: cannot replay it: {exc}") from exc
    return serve_forever(GloveTwin(motion=motion, loop_hz=args.loop_hz, seed=args.seed))


def _twin_rh56(args) -> int:
    from glovity.devices.rh56.twin import RH56Twin
    from glovity.devices.twinport import serve_forever

    twin = RH56Twin(hand_id=args.hand_id, obj=_virtual_object(args.object), wire_time=not args.no_wire_time)
    return serve_forever(twin)


def _twin_ft300(args) -> int:
    from glovity.devices.ft300.twin import FT300Twin
    from glovity.devices.twinport import serve_forever

    w = args.wrench
    twin = FT300Twin(
        wrench=w,
        serial=args.serial,
        bias=args.bias,
        payload_mass_kg=args.payload_mass_kg,
        payload_com_m=args.payload_com_m,
        noise_force_n=args.noise_force_n,
        noise_torque_nm=args.noise_torque_nm,
        streaming=args.streaming,
    )
    return serve_forever(twin)


def _twin_forearm(args) -> int:
    from glovity.devices.forearm.twin import ForearmTwin
    from glovity.devices.twinport import serve_forever

    return serve_forever(
        ForearmTwin(servo_ids=args.servo_ids, baud=args.baud, return_delay_time=args.return_delay_time)
    )


def _twin_ur(args) -> int:
    from glovity.devices.arm.twin import URTwin, serve
    from glovity.devices.arm.twin_controller import URTwinConfig

    cfg = URTwinConfig(
        address=args.address,
        unlock_delay_s=args.unlock_delay_s,
        contact_force_limit_n=args.contact_force_limit_n,
        remote_control=not args.no_remote_control,
        serial_number=args.serial,
    )
    if args.q_start is not None:
        cfg.q_start_rad = tuple(args.q_start)
    return serve(URTwin(cfg))


def _twin_world(args) -> int:
    from glovity.world.host import WorldTwinConfig, serve_world

    cfg = WorldTwinConfig(
        task=args.task,
        seed=args.seed,
        address=args.address,
        ft_noise_force_n=args.ft_noise_force_n,
        ft_noise_torque_nm=args.ft_noise_torque_nm,
        devices=tuple(d.strip() for d in args.devices.split(",") if d.strip()),
        glove_loop_hz=args.glove_loop_hz,
        operator=None if args.operator == "none" else args.operator,
        feedback=args.feedback == "on",
        operator_start=args.operator_start,
        arm_start=args.arm_start,
        channels_dir=args.channels_dir,
        cameras=tuple(c.strip() for c in (args.camera or "").split(",") if c.strip()),
        camera_fps=args.camera_fps,
        camera_width=args.camera_width,
        camera_height=args.camera_height,
        priority=args.priority,
    )
    cfg.validate()  # a ConfigError names the field; cli.main prints it and exits 2
    return serve_world(cfg, status_period_s=1.0 / args.print_hz, duration_s=args.duration_s)


WORLD_EPILOG = """\
Prints one JSON line: {"device": "world", "task", "seed", "address", "physics_hz", "devices",
"ur": {...ports...}, "ft300", "rh56", "glove", "forearm": {"port": ...}, "channels": {"tracker",
"world", "control"} (Unix sockets), "tracker": {"frame", "alignment", ...}, "operator": {...}},
then a status line ({"event": "status", "physics": {"real_time_factor", ...}, "task": {...},
"operator": {...}}) at --print-hz (default every 5 s), {"event": "operator", ...} when a scripted run ends,
and {"event": "stopped", ...} on Ctrl-C/SIGTERM. JSON lines on stdin (a pipe) are control requests:
{"inject": "unplug", "device": "glove"}, {"inject": "stall", "device": "ft300", "duration_s": 1},
{"query": "status"}, {"operator": "start"}. Formats: host/src/glovity/world/README.md, "Channels".
"""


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
    p.add_argument(
        "--loop-hz", type=A.integer(10, 200, "Hz"), default=100, help="firmware loop rate, 10..200 (default 100)"
    )
    p.add_argument(
        "--trace",
        type=A.existing_file,
        help="replay a recorded motion instead: CSV t_s,index,middle,ring,little,"
        "thumb_bend,thumb_rot,pinch_mm[,roll,pitch,yaw] (deg, mm), looped",
    )
    p.add_argument("--seed", type=A.integer(0, 2**32 - 1), default=1, help="sensor noise/bias seed")
    p.set_defaults(func=_twin_glove)

    p = cli.add(
        "twin",
        "rh56",
        help="serve an Inspire RH56 twin (RS-485 custom protocol) on a pty",
        description="Prints one JSON line with device, port, baud and hand_id, then serves until SIGINT/SIGTERM.",
    )
    p.add_argument("--hand-id", type=A.integer(1, 254), default=1, help="hand id, 1..254 (default 1)")
    p.add_argument("--object", choices=OBJECTS, default="none", help="virtual object in the hand")
    p.add_argument(
        "--no-wire-time", action="store_true", help="reply at once instead of after the 115 200 bps wire time"
    )
    p.set_defaults(func=_twin_rh56)

    p = cli.add(
        "twin",
        "ft300",
        help="serve an emulated Robotiq FT300 (Modbus + 100 Hz stream) on a pseudo-terminal",
        description="Start an FT300 twin on a pty and print one JSON line with its port, baud (19200),\n"
        "Modbus slave id (9) and serial number; serve until Ctrl-C/SIGTERM. It answers the ROS\n"
        "driver's start-up sequence and can simulate a payload (the hand) and noise.",
    )
    p.add_argument(
        "--serial", type=A.ft300_serial, default="TWN-0001", help="serial number the twin reports (ABC-1234 form)"
    )
    p.add_argument(
        "--wrench",
        type=WRENCH,
        default=None,
        help="constant contact wrench fx,fy,fz,tx,ty,tz (N, N*m; within the sensor's +-300 N, +-30 N*m)",
    )
    add_payload_sim(
        p, ("--payload-mass-kg", "--payload-com-m", "--bias", "--noise-force-n"), (0.0, [0.0, 0.0, 0.0], [0.0] * 6, 0.0)
    )
    nm = A.number(0.0, 5.0, "N*m")
    p.add_argument("--noise-torque-nm", type=nm, default=0.0, help="Gaussian noise per torque axis, 0..5 N*m")
    p.add_argument("--streaming", action="store_true", help="start already streaming (as after a host crash)")
    p.set_defaults(func=_twin_ft300)

    p = cli.add(
        "twin",
        "forearm",
        help="serve an emulated forearm (4x XL330, Protocol 2.0) on a pseudo-terminal",
        description="Start the forearm twin on a pty and print one JSON line with its port, baud, servo ids\n"
        "and model number (1200); serve until Ctrl-C/SIGTERM. dynamixel-sdk (and `glovity wrench run\n"
        "--forearm-port <port>`) talk to it as to a U2D2 with four XL330-M288 servos.",
    )
    p.add_argument(
        "--baud", type=A.xl330_baud(), default=1_000_000, help="baud the servos are set to (default 1000000)"
    )
    p.add_argument("--servo-ids", type=SERVO_IDS, default=[1, 2, 3, 4], help="servo ids, 0..252 (default 1,2,3,4)")
    p.add_argument(
        "--return-delay-time",
        type=A.integer(0, 254),
        default=250,
        help="Return Delay Time register, 2 us units (default 250, the factory value)",
    )
    p.set_defaults(func=_twin_forearm)

    p = cli.add(
        "twin",
        "ur",
        help="serve a UR5e controller twin (RTDE 30004, dashboard 29999, script 30003) on loopback",
        description="A kinematic UR5e controller (no contacts) that the real ur_rtde package drives unchanged:\n"
        "RTDE protocol 2 at 500 Hz, the dashboard server and the script port running ur_rtde's\n"
        "rtde_control register protocol. Prints one JSON line with its address and ports, then serves\n"
        'until Ctrl-C/SIGTERM. JSON lines on stdin inject faults or query it: {"inject": "drop"},\n'
        '{"inject": "stall", "duration_s": 2}, {"inject": "protective_stop"}, {"inject": "emergency_stop"},\n'
        '{"inject": "release_emergency_stop"}, {"inject": "contact", "force_n": 200}, {"query": "stats"}.',
        epilog="ur_rtde's ports are fixed: run one twin per loopback address (127.0.0.2, 127.0.0.3, ...).\n"
        "ur_rtde checks remote control on every address but 127.0.0.1, and the twin answers true.\n"
        "Try: glovity twin ur --address 127.0.0.2 & glovity arm monitor --host 127.0.0.2",
    )
    p.add_argument(
        "--address",
        type=A.text(64),
        default="127.0.0.1",
        help="loopback address 127.0.0.x, or auto (default 127.0.0.1)",
    )
    p.add_argument(
        "--unlock-delay-s",
        type=A.number(0.0, 60.0, "s"),
        default=5.0,
        help="the dashboard refuses to unlock a protective stop this soon after it (default 5, as the e-Series)",
    )
    p.add_argument(
        "--contact-force-limit-n",
        type=A.number(1.0, 1000.0, "N"),
        default=150.0,
        help="contact force that protective-stops the arm (default 150 N, the e-Series Normal-mode default)",
    )
    p.add_argument(
        "--serial", type=A.text(32), default="20235500001", help="serial number the dashboard reports (digits)"
    )
    p.add_argument("--no-remote-control", action="store_true", help="answer false to `is in remote control`")
    p.add_argument("--q-start", type=JOINTS, default=None, help="joints at power-up (rad)")
    p.set_defaults(func=_twin_ur)

    p = cli.add(
        "twin",
        "world",
        help="the MuJoCo world (UR5e, FT300, RH56, a task scene) serving the UR, FT300 and RH56 twins",
        description="Build the world for one task, step its physics in real time (1 kHz) and serve the robot-side\n"
        "twins on it: the FT300 reads the world's force/torque sensor, the RH56's fingers are the world's\n"
        "fingers, and the UR controller twin (when installed) moves the world's arm.",
        epilog=WORLD_EPILOG,
    )
    from glovity.world.model import TASKS  # numpy only; mujoco is imported when the world is built

    p.add_argument("--task", choices=TASKS, default="page-flip", help="scene (default page-flip)")
    p.add_argument(
        "--address",
        type=A.text(64),
        default="127.0.0.1",
        help="loopback address for the UR twin's ports (127.0.0.x, or auto)",
    )
    p.add_argument(
        "--seed", type=A.integer(0, 2**32 - 1), default=0, help="randomises the scene (album raise, object placement)"
    )
    A.add_print_hz(p, 0.2, "status line rate")
    A.add_duration(p)
    nm = A.number(0.0, 5.0, "N*m")
    p.add_argument(
        "--ft-noise-force-n", type=A.number(0.0, 50.0, "N"), default=0.1, help="FT300 noise per force axis, 0..50 N"
    )
    p.add_argument("--ft-noise-torque-nm", type=nm, default=0.003, help="FT300 noise per torque axis, 0..5 N*m")
    p.add_argument(
        "--devices",
        type=A.text(200),
        default="ur,ft300,rh56,glove,forearm",
        help="twins this process hosts besides the world, comma-separated (default all: ur,ft300,rh56,glove,forearm)",
    )
    p.add_argument(
        "--glove-loop-hz", type=A.integer(10, 200, "Hz"), default=100, help="the hosted glove twin's loop rate, 10..200"
    )
    p.add_argument(
        "--operator",
        default="none",
        choices=("none", "page-flip", "handover", "pinch"),
        help="run the scripted operator on this task (it must match --task; default none)",
    )
    p.add_argument("--feedback", choices=("on", "off"), default="on", help="the operator feels the forearm and ERMs")
    p.add_argument(
        "--operator-start",
        choices=("auto", "manual"),
        default="auto",
        help="auto: start when the host is up (arm program running, forearm torque on); manual: on a control request",
    )
    p.add_argument("--arm-start", choices=("ready", "home"), default="ready", help="the arm's pose at start")
    p.add_argument(
        "--priority",
        choices=PRIORITIES,
        default="normal",
        help="CPU priority of the twin process: realtime (SCHED_RR), high (nice -10), normal (default); "
        "the first two need CAP_SYS_NICE or the rlimits, else it runs as it can and says so",
    )
    p.add_argument(
        "--channels-dir",
        type=A.text(200),
        default=None,
        help="directory for the channel sockets (default: a new temp dir)",
    )
    p.add_argument(
        "--camera",
        type=A.text(40),
        default=None,
        help="render these cameras for the recorder (scene, top, wrist; comma-separated) in a renderer process "
        "of their own into shared memory (channels.camera); default none",
    )
    p.add_argument(
        "--camera-fps",
        type=A.number(1.0, 60.0, "fps"),
        default=30.0,
        help="the camera's configured rate, 1..60 (default 30; the status line reports the achieved rate)",
    )
    p.add_argument("--camera-width", type=A.integer(16, 1920, "px"), default=640, help="camera image width")
    p.add_argument("--camera-height", type=A.integer(16, 1080, "px"), default=480, help="camera image height")
    p.set_defaults(func=_twin_world)
