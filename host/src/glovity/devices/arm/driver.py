"""UR5e driver on ur_rtde: state from RTDEReceiveInterface, motion through RTDEControlInterface.

    with URDriver(URDriverConfig(host="192.168.1.10"), force_guard=ForceLimit(cfg)) as arm:
        arm.set_target_q(q, t_s)          # or set_target_pose(pose, t_s): IK here, nearest the last target
        arm.note_force(wrench_ft, t_s)    # compensated FT300 wrench: over the limit -> the arm stops
        st = arm.status()                 # state, joints, TCP pose and force, safety bits, fault text
        arm.resume()                      # after a stop (force, protective, e-stop, reconnect)

A servo process (driver_proc.py, why it is a process is explained there) owns ur_rtde's two
interfaces and runs servoJ (or servoL) at servo_rate_hz on its main thread: it interpolates the
latest targets (they arrive at ~100 Hz), ramps the command toward them under the driver's joint
speed and acceleration limits (ramp.py), and never jumps: the first command is the arm's current
joints, and after any stop it holds until `resume()` and a fresh target. This object runs a
supervisor thread: it starts the servo process when the controller's ports answer, relays status,
and after a loss reports the fault (address, device, fix) and starts a new one when the
controller is back. close() (also on exit, error, Ctrl-C and SIGTERM through the context manager
and the CLI's handler) runs servoStop and stopScript and reads back that the script ended and
the joints are still.
"""

from __future__ import annotations

import logging
import socket
import subprocess
import sys
import threading
import time
from dataclasses import asdict, dataclass, field
from typing import Literal, Protocol

import numpy as np

from glovity.config import bounded, check_fields
from glovity.devices.arm import kinematics as kin
from glovity.devices.health import Health
from glovity.errors import ConfigError, DeviceError, require_package

log = logging.getLogger(__name__)

# ur_rtde's accepted ranges (rtde_control_interface.h)
LOOKAHEAD_RANGE_S = (0.03, 0.2)
GAIN_RANGE = (100.0, 2000.0)


@dataclass
class URDriverConfig:
    """The UR5e driver.

    host:                   controller address (a twin: 127.0.0.x)
    mode:                   "servoj" (joints from our IK) or "servol" (the ramped command sent as a TCP pose;
                            the controller does the IK)
    servo_rate_hz:          servo loop and RTDE rate (500 on the e-Series)
    lookahead_time_s:       servoj/servol lookahead, 0.03..0.2 s: larger = smoother, slower to react
    gain:                   servoj/servol position gain, 100..2000: larger = stiffer tracking
    interp_delay_s:         targets are interpolated this far in the past (about one target period, 100 Hz -> 0.01 s,
                            plus jitter), so the command moves between two known targets instead of stepping
    target_timeout_s:       a target older than this is not followed: the arm holds
    joint_speed_max_rad_s:  the driver's ramp: joint speed limit of the command (rad/s)
    joint_acc_max_rad_s2:   the driver's ramp: joint acceleration limit of the command (rad/s^2)
    tcp_offset:             TCP [x,y,z,rx,ry,rz] in the flange frame (m, rotation vector); set on the controller too
    state_timeout_s:        no new RTDE state for this long = stalled stream: the connection is dropped and reopened
    reconnect_period_s:     how often a lost controller is probed
    probe_timeout_s:        TCP probe of the three ports before ur_rtde's constructors (which have no timeout)
    watchdog_min_hz:        ur_rtde setWatchdog: the controller stops the script if commands stop arriving (0 = off)
    stop_decel_m_s2:        servoStop deceleration on close (m/s^2)
    """

    host: str = "127.0.0.1"
    mode: Literal["servoj", "servol"] = "servoj"
    servo_rate_hz: float = bounded(500.0, 10.0, 500.0, "Hz")
    lookahead_time_s: float = bounded(0.1, *LOOKAHEAD_RANGE_S, "s")
    gain: float = bounded(300.0, *GAIN_RANGE)
    interp_delay_s: float = bounded(0.015, 0.0, 0.2, "s")
    target_timeout_s: float = bounded(0.2, 0.01, 5.0, "s")
    joint_speed_max_rad_s: float = bounded(1.0, 0.01, 3.14, "rad/s")
    joint_acc_max_rad_s2: float = bounded(4.0, 0.1, 40.0, "rad/s^2")
    tcp_offset: tuple[float, ...] = bounded((0.0,) * 6, -4.0, 4.0, "m, rad")
    state_timeout_s: float = bounded(0.3, 0.05, 5.0, "s")
    reconnect_period_s: float = bounded(0.5, 0.05, 60.0, "s")
    probe_timeout_s: float = bounded(0.5, 0.05, 10.0, "s")
    watchdog_min_hz: float = bounded(10.0, 0.0, 500.0, "Hz")
    stop_decel_m_s2: float = bounded(4.0, 0.1, 150.0, "m/s^2")

    def validate(self) -> None:
        check_fields(self, "arm")
        if self.mode not in ("servoj", "servol"):
            raise ConfigError(f"arm.mode: must be 'servoj' or 'servol', got {self.mode!r}")
        if len(self.tcp_offset) != 6:
            raise ConfigError(f"arm.tcp_offset: expected 6 values [x,y,z,rx,ry,rz], got {len(self.tcp_offset)}")
        if not self.host:
            raise ConfigError("arm.host: empty; give the controller's address")


