"""Export a recorded dataset to LeRobot v3.0 with LeRobot's own writer (extra `lerobot`).

LeRobotDataset.create -> add_frame per frame -> save_episode per episode -> finalize.
LeRobot's fps is an integer and its `timestamp` is frame_index / fps, so:

- the export rate is `fps` (default: the table rate rounded); when it differs from the
  table rate the episode is resampled again from the native streams onto that grid
  (the same resampler as the table), so the time axis stays true;
- the monotonic and wall-clock time of every frame are kept as their own float64
  features, `observation.t_s` and `observation.wall_time_s` (exact in the parquet files),
  and the wall clock once more as int64 microseconds, `observation.wall_time_us`:
  LeRobotDataset's __getitem__ turns float64 values into float32 tensors, which cannot
  hold a Unix time to the millisecond (float32 steps are 128 s at 1.8e9 s).

Feature names: the table's `agent_pose` becomes `observation.state`, `action` stays
`action`, every other low-dim key `observation.<key>`, images `observation.images.<key>`.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from glovity.errors import require_package
from glovity.record.resample import build_table
from glovity.record.store import Dataset, DatasetError

log = logging.getLogger(__name__)

TIME_KEYS = ("t_s", "timestamp")


def feature_name(key: str, image: bool) -> str:
    if image:
        return f"observation.images.{key}"
    if key == "agent_pose":
        return "observation.state"
    if key == "action":
        return "action"
    return f"observation.{key}"


def episode_frames(ds: Dataset, episode: int, fps: int) -> tuple[dict[str, np.ndarray], dict[str, tuple]]:
    """Low-dim columns {key: (T, ...)} at `fps` (incl. t_s, timestamp) and images {key: (frames array, index)}."""
    rec = ds.episodes[episode]
    native = ds.native(episode)
    rate = float(rec["table_rate_hz"])
    image_keys = {k for k in ds.keys() if ds.root["data"][k].dtype == np.uint8 and ds.root["data"][k].ndim == 4}
    if abs(rate - fps) < 1e-9:
        tab = ds.table(episode)
        cols = {k: v for k, v in tab.items() if k not in image_keys}
        a, b = ds.span(episode)
        images = {k: (ds.root["data"][k], np.arange(a, b)) for k in image_keys}
        return cols, images
    aliases = {k: tuple(v) for k, v in ds.attrs.get("aliases", {}).items()}
    dtype = str(ds.root["data"][next(k for k in ds.keys() if k not in image_keys and k not in TIME_KEYS)].dtype)
    t_grid, cols, frames = build_table(native, rec["t_start_s"], rec["t_end_s"], fps, aliases, dtype)
    anchor = rec["wall_anchor"]
    cols = {"t_s": t_grid, "timestamp": anchor["unix_s"] + (t_grid - anchor["monotonic_s"]), **cols}
    images = {k: (native[k].values[native[k].schema.fields[0].name], idx) for k, idx in frames.items()}
    return cols, images


def export_lerobot(
    src: str | Path,
    out: str | Path,
    fps: int | None = None,
    repo_id: str | None = None,
    use_videos: bool = False,
    episodes: list[int] | None = None,
    progress: bool = True,
) -> dict:
    """Write the dataset at `src` as a LeRobot v3.0 dataset at `out` (must not exist); returns a summary."""
    LeRobotDataset = require_package("lerobot.datasets.lerobot_dataset", "lerobot", "LeRobot export").LeRobotDataset

    ds = Dataset(src)
    if ds.n_episodes == 0:
        raise DatasetError(f"{src}: no episodes to export")
    out = Path(out)
    if out.exists():
        raise DatasetError(f"{out} exists; LeRobot writes a new dataset directory (remove it or choose another)")
    fps = int(fps if fps is not None else round(float(ds.attrs.get("table_rate_hz", 10.0))))
    if fps < 1:
        raise DatasetError(f"--fps must be >= 1, got {fps}")
    eps = list(range(ds.n_episodes)) if episodes is None else episodes
    cols0, images0 = episode_frames(ds, eps[0], fps)
    features: dict[str, dict] = {
        "observation.t_s": {"dtype": "float64", "shape": (1,), "names": None},
        "observation.wall_time_s": {"dtype": "float64", "shape": (1,), "names": None},
        "observation.wall_time_us": {"dtype": "int64", "shape": (1,), "names": None},
    }
    for key, v in cols0.items():
        if key in TIME_KEYS:
            continue
        features[feature_name(key, False)] = {"dtype": str(v.dtype), "shape": tuple(v.shape[1:]), "names": None}
    for key, (arr, _) in images0.items():
        features[feature_name(key, True)] = {
            "dtype": "video" if use_videos else "image",
            "shape": tuple(arr.shape[1:]),
            "names": ["height", "width", "channels"],
        }
    lr = LeRobotDataset.create(
        repo_id=repo_id or f"glovity/{Path(src).resolve().name}",
        fps=fps,
        features=features,
        root=out,
        robot_type="glovity_ur5e_rh56",
        use_videos=use_videos,
    )
    total = 0
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(eps), unit="episode", desc="export to LeRobot")
    try:
        for i, ep in enumerate(eps):
            cols, images = (cols0, images0) if i == 0 else episode_frames(ds, ep, fps)
            task = ds.episodes[ep].get("task") or "demonstration"
            n = cols["t_s"].shape[0]
            for k in range(n):
                frame = {
                    "task": task,
                    "observation.t_s": np.array([cols["t_s"][k]], dtype=np.float64),
                    "observation.wall_time_s": np.array([cols["timestamp"][k]], dtype=np.float64),
                    "observation.wall_time_us": np.array([round(cols["timestamp"][k] * 1e6)], dtype=np.int64),
                }
                for key, v in cols.items():
                    if key not in TIME_KEYS:
                        frame[feature_name(key, False)] = np.asarray(v[k])
                for key, (arr, idx) in images.items():
                    frame[feature_name(key, True)] = np.asarray(arr[int(idx[k])], dtype=np.uint8)
                lr.add_frame(frame)
            lr.save_episode()
            total += n
            if bar is not None:
                bar.set_postfix(frames=total)
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
        lr.finalize()
    return {"out": str(out), "fps": fps, "episodes": len(eps), "frames": total, "features": sorted(features)}
