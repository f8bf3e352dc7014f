"""The twins a rig config can run on (`[twin]`), started and stopped by the runtime.

- `WorldTwinProcess`: `glovity twin world ...` in its own process ("the physical world and the person in
  it": the MuJoCo world, the UR controller, FT300, RH56, glove and forearm twins, the scripted operator and
  the local channels). Its JSON start-up line gives every port and channel; its stdout lines (status,
  operator results, the last "stopped" line) are drained on a thread; its stdin is a pipe, so it stops
  when this process goes away, and it gets SIGTERM from the kernel if this process is killed (Linux
  PR_SET_PDEATHSIG). `stop()` sends SIGTERM and waits (SIGKILL after a timeout).
- `DeviceTwins`: each device's own twin in this process (`kind = "devices"`: `glovity hand run --twin`,
  `glovity wrench run --twin`): the glove twin (real firmware on emulated sensors), the RH56 twin with a
  virtual object, the FT300 twin with a scripted contact, the forearm twin.
- `start_twin_process(device, args)`: one `glovity twin <device>` process (its JSON line, its stderr kept).
"""

from __future__ import annotations

import ctypes
import json
import logging
import os
import select
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass

from glovity.errors import DeviceError
from glovity.runtime.clock import now

log = logging.getLogger(__name__)

_PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:  # pragma: no cover - runs in the child between fork and exec
    """The twin gets SIGTERM when the process that started it dies, even by SIGKILL (Linux)."""
    try:
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
    except (OSError, AttributeError):
        pass


def _stderr_tail(f, n: int = 600) -> str:
    if f is None:
        return ""
    try:
        f.flush()
        f.seek(0)
        return f.read().decode("utf-8", "replace").strip()[-n:]
    except (OSError, ValueError):
        return ""


@dataclass
class TwinProcess:
    device: str
    proc: subprocess.Popen
    info: dict
    stderr: object = None  # a temporary file: a pipe nobody reads could fill and stall the twin
    stopped: bool = False  # stop() was called (a twin that exits on its own has died)

    @property
    def port(self) -> str:
        return self.info["port"]

    @property
    def pid(self) -> int:
        return self.proc.pid

    def stderr_tail(self, n: int = 400) -> str:
        return _stderr_tail(self.stderr, n)

    def died(self) -> str | None:
        """Why the twin is gone although nobody stopped it (None while it runs)."""
        rc = self.proc.poll()
        if rc is None or self.stopped:
            return None
        tail = self.stderr_tail()
        return f"twin {self.device} (pid {self.pid}) exited with code {rc}" + (f": {tail}" if tail else "")

    def stop(self, timeout_s: float = 5.0) -> int | None:
        """SIGTERM, then SIGKILL after timeout_s; returns the exit code."""
        self.stopped = True
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout_s)
        return self.proc.returncode


def start_twin_process(
    device: str, args: list[str] | None = None, timeout_s: float = 20.0, stdin_pipe: bool = False
) -> TwinProcess:
    """Run `glovity twin DEVICE ARGS...` and wait for its JSON line."""
    cmd = [sys.executable, "-m", "glovity", "twin", device, *(args or [])]
    err = tempfile.TemporaryFile()
    proc = subprocess.Popen(
        cmd,
        stdin=subprocess.PIPE if stdin_pipe else subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=err,
        text=True,
        env=dict(os.environ, PYTHONUNBUFFERED="1"),
        preexec_fn=_die_with_parent,
    )
    tp = TwinProcess(device, proc, {}, err)
    deadline = time.monotonic() + timeout_s
    line = ""
    while time.monotonic() < deadline:
        r, _, _ = select.select([proc.stdout], [], [], 0.2)
        if r:
            line = proc.stdout.readline()
            if line.strip().startswith("{"):
                break
            line = ""
            continue
        if proc.poll() is not None:
            break
    if not line:
        tp.stop()
        raise DeviceError(f"twin {device} did not start ({' '.join(cmd)}): {tp.stderr_tail()}")
    try:
        tp.info = json.loads(line)
    except ValueError as exc:
        tp.stop()
        raise DeviceError(f"twin {device}: its start-up line is not JSON ({exc}): {line[:200]!r}") from exc
    return tp


