"""Cameras: MuJoCo offscreen (EGL) renders real frames, OpenCV reads a video file, RealSense errors and drops."""

import os
import threading
from types import SimpleNamespace

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is imported: headless

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from record_helpers import wait_for  # noqa: E402

from glovity.record import Dataset, Recorder, RecorderConfig  # noqa: E402
from glovity.record import schema as S  # noqa: E402
from glovity.record.cameras import (  # noqa: E402
    CameraError,
    CameraStreamer,
    MujocoCamera,
    OpenCVCamera,
    OpenCVConfig,
    RealSenseCamera,
    RealSenseConfig,
)

# A small stand-in for the world scene (the world twin will hand over its own model and data):
# a table, a book and a box on a slide joint the test moves.
SCENE = """
<mujoco>
  <worldbody>
    <light pos="0 0 2" dir="0 0 -1"/>
    <geom type="plane" size="1 1 .1" rgba=".7 .7 .7 1"/>
    <geom type="box" pos=".1 0 .02" size=".15 .15 .02" rgba=".2 .3 .8 1"/>
    <body name="hand" pos="0 0 .2">
      <joint name="slide" type="slide" axis="1 0 0" range="-.5 .5"/>
      <geom type="box" size=".05 .05 .05" rgba=".9 .2 .1 1"/>
    </body>
    <camera name="front" pos="0 -1 .6" xyaxes="1 0 0 0 .5 1"/>
  </worldbody>
</mujoco>
"""
EMPTY = "<mujoco><worldbody><camera name='c' pos='0 0 1'/></worldbody></mujoco>"


@pytest.fixture
def world():
    m = mujoco.MjModel.from_xml_string(SCENE)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    return m, d, threading.Lock()


def test_mujoco_camera_renders_the_scene_and_frames_follow_the_world(world):
    m, d, lock = world
    cam = MujocoCamera(m, d, lock, camera="front", width=64, height=48, fps=60.0)
    cam.connect()
    try:
        a = cam.read()
        assert a.rgb.shape == (48, 64, 3) and a.rgb.dtype == np.uint8
        assert int(a.rgb.max()) - int(a.rgb.min()) > 50  # a real image, not one flat colour
        with lock:
            d.qpos[0] = 0.3
            mujoco.mj_forward(m, d)
        b = cam.read()
        assert b.t_s > a.t_s and b.seq == a.seq + 1
        assert np.abs(b.rgb.astype(int) - a.rgb.astype(int)).sum() > 1000  # the box moved in the picture
    finally:
        cam.close()


def test_mujoco_camera_refuses_to_record_blank_frames():
    m = mujoco.MjModel.from_xml_string(EMPTY)
    d = mujoco.MjData(m)
    cam = MujocoCamera(m, d, threading.Lock(), camera="c", width=32, height=24)
    with pytest.raises(CameraError, match="flat colour"):
        cam.connect()


def test_a_mujoco_camera_streams_into_a_recorded_episode(world, tmp_path):
    m, d, lock = world
    with Recorder(RecorderConfig(out_dir=str(tmp_path / "ds"), table_rate_hz=10.0)) as rec:
        st = rec.stream("camera_0", S.camera(48, 64, 30.0))
        with CameraStreamer(MujocoCamera(m, d, lock, camera="front", width=64, height=48, fps=30.0), st) as cs:
            rec.start_episode()
            n0 = cs.frames
            assert wait_for(lambda: cs.frames >= n0 + 12, 20.0)  # llvmpipe renders slower on a loaded machine
            rep = rec.save_episode()
        assert cs.error is None
    frames = Dataset(tmp_path / "ds").native(0)["camera_0"]
    assert frames.n >= 10 and rep.quality["streams"]["camera_0"]["dropped"] == 0
    img = frames.values["rgb"][frames.n // 2]
    assert int(img.max()) - int(img.min()) > 50


def _write_video(path, n=12, w=64, h=48):
    import cv2

    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (w, h))
    assert vw.isOpened()
    for k in range(n):
        bgr = np.zeros((h, w, 3), np.uint8)
        bgr[:, :, 2] = 220  # red in OpenCV's BGR order
        bgr[: 4 * (k + 1), :, 0] = 200  # a blue band that grows
        vw.write(bgr)
    vw.release()


