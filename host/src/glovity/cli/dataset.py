"""`glovity dataset info|plot|export`: look at and convert recorded demonstrations."""

from __future__ import annotations

import json
import sys

from glovity.cli import _args as A

INFO_EPILOG = """\
DIR is a dataset directory written by the recorder (it holds replay.zarr, the
diffusion_policy replay buffer: data/<key>, meta/episode_ends, native/).
"""


def register(cli) -> None:
    p = cli.add(
        "dataset",
        "info",
        help="episodes, durations, rates and quality flags of a recorded dataset",
        description="List every committed episode of a dataset: task, duration, table steps, success,\n"
        "quality flags, and per stream its sample count and measured rate against the nominal one.\n"
        "Also reports anything a crash left behind that is not part of the dataset.",
        epilog=INFO_EPILOG,
    )
    p.add_argument("dir", metavar="DIR", type=A.PORT, help="dataset directory")
    p.add_argument("--json", action="store_true", help="print one JSON document instead of the table")
    p.set_defaults(func=_info)

    p = cli.add(
        "dataset",
        "repair",
        help="finish what a crash left: trim uncommitted rows, discard or --recover a partial episode",
        description="Open the dataset for writing as the recorder does on start: trim data/ arrays and\n"
        "records beyond meta/episode_ends (a crash while saving), and discard an episode cut off by a\n"
        "crash, or with --recover turn it into an episode flagged 'recovered'.",
        epilog=INFO_EPILOG,
    )
    p.add_argument("dir", metavar="DIR", type=A.PORT, help="dataset directory")
    p.add_argument("--recover", action="store_true", help="keep a partial episode (flagged) instead of discarding it")
    p.set_defaults(func=_repair)

    p = cli.add(
        "dataset",
        "plot",
        help="PNG of one episode: wrench, finger angles, pinch, servo commands, ERM levels",
        description="Plot one episode at the streams' native rates (matplotlib, no display needed).",
        epilog=INFO_EPILOG,
    )
    p.add_argument("dir", metavar="DIR", type=A.PORT, help="dataset directory")
    p.add_argument(
        "episode", metavar="EPISODE", type=A.integer(0, 10**9), help="episode index (see `glovity dataset info`)"
    )
    p.add_argument("--out", type=A.text(), help="PNG path (default: DIR/episode_NNNNNN.png)")
    p.set_defaults(func=_plot)

    p = cli.add(
        "dataset",
        "replay",
        help="send an episode's recorded commands to the twin (or, confirmed, to the real rig)",
        description="Replay one episode's commands at their recorded times: hand angles, arm targets (through\n"
        "the arm path's limits and ramp from where the arm is, with the FT300 force stop), forearm servo\n"
        "commands (clamped to the safe range), ERM levels. Default: the world twin (configs/sim.toml, no\n"
        "scripted operator). A config without [twin] is the real rig: it needs --confirm-real-rig.\n"
        "At the end every device is made safe and read back, and the summary says what was sent.",
        epilog=INFO_EPILOG,
    )
    p.add_argument("dir", metavar="DIR", type=A.PORT, help="dataset directory")
    p.add_argument(
        "episode", metavar="EPISODE", type=A.integer(0, 10**9), help="episode index (see `glovity dataset info`)"
    )
    p.add_argument("--config", type=A.existing_file, default=None, help="rig config, TOML (default: configs/sim.toml)")
    p.add_argument(
        "--confirm-real-rig", action="store_true", help="allow a config without [twin]: move the real devices"
    )
    p.add_argument("--speed", type=A.number(0.1, 4.0), default=1.0, help="replay speed factor, 0.1..4 (default 1)")
    p.set_defaults(func=_replay)

    p = cli.add(
        "dataset",
        "export",
        help="convert a dataset to LeRobot v3.0 with LeRobot's own writer (extra `lerobot`)",
        description="Write every episode with LeRobotDataset.create / add_frame / save_episode / finalize.\n"
        "LeRobot's fps is an integer and its timestamp is frame_index / fps: the export resamples the\n"
        "native streams at --fps when the table rate differs, and keeps the monotonic and wall-clock\n"
        "time of every frame as the features observation.t_s and observation.wall_time_s.",
        epilog="Needs: pip install 'glovity[lerobot]' (lerobot 0.4.4 and torch); `make test-lerobot` checks it.",
    )
    p.add_argument("dir", metavar="DIR", type=A.PORT, help="dataset directory")
    p.add_argument("--format", choices=("lerobot",), required=True, help="output format")
    p.add_argument("--out", type=A.text(), required=True, help="new directory for the exported dataset")
    p.add_argument(
        "--fps", type=A.integer(1, 1000, "fps"), help="frames per second, 1..1000 (default: the table rate, rounded)"
    )
    p.add_argument("--repo-id", type=A.text(200), help="LeRobot repo id (default glovity/<DIR name>)")
    p.add_argument("--videos", action="store_true", help="encode camera frames as video (default: PNG images)")
    p.set_defaults(func=_export)


