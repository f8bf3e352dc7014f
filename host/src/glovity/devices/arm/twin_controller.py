"""The UR controller behind the twin's sockets: robot and safety state, the rtde_control script's
register protocol, the dashboard commands and the controller's outputs. No sockets, no clocks:
the twin calls `tick()` once per 2 ms controller period and passes every message in.

What runs when ur_rtde uploads its `rtde_control` script (facts from ur_rtde 1.6.5's
scripts/rtde_control.script): every period the script reads the command id from
input_int_register_0 (plus the register offset the client injected, 0 or 24). Real-time commands
(servoJ, servoL, speedJ, speedL, ...) update the target of a motion thread and leave
output_int_register_0 at 1 (ready); any other command runs once (blocking motions take as long as
the motion), then sets output_int_register_0 to 2 (done) and waits for the client to clear the
command (0) before it reports ready again. Command 255 ends the script. The twin emulates that
loop, not URScript in general: any other program is logged as not emulated.
"""

from __future__ import annotations

import ipaddress
import logging
import math
import re
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from glovity.config import bounded, check_fields
from glovity.devices.arm import kinematics as kin
from glovity.devices.arm import twin_motion as mo
from glovity.devices.arm.backend import ArmBackend
from glovity.errors import ConfigError

log = logging.getLogger(__name__)

# robot_mode (RTDE / dashboard)
ROBOT_MODE_NAMES = {
    -1: "NO_CONTROLLER",
    0: "DISCONNECTED",
    1: "CONFIRM_SAFETY",
    2: "BOOTING",
    3: "POWER_OFF",
    4: "POWER_ON",
    5: "IDLE",
    6: "BACKDRIVE",
    7: "RUNNING",
}
POWER_OFF, POWER_ON, IDLE, RUNNING = 3, 4, 5, 7
# safety_mode
SAFETY_MODE_NAMES = {
    1: "NORMAL",
    2: "REDUCED",
    3: "PROTECTIVE_STOP",
    4: "RECOVERY",
    5: "SAFEGUARD_STOP",
    6: "SYSTEM_EMERGENCY_STOP",
    7: "ROBOT_EMERGENCY_STOP",
    8: "VIOLATION",
    9: "FAULT",
}
NORMAL, PROTECTIVE_STOP, ROBOT_EMERGENCY_STOP = 1, 3, 7
# runtime_state
STOPPING, STOPPED, PLAYING, PAUSING, PAUSED, RESUMING = 0, 1, 2, 3, 4, 5
# safety_status_bits (ur_rtde's SafetyStatus enum)
SAFETY_BIT = {
    "normal": 0,
    "reduced": 1,
    "protective_stopped": 2,
    "recovery": 3,
    "safeguard_stopped": 4,
    "system_emergency_stopped": 5,
    "robot_emergency_stopped": 6,
    "emergency_stopped": 7,
    "violation": 8,
    "fault": 9,
    "stopped_due_to_safety": 10,
}
# robot_status_bits
STATUS_POWER_ON, STATUS_PROGRAM_RUNNING = 0, 1
JOINT_MODE_RUNNING, JOINT_MODE_POWER_OFF = 253, 239

# Commands of the rtde_control script that are "real-time": processed every period, no done/clear handshake.
REALTIME_CMDS = {24, 11, 9, 10, 6, 25, 26, 27, 38, 58, 66, 67, 68, 69, 70, 71}

UR5E_START_Q = (0.0, -math.pi / 2, math.pi / 2, -math.pi / 2, -math.pi / 2, 0.0)


