"""The twin's camera: a renderer process of its own, rendering the world's cameras into shared memory.

    python -m glovity.world.camera '{"world_sock": ".../world.sock", "task": "page-flip", "seed": 2,
                                     "cameras": ["scene"], "width": 640, "height": 480, "fps": 30}'

It builds its own copy of the world's model (`build_mjcf(WorldConfig(task, seed))`: the same MJCF
as the twin's), subscribes to the world channel's `qpos` at `fps` and, for every state received,
sets qpos, runs the kinematics and renders each camera into its `FrameRing` (record/ring.py; the
frame's `wall_s` is the twin's time.monotonic() when the state was taken, `time_s` the simulated
time). When rendering is slower than `fps` it renders the newest state each time (no backlog):
the achieved rate is measured and published in the ring header and in `WorldTwinHost.status()`.

Render quality "fast" (the default): no multisampling, shadows or reflections. Measured with
Mesa's software renderer (llvmpipe) on this 2-core machine, one 640x480 `scene` frame costs about
17 ms of process CPU this way against about 140 ms with MuJoCo's defaults (4x MSAA, shadows,
reflections), which cannot reach even 10 fps here.

Start-up: it prints one JSON line `{"camera": {"renderer_pid", "quality", "cameras": {name: ring
info}}}` after rendering a probe frame of each camera, or exits 3 with one line on stderr naming
what is missing (no EGL/OSMesa: the Debian packages; a flat probe frame: never blank frames). It
exits when its stdin closes (the twin process is gone) or on SIGTERM, and unlinks its rings.
"""

from __future__ import annotations

import ctypes
import json
import logging
import os
import signal
import socket
import sys
import threading
import time
from dataclasses import asdict, dataclass, field

import numpy as np

log = logging.getLogger(__name__)

CAMERAS = ("scene", "top", "wrist")
QUALITIES = ("fast", "default")


@dataclass
class RendererConfig:
    world_sock: str = ""
    task: str = "page-flip"
    seed: int = 0
    cameras: list[str] = field(default_factory=lambda: ["scene"])
    width: int = 640
    height: int = 480
    fps: float = 30.0
    slots: int = 0  # frames per ring; 0: one second's worth (at least 8)
    quality: str = "fast"

    def validate(self) -> None:
        from glovity.errors import ConfigError

        if not self.cameras or any(c not in CAMERAS for c in self.cameras):
            raise ConfigError(f"camera: {','.join(self.cameras)!r}: each of {', '.join(CAMERAS)}, comma-separated")
        if len(set(self.cameras)) != len(self.cameras):
            raise ConfigError(f"camera: {','.join(self.cameras)!r} names a camera twice")
        if not 1.0 <= self.fps <= 60.0:
            raise ConfigError(f"camera_fps: must be 1..60, got {self.fps}")
        if not (16 <= self.width <= 1920 and 16 <= self.height <= 1080):
            raise ConfigError(f"camera size: {self.width}x{self.height} out of 16x16..1920x1080")
        if self.quality not in QUALITIES:
            raise ConfigError(f"camera quality: must be one of {', '.join(QUALITIES)}, got {self.quality!r}")

    @property
    def n_slots(self) -> int:
        return self.slots or max(8, int(round(self.fps)))


def _die_with_parent() -> None:  # pragma: no cover - runs in the child between fork and exec
    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


class _Subscription(threading.Thread):
    """The world channel's qpos stream; the newest state in `latest`, `fresh` set on each."""

    def __init__(self, path: str, rate_hz: float) -> None:
        super().__init__(name="camera-world-sub", daemon=True)
        self.path, self.rate_hz = path, rate_hz
        self.latest: dict | None = None
        self.fresh = threading.Event()
        self.closed = threading.Event()
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.sock.settimeout(5.0)
        self.sock.connect(path)
        msg = {"subscribe": "state", "rate_hz": rate_hz, "fields": ["qpos"]}
        self.sock.sendall((json.dumps(msg) + "\n").encode())

    def run(self) -> None:
        buf = b""
        try:
            while True:
                try:
                    chunk = self.sock.recv(1 << 16)
                except TimeoutError:
                    continue
                if not chunk:
                    return
                buf += chunk
                if b"\n" not in buf:
                    continue
                *lines, buf = buf.split(b"\n")
                st = json.loads(lines[-1])
                if not st.get("ok", True):
                    log.error("camera renderer: the world channel refused the subscription: %s", st.get("error"))
                    return
                self.latest = st
                self.fresh.set()
        except OSError:
            return
        finally:
            self.closed.set()
            self.fresh.set()


