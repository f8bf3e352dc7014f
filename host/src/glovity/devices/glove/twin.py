"""Glove twin: the real firmware main loop (glovefw.app.App) on emulated sensors.

The firmware package in firmware/glovefw runs unchanged on CPython: its I2C
buses, Hall ADC and ERM PWMs are the fakes of firmware/glovefw_sim, fed by a
hand-motion model (true joint angles and wrist motion -> each JY61P's raw
accelerometer and gyro words, magnet distance -> Hall microvolts). Its link
writes frames to, and reads commands from, a pseudo-terminal, so GloveLink
(or mpremote-free tools) open the twin exactly as they open /dev/ttyACM0.

    with GloveTwin(motion="pinch", loop_hz=200) as twin:
        link = GloveLink(GloveLinkConfig(port=twin.path))
"""

from __future__ import annotations

import errno
import logging
import os
import sys
import tempfile
import threading
from pathlib import Path
from collections.abc import Callable

from glovity.devices.twinport import Twin

log = logging.getLogger(__name__)

_FIRMWARE_DIR = Path(__file__).resolve().parents[5] / "firmware"


def _import_firmware():
    """Put firmware/ on sys.path (the twin imports glovefw and glovefw_sim from the checkout)."""
    if not (_FIRMWARE_DIR / "glovefw" / "app.py").exists():
        raise ImportError(
            f"the glove twin needs the firmware sources at {_FIRMWARE_DIR}; run it from a Glovity checkout "
            "(pip install -e host)"
        )
    if str(_FIRMWARE_DIR) not in sys.path:
        sys.path.insert(0, str(_FIRMWARE_DIR))


class _PtyTx:
    """Link tx: frames go to the pty master (dropped, like USB, when nobody reads)."""

    def __init__(self, port):
        self.port = port

    def write(self, mv) -> int:
        return self.port.write(mv)


class _PtyRx:
    """Link rx: read_byte() from the pty master, -1 when nothing is waiting."""

    def __init__(self, port):
        self.port = port
        self._buf = b""
        self._i = 0

    def read_byte(self) -> int:
        if self._i >= len(self._buf):
            try:
                self._buf = os.read(self.port.fileno(), 4096)
            except (BlockingIOError, InterruptedError):
                self._buf = b""
            except OSError as exc:
                if exc.errno not in (errno.EIO, errno.EAGAIN, errno.EBADF):
                    raise
                self._buf = b""
            self._i = 0
            if not self._buf:
                return -1
        b = self._buf[self._i]
        self._i += 1
        return b


class _Hold:
    """A motion that moves to one pose and holds it (set_pose / hold_pinch).

    The hand goes there smoothly (smoothstep over `ramp_s` seconds from the pose
    at `t0_s`): IMUs sense motion through angular rate, and a pose that jumps
    has none, so a gyro-only quantity (thumb rotation with a flat hand) could
    never follow a jump. Fields not given go to the model's rest values.
    """

    _FIELDS = ("roll_deg", "pitch_deg", "yaw_deg", "wrist", "bends_deg", "thumb_bend_deg", "thumb_rot_deg", "pinch_mm")

    def __init__(self, start, t0_s: float, ramp_s: float, **pose):
        from glovefw_sim.handmodel import Pose

        self.start = Pose()
        self.start.copy_from(start)
        self.target = Pose()
        for k, v in pose.items():
            if k not in self._FIELDS:
                raise ValueError(f"unknown pose field {k!r}; choose from {', '.join(self._FIELDS)}")
            setattr(self.target, k, list(v) if isinstance(v, (list, tuple)) else float(v))
        self.t0_s = t0_s
        self.ramp_s = max(0.0, float(ramp_s))
        self.pose = pose

    def __call__(self, t, p):
        from glovefw_sim.handmodel import _smooth

        c = 1.0 if self.ramp_s <= 0 else _smooth((t - self.t0_s) / self.ramp_s)
        for k in self._FIELDS:
            a = getattr(self.start, k)
            b = getattr(self.target, k)
            if isinstance(b, list):
                setattr(p, k, [x + c * (y - x) for x, y in zip(a, b)])
            else:
                setattr(p, k, a + c * (b - a))