class ForceGuard(Protocol):
    """Decides whether a wrench must stop the arm (paths.arm_limits.ForceLimit implements it)."""

    def check(self, wrench_ft, tcp_force, t_s: float) -> str | None: ...


@dataclass(frozen=True)
class ArmStatus:
    """A snapshot. state: connecting | connected | running | holding | force_stop | protective_stop |
    emergency_stop | robot_not_running | restarting_program | monitoring | lost | closed."""

    state: str
    host: str
    t_s: float = 0.0
    connected: bool = False
    program_running: bool = False
    q_rad: np.ndarray | None = None
    qd_rad_s: np.ndarray | None = None
    tcp_pose: np.ndarray | None = None
    tcp_force: np.ndarray | None = None
    q_command: np.ndarray | None = None
    robot_mode: int = 0
    safety_mode: int = 0
    safety_status_bits: int = 0
    runtime_state: int = 0
    needs_resume: bool = False
    hold_reason: str | None = None
    force_stop: dict | None = None
    fault: str | None = None
    controller_time_s: float = -1.0
    reconnects: int = 0
    ticks: int = 0
    late_ticks: int = 0
    t_tick_s: float = 0.0  # start of the servo tick that computed q_command (time.monotonic())

    @property
    def protective_stopped(self) -> bool:
        return bool(self.safety_status_bits & (1 << 2))

    @property
    def emergency_stopped(self) -> bool:
        return bool(self.safety_status_bits & ((1 << 5) | (1 << 6) | (1 << 7)))

    @property
    def ok(self) -> bool:
        """Connected, the script running, no stop: targets are followed (after resume if needed)."""
        return self.state in ("running", "holding") and self.program_running

    def to_dict(self) -> dict:
        d = asdict(self)
        for k, v in d.items():
            if isinstance(v, np.ndarray):
                d[k] = [float(x) for x in v]
        d["protective_stopped"] = self.protective_stopped
        d["emergency_stopped"] = self.emergency_stopped
        return d


def _arr(v):
    return None if v is None else np.array(v, dtype=float)


@dataclass
class _Child:
    proc: subprocess.Popen
    conn: object
    started_s: float
    last_msg_s: float
    closed_result: dict | None = None
    stats_reply: dict | None = None
    stats_event: threading.Event = field(default_factory=threading.Event)


