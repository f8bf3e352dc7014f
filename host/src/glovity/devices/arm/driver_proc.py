"""The servo process of the UR5e driver: it owns ur_rtde's two interfaces and runs the 500 Hz loop.

Why a process of its own (read from ur_rtde 1.6.5's sources and checked against the twin):
  - the RTDEReceiveInterface/RTDEControlInterface constructors hold the Python GIL while they wait
    for the controller (connect has no timeout), freezing every other Python thread of the process;
  - after a connection drop with the controller still up, RTDEControlInterface's receive thread
    reconnects in an endless loop (its reconnect flag is never reset), and disconnect() or the
    destructor then crash the process (SIGSEGV).
So on any fault this process reports it and leaves with os._exit (no ur_rtde destructor runs); the
driver starts a fresh one when the controller answers again. One thread (this process's main
thread) owns both interfaces: ur_rtde is not thread-safe.

Messages from the driver: ("q", t_s, q) ("pose", t_s, pose) ("hold", reason) ("resume",)
("force_stop", reason, t_sample_s, t_sent_s) ("stats",) ("close",). To the driver: ("status", dict),
("log", level, text), ("stats", dict), ("closed", dict).
"""

from __future__ import annotations

import logging
import os
import time
from collections import deque

import numpy as np

from glovity.devices.arm import kinematics as kin
from glovity.devices.arm.ramp import ramp_step

RECEIVE_VARIABLES = [
    "timestamp",
    "actual_q",
    "actual_qd",
    "target_q",
    "actual_TCP_pose",
    "actual_TCP_force",
    "robot_mode",
    "safety_mode",
    "safety_status_bits",
    "runtime_state",
    "robot_status_bits",
]
PROTECTIVE_BITS = 1 << 2
ESTOP_BITS = (1 << 5) | (1 << 6) | (1 << 7)
RUNTIME_PLAYING = 2
STATUS_PERIOD_S = 0.01  # status relayed to the driver at 100 Hz (the recording's arm stream)
ROBOT_RUNNING = 7
EXIT_OK, EXIT_CONNECT_FAILED, EXIT_LOST, EXIT_PARENT_GONE = 0, 2, 3, 4


class _PipeLog(logging.Handler):
    def __init__(self, conn):
        super().__init__()
        self.conn = conn

    def emit(self, record):
        try:
            self.conn.send(("log", record.levelno, record.getMessage()))
        except (OSError, ValueError):
            pass


def main(argv: list[str]) -> None:
    """`python -m glovity.devices.arm.driver_proc FD`: FD is this end of the driver's socket pair; the
    first message is ("init", config dict, force guard, control, start_held)."""
    from multiprocessing.connection import Connection

    conn = Connection(int(argv[1]))
    try:
        _, cfg, guard, control, start_held = conn.recv()
    except (EOFError, OSError):
        os._exit(EXIT_PARENT_GONE)
    child_main(conn, cfg, guard, control, start_held)


def child_main(conn, cfg: dict, guard, control: bool, start_held: bool = False) -> None:
    """The servo process's body (started by URDriver through `main`)."""
    os.dup2(2, 1)  # ur_rtde prints to stdout; keep the parent's stdout (JSON output) clean
    log = logging.getLogger("glovity.devices.arm.servo")
    log.addHandler(_PipeLog(conn))
    log.setLevel(logging.DEBUG)
    log.propagate = False
    loop = ServoLoop(conn, cfg, guard, control, log)
    loop.needs_resume = start_held  # after a loss the arm waits for resume(), as after any stop
    try:
        rc = loop.run()
    except BaseException as exc:  # noqa: BLE001 - reported to the driver, then a hard exit
        # ur_rtde raises RuntimeError from a command when the controller went away mid-call
        rc = loop.lost(f"ur_rtde failed ({type(exc).__name__}: {exc})")
    os._exit(rc)


