"""`Runtime`: the whole rig (or any subset of it) from one rig config; every thread and clock of the host.

    rt = Runtime(load_rig_config("configs/sim.toml"))   # no I/O
    rt.start()            # twins (if any), ports resolved and checked, devices opened, tare, paths started
    st = rt.status()      # a JSON-ready dict (schema: runtime/README.md, "Status")
    rt.engage_arm()       # the dashboard's re-engage key
    report = rt.stop()    # every path to its safe state, every device closed and read back -> StopReport

Threads (one I/O thread per device, the drivers' own; the paths run on them, event-driven):

| thread | owner | what runs on it |
|---|---|---|
| glove reader | GloveLink | the hand path (retarget, the RH56 write when the bus is idle) |
| rh56-bus | HandBus | RH56 writes and reads; the haptics path (force -> HAPTICS to the glove) |
| FT300 reader | FT300 | the arm's force stop (compensate, limit), then the wrench path (map, forearm sync write) |
| forearm keeper | Forearm | keep-alive status reads (Bus Watchdog fed), reconnect |
| tracker reader | the pose source | the arm path (clutch, step, IK, target to the UR driver) |
| UR supervisor (+ its servo process at 500 Hz) | URDriver | ur_rtde, the servo loop |
| hand, haptics, wrench, arm watchdogs | runtime/safety.Watchdog | each path's staleness check and safe action |

Start order: the twins, then every port resolved and checked (exists, not held by another program)
before any device is opened; then the sensors (glove, FT300, tracker), the tare, then the actuators
(RH56 bus ramping from the measured angles, forearm holding where it is, the UR driver holding the
arm's joints); then the paths. Any failure unwinds what was opened, safe, in the stop order.
Stop order (`safety.STOP_ORDER`): ERMs off (read back from the glove's STATE), the hand holds, servos
neutral and torque off (read back per servo), the arm held, servoStop and stopScript (read back);
then the drivers close and the twins stop.
"""

from __future__ import annotations

import dataclasses
import logging
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from glovity.errors import ConfigError, DeviceError, DeviceNotFound
from glovity.priority import restore, set_priority
from glovity.runtime.clock import now
from glovity.runtime.rig_config import RigConfig

log = logging.getLogger(__name__)

STATUS_SCHEMA = "glovity.teleop.status/1"
WORLD_NAMES = {"glove": "glove", "hand": "rh56", "ft300": "ft300", "forearm": "forearm"}
ROLES = {"glove": "glove", "hand": "rh56", "ft300": "ft300", "forearm": "forearm"}
DEVICE_NAMES = {
    "glove": "glove",
    "hand": "RH56 hand",
    "ft300": "Robotiq FT300",
    "forearm": "forearm (U2D2)",
}


@dataclass
class StopReport:
    """What stopping read back from the devices, and every step that failed (each names its device)."""

    erm_applied: tuple[float, ...] | None = None  # the glove's applied ERM duty (STATE) after all-off
    erm_checked: bool = False
    forearm: object = None  # devices.forearm.bus.SafeReadback: Torque Enable, position of every servo
    forearm_checked: bool = False
    arm_left_safe: bool | None = None  # URDriver.left_safe: the script stopped and the joints still
    arm_detail: str = ""
    arm_checked: bool = False
    hand_health: dict | None = None  # the RH56's health when its path stopped (the hand holds its command)
    hand_command: tuple[int, ...] | None = None
    devices: dict[str, dict] = field(default_factory=dict)  # health snapshots taken before closing
    twin_exit: int | None = None
    twin_stopped: dict | None = None  # the world twin's last line (physics, task, operator)
    problems: list[str] = field(default_factory=list)  # not left safe / a safe action failed

    @property
    def left_safe(self) -> bool:
        return not self.problems

    def as_dict(self) -> dict:
        return {
            "erm_applied": None if self.erm_applied is None else list(self.erm_applied),
            "erm_checked": self.erm_checked,
            "forearm": None if self.forearm is None else self.forearm.as_dict(),
            "forearm_checked": self.forearm_checked,
            "arm_left_safe": self.arm_left_safe,
            "arm_detail": self.arm_detail,
            "arm_checked": self.arm_checked,
            "hand_health": self.hand_health,
            "hand_command": None if self.hand_command is None else list(self.hand_command),
            "devices": self.devices,
            "twin_exit": self.twin_exit,
            "problems": list(self.problems),
            "left_safe": self.left_safe,
        }


