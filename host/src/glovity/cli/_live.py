"""The operator-facing views of a long-running command (`glovity teleop`): flags and start/stop.

    add_view_flags(p)                                   # --print-hz, --no-tui, --viz [FILE.rrd]
    views = start_views(args, runtime.status, world_fn=...)
    try:
        ...                                             # the runtime runs
    finally:
        for line in views.stop(final_status=runtime.status()):
            print(line)                                 # what the views cost (CPU), for the summary

The dashboard runs when stdout is a terminal and `--no-tui` is not given, else a plain log line per
period; `--viz` spawns a Rerun viewer, `--viz run.rrd` saves the recording to a file (extra `viz`).
Both render on threads of their own, from the status dict only.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass

from glovity.cli import _args as A


def _rrd_or_spawn(text: str) -> str:
    v = A.text(4096)(text)
    if v != "spawn" and not v.endswith(".rrd"):
        raise argparse.ArgumentTypeError(f"{text!r}: give a file name ending in .rrd, or nothing to spawn a viewer")
    return v


A._mark(_rrd_or_spawn, "text")


def add_view_flags(p, print_hz: float = 4.0) -> None:
    A.add_print_hz(p, print_hz, "dashboard / plain log rate")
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


@dataclass
class Views:
    live: object = None
    viz: object = None

    def stop(self, final_status: dict | None = None) -> list[str]:
        """Stop both views (the dashboard draws `final_status` last) and say what they cost."""
        lines = []
        if self.live is not None:
            self.live.stop(final_status)
            s = self.live.stats()
            if s["mode"] != "off":
                lines.append(
                    f"  view     {s['mode']}: {s['frames']} frames, {s['cpu_s']:.2f} s CPU "
                    f"({_pct(s['cpu_share_pct'])} of one core), {_ms(s['frame_cpu_ms_p50'])} per frame"
                )
        if self.viz is not None:
            self.viz.stop()
            s = self.viz.stats()
            where = self.viz.config.save_path or "viewer"
            lines.append(
                f"  3D view  {s['frames']} frames to {where}, {s['cpu_s']:.2f} s CPU ({_pct(s['cpu_share_pct'])} of one core)"
                + (f", {s['errors']} failed" if s["errors"] else "")
            )
        return lines


def _pct(x) -> str:
    return "-" if x is None else f"{x:.1f}%"


def _ms(x) -> str:
    return "-" if x is None else f"{x:.2f} ms"


def start_views(args, status_fn, world_fn=None, out=None) -> Views:
    """Start the dashboard (or plain log) and, with --viz, the 3D view; both read `status_fn()` only."""
    from glovity.view.live import LiveView

    views = Views()
    views.live = LiveView(status_fn, args.print_hz, "plain" if args.no_tui else "auto", out or sys.stdout).start()
    if args.viz:
        from glovity.view.viz import VizConfig, VizView

        cfg = VizConfig(
            spawn=args.viz == "spawn", save_path=None if args.viz == "spawn" else args.viz, rate_hz=args.viz_hz
        )
        try:
            views.viz = VizView(status_fn, cfg, world_fn=world_fn).start()
        except BaseException:
            views.live.stop()
            raise
    return views