def _gl_error(exc: BaseException) -> str:
    from glovity.record.cameras import GL_PACKAGES

    return (
        f"camera renderer: MuJoCo cannot render offscreen with MUJOCO_GL={os.environ.get('MUJOCO_GL', '')!r}: "
        f"{exc}. Install EGL (sudo apt-get install {GL_PACKAGES}) or OSMesa (sudo apt-get install libosmesa6, "
        "then MUJOCO_GL=osmesa); `python -m glovity.record.gl` checks"
    )


class Renderer:
    """The render loop (one thread: the GL context belongs to it)."""

    def __init__(self, config: RendererConfig) -> None:
        config.validate()
        self.config = config
        self.rings: dict = {}
        self.frames = 0
        self._stop = threading.Event()

    def setup(self) -> dict:
        os.environ.setdefault("MUJOCO_GL", "egl")
        try:
            import mujoco
        except Exception as exc:  # noqa: BLE001 - MuJoCo refuses a MUJOCO_GL it cannot load at import
            raise SystemExit(_gl_error(exc)) from None

        from glovity.record.ring import FrameRing
        from glovity.world.model import WorldConfig, build_mjcf

        c = self.config
        m = mujoco.MjModel.from_xml_string(build_mjcf(WorldConfig(task=c.task, seed=c.seed)))
        if c.quality == "fast":
            m.vis.quality.offsamples = 0  # no multisampling: the largest cost under a software renderer
        self.mj, self.model, self.data = mujoco, m, mujoco.MjData(m)
        mujoco.mj_forward(m, self.data)
        try:
            self.renderer = mujoco.Renderer(m, c.height, c.width)
        except Exception as exc:  # noqa: BLE001 - any GL failure is reported the same way
            raise SystemExit(_gl_error(exc)) from None
        for cam in c.cameras:
            rgb = self._render(cam)
            if int(rgb.max()) == int(rgb.min()):
                raise SystemExit(
                    f"camera renderer: the probe frame of camera {cam!r} is one flat colour ({int(rgb.min())}): the "
                    f"GL backend {os.environ.get('MUJOCO_GL', '')!r} renders nothing; refusing to publish blank frames"
                )
        for cam in c.cameras:
            self.rings[cam] = FrameRing.create(c.n_slots, c.height, c.width, c.fps)
        return {
            "renderer_pid": os.getpid(),
            "quality": c.quality,
            "cameras": {cam: {**r.info(), "camera": cam} for cam, r in self.rings.items()},
        }

    def _render(self, cam: str) -> np.ndarray:
        mj = self.mj
        self.renderer.update_scene(self.data, camera=cam)
        if self.config.quality == "fast":
            self.renderer.scene.flags[mj.mjtRndFlag.mjRND_SHADOW] = 0
            self.renderer.scene.flags[mj.mjtRndFlag.mjRND_REFLECTION] = 0
        return self.renderer.render()

    def run(self, sub: _Subscription) -> None:
        mj, m, d = self.mj, self.model, self.data
        period = 1.0 / self.config.fps
        t_win, n_win, last_log = time.monotonic(), 0, time.monotonic()
        last_wall = None
        while not self._stop.is_set():
            if not sub.fresh.wait(1.0):
                continue
            sub.fresh.clear()
            if sub.closed.is_set() and sub.latest is None:
                return
            st = sub.latest
            if sub.closed.is_set() and st is not None and st.get("wall_s") == last_wall:
                return  # the world is gone: no new scene will come
            if st is None or st.get("wall_s") == last_wall:
                continue
            last_wall = st["wall_s"]
            d.qpos[:] = st["qpos"]
            mj.mj_kinematics(m, d)
            mj.mj_camlight(m, d)
            for cam, ring in self.rings.items():
                ring.write(self._render(cam), float(st["wall_s"]), float(st["time_s"]))
            self.frames += 1
            n_win += 1
            now = time.monotonic()
            if now - t_win >= 1.0:
                fps = n_win / (now - t_win)
                for ring in self.rings.values():
                    ring.set_achieved_fps(fps)
                if fps < 0.9 * self.config.fps and now - last_log > 10.0:
                    log.warning(
                        "camera renderer: %.1f fps achieved, %.0f configured (rendering takes longer than %.0f ms)",
                        fps,
                        self.config.fps,
                        period * 1000,
                    )
                    last_log = now
                t_win, n_win = now, 0

    def stop(self) -> None:
        self._stop.set()

    def close(self) -> None:
        for ring in self.rings.values():
            ring.close()
        self.rings.clear()
        r = getattr(self, "renderer", None)
        if r is not None:
            r.close()


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.WARNING, format="%(message)s")
    argv = sys.argv[1:] if argv is None else argv
    cfg = RendererConfig(**json.loads(argv[0]))
    # Not at the realtime twin's SCHED_RR it inherits: a frame late by a render is a dropped camera frame,
    # counted; a twin device's reply late by one is a control path's latency
    from glovity import priority

    priority.background(0, "camera renderer")
    r = Renderer(cfg)
    try:
        try:
            info = r.setup()
        except SystemExit as exc:
            print(str(exc), file=sys.stderr, flush=True)
            return 3
        try:
            sub = _Subscription(cfg.world_sock, cfg.fps)
        except OSError as exc:
            print(f"camera renderer: cannot subscribe to the world channel {cfg.world_sock}: {exc}", file=sys.stderr)
            return 3
        sub.start()
        signal.signal(signal.SIGTERM, lambda *_: r.stop())

        def watch_stdin() -> None:  # the twin process holds our stdin: its end is ours
            try:
                while sys.stdin.read(1):
                    pass
            except (OSError, ValueError):
                pass
            r.stop()

        threading.Thread(target=watch_stdin, daemon=True).start()
        print(json.dumps({"camera": info}), flush=True)
        r.run(sub)
        return 0
    finally:
        r.close()