def _vec(v, nd: int = 4):
    if v is None:
        return None
    return [None if x is None else round(float(x), nd) for x in np.asarray(v, dtype=float).reshape(-1)]


class Runtime:
    """See the module docstring."""

    def __init__(self, config: RigConfig) -> None:
        self.config = config
        self.paths = config.paths
        self.priority: dict | None = None  # what set_priority got at start (status()["priority"])
        self.twin = None  # WorldTwinProcess or DeviceTwins
        self.twin_info: dict = {}
        self.ports: dict[str, str] = {}
        self.glove = self.hand = self.hand_path = None
        self.ft = self.forearm = self.wrench_path = None
        self.tare = None
        self.tare_kind = "none"
        self.arm = self.tracker = self.arm_path = self.arm_teleop = None
        self.warnings: list[str] = []
        self.t_start_s: float | None = None
        self.report: StopReport | None = None
        self._opened: list = []  # (name, closer) in open order
        self._connected: set[str] = set()  # devices whose connect() succeeded (their safe state is read back)
        self._started = False
        self._loop_hz = 100

    # -- compatibility with the recorder's taps (record/taps.py: tap_rig) --------------------------
    @property
    def loop_hz(self) -> int:
        return self._loop_hz

    # -- start ------------------------------------------------------------------------------------
    # The GIL switch interval while the rig runs: about a dozen threads share one interpreter, and a thread
    # with a frame due waited up to CPython's 5 ms per busy thread for the GIL (measured on the world twin:
    # p99 arrival -> command bytes 23 ms on the glove path and 178 ms on the FT path at 5 ms, 6.4 and 5.3 ms
    # at 1 ms, with the host's CPU about the same).
    SWITCH_INTERVAL_S = 0.001

    def start(self) -> Runtime:
        self._switch_interval = sys.getswitchinterval()
        sys.setswitchinterval(min(self._switch_interval, self.SWITCH_INTERVAL_S))
        # [rig] priority, asked before the first thread starts: every thread of the rig (and the UR driver's
        # servo process) inherits it; the calling thread gets its own back at stop()
        self.priority = set_priority(self.config.rig.priority, "teleop runtime")
        try:
            self._start_twins()
            self._resolve_ports()
            self._open_sensors()
            self._open_actuators()
            self._start_paths()
        except BaseException:
            self.stop()
            raise
        self._started = True
        self.t_start_s = now()
        return self

    def __enter__(self) -> Runtime:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def _start_twins(self) -> None:
        c = self.config
        if c.twin is None:
            return
        if c.twin.kind == "world":
            from glovity.runtime.twins import WorldTwinProcess

            self.twin = WorldTwinProcess(c.twin, c.twin_devices(), camera=c.camera)
            self.twin_info = self.twin.start()
            self._loop_hz = c.twin.glove_loop_hz
        else:
            from glovity.runtime.twins import DeviceTwins

            fa = c.forearm.config.baud if c.forearm is not None else 1_000_000
            hid = c.hand.config.hand_id if c.hand is not None else 1
            self.twin = DeviceTwins(c.twin, c.twin_devices(), forearm_baud=fa, rh56_hand_id=hid)
            ports = self.twin.start()
            self.twin_info = {name: {"port": port} for name, port in ports.items()}
            self._loop_hz = c.twin.glove_loop_hz

    def _twin_port(self, section: str) -> str:
        name = WORLD_NAMES[section]
        entry = self.twin_info.get(name) or {}
        port = entry.get("port")
        if not port:
            note = entry.get("note", "not hosted")
            raise DeviceError(f"{section}.port: the twin has no {name} ({note}); check `glovity twin world`")
        return port

    def _resolve_ports(self) -> None:
        """Every port resolved and checked before any device is opened (nothing moves on a bad port)."""
        from glovity.devices import ports as P

        for section in ("glove", "hand", "ft300", "forearm"):
            sec = getattr(self.config, section)
            if sec is None:
                continue
            spec = sec.port
            if spec.kind == "twin":
                path = self._twin_port(section)
            else:
                try:
                    path = resolve_port_spec(section, spec)
                except ConfigError as exc:
                    raise ConfigError(f"{self.config.source}: {exc}" if self.config.source else str(exc)) from None
            self.ports[section] = path
            if "://" not in path:
                holders = P.lock_holders(path)
                if holders:
                    raise P.busy_error(path, DEVICE_NAMES[section])

    def _opened_add(self, name: str, closer) -> None:
        self._opened.append((name, closer))

    def _open_sensors(self) -> None:
        c = self.config
        if c.glove is not None:
            from glovity.devices.glove.link import GloveLink

            self.glove = GloveLink(dataclasses.replace(c.glove.config, port=self.ports["glove"]))
            self._opened_add("glove", self.glove.close)
            self.glove.connect()
            self._connected.add("glove")
        if c.ft300 is not None:
            from glovity.devices.ft300 import FT300

            self.ft = FT300(dataclasses.replace(c.ft300.config, port=self.ports["ft300"]))
            self._opened_add("ft300", self.ft.close)
            self.ft.connect()
            self._load_tare()
        if c.tracker is not None:
            self.tracker = self._make_tracker()
            self._opened_add("tracker", self.tracker.close)
            self.tracker.connect()

    def _load_tare(self) -> None:
        from glovity import storage
        from glovity.paths.tare import TareResult, bias_tare

        ex = self.config.ft300.extras
        if ex.tare == "none":
            self.tare, self.tare_kind = None, "none"
        elif ex.tare == "rest":
            from glovity.runtime.tare_capture import rest_readings

            self.tare = bias_tare(rest_readings(self.ft, ex.tare_rest_samples), self.ft.serial_number)
            self.tare_kind = f"rest ({ex.tare_rest_samples} samples)"
        else:
            p = storage.calibration_path("ft300", self.ft.serial_number) if ex.tare == "saved" else Path(ex.tare)
            try:
                self.tare = TareResult.from_dict(storage.load_json(p))
                self.tare_kind = f"{ex.tare} ({p})"
            except FileNotFoundError:
                self.tare, self.tare_kind = None, "none (no saved tare)"
                self._warn(
                    f"FT300 {self.ft.serial_number}: no tare saved ({p}); the raw wrench drives the forearm and "
                    "the force stop: run `glovity wrench tare`"
                )

    def _warn(self, msg: str) -> None:
        self.warnings.append(msg)
        log.warning("%s", msg)

    def _make_tracker(self):
        t = self.config.tracker
        if t.source == "twin":
            from glovity.devices.tracker.remote import RemoteTracker, RemoteTrackerConfig

            path = t.path or (self.twin_info.get("channels") or {}).get("tracker")
            if not path:
                raise DeviceError("tracker: the twin announces no tracker channel; check `glovity twin world`")
            return RemoteTracker(
                RemoteTrackerConfig(path=path, stale_after_s=t.stale_after_s, reconnect_s=t.reconnect_s)
            )
        if t.source == "vive":
            from glovity.devices.tracker.vive import ViveConfig, ViveTracker

            return ViveTracker(ViveConfig(serial=t.serial, stale_after_s=t.stale_after_s))
        if t.source == "survive":
            from glovity.devices.tracker.survive import SurviveConfig, SurviveTracker

            return SurviveTracker(SurviveConfig(name=t.name, stale_after_s=t.stale_after_s))
        if t.source == "replay":
            from glovity.devices.tracker.replay import ReplaySource

            return ReplaySource(t.file, speed=t.speed, loop=t.loop, stale_after_s=t.stale_after_s)
        from glovity.devices.tracker.scripted import ScriptedPoseSource, circle

        return ScriptedPoseSource(circle())

    def _open_actuators(self) -> None:
        c = self.config
        if c.hand is not None:
            from glovity.devices.rh56.driver import RH56

            self.hand = RH56(dataclasses.replace(c.hand.config, port=self.ports["hand"]))
            self._opened_add("hand", self.hand.close)
            _retry(self.hand.connect, "the RH56")
            self._connected.add("hand")
        if c.forearm is not None:
            from glovity.devices.forearm.bus import Forearm

            self.forearm = Forearm(dataclasses.replace(c.forearm.config, port=self.ports["forearm"]))
            self._opened_add("forearm", self.forearm.close)
            _retry(self.forearm.connect, "the forearm")  # torque on: the servos hold where they are
            self._connected.add("forearm")
        if c.arm is not None:
            self._open_arm()

    def _open_arm(self) -> None:
        from glovity.devices.arm.driver import URDriver
        from glovity.paths.arm import ArmPath, FrameAlignment
        from glovity.paths.arm_limits import ForceLimit

        drv_cfg = self.config.arm.config
        path_cfg, extras = self.config.arm.extras
        if self.config.arm.port.kind == "twin":
            ur = self.twin_info.get("ur") or {}
            if ur.get("available") is False or "address" not in self.twin_info:
                raise DeviceError(f"arm.host: the twin has no UR controller ({ur.get('note', 'not hosted')})")
            drv_cfg = dataclasses.replace(drv_cfg, host=self.twin_info["address"])
        if extras.limits == "twin":
            op = self.twin_info.get("operator") or {}
            lim = dataclasses.replace(
                path_cfg.limits,
                force_limit_n=float(op.get("force_stop_n", 40.0)),
                torque_limit_nm=float(op.get("torque_stop_nm", 8.0)),
            )
            path_cfg = dataclasses.replace(path_cfg, limits=lim)
        if extras.alignment == "twin":
            al = (self.twin_info.get("tracker") or {}).get("alignment")
            if not al:
                raise DeviceError("arm.alignment: the twin announces no tracker alignment")
            alignment = FrameAlignment(np.array(al["rotation"]), np.array(al["translation_m"]), 0.0, "world twin")
        elif extras.alignment == "saved":
            from glovity.runtime.arm_calibration import alignment_path, load_alignment

            key = self.config.tracker.key if self.config.tracker is not None else "default"
            alignment = load_alignment(key)
            if alignment is None:
                raise ConfigError(
                    f"arm.alignment: no saved tracker -> base alignment for tracker {key!r} ({alignment_path(key)}); "
                    "run `glovity arm calibrate-frame` first, or give a file"
                )
        else:
            from glovity import storage

            alignment = FrameAlignment.from_dict(storage.load_json(extras.alignment))
        self.arm = URDriver(drv_cfg, force_guard=ForceLimit(path_cfg.limits))
        self._opened_add("arm", self.arm.close)
        self.arm.connect()
        self._connected.add("arm")
        st = self.arm.wait_for(lambda s: s.q_rad is not None, 20.0)
        if st is None:
            raise DeviceError(f"UR5e at {drv_cfg.host}: no joint state within 20 s ({self.arm.status().fault})")
        self.arm_path = ArmPath(path_cfg, alignment)

    def _gravity_fn(self):
        """Gravity in the FT300 frame for the payload compensation: from the arm's joints when the arm
        runs (the sensor's axes are the flange's), else the configured fixed orientation."""
        from glovity.paths.tare import gravity_in_sensor, rotation_from_rpy_deg

        fixed = gravity_in_sensor(rotation_from_rpy_deg(self.config.ft300.extras.orientation_rpy_deg))
        if self.arm is None or self.tare is None or self.tare.mass_kg == 0.0:
            return lambda: fixed
        from glovity.devices.arm import kinematics as kin

        arm = self.arm

        def g():
            q = arm.status().q_rad
            return fixed if q is None else gravity_in_sensor(kin.fk(q)[:3, :3])

        return g

    def _start_paths(self) -> None:
        paths = self.paths
        if "arm" in paths:
            from glovity.runtime.arm import ArmTeleopPath

            self.arm_teleop = ArmTeleopPath(self.tracker, self.arm, self.arm_path, tracker_name=self.config.tracker.key)
            if self.ft is not None:
                self._gravity = self._gravity_fn()
                # first on the FT reader thread: the force stop never waits for the forearm's write
                self.ft.add_listener(self._on_ft_force)
        if "haptics" in paths or "hand" in paths:
            self._start_hand_paths()
        if "wrench" in paths:
            self._start_wrench_path()
        if self.arm_teleop is not None:
            self.arm_teleop.start()

    def compensate_wrench(self, raw) -> np.ndarray:
        """A raw FT300 wrench with the tare's bias and payload gravity removed (the raw one without a tare):
        what the force stop and the wrench path act on (the recorder's `ft.wrench`)."""
        from glovity.paths.tare import compensate

        if self.tare is None:
            return np.asarray(raw, dtype=float).reshape(6)
        g = getattr(self, "_gravity", None) or self._gravity_fn()
        return compensate(raw, g(), self.tare)

    def _on_ft_force(self, sample) -> None:
        from glovity.paths.tare import compensate

        w = sample.wrench if self.tare is None else compensate(sample.wrench, self._gravity(), self.tare)
        try:
            self.arm_teleop.note_force(w, sample.t_s)
        except Exception:  # never let the FT reader die; the UR checks its own TCP force too
            log.exception("arm force stop: check failed")

    def _start_hand_paths(self) -> None:
        from glovity.devices.rh56.bus import HandBus
        from glovity.paths.retarget import RetargetCalibration, Retargeter, load_calibration, load_profile
        from glovity.runtime.hand import HandPath

        pcfg = self.config.hand.extras
        cal = load_calibration(self.glove.glove_id)
        if cal is None:
            self._warn(
                f"no retarget calibration for glove {self.glove.glove_id!r}; using defaults (run `glovity glove "
                "calibrate`)"
            )
            cal = RetargetCalibration(glove_id=self.glove.glove_id)
        self.hand_path = HandPath(
            self.glove,
            HandBus(self.hand, pcfg.bus),
            Retargeter(load_profile(pcfg.profile), cal, pcfg.cutoff_hz),
            pcfg,
            run_hand="hand" in self.paths,
            run_haptics="haptics" in self.paths,
        )
        self._opened_add("hand_path", self.hand_path.stop)
        _retry(self.hand_path.start, "the RH56 (first read and its settings)")

    def _start_wrench_path(self) -> None:
        from glovity.paths.wrench_filter import DynamicWindowFilter
        from glovity.paths.wrench_map import WrenchMapper, combined_limits
        from glovity.runtime.wrench import WrenchPath

        wcfg, map_cfg = self.config.wrench
        neutral, lo, hi = combined_limits(map_cfg, self.forearm)
        gravity = getattr(self, "_gravity", None) or self._gravity_fn()
        self.wrench_path = WrenchPath(
            self.ft,
            self.forearm,
            WrenchMapper(map_cfg.with_servo_limits(neutral, lo, hi)),
            DynamicWindowFilter(map_cfg.filter),
            tare=self.tare,
            gravity_fn=gravity,
            config=wcfg,
        )
        self._opened_add("wrench_path", self.wrench_path.stop)
        self.wrench_path.start()

    # -- while running ----------------------------------------------------------------------------
    def engage_arm(self) -> None:
        """Re-engage the arm (the clutch as a key): resume the driver, engage on the next fresh pose."""
        if self.arm_teleop is not None:
            self.arm_teleop.engage()

    def problems_now(self) -> list[str]:
        """What ends a run at once: a twin that died, a path stopped by a fault."""
        out = []
        if self.twin is not None:
            why = self.twin.died()
            if why:
                out.append(why)
        if self.wrench_path is not None and self.wrench_path.fault is not None:
            out.append(f"wrench path stopped: {self.wrench_path.fault}")
        return out

    def health(self) -> dict[str, dict]:
        out = {}
        for name, dev in self._devices():
            h = getattr(dev, "health", None)
            if h is not None and hasattr(h, "snapshot"):
                out[name] = h.snapshot().as_dict()
        if self.arm_teleop is not None:
            out["tracker"] = self.arm_teleop.tracker_health.snapshot().as_dict()
        return out

    def _devices(self):
        for name in ("glove", "hand", "ft300", "forearm", "arm"):
            dev = {"glove": self.glove, "hand": self.hand, "ft300": self.ft, "forearm": self.forearm, "arm": self.arm}[
                name
            ]
            if dev is not None:
                yield name, dev

    def status(self) -> dict:
        """The whole rig as a JSON-ready dict (schema "glovity.teleop.status/1": runtime/README.md, "Status")."""
        from glovity.runtime.safety import POLICIES

        t = now()
        st: dict = {
            "schema": STATUS_SCHEMA,
            "priority": {k: v for k, v in (getattr(self, "priority", None) or {}).items() if k != "before"} or None,
            "t_s": round(t - self.t_start_s, 3) if self.t_start_s else 0.0,
            "t_monotonic_s": round(t, 6),
            "rig": {
                "name": self.config.rig.name,
                "config": self.config.source,
                "twin": None if self.config.twin is None else self.config.twin.kind,
                "paths": list(self.paths),
            },
            "paths": {},
        }
        hp = self.hand_path.status() if self.hand_path is not None else None
        if hp is not None:
            for name in ("hand", "haptics"):
                if name in self.paths:
                    st["paths"][name] = hp["paths"][name]
        if self.wrench_path is not None:
            st["paths"]["wrench"] = self.wrench_path.status()
        a = self.arm_teleop.status() if self.arm_teleop is not None else None
        if a is not None:
            st["paths"]["arm"] = {k: v for k, v in a.items() if k not in _ARM_STATE_KEYS}
        for name, p in st["paths"].items():
            pol = POLICIES[name]
            p["source"], p["sink"] = pol.source, pol.sink
        if self.glove is not None:
            g = self.glove.stats
            s = self.glove.latest()
            st["glove"] = {
                "port": self.ports.get("glove"),
                "rate_hz": g["rate_hz"],
                "frames": g["states"],
                "drops": g["drops"],
                "crc_errors": g["crc_errors"],
                "gaps": g["gaps"],
                "bend_deg": None if s is None else dict(zip(("index", "middle", "ring", "little"), s.bend_deg)),
                "thumb_bend_deg": None if s is None else s.thumb_bend_deg,
                "thumb_rot_deg": None if s is None else s.thumb_rot_deg,
                "pinch": None if s is None else s.pinch,
                "hall_uv": None if s is None else s.hall_uv,
                "erm_applied": None if s is None else [round(float(d), 3) for d in s.erm_duty],
            }
        if hp is not None:
            st["hand"] = {
                "port": self.ports.get("hand"),
                "command": _list(hp["command"]),
                "commanded": _list(hp["commanded"]),
                "angles": _list(hp["angles"]),
                "forces_g": _list(hp["forces_g"]),
                "holding": hp["holding"],
                "write_hz": hp.get("bus_write_hz"),
                "force_read_hz": hp.get("bus_force_read_hz"),
                "fault": hp["fault"],
            }
            st["erm_duty"] = list(hp["erm_duty"])
        if self.ft is not None:
            fst = self.ft.stats
            s = self.ft.latest()
            st["wrench"] = {
                "raw": None if s is None else _vec(s.wrench),
                "compensated": None,
                "filtered": None,
                "saturated": bool(getattr(s, "saturated", False)),
                "tare": self.tare_kind,
                "ft_rate_hz": round(float(fst.get("rate_hz", 0.0)), 2),
                "ft_crc_errors": fst.get("crc_errors"),
            }
        if self.wrench_path is not None:
            w = self.wrench_path.stats()
            st["wrench"].update(raw=w["wrench_raw"], compensated=w["wrench_compensated"], filtered=w["wrench"])
            fs = self.forearm.last_status
            st["servos"] = {
                "port": self.ports.get("forearm"),
                "target_deg": w["target_deg"],
                "command_deg": w["command_deg"],
                "present_deg": None if fs is None else _vec(fs.position_deg, 2),
                "current_ma": None if fs is None else _vec(fs.current_ma, 1),
                "torque_on": bool(getattr(self.forearm, "torque_on", False)),
            }
        if a is not None:
            engaged = a["state"] in ("engaged", "stale")
            st["arm"] = {
                "host": self.arm.config.host,
                **{k: a[k] for k in _ARM_STATE_KEYS},
                "clutch": "engaged" if engaged else "disengaged",
                "clutch_input": a["clutch"],
                "force_stop": a["force_stop"] is not None or a["state"] == "force_stop",
                "force_stop_detail": a["force_stop"],
            }
            s = self.tracker.latest()
            st["tracker"] = {
                "source": self.config.tracker.source,
                "position_m": None if s is None else _vec(s.position_m, 5),
                "quat_wxyz": None if s is None else _vec(s.quat_wxyz, 5),
                "valid": None if s is None else bool(s.valid),
                "clutch": None if s is None else getattr(s, "clutch", None),
                "latency_ms": _ms(getattr(self.tracker, "latency_s", None)),
            }
        st["devices"] = self.health()
        st["faults"] = [
            f"{d}: {h['message']}" for d, h in st["devices"].items() if h["state"] not in ("ok", "connecting")
        ]
        st["task"] = self._task_status()
        st["twin"] = self._twin_status()
        return st

    def _task_status(self) -> dict | None:
        tw = self.twin
        if tw is None or not hasattr(tw, "last_status"):
            return None
        last = tw.last_status or {}
        det = last.get("task") or {}
        results = [_operator_summary(r) for r in tw.operator_results()]
        outcome = None
        if results:
            r = results[-1]
            outcome = "success" if r.get("success") else f"failed: {r.get('failure')}"
        return {
            "name": det.get("task", self.config.twin.task),
            "phase": det.get("phase"),
            "success": det.get("success"),
            "outcome": outcome,
            "detector": det,
            "operator": last.get("operator") or {},
            "results": results,
        }

    def _twin_status(self) -> dict | None:
        tw = self.twin
        if tw is None:
            return None
        if hasattr(tw, "pid"):
            last = tw.last_status or {}
            return {
                "kind": "world",
                "pid": tw.pid,
                "alive": tw.died() is None,
                "physics": last.get("physics"),
            }
        return {"kind": "devices", "twins": sorted(tw.twins)}

    # -- stop ---------------------------------------------------------------------------------------
    def stop(self) -> StopReport:
        """Every path to its safe state, every device closed and read back, the twins stopped. Every step
        runs even when an earlier one failed; each failure names its device. Safe to call twice."""
        if self.report is not None:
            return self.report
        rep = StopReport()
        self.report = rep

        def step(what: str, fn):
            try:
                return fn()
            except Exception as exc:  # noqa: BLE001 - every step runs; the failure is reported
                rep.problems.append(f"{what} failed: {type(exc).__name__}: {exc}")
                log.debug("%s failed", what, exc_info=True)
                return None

        from glovity.runtime.readback import glove_erms_after_off

        rep.devices = self.health()
        opened = {name for name, _ in self._opened}
        connected = self._connected
        # 1. the hand paths: ERMs off (sent last), the hand holds; read the ERMs back from the glove
        if self.hand_path is not None and "hand_path" in opened:
            step("stopping the hand paths (ERMs off)", self.hand_path.stop)
            h = self.hand_path.final_health
            rep.hand_health = None if h is None else h.as_dict()
            rep.hand_command = self.hand_path.last_command
        if self.glove is not None and "glove" in connected:
            if self.glove.is_connected:
                if self.hand_path is None:
                    step("turning the glove's ERMs off", lambda: self.glove.send_haptics((0.0,) * 5))
                rep.erm_applied = step("reading the glove's applied ERM duty", lambda: glove_erms_after_off(self.glove))
                rep.erm_checked = True
                if rep.erm_applied is None or any(rep.erm_applied):
                    seen = (
                        "no STATE frame" if rep.erm_applied is None else " ".join(f"{d:.2f}" for d in rep.erm_applied)
                    )
                    rep.problems.append(f"glove on {self.glove.port}: ERMs not confirmed off (read back: {seen})")
            else:
                rep.problems.append(
                    f"glove on {self.ports.get('glove')}: not connected at the end: ERMs not read back (the glove's "
                    "200 ms ERM watchdog turns them off)"
                )
        # 2. the wrench path: servos neutral, then torque off and every servo read back
        if self.wrench_path is not None and "wrench_path" in opened:
            step("stopping the wrench path (servos to neutral)", self.wrench_path.stop)
        if self.forearm is not None and "forearm" in opened:
            fa = self.forearm
            step("forearm neutral and torque off", fa.close)
            rep.forearm = fa.last_readback
            rep.forearm_checked = "forearm" in connected
            if not rep.forearm_checked:
                pass
            elif fa.safe_error is not None:
                rep.problems.append(str(fa.safe_error))
            elif rep.forearm is None:
                rep.problems.append(f"forearm on {fa.port}: nothing was read back, so safe is not confirmed")
            elif not rep.forearm.safe:
                bad = ", ".join(f"servo {s.servo_id}" for s in rep.forearm.problems())
                rep.problems.append(f"forearm on {fa.port}: not left safe: {bad} ({rep.forearm.summary()})")
        # 3. the arm: hold, then servoStop + stopScript, read back
        if self.arm_teleop is not None:
            step("stopping the arm path (hold)", self.arm_teleop.stop)
        if self.arm is not None and "arm" in opened:
            step("UR5e servoStop and stopScript", self.arm.close)
            rep.arm_left_safe = self.arm.left_safe
            rep.arm_detail = self.arm.left_safe_detail
            rep.arm_checked = "arm" in connected
            if rep.arm_checked and self.arm.left_safe is not True:
                rep.problems.append(
                    f"UR5e at {self.arm.config.host}: not confirmed safe ({self.arm.left_safe_detail or 'no read-back'})"
                )
        # 4. the remaining drivers, then the twins
        if self.ft is not None and self.arm_teleop is not None:
            self.ft.remove_listener(self._on_ft_force)
        for name, closer in reversed(self._opened):
            if name in ("hand_path", "wrench_path", "forearm", "arm"):
                continue
            step(f"closing the {name}", closer)
        if getattr(self, "_switch_interval", None) is not None:
            sys.setswitchinterval(self._switch_interval)
            self._switch_interval = None
        restore(getattr(self, "priority", None))
        if self.twin is not None:
            why = self.twin.died()
            if why:
                rep.problems.append(why)
            if hasattr(self.twin, "exit_code"):
                rep.twin_stopped = step("stopping the twin world", self.twin.stop)
                rep.twin_exit = self.twin.exit_code()
            else:
                step("stopping the device twins", self.twin.stop)
        return rep


