"""One process hosting the world and every robot-side twin on it: `glovity twin world`.

`WorldTwinHost(config).start()` builds the world, steps it in real time on its own thread and
serves on it: the FT300 twin (pty), the RH56 twin (pty) and, when the UR controller twin is
installed (devices/arm/twin*), the UR5e's RTDE, dashboard and script ports on `address`.
`info()` is the one JSON line the CLI prints; `status()` the periodic report (real-time factor,
step cost, task detector). Code in the same process (the recorder, the scripted operator) uses
`host.world` (glovity.world.World).
"""

from __future__ import annotations

import ipaddress
import json
import logging
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass

import numpy as np

from glovity.errors import ConfigError
from glovity.priority import PRIORITIES, set_priority
from glovity.world.channels import RequestServer, TrackerPublisher, make_channel_dir
from glovity.world.devices import MujocoArmBackend, world_ft300_twin, world_rh56_twin
from glovity.world.model import TASKS, WorldConfig
from glovity.world.world import World

log = logging.getLogger(__name__)


HOSTABLE = ("ur", "ft300", "rh56", "glove", "forearm")
FAULTS = {
    "glove": ("unplug", "replug", "stall", "resume", "garbage"),
    "forearm": ("unplug", "replug", "stall", "resume", "garbage"),
    "ft300": ("unplug", "replug", "stall", "resume", "garbage"),
    "rh56": ("unplug", "replug", "stall", "resume", "garbage"),
    "ur": ("drop", "stall", "protective_stop", "emergency_stop", "release_emergency_stop"),
    "tracker": ("stall", "resume", "invalid", "valid"),
}


