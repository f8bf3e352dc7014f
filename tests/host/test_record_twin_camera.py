"""The twin's camera and the image path out of the control process: the shared-memory frame ring (seqlock),
TwinCamera on a real renderer process on a world, the image writer process, SIGKILL mid-episode."""

import os
import signal
import subprocess
import sys
import textwrap
import threading
import time

os.environ.setdefault("MUJOCO_GL", "egl")  # the renderer process inherits it

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from record_helpers import check_replay_buffer_contract, wait_for  # noqa: E402

from glovity.errors import DeviceError  # noqa: E402
from glovity.record import Dataset, Recorder, RecorderConfig  # noqa: E402
from glovity.record import schema as S  # noqa: E402
from glovity.record.cameras import CameraError, TwinCamera, TwinCameraConfig  # noqa: E402
from glovity.record.recorder import RecorderError  # noqa: E402
from glovity.record.ring import FrameRing, RingError, TornRead  # noqa: E402

H, W = 24, 32


def pattern(k: int) -> np.ndarray:
    """Frame k of the synthetic producer: its number in red/green, a moving green line."""
    img = np.zeros((H, W, 3), np.uint8)
    img[..., 0] = k % 256
    img[..., 1] = (k // 256) % 256
    img[k % H, :, 2] = 255
    return img


class RingProducer:
    """A synthetic camera: frames pattern(k) at fps into a ring; keeps each frame's wall_s."""

    def __init__(self, ring: FrameRing, fps: float = 30.0):
        self.ring, self.fps = ring, fps
        self.wall: dict[int, float] = {}
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        nxt = time.monotonic()
        k = 0
        while not self._stop.is_set():
            t = time.monotonic()
            self.wall[self.ring.write(pattern(k), t, k / self.fps)] = t
            k += 1
            nxt += 1.0 / self.fps
            self._stop.wait(max(0.0, nxt - time.monotonic()))

    def __enter__(self):
        self._t.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._t.join()


def test_ring_round_trip_and_the_seqlock_rejects_torn_and_overwritten_frames(monkeypatch):
    with FrameRing.create(4, H, W, 30.0) as ring:
        reader = FrameRing.attach(ring.name)
        try:
            assert (reader.slots, reader.height, reader.width, reader.fps, reader.newest) == (4, H, W, 30.0, -1)
            with pytest.raises(TornRead, match="no frame"):
                reader.read()
            for k in range(6):
                assert ring.write(pattern(k), 100.0 + k, 0.5 * k) == k
            f = reader.read()
            assert (f.frame, f.wall_s, f.time_s) == (5, 105.0, 2.5) and np.array_equal(f.rgb, pattern(5))
            assert np.array_equal(reader.read(3).rgb, pattern(3))
            with pytest.raises(TornRead, match="holds frame 5"):
                reader.read(1)  # overwritten by frame 5 (4 slots)
            slot = reader._hdr[2]  # frame 6 being written: the slot's seq is odd
            slot["seq"] = int(slot["seq"]) + 1
            with pytest.raises(TornRead, match="being written"):
                reader.read(2)
            slot["seq"] = int(slot["seq"]) + 1

            def copy_while_the_producer_writes(out, k):  # the producer lands frame 7 in slot 3 mid-copy
                np.copyto(out, reader._px[k])
                ring._written = 7
                ring.write(pattern(7), 107.0)

            monkeypatch.setattr(reader, "_copy", copy_while_the_producer_writes)
            with pytest.raises(TornRead, match="written during the copy"):
                reader.read(3)
        finally:
            reader.close()
    with pytest.raises(RingError, match="no such shared memory"):
        FrameRing.attach(ring.name)  # the producer unlinked it


PRODUCER = textwrap.dedent(
    """
    import sys, time
    import numpy as np
    from glovity.record.ring import FrameRing
    ring = FrameRing.create(2, 480, 640, 30.0)
    print(ring.name, flush=True)
    end = time.monotonic() + float(sys.argv[1])
    k = 0
    while time.monotonic() < end:
        ring.write(np.full((480, 640, 3), k % 251, np.uint8), time.monotonic())
        k += 1
    sys.stdin.read()
    ring.close()
    """
)


def test_a_reader_in_another_process_never_gets_a_torn_frame():
    p = subprocess.Popen(
        [sys.executable, "-c", PRODUCER, "1.5"], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
    )
    try:
        reader = FrameRing.attach(p.stdout.readline().strip())
        accepted = torn = 0
        out = np.empty((480, 640, 3), np.uint8)
        end = time.monotonic() + 1.2
        while time.monotonic() < end:
            try:
                f = reader.read(out=out)
            except TornRead:
                torn += 1
                continue
            accepted += 1
            assert f.rgb.min() == f.rgb.max() == f.frame % 251  # one frame's pixels, whole
        reader.close()
        assert accepted > 20
    finally:
        p.stdin.close()
        p.wait(10)


def test_twin_camera_errors_name_the_ring_and_the_fix():
    with pytest.raises(CameraError, match="no such shared memory.*--camera scene"):
        TwinCamera(TwinCameraConfig(shm="glovity_no_such_ring")).connect()
    with FrameRing.create(4, H, W, 30.0) as ring:
        with pytest.raises(CameraError, match="renders 32x24 at 30 fps, the config asks for 640x480 at 30 fps"):
            TwinCamera(TwinCameraConfig(shm=ring.name)).connect()
        ring.write(np.zeros((H, W, 3), np.uint8), time.monotonic())
        with pytest.raises(CameraError, match="flat colour"):
            TwinCamera(TwinCameraConfig(shm=ring.name, width=W, height=H, first_frame_timeout_s=1)).connect()


def test_the_image_writer_process_stores_every_frame_of_a_ring_and_they_read_back_equal(tmp_path):
    with FrameRing.create(30, H, W, 30.0) as ring, RingProducer(ring) as prod:
        with Recorder(RecorderConfig(out_dir=str(tmp_path / "ds"), table_rate_hz=10.0)) as rec:
            rec.stream("camera_0", S.camera(H, W, 30.0), source={"kind": "twin", "shm": ring.name})
            writer_pid = rec._sources["camera_0"].proc.pid
            assert writer_pid != os.getpid()
            src = rec._sources["camera_0"]
            arrivals = []
            on_frame = src.on_frame
            src.on_frame = lambda *a: arrivals.append(time.perf_counter()) or on_frame(*a)
            reps = []
            for _ in range(2):
                rec.start_episode()
                time.sleep(0.6)
                reps.append(rec.save_episode())
    # Regression (issue 13): one index record a write woke the recorder's reader thread, which took the GIL
    # from the control threads, for every frame; they come in batches (every 0.1 s, and at the stop)
    wakes = 1 + int(np.count_nonzero(np.diff(arrivals) > 0.02))
    # (frames stamped after the save's end, written before the writer process heard of it, are cut at finalize)
    assert len(arrivals) >= sum(r.quality["streams"]["camera_0"]["samples"] for r in reps)
    assert wakes <= len(arrivals) // 2, (wakes, len(arrivals))
    check_replay_buffer_contract(tmp_path / "ds" / "replay.zarr")
    ds = Dataset(tmp_path / "ds")
    for i, rep in enumerate(reps):
        cam = ds.native(i)["camera_0"]
        q = rep.quality["streams"]["camera_0"]
        assert q["dropped"] == 0 and cam.n == q["samples"] >= 6  # 18 at 30 fps; a loaded machine makes fewer
        frames = cam.values["rgb"][:]
        ks = frames[:, 0, 0, 0].astype(int) + 256 * frames[:, 0, 0, 1].astype(int)
        assert np.all(np.diff(ks) == 1)  # every frame of the episode, in order
        for k, img, t in zip(ks, frames, cam.t_s):
            assert np.array_equal(img, pattern(int(k))) and t == prod.wall[int(k)]  # pixels and stamp exact
        rec_ = ds.episodes[i]
        assert rec_["t_start_s"] <= cam.t_s[0] and cam.t_s[-1] <= rec_["t_end_s"]
        assert ds.table(i)["camera_0"].shape[1:] == (H, W, 3)


def test_twin_camera_on_a_real_renderer_process_frames_follow_the_arm(tmp_path):
    from glovity.world.host import WorldTwinConfig, WorldTwinHost

    host = WorldTwinHost(
        WorldTwinConfig(
            devices=(), cameras=("scene",), camera_fps=10.0, camera_width=160, camera_height=120, arm_start="home"
        )
    )
    host.start()
    try:
        ch = host.info()["channels"]["camera"]
        assert ch["width"] == 160 and ch["fps"] == 10.0 and ch["renderer_pid"] != os.getpid()
        spec = {"kind": "twin", "shm": ch["shm"]}
        with Recorder(RecorderConfig(out_dir=str(tmp_path / "ds"), table_rate_hz=5.0)) as rec:
            rec.stream("camera_0", S.camera(120, 160, 10.0), source=spec)
            cam = TwinCamera(TwinCameraConfig(shm=ch["shm"], width=160, height=120, fps=10.0))
            cam.connect()
            try:
                a = cam.read(timeout_s=5.0)
                rec.start_episode()
                assert wait_for(lambda: rec.status()["streams"]["camera_0"]["written"] >= 3, 20.0)
                q = host.world.arm_state()[0].copy()
                q[0] += 0.8  # the base turns: the arm swings across the picture
                host.world.set_arm_joints(q)
                t_moved = time.monotonic()
                b = cam.read(timeout_s=5.0)
                while b.t_s <= t_moved:
                    b = cam.read(timeout_s=5.0)  # a frame of a state taken after the move
                n0 = rec.status()["streams"]["camera_0"]["written"]
                assert wait_for(lambda: rec.status()["streams"]["camera_0"]["written"] >= n0 + 3, 20.0)
                rep = rec.save_episode()
            finally:
                cam.close()
        assert host.status()["camera"]["scene"]["frames"] > 0
    finally:
        host.stop()
    for f in (a, b):
        assert f.rgb.shape == (120, 160, 3) and len(np.unique(f.rgb.reshape(-1, 3), axis=0)) > 50  # not blank
    assert b.seq > a.seq and b.t_s > a.t_s
    assert np.abs(b.rgb.astype(int) - a.rgb.astype(int)).sum() > 100_000  # the arm moved in the picture
    frames = Dataset(tmp_path / "ds").native(0)["camera_0"]
    first, last = frames.values["rgb"][0], frames.values["rgb"][frames.n - 1]
    assert np.abs(last.astype(int) - first.astype(int)).sum() > 100_000  # the recording saw it too
    assert rep.quality["streams"]["camera_0"]["dropped"] == 0


def test_a_renderer_that_cannot_render_names_what_is_missing():
    from glovity.world.camera import RendererConfig, spawn

    env = os.environ.get("MUJOCO_GL")
    os.environ["MUJOCO_GL"] = "no-such-backend"
    try:
        with pytest.raises(DeviceError, match="apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri.*libosmesa6"):
            spawn(RendererConfig(world_sock="/nonexistent.sock", cameras=["scene"]), timeout_s=60.0)
    finally:
        if env is None:
            os.environ.pop("MUJOCO_GL")
        else:
            os.environ["MUJOCO_GL"] = env


CHILD = textwrap.dedent(
    """
    import sys, time, threading, os
    import numpy as np
    from glovity.record import Recorder, RecorderConfig
    from glovity.record import schema as S
    from glovity.record.ring import FrameRing

    ring = FrameRing.create(30, 24, 32, 30.0)
    def produce():
        k = 0
        while True:
            img = np.zeros((24, 32, 3), np.uint8); img[..., 0] = k % 256; img[k % 24, :, 2] = 255
            ring.write(img, time.monotonic()); k += 1
            time.sleep(1 / 30)
    threading.Thread(target=produce, daemon=True).start()
    rec = Recorder(RecorderConfig(out_dir=sys.argv[1], task="crash", table_rate_hz=20.0)).open()
    ft = rec.stream("ft", S.ft(200.0))
    rec.stream("camera_0", S.camera(24, 32, 30.0), source={"kind": "twin", "shm": ring.name})
    print("writer", rec._sources["camera_0"].proc.pid, flush=True)
    k = 0
    def run(seconds):
        global k
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            ft.append(time.monotonic(), (float(k),) * 12); k += 1
            time.sleep(0.005)
    for _ in range(2):
        rec.start_episode()
        run(0.4)
        print("saved", rec.save_episode().index, flush=True)
    rec.start_episode()
    run(0.4)
    print("recording", flush=True)
    while True:
        run(1.0)
    """
)


def _gone(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/status") as f:
            return any(line.startswith("State:") and "Z" in line for line in f)
    except FileNotFoundError:
        return True


def test_sigkill_of_the_recording_process_with_a_writer_process_leaves_earlier_episodes_valid(tmp_path):
    d = tmp_path / "ds"
    p = subprocess.Popen([sys.executable, "-c", CHILD, str(d)], stdout=subprocess.PIPE, text=True)
    try:
        lines = []
        assert wait_for(lambda: lines.append(p.stdout.readline()) or lines[-1].startswith("recording"), 60.0)
        writer = int(lines[0].split()[1])
        (staged,) = list((d / ".staging").iterdir())
        assert wait_for(lambda: (staged / "camera_0" / "raw.f64").stat().st_size >= 8 * 5)  # frames in staging
        os.kill(p.pid, signal.SIGKILL)
        p.wait(10)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait(10)
    assert lines[1:3] == ["saved 0\n", "saved 1\n"]
    assert wait_for(lambda: _gone(writer), 10.0)  # the writer process went with it
    check_replay_buffer_contract(d / "replay.zarr")
    ds = Dataset(d)
    assert ds.n_episodes == 2 and ds.uncommitted()["partial_episodes"] == [staged.name]
    for i in range(2):
        cam = ds.native(i)["camera_0"]
        v = cam.values["rgb"][:, 0, 0, 0].astype(int)
        assert cam.n >= 4 and np.all(np.diff(v) % 256 == 1)  # every frame, in order
        assert ds.table(i)["camera_0"].shape[1:] == (24, 32, 3)
    with Recorder(RecorderConfig(out_dir=str(d), table_rate_hz=20.0, recover_partial=True)) as rec:
        (rep,) = rec.recovered
    assert "recovered" in rep.flag_codes()
    check_replay_buffer_contract(d / "replay.zarr")
    cam = Dataset(d).native(2)["camera_0"]
    v = cam.values["rgb"][:, 0, 0, 0].astype(int)
    assert cam.n >= 5 and np.all(np.diff(v) % 256 == 1)  # each frame with a time has its chunk


def test_rig_config_camera_section_is_validated_and_a_twin_camera_starts_the_twins_renderer():
    import tomllib

    from glovity.errors import ConfigError
    from glovity.runtime.rig_config import default_config_path, rig_config_from_mapping
    from glovity.runtime.twins import WorldTwinProcess

    sim = tomllib.loads(default_config_path().read_text())
    assert rig_config_from_mapping(sim).camera is None  # off unless the config asks for one
    cfg = rig_config_from_mapping({**sim, "camera": {"kind": "twin", "fps": 15}})
    args = WorldTwinProcess(cfg.twin, cfg.twin_devices(), camera=cfg.camera).args()
    assert args[args.index("--camera") :][:4] == ["--camera", "scene", "--camera-fps", "15"]
    info = {"channels": {"camera": {"cameras": {"scene": {"shm": "psm_x"}}}}}
    assert cfg.camera.spec(info) == {"kind": "twin", "shm": "psm_x", "width": 640, "height": 480, "fps": 15.0}
    with pytest.raises(ConfigError, match="renders no 'scene' camera.*--camera scene"):
        cfg.camera.spec({"channels": {"camera": None}})
    opencv = rig_config_from_mapping({**sim, "camera": {"kind": "opencv", "device": "2"}}).camera
    assert opencv.spec()["source"] == 2
    bad = [
        ({"kind": "hdmi"}, "camera.kind: must be one of 'opencv', 'realsense', 'twin', 'none', got 'hdmi'"),
        ({"kind": "twin", "device": "side"}, "camera.device: 'side' is not a world twin camera"),
        ({"kind": "twin", "fps": 90}, "camera.fps: 90 is out of range for kind = 'twin'"),
        ({"kind": "opencv", "width": 5}, "camera.width: 5 is out of range"),
        ({"kind": "opencv", "gain": 3}, "unknown config field camera.gain"),
    ]
    for section, msg in bad:
        with pytest.raises(ConfigError, match=msg.replace("(", r"\(").replace(")", r"\)")):
            rig_config_from_mapping({**sim, "camera": section})
    hw = {k: v for k, v in sim.items() if k != "twin"}
    with pytest.raises(ConfigError, match='camera.kind: "twin" needs a \\[twin\\] section'):
        rig_config_from_mapping(
            {"ft300": {"port": "/dev/ttyUSB0"}, "forearm": {"port": "/dev/ttyUSB1"}, "camera": {"kind": "twin"}}
            | {k: v for k, v in hw.items() if k == "rig"}
        )


def test_a_writer_process_that_dies_mid_episode_leaves_the_episode_saved_and_the_next_start_refused(tmp_path):
    with FrameRing.create(30, H, W, 30.0) as ring, RingProducer(ring):
        with Recorder(RecorderConfig(out_dir=str(tmp_path / "ds"), table_rate_hz=10.0)) as rec:
            rec.stream("camera_0", S.camera(H, W, 30.0), source={"kind": "twin", "shm": ring.name})
            rec.start_episode()
            assert wait_for(lambda: rec.status()["streams"]["camera_0"]["written"] >= 3, 20.0)
            proc = rec._sources["camera_0"].proc
            proc.kill()
            proc.wait(10)
            time.sleep(0.5)
            rep = rec.save_episode()
            assert rep.quality["streams"]["camera_0"]["samples"] >= 3 and "stale" in rep.flag_codes()
            assert "exited" in rec.status()["streams"]["camera_0"]["source_error"]
            with pytest.raises(
                RecorderError, match="stream 'camera_0': camera camera_0: the image writer process is gone"
            ):
                rec.start_episode()
            assert not rec.recording
    assert Dataset(tmp_path / "ds").n_episodes == 1
