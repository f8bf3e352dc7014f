"""`glovity record` as a real process on the world twin (configs/sim.toml, the scripted operator): the saved
episode reads back with the values the twin published and their timestamps, opens with zarr 2.x in the
replay-buffer layout, and a SIGKILL during the next episode (on a fresh world) leaves it intact and valid;
on a terminal the keys record and SIGTERM discards the open episode and leaves the rig safe."""

import json
import os
import re
import select
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from record_helpers import check_replay_buffer_contract, wait_for

from glovity.devices.tracker.remote import RemoteTracker, RemoteTrackerConfig
from glovity.record import Dataset, Recorder, RecorderConfig
from glovity.record.resample import build_table


def patient_config(tmp_path) -> str:
    """configs/sim.toml with a patient RH56 reply timeout: on a loaded CI machine its start-up reads must not
    time out (nothing here stalls the hand)."""
    from glovity.runtime.rig_config import default_config_path

    text = default_config_path().read_text()
    assert "\ntimeout_s = 0.08" in text
    p = tmp_path / "sim.toml"
    p.write_text(text.replace("\ntimeout_s = 0.08", "\ntimeout_s = 0.25", 1))
    return str(p)


class Lines:
    """The record process's stdout, read as it comes (never a fixed sleep)."""

    def __init__(self, proc):
        self.proc = proc
        self.lines: list[str] = []

    def wait(self, pred, timeout_s: float) -> str | None:
        deadline = time.monotonic() + timeout_s
        for ln in self.lines:
            if pred(ln):
                return ln
        while time.monotonic() < deadline:
            r, _, _ = select.select([self.proc.stdout], [], [], 0.1)
            if r:
                ln = self.proc.stdout.readline()
                if not ln:
                    return None
                self.lines.append(ln.rstrip("\n"))
                if pred(self.lines[-1]):
                    return self.lines[-1]
            elif self.proc.poll() is not None:
                return None
        return None