@dataclass
class WorldTwinConfig:
    task: str = "page-flip"
    seed: int = 0
    address: str = "127.0.0.1"  # the UR twin's ports are fixed: one world per loopback address
    ft_serial: str = "TWN-1001"
    ft_noise_force_n: float = 0.1
    ft_noise_torque_nm: float = 0.003
    rh56_hand_id: int = 1
    speed: float = 1.0  # simulated seconds per wall second
    devices: tuple[str, ...] = HOSTABLE  # the twins this process hosts besides the world
    glove_loop_hz: int = 100  # the glove twin's firmware loop (STATE rate)
    glove_seed: int = 1
    operator: str | None = None  # None: no scripted operator; else its task (page-flip, handover, pinch)
    feedback: bool = True  # the operator uses the forearm servos and ERMs (False: eyes and timers)
    operator_start: str = "auto"  # auto: when the host is up (arm program running, forearm torque on); manual
    operator_seed: int | None = None  # None: the world's seed
    arm_start: str = "ready"  # ready: the task's ready pose (as the operator expects); home: HOME_Q_RAD
    channels_dir: str | None = None  # where the channel sockets go (None: a fresh private temp dir)
    tracker_hz: float = 100.0  # tracker channel publish rate
    # The physics thread catches up a backlog up to this long (a busy 2-core machine pauses it for tens of
    # ms) instead of dropping it; beyond it the backlog is dropped (a late reset) and real time is lost.
    max_lag_s: float = 0.25
    # The recorder's camera (world/camera.py): a renderer process of its own rendering these cameras
    # (scene, top, wrist) into shared-memory rings; empty: no camera.
    cameras: tuple[str, ...] = ()
    camera_fps: float = 30.0
    camera_width: int = 640
    camera_height: int = 480
    # The twins stand for devices with their own processors: on a machine that other jobs load, the twin
    # process asks for CPU priority so its streams keep their device rates ("realtime": SCHED_RR, else
    # "high": nice -10; "normal": as started). Measured at load 7-10 on 2 cores (other jobs): 20-50 stale
    # episodes per path in 30 s at normal, 1-3 with SCHED_RR. Needs CAP_SYS_NICE or the rlimits; without
    # them the twin runs as it can and says so in its start-up line ("priority").
    priority: str = "normal"

    def validate(self) -> None:
        if self.priority not in PRIORITIES:
            raise ConfigError(f"priority: must be one of {', '.join(PRIORITIES)}, got {self.priority!r}")
        if self.task not in TASKS:
            raise ConfigError(f"task: must be one of {', '.join(TASKS)}, got {self.task!r}")
        try:
            # "auto": the UR twin picks a free 127.0.0.x (its ports are fixed; parallel runs need their own)
            ip = ipaddress.ip_address("127.0.0.1" if self.address == "auto" else self.address)
        except ValueError:
            raise ConfigError(f"address: must be a loopback IPv4 address 127.0.0.x, got {self.address!r}") from None
        if ip.version != 4 or not ip.is_loopback:
            raise ConfigError(
                f"address: the world twin binds loopback only (127.0.0.1 .. 127.255.255.254), got {self.address}"
            )
        if not 0.05 <= self.speed <= 10.0:
            raise ConfigError(f"speed: must be 0.05..10, got {self.speed}")
        if self.ft_noise_force_n < 0 or self.ft_noise_torque_nm < 0:
            raise ConfigError("ft_noise_force_n / ft_noise_torque_nm: must be >= 0")
        unknown = [d for d in self.devices if d not in HOSTABLE]
        if unknown:
            raise ConfigError(f"devices: {unknown[0]!r} is not one of {', '.join(HOSTABLE)}")
        if not 10 <= self.glove_loop_hz <= 200:
            raise ConfigError(f"glove_loop_hz: must be 10..200 Hz, got {self.glove_loop_hz}")
        from glovity.world.operator import OPERATOR_TASKS

        if self.operator is not None:
            if self.operator not in OPERATOR_TASKS:
                raise ConfigError(
                    f"operator: must be one of {', '.join(OPERATOR_TASKS)} or none, got {self.operator!r}"
                )
            if self.operator != self.task:
                raise ConfigError(
                    f"operator: {self.operator!r} needs the {self.operator} scene, got task {self.task!r}"
                )
        if self.operator_start not in ("auto", "manual"):
            raise ConfigError(f"operator_start: must be auto or manual, got {self.operator_start!r}")
        if self.arm_start not in ("ready", "home"):
            raise ConfigError(f"arm_start: must be ready or home, got {self.arm_start!r}")
        if not 0.01 <= self.max_lag_s <= 2.0:
            raise ConfigError(f"max_lag_s: must be 0.01..2 s, got {self.max_lag_s}")
        if not 10.0 <= self.tracker_hz <= 500.0:
            raise ConfigError(f"tracker_hz: must be 10..500 Hz, got {self.tracker_hz}")
        if self.cameras:
            self._renderer_config("").validate()

    def _renderer_config(self, world_sock: str):
        from glovity.world.camera import RendererConfig

        return RendererConfig(
            world_sock=world_sock,
            task=self.task,
            seed=self.seed,
            cameras=list(self.cameras),
            width=self.camera_width,
            height=self.camera_height,
            fps=self.camera_fps,
        )


def _ur_twin_factory():
    """The UR controller twin class if this install has it (it lands from the arm branch)."""
    try:
        from glovity.devices.arm import twin as ur_twin  # noqa: F401
    except ImportError:
        return None
    return ur_twin


