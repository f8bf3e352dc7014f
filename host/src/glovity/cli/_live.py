"""The operator-facing views of a long-running command (`glovity teleop`): flags, and the view object.

    add_view_flags(p)                                   # --print-hz, --no-tui, --viz [FILE.rrd], --viz-hz
    view = teleop_view(args)                            # a StatusView for runtime.teleop.run_teleop
    res = run_teleop(opts, view=view)                   # view.start(runtime) ... view.stop()
    summary += view.cost_lines()                        # what the views cost (CPU), for the summary

    view = start_views(args, status_fn)                 # the same for a command with only a status function

The dashboard runs when stdout is a terminal and `--no-tui` is not given, else a plain log line per
period; with `--json` (a command that has it) one status object per line instead; `--viz` spawns a
Rerun viewer, `--viz run.rrd` saves the recording to a file (extra `viz`). Both render on threads of
their own, from the status dict only. On the dashboard, `e` re-engages the arm and `q` quits
(KEYS_HELP below: the --help text).
"""

from __future__ import annotations

import argparse
import sys

from glovity.cli import _args as A


def _rrd_or_spawn(text: str) -> str:
    v = A.text(4096)(text)
    if v != "spawn" and not v.endswith(".rrd"):
        raise argparse.ArgumentTypeError(f"{text!r}: give a file name ending in .rrd, or nothing to spawn a viewer")
    return v


A._mark(_rrd_or_spawn, "text")


DASHBOARD_HZ, PLAIN_HZ = 4.0, 1.0  # the display rates without --print-hz


def add_view_flags(p) -> None:
    # One flag, two defaults: the dashboard redraws in place at 4 Hz, a log is read later (1 line/s).
    p.add_argument(
        "--print-hz",
        type=A.rate_hz(0.1, 100.0),
        default=None,
        help=f"display rate, 0.1..100 Hz (default: the dashboard {DASHBOARD_HZ:g}, the plain log {PLAIN_HZ:g}, "
        f"--json {DASHBOARD_HZ:g})",
    )
    p.add_argument(
        "--no-tui", action="store_true", help="a plain log line per period instead of the dashboard (also when piped)"
    )
    p.add_argument(
        "--viz",
        nargs="?",
        const="spawn",
        default=None,
        type=_rrd_or_spawn,
        metavar="FILE.rrd",
        help="3D view with Rerun (extra viz): spawn a viewer, or save the recording to FILE.rrd",
    )
    p.add_argument(
        "--viz-hz", type=A.rate_hz(0.5, 60.0), default=10.0, help="3D view update rate, 0.5..60 Hz (default 10)"
    )


KEYS_HELP = """\
Keys on the dashboard (a terminal):
  e       re-engage the arm after a stale tracker, a force stop or a pause (it follows from the next
          fresh pose)
  q       quit: every device is made safe and read back, the summary prints, the exit code is that
          of the end of --duration-s
  Ctrl-C  stop as always (exit 130)"""


def teleop_view(args, out=None, console=None):
    """The `StatusView` for `run_teleop` from the view flags: the dashboard on a terminal (plain lines with
    --no-tui or when piped; JSON lines with --json), and the 3D view with --viz."""
    from glovity.view.live import TeleopView

    viz = None
    if args.viz:
        from glovity.view.viz import VizConfig

        viz = VizConfig(
            spawn=args.viz == "spawn", save_path=None if args.viz == "spawn" else args.viz, rate_hz=args.viz_hz
        )
        viz.validate()
    out = out or sys.stdout
    if getattr(args, "json", False):
        from glovity.runtime.teleop import JsonView

        return TeleopView(args.print_hz or DASHBOARD_HZ, "off", viz, out, console, extra=[JsonView(out)])
    return TeleopView(args.print_hz, "plain" if args.no_tui else "auto", viz, out, console)


class _Runtime:
    """What `TeleopView.start` needs of a runtime, for commands that have only a status function."""

    def __init__(self, status_fn, world_fn=None) -> None:
        self.status = status_fn
        if world_fn is not None:
            self.world_state = world_fn


def start_views(args, status_fn, world_fn=None, out=None):
    """Start the views on `status_fn()` (and `world_fn()`); returns the TeleopView (`stop()`, `cost_lines()`)."""
    view = teleop_view(args, out)
    view.pull = True  # nothing calls update(): the view's thread takes the status itself
    view.start(_Runtime(status_fn, world_fn))
    return view