_ARM_STATE_KEYS = (
    "state",
    "path_reason",
    "clutch",
    "engage_pending",
    "q_rad",
    "tcp_pose",
    "q_target_rad",
    "tcp_target",
    "driver_state",
    "safety_status_bits",
    "force_stop",
    "force_stops",
)


def _retry(fn, what: str, attempts: int = 3):
    """A device's start-up sequence, tried again when the device did not answer in time (a loaded host or a
    busy bus can miss one reply); a port that is missing or taken, or a bad setting, fails at once."""
    from glovity.errors import DeviceBusy

    for i in range(attempts):
        try:
            return fn()
        except (DeviceBusy, DeviceNotFound, ConfigError):
            raise
        except DeviceError as exc:
            if i == attempts - 1:
                raise
            log.warning("%s did not start (%s); trying again", what, exc)
    return None


def _list(v):
    return None if v is None else [int(x) if isinstance(x, (int, np.integer)) else x for x in v]


def _ms(v):
    return None if v is None else round(1000.0 * float(v), 3)


def _operator_summary(r: dict) -> dict:
    keep = ("task", "success", "failure", "feedback", "duration_s", "peak_force_n", "peak_torque_nm", "contact_felt")
    return {k: r.get(k) for k in keep if k in r}


# -- ports ---------------------------------------------------------------------------------------------


def resolve_port_spec(section: str, spec) -> str:
    """A rig config port (not "twin") -> a path, reading USB descriptors only (nothing is written)."""
    import os

    from glovity.devices import usb

    role, device = ROLES[section], DEVICE_NAMES[section]
    if spec.kind == "path":
        if "://" in spec.value or os.path.exists(spec.value):
            return spec.value
        raise ConfigError(
            f"{section}.port: {spec.value} does not exist (allowed: a serial device that is plugged in; "
            f"`glovity ports` lists them)"
        )
    if spec.kind == "usb":
        return usb.find_port(usb.UsbId(spec.vid, spec.pid, device), device)
    if spec.kind == "serial":
        from serial.tools import list_ports

        found = [p for p in list_ports.comports() if p.serial_number == spec.value]
        if len(found) == 1:
            return found[0].device
        seen = ", ".join(f"{p.device} (serial {p.serial_number})" for p in list_ports.comports() if p.vid) or "none"
        raise DeviceNotFound(
            f"{section}.port: no {device} with USB serial number {spec.value} is connected (USB serial ports "
            f"seen: {seen}). Plug it in, or fix {section}.port"
        )
    ids = usb.role_ids()[role]
    return usb.resolve_port(role, None, ids, device)
