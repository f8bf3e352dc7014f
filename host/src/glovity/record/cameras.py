"""Cameras: one interface, three sources (OpenCV, Intel RealSense, a MuJoCo offscreen camera).

A `Camera` has connect()/close() and a blocking `read()` that returns the next `Frame`
(RGB uint8, H x W x 3, stamped with time.monotonic() when the image was taken as far
as the host can tell). `CameraStreamer` runs one camera on its own thread and appends
every frame to a recorder stream (`schema.camera(h, w, fps)`); frames the source says
it lost are counted with `Stream.note_dropped`.

A camera that cannot deliver real images fails loudly: the MuJoCo camera renders a
probe frame at connect() and refuses a blank one (a broken GL stack renders one flat
colour), and no source substitutes black frames for missing ones.
"""

from __future__ import annotations

import logging
import os
import sys
import threading
import time
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from glovity.errors import DeviceError, require_package

log = logging.getLogger(__name__)

GL_PACKAGES = "libegl1 libegl-mesa0 libgl1-mesa-dri"  # Debian: EGL with Mesa's software (llvmpipe) driver


class CameraError(DeviceError):
    """A camera could not be opened or stopped delivering frames; the message names it and the fix."""


@dataclass(frozen=True)
class Frame:
    t_s: float  # time.monotonic() of the exposure as seen by the host
    rgb: np.ndarray  # (H, W, 3) uint8
    seq: int  # frame counter of the source (gaps are lost frames)


class Camera(Protocol):
    name: str
    width: int
    height: int
    fps: float

    def connect(self) -> None: ...

    def close(self) -> None: ...

    def read(self, timeout_s: float = 1.0) -> Frame: ...


# -- OpenCV ------------------------------------------------------------------------------------


@dataclass
class OpenCVConfig:
    source: int | str = 0  # device index, /dev/videoN, or a video file / URL
    width: int = 640
    height: int = 480
    fps: float = 30.0
    name: str = "camera_0"
    pace: bool | None = None  # sleep to fps between frames; None: only for files (a device paces itself)


class OpenCVCamera:
    """A V4L2/UVC camera (or a video file) through `opencv-python-headless`."""

    def __init__(self, config: OpenCVConfig | None = None):
        self.config = config or OpenCVConfig()
        c = self.config
        self.name, self.width, self.height, self.fps = c.name, c.width, c.height, c.fps
        self._cap = None
        self._seq = 0
        self._next_t = 0.0

    def connect(self) -> None:
        cv2 = require_package("cv2", "record", "The OpenCV camera")
        c = self.config
        cap = cv2.VideoCapture(c.source)
        if not cap.isOpened():
            raise CameraError(
                f"camera {c.name}: cannot open {c.source!r} with OpenCV; check that the device exists "
                "(ls /dev/video*), that you may read it (group 'video'), and that no other program holds it"
            )
        if self._is_device():
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, c.width)
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, c.height)
            cap.set(cv2.CAP_PROP_FPS, c.fps)
        ok, bgr = cap.read()
        if not ok or bgr is None:
            cap.release()
            raise CameraError(f"camera {c.name}: {c.source!r} opened but delivered no frame")
        if bgr.shape[:2] != (c.height, c.width):
            cap.release()
            raise CameraError(
                f"camera {c.name}: {c.source!r} delivers {bgr.shape[1]}x{bgr.shape[0]}, "
                f"the config asks for {c.width}x{c.height}; set width/height to what the camera supports"
            )
        self._cap = cap
        self._first = (time.monotonic(), bgr)
        self._next_t = time.monotonic()

    def _is_device(self) -> bool:
        s = self.config.source
        return isinstance(s, int) or str(s).startswith("/dev/video")

    def read(self, timeout_s: float = 1.0) -> Frame:
        import cv2

        if self._cap is None:
            raise CameraError(f"camera {self.name}: not connected")
        if self._first is not None:
            t, bgr = self._first
            self._first = None
        else:
            pace = self.config.pace if self.config.pace is not None else not self._is_device()
            if pace:
                self._next_t += 1.0 / self.fps
                delay = self._next_t - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                else:
                    self._next_t = time.monotonic()
            ok, bgr = self._cap.read()
            t = time.monotonic()
            if not ok or bgr is None:
                raise CameraError(f"camera {self.name}: {self.config.source!r} stopped delivering frames")
        self._seq += 1
        return Frame(t, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), self._seq)

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None