class WorldTwinProcess:
    """`glovity twin world` for a rig config's [twin] (kind "world")."""

    def __init__(self, twin, devices: list[str], camera=None) -> None:
        self.config = twin
        self.devices = devices
        self.camera = camera  # the rig config's [camera]: kind "twin" starts the twin's renderer
        self.tp: TwinProcess | None = None
        self.events: list[dict] = []  # every non-status line (operator results, "stopped", replies)
        self.last_status: dict | None = None
        self.stopped_event: dict | None = None
        self._lock = threading.Lock()
        self._reader: threading.Thread | None = None

    def args(self) -> list[str]:
        c = self.config
        out = [
            "--task",
            c.task,
            "--seed",
            str(c.seed),
            "--address",
            c.address,
            "--devices",
            ",".join(self.devices),
            "--glove-loop-hz",
            str(c.glove_loop_hz),
            "--arm-start",
            c.arm_start,
            "--print-hz",
            "1",
            "--priority",
            c.priority,
        ]
        if c.operator != "none":
            out += ["--operator", c.operator, "--feedback", "on" if c.feedback else "off"]
            out += ["--operator-start", c.operator_start]
        cam = self.camera
        if cam is not None and cam.kind == "twin":
            out += ["--camera", cam.twin_camera, "--camera-fps", f"{cam.fps:g}"]
            out += ["--camera-width", str(cam.width), "--camera-height", str(cam.height)]
        return out

    def start(self) -> dict:
        self.tp = start_twin_process("world", self.args(), timeout_s=self.config.start_timeout_s, stdin_pipe=True)
        self._reader = threading.Thread(target=self._drain, name="twin-world-out", daemon=True)
        self._reader.start()
        return self.tp.info

    @property
    def info(self) -> dict:
        return {} if self.tp is None else self.tp.info

    @property
    def pid(self) -> int | None:
        return None if self.tp is None else self.tp.pid

    def _drain(self) -> None:
        tp = self.tp
        for line in tp.proc.stdout:
            try:
                msg = json.loads(line)
            except ValueError:
                continue
            with self._lock:
                if msg.get("event") == "status":
                    self.last_status = msg
                else:
                    self.events.append(msg)
                    del self.events[:-500]
                    if msg.get("event") == "stopped":
                        self.stopped_event = msg

    def operator_results(self) -> list[dict]:
        with self._lock:
            return [e for e in self.events if e.get("event") == "operator"]

    def died(self) -> str | None:
        return None if self.tp is None else self.tp.died()

    def stop(self, timeout_s: float = 20.0) -> dict | None:
        """SIGTERM, wait; returns the twin's last {"event": "stopped"} line (None if it never printed one)."""
        if self.tp is None:
            return None
        rc = self.tp.stop(timeout_s)
        if self._reader is not None:
            self._reader.join(2.0)
        with self._lock:
            ev = self.stopped_event
        if ev is None:
            log.debug("twin world exited with %s without its stopped line", rc)
        return ev

    def exit_code(self) -> int | None:
        return None if self.tp is None else self.tp.proc.returncode


class DeviceTwins:
    """In-process device twins for a rig config's [twin] kind "devices"; `ports` after start()."""

    def __init__(self, twin, devices: list[str], forearm_baud: int = 1_000_000, rh56_hand_id: int = 1) -> None:
        self.config = twin
        self.devices = devices
        self.forearm_baud = forearm_baud
        self.rh56_hand_id = rh56_hand_id
        self.twins: dict[str, object] = {}
        self.ports: dict[str, str] = {}

    def start(self) -> dict[str, str]:
        c = self.config
        try:
            if "glove" in self.devices:
                from glovity.devices.glove.twin import GloveTwin

                t = GloveTwin(loop_hz=c.glove_loop_hz, motion=c.glove_motion)
                self.ports["glove"] = t.start()
                self.twins["glove"] = t
            if "rh56" in self.devices:
                from glovity.devices.rh56.twin import RH56Twin, VirtualObject

                obj = {"none": None, "cylinder": VirtualObject.cylinder(), "card": VirtualObject.card()}[c.hand_object]
                t = RH56Twin(hand_id=self.rh56_hand_id, obj=obj)
                t.start()
                self.twins["rh56"], self.ports["rh56"] = t, t.path
            if "ft300" in self.devices:
                from glovity.devices.ft300.twin import FT300Twin, scripted_contact

                t = FT300Twin(wrench_fn=scripted_contact if c.ft_contact == "scripted" else None, noise_force_n=0.05)
                t.start()
                self.twins["ft300"], self.ports["ft300"] = t, t.path
            if "forearm" in self.devices:
                from glovity.devices.forearm.twin import ForearmTwin

                t = ForearmTwin(baud=self.forearm_baud, return_delay_time=0)
                t.start()
                self.twins["forearm"], self.ports["forearm"] = t, t.path
        except BaseException:
            self.stop()
            raise
        return self.ports

    def died(self) -> str | None:
        for name, t in self.twins.items():
            err = getattr(t, "error", None)
            if err is not None:
                return f"twin {name} (in-process) failed: {err}"
        return None

    def stop(self) -> None:
        for name, t in reversed(list(self.twins.items())):
            try:
                t.stop()
            except Exception as exc:  # noqa: BLE001 - every twin is stopped
                log.warning("stopping twin %s failed: %s", name, exc)
        self.twins.clear()


def wait_until(pred, timeout_s: float, period_s: float = 0.02) -> bool:
    deadline = now() + timeout_s
    while now() < deadline:
        if pred():
            return True
        time.sleep(period_s)
    return bool(pred())
