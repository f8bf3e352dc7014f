"""CLI: `glovity twin world` (the physics world hosting the robot-side twins)."""

from __future__ import annotations

import json
import signal
import sys
import threading
import time

WORLD_EPILOG = """\
Prints one JSON line: {"device": "world", "task", "seed", "address", "physics_hz",
"ur": {...ports...}, "ft300": {"port": ...}, "rh56": {"port": ...}}, then a status line
({"event": "status", "physics": {"real_time_factor", "cpu_share_of_real_time", ...}, "task": {...}})
every --status-s seconds, and {"event": "stopped", ...} on Ctrl-C/SIGTERM.
Connect the real drivers to the printed ports, e.g. `glovity ft monitor --port <ft300 port>`.
"""


def register(cli) -> None:
    from glovity.world.model import TASKS

    p = cli.add(
        "twin",
        "world",
        help="the MuJoCo world (UR5e, FT300, RH56, a task scene) serving the UR, FT300 and RH56 twins",
        description="Build the world for one task, step its physics in real time (1 kHz) and serve the robot-side\n"
        "twins on it: the FT300 reads the world's force/torque sensor, the RH56's fingers are the world's\n"
        "fingers, and the UR controller twin (when installed) moves the world's arm.",
        epilog=WORLD_EPILOG,
    )
    p.add_argument("--task", choices=[t for t in TASKS], default="page-flip", help="scene (default page-flip)")
    p.add_argument("--address", default="127.0.0.1", help="loopback address for the UR twin's ports (127.0.0.x)")
    p.add_argument("--seed", type=int, default=0, help="randomises the scene (album raise, object placement)")
    p.add_argument("--status-s", type=float, default=5.0, help="seconds between status lines (default 5)")
    p.add_argument("--duration-s", type=float, default=None, help="stop after this many seconds (default: Ctrl-C)")
    p.add_argument("--ft-noise-force-n", type=float, default=0.1, help="FT300 noise per force axis (N)")
    p.add_argument("--ft-noise-torque-nm", type=float, default=0.003, help="FT300 noise per torque axis (N*m)")
    p.set_defaults(func=_world)


def _world(args) -> int:
    from glovity.world.host import WorldTwinConfig, WorldTwinHost

    host = WorldTwinHost(
        WorldTwinConfig(
            task=args.task,
            seed=args.seed,
            address=args.address,
            ft_noise_force_n=args.ft_noise_force_n,
            ft_noise_torque_nm=args.ft_noise_torque_nm,
        )
    )
    done = threading.Event()

    def _stop(signum, frame):
        done.set()

    old_int = signal.signal(signal.SIGINT, _stop)
    old_term = signal.signal(signal.SIGTERM, _stop)
    rc = 0
    try:
        host.start()
        print(json.dumps(host.info()), flush=True)
        t_end = None if args.duration_s is None else time.monotonic() + args.duration_s
        next_status = time.monotonic() + args.status_s
        while not done.wait(0.1):
            now = time.monotonic()
            if not host.healthy():
                print(f"glovity: twin world failed: {json.dumps(host.status())}", file=sys.stderr)
                rc = 1
                break
            if now >= next_status:
                print(json.dumps(host.status()), flush=True)
                next_status += args.status_s
            if t_end is not None and now >= t_end:
                break
    finally:
        host.stop()
        signal.signal(signal.SIGINT, old_int)
        signal.signal(signal.SIGTERM, old_term)
    if host.world is not None:
        print(json.dumps({**host.status(), "event": "stopped"}), flush=True)
    return rc