# -- Intel RealSense (extra `realsense`; untested without a device) ------------------------------


@dataclass
class RealSenseConfig:
    serial: str | None = None  # None: the only connected RealSense
    width: int = 640
    height: int = 480
    fps: float = 30.0  # RealSense colour modes: 6, 15, 30, 60 fps
    name: str = "camera_0"


class RealSenseCamera:
    """The colour stream of an Intel RealSense (the paper used an L515) through `pyrealsense2`."""

    def __init__(self, config: RealSenseConfig | None = None, rs_module=None):
        self.config = config or RealSenseConfig()
        c = self.config
        self.name, self.width, self.height, self.fps = c.name, c.width, c.height, c.fps
        self._rs = rs_module  # injectable for tests; otherwise pyrealsense2
        self._pipe = None
        self._last_number: int | None = None
        self.dropped = 0  # frames the device numbered but never delivered

    def connect(self) -> None:
        rs = self._rs or require_package("pyrealsense2", "realsense", "The RealSense camera")
        self._rs = rs
        c = self.config
        serials = [d.get_info(rs.camera_info.serial_number) for d in rs.context().query_devices()]
        if not serials:
            raise CameraError(
                f"camera {c.name}: no Intel RealSense found; plug it into a USB 3 port and check `rs-enumerate-devices`"
            )
        if c.serial is not None and c.serial not in serials:
            raise CameraError(f"camera {c.name}: no RealSense with serial {c.serial} (found {', '.join(serials)})")
        if c.serial is None and len(serials) > 1:
            raise CameraError(f"camera {c.name}: several RealSense cameras ({', '.join(serials)}); set serial")
        cfg = rs.config()
        cfg.enable_device(c.serial or serials[0])
        cfg.enable_stream(rs.stream.color, c.width, c.height, rs.format.rgb8, int(c.fps))
        pipe = rs.pipeline()
        try:
            pipe.start(cfg)
        except RuntimeError as exc:
            raise CameraError(
                f"camera {c.name}: RealSense {c.serial or serials[0]} refused colour {c.width}x{c.height} "
                f"at {c.fps:g} fps ({exc}); choose a mode the camera lists in `rs-enumerate-devices`"
            ) from exc
        self._pipe = pipe

    def read(self, timeout_s: float = 1.0) -> Frame:
        if self._pipe is None:
            raise CameraError(f"camera {self.name}: not connected")
        try:
            frames = self._pipe.wait_for_frames(int(timeout_s * 1000))
        except RuntimeError as exc:
            raise CameraError(f"camera {self.name}: no RealSense frame within {timeout_s:g} s ({exc})") from exc
        t = time.monotonic()
        color = frames.get_color_frame()
        number = int(color.get_frame_number())
        if self._last_number is not None and number > self._last_number + 1:
            self.dropped += number - self._last_number - 1
        self._last_number = number
        rgb = np.array(color.get_data(), dtype=np.uint8, copy=True).reshape(self.height, self.width, 3)
        return Frame(t, rgb, number)

    def close(self) -> None:
        if self._pipe is not None:
            self._pipe.stop()
            self._pipe = None


# -- MuJoCo offscreen ---------------------------------------------------------------------------------


def ensure_headless_gl() -> None:
    """Pick EGL for MuJoCo before it is imported (it reads MUJOCO_GL once, at import)."""
    if "mujoco" not in sys.modules:
        os.environ.setdefault("MUJOCO_GL", "egl")
        return
    import mujoco

    backend = getattr(mujoco, "GLContext", None)
    mod = getattr(backend, "__module__", "") or ""
    if "glfw" in mod and not os.environ.get("DISPLAY"):
        raise CameraError(
            "MuJoCo was imported with its GLFW backend and there is no display; set MUJOCO_GL=egl "
            "(or osmesa) in the environment before anything imports mujoco"
        )


