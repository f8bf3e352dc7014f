"""`glovity teleop [--config rig.toml] [--duration-s S] [--no-tui] [--json] [--viz [FILE.rrd]]`: the whole rig.

Parses and calls `glovity.runtime.teleop.run_teleop`; the runtime owns the devices, the paths, the safety
policy and the exit code."""

from __future__ import annotations

import sys

from glovity.cli import _args as A
from glovity.cli._live import DASHBOARD_HZ, KEYS_HELP, add_view_flags

DESCRIPTION = """\
Teleoperate the rig described by a rig config (TOML): the glove drives the RH56 hand (fingertip forces
back to the glove's ERMs), the wrist tracker drives the UR5e, the FT300's wrench is rendered on the
forearm's four servos. Any subset of devices runs (glove and hand only; wrench feedback only; arm and
tracker only). Without --config: configs/sim.toml, the whole rig on its twins (`glovity twin world` in
its own process, started and stopped here) with the scripted operator flipping a page.

Every device is opened exclusively, every path ramps from the present state, a stale input puts only
its path in its safe state (hand holds, arm holds, servos to neutral, ERMs off), and on the way out
(end of --duration-s, Ctrl-C, SIGTERM, a fault) every device is made safe and read back; the summary
prints what was read. Exit 0 when all went well, 1 when a device was lost and not recovered or could
not be confirmed safe, 2 for a bad config, 130 after Ctrl-C/SIGTERM."""

EPILOG = (
    KEYS_HELP
    + """

Configs: configs/sim.toml (twins, the default), configs/ur5e-rh56-ft300.toml (the paper's rig); every
key: host/src/glovity/runtime/README.md. Without hardware: glovity teleop --duration-s 30 --no-tui"""
)


def _teleop(args) -> int:
    from glovity.cli._live import teleop_view
    from glovity.runtime.teleop import TeleopOptions, run_teleop

    opts = TeleopOptions(
        config=args.config,
        duration_s=args.duration_s,
        json=args.json,
        status_period_s=1.0 / (args.print_hz or DASHBOARD_HZ),  # the loop's period; a slower log skips
    )
    view = teleop_view(args)
    res = run_teleop(opts, view=view, out=sys.stdout, stop_when=view.stop_when)
    out = sys.stderr if args.json else sys.stdout
    print("\n".join(res.summary + view.cost_lines()), file=out, flush=True)
    for p in res.problems:
        print(f"glovity: error: {p}", file=sys.stderr)
    return res.exit_code


def register(cli) -> None:
    p = cli.add_command(
        "teleop",
        help="teleoperate the rig from one rig config (default: the twins, configs/sim.toml)",
        description=DESCRIPTION,
        epilog=EPILOG,
    )
    p.add_argument("--config", type=A.existing_file, default=None, help="rig config, TOML (default: configs/sim.toml)")
    A.add_duration(p)
    add_view_flags(p)
    p.add_argument("--json", action="store_true", help="one status object per line (JSON); the summary on stderr")
    p.set_defaults(func=_teleop)