def _open(path):
    from glovity.record.store import Dataset

    return Dataset(path)


def _fmt_rate(r) -> str:
    return "-" if r is None else f"{r:.1f}"


def _info(args) -> int:
    ds = _open(args.dir)
    left = ds.uncommitted()
    if args.json:
        json.dump(
            {
                "dir": str(ds.root_dir),
                "episodes": ds.episodes,
                "n_steps": ds.n_steps,
                "keys": ds.keys(),
                "table_rate_hz": ds.attrs.get("table_rate_hz"),
                "uncommitted": left,
            },
            sys.stdout,
            indent=1,
        )
        print()
        return 0
    print(
        f"{ds.root_dir}: {ds.n_episodes} episodes, {ds.n_steps} table steps at {ds.attrs.get('table_rate_hz'):.3f} Hz"
    )
    print(f"table keys: {', '.join(ds.keys())}")
    for i, rec in enumerate(ds.episodes):
        q = rec["quality"]
        flags = ", ".join(f["code"] + (f" {f['stream']}" if f.get("stream") else "") for f in q["flags"]) or "-"
        contact = q["contact"]["max_force_n"]
        print(
            f"\n#{i}  task {rec.get('task')!r}  {rec['duration_s']:.2f} s  {rec['steps']} steps  "
            f"success {q['success']}  contact max {'-' if contact is None else f'{contact:.1f} N'}"
            + ("  RECOVERED" if rec.get("recovered") else "")
        )
        print(f"    flags: {flags}")
        for name, s in q["streams"].items():
            print(
                f"    {name:<12} {s['samples']:>7} samples  {_fmt_rate(s['rate_hz']):>7} Hz "
                f"(nominal {s['nominal_hz']:g})  dropped {s['dropped'] + s['source_dropped']}  late {s['late']}"
                + ("  STALE" if s["stale"] else "")
            )
    if any(left.values()):
        print(
            "\nleft by a crash (not part of the dataset; the next recording repairs it, "
            f"recover_partial keeps it): {json.dumps(left)}"
        )
    return 0


def _repair(args) -> int:
    from glovity.record import Recorder, RecorderConfig

    _open(args.dir)  # refuses a directory that is not a dataset
    with Recorder(RecorderConfig(out_dir=args.dir, recover_partial=args.recover)) as rec:
        for rep in rec.recovered:
            print(f"recovered {rep.summary()}")
        for what in rec.discarded_partials:
            print(f"discarded partial episode {what}")
        n = rec.episodes_saved
    left = _open(args.dir).uncommitted()
    print(f"{args.dir}: {n} episodes; nothing uncommitted left" if not any(left.values()) else json.dumps(left))
    return 0


def _plot(args) -> int:
    from pathlib import Path

    from glovity.record.plot import plot_episode
    from glovity.record.store import episode_name

    ds = _open(args.dir)
    out = Path(args.out) if args.out else ds.root_dir / f"{episode_name(args.episode)}.png"
    plot_episode(ds, args.episode, out)
    print(out)
    return 0


def _replay(args) -> int:
    from glovity.record.replay import replay_episode

    _open(args.dir)
    res = replay_episode(
        args.dir, args.episode, config=args.config, confirm_real_rig=args.confirm_real_rig, speed=args.speed
    )
    print("\n".join(res.lines), flush=True)
    for p in res.problems:
        print(f"glovity: error: {p}", file=sys.stderr)
    return res.exit_code


def _export(args) -> int:
    from glovity.record.lerobot_export import export_lerobot

    try:
        summary = export_lerobot(
            args.dir, args.out, fps=args.fps, repo_id=args.repo_id, use_videos=args.videos, progress=True
        )
    except ImportError as exc:
        print(f"glovity: error: {exc}", file=sys.stderr)
        return 1
    print(
        f"wrote {summary['episodes']} episodes, {summary['frames']} frames at {summary['fps']} fps "
        f"to {summary['out']} (LeRobot v3.0)"
    )
    return 0