@dataclass
class URTwinConfig:
    """The UR controller twin.

    address:               loopback address to bind (127.0.0.x, any 127.x.y.z; "auto" picks a free 127.0.0.x)
    controller_version:    what RTDE `v` and the dashboard report; 5.11 avoids ur_rtde's
                           version-gated extra registers (5.23+) while keeping every 5.x feature it uses
    serial_number:         dashboard `get serial number` (digits only, as ur_rtde checks)
    period_s:              controller period (0.002 = the e-Series' 500 Hz)
    joint_speed_max_rad_s: per-joint speed limit of the reference (UR5e: 180 deg/s on every joint)
    joint_acc_max_rad_s2:  per-joint acceleration limit (ur_rtde accepts at most 40 rad/s^2)
    contact_force_limit_n: a backend contact force above this protective-stops the arm (150 N: the
                           e-Series' factory Normal-mode force limit as far as we know, UNCONFIRMED;
                           set your robot's)
    unlock_delay_s:        the dashboard refuses `unlock protective stop` this soon after the stop
                           (the e-Series' 5 s rule; a test may shorten it)
    remote_control:        what `is in remote control` answers (ur_rtde checks it on every address but
                           localhost and 127.0.0.1)
    q_start_rad:           joints at power-up
    tcp_offset:            active TCP [x,y,z,rx,ry,rz] in the flange frame (setTcp changes it)
    own_clock:             True: the twin ticks itself at period_s; False: a host calls tick(now_s)
    """

    address: str = "127.0.0.1"
    rtde_port: int = 30004
    dashboard_port: int = 29999
    script_port: int = 30003
    controller_version: tuple[int, int, int, int] = (5, 11, 6, 108949)
    serial_number: str = "20235500001"
    period_s: float = bounded(0.002, 0.0005, 0.01, "s")
    joint_speed_max_rad_s: tuple[float, ...] = bounded((math.pi,) * 6, 0.01, 2 * math.pi, "rad/s")
    joint_acc_max_rad_s2: tuple[float, ...] = bounded((40.0,) * 6, 0.1, 200.0, "rad/s^2")
    contact_force_limit_n: float = bounded(150.0, 1.0, 1000.0, "N")
    unlock_delay_s: float = bounded(5.0, 0.0, 60.0, "s")
    remote_control: bool = True
    q_start_rad: tuple[float, ...] = bounded(UR5E_START_Q, -2 * math.pi, 2 * math.pi, "rad")
    tcp_offset: tuple[float, ...] = bounded((0.0,) * 6, -4.0, 4.0, "m, rad")
    own_clock: bool = True

    def validate(self) -> None:
        check_fields(self, "twin")
        if self.address != "auto":
            try:
                ip = ipaddress.IPv4Address(self.address)
            except ValueError:
                ip = None
            if ip is None or not ip.is_loopback or str(ip).endswith(".0") or str(ip).endswith(".255"):
                raise ConfigError(
                    f"twin.address: the twin binds loopback only (127.0.0.x, any 127.x.y.z, or auto), got {self.address!r}"
                )
        if not self.serial_number.isdigit():
            raise ConfigError(f"twin.serial_number: digits only (ur_rtde checks), got {self.serial_number!r}")
        for name in ("joint_speed_max_rad_s", "joint_acc_max_rad_s2", "q_start_rad", "tcp_offset"):
            if len(getattr(self, name)) != 6:
                raise ConfigError(f"twin.{name}: expected 6 values, got {len(getattr(self, name))}")

    @property
    def version_string(self) -> str:
        return ".".join(str(v) for v in self.controller_version)


@dataclass
class _Watchdog:
    variable: str
    min_hz: float
    last_update_s: float


@dataclass
class RtdeControlProgram:
    """State of the emulated rtde_control script (one upload = one instance)."""

    int_offset: int = 0
    float_offset: int = 0
    path_segments: list = field(default_factory=list)
    executing_cmd: bool = False
    blocking: mo.Motion | None = None
    blocking_cmd: int = 0
    stop_type: int = 0  # the script's global: 0 stopj, 1 stopl (set by async stops only)
    async_wr_count: int = 0
    async_op_id: int = 0


_SCRIPT_REQUIRED = ("def rtde_cmd():", "def process_cmd(cmd):", "signal_ready()")
_OFFSET_RE = re.compile(r"global reg_offset_(float|int) = #[^\n]*register offset\n?\s*(\d+)")
_PATH_RE = re.compile(r"^\s*(movej|movel|movep)\((p?)\[([^\]]*)\](.*)\)\s*$")
_KW_RE = re.compile(r"\b([avr])\s*=\s*([-+0-9.eE]+)")


def parse_control_script(text: str) -> RtdeControlProgram | None:
    """The register offsets and injected path of ur_rtde's rtde_control script; None if `text` is not it."""
    if not all(s in text for s in _SCRIPT_REQUIRED):
        return None
    prog = RtdeControlProgram()
    for kind, value in _OFFSET_RE.findall(text):
        if kind == "int":
            prog.int_offset = int(value)
        else:
            prog.float_offset = int(value)
    body = text.split("def exec_move_path():", 1)[1].split("\n    end", 1)[0] if "def exec_move_path" in text else ""
    for line in body.splitlines():
        m = _PATH_RE.match(line)
        if not m:
            continue
        kind, is_pose, vals, rest = m.groups()
        target = [float(v) for v in vals.split(",")]
        kw = {k: float(v) for k, v in _KW_RE.findall(rest)}
        prog.path_segments.append(
            ("movej" if kind == "movej" and not is_pose else "movel", target, kw.get("v", 1.05), kw.get("a", 1.4))
        )
    return prog