class WorldTwinHost:
    def __init__(self, config: WorldTwinConfig | None = None) -> None:
        self.config = config or WorldTwinConfig()
        self.config.validate()
        self.world: World | None = None
        self.ft300 = None
        self.rh56 = None
        self.glove = None
        self.forearm = None
        self.ur = None
        self.arm_backend: MujocoArmBackend | None = None
        self.ur_note = ""
        self.tracker: TrackerPublisher | None = None
        self.world_server: RequestServer | None = None
        self.control_server: RequestServer | None = None
        self.channels_dir: str | None = None
        self._own_dir = False
        self.operator = None  # glovity.world.operator.Operator while a run is on
        self.operator_results: list[dict] = []
        self._person: _Person | None = None
        self._timers: list[threading.Timer] = []
        self.camera_proc = None  # the renderer process (world/camera.py) when config.cameras
        self.camera_info: dict | None = None
        self._camera_rings: dict = {}

    def hosts(self, device: str) -> bool:
        return device in self.config.devices

    def start(self) -> None:
        c = self.config
        self.world = World(WorldConfig(task=c.task, seed=c.seed))
        try:
            self._start_twins()
        except BaseException:
            self.stop()
            raise

    def _start_twins(self) -> None:
        c = self.config
        w = self.world
        if c.arm_start == "ready" and c.task in ("page-flip", "handover", "pinch"):
            from glovity.world.operator import ready_joints

            w.set_arm_joints(ready_joints(w, c.task))  # in lockstep, before the physics thread runs
        self.arm_backend = MujocoArmBackend(w)
        if self.hosts("ft300"):
            self.ft300 = world_ft300_twin(
                w,
                serial=c.ft_serial,
                noise_force_n=c.ft_noise_force_n,
                noise_torque_nm=c.ft_noise_torque_nm,
                seed=c.seed,
            )
            self.ft300.use_stable_path()
        if self.hosts("rh56"):
            self.rh56 = world_rh56_twin(w, hand_id=c.rh56_hand_id)
            self.rh56.use_stable_path()
        if self.hosts("glove"):
            from glovity.devices.glove.twin import GloveTwin

            self.glove = GloveTwin(motion="rest", loop_hz=c.glove_loop_hz, seed=c.glove_seed)
            self.glove.use_stable_path()
        if self.hosts("forearm"):
            from glovity.devices.forearm.twin import ForearmTwin

            self.forearm = ForearmTwin(return_delay_time=0)
            self.forearm.use_stable_path()
        w.start(speed=c.speed, max_lag_s=c.max_lag_s)
        for t in (self.ft300, self.rh56, self.glove, self.forearm):
            if t is not None:
                t.start()
        if self.hosts("ur"):
            self._start_ur()
        else:
            self.ur_note = "not hosted (--devices)"
        self._start_channels()

    def _start_ur(self) -> None:
        mod = _ur_twin_factory()
        if mod is None:
            self.ur_note = "UR controller twin not installed in this build (devices/arm/twin*)"
            log.warning("world twin: %s; serving FT300 and RH56 only", self.ur_note)
            return
        # devices.arm.twin.host_on_backend: the RTDE/dashboard/script servers on this ArmBackend,
        # the controller ticked from the physics loop (a step hook) on simulated time.
        factory = getattr(mod, "host_on_backend", None)
        if factory is None:
            self.ur_note = "devices/arm/twin has no host_on_backend(backend, address) yet: UR ports not served"
            log.warning("world twin: %s", self.ur_note)
            return
        self.ur = factory(self.arm_backend, address=self.config.address)

    def _start_channels(self) -> None:
        c = self.config
        if c.channels_dir is None:
            self.channels_dir = make_channel_dir()
            self._own_dir = True
        else:
            os.makedirs(c.channels_dir, mode=0o700, exist_ok=True)
            self.channels_dir = c.channels_dir
        d = self.channels_dir
        self.tracker = TrackerPublisher(os.path.join(d, "tracker.sock"))
        self.tracker.start()
        self.world_server = RequestServer(os.path.join(d, "world.sock"), self._world_request, "world")
        self.world_server.start()
        self.control_server = RequestServer(os.path.join(d, "control.sock"), self.handle_control, "control")
        self.control_server.start()
        self._person = _Person(self)
        self._person.start()
        if c.cameras:
            self._start_camera()

    def _start_camera(self) -> None:
        from glovity.record.ring import FrameRing
        from glovity.world.camera import spawn

        self.camera_proc, self.camera_info = spawn(self.config._renderer_config(self.world_server.path))
        for name, ring in self.camera_info["cameras"].items():
            self._camera_rings[name] = FrameRing.attach(ring["shm"])  # read-only: the status' achieved rate

    def camera_channel(self) -> dict | None:
        """channels.camera: the first camera's ring ({"shm", "slots", "width", "height", "fps", "camera"}),
        every camera under "cameras", the renderer's pid and render quality."""
        if self.camera_info is None:
            return None
        cams = self.camera_info["cameras"]
        first = cams[self.config.cameras[0]]
        return {
            **first,
            "cameras": cams,
            "renderer_pid": self.camera_info["renderer_pid"],
            "quality": self.camera_info["quality"],
        }

    def camera_status(self) -> dict | None:
        if not self._camera_rings:
            return None
        out = {}
        for name, ring in self._camera_rings.items():
            out[name] = {"fps": ring.fps, "achieved_fps": round(ring.achieved_fps, 2), "frames": ring.newest + 1}
        return out

    # -- the start-up line and status ------------------------------------------------------------
    def info(self) -> dict:
        from glovity.world import operator as op

        c = self.config
        ur = None
        if self.ur is not None:
            ur = self.ur.info()
        out = {
            "device": "world",
            "task": c.task,
            "seed": c.seed,
            "address": self.ur.address if self.ur is not None else c.address,
            "physics_hz": round(1.0 / self.world.timestep_s),
            "devices": list(c.devices),
            "ur": ur if ur is not None else {"available": False, "note": self.ur_note},
        }
        for name in ("ft300", "rh56", "glove", "forearm"):
            t = getattr(self, name)
            out[name] = t.info() if t is not None else {"available": False, "note": "not hosted (--devices)"}
        out["channels"] = {
            "dir": self.channels_dir,
            "tracker": self.tracker.path,
            "world": self.world_server.path,
            "control": self.control_server.path,
            "camera": self.camera_channel(),  # null without --camera; see world/README.md, "Channels"
        }
        out["tracker"] = {
            "frame": "zup",
            "rate_hz": c.tracker_hz,
            # base <- tracker: what `glovity arm calibrate-frame` would find (the host's FrameAlignment)
            "alignment": {
                "rotation": op.rz(op.TRACKER_YAW_DEG).round(12).tolist(),
                "translation_m": list(op.TRACKER_TRANSLATION_M),
            },
            "clutch": "field 'clutch' of each sample: true = the arm follows (engage on rising, disengage on falling)",
        }
        out["operator"] = {
            "task": c.operator,
            "feedback": c.feedback,
            "start": c.operator_start,
            "force_stop_n": op.FORCE_STOP_N,
            "torque_stop_nm": op.TORQUE_STOP_NM,
        }
        return out

    def status(self) -> dict:
        w = self.world
        errors = {
            name: repr(t.error)
            for name in ("ft300", "rh56", "glove", "forearm", "ur")
            if (t := getattr(self, name)) is not None and getattr(t, "error", None)
        }
        if self._person is not None and self._person.error is not None:
            errors["operator"] = repr(self._person.error)
        if self.camera_proc is not None and self.camera_proc.poll() is not None:
            errors["camera"] = f"the camera renderer exited with code {self.camera_proc.returncode}"
        cam = self.camera_status()
        return {
            "event": "status",
            "physics": w.stats.as_dict(),
            "physics_running": w.running,
            "task": w.task_status(),
            "operator": self.operator_status(),
            "errors": errors,
            **({"camera": cam} if cam is not None else {}),
        }

    def operator_status(self) -> dict:
        o = self.operator
        return {
            "task": self.config.operator,
            "running": o is not None and o.result is None,
            "phase": None if o is None else o.phase,
            "clutch": None if o is None else o.clutch,
            "results": list(self.operator_results),
        }

    def healthy(self) -> bool:
        return self.world is not None and self.world.running and not self.status()["errors"]

    # -- the world-state channel -------------------------------------------------------------------
    def world_state(self) -> dict:
        """What world.sock answers: the task detector, every body's pose, the robot's state, timestamps."""
        snap = self.world.snapshot(with_contacts=False)
        return {
            "time_s": snap.time_s,
            "wall_s": snap.wall_s,
            "task": snap.task,
            "bodies": {n: {"p": b.pos_m, "q": b.quat_wxyz} for n, b in snap.bodies.items()},
            "arm_q_rad": snap.arm_q_rad,
            "flange_pose": snap.flange_pose,
            "hand_angles": snap.hand_angles,
            "pad_forces_n": snap.pad_forces_n,
            "ft300_wrench": snap.ft300_wrench,
            "qpos": snap.qpos,
            "physics": self.world.stats.as_dict(),
            "operator": self.operator_status(),
        }

    def _qpos_state(self) -> dict:
        time_s, wall_s, qpos = self.world.qpos_state()
        return {"ok": True, "time_s": time_s, "wall_s": wall_s, "qpos": qpos}

    def _world_request(self, msg: dict):
        if msg.get("get") == "state":
            return {"ok": True, **self.world_state()}
        if msg.get("subscribe") == "state":
            rate = float(msg.get("rate_hz", 30.0))
            if not 0.1 <= rate <= 200.0:
                raise ValueError(f"rate_hz: must be 0.1..200, got {rate}")
            fields = msg.get("fields")
            if fields is not None:
                # the light stream the camera renderer uses: no snapshot of every body, no detector
                if fields != ["qpos"]:
                    raise ValueError(f'fields: only ["qpos"] is supported, got {fields!r}')
                return ("stream", self._qpos_state, rate)
            return ("stream", lambda: {"ok": True, **self.world_state()}, rate)
        raise ValueError('world channel: send {"get": "state"} or {"subscribe": "state", "rate_hz": 30}')

    # -- the control channel: faults, queries, the operator -------------------------------------------
    def handle_control(self, msg: dict) -> dict:
        if "inject" in msg:
            return self.inject(str(msg["inject"]), str(msg.get("device", "")), msg)
        if "query" in msg:
            what = msg["query"]
            if what == "status":
                return {"ok": True, **self.status()}
            if what == "operator":
                return {"ok": True, **self.operator_status()}
            if what == "devices":
                return {"ok": True, "devices": {d: self._device_view(d) for d in (*HOSTABLE, "tracker")}}
            raise ValueError(f"query: {what!r} is not one of status, operator, devices")
        if "operator" in msg:
            cmd = msg["operator"]
            if cmd == "start":
                return self.start_operator(task=msg.get("task"), feedback=msg.get("feedback"), seed=msg.get("seed"))
            if cmd == "stop":
                return self.stop_operator()
            raise ValueError(f"operator: {cmd!r} is not start or stop")
        if "person" in msg:
            # the person's hand outside a scripted run (tests, a demo): pinch closure 0 (open) .. 1 (touching)
            if msg["person"] != "pinch":
                raise ValueError(f"person: {msg['person']!r} is not pinch")
            if self.glove is None:
                raise ValueError("person: the glove twin is not hosted (--devices)")
            if self.operator is not None and self.operator.result is None:
                raise ValueError("person: a scripted run is on; its operator moves the hand")
            closure = float(msg.get("closure", 1.0))
            if not 0.0 <= closure <= 1.0:
                raise ValueError(f"closure: must be 0..1, got {closure}")
            self.glove.hold_pinch(closure, ramp_s=float(msg.get("ramp_s", 0.4)))
            return {"ok": True, "person": "pinch", "closure": closure}
        raise ValueError('control channel: expected "inject", "query", "operator" or "person"')

    def _device_view(self, d: str) -> dict:
        if d == "tracker":
            t = self.tracker
            return {"hosted": True, "stalled": t.stalled, "invalid": t.invalid, "clients": t.n_clients}
        twin = getattr(self, d, None)
        if twin is None:
            return {"hosted": False}
        view = {"hosted": True, "faults": list(FAULTS[d])}
        if hasattr(twin, "plugged"):
            view["plugged"] = twin.plugged
            view["port"] = twin.path
        return view

    def inject(self, fault: str, device: str, msg: dict | None = None) -> dict:
        """One fault on one hosted device (see FAULTS); `duration_s` on stall/invalid ends it by itself."""
        msg = msg or {}
        if device not in FAULTS:
            raise ValueError(f"device: {device!r} is not one of {', '.join(FAULTS)}")
        if fault not in FAULTS[device]:
            raise ValueError(f"inject: {fault!r} is not a fault of {device} ({', '.join(FAULTS[device])})")
        duration = msg.get("duration_s")
        duration = None if duration is None else float(duration)
        if device == "tracker":
            t = self.tracker
            if fault in ("stall", "resume"):
                t.stalled = fault == "stall"
            else:
                t.invalid = fault == "invalid"
            if duration is not None and fault in ("stall", "invalid"):
                self._later(duration, self.inject, "resume" if fault == "stall" else "valid", "tracker")
            return {"ok": True, "device": device, "fault": fault}
        twin = getattr(self, device)
        if twin is None:
            raise ValueError(
                f"device: {device} is not hosted by this twin process (devices: {', '.join(self.config.devices)})"
            )
        if device == "ur":
            from glovity.devices.arm.twin import _command

            return _command(twin, json.dumps({k: v for k, v in msg.items() if k != "device"} | {"inject": fault}))
        if fault == "unplug":
            twin.unplug()
            if duration is not None:
                self._later(duration, twin.replug)
        elif fault == "replug":
            twin.replug()
        elif fault == "garbage":
            n = int(msg.get("n_bytes", 256))
            if not 1 <= n <= 1_000_000:
                raise ValueError(f"n_bytes: must be 1..1000000, got {n}")
            return {"ok": True, "device": device, "fault": fault, "sent": twin.inject_garbage(n, seed=msg.get("seed"))}
        elif fault == "stall":
            _stall(device, twin, True)
            if duration is not None:
                self._later(duration, _stall, device, twin, False)
        elif fault == "resume":
            _stall(device, twin, False)
        return {"ok": True, "device": device, "fault": fault, "port": twin.path}

    def _later(self, delay_s: float, fn, *args) -> None:
        t = threading.Timer(max(0.0, delay_s), fn, args)
        t.daemon = True
        self._timers.append(t)
        t.start()

    # -- the scripted operator --------------------------------------------------------------------------
    def host_is_up(self) -> bool:
        """What the person waits for before starting: the arm's program running, the forearm holding."""
        if self.ur is not None and not self.ur.controller.program_running:
            return False
        if self.forearm is not None:
            try:
                if not all(self.forearm.register(i, "torque_enable") == 1 for i in (1, 2, 3, 4)):
                    return False
            except (KeyError, ValueError):
                return False
        return True

    def start_operator(self, task=None, feedback=None, seed=None) -> dict:
        from glovity.world.operator import Operator, OperatorConfig

        if self.operator is not None and self.operator.result is None:
            raise ValueError('operator: a run is already on (send {"operator": "stop"} first)')
        c = self.config
        task = task or c.operator or c.task
        if task != c.task:
            raise ValueError(f"task: this world is the {c.task} scene, not {task}")
        cfg = OperatorConfig(
            task=task,
            feedback=c.feedback if feedback is None else bool(feedback),
            seed=(c.seed if c.operator_seed is None else c.operator_seed) if seed is None else int(seed),
        )
        self.operator = Operator(cfg, TwinSenses(self), TwinBody(self))
        self._person.wrist_p = self.operator.wrist_p.copy()
        return {"ok": True, "task": task, "feedback": cfg.feedback, "seed": cfg.seed}

    def stop_operator(self) -> dict:
        o = self.operator
        if o is not None and o.result is None:
            o._finish(self.world.time_s)
        return {"ok": True, **self.operator_status()}

    def _operator_done(self, result: dict) -> None:
        self.operator_results.append(result)
        log.info("operator: %s", json.dumps({k: result[k] for k in ("task", "feedback", "success", "failure")}))

    # -- stop ---------------------------------------------------------------------------------------------
    def _stop_camera(self) -> None:
        p = self.camera_proc
        if p is not None:
            if p.poll() is None:
                p.terminate()
                try:
                    p.wait(5.0)
                except Exception:  # noqa: BLE001 - a renderer that hangs is killed
                    p.kill()
                    p.wait(5.0)
            for f in (p.stdin, p.stdout, getattr(p, "_glovity_stderr", None)):
                if f is not None:
                    f.close()
            self.camera_proc = None
        for ring in self._camera_rings.values():
            ring.owner = True  # a killed renderer cannot unlink its rings: whoever stops last does
            ring.close()
        self._camera_rings.clear()

    def stop(self) -> None:
        self._stop_camera()
        for t in self._timers:
            t.cancel()
        if self._person is not None:
            self._person.stop()
        for srv in (self.control_server, self.world_server, self.tracker):
            if srv is not None:
                srv.stop()
        for t in (self.ur, self.rh56, self.ft300, self.glove, self.forearm):
            if t is not None:
                try:
                    t.stop()
                except Exception:  # keep stopping the others
                    log.exception("world twin: stopping %s failed", t)
        if self.world is not None:
            self.world.stop()
        if self._own_dir and self.channels_dir is not None:
            try:
                os.rmdir(self.channels_dir)
            except OSError:
                pass

    def __enter__(self) -> WorldTwinHost:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def _stall(device: str, twin, on: bool) -> None:
    """The twins' stall APIs differ: normalise them (on: the device stops sending; off: it resumes)."""
    if device in ("glove", "rh56"):
        twin.stall(on)
    elif device == "ft300":
        twin.stall() if on else twin.resume()
    elif device == "forearm":
        twin.stall() if on else twin.resume()