class ServoLoop:
    def __init__(self, conn, cfg: dict, guard, control: bool, log):
        self.conn = conn
        self.cfg = cfg
        self.guard = guard
        self.control = control
        self.log = log
        self.host = cfg["host"]
        self.period = 1.0 / cfg["servo_rate_hz"]
        self.r = None
        self.c = None
        self.fault: str | None = None
        self.state = "connecting"
        self.q = self.qd = self.tcp = self.force = None
        self.q_target_ctrl = None
        self.ts = -1.0
        self.ts_changed_at = time.monotonic()
        self.modes = (0, 0, 0, 0, 0)  # robot_mode, safety_mode, safety bits, runtime, robot status bits
        self.q_cmd = None
        self.qd_cmd = np.zeros(6)
        self.targets: deque = deque(maxlen=16)  # (t_s, q or pose)
        self.accept_after_s = 0.0
        self.needs_resume = False
        self.hold_reason: str | None = None
        self.force_stop: dict | None = None
        self.reupload_at: float | None = None
        self.program_wait_until = 0.0
        self.ticks = 0
        self.late_ticks = 0
        self.periods: deque = deque(maxlen=20000)
        self.history: deque = deque(maxlen=1000)  # (tick start, q_cmd) for the force-stop record
        self.next_publish = 0.0
        self.closing = False
        self.tick_start = 0.0
        self.prev_tick_start = 0.0

    # -- messages --------------------------------------------------------------------
    def send(self, msg) -> None:
        try:
            self.conn.send(msg)
        except (OSError, ValueError):
            pass

    def publish(self, state: str | None = None, force: bool = False) -> None:
        now = time.monotonic()
        if state is not None and state != self.state:
            self.state = state
            force = True
        due = now >= self.next_publish
        if not force and not due:
            return
        if due:
            # on a grid, not "10 ms since the last": on 2 ms servo ticks that made 10-12 ms intervals, 89 Hz
            # (the recording's cadence gate flagged every episode's arm stream); a late tick restarts it
            nxt = self.next_publish + STATUS_PERIOD_S
            self.next_publish = nxt if nxt > now else now + STATUS_PERIOD_S
        rm, sm, sb, rs, rb = self.modes
        self.send(
            (
                "status",
                {
                    "state": self.state,
                    "t_s": now,
                    "controller_time_s": self.ts,
                    "q": None if self.q is None else tuple(self.q),
                    "qd": None if self.qd is None else tuple(self.qd),
                    "tcp_pose": None if self.tcp is None else tuple(self.tcp),
                    "tcp_force": None if self.force is None else tuple(self.force),
                    "q_command": None if self.q_cmd is None else tuple(self.q_cmd),
                    "robot_mode": rm,
                    "safety_mode": sm,
                    "safety_status_bits": sb,
                    "runtime_state": rs,
                    "robot_status_bits": rb,
                    "program_running": rs == RUNTIME_PLAYING,
                    "needs_resume": self.needs_resume,
                    "hold_reason": self.hold_reason,
                    "force_stop": self.force_stop,
                    "fault": self.fault,
                    "ticks": self.ticks,
                    "late_ticks": self.late_ticks,
                    "t_tick_s": self.tick_start,
                },
            )
        )

    def drain(self) -> bool:
        """Handle every pending message; False when the driver is gone."""
        try:
            while self.conn.poll(0):
                self.handle(self.conn.recv())
        except (EOFError, OSError):
            return False
        return True

    def handle(self, msg) -> None:
        kind = msg[0]
        if kind == "q" or kind == "pose":
            t_s = float(msg[1])
            if t_s > self.accept_after_s:
                self.targets.append((t_s, np.asarray(msg[2], dtype=float)))
        elif kind == "hold":
            self.hold_reason = str(msg[1])
            self.targets.clear()
        elif kind == "resume":
            self.hold_reason = None
            self.needs_resume = False
            self.force_stop = None
            self.targets.clear()
            self.accept_after_s = time.monotonic()
            if self.q is not None and self.q_cmd is None:
                self.q_cmd = np.array(self.q)
        elif kind == "force_stop":
            self.freeze_for_force(str(msg[1]), float(msg[2]), float(msg[3]))
        elif kind == "stats":
            self.send(("stats", {"periods": list(self.periods), "late_ticks": self.late_ticks, "ticks": self.ticks}))
        elif kind == "close":
            self.closing = True

    def freeze_for_force(self, reason: str, t_sample: float, t_sent: float) -> None:
        if self.force_stop is None:
            self.force_stop = {
                "reason": reason,
                "t_sample_s": t_sample,
                "t_sent_s": t_sent,
                "t_applied_s": time.monotonic(),
                "t_tick_s": self.tick_start,
                "t_prev_tick_s": self.prev_tick_start,
                "tick": self.ticks,
                "q_frozen": None if self.q_cmd is None else tuple(self.q_cmd),
            }
            self.needs_resume = True
            self.qd_cmd = np.zeros(6)
            self.targets.clear()
            self.log.warning("UR5e at %s: force limit: %s; arm stopped (command frozen)", self.host, reason)

    # -- ur_rtde -----------------------------------------------------------------------
    def read_state(self) -> None:
        r = self.r
        self.q = np.array(r.getActualQ())
        self.qd = np.array(r.getActualQd())
        self.tcp = np.array(r.getActualTCPPose())
        self.force = np.array(r.getActualTCPForce())
        self.q_target_ctrl = np.array(r.getTargetQ())
        self.modes = (
            r.getRobotMode(),
            r.getSafetyMode(),
            r.getSafetyStatusBits(),
            r.getRuntimeState(),
            r.getRobotStatus(),
        )
        ts = r.getTimestamp()
        if ts != self.ts:
            self.ts = ts
            self.ts_changed_at = time.monotonic()

    def lost(self, why: str) -> int:
        self.fault = (
            f"UR5e at {self.host}: {why}; the arm path holds. Check that the controller is on and reachable "
            f"(ping {self.host}) and in Remote Control; the driver reconnects on its own when it answers"
        )
        self.log.error("%s", self.fault)
        self.publish("lost", force=True)
        return EXIT_LOST

    def run(self) -> int:
        import rtde_receive  # noqa: PLC0415 - the optional SDK, checked by the driver before spawning

        freq = self.cfg["servo_rate_hz"]
        try:
            self.r = rtde_receive.RTDEReceiveInterface(self.host, freq, RECEIVE_VARIABLES)
            self.read_state()
        except Exception as exc:  # noqa: BLE001 - ur_rtde raises RuntimeError and friends
            self.fault = f"UR5e at {self.host}: RTDE receive interface failed: {exc}"
            self.publish("lost", force=True)
            return EXIT_CONNECT_FAILED
        self.publish("connected", force=True)
        if self.control:
            rc = self.wait_until_motion_allowed()
            if rc is not None:
                return rc
            rc = self.open_control()
            if rc is not None:
                return rc
        return self.loop()

    def motion_allowed(self) -> bool:
        rm, _, sb, _, _ = self.modes
        return rm == ROBOT_RUNNING and not (sb & (PROTECTIVE_BITS | ESTOP_BITS))

    def safety_state(self) -> str:
        rm, _, sb, _, _ = self.modes
        if sb & ESTOP_BITS:
            return "emergency_stop"
        if sb & PROTECTIVE_BITS:
            return "protective_stop"
        if rm != ROBOT_RUNNING:
            return "robot_not_running"
        return "ok"

    def wait_until_motion_allowed(self) -> int | None:
        """The control interface's constructor blocks 5 s when the script cannot start: wait for safety first."""
        while not self.motion_allowed():
            if not self.drain() or self.closing:
                return EXIT_OK
            time.sleep(0.02)
            rc = self.check_stream()
            if rc is not None:
                return rc
            self.read_state()
            self.needs_resume = True
            self.publish(self.safety_state())
        return None

    def open_control(self) -> int | None:
        import rtde_control  # noqa: PLC0415

        try:
            self.c = rtde_control.RTDEControlInterface(self.host, self.cfg["servo_rate_hz"])
        except Exception as exc:  # noqa: BLE001
            self.fault = f"UR5e at {self.host}: RTDE control interface failed: {exc}"
            self.log.error("%s", self.fault)
            self.publish("lost", force=True)
            return EXIT_CONNECT_FAILED
        self.after_program_start()
        return None

    def after_program_start(self) -> None:
        wd = self.cfg["watchdog_min_hz"]
        if wd > 0:
            self.c.setWatchdog(wd)
        # Our IK and the controller must agree on the TCP: set it, even when it is the bare flange.
        self.c.setTcp(list(self.cfg["tcp_offset"]))
        self.read_state()
        self.q_cmd = np.array(self.q)
        self.qd_cmd = np.zeros(6)
        self.targets.clear()
        self.accept_after_s = time.monotonic()

    def check_stream(self) -> int | None:
        if not self.r.isConnected() or (self.c is not None and not self.c.isConnected()):
            return self.lost("RTDE connection closed by the controller or the network")
        if time.monotonic() - self.ts_changed_at > self.cfg["state_timeout_s"]:
            return self.lost(f"RTDE stream stalled (no new state for {self.cfg['state_timeout_s']:g} s)")
        return None

    # -- the loop --------------------------------------------------------------------------
    def loop(self) -> int:
        t_next = time.monotonic()
        last_start = None
        while True:
            start = time.monotonic()
            if last_start is not None:
                self.periods.append(start - last_start)
            last_start = start
            self.prev_tick_start, self.tick_start = self.tick_start, start
            self.ticks += 1
            if not self.drain():
                self.closing = True
                self.close_safely()
                return EXIT_PARENT_GONE
            if self.closing:
                self.close_safely()
                return EXIT_OK
            self.read_state()
            rc = self.check_stream()
            if rc is not None:
                return rc
            if self.control:
                self.control_tick(start)
            else:
                self.publish("monitoring")
            t_next += self.period
            delay = t_next - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            elif delay < -self.period:
                self.late_ticks += 1
                t_next = time.monotonic()

    def control_tick(self, now: float) -> None:
        c = self.c
        safety = self.safety_state()
        running = self.modes[3] == RUNTIME_PLAYING
        if safety != "ok":
            if self.state != safety:
                self.log.warning("UR5e at %s: %s; motion refused until it is cleared", self.host, safety)
            self.needs_resume = True
            self.targets.clear()
            self.reupload_at = None
            self.publish(safety)
            return
        if not running:
            # Cleared stop, watchdog or external stop: re-upload the script (no motion until resume()).
            if self.reupload_at is None or now > self.program_wait_until:
                self.log.info("UR5e at %s: control script not running; uploading it again", self.host)
                try:
                    c.reuploadScript()
                except Exception as exc:  # noqa: BLE001
                    self.log.error("UR5e at %s: re-upload failed: %s", self.host, exc)
                self.reupload_at = now
                self.program_wait_until = now + 5.0
            self.needs_resume = True
            self.publish("restarting_program")
            return
        if self.reupload_at is not None:
            self.reupload_at = None
            self.after_program_start()
        if self.q_cmd is None:
            self.q_cmd = np.array(self.q)
        tcp_reason = self.guard.check(None, self.force, now) if self.guard is not None else None
        if tcp_reason is not None:
            self.freeze_for_force(f"UR TCP force: {tcp_reason}", now, now)
        frozen = self.force_stop is not None or self.needs_resume or self.hold_reason is not None
        if frozen:
            self.qd_cmd = np.zeros(6)
            state = "force_stop" if self.force_stop is not None else "holding"
        else:
            q_des, v_ff, fresh = self.render(now)
            if q_des is None:
                q_des, v_ff = self.q_cmd, np.zeros(6)
            # The real time since the last tick (a late tick moves more, a tick right after it less),
            # so the command's wall-clock speed stays under the limit; capped so a stall never leaps.
            dt = min(max(now - self.prev_tick_start, 0.0), 4.0 * self.period) if self.prev_tick_start else self.period
            self.q_cmd, self.qd_cmd = ramp_step(
                self.q_cmd,
                self.qd_cmd,
                q_des,
                v_ff,
                dt,
                self.cfg["joint_speed_max_rad_s"],
                self.cfg["joint_acc_max_rad_s2"],
            )
            state = "running" if fresh else "holding"
        self.history.append((now, tuple(self.q_cmd)))
        dt = self.period
        if self.cfg["mode"] == "servol":
            ok = c.servoL(
                list(kin.fk_pose(self.q_cmd, self.cfg["tcp_offset"])),
                0.5,
                0.5,
                dt,
                self.cfg["lookahead_time_s"],
                self.cfg["gain"],
            )
        else:
            ok = c.servoJ(list(self.q_cmd), 0.5, 0.5, dt, self.cfg["lookahead_time_s"], self.cfg["gain"])
        if not ok:
            state = "holding"
        self.publish(state)

    def render(self, now: float):
        """The target at now - interp_delay: linear between the two samples around it, else the last."""
        if not self.targets:
            return None, None, False
        t_last, q_last = self.targets[-1]
        fresh = now - t_last <= self.cfg["target_timeout_s"]
        if not fresh:
            return q_last, np.zeros(6), False
        tr = now - self.cfg["interp_delay_s"]
        if tr >= t_last or len(self.targets) == 1:
            return q_last, np.zeros(6), True
        prev = None
        for t, q in self.targets:
            if t > tr:
                if prev is None:
                    return q, np.zeros(6), True
                t0, q0 = prev
                u = (tr - t0) / max(t - t0, 1e-9)
                return q0 + (q - q0) * u, (q - q0) / max(t - t0, 1e-9), True
            prev = (t, q)
        return q_last, np.zeros(6), True

    def close_safely(self) -> None:
        """servoStop and stopScript, then read back that the program ended and the joints are still."""
        result = {"left_safe": False, "detail": "no control interface"}
        c, r = self.c, self.r
        if c is not None:
            try:
                c.servoStop(self.cfg["stop_decel_m_s2"])
                c.stopScript()
            except Exception as exc:  # noqa: BLE001
                result["detail"] = f"servoStop/stopScript failed: {exc}"
            deadline = time.monotonic() + 2.0
            still = False
            while time.monotonic() < deadline:
                try:
                    self.read_state()
                except Exception:  # noqa: BLE001
                    break
                still = float(np.max(np.abs(self.qd))) < 1e-3
                if self.modes[3] != RUNTIME_PLAYING and still:
                    break
                time.sleep(0.01)
            playing = self.modes[3] == RUNTIME_PLAYING
            result = {
                "left_safe": (not playing) and still,
                "detail": (
                    f"read back: control script {'still running' if playing else 'ended'}, "
                    f"joint speed max {float(np.max(np.abs(self.qd))):.4f} rad/s"
                ),
            }
        elif r is not None:
            result = {"left_safe": True, "detail": "monitor only: no motion was commanded"}
        self.send(("closed", result))
        # No disconnect(): ur_rtde sleeps 0.5 s in each, and this process leaves with os._exit, which
        # closes the sockets (the controller sees the clients go, as after disconnect()).


if __name__ == "__main__":
    import sys

    main(sys.argv)