class _MotionCtx:
    """What motion generators may ask the controller."""

    def __init__(self, ctrl: URController):
        self.c = ctrl

    @property
    def now_s(self) -> float:
        return self.c.time_s

    def tcp_jacobian(self, q):
        return kin.jacobian(q, self.c.tcp_offset)

    def tcp_matrix(self, q):
        return kin.pose_to_matrix(kin.fk_pose(q, self.c.tcp_offset))

    def ik(self, target, q_near):
        return kin.ik(target, q_near, tcp_offset=self.c.tcp_offset)


class URController:
    """The controller state machine. Every public method is called with the twin's lock held."""

    def __init__(self, config: URTwinConfig, backend: ArmBackend):
        self.cfg = config
        self.backend = backend
        self.lim = mo.DynLimits(np.array(config.joint_speed_max_rad_s), np.array(config.joint_acc_max_rad_s2))
        self.ctx = _MotionCtx(self)
        self.time_s = 0.0
        self.ticks = 0
        st = backend.read()
        self.q_ref = np.array(st.q_rad, dtype=float)
        self.qd_ref = np.zeros(6)
        self.qdd_ref = np.zeros(6)
        self.state = st
        self.robot_mode = RUNNING
        self.safety_mode = NORMAL
        self.runtime_state = STOPPED
        self.program: RtdeControlProgram | None = None
        self.motion: mo.Motion = mo.Hold()
        self.servo: mo.Servo | None = None
        self.speed: mo.Motion | None = None
        self.async_move: mo.Motion | None = None
        self.tcp_offset = np.array(config.tcp_offset, dtype=float)
        self.ft_zero = np.zeros(6)
        self.payload_kg = 0.0
        self.payload_cog = np.zeros(3)
        self.inputs: dict[str, object] = {}
        self.input_update_s: dict[str, float] = {}
        self.out_int = [0] * 48
        self.out_double = [0.0] * 48
        self.watchdog: _Watchdog | None = None
        self.protective_stop_s: float | None = None
        self.last_stop_reason = ""
        self.q_history: deque = deque(maxlen=1000)
        self.execution_time_s = 0.0
        self._warned: set[str] = set()
        self.events: deque = deque(maxlen=200)  # (time_s, text): what happened, for tests and the log

    # -- helpers ----------------------------------------------------------------
    def note(self, text: str, level: int = logging.INFO) -> None:
        self.events.append((self.time_s, text))
        log.log(level, "UR twin %s: %s", self.cfg.address, text)

    def not_emulated(self, what: str) -> None:
        if what not in self._warned:
            self._warned.add(what)
            self.note(f"not emulated: {what}", logging.WARNING)

    def _in_int(self, i: int) -> int:
        return int(self.inputs.get(f"input_int_register_{i + self.program.int_offset}", 0))

    def _in_float(self, i: int) -> float:
        return float(self.inputs.get(f"input_double_register_{i + self.program.float_offset}", 0.0))

    def _in_vec(self, i: int) -> np.ndarray:
        return np.array([self._in_float(i + k) for k in range(6)])

    def _out_int(self, i: int, v: int) -> None:
        self.out_int[i + self.program.int_offset] = int(v)

    def _out_vec(self, i: int, v) -> None:
        for k in range(6):
            self.out_double[i + k + self.program.float_offset] = float(v[k])

    @property
    def program_running(self) -> bool:
        return self.runtime_state == PLAYING

    @property
    def motion_allowed(self) -> bool:
        return self.robot_mode == RUNNING and self.safety_mode in (NORMAL, 2)

    # -- inputs from RTDE clients -------------------------------------------------
    def apply_inputs(self, values: dict) -> None:
        self.inputs.update(values)
        for name in values:
            self.input_update_s[name] = self.time_s

    # -- programs ---------------------------------------------------------------------
    def load_program(self, text: str) -> None:
        """A program arrived on the script port: a new program replaces the running one."""
        first = text.strip().splitlines()[0] if text.strip() else ""
        prog = parse_control_script(text)
        if self.program_running:
            self.end_program("replaced by a new program")
        if prog is None:
            self.not_emulated(f"URScript program {first!r} (the twin executes only ur_rtde's rtde_control script)")
            return
        if not self.motion_allowed:
            self.note(
                f"program not started: robot mode {ROBOT_MODE_NAMES.get(self.robot_mode)}, safety mode "
                f"{SAFETY_MODE_NAMES.get(self.safety_mode)} (unlock the protective stop or power on and release "
                "the brakes through the dashboard first)",
                logging.WARNING,
            )
            return
        self.program = prog
        self.runtime_state = PLAYING
        self.watchdog = None
        # The script's start: reset async progress, signal ready.
        self._async_progress(-1)
        self._out_int(0, 1)
        self.note(
            f"rtde_control script running (register offset int {prog.int_offset}, float {prog.float_offset}"
            + (f", {len(prog.path_segments)}-waypoint path" if prog.path_segments else "")
            + ")"
        )

    def end_program(self, why: str, decel: float | None = None) -> None:
        """The program stops: its threads die, the arm decelerates (stopj at `decel` or the limit)."""
        if self.runtime_state == PLAYING:
            self.note(f"program stopped: {why}")
        self.runtime_state = STOPPED
        self.program = None
        self.servo = self.speed = self.async_move = None
        self.watchdog = None
        self.motion = mo.Stop(decel if decel is not None else float(np.min(self.lim.acc_rad_s2)))

    def _async_progress(self, value: int) -> None:
        p = self.program
        p.async_wr_count = (p.async_wr_count + 1) % 128
        if value == 0:
            p.async_op_id = (p.async_op_id + 1) % 128
        reg = p.async_wr_count * 65536 + p.async_op_id * 16777216
        if value >= 0:
            reg += min(value, 32767) + 32768
        self._out_int(2, reg)

    # -- safety -------------------------------------------------------------------------
    def protective_stop(self, reason: str) -> None:
        if self.safety_mode == PROTECTIVE_STOP:
            return
        self.safety_mode = PROTECTIVE_STOP
        self.protective_stop_s = self.time_s
        self.last_stop_reason = reason
        self.note(f"PROTECTIVE STOP: {reason}", logging.WARNING)
        self.end_program("protective stop")

    def emergency_stop(self, reason: str = "emergency stop button pressed") -> None:
        self.safety_mode = ROBOT_EMERGENCY_STOP
        self.last_stop_reason = reason
        self.note(f"EMERGENCY STOP: {reason}", logging.WARNING)
        self.end_program("emergency stop")
        self.robot_mode = POWER_OFF

    def release_emergency_stop(self) -> None:
        """The button is released: safety back to normal, the arm stays powered off."""
        if self.safety_mode == ROBOT_EMERGENCY_STOP:
            self.safety_mode = NORMAL
            self.note("emergency stop released (robot powered off: power on, then brake release)")

    def safety_status_bits(self) -> int:
        m = self.safety_mode
        bits = 0
        if m == NORMAL:
            bits |= 1 << SAFETY_BIT["normal"]
        if m == 2:
            bits |= 1 << SAFETY_BIT["reduced"]
        if m == PROTECTIVE_STOP:
            bits |= 1 << SAFETY_BIT["protective_stopped"] | 1 << SAFETY_BIT["stopped_due_to_safety"]
        if m == ROBOT_EMERGENCY_STOP:
            bits |= (
                1 << SAFETY_BIT["robot_emergency_stopped"]
                | 1 << SAFETY_BIT["emergency_stopped"]
                | 1 << SAFETY_BIT["stopped_due_to_safety"]
            )
        return bits

    def robot_status_bits(self) -> int:
        bits = 0
        if self.robot_mode in (POWER_ON, IDLE, RUNNING):
            bits |= 1 << STATUS_POWER_ON
        if self.program_running:
            bits |= 1 << STATUS_PROGRAM_RUNNING
        return bits

    # -- the controller period ----------------------------------------------------------
    def tick(self) -> None:
        dt = self.cfg.period_s
        self.time_s += dt
        self.ticks += 1
        if self.program_running:
            self._check_watchdog()
        if self.program_running:
            self._script_cycle()
        # The active motion: a blocking script motion, else a real-time thread, else an async move.
        if not self.motion_allowed and not isinstance(self.motion, (mo.Stop, mo.Hold)):
            self.motion = mo.Stop(float(np.min(self.lim.acc_rad_s2)))
        motion = self.motion
        q0, qd0 = self.q_ref, self.qd_ref
        q, qd = motion.step(q0, qd0, dt, self.lim, self.ctx)
        if motion.done and isinstance(motion, mo.Stop):
            self.motion = mo.Hold()
        self.qdd_ref = (qd - qd0) / dt
        self.q_ref, self.qd_ref = q, qd
        if motion.error:
            err, motion.error = motion.error, None
            self.note(err, logging.WARNING)
            self.end_program(err)
        if self.robot_mode == RUNNING:
            self.backend.command(q, qd)
        self.backend.step(dt)
        self.state = self.backend.read()
        self.q_history.append(np.array(self.state.q_rad))
        if self.state.contact_force_n > self.cfg.contact_force_limit_n and self.safety_mode == NORMAL:
            self.protective_stop(
                f"contact force {self.state.contact_force_n:.0f} N above the limit {self.cfg.contact_force_limit_n:.0f} N"
            )

    def _check_watchdog(self) -> None:
        w = self.watchdog
        if w is None:
            return
        last = self.input_update_s.get(w.variable, w.last_update_s)
        if self.time_s - max(last, w.last_update_s) > 1.0 / w.min_hz:
            self.note(
                f"RTDE watchdog: {w.variable} not updated for more than {1.0 / w.min_hz:.3f} s "
                f"(min {w.min_hz:g} Hz): program stopped",
                logging.WARNING,
            )
            self.end_program("RTDE watchdog")

    def _script_cycle(self) -> None:
        p = self.program
        if p.blocking is not None:
            if not p.blocking.done:
                return
            p.blocking = None
            if self.motion is not None and isinstance(self.motion, mo.Stop) and self.motion.done:
                self.motion = mo.Hold()
            self._out_int(0, 2)  # signal_done_with_cmd
            p.executing_cmd = True
            return
        cmd = self._in_int(0)
        if cmd in REALTIME_CMDS:
            self._process(cmd)
            if self.program is not None:
                self._out_int(0, 1)
        elif cmd == 0:
            p.executing_cmd = False
            self._out_int(0, 1)
        elif not p.executing_cmd:
            keep = self._process(cmd)
            if not keep or self.program is None:
                return
            p.executing_cmd = True
            if p.blocking is None:
                self._out_int(0, 2)

    def _start_blocking(self, motion: mo.Motion, cmd: int) -> None:
        self.program.blocking = motion
        self.program.blocking_cmd = cmd
        self.servo = self.speed = None
        self.motion = motion

    def _stop_async_move(self) -> None:
        if self.async_move is not None:
            self.async_move = None
            self._async_progress(-1)
            if self.motion is not None and not isinstance(self.motion, (mo.Stop, mo.Hold)):
                self.motion = mo.Hold() if not np.any(self.qd_ref) else mo.Stop(float(np.min(self.lim.acc_rad_s2)))

    def _start_async(self, motion: mo.Motion) -> None:
        self.async_move = motion
        self._async_progress(0)
        self.motion = _Async(motion, self)

    def _process(self, cmd: int) -> bool:
        """One command of the script's process_cmd; False ends the script (255)."""
        q_now = self.q_ref
        if cmd in (1, 2, 3, 4):
            v, a, asynchronous = self._in_float(6), self._in_float(7), self._in_int(1) == 1
            self._stop_async_move()
            target = self._in_vec(0)
            if cmd in (1, 2):
                if cmd == 2:
                    try:
                        target = self.ctx.ik(target, q_now)
                    except kin.IKError as exc:
                        self.end_program(f"moveJ_IK: get_inverse_kin failed: {exc}")
                        return False
                m = mo.MoveJ(q_now, target, v, a, self.lim)
            else:
                pose = kin.fk_pose(target, self.tcp_offset) if cmd == 4 else target
                m = mo.MoveL(q_now, pose, v, a, self.ctx)
            if asynchronous:
                self._start_async(m)
            else:
                self._start_blocking(m, cmd)
        elif cmd == 6:
            self.not_emulated("forceMode (the twin stays in position control)")
        elif cmd == 7:
            self._start_blocking(mo.Stop(10.0, tool=True), cmd)
        elif cmd == 8:
            self.ft_zero = np.array(self.state.tcp_wrench_base, dtype=float)
        elif cmd == 9 or cmd == 10:
            target, acc = self._in_vec(0), self._in_float(6)
            if self.speed is None or (cmd == 9) != isinstance(self.speed, mo.SpeedJ):
                self.speed = mo.SpeedJ(target, acc) if cmd == 9 else mo.SpeedL(target, acc)
            else:
                self.speed.set(target, acc)
            self.servo = None
            self.motion = self.speed
        elif cmd == 11 or cmd == 24:
            target = self._in_vec(0)
            if cmd == 24:
                near = self.servo.target if self.servo is not None else q_now
                try:
                    target = self.ctx.ik(target, near)
                except kin.IKError as exc:
                    self.end_program(f"servoL: get_inverse_kin failed: {exc}")
                    return False
            if self.servo is None:
                self.servo = mo.Servo(q_now, self.time_s)
            self.servo.set_target(target, self._in_float(8), self._in_float(9), self._in_float(10), self.time_s)
            self.speed = None
            self.motion = self.servo
        elif cmd == 12:
            self.not_emulated("servoC")
        elif cmd == 15:
            decel = self._in_float(0)
            tool = isinstance(self.speed, mo.SpeedL)
            self.speed = None
            self._start_blocking(mo.Stop(decel, tool=tool), cmd)
        elif cmd == 16:
            self.servo = None
            self.note(f"servoStop (deceleration {self._in_float(0):g} m/s^2)", logging.DEBUG)
            self._start_blocking(mo.Stop(self._in_float(0), tool=True), cmd)
        elif cmd == 17:
            self.payload_kg = self._in_float(0)
            cog = np.array([self._in_float(1), self._in_float(2), self._in_float(3)])
            if np.any(cog):
                self.payload_cog = cog
        elif cmd in (18, 19):
            self.not_emulated("teachMode/endTeachMode (freedrive)")
        elif cmd in (20, 21, 56, 57, 59, 65):
            pass  # parameters of features the twin does not model (force mode, payload, gravity): accepted
        elif cmd == 25:
            self._out_int(1, 0)
            self.not_emulated("toolContact (always reports no contact)")
        elif cmd == 26:
            self.out_double[0 + self.program.float_offset] = self.cfg.period_s
        elif cmd == 27:
            steps = max(0, self._in_int(1))
            hist = self.q_history
            q = hist[-1 - min(steps, len(hist) - 1)] if hist else self.state.q_rad
            self._out_vec(0, q)
        elif cmd == 28:
            self._out_vec(0, kin.fk_pose(self.q_ref, self.tcp_offset))
        elif cmd == 29:
            self.tcp_offset = self._in_vec(0)
        elif cmd in (30, 46):
            near = self._in_vec(6) if cmd == 30 else q_now
            try:
                self._out_vec(0, self.ctx.ik(self._in_vec(0), near))
            except kin.IKError as exc:
                self.end_program(f"get_inverse_kin failed: {exc}")
                return False
        elif cmd == 31:
            self.protective_stop("protective_stop() called by the program (triggerProtectiveStop)")
            return False
        elif cmd in (33, 34):
            decel, asynchronous = self._in_float(0), self._in_int(1) == 1
            self._stop_async_move()
            self.servo = self.speed = None
            if asynchronous:
                self.program.stop_type = 1
                self._start_async(mo.Stop(decel, tool=True))
            else:
                self._start_blocking(mo.Stop(decel, tool=self.program.stop_type == 1), cmd)
        elif cmd == 35:
            var = f"input_int_register_{self.program.int_offset}"
            min_hz = self._in_float(0)
            if min_hz > 0:
                self.watchdog = _Watchdog(var, min_hz, self.time_s)
                self.note(f"RTDE watchdog on {var}: at least {min_hz:g} Hz, action stop")
        elif cmd in (36, 60, 61):
            near = self._in_vec(6) if cmd == 61 else q_now
            try:
                self.ctx.ik(self._in_vec(0), near)
                ok = 1
            except kin.IKError:
                ok = 0
            self._out_int(1, ok)
        elif cmd == 37:
            self._out_int(1, 0 if kin.UR5E_JOINT_LIMITS.violations(self._in_vec(0)) else 1)
        elif cmd == 38:
            self._out_vec(0, np.zeros(6))
            self.not_emulated("getJointTorques (the kinematic model reports zero torques)")
        elif cmd == 39:
            t = kin.pose_to_matrix(self._in_vec(0)) @ kin.pose_to_matrix(self._in_vec(6))
            self._out_vec(0, kin.matrix_to_pose(t))
        elif cmd == 40:
            self._out_vec(0, self.tcp_offset)
        elif cmd == 41:
            speeds, feature = self._in_vec(0), int(self._in_float(6))
            if feature == 1:
                r = kin.pose_to_matrix(kin.fk_pose(q_now, self.tcp_offset))[:3, :3]
                speeds = np.concatenate([r @ speeds[:3], r @ speeds[3:]])
            elif feature == 2:
                r = kin.rotvec_to_matrix(np.array([self._in_float(8 + 3 + k) for k in range(3)]))
                speeds = np.concatenate([r @ speeds[:3], r @ speeds[3:]])
            self.speed = mo.SpeedL(speeds, self._in_float(7) or 0.5)
            self.servo = None
            self.motion = self.speed
        elif cmd == 42:
            self.speed = None
            self._start_blocking(mo.Stop(1.2, tool=True), cmd)
        elif cmd == 43:
            self._out_vec(0, kin.fk_pose(self.state.q_rad, self.tcp_offset))
        elif cmd == 44:
            self._out_vec(0, kin.fk_pose(self._in_vec(0), self._in_vec(6)))
        elif cmd == 45:
            asynchronous = self._in_int(1) == 1
            self._stop_async_move()
            segs = self.program.path_segments
            if any(len(t) != 6 for _, t, _, _ in segs):
                self.end_program("movePath: a waypoint is not 6 values")
                return False
            m = mo.PathMotion(segs, on_progress=lambda i: self._async_progress(i))
            if asynchronous:
                self._start_async(m)
            else:
                self._start_blocking(m, cmd)
        elif cmd == 47:
            self._out_int(1, 1 if float(np.max(np.abs(self.state.qd_rad_s))) < 1e-3 else 0)
        elif cmd == 51:
            self.not_emulated("moveUntilContact")
        elif cmd in (52, 53, 54):
            self.not_emulated("freedriveMode")
            if cmd == 54:
                self._out_int(1, 0)
        elif cmd == 58:
            self._out_vec(0, kin.fk_pose(self.state.q_rad))
        elif cmd in (62, 63, 64):
            self.not_emulated("contact detection (never reports a contact)")
            if cmd != 62:
                self._out_int(1, 0)
        elif cmd in (66, 67, 68, 69, 70, 71):
            self.not_emulated(
                f"command {cmd} (needs controller 5.23 or newer; this twin reports {self.cfg.version_string})"
            )
        elif cmd == 255:
            self.end_program("stopScript (command 255)")
            return False
        else:
            self.not_emulated(f"script command {cmd} (the real script has no branch for it either: it signals done)")
        return True

    # -- dashboard ----------------------------------------------------------------------
    def dashboard(self, line: str, remote_check: bool) -> tuple[str, bool]:
        """One dashboard command -> (reply line without newline, close the connection)."""
        cmd = line.strip()
        low = cmd.lower()
        v = self.cfg.version_string
        if low == "get serial number":
            return self.cfg.serial_number, False
        if low == "polyscopeversion":
            return f"URSoftware {v} (glovity UR twin)", False
        if low == "version":
            return f"Version information: {v}", False
        if low == "is in remote control":
            return ("true" if self.cfg.remote_control else "false"), False
        if low == "robotmode":
            return f"Robotmode: {ROBOT_MODE_NAMES.get(self.robot_mode, 'UNKNOWN')}", False
        if low == "safetymode":
            return f"Safetymode: {SAFETY_MODE_NAMES.get(self.safety_mode, 'UNKNOWN')}", False
        if low == "safetystatus":
            return f"Safetystatus: {SAFETY_MODE_NAMES.get(self.safety_mode, 'UNKNOWN')}", False
        if low == "running":
            return f"Program running: {'true' if self.program_running else 'false'}", False
        if low == "programstate":
            return ("PLAYING" if self.program_running else "STOPPED") + " rtde_control", False
        if low == "get robot model":
            return "UR5", False
        if low == "get loaded program":
            return "No program loaded", False
        if low == "isprogramsaved":
            return "false None", False
        if low.startswith("load "):
            return f"File not found: {cmd[5:]}", False
        if low == "play":
            return "Failed to execute: play", False
        if low == "stop":
            if self.program_running:
                self.end_program("dashboard stop")
            return "Stopped", False
        if low == "pause":
            if self.program_running:
                self.end_program("dashboard pause (the twin stops: pause and resume are not emulated)")
            return "Pausing program", False
        if low == "power on":
            if self.safety_mode == NORMAL and self.robot_mode == POWER_OFF:
                self.robot_mode = IDLE
                self.note("powered on (IDLE)")
            return "Powering on", False
        if low == "power off":
            if self.robot_mode != POWER_OFF:
                self.end_program("power off")
                self.robot_mode = POWER_OFF
                self.note("powered off")
            return "Powering off", False
        if low == "brake release":
            if self.robot_mode in (IDLE, POWER_ON):
                self.robot_mode = RUNNING
                self.q_ref = np.array(self.state.q_rad, dtype=float)
                self.qd_ref = np.zeros(6)
                self.note("brakes released (RUNNING)")
            return "Brake releasing", False
        if low == "unlock protective stop":
            if self.safety_mode == PROTECTIVE_STOP:
                if self.time_s - (self.protective_stop_s or 0.0) < self.cfg.unlock_delay_s:
                    return (
                        f"Cannot unlock protective stop until {self.cfg.unlock_delay_s:g}s after occurrence. "
                        "Always inspect cause of protective stop before unlocking"
                    ), False
                self.safety_mode = NORMAL
                self.q_ref = np.array(self.state.q_rad, dtype=float)
                self.qd_ref = np.zeros(6)
                self.note("protective stop unlocked through the dashboard")
            return "Protective stop releasing", False
        if low == "close safety popup":
            return "closing safety popup", False
        if low == "close popup":
            return "closing popup", False
        if low.startswith("popup"):
            return "showing popup", False
        if low.startswith("addtolog"):
            return "Added log message", False
        if low == "restart safety":
            if self.safety_mode not in (NORMAL, PROTECTIVE_STOP):
                self.safety_mode = NORMAL
                self.robot_mode = POWER_OFF
            return "Restarting safety", False
        if low.startswith("setuserrole"):
            return f"Setting user role: {cmd.split(' ', 1)[-1]}", False
        if low == "quit":
            return "Disconnected", True
        if low == "shutdown":
            self.not_emulated("dashboard shutdown (the twin keeps running)")
            return "Shutting down", False
        self.not_emulated(f"dashboard command {cmd!r}")
        return f"could not understand: '{cmd}'", False

    # -- outputs --------------------------------------------------------------------------
    def output_values(self, names: list[str], cache: dict) -> list:
        """Current values of the named outputs; `cache` is shared by every recipe in one period."""
        out = []
        for n in names:
            if n not in cache:
                cache[n] = self._output(n, cache)
            out.append(cache[n])
        return out

    def _output(self, n: str, cache: dict):
        st = self.state
        if n == "timestamp":
            return self.time_s
        if n == "actual_q":
            return tuple(st.q_rad)
        if n == "actual_qd":
            return tuple(st.qd_rad_s)
        if n == "target_q":
            return tuple(self.q_ref)
        if n == "target_qd":
            return tuple(self.qd_ref)
        if n in ("target_qdd", "actual_qdd"):
            return tuple(self.qdd_ref)
        if n == "actual_TCP_pose":
            return tuple(kin.fk_pose(st.q_rad, self.tcp_offset))
        if n == "target_TCP_pose":
            return tuple(kin.fk_pose(self.q_ref, self.tcp_offset))
        if n == "actual_TCP_speed":
            return tuple(kin.jacobian(st.q_rad, self.tcp_offset) @ st.qd_rad_s)
        if n == "target_TCP_speed":
            return tuple(kin.jacobian(self.q_ref, self.tcp_offset) @ self.qd_ref)
        if n == "actual_TCP_force":
            return tuple(np.asarray(st.tcp_wrench_base) - self.ft_zero)
        if n == "ft_raw_wrench":
            return tuple(st.tcp_wrench_base)
        if n == "tcp_force_scalar":
            return float(np.linalg.norm((np.asarray(st.tcp_wrench_base) - self.ft_zero)[:3]))
        if n == "robot_mode":
            return self.robot_mode
        if n == "safety_mode" or n == "safety_status":
            return self.safety_mode
        if n == "runtime_state":
            return self.runtime_state
        if n == "robot_status_bits":
            return self.robot_status_bits()
        if n == "safety_status_bits":
            return self.safety_status_bits()
        if n == "joint_mode":
            return (JOINT_MODE_RUNNING if self.robot_mode == RUNNING else JOINT_MODE_POWER_OFF,) * 6
        if n.startswith("output_int_register_"):
            return self.out_int[int(n.rsplit("_", 1)[1])]
        if n.startswith("output_double_register_"):
            return self.out_double[int(n.rsplit("_", 1)[1])]
        if n.startswith("input_int_register_") or n.startswith("input_double_register_") or n.startswith("input_bit"):
            return self.inputs.get(n, 0)
        if n == "actual_execution_time":
            return self.execution_time_s * 1000.0  # ms, as the controller reports it
        if n == "joint_temperatures":
            return (32.0,) * 6
        if n in ("actual_joint_voltage",):
            return (47.8,) * 6
        if n in ("actual_main_voltage", "actual_robot_voltage"):
            return 48.0
        if n == "actual_robot_current":
            return 0.9 if self.robot_mode == RUNNING else 0.0
        if n in ("speed_scaling", "target_speed_fraction"):
            return 1.0
        if n == "actual_tool_accelerometer":
            r = kin.pose_to_matrix(kin.fk_pose(st.q_rad))[:3, :3]
            return tuple(r.T @ np.array([0.0, 0.0, 9.81]))  # gravity reaction in the tool flange frame
        if n == "payload":
            return self.payload_kg
        if n == "payload_cog" or n in ("elbow_position", "elbow_velocity"):
            if n == "elbow_position":
                return tuple(kin.joint_frames(st.q_rad)[2][:3, 3])
            return tuple(self.payload_cog) if n == "payload_cog" else (0.0, 0.0, 0.0)
        t = _OUTPUT_ZERO.get(n)
        return t if t is not None else 0


_OUTPUT_ZERO = {
    "target_current": (0.0,) * 6,
    "target_moment": (0.0,) * 6,
    "actual_current": (0.0,) * 6,
    "actual_current_window": (0.0,) * 6,
    "joint_control_output": (0.0,) * 6,
    "payload_inertia": (0.0,) * 6,
    "actual_momentum": 0.0,
}


class _Async(mo.Motion):
    """An asynchronous move (the script's move or stop thread): signals progress finished when done."""

    def __init__(self, inner: mo.Motion, ctrl: URController):
        self.inner = inner
        self.ctrl = ctrl
        self.name = "async " + inner.name

    def step(self, q, qd, dt, lim, ctx):
        out = self.inner.step(q, qd, dt, lim, ctx)
        if self.inner.error:
            self.error = self.inner.error
        if self.inner.done and not self.done:
            self.done = True
            c = self.ctrl
            if c.async_move is self.inner and c.program is not None:
                c.async_move = None
                c._async_progress(-1)
            c.motion = mo.Hold()
        return out