def test_opencv_camera_reads_frames_as_rgb_at_the_configured_size(tmp_path):
    video = tmp_path / "clip.avi"
    _write_video(video)
    cam = OpenCVCamera(OpenCVConfig(source=str(video), width=64, height=48, fps=200.0))
    cam.connect()
    try:
        frames = [cam.read() for _ in range(5)]
    finally:
        cam.close()
    f = frames[0].rgb
    assert f.shape == (48, 64, 3) and f[40, 10, 0] > 180 and f[40, 10, 2] < 60  # red arrives as R
    assert [fr.seq for fr in frames] == [1, 2, 3, 4, 5]
    assert all(b.t_s > a.t_s for a, b in zip(frames, frames[1:]))
    assert (frames[4].rgb[:, :, 2] > 100).sum() > (frames[0].rgb[:, :, 2] > 100).sum()  # the band grew


def test_opencv_camera_errors_name_the_source_and_the_fix(tmp_path):
    with pytest.raises(CameraError, match="cannot open"):
        OpenCVCamera(OpenCVConfig(source=str(tmp_path / "missing.avi"))).connect()
    video = tmp_path / "clip.avi"
    _write_video(video)
    with pytest.raises(CameraError, match="delivers 64x48, the config asks for 640x480"):
        OpenCVCamera(OpenCVConfig(source=str(video))).connect()


class FakeRS:
    """Just enough of pyrealsense2's surface for the error and drop paths (no device here)."""

    camera_info = SimpleNamespace(serial_number="serial")
    stream = SimpleNamespace(color="color")
    format = SimpleNamespace(rgb8="rgb8")

    def __init__(self, serials, numbers=()):
        self.serials, self.numbers = serials, list(numbers)
        self.enabled = None

    def context(self):
        return SimpleNamespace(
            query_devices=lambda: [SimpleNamespace(get_info=lambda _k, s=s: s) for s in self.serials]
        )

    def config(self):
        fake = self

        class Cfg:
            def enable_device(self, serial):
                fake.device = serial

            def enable_stream(self, *a):
                fake.enabled = a

        return Cfg()

    def pipeline(self):
        fake = self

        class Pipe:
            def start(self, cfg):
                pass

            def stop(self):
                pass

            def wait_for_frames(self, timeout_ms):
                n = fake.numbers.pop(0)
                frame = SimpleNamespace(get_frame_number=lambda: n, get_data=lambda: np.zeros((4, 6, 3), np.uint8))
                return SimpleNamespace(get_color_frame=lambda: frame)

        return Pipe()


def test_realsense_camera_names_missing_devices_and_counts_dropped_frames():
    with pytest.raises(CameraError, match="no Intel RealSense found"):
        RealSenseCamera(rs_module=FakeRS([])).connect()
    with pytest.raises(CameraError, match="several RealSense"):
        RealSenseCamera(rs_module=FakeRS(["a", "b"])).connect()
    with pytest.raises(CameraError, match="no RealSense with serial c"):
        RealSenseCamera(RealSenseConfig(serial="c"), rs_module=FakeRS(["a"])).connect()
    rs = FakeRS(["a"], numbers=[10, 11, 14])
    cam = RealSenseCamera(RealSenseConfig(width=6, height=4, fps=30), rs_module=rs)
    cam.connect()
    assert rs.enabled == ("color", 6, 4, "rgb8", 30) and rs.device == "a"
    frames = [cam.read() for _ in range(3)]
    assert [f.seq for f in frames] == [10, 11, 14] and cam.dropped == 2 and frames[0].rgb.shape == (4, 6, 3)


def test_the_world_twins_page_flip_scene_renders_through_the_mujoco_camera():
    from glovity.world.world import World

    w = World()  # the world's own model, data and lock (not started: no twin ports needed here)
    cam = MujocoCamera(w.model, w.data, w.lock, camera="scene", width=160, height=120, fps=30.0)
    cam.connect()
    try:
        f = cam.read()
    finally:
        cam.close()
    assert f.rgb.shape == (120, 160, 3) and int(f.rgb.max()) - int(f.rgb.min()) > 50
    assert len(np.unique(f.rgb.reshape(-1, 3), axis=0)) > 50  # arm, hand, album and table, not a flat fill
