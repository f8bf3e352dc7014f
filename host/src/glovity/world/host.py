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
import signal
import sys
import threading
import time
from dataclasses import dataclass

from glovity.errors import ConfigError
from glovity.world.devices import MujocoArmBackend, world_ft300_twin, world_rh56_twin
from glovity.world.model import TASKS, WorldConfig
from glovity.world.world import World

log = logging.getLogger(__name__)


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

    def validate(self) -> None:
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
        self.ur = None
        self.arm_backend: MujocoArmBackend | None = None
        self.ur_note = ""

    def start(self) -> None:
        c = self.config
        self.world = World(WorldConfig(task=c.task, seed=c.seed))
        self.arm_backend = MujocoArmBackend(self.world)
        self.ft300 = world_ft300_twin(
            self.world,
            serial=c.ft_serial,
            noise_force_n=c.ft_noise_force_n,
            noise_torque_nm=c.ft_noise_torque_nm,
            seed=c.seed,
        )
        self.rh56 = world_rh56_twin(self.world, hand_id=c.rh56_hand_id)
        self.world.start(speed=c.speed)
        try:
            self.ft300.start()
            self.rh56.start()
            self._start_ur()
        except BaseException:
            self.stop()
            raise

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

    def info(self) -> dict:
        c = self.config
        ur = None
        if self.ur is not None:
            ur = self.ur.info()
        return {
            "device": "world",
            "task": c.task,
            "seed": c.seed,
            "address": self.ur.address if self.ur is not None else c.address,
            "physics_hz": round(1.0 / self.world.timestep_s),
            "ur": ur if ur is not None else {"available": False, "note": self.ur_note},
            "ft300": self.ft300.info(),
            "rh56": self.rh56.info(),
        }

    def status(self) -> dict:
        w = self.world
        errors = {
            name: repr(t.error) for name, t in (("ft300", self.ft300), ("rh56", self.rh56)) if getattr(t, "error", None)
        }
        return {
            "event": "status",
            "physics": w.stats.as_dict(),
            "physics_running": w.running,
            "task": w.task_status(),
            "errors": errors,
        }

    def healthy(self) -> bool:
        return self.world is not None and self.world.running and not self.status()["errors"]

    def stop(self) -> None:
        for t in (self.ur, self.rh56, self.ft300):
            if t is not None:
                try:
                    t.stop()
                except Exception:  # keep stopping the others
                    log.exception("world twin: stopping %s failed", t)
        if self.world is not None:
            self.world.stop()

    def __enter__(self) -> WorldTwinHost:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def serve_world(
    config: WorldTwinConfig, out=None, status_period_s: float = 5.0, duration_s: float | None = None
) -> int:
    """`glovity twin world`: start, print the info line, a status line every status_period_s, serve until
    SIGINT/SIGTERM (or duration_s), stop everything, print a last {"event": "stopped"} line."""
    out = out or sys.stdout
    host = WorldTwinHost(config)
    done = threading.Event()

    def _stop(signum, frame):
        done.set()

    old_int = signal.signal(signal.SIGINT, _stop)
    old_term = signal.signal(signal.SIGTERM, _stop)
    rc = 0
    try:
        host.start()
        out.write(json.dumps(host.info()) + "\n")
        out.flush()
        t_end = None if duration_s is None else time.monotonic() + duration_s
        next_status = time.monotonic() + status_period_s
        while not done.wait(0.1):
            now = time.monotonic()
            if not host.healthy():
                print(f"glovity: twin world failed: {json.dumps(host.status())}", file=sys.stderr)
                rc = 1
                break
            if now >= next_status:
                out.write(json.dumps(host.status()) + "\n")
                out.flush()
                next_status += status_period_s
            if t_end is not None and now >= t_end:
                break
    finally:
        host.stop()
        signal.signal(signal.SIGINT, old_int)
        signal.signal(signal.SIGTERM, old_term)
    if host.world is not None:
        out.write(json.dumps({**host.status(), "event": "stopped"}) + "\n")
        out.flush()
    return rc
