"""`glovity record [--config rig.toml] --out DIR [--task NAME] [--episodes N --episode-s S]`: teleop plus
recording. Parses and calls `glovity.record.session.run_record`; the session (on the runtime) owns the
episodes, the devices and the exit code."""

from __future__ import annotations

import sys

from glovity.cli import _args as A

DESCRIPTION = """\
Teleoperate the rig (as `glovity teleop`) and record demonstrations into DIR, a diffusion_policy replay
buffer (zarr format 2; host/src/glovity/record/README.md lists every key): every stream at its native
rate with its own monotonic timestamps, plus the table resampled to the rig config's [record] rate
(default the paper's 150 steps in 13 s). Without --config: configs/sim.toml, the world twin, where each
episode starts a run of the scripted operator performing the task.

Interactive (a terminal): r start an episode, s save it, d discard it, e re-engage the arm, q quit.
Non-interactive: --episodes N --episode-s S records N episodes of S seconds each and exits; on the
world twin each is a scripted operator run on the scene as the last run left it (the world has no
reset), or with --fresh-scene on a new world per episode (the twin restarted with seed + k).
Each saved episode prints its quality gates (dropped or late frames, stale streams, saturation,
cadence, no contact above the task's threshold, the world's success detector and failure type).
Every exit path (the end, q, Ctrl-C, SIGTERM, a fault) discards the episode being recorded and leaves
every device safe, read back. Exit 0 when every saved episode passed its gates, 3 when one was
flagged, 1 on a device problem, 2 for a bad config, 130 after Ctrl-C/SIGTERM."""

EPILOG = """\
Example (twin): glovity record --out data/pageflip --episodes 3 --episode-s 13
Then: glovity dataset info data/pageflip; glovity dataset replay data/pageflip 0"""


def _record(args) -> int:
    from glovity.cli._live import DASHBOARD_HZ, teleop_view
    from glovity.errors import ConfigError
    from glovity.record.session import Keys, RecordOptions, run_record

    if args.episodes is None and args.episode_s is not None:
        raise ConfigError("--episode-s: give it with --episodes N (non-interactive recording)")
    opts = RecordOptions(
        out_dir=args.out,
        config=args.config,
        task=args.task,
        episodes=args.episodes,
        episode_s=args.episode_s,
        status_period_s=1.0 / (args.print_hz or DASHBOARD_HZ),
        recover_partial=args.recover,
        fresh_scene=args.fresh_scene,
    )
    keys = None
    if args.episodes is None:
        keys = Keys(sys.stdin)
        if not keys.start():
            raise ConfigError(
                "--episodes: stdin is not a terminal in the foreground, so there are no keys: give --episodes N "
                "[--episode-s S]"
            )
    view = teleop_view(args)
    view.keys_wanted = False  # the recording keys (Keys) read the terminal; e re-engages the arm there too
    try:
        res = run_record(opts, view=view, keys=keys, out=sys.stdout)
    finally:
        if keys is not None:
            keys.stop()
    print("\n".join(res.summary + view.cost_lines()), flush=True)
    for p in res.problems:
        print(f"glovity: error: {p}", file=sys.stderr)
    return res.exit_code


def register(cli) -> None:
    from glovity.cli._live import add_view_flags

    p = cli.add_command(
        "record",
        help="teleop plus recording of demonstrations (default: the twins, the scripted operator)",
        description=DESCRIPTION,
        epilog=EPILOG,
    )
    p.add_argument("--config", type=A.existing_file, default=None, help="rig config, TOML (default: configs/sim.toml)")
    p.add_argument("--out", type=A.text(), required=True, help="dataset directory (created, or appended to)")
    p.add_argument("--task", type=A.text(200), default=None, help="task name of the episodes (default: the twin's)")
    p.add_argument(
        "--episodes", type=A.integer(1, 100000), default=None, help="non-interactive: record N episodes, then exit"
    )
    p.add_argument(
        "--episode-s",
        type=A.number(0.5, 86400.0, "s"),
        default=None,
        help="length of each episode, 0.5..86400 s (default: the config's record.episode_s)",
    )
    p.add_argument(
        "--fresh-scene",
        action="store_true",
        help="world twin, --episodes: restart the world for every episode (seed + k; it has no reset)",
    )
    p.add_argument("--recover", action="store_true", help="keep an episode cut off by an earlier crash (flagged)")
    add_view_flags(p)
    p.set_defaults(func=_record)