class MujocoCamera:
    """Renders a camera of a MuJoCo model offscreen at `fps`.

    `lock` guards `data` against the thread that steps the world: the scene is copied
    under it (`update_scene`), the pixels are rendered after it is released. Call
    connect() and read() from one thread (the GL context belongs to it; the streamer does).
    """

    def __init__(
        self,
        model,
        data,
        lock: threading.Lock | threading.RLock,
        camera: str | int = -1,
        width: int = 640,
        height: int = 480,
        fps: float = 30.0,
        name: str = "camera_0",
    ):
        self.model, self.data, self.lock = model, data, lock
        self.camera = camera
        self.name, self.width, self.height, self.fps = name, width, height, fps
        self._renderer = None
        self._seq = 0
        self._next_t = 0.0

    def connect(self) -> None:
        ensure_headless_gl()
        import mujoco

        try:
            r = mujoco.Renderer(self.model, self.height, self.width)
        except Exception as exc:
            raise CameraError(
                f"camera {self.name}: MuJoCo cannot render offscreen with MUJOCO_GL="
                f"{os.environ.get('MUJOCO_GL', '')!r}: {exc}. Install EGL ({GL_PACKAGES}: "
                f"sudo apt-get install {GL_PACKAGES}) or OSMesa (libosmesa6, then MUJOCO_GL=osmesa); "
                "`python -m glovity.record.gl` checks"
            ) from exc
        self._renderer = r
        probe = self._render()[1]
        if int(probe.max()) == int(probe.min()):
            self.close()
            raise CameraError(
                f"camera {self.name}: the rendered frame is one flat colour ({int(probe.min())}): the GL "
                f"backend {os.environ.get('MUJOCO_GL', '')!r} renders nothing, or camera {self.camera!r} sees "
                "nothing; refusing to record blank frames"
            )
        self._next_t = time.monotonic()

    def _render(self) -> tuple[float, np.ndarray]:
        with self.lock:
            self._renderer.update_scene(self.data, camera=self.camera)
            t = time.monotonic()
        return t, self._renderer.render()

    def read(self, timeout_s: float = 1.0) -> Frame:
        if self._renderer is None:
            raise CameraError(f"camera {self.name}: not connected")
        self._next_t += 1.0 / self.fps
        delay = self._next_t - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        elif delay < -1.0 / self.fps:
            self._next_t = time.monotonic()  # rendering fell behind: do not burst
        t, rgb = self._render()
        self._seq += 1
        return Frame(t, rgb, self._seq)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


# -- the world twin's camera (a renderer process writing a shared-memory ring) -------------------------


@dataclass
class TwinCameraConfig:
    shm: str = ""  # the ring's name: channels.camera["shm"] of the twin world's start-up line
    width: int = 640
    height: int = 480
    fps: float = 30.0  # must be the ring's configured rate (the renderer's --camera-fps)
    name: str = "camera_0"
    first_frame_timeout_s: float = 30.0  # the renderer's first frame after connect