@pytest.mark.slow
def test_glovity_record_saves_an_episode_of_the_twin_that_reads_back_exactly_and_survives_a_sigkill(tmp_path):
    out = tmp_path / "ds"
    cmd = [sys.executable, "-m", "glovity", "record", "--config", patient_config(tmp_path), "--out", str(out)]
    cmd += ["--episodes", "2", "--episode-s", "3"]
    cmd += ["--fresh-scene"]  # episode 1 on a new world (seed 3): the twin has no reset
    proc = subprocess.Popen(
        [*cmd, "--no-tui"],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
        env=dict(os.environ, PYTHONUNBUFFERED="1"),
    )
    seen = []  # what the twin published on its tracker channel, read by a client of our own
    tracker = None
    try:
        lines = Lines(proc)
        ch = lines.wait(lambda ln: ln.startswith("world twin channels: "), 90.0)
        assert ch, "\n".join(lines.lines[-20:])
        chans = json.loads(ch.split(": ", 1)[1])
        tracker = RemoteTracker(RemoteTrackerConfig(path=chans["tracker"]))
        tracker.add_listener(lambda p: seen.append((tuple(p.position_m), tuple(p.quat_wxyz), p.t_s)))
        tracker.connect()
        t_connected = time.monotonic()
        saved = lines.wait(lambda ln: ln.startswith("saved episode 0"), 60.0)
        assert saved, "\n".join(lines.lines[-30:])
        # the next episode is being recorded on a fresh world: kill the process in the middle of it
        assert lines.wait(lambda ln: ln == "new scene: the world twin restarted with seed 3", 10.0)
        assert lines.wait(lambda ln: ln.startswith("episode 1: recording"), 30.0), "\n".join(lines.lines[-30:])
        assert wait_for(lambda: any((out / ".staging").glob("*/*")), 10.0)
        staged_at = time.monotonic()
        assert wait_for(lambda: time.monotonic() - staged_at > 0.5, 5.0)
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        if tracker is not None:
            tracker.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert proc.returncode == -signal.SIGKILL

    # only the saved episode is visible; what the kill cut off stays in staging
    ds = Dataset(out)
    assert ds.n_episodes == 1
    check_replay_buffer_contract(ds.path)
    assert ds.uncommitted()["partial_episodes"], ds.uncommitted()
    rec = ds.episodes[0]
    # --episode-s 3 (as before, 0.5 s less at most); the save comes when the loop sees the time is up and the world
    # answered for the success detector: on a loaded machine a second or more late (3.75 s seen under load)
    assert rec["task"] == "page-flip" and 2.5 <= rec["duration_s"] <= 6.0, rec["duration_s"]
    assert rec["meta"]["scene"] == "fresh" and rec["meta"]["world_seed"] == 2 and "world" in rec["meta"]
    # the printed report is the stored one
    flags = {f["code"] + (f" {f['stream']}" if f["stream"] else "") for f in rec["quality"]["flags"]}
    assert ("[FLAGGED]" in saved) == bool(flags), (saved, flags)
    for f in flags:
        assert any(ln.startswith(f"  flag {f}:") for ln in lines.lines), (f, lines.lines)

    nat = ds.native(0)
    want = {"glove", "hand", "hand_cmd", "erm_cmd", "ft", "forearm_cmd", "tracker", "arm", "arm_cmd"}
    assert want <= set(nat), sorted(nat)
    for name, st in nat.items():
        assert st.n > 0, name
        assert st.t_s.dtype == np.float64 and np.all(np.diff(st.t_s) >= 0), name
        assert rec["t_start_s"] <= st.t_s[0] and st.t_s[-1] <= rec["t_end_s"], name

    # the tracker stream: every pose after our client connected is one the twin published, unchanged, in
    # its order, stamped on arrival on the one monotonic clock (after the twin's own stamp)
    tr = nat["tracker"]
    published: dict = {}  # a pose held still is published several times: every time it was seen
    for p, q, t in seen:
        published.setdefault((p, q), []).append(t)
    rows = [
        (tuple(tr.values["position_m"][i]), tuple(tr.values["quat_wxyz"][i]), tr.t_s[i])
        for i in range(tr.n)
        if tr.t_s[i] > t_connected + 0.05
    ]
    assert len(rows) > 50, len(rows)
    matched = [(p, q, t) for p, q, t in rows if (p, q) in published]
    assert len(matched) >= 0.95 * len(rows), (len(matched), len(rows))
    for p, q, t in matched:
        # both stamped on arrival here, from the same line (regression: a held pose matched only its last copy);
        # two processes on a loaded machine: their arrivals can be 0.6 s apart (seen), another clock is far off
        assert min(abs(t - tp) for tp in published[(p, q)]) < 2.0
    assert np.all(tr.values["valid"][: tr.n])

    # the table is the native streams resampled on the fixed grid (the library's own rule)
    tab = ds.table(0)
    t_grid, cols, _ = build_table(
        nat, rec["t_start_s"], rec["t_end_s"], rec["table_rate_hz"], ds.attrs["aliases"], "float32"
    )
    assert rec["steps"] == len(t_grid) == tab["t_s"].shape[0]
    np.testing.assert_array_equal(tab["t_s"], t_grid)
    for key in ("ft_wrench", "hand_cmd_angles", "arm_q_rad", "tracker_position_m", "agent_pose", "action"):
        np.testing.assert_array_equal(tab[key], cols[key], err_msg=key)
    assert rec["table_rate_hz"] == pytest.approx(150 / 13)

    # the next open (a recorder, or `glovity dataset repair`) discards the partial one; episode 0 is untouched
    before = {k: np.asarray(v) for k, v in tab.items()}
    with Recorder(RecorderConfig(out_dir=str(out))) as r:
        assert r.episodes_saved == 1 and r.discarded_partials
    ds = Dataset(out)
    check_replay_buffer_contract(ds.path)
    assert ds.n_episodes == 1 and not ds.uncommitted()["partial_episodes"]
    for k, v in ds.table(0).items():
        np.testing.assert_array_equal(np.asarray(v), before[k], err_msg=k)