class URDriver:
    """The UR5e on ur_rtde (see the module docstring). control=False: state only (`glovity arm monitor`)."""

    device = "UR5e"

    def __init__(self, config: URDriverConfig | None = None, force_guard: ForceGuard | None = None, control=True):
        self.config = config or URDriverConfig()
        self.config.validate()
        self.guard = force_guard
        self.control = control
        self._lock = threading.Lock()
        self._send_lock = threading.Lock()
        self._status = ArmStatus("disconnected", self.config.host)
        self._changed = threading.Condition(self._lock)
        self._child: _Child | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._reconnects = -1
        self._fault: str | None = None
        self._last_q_target: np.ndarray | None = None
        self._force_latched: dict | None = None
        self.left_safe: bool | None = None
        self.left_safe_detail = ""
        self.health = Health(self.device, self.config.host)
        self._status_listeners: list = []  # fn(ArmStatus) on the supervisor thread (the recorder's arm stream)

    def add_status_listener(self, fn) -> None:
        """fn(ArmStatus) for every status the servo process relays (about 100 Hz); keep it short."""
        self._status_listeners.append(fn)

    def remove_status_listener(self, fn) -> None:
        if fn in self._status_listeners:
            self._status_listeners.remove(fn)

    # -- lifecycle ---------------------------------------------------------------------
    def connect(self, timeout_s: float = 20.0) -> URDriver:
        """Start the supervisor and wait until the arm reports a state (or raise with the fault)."""
        require_package("rtde_control", "ur", "The UR5e driver")
        self._stop.clear()
        self._thread = threading.Thread(target=self._supervise, name=f"ur-driver-{self.config.host}", daemon=True)
        self._thread.start()
        # Connected, or the very first probe failed (a wrong address or a controller that is off):
        # say so now instead of after the timeout.
        st = self.wait_for(
            lambda s: (
                s.connected
                or s.state not in ("disconnected", "connecting", "lost")
                or (s.state == "lost" and self._reconnects < 0)
            ),
            timeout_s,
        )
        if st is None or not st.connected:
            fault = self.status().fault or f"UR5e at {self.config.host}: no answer on ports 30004/29999/30003"
            self.close()
            raise DeviceError(
                f"{fault.split('; the arm path holds')[0]}; check the address and that the controller is on and in "
                f"Remote Control (no robot? start a twin: glovity twin ur --address {self.config.host})"
            )
        return self

    def close(self, timeout_s: float = 10.0) -> None:
        """servoStop + stopScript (read back), disconnect, stop the supervisor. Idempotent."""
        self._stop.set()
        # The supervisor first (it may be starting a servo process right now), then the servo process.
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout_s)
        child = self._child
        if child is not None:
            self._send(("close",))
            deadline = time.monotonic() + timeout_s
            while child.proc.poll() is None and time.monotonic() < deadline:
                self._drain(child)
                time.sleep(0.01)
            if child.proc.poll() is None:
                log.error("UR5e at %s: servo process did not exit; killing it", self.config.host)
                child.proc.kill()
                child.proc.wait(2.0)
            self._drain(child)
            if child.closed_result is not None:
                self.left_safe = bool(child.closed_result["left_safe"])
                self.left_safe_detail = child.closed_result["detail"]
                lvl = logging.INFO if self.left_safe else logging.ERROR
                log.log(lvl, "UR5e at %s: closed: %s", self.config.host, self.left_safe_detail)
        self._child = None
        self._set_status(ArmStatus("closed", self.config.host, t_s=time.monotonic(), fault=self._fault))

    def __enter__(self) -> URDriver:
        return self.connect()

    def __exit__(self, *exc) -> None:
        self.close()

    # -- commands ------------------------------------------------------------------------
    def set_target_q(self, q_rad, t_s: float | None = None) -> None:
        """Joint target (rad) valid at host time t_s (time.monotonic(); default now)."""
        q = np.asarray(q_rad, dtype=float).reshape(6)
        if not np.all(np.isfinite(q)):
            raise ValueError(f"UR5e target {q} is not finite")
        bad = kin.UR5E_JOINT_LIMITS.violations(q)
        if bad:
            raise kin.IKError(f"UR5e target joints {[j + 1 for j in bad]} outside the joint range", ("joint_limit",))
        self._last_q_target = q
        self._send(("q", time.monotonic() if t_s is None else float(t_s), tuple(q)))

    def set_target_pose(self, pose, t_s: float | None = None) -> np.ndarray:
        """TCP pose [x,y,z,rx,ry,rz] in base: IK here (nearest the last target), then set_target_q.
        Returns the joints; raises kinematics.IKError (unreachable, singular, joint limit)."""
        near = self._last_q_target
        st = self.status()
        if near is None or st.needs_resume:
            near = st.q_command if st.q_command is not None else st.q_rad
        if near is None:
            raise DeviceError(f"UR5e at {self.config.host}: no joint state yet; wait for the connection")
        q = kin.ik(pose, near, tcp_offset=self.config.tcp_offset)
        self.set_target_q(q, t_s)
        return q

    def note_force(self, wrench_ft, t_s: float) -> str | None:
        """Hand a compensated FT300 wrench to the force guard; over the limit the servo process freezes
        the command at its next tick (within one servo period). Returns the reason when it stops."""
        if self.guard is None:
            return None
        reason = self.guard.check(np.asarray(wrench_ft, dtype=float), None, t_s)
        if reason is not None and self._force_latched is None:
            latched = {"reason": reason, "t_sample_s": float(t_s)}
            self._force_latched = latched
            latched["t_in_pipe_s"] = self._send(("force_stop", reason, float(t_s), time.monotonic()), stamp_sent=True)
            log.warning("UR5e at %s: force limit: %s", self.config.host, reason)
        return reason

    def hold(self, reason: str) -> None:
        """Hold the current command until resume() (the clutch is released, the operator paused...)."""
        self._send(("hold", reason))

    def resume(self) -> None:
        """Clear a hold or stop (force, protective after unlock, reconnect) and follow fresh targets again:
        only targets stamped after this call are followed, starting from where the arm is."""
        self._force_latched = None
        self._last_q_target = None
        self._send(("resume",))

    def servo_stats(self, timeout_s: float = 2.0) -> dict | None:
        """The servo loop's measured periods (s) and late ticks, from the servo process."""
        child = self._child
        if child is None:
            return None
        child.stats_event.clear()
        self._send(("stats",))
        if child.stats_event.wait(timeout_s):
            return child.stats_reply
        return None

    # -- status --------------------------------------------------------------------------
    def status(self) -> ArmStatus:
        with self._lock:
            return self._status

    def wait_for(self, pred, timeout_s: float) -> ArmStatus | None:
        """Wait until pred(status) holds; returns the status or None on timeout."""
        deadline = time.monotonic() + timeout_s
        with self._changed:
            while True:
                if pred(self._status):
                    return self._status
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._changed.wait(min(left, 0.05))

    def _set_status(self, st: ArmStatus) -> None:
        with self._changed:
            self._status = st
            self._changed.notify_all()
        self._report_health(st)
        for fn in list(self._status_listeners):
            try:
                fn(st)
            except Exception:  # noqa: BLE001 - an observer never stops the supervisor
                log.exception("UR5e status listener failed")

    def _report_health(self, st: ArmStatus) -> None:
        """The shared fault model (devices.health): OK while the link works, LOST, FAULT for the
        controller's own stops (they need the operator), CLOSED."""
        h, host = self.health, self.config.host
        if st.state in ("running", "holding", "monitoring", "connected", "force_stop"):
            h.ok()
        elif st.state == "lost":
            h.lost(st.fault or f"UR5e at {host}: connection lost")
        elif st.state in ("protective_stop", "emergency_stop"):
            what = "protective stop" if st.state == "protective_stop" else "emergency stop"
            fix = (
                "find the cause, then unlock it on the pendant or with `glovity arm unlock --host " + host + "`"
                if st.state == "protective_stop"
                else "release the e-stop, then power on and release the brakes (pendant or dashboard)"
            )
            h.fault(
                f"UR5e at {host}: {what} (safety status bits {st.safety_status_bits:#x}); {fix}; the arm path "
                "waits for re-engage"
            )
        elif st.state == "robot_not_running":
            h.fault(f"UR5e at {host}: robot mode {st.robot_mode} (not RUNNING): power on and release the brakes")
        elif st.state == "closed":
            h.closed()

    # -- the supervisor ---------------------------------------------------------------
    def _send(self, msg, stamp_sent: bool = False) -> float | None:
        """Send to the servo process; returns the time the message was in the pipe (after the write), None
        when it could not be sent. With stamp_sent the message carries the time just before the write:
        the two bracket the write (this thread can be descheduled between stamping and writing, and the
        servo loop can start a tick in between, which must not count as having missed the message)."""
        child = self._child
        if child is None:
            return None
        with self._send_lock:
            try:
                if stamp_sent:
                    msg = (*msg[:3], time.monotonic())
                child.conn.send(msg)
            except (OSError, ValueError, BrokenPipeError):
                return None
            return time.monotonic()

    def _probe(self) -> str | None:
        ports = (30004, 29999, 30003) if self.control else (30004,)
        for port in ports:
            try:
                with socket.create_connection((self.config.host, port), timeout=self.config.probe_timeout_s):
                    pass
            except OSError as exc:
                return f"port {port}: {exc.strerror or exc}"
        return None

    def _spawn(self) -> None:
        # A plain interpreter, not multiprocessing: 'spawn' would re-import the caller's __main__
        # (scripts without a main guard would start themselves again), and 'fork' copies the
        # caller's threads' locks.
        from multiprocessing.connection import Connection

        ours, theirs = socket.socketpair()
        proc = subprocess.Popen(
            [sys.executable, "-m", "glovity.devices.arm.driver_proc", str(theirs.fileno())],
            pass_fds=(theirs.fileno(),),
            stdin=subprocess.DEVNULL,
        )
        theirs.close()
        conn = Connection(ours.detach())
        conn.send(("init", asdict(self.config), self.guard, self.control, self._reconnects >= 0))
        now = time.monotonic()
        self._child = _Child(proc, conn, now, now)
        self._reconnects += 1
        self._set_status(self._from_child({}, "connecting"))

    def _from_child(self, d: dict, state: str | None = None) -> ArmStatus:
        state = state or d.get("state", "connecting")
        fault = d.get("fault") or (self._fault if state in ("lost", "connecting", "disconnected") else None)
        return ArmStatus(
            state=state,
            host=self.config.host,
            t_s=d.get("t_s", time.monotonic()),
            connected=state not in ("connecting", "lost", "disconnected", "closed"),
            program_running=bool(d.get("program_running", False)),
            q_rad=_arr(d.get("q")),
            qd_rad_s=_arr(d.get("qd")),
            tcp_pose=_arr(d.get("tcp_pose")),
            tcp_force=_arr(d.get("tcp_force")),
            q_command=_arr(d.get("q_command")),
            robot_mode=d.get("robot_mode", 0),
            safety_mode=d.get("safety_mode", 0),
            safety_status_bits=d.get("safety_status_bits", 0),
            runtime_state=d.get("runtime_state", 0),
            needs_resume=bool(d.get("needs_resume", False)) or state in ("lost", "connecting"),
            hold_reason=d.get("hold_reason"),
            force_stop=self._with_pipe_time(d.get("force_stop")),
            fault=fault,
            controller_time_s=d.get("controller_time_s", -1.0),
            reconnects=max(self._reconnects, 0),
            ticks=d.get("ticks", 0),
            late_ticks=d.get("late_ticks", 0),
            t_tick_s=d.get("t_tick_s", 0.0),
        )

    def _with_pipe_time(self, fs: dict | None) -> dict | None:
        """The servo process's force-stop record, plus `t_in_pipe_s` (when our stop message was in the pipe,
        known only here) once it is, for a stop this driver sent."""
        latched = self._force_latched
        if fs is None or latched is None or latched.get("t_in_pipe_s") is None:
            return fs
        if fs.get("t_sample_s") != latched["t_sample_s"]:
            return fs
        return {**fs, "t_in_pipe_s": latched["t_in_pipe_s"]}

    def _drain(self, child: _Child) -> None:
        try:
            while child.conn.poll(0):
                self._on_message(child, child.conn.recv())
        except (EOFError, OSError):
            pass

    def _on_message(self, child: _Child, msg) -> None:
        child.last_msg_s = time.monotonic()
        kind = msg[0]
        if kind == "status":
            d = msg[1]
            if d.get("fault"):
                self._fault = d["fault"]
            if d.get("state") in ("running", "holding", "monitoring"):
                self._fault = None
            self._set_status(self._from_child(d))
        elif kind == "log":
            log.log(msg[1], "%s", msg[2])
        elif kind == "closed":
            child.closed_result = msg[1]
        elif kind == "stats":
            child.stats_reply = msg[1]
            child.stats_event.set()

    def _lost(self, why: str) -> None:
        prev = self.status()
        self._fault = self._fault or (
            f"UR5e at {self.config.host}: {why}; the arm path holds. Check that the controller is on and "
            f"reachable (ping {self.config.host}); the driver reconnects on its own when it answers"
        )
        self._set_status(
            ArmStatus(
                "lost",
                self.config.host,
                t_s=time.monotonic(),
                q_rad=prev.q_rad,
                tcp_pose=prev.tcp_pose,
                needs_resume=True,
                fault=self._fault,
                reconnects=max(self._reconnects, 0),
            )
        )

    def _supervise(self) -> None:
        next_try = 0.0
        while not self._stop.is_set():
            child = self._child
            if child is None:
                now = time.monotonic()
                if now < next_try:
                    self._stop.wait(min(0.05, next_try - now))
                    continue
                next_try = now + self.config.reconnect_period_s
                why = self._probe()
                if why is not None:
                    self._lost(f"controller not reachable ({why})")
                    continue
                self._spawn()
                continue
            try:
                if child.conn.poll(0.02):
                    self._on_message(child, child.conn.recv())
                    self._drain(child)
            except (EOFError, OSError):
                pass
            if self._stop.is_set():
                return
            alive = child.proc.poll() is None
            silent = time.monotonic() - child.last_msg_s
            # Connecting may take a while (process start, ur_rtde's constructors and the script upload,
            # which block the servo process); a running loop talks every 10 ms.
            starting = self.status().state in ("connecting", "connected")
            limit = 15.0 if starting else max(1.0, 3 * self.config.state_timeout_s)
            if alive and silent > limit:
                log.error("UR5e at %s: servo process silent for %.1f s; restarting it", self.config.host, silent)
                child.proc.kill()
                alive = False
            if not alive:
                child.proc.wait(1.0)
                self._drain(child)
                self._child = None
                self._lost(f"servo process ended (exit code {child.proc.returncode})")
                next_try = time.monotonic() + self.config.reconnect_period_s