class TwinSenses:
    """The operator's senses on the hosted twins (glovity.world.operator.Senses)."""

    def __init__(self, host: WorldTwinHost) -> None:
        self.host = host

    def felt_deg(self):
        f = self.host.forearm
        if f is None or not f.plugged:
            return None
        import numpy as np

        return np.array(f.present_positions_deg(), dtype=float)

    def erm(self):
        g = self.host.glove
        if g is None or g.rig is None:
            return None
        import numpy as np

        return np.array(g.erm_duty(), dtype=float)

    def truth(self, what: str):
        from glovity.world.lockstep import truth_of

        return truth_of(self.host.world, what)

    def task_status(self) -> dict:
        return self.host.world.task_status()

    def ft_truth(self):
        return self.host.world.ft_wrench()

    def names(self):
        return self.host.world.body_names


class TwinBody:
    """The operator's wrist (the tracker channel) and fingers (the glove twin's hand model)."""

    def __init__(self, host: WorldTwinHost) -> None:
        self.host = host

    def wrist(self, position_m, quat_wxyz, clutch: bool) -> None:
        p = self.host._person
        p.wrist_p, p.wrist_q, p.clutch = position_m, quat_wxyz, clutch

    def fingers(self, ramp_s: float = 0.4, **pose) -> None:
        g = self.host.glove
        if g is not None and g.rig is not None:
            g.set_pose(ramp_s, **pose)


