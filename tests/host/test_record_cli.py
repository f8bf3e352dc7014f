"""`glovity dataset info|plot|export` on a recorded dataset, and the README key table against the code."""

import json
import time
from pathlib import Path

import numpy as np
import pytest
from record_helpers import wait_until

from glovity.cli.main import main
from glovity.record import Recorder, RecorderConfig
from glovity.record import schema as S

README = Path(__file__).resolve().parents[2] / "host" / "src" / "glovity" / "record" / "README.md"


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli") / "ds"
    with Recorder(RecorderConfig(out_dir=str(d), task="page_flip", table_rate_hz=20.0)) as rec:
        st = {
            n: rec.stream(n, f()) for n, f in (("glove", S.glove), ("ft", S.ft), ("erm_cmd", lambda: S.erm_cmd(50.0)))
        }
        st["forearm_cmd"] = rec.stream("forearm_cmd", S.forearm_cmd(100, [150] * 4, [210] * 4))
        for success in (True, False):
            rec.start_episode()
            t0 = time.monotonic()
            wait_until(t0 + 0.5)
            for k in range(int((time.monotonic() - t0) * 100)):
                t, x = t0 + k * 0.01, k * 0.01
                st["glove"].append(t, (*(40 * np.sin(x + j) for j in range(4)), 10, 5, x % 1, 1500000, *(0.2,) * 5, t))
                st["ft"].append(t, (0, 0, 8 * x, 0, 0, 0.1, 0, 0, 8 * x - 1, 0, 0, 0.1))
                st["forearm_cmd"].append(t, (180 + 20 * x, 180, 180 - 20 * x, 180))
                if k % 2 == 0:
                    st["erm_cmd"].append(t, (x % 1, 0, 0, 0, 0))
            rec.save_episode(success=success)
    return d


def test_dataset_info_lists_episodes_durations_rates_and_flags(dataset, capsys):
    assert main(["dataset", "info", str(dataset)]) == 0
    out = capsys.readouterr().out
    assert "2 episodes" in out and "#0  task 'page_flip'" in out and "#1" in out
    assert "flags: unsuccessful" in out  # episode 1 was saved with success=False
    assert "glove" in out and "(nominal 100)" in out
    assert main(["dataset", "info", str(dataset), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert len(doc["episodes"]) == 2 and doc["episodes"][0]["quality"]["contact"]["exceeded"] is True
    assert doc["uncommitted"] == {"table_rows_beyond_episode_ends": {}, "partial_episodes": [], "orphan_native": []}


def test_dataset_plot_writes_a_png_with_the_five_panels(dataset, tmp_path, capsys):
    out = tmp_path / "ep0.png"
    assert main(["dataset", "plot", str(dataset), "0", "--out", str(out)]) == 0
    assert capsys.readouterr().out.strip() == str(out)
    import matplotlib.image as mpimg

    img = mpimg.imread(out)
    assert img.shape[0] > 1000 and img.shape[1] > 900  # 5 stacked panels
    assert img[..., :3].std() > 0.05  # lines were drawn


def test_dataset_commands_fail_with_one_line_on_a_bad_directory_or_episode(dataset, tmp_path, capsys):
    assert main(["dataset", "info", str(tmp_path / "nothing")]) == 1
    assert "is not a glovity dataset" in capsys.readouterr().err
    assert main(["dataset", "plot", str(dataset), "7"]) == 1
    assert "episode 7 does not exist" in capsys.readouterr().err


def test_export_without_lerobot_names_the_extra(dataset, tmp_path, capsys):
    try:
        import lerobot.datasets.lerobot_dataset  # noqa: F401
    except ImportError:
        assert main(["dataset", "export", str(dataset), "--format", "lerobot", "--out", str(tmp_path / "lr")]) == 1
        assert "glovity[lerobot]" in capsys.readouterr().err
    else:  # the lerobot venv: the export itself is checked by tests/lerobot_export_export
        assert main(["dataset", "export", str(dataset), "--format", "lerobot", "--out", str(tmp_path / "lr")]) == 0


def test_the_readme_key_table_is_the_one_the_code_generates():
    text = README.read_text()
    table = text.split("<!-- keys:begin -->\n", 1)[1].split("<!-- keys:end -->", 1)[0]
    assert table == S.key_table_markdown(), "regenerate the table with glovity.record.schema.key_table_markdown()"


def test_dataset_repair_trims_a_crashed_save_and_recovers_on_request(dataset, tmp_path, capsys):
    import shutil

    import zarr

    d = tmp_path / "ds"
    shutil.copytree(dataset, d)
    arr = zarr.open_array(str(d / "replay.zarr" / "data" / "ft_wrench"), mode="r+")
    n = arr.shape[0]
    arr.resize(n + 5, 6)  # what a crash inside the publish step leaves: rows beyond episode_ends
    assert main(["dataset", "info", str(d)]) == 0
    assert '"table_rows_beyond_episode_ends": {"ft_wrench": 5}' in capsys.readouterr().out
    assert main(["dataset", "repair", str(d)]) == 0
    assert "2 episodes; nothing uncommitted left" in capsys.readouterr().out
    assert zarr.open_array(str(d / "replay.zarr" / "data" / "ft_wrench"), mode="r").shape[0] == n