class GloveTwin(Twin):
    """The glove firmware on emulated hardware, served on a pty.

    motion: a scripted motion name (rest, slow_flexion, fast_flexion,
    hand_rotation, pinch, demo), or a callable f(t_s, pose) (e.g.
    glovefw_sim.handmodel.Trace(rows) to replay a recording).
    """

    device = "glove"

    def __init__(
        self,
        motion: str | Callable = "demo",
        loop_hz: int = 100,
        seed: int = 1,
        noise=None,
        missing_imus: tuple[str, ...] = (),
        config_path: str | None = None,
    ):
        super().__init__()
        if not 10 <= int(loop_hz) <= 200:
            raise ValueError(f"glove twin loop_hz must be 10..200, got {loop_hz}")
        self.motion = motion
        self.loop_hz = int(loop_hz)
        self.seed = seed
        self.noise = noise
        self.missing_imus = tuple(missing_imus)
        self.config_path = config_path
        self.rig = None
        self._tmp: tempfile.TemporaryDirectory | None = None
        self._fw_thread: threading.Thread | None = None

    def settings(self) -> dict:
        return {
            "loop_hz": self.loop_hz,
            "motion": self.motion if isinstance(self.motion, str) else getattr(self.motion, "__name__", "custom"),
            "firmware": "glovefw (real main loop on emulated sensors)",
        }

    # -- lifecycle ------------------------------------------------------------
    def start(self) -> str:
        if self._fw_thread is not None:
            return self.path
        _import_firmware()
        from glovefw.config import Config
        from glovefw.link import Link
        from glovefw_sim.rig import Rig

        self.port.open()
        if self.config_path is None:
            self._tmp = tempfile.TemporaryDirectory(prefix="glovity-glove-twin-")
            path = os.path.join(self._tmp.name, "config.json")
        else:
            path = self.config_path
        cfg = Config(path)
        cfg.load()
        cfg.data["loop_hz"] = self.loop_hz
        link = Link(_PtyTx(self.port), _PtyRx(self.port))
        self.rig = Rig(
            link,
            motion=self.motion,
            seed=self.seed,
            noise=self.noise,
            cfg=cfg,
            collect=False,
            missing=self.missing_imus,
        )
        self._stop.clear()
        self._fw_thread = threading.Thread(target=self._firmware, name="twin-glove-firmware", daemon=True)
        self._fw_thread.start()
        return self.path

    def _firmware(self) -> None:
        app = self.rig.app
        try:
            app.boot()
            app.run()
        except BaseException as exc:  # surfaced to serve_forever and tests
            if not self._stop.is_set():
                self.error = exc
                log.exception("glove twin firmware stopped")

    def stop(self) -> None:
        self._stop.set()
        if self.rig is not None:
            self.rig.app.stop = True
        if self._fw_thread is not None:
            self._fw_thread.join(timeout=2.0)
            self._fw_thread = None
        self.port.close()
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None

    @property
    def running(self) -> bool:
        """False once the firmware loop returned (e.g. after the REPL command)."""
        return self._fw_thread is not None and self._fw_thread.is_alive()

    # -- what tests look at -----------------------------------------------------
    def _need(self):
        if self.rig is None:
            raise RuntimeError("glove twin not started")
        return self.rig

    def erm_duty(self) -> list[float]:
        """Captured PWM duties 0..1 (thumb, index, middle, ring, little)."""
        return self._need().erm_duty()

    def true_pose(self) -> dict:
        """True joint angles of the hand model right now (degrees; pinch distance mm)."""
        rig = self._need()
        p = rig.model.pose
        return {
            "t_s": rig.t_s,
            "bend_deg": tuple(p.bends_deg),
            "thumb_bend_deg": p.thumb_bend_deg,
            "thumb_rot_deg": p.thumb_rot_deg,
            "pinch_mm": p.pinch_mm,
            "hall_uv": rig.model.true_hall_uv,
            "hand_rpy_deg": (p.roll_deg, p.pitch_deg, p.yaw_deg),
        }

    def set_motion(self, motion: str | Callable) -> None:
        """Switch the scripted motion (name or callable f(t_s, pose)) while running."""
        from glovefw_sim.handmodel import motion_by_name

        fn = motion_by_name(motion) if isinstance(motion, str) else motion
        self.motion = motion
        self._need().model.motion = fn

    def set_pose(self, ramp_s: float = 0.3, **pose) -> None:
        """Move to and hold a pose, e.g. set_pose(bends_deg=[30]*4, pinch_mm=5).

        The hand moves there smoothly in ramp_s seconds (0 = jump; a jump has no
        angular rate, so no gyro-based estimate can follow it).
        """
        rig = self._need()
        self.set_motion(_Hold(rig.model.pose, rig.t_s, ramp_s, **pose))

    def hold_pinch(self, closure: float, ramp_s: float = 0.3) -> None:
        """Scripted pinch: 0 = open hand (magnet 40 mm away), 1 = thumb and index touching."""
        c = min(1.0, max(0.0, float(closure)))
        self.set_pose(
            ramp_s,
            bends_deg=[10.0 + 35.0 * c, 5.0, 5.0, 5.0],
            thumb_bend_deg=10.0 + 25.0 * c,
            thumb_rot_deg=5.0 + 35.0 * c,
            pinch_mm=40.0 * (1.0 - c),
        )

    def set_imu_fault(self, name: str, fault: str | None) -> None:
        """Inject an IMU fault: "timeout", "nodev" or None (healthy)."""
        names = ("hand", "thumb", "index", "middle", "ring", "little")
        self._need().imus[names.index(name)].fail = fault


def load_trace(path: str):
    """A replayed hand motion from CSV rows: t_s, index, middle, ring, little, thumb_bend, thumb_rot,
    pinch_mm[, roll, pitch, yaw] (degrees, mm; '#' lines and a header row are skipped)."""
    import csv

    _import_firmware()
    from glovefw_sim.handmodel import Trace

    rows = []
    with open(path, newline="") as f:
        for n, row in enumerate(csv.reader(f), 1):
            if not row or row[0].lstrip().startswith("#"):
                continue
            try:
                vals = [float(x) for x in row]
            except ValueError:
                if not rows:
                    continue  # header
                raise ValueError(f"{path}:{n}: not a number in {row}") from None
            if len(vals) not in (8, 11):
                raise ValueError(f"{path}:{n}: expected 8 or 11 columns, got {len(vals)}")
            rows.append(vals)
    if not rows:
        raise ValueError(f"{path}: no trace rows")
    trace = Trace(rows)
    trace.__name__ = f"trace:{path}"
    return trace