class _Person(threading.Thread):
    """The person's thread: steps the operator at its rate (on the world's simulated time) and publishes
    the wrist on the tracker channel at tracker_hz, also before and after a run (the clutch open)."""

    def __init__(self, host: WorldTwinHost) -> None:
        super().__init__(name="world-operator", daemon=True)
        from glovity.world import operator as op

        self.host = host
        self.wrist_p = np.array(op.WRIST_START_TRACKER_M, dtype=float)
        self.wrist_q = np.array([1.0, 0.0, 0.0, 0.0])
        self.clutch = False
        self.error: BaseException | None = None
        self._stop_ev = threading.Event()
        self._up_since: float | None = None
        self.loop_late = 0

    def stop(self) -> None:
        self._stop_ev.set()
        if self.is_alive():
            self.join(2.0)

    def run(self) -> None:
        h = self.host
        c = h.config
        period = 1.0 / c.tracker_hz
        nxt = time.monotonic()
        try:
            while not self._stop_ev.is_set():
                now = time.monotonic()
                if (
                    c.operator is not None
                    and c.operator_start == "auto"
                    and h.operator is None
                    and not h.operator_results
                ):
                    if h.host_is_up():
                        self._up_since = self._up_since or now
                        if now - self._up_since >= 1.0:
                            h.start_operator()
                    else:
                        self._up_since = None
                o = h.operator
                if o is not None and o.result is None:
                    o.step(h.world.time_s)
                    if o.result is not None:
                        h._operator_done(o.result)
                h.tracker.publish(self.wrist_p, self.wrist_q, True, self.clutch)
                nxt += period
                delay = nxt - time.monotonic()
                if delay < -period:
                    self.loop_late += 1
                    nxt, delay = time.monotonic(), 0.0
                self._stop_ev.wait(max(0.0, delay))
        except BaseException as exc:  # surfaced in status()["errors"]
            self.error = exc
            log.exception("world twin: the operator's thread failed")