class TwinCamera:
    """Frames the twin's renderer process (world/camera.py) publishes in a `FrameRing`.

    `read()` returns the next frame in order (`seq` = the renderer's frame number + 1); when this reader
    fell more than a ring behind, it jumps to the newest and the gap in `seq` counts the lost frames.
    `t_s` is the twin's time.monotonic() when the rendered state was taken (the "exposure")."""

    def __init__(self, config: TwinCameraConfig | None = None):
        self.config = config or TwinCameraConfig()
        c = self.config
        self.name, self.width, self.height, self.fps = c.name, c.width, c.height, c.fps
        self.ring = None
        self._next = 0
        self.torn = 0  # reads rejected by the seqlock (retried)

    def connect(self) -> None:
        from glovity.record.ring import FrameRing, RingError

        c = self.config
        try:
            ring = FrameRing.attach(c.shm)
        except RingError as exc:
            raise CameraError(f"camera {c.name}: {exc}") from None
        if (ring.width, ring.height) != (c.width, c.height) or abs(ring.fps - c.fps) > 1e-6:
            ring.close()
            raise CameraError(
                f"camera {c.name}: the twin renders {ring.width}x{ring.height} at {ring.fps:g} fps, the config asks "
                f"for {c.width}x{c.height} at {c.fps:g} fps; set camera.width/height/fps to the twin's"
            )
        self.ring = ring
        deadline = time.monotonic() + c.first_frame_timeout_s
        while ring.newest < 0:
            if time.monotonic() > deadline:
                self.close()
                raise CameraError(
                    f"camera {c.name}: the twin's renderer published no frame within {c.first_frame_timeout_s:g} s"
                )
            time.sleep(0.01)
        probe = self.read(timeout_s=5.0)
        if int(probe.rgb.max()) == int(probe.rgb.min()):
            self.close()
            raise CameraError(f"camera {c.name}: the twin's frame is one flat colour; refusing to record blank frames")
        self._next = probe.seq - 1  # the probe is delivered again by the first read()

    def read(self, timeout_s: float = 1.0, out: np.ndarray | None = None) -> Frame:
        from glovity.record.ring import TornRead

        ring = self.ring
        if ring is None:
            raise CameraError(f"camera {self.name}: not connected")
        deadline = time.monotonic() + timeout_s
        poll = min(0.002, 0.1 / self.fps)
        while True:
            newest = ring.newest
            if newest >= self._next:
                n = self._next if newest - self._next < ring.slots - 1 else newest  # fell a ring behind: skip
                try:
                    f = ring.read(n, out)
                except TornRead:
                    self.torn += 1
                    self._next = max(self._next, ring.newest - ring.slots + 2)
                    continue
                self._next = n + 1
                return Frame(f.wall_s, f.rgb, n + 1)
            if time.monotonic() > deadline:
                raise CameraError(
                    f"camera {self.name}: no frame from the twin's renderer within {timeout_s:g} s "
                    f"(renderer pid {ring.producer_pid}; is `glovity twin world` still running?)"
                )
            time.sleep(poll)

    def close(self) -> None:
        if self.ring is not None:
            self.ring.close()
            self.ring = None


# -- a camera from a small picklable spec (a rig config's [camera], the image writer process) ----------

CAMERA_KINDS = ("opencv", "realsense", "twin")


def camera_from_spec(spec: dict) -> Camera:
    """{"kind": "twin"|"opencv"|"realsense", ...that config's fields} -> the camera (not connected)."""
    spec = dict(spec)
    kind = spec.pop("kind", None)
    cls = {"twin": (TwinCamera, TwinCameraConfig), "opencv": (OpenCVCamera, OpenCVConfig)}.get(kind)
    if kind == "realsense":
        cls = (RealSenseCamera, RealSenseConfig)
    if cls is None:
        raise CameraError(f"camera kind {kind!r}: must be one of {', '.join(CAMERA_KINDS)}")
    return cls[0](cls[1](**spec))


# -- running a camera into the recorder ------------------------------------------------------------------


class CameraStreamer:
    """One camera on its own thread: connect, then read and append every frame to `stream`."""

    def __init__(self, camera: Camera, stream=None, on_frame=None):
        self.camera = camera
        self.stream = stream
        self.on_frame = on_frame
        self.frames = 0
        self.error: BaseException | None = None
        self._stop = threading.Event()
        self._ready = threading.Event()
        self._thread: threading.Thread | None = None
        self._last_seq: int | None = None

    def start(self, timeout_s: float = 20.0) -> CameraStreamer:
        self._thread = threading.Thread(target=self._run, name=f"camera-{self.camera.name}", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout_s):
            self.stop()
            raise CameraError(f"camera {self.camera.name}: no frame within {timeout_s:g} s of starting")
        if self.error is not None:
            err = self.error
            self.stop()
            raise err
        return self

    def _run(self) -> None:
        try:
            self.camera.connect()
        except BaseException as exc:
            self.error = exc
            self._ready.set()
            return
        self._ready.set()
        try:
            while not self._stop.is_set():
                f = self.camera.read()
                if self._last_seq is not None and f.seq > self._last_seq + 1 and self.stream is not None:
                    self.stream.note_dropped(f.seq - self._last_seq - 1)
                self._last_seq = f.seq
                self.frames += 1
                if self.stream is not None:
                    self.stream.append(f.t_s, f.rgb)
                if self.on_frame is not None:
                    self.on_frame(f)
        except BaseException as exc:  # a camera that stops: the recording's stale gate shows it
            self.error = exc
            log.error("camera %s stopped: %s", self.camera.name, exc)
        finally:
            self.camera.close()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None

    def __enter__(self) -> CameraStreamer:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