def spawn(config: RendererConfig, timeout_s: float = 60.0):
    """Start the renderer process; returns (Popen, info) after its start-up line, or raises DeviceError
    with the renderer's own one-line reason (a missing GL stack is named there)."""
    import select
    import subprocess
    import tempfile

    from glovity.errors import DeviceError

    config.validate()
    err = tempfile.TemporaryFile()
    proc = subprocess.Popen(
        [sys.executable, "-m", "glovity.world.camera", json.dumps(asdict(config))],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=err,
        text=True,
        env={**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "PYTHONUNBUFFERED": "1"},
        preexec_fn=_die_with_parent,
    )
    deadline = time.monotonic() + timeout_s
    line = ""
    while time.monotonic() < deadline:
        r, _, _ = select.select([proc.stdout], [], [], 0.2)
        if r:
            line = proc.stdout.readline()
            break
        if proc.poll() is not None:
            break

    def tail() -> str:
        err.seek(0)
        return err.read().decode("utf-8", "replace").strip()[-800:]

    if not line.strip().startswith("{"):
        if proc.poll() is None:
            proc.kill()
        proc.wait(10)
        raise DeviceError(tail() or f"camera renderer did not start within {timeout_s:g} s")
    info = json.loads(line)["camera"]
    proc._glovity_stderr = err  # kept open with the process (a pipe nobody reads would fill)
    return proc, info


if __name__ == "__main__":
    raise SystemExit(main())