def serve_world(
    config: WorldTwinConfig, out=None, status_period_s: float = 5.0, duration_s: float | None = None, inp=None
) -> int:
    """`glovity twin world`: start, print the info line, a status line every status_period_s, serve until
    SIGINT/SIGTERM (or duration_s), stop everything, print a last {"event": "stopped"} line. Returns 130 when
    a signal stopped it (like every glovity command), 1 when the world failed, else 0.

    When stdin is a pipe, each JSON line on it is a control request (the control channel's format:
    faults, queries, the operator), answered with one JSON line on stdout; the end of the pipe stops
    the twin (its controlling process is gone). A finished operator run prints {"event": "operator", ...}."""
    import select

    from glovity.devices.arm.twin import _is_pipe
    from glovity.world.channels import dumps

    out = out or sys.stdout
    inp = inp if inp is not None else sys.stdin
    # One process, about ten Python threads (physics, five twins, the operator, the channels): a 1 ms GIL
    # switch interval (CPython's default is 5 ms) keeps a twin that has a frame due from waiting behind
    # the busy ones (measured: the FT300 twin's 100 Hz stream went stale for > 50 ms with 5 ms).
    sys.setswitchinterval(0.001)
    # before any thread starts: every thread inherits it
    priority = set_priority(config.priority, "world twin")
    priority.pop("before")
    host = WorldTwinHost(config)
    done = threading.Event()

    def _stop(signum, frame):
        done.set()

    old_int = signal.signal(signal.SIGINT, _stop)
    old_term = signal.signal(signal.SIGTERM, _stop)
    rc = 0
    stdin_ok = inp is not None and not getattr(inp, "closed", True) and _is_pipe(inp)
    try:
        host.start()
        out.write(json.dumps({**host.info(), "priority": priority}) + "\n")
        out.flush()
        t_end = None if duration_s is None else time.monotonic() + duration_s
        next_status = time.monotonic() + status_period_s
        reported = 0
        while not done.is_set():
            if stdin_ok:
                try:
                    ready, _, _ = select.select([inp], [], [], 0.1)
                except (OSError, ValueError):
                    stdin_ok, ready = False, []
                if ready:
                    line = inp.readline()
                    if not line:
                        break  # the controlling process closed the pipe
                    out.write(dumps(_control_line(host, line)).decode())
                    out.flush()
            elif done.wait(0.1):
                break
            now = time.monotonic()
            if not host.healthy():
                print(f"glovity: twin world failed: {json.dumps(host.status())}", file=sys.stderr)
                rc = 1
                break
            while reported < len(host.operator_results):
                out.write(dumps({"event": "operator", **host.operator_results[reported]}).decode())
                out.flush()
                reported += 1
            if now >= next_status:
                out.write(json.dumps(host.status()) + "\n")
                out.flush()
                next_status += status_period_s
            if t_end is not None and now >= t_end:
                break
    finally:
        # A stop that hangs (a twin's thread that never ends) must not leave this process running with
        # nobody to stop it: once its parent is gone it is an orphan. One was found still stepping the
        # physics at half a core 40 minutes after its test ended. After STOP_TIMEOUT_S it exits anyway
        # (no hardware here; the renderer child exits with us: PR_SET_PDEATHSIG and its stdin).
        guard = threading.Timer(STOP_TIMEOUT_S, _exit_stuck, args=(STOP_TIMEOUT_S,))
        guard.daemon = True
        guard.start()
        try:
            host.stop()
        finally:
            guard.cancel()
        signal.signal(signal.SIGINT, old_int)
        signal.signal(signal.SIGTERM, old_term)
    if done.is_set() and rc == 0:
        rc = 130
    if host.world is not None:
        out.write(dumps({**host.status(), "event": "stopped"}).decode())
        out.flush()
    return rc


STOP_TIMEOUT_S = 15.0  # how long `glovity twin world` waits for its twins to stop before it exits anyway


def _exit_stuck(timeout_s: float) -> None:
    try:
        print(
            f"glovity: twin world: stopping took more than {timeout_s:g} s (a twin's thread did not end); "
            "exiting without it",
            file=sys.stderr,
            flush=True,
        )
    except (OSError, ValueError):  # stderr is gone with the parent: exit all the same
        pass
    os._exit(1)


def _control_line(host: WorldTwinHost, line: str) -> dict:
    try:
        msg = json.loads(line)
        if not isinstance(msg, dict):
            raise ValueError("expected a JSON object")
        return host.handle_control(msg)
    except (ValueError, KeyError, TypeError) as exc:
        return {"ok": False, "error": str(exc)}