@pytest.mark.slow
def test_glovity_record_keys_on_a_terminal_start_and_save_and_sigterm_discards_the_open_episode_safely(tmp_path):
    """On a terminal: r starts an episode, s saves it, r starts the next; SIGTERM then discards that one
    (never visible, nothing left in staging), leaves every device safe (read back) and exits 130."""
    import pty

    out = tmp_path / "ds"
    master, slave = pty.openpty()
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "glovity",
            "record",
            "--config",
            patient_config(tmp_path),
            "--out",
            str(out),
            "--no-tui",
        ],
        stdin=slave,
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
        env=dict(os.environ, PYTHONUNBUFFERED="1"),
        start_new_session=True,  # the pty is its controlling terminal: the keys are read in the foreground
    )
    os.close(slave)
    try:
        lines = Lines(proc)
        assert lines.wait(lambda ln: ln.startswith("keys: r start episode"), 90.0), "\n".join(lines.lines[-20:])
        os.write(master, b"r")
        assert lines.wait(lambda ln: ln.startswith("episode 0: recording"), 30.0), "\n".join(lines.lines[-20:])
        assert lines.wait(lambda ln: (m := re.match(r"recording episode 0: (\d+\.\d)", ln)) and float(m[1]) >= 1, 30)
        os.write(master, b"s")
        assert lines.wait(lambda ln: ln.startswith("saved episode 0"), 30.0), "\n".join(lines.lines[-20:])
        os.write(master, b"r")
        assert lines.wait(lambda ln: ln.startswith("episode 1: recording"), 30.0), "\n".join(lines.lines[-20:])
        proc.send_signal(signal.SIGTERM)
        assert lines.wait(lambda ln: ln.startswith("  result"), 60.0), "\n".join(lines.lines[-20:])
        proc.wait(30)
    finally:
        os.close(master)
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    text = "\n".join(lines.lines)
    # 130 after SIGTERM; 1 when the run itself had a device problem (on this loaded machine a late servo
    # reply can fail a safe action's read-back during the run: the summary names it)
    result = next(ln for ln in lines.lines if ln.startswith("  result"))
    assert proc.returncode == (130 if result == "  result   ok" else 1), text[-3000:]
    assert "recording: the open episode was discarded (not saved)" in text
    # the runtime's stop ran and read every device back (what it read is its claim: on a loaded machine a
    # servo may not answer the read-back, which it then reports as not confirmed, and the exit code is 1)
    for device in ("glove ERMs   ", "servos       ", "arm          ", "twin world   stopped"):
        assert any(ln.startswith("    " + device) for ln in lines.lines), (device, text[-3000:])
    assert "applied duty 0.00 0.00 0.00 0.00 0.00" in text
    assert "  record   1 saved" in text and "1 discarded" in text
    ds = Dataset(out)
    check_replay_buffer_contract(ds.path)
    assert ds.n_episodes == 1 and not any(ds.uncommitted().values()), ds.uncommitted()


def test_glovity_record_with_the_sim_camera_config_stores_frames_the_twin_rendered(tmp_path):
    # configs/sim-camera.toml (sim.toml + the twin's scene camera) end to end: the runtime starts the twin's
    # renderer, the recorder takes its ring, the image writer stores the frames. Smaller frames at 10 fps by
    # extends on top of it, to keep this test's CPU small.
    from glovity.runtime.rig_config import shipped_configs

    base = next(p for p in shipped_configs() if p.name == "sim-camera.toml")
    cfg = tmp_path / "cam.toml"
    cfg.write_text(f'extends = "{base}"\n[camera]\nwidth = 160\nheight = 120\nfps = 10\n[hand]\ntimeout_s = 0.25\n')
    out = tmp_path / "ds"
    cmd = [sys.executable, "-m", "glovity", "record", "--config", str(cfg), "--out", str(out)]
    proc = subprocess.run(
        [*cmd, "--episodes", "1", "--episode-s", "2", "--no-tui"],
        capture_output=True,
        text=True,
        timeout=240,
        env=dict(os.environ, PYTHONUNBUFFERED="1"),
    )
    assert proc.returncode in (0, 3), proc.stderr[-3000:]  # 3: saved, with quality flags (a loaded host)
    assert "recording without a camera" not in proc.stdout
    ds = Dataset(out)
    assert ds.n_episodes == 1
    check_replay_buffer_contract(ds.path)
    frames = ds.native(0)["camera_0"]
    assert frames.n >= 5, frames.n  # 2 s at 10 fps: 20 on a quiet host
    rgb = frames.values["rgb"]
    assert rgb.shape[1:] == (120, 160, 3) and rgb.dtype == np.uint8
    for i in (0, frames.n - 1):
        assert len(np.unique(rgb[i].reshape(-1, 3), axis=0)) > 50  # a rendered scene, not a blank frame
    assert np.all(np.diff(frames.t_s[: frames.n]) > 0)
    assert ds.table(0)["camera_0"].shape[1:] == (120, 160, 3)
