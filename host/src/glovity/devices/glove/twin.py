"""Glove twin: the real firmware main loop (glovefw.app.App) on emulated sensors.

The firmware package in firmware/glovefw runs unchanged on CPython: its I2C
buses, Hall ADC and ERM PWMs are the fakes of firmware/glovefw_sim, fed by a
hand-motion model (true joint angles and wrist motion -> each JY61P's raw
accelerometer and gyro words, magnet distance -> Hall microvolts). Its link
writes frames to, and reads commands from, a pseudo-terminal, so GloveLink
(or mpremote-free tools) open the twin exactly as they open /dev/ttyACM0.

    with GloveTwin(motion="pinch", loop_hz=200) as twin:
        link = GloveLink(GloveLinkConfig(port=twin.path))

Faults (the shared twin model, devices/twinport.py): `use_stable_path()` before
start, then `unplug()` / `replug()` (the glove comes back rebooted: a fresh
firmware boot on the same path), `stall(True)` (the glove stops sending while
its loop runs), `inject_garbage(n)`; `set_imu_fault()` for one IMU.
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

from glovity.config import check_number
from glovity.devices.twinport import Twin
from glovity.errors import ConfigError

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
    """Link tx: frames go to the pty master (dropped, like USB, when nobody reads, and while stalled)."""

    def __init__(self, port):
        self.port = port
        self.stalled = False

    def write(self, mv) -> int:
        if self.stalled:
            return len(mv)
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
        if isinstance(loop_hz, bool) or not isinstance(loop_hz, (int, float)):
            raise ConfigError(f"glove twin loop_hz: expected a number, got {loop_hz!r}")
        check_number(loop_hz, "glove twin loop_hz", 10, 200, "Hz")
        if loop_hz != int(loop_hz):
            raise ConfigError(f"glove twin loop_hz: {loop_hz!r} is not a whole number of Hz (allowed: 10..200 Hz)")
        if isinstance(motion, str):
            names = _motion_names()
            if motion not in names:
                raise ConfigError(f"glove twin motion: {motion!r} is not one of {', '.join(names)}")
        elif not callable(motion):
            raise ConfigError(f"glove twin motion: expected a motion name or a callable, got {motion!r}")
        unknown = [n for n in missing_imus if n not in IMU_NAMES]
        if unknown:
            raise ConfigError(f"glove twin missing_imus: {unknown[0]!r} is not one of {', '.join(IMU_NAMES)}")
        self.motion = motion
        self.loop_hz = int(loop_hz)
        self.seed = seed
        self.noise = noise
        self.missing_imus = tuple(missing_imus)
        self.config_path = config_path
        self.rig = None
        self._tmp: tempfile.TemporaryDirectory | None = None
        self._fw_thread: threading.Thread | None = None
        self._tx: _PtyTx | None = None
        self._cfg_path: str | None = None
        self.boots = 0  # firmware boots: 1 after start(), +1 per replug()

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
        self.port.open()
        self._point_link()
        if self.config_path is None:
            self._tmp = tempfile.TemporaryDirectory(prefix="glovity-glove-twin-")
            self._cfg_path = os.path.join(self._tmp.name, "config.json")
        else:
            self._cfg_path = self.config_path
        self._boot()
        return self.path

    def _boot(self) -> None:
        """Power on: the firmware loads its saved config and boots (as main.py does on the glove)."""
        from glovefw.config import Config
        from glovefw.link import Link
        from glovefw_sim.rig import Rig

        cfg = Config(self._cfg_path)
        cfg.load()
        cfg.data["loop_hz"] = self.loop_hz
        stalled = self._tx.stalled if self._tx is not None else False
        self._tx = _PtyTx(self.port)
        self._tx.stalled = stalled
        link = Link(self._tx, _PtyRx(self.port))
        motion = self.motion
        if self.rig is not None:  # a reboot keeps the hand where it is
            motion = self.rig.model.motion
        self.rig = Rig(
            link,
            motion=motion,
            seed=self.seed,
            noise=self.noise,
            cfg=cfg,
            collect=False,
            missing=self.missing_imus,
        )
        self.boots += 1
        self._stop.clear()
        self._fw_thread = threading.Thread(target=self._firmware, name="twin-glove-firmware", daemon=True)
        self._fw_thread.start()

    def _halt(self) -> None:
        if self.rig is not None:
            self.rig.app.stop = True
        if self._fw_thread is not None:
            self._fw_thread.join(timeout=2.0)
            self._fw_thread = None

    def on_replug(self) -> None:
        """A glove plugged back in has rebooted: its firmware starts again (sequence numbers from 0)."""
        self._stop.set()
        self._halt()
        self._boot()

    def stall(self, on: bool = True) -> None:
        """The glove stops sending (its loop keeps running) until stall(False)."""
        if self._tx is not None:
            self._tx.stalled = bool(on)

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
        self._halt()
        self.port.close()
        if self._link_path is not None:
            for path in (self._link_path, self._link_path + ".new"):
                try:
                    os.unlink(path)
                except OSError:
                    pass
            if self._link_dir is not None:
                try:
                    os.rmdir(self._link_dir)
                except OSError:
                    pass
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
        self._need().imus[IMU_NAMES.index(name)].fail = fault

    def hold_calibration_pose(self, step: str, ramp_s: float = 0.3) -> None:
        """The scripted user of `glovity glove calibrate --twin`: hold the pose a calibration step asks for."""
        if step not in CALIBRATION_POSES:
            raise ValueError(f"unknown calibration step {step!r}; steps are {', '.join(CALIBRATION_POSES)}")
        self.set_pose(ramp_s, **CALIBRATION_POSES[step])


def _motion_names() -> list[str]:
    """The scripted motions of the hand model (glovefw_sim.handmodel.MOTIONS)."""
    _import_firmware()
    from glovefw_sim.handmodel import MOTIONS

    return sorted(MOTIONS)


IMU_NAMES = ("hand", "thumb", "index", "middle", "ring", "little")

# What the twin's hand does for each step of the retargeting calibration (paths.retarget
# CALIBRATION_STEPS): true joint angles in degrees, pinch as the magnet distance in mm.
CALIBRATION_POSES = {
    "open": dict(bends_deg=[5.0] * 4, thumb_bend_deg=5.0, thumb_rot_deg=5.0, pinch_mm=40.0),
    "fist": dict(bends_deg=[90.0] * 4, thumb_bend_deg=10.0, thumb_rot_deg=5.0, pinch_mm=40.0),
    "thumb_flexed": dict(bends_deg=[5.0] * 4, thumb_bend_deg=55.0, thumb_rot_deg=10.0, pinch_mm=40.0),
    "thumb_opposed": dict(bends_deg=[5.0] * 4, thumb_bend_deg=20.0, thumb_rot_deg=60.0, pinch_mm=40.0),
    "pinch": dict(bends_deg=[45.0, 5.0, 5.0, 5.0], thumb_bend_deg=35.0, thumb_rot_deg=40.0, pinch_mm=0.0),
}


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
