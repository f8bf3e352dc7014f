"""LeRobot export, run by `make test-lerobot` in its own venv (lerobot 0.4.4 + torch; never in `make test`).

Records a dataset, exports it with LeRobot's own writer, loads it back with LeRobotDataset
and compares every frame with the zarr source. The file name keeps pytest's `make test`
collection (test_*.py) away from it; `make test-lerobot` passes it explicitly.
"""

import sys
import time
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "host"))
from record_helpers import wait_until  # noqa: E402

from glovity.cli.main import main  # noqa: E402
from glovity.record import Dataset, Recorder, RecorderConfig  # noqa: E402
from glovity.record import schema as S  # noqa: E402
from glovity.record.lerobot_export import episode_frames, feature_name  # noqa: E402

torch = pytest.importorskip("torch")
lerobot_dataset = pytest.importorskip("lerobot.datasets.lerobot_dataset")  # this file runs only where it is installed


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    d = tmp_path_factory.mktemp("lr") / "ds"
    with Recorder(RecorderConfig(out_dir=str(d), task="page_flip", table_rate_hz=10.0)) as rec:
        st = {n: rec.stream(n, f()) for n, f in (("ft", S.ft), ("arm", S.arm), ("arm_cmd", S.arm_cmd))}
        st["hand"] = rec.stream("hand", S.hand(50.0))
        st["hand_cmd"] = rec.stream("hand_cmd", S.hand_cmd())
        st["camera_0"] = rec.stream("camera_0", S.camera(24, 32, 30.0))
        for ep in range(2):
            rec.start_episode(task=f"page_flip {ep}")
            t0 = time.monotonic()
            wait_until(t0 + 1.0)
            for k in range(int((time.monotonic() - t0) * 100)):
                t, x = t0 + k * 0.01, k * 0.01
                st["ft"].append(t, (*(np.sin(x + j) for j in range(6)), *(np.cos(x + j) for j in range(6))))
                st["arm"].append(t, tuple(x + j for j in range(12)))
                st["arm_cmd"].append(t, tuple(2 * x + j for j in range(12)))
                st["hand_cmd"].append(t, tuple(k % 1000 for _ in range(6)))
                if k % 2 == 0:
                    st["hand"].append(t, tuple(float(k + j) for j in range(12)))
                if k % 3 == 0:
                    img = np.zeros((24, 32, 3), np.uint8)
                    img[..., 0] = k % 256
                    img[k % 24, :, 1] = 255
                    st["camera_0"].append(t, img)
            rec.save_episode(success=True)
    return d


def _compare(lr, ds, fps, out):
    import pyarrow.parquet as pq

    stored = pq.read_table(out / "data").to_pydict()  # the files as written (LeRobot's loader makes float32)
    total = 0
    for ep in range(ds.n_episodes):
        cols, images = episode_frames(ds, ep, fps)
        n = cols["t_s"].shape[0]
        rows = [i for i in range(len(lr)) if int(lr.hf_dataset[i]["episode_index"]) == ep]
        assert len(rows) == n
        for k, i in enumerate(rows):
            item = lr[i]
            assert int(item["frame_index"]) == k
            assert float(item["timestamp"]) == pytest.approx(k / fps, abs=1e-6)
            assert _scalar(stored["observation.wall_time_s"][i]) == cols["timestamp"][k]  # float64, exact
            assert _scalar(stored["observation.t_s"][i]) == cols["t_s"][k]
            assert int(item["observation.wall_time_us"].reshape(-1)[0]) == round(cols["timestamp"][k] * 1e6)
            for key, v in cols.items():
                if key in ("t_s", "timestamp"):
                    continue
                got = item[feature_name(key, False)].numpy().reshape(-1)
                np.testing.assert_array_equal(got, np.asarray(v[k]).reshape(-1), err_msg=key)
            for key, (arr, idx) in images.items():
                got = (item[feature_name(key, True)].numpy() * 255.0).round().astype(np.uint8)  # C, H, W in 0..1
                np.testing.assert_array_equal(np.moveaxis(got, 0, -1), arr[int(idx[k])], err_msg=key)
            assert item["task"] == ds.episodes[ep]["task"]
        total += n
    assert len(lr) == total


def _scalar(v):
    return float(v[0]) if isinstance(v, list) else float(v)


def test_export_at_the_table_rate_loads_back_with_lerobot_and_matches_the_zarr_source(dataset, tmp_path):
    out = tmp_path / "lerobot"
    assert main(["dataset", "export", str(dataset), "--format", "lerobot", "--out", str(out), "--fps", "10"]) == 0
    assert (out / "meta" / "info.json").exists()
    lr = lerobot_dataset.LeRobotDataset("glovity/ds", root=out)
    assert lr.meta.info["codebase_version"] == "v3.0" and lr.fps == 10 and lr.num_episodes == 2
    assert {"observation.state", "action", "observation.ft_wrench", "observation.images.camera_0"} <= set(lr.features)
    ds = Dataset(dataset)
    _compare(lr, ds, 10, out)
    a, b = ds.span(0)
    np.testing.assert_array_equal(lr[0]["observation.state"].numpy(), ds.root["data"]["agent_pose"][a])


def test_export_at_another_fps_resamples_the_native_streams(dataset, tmp_path):
    out = tmp_path / "lerobot15"
    assert main(["dataset", "export", str(dataset), "--format", "lerobot", "--out", str(out), "--fps", "15"]) == 0
    lr = lerobot_dataset.LeRobotDataset("glovity/ds", root=out)
    assert lr.fps == 15
    _compare(lr, Dataset(dataset), 15, out)
