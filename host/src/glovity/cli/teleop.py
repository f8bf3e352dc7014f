"""`glovity teleop [--config rig.toml] [--duration-s S] [--no-tui] [--json]`: the whole rig from one config.

Parses and calls `glovity.runtime.teleop.run_teleop`; the runtime owns the devices, the paths, the safety
policy and the exit code."""

from __future__ import annotations

import sys

from glovity.cli import _args as A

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

EPILOG = """\
Configs: configs/sim.toml (twins, the default), configs/ur5e-rh56-ft300.toml (the paper's rig); every
key: host/src/glovity/runtime/README.md. Without hardware: glovity teleop --duration-s 30 --no-tui"""


def _teleop(args) -> int:
    from glovity.runtime.teleop import TeleopOptions, run_teleop

    opts = TeleopOptions(
        config=args.config, duration_s=args.duration_s, json=args.json, status_period_s=1.0 / args.print_hz
    )
    view = None
    if not args.json and not args.no_tui and _is_terminal(sys.stdout):
        view = _ScreenView(sys.stdout)
    res = run_teleop(opts, view=view, out=sys.stdout)
    out = sys.stderr if args.json else sys.stdout
    print("\n".join(res.summary), file=out, flush=True)
    for p in res.problems:
        print(f"glovity: error: {p}", file=sys.stderr)
    return res.exit_code


def _is_terminal(out) -> bool:
    from glovity.cli._view import is_terminal

    return is_terminal(out)


class _ScreenView:
    """On a terminal: the status redrawn in place (a plain screen; the dashboard replaces it)."""

    def __init__(self, out) -> None:
        self.out = out

    def start(self, runtime) -> None:
        pass

    def update(self, status: dict) -> None:
        from glovity.cli._view import show
        from glovity.runtime.teleop import render

        show(render(status), self.out)

    def stop(self) -> None:
        pass


def register(cli) -> None:
    p = cli.add_command(
        "teleop",
        help="teleoperate the rig from one rig config (default: the twins, configs/sim.toml)",
        description=DESCRIPTION,
        epilog=EPILOG,
    )
    p.add_argument("--config", type=A.existing_file, default=None, help="rig config, TOML (default: configs/sim.toml)")
    A.add_duration(p)
    A.add_print_hz(p, 4.0, "live view / JSON status rate")
    p.add_argument("--no-tui", action="store_true", help="a plain log instead of the live view")
    p.add_argument("--json", action="store_true", help="one status object per line (JSON); the summary on stderr")
    p.set_defaults(func=_teleop)
