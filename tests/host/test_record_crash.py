"""SIGKILL of a real recording process mid-episode: earlier episodes intact, the partial one never visible."""

import os
import shutil
import signal
import subprocess
import sys
import textwrap

import numpy as np
from record_helpers import check_replay_buffer_contract, wait_for

from glovity.record import Dataset, Recorder, RecorderConfig

CHILD = textwrap.dedent(
    """
    import sys, time
    import numpy as np
    from glovity.record import Recorder, RecorderConfig
    from glovity.record import schema as S

    rec = Recorder(RecorderConfig(out_dir=sys.argv[1], task="crash", table_rate_hz=20.0)).open()
    ft = rec.stream("ft", S.ft(200.0))
    cam = rec.stream("camera_0", S.camera(24, 32, 30.0))
    k = 0

    def run(seconds):
        global k
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            t = time.monotonic()
            ft.append(t, (float(k),) * 12)
            if k % 7 == 0:
                cam.append(t, np.full((24, 32, 3), k % 256, np.uint8))
            k += 1
            time.sleep(0.005)

    for _ in range(2):
        rec.start_episode()
        run(0.3)
        print("saved", rec.save_episode().index, flush=True)
    rec.start_episode()
    run(0.3)
    print("recording", flush=True)
    while True:
        run(1.0)
    """
)


def test_sigkill_mid_episode_leaves_earlier_episodes_intact_and_the_partial_one_invisible(tmp_path):
    d = tmp_path / "ds"
    p = subprocess.Popen([sys.executable, "-c", CHILD, str(d)], stdout=subprocess.PIPE, text=True)
    try:
        lines = []
        assert wait_for(lambda: lines.append(p.stdout.readline()) or lines[-1].startswith("recording"), 60.0)
        staged = list((d / ".staging").iterdir())
        assert len(staged) == 1
        raw = staged[0] / "ft" / "raw.f64"
        assert wait_for(lambda: raw.stat().st_size > 1000)  # the third episode is on disk, in staging
        os.kill(p.pid, signal.SIGKILL)
        p.wait(10)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait(10)
    assert p.returncode == -signal.SIGKILL
    assert lines[:2] == ["saved 0\n", "saved 1\n"]

    # as left: the replay buffer lists exactly the two saved episodes
    check_replay_buffer_contract(d / "replay.zarr")
    ds = Dataset(d)
    assert ds.n_episodes == 2 and ds.uncommitted()["partial_episodes"] == [staged[0].name]
    for i in range(2):
        nat = ds.native(i)
        v = nat["ft"].values["wrench_raw"][:, 0]
        assert nat["ft"].n > 5 and np.all(np.diff(v) == 1.0)  # every sample, in order
        tab = ds.table(i)
        assert tab["ft_wrench"].shape[0] == ds.episodes[i]["steps"] and tab["camera_0"].shape[1:] == (24, 32, 3)
    kept = tmp_path / "kept"
    shutil.copytree(d, kept)

    # default on the next open: the partial episode is discarded (and said so), the rest untouched
    with Recorder(RecorderConfig(out_dir=str(d))) as rec:
        assert len(rec.discarded_partials) == 1 and rec.episodes_saved == 2
    assert not list((d / ".staging").iterdir()) and Dataset(d).n_episodes == 2

    # with the explicit flag it becomes a third episode, flagged as recovered
    with Recorder(RecorderConfig(out_dir=str(kept), table_rate_hz=20.0, recover_partial=True)) as rec:
        (rep,) = rec.recovered
    assert "recovered" in rep.flag_codes() and rep.index == 2
    check_replay_buffer_contract(kept / "replay.zarr")
    ds = Dataset(kept)
    assert ds.n_episodes == 3 and ds.episodes[2]["recovered"] is True
    v = ds.native(2)["ft"].values["wrench_raw"][:, 0]
    assert v.shape[0] > 5 and np.all(np.diff(v) == 1.0)
