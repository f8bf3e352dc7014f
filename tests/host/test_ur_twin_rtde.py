"""The real ur_rtde package (and our driver on it) against the UR controller twin.

The twin runs in its own process (`glovity twin ur --address auto`): ur_rtde's constructors hold
the GIL, so a twin in this process could not answer them. Every twin picks a free 127.0.0.x, so
these tests run in parallel with other runs on the machine.
"""

import math
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from glovity.devices.arm import kinematics as kin
from glovity.devices.arm.driver import URDriver, URDriverConfig
from glovity.devices.arm.twin import URTwinProcess
from glovity.devices.arm.twin_controller import UR5E_START_Q
from glovity.devices.tracker.base import PoseSample
from glovity.paths.arm import ArmFeedback, ArmPath
from glovity.paths.arm_limits import ArmLimitsConfig, ForceLimit

# ur-rtde is installed by make test (extra ur): a missing package fails these tests, it does not skip them.
import dashboard_client  # noqa: E402
import rtde_control  # noqa: E402
import rtde_receive  # noqa: E402

# The stated bound: the servo command vs the twin's actual joints (as RTDE reports them, a package
# behind) while tracking the test trajectory (0.15 rad at 0.5 Hz on the base, 0.1 rad at 0.25 Hz on
# the elbow; up to 0.47 rad/s and 1.5 rad/s^2) through the driver. Measured 0.005-0.011 rad max,
# 0.002-0.003 median, on a 2-core machine at load 8.
TRACKING_ERROR_MAX_RAD = 0.02
TRACKING_ERROR_MEDIAN_RAD = 0.006
# On a loaded host the twin's process (or the RTDE receive thread) is sometimes not scheduled for tens of
# ms: the joints it reports are then that much older than the command, an error in time that grows with
# the speed (0.47 rad/s x 45 ms = 0.021 rad) and says nothing about the servo path. The max bound is taken
# against the commands of the last TWIN_LAG_WINDOW_S (where the arm was sent, not only the latest command);
# the median, over the raw error against the latest command, still catches a systematic lag.
TWIN_LAG_WINDOW_S = 0.25
# The twin in its own process can miss the 0.3 s stalled-stream budget on a loaded host; the stall is
# tested by injecting one (test_stalled_stream_...), the other tests keep the stream through load.
PATIENT_STATE_TIMEOUT_S = 2.0


def wait_until(pred, timeout_s=10.0, every_s=0.01):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        v = pred()
        if v:
            return v
        time.sleep(every_s)
    return pred()


@pytest.fixture
def twin():
    t = URTwinProcess("auto", ["--unlock-delay-s", "0.3"]).start()
    yield t
    t.stop()


def events(twin):
    return [e for _, e in twin.query("events")["events"]]


def test_ur_rtde_receive_control_and_dashboard_connect_and_read_the_twin(twin):
    host = twin.address
    assert host != "127.0.0.1"  # so ur_rtde also runs its remote-control check
    r = rtde_receive.RTDEReceiveInterface(host)
    c = rtde_control.RTDEControlInterface(host)
    d = dashboard_client.DashboardClient(host)
    d.connect()
    try:
        assert r.isConnected() and c.isConnected() and c.isProgramRunning()
        q = r.getActualQ()
        assert np.allclose(q, UR5E_START_Q)
        pose = r.getActualTCPPose()
        assert np.allclose(pose, kin.fk_pose(q), atol=1e-12)
        assert np.allclose(c.getForwardKinematics(q, [0.0] * 6), pose, atol=1e-12)
        assert np.allclose(c.getInverseKinematics(pose, q), q, atol=1e-9)
        assert (r.getSafetyMode(), r.getRobotMode(), r.getRuntimeState()) == (1, 7, 2)
        assert r.getSafetyStatusBits() == 1 and r.getRobotStatus() & 0b11 == 0b11
        assert not r.isProtectiveStopped() and not r.isEmergencyStopped()
        assert d.getSerialNumber() == "20235500001"
        assert d.polyscopeVersion() == "5.11.6.108949"
        assert d.robotmode() == "Robotmode: RUNNING" and d.safetymode() == "Safetymode: NORMAL"
        assert d.isInRemoteControl() and d.running() and d.getRobotModel() == "UR5"
        # RTDE data at 500 Hz: the controller clock runs 2 ms per package
        ts0, t0 = r.getTimestamp(), time.monotonic()
        wait_until(lambda: r.getTimestamp() - ts0 >= 0.2, 5.0)
        assert r.getTimestamp() - ts0 == pytest.approx(time.monotonic() - t0, abs=0.1)
        assert round((r.getTimestamp() - ts0) / 0.002, 6) == int(round((r.getTimestamp() - ts0) / 0.002))
    finally:
        c.disconnect()
        r.disconnect()
        d.disconnect()


def test_servoj_servostop_stopscript_the_other_motion_commands_and_the_watchdog(twin):
    host = twin.address
    r = rtde_receive.RTDEReceiveInterface(host)
    c = rtde_control.RTDEControlInterface(host)
    try:
        q0 = np.array(r.getActualQ())
        for i in range(300):  # 0.6 s of servoJ at 500 Hz, ramping joint 1 by 0.05 rad
            t0 = time.monotonic()
            target = q0.copy()
            target[0] += 0.05 * min(1.0, i / 200)
            assert c.servoJ(list(target), 0.5, 0.5, 0.002, 0.1, 300)
            time.sleep(max(0.0, 0.002 - (time.monotonic() - t0)))
        assert wait_until(lambda: abs(r.getActualQ()[0] - target[0]) < 1e-3, 3.0)
        # A blocking command returns when the script reports it done on the control connection; the
        # receive connection's newest package may be a few periods older, so the checks wait for it.
        still = lambda: max(abs(v) for v in r.getActualQd()) < 1e-6  # noqa: E731
        assert c.servoStop(4.0)
        assert wait_until(still, 1.0)
        # speedJ then speedStop
        assert c.speedJ([0.2, 0, 0, 0, 0, 0], 1.0, 0.002)
        assert wait_until(lambda: r.getActualQd()[0] > 0.19, 3.0)
        assert c.speedStop(5.0)
        assert wait_until(still, 1.0)
        # moveJ back and moveL 5 cm up (blocking, done/clear handshake)
        assert c.moveJ(list(q0), 1.0, 2.0)
        assert wait_until(lambda: np.allclose(r.getActualQ(), q0, atol=1e-9), 1.0)
        up = list(r.getActualTCPPose())
        up[2] += 0.05
        assert c.moveL(up, 0.25, 1.2)
        assert wait_until(lambda: np.allclose(r.getActualTCPPose(), up, atol=1e-6), 1.0)
        assert c.zeroFtSensor() and c.kickWatchdog()
        c.stopScript()
        assert wait_until(lambda: not c.isProgramRunning(), 3.0)
        assert wait_until(lambda: r.getRuntimeState() == 1, 1.0)
        assert any("stopScript" in e for e in events(twin))
        # the watchdog: with nothing kicking it, the script stops after 1/20 s
        assert c.reuploadScript() and wait_until(c.isProgramRunning, 3.0)
        assert c.setWatchdog(20.0)
        assert wait_until(lambda: not c.isProgramRunning(), 3.0)
        assert any("watchdog" in e for e in events(twin))
    finally:
        c.disconnect()
        r.disconnect()


def drive(driver, q_fn, duration_s, rate_hz=100.0, until=None):
    """Send q_fn(t) as targets at rate_hz for duration_s (or until until(status), at most duration_s);
    returns [(t, target, actual q, command, status)] sampled from the status."""
    out = []
    t0 = time.monotonic()
    while (now := time.monotonic()) - t0 < duration_s:
        q = q_fn(now - t0)
        driver.set_target_q(q, now)
        st = driver.status()
        out.append((now, q, st.q_rad, st.q_command, st))
        if until is not None and until(st):
            break
        time.sleep(max(0.0, 1.0 / rate_hz - (time.monotonic() - now)))
    return out


def windowed_tracking_errors(rec, window_s):
    """Per sample: the distance of the reported joints from the nearest command of the last window_s (by
    the servo tick that computed each command)."""
    ticks = [(r[4].t_tick_s, r[3]) for r in rec if r[3] is not None]
    out = []
    for *_, qa, _qc, st in rec:
        if qa is None:
            continue
        near = [qc for t, qc in ticks if st.t_tick_s - window_s <= t <= st.t_tick_s]
        if near:
            out.append(min(np.max(np.abs(qa - qc)) for qc in near))
    return out


@pytest.mark.parametrize("mode", ["servoj", "servol"])
def test_driver_servo_tracks_a_trajectory_within_the_stated_joint_error(twin, mode):
    cfg = URDriverConfig(host=twin.address, mode=mode, state_timeout_s=PATIENT_STATE_TIMEOUT_S)
    with URDriver(cfg) as arm:
        st = arm.wait_for(lambda s: s.state in ("holding", "running") and s.program_running, 10.0)
        q0 = st.q_rad.copy()
        assert np.allclose(st.q_command, q0)  # start-up: the first command is where the arm is

        def traj(t):
            q = q0.copy()
            ramp = min(1.0, t / 0.5)  # start from where the arm is: the trajectory itself starts at q0
            q[0] += ramp * 0.15 * math.sin(2 * math.pi * 0.5 * t)
            q[2] += ramp * 0.1 * math.sin(2 * math.pi * 0.25 * t)
            return q

        rec = drive(arm, traj, 1.6 if mode == "servoj" else 1.0)
        errs = [np.max(np.abs(qa - qc)) for _, _, qa, qc, _ in rec[50:] if qa is not None and qc is not None]
        near = windowed_tracking_errors(rec[50:], TWIN_LAG_WINDOW_S)
        why = (
            f"servo tracking error max {max(near):.4f} (latest command: {max(errs):.4f}) median "
            f"{np.median(errs):.4f} rad; {arm.status()}"
        )
        assert len(near) == len(errs) >= 25, why  # servol runs 1 s: about 50 samples after the first 50
        assert max(near) < TRACKING_ERROR_MAX_RAD and np.median(errs) < TRACKING_ERROR_MEDIAN_RAD, why
        # the command follows the target trajectory (delayed by the interpolation)
        late = [np.max(np.abs(qc - traj(t - rec[0][0] - cfg.interp_delay_s))) for t, _, _, qc, _ in rec[60:]]
        assert np.median(late) < 0.01
        assert arm.status().state == "running"
    assert arm.left_safe is True and "ended" in arm.left_safe_detail
    assert any("stopScript" in e for e in events(twin))


def test_the_servo_process_relays_the_arm_status_on_a_100_hz_grid(twin):
    # regression: "10 ms since the last" on 2 ms servo ticks relayed every 12 ms (the recording's arm
    # stream ran at 89 Hz and its cadence gate flagged every episode)
    with URDriver(URDriverConfig(host=twin.address, state_timeout_s=PATIENT_STATE_TIMEOUT_S)) as arm:
        arm.wait_for(lambda s: s.state in ("holding", "running") and s.q_rad is not None, 10.0)
        stamps: list[float] = []
        arm.add_status_listener(lambda st: stamps.append(st.t_s))
        assert wait_until(lambda: len(stamps) >= 200)
    dt_ms = np.diff(np.array(stamps)) * 1e3
    # the median, not the mean: a loaded machine's late ticks restart the grid, they do not shift it
    assert 9.0 <= np.median(dt_ms) <= 10.5, np.percentile(dt_ms, [10, 50, 90])


def test_first_target_far_away_ramps_instead_of_jumping(twin):
    with URDriver(URDriverConfig(host=twin.address, joint_speed_max_rad_s=0.5, joint_acc_max_rad_s2=2.0)) as arm:
        st = arm.wait_for(lambda s: s.state in ("holding", "running") and s.q_rad is not None, 10.0)
        q0 = st.q_rad.copy()
        far = q0 + np.array([0.4, 0, 0, 0, 0, 0])
        samples = []
        t0 = time.monotonic()
        while time.monotonic() - t0 < 0.9:
            arm.set_target_q(far)
            s = arm.status()
            samples.append((s.t_tick_s, s.q_command[0]))
            time.sleep(0.01)
        speeds = [abs(b[1] - a[1]) / (b[0] - a[0]) for a, b in zip(samples, samples[1:]) if b[0] > a[0]]
        assert max(speeds) < 0.5 * 1.1  # never faster than the ramp's joint speed limit
        assert samples[-1][1] > q0[0] + 0.15  # ...and it does get there


def test_force_limit_freezes_the_command_at_the_next_servo_tick(twin):
    guard = ForceLimit(ArmLimitsConfig(force_limit_n=30.0))
    cfg = URDriverConfig(host=twin.address, state_timeout_s=PATIENT_STATE_TIMEOUT_S)
    with URDriver(cfg, force_guard=guard) as arm:
        st = arm.wait_for(lambda s: s.state in ("holding", "running") and s.q_rad is not None, 10.0)
        q0 = st.q_rad.copy()
        drive(arm, lambda t: q0 + np.array([0.1 * t, 0, 0, 0, 0, 0]), 0.5)
        assert arm.note_force([0.0, 0.0, 10.0, 0, 0, 0], time.monotonic()) is None
        t_sample = time.monotonic()
        assert "FT300 force" in arm.note_force([0.0, 0.0, 45.0, 0, 0, 0], t_sample)
        st = arm.wait_for(lambda s: s.force_stop is not None and "t_in_pipe_s" in s.force_stop, 5.0)
        fs = st.force_stop
        # applied by the first servo tick that could see it: the tick before it started before the stop was in
        # the pipe (t_in_pipe_s: after the write), and it was applied after the stop was sent (t_sent_s: before
        # the write; the sender can be descheduled between the two, and a tick can start in between)
        assert fs["t_prev_tick_s"] < fs["t_in_pipe_s"] and fs["t_sent_s"] <= fs["t_applied_s"]
        # a gross-failure bound (a loaded host can keep the servo process off the CPU for a few hundred ms);
        # the structural check above is exact
        assert fs["t_applied_s"] - t_sample < 1.0
        frozen = np.array(fs["q_frozen"])
        drive(arm, lambda t: q0 + np.array([0.3, 0, 0, 0, 0, 0]), 0.3)  # targets keep coming: ignored
        st = arm.status()
        assert st.state == "force_stop" and np.allclose(st.q_command, frozen, atol=1e-12)
        arm.resume()
        assert arm.wait_for(lambda s: s.force_stop is None and not s.needs_resume, 3.0)
        # it follows again (at the ramp's pace, which counts servo ticks: a loaded host runs fewer of them)
        drive(
            arm,
            lambda t: frozen + np.array([0.02, 0, 0, 0, 0, 0]),
            5.0,
            until=lambda s: s.q_command[0] > frozen[0] + 0.01,
        )
        assert arm.status().q_command[0] > frozen[0] + 0.01
        # the second source: the UR's own TCP force (below the twin's 150 N protective stop)
        twin.inject("contact", wrench=[0.0, 0.0, 100.0, 0.0, 0.0, 0.0])
        st = arm.wait_for(lambda s: s.force_stop is not None, 3.0)
        assert st.state == "force_stop" and "UR TCP force 100.0 N" in st.force_stop["reason"]
        assert not ArmFeedback.from_status(st).ok  # the arm path pauses on it
        twin.inject("contact", force_n=0.0)


class Teleop:
    """The test's stand-in for the teleop runtime: scripted tracker -> arm path -> driver at 100 Hz."""

    def __init__(self, path, driver):
        self.path, self.driver = path, driver
        self.t0 = time.monotonic()

    def hand(self, now):
        t = now - self.t0
        return np.array([0.03 * math.sin(2 * math.pi * 0.5 * t), 0.01 * t, 0.0])

    def sample(self, now):
        return PoseSample(now, self.hand(now), np.array([1.0, 0.0, 0.0, 0.0]))

    def feedback(self):
        return ArmFeedback.from_status(self.driver.status())

    def engage(self, timeout_s=10.0):
        """The operator re-engages: the driver resumes (it holds after any stop), then the clutch closes."""
        self.driver.resume()

        def attempt():
            now = time.monotonic()
            fb = self.feedback()
            return fb is not None and fb.ok and self.path.engage(now, fb, self.sample(now))[0]

        assert wait_until(attempt, timeout_s, 0.02), f"could not engage: {self.driver.status()}"

    def run_until(self, pred, timeout_s):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            now = time.monotonic()
            cmd = self.path.step(now, self.sample(now), self.feedback())
            if cmd.moving:
                self.driver.set_target_q(cmd.q_rad, now)
            if pred(cmd, self.driver.status()):
                return cmd
            time.sleep(0.01)
        raise AssertionError(f"timed out: path {self.path.state} ({self.path.reason}); arm {self.driver.status()}")


def test_excessive_contact_force_protective_stops_pauses_the_path_and_unlock_plus_reengage_resumes(twin):
    with URDriver(URDriverConfig(host=twin.address)) as arm:
        op = Teleop(ArmPath(), arm)
        op.engage()
        op.run_until(lambda cmd, st: cmd.moving and st.state == "running", 5.0)
        twin.inject("contact", force_n=200.0)  # above the twin's 150 N contact limit
        cmd = op.run_until(lambda cmd, st: cmd.state == "paused", 5.0)
        assert not cmd.moving and "protective" in cmd.reason
        st = arm.wait_for(lambda s: s.state == "protective_stop", 3.0)
        assert st.protective_stopped and not st.program_running
        h = arm.health.snapshot()
        assert h.state.value == "fault" and "protective stop" in h.message and twin.address in h.message
        assert any("contact force 200 N" in e for e in events(twin))
        # motion is refused while stopped: the path holds, the driver sends nothing
        op.run_until(lambda cmd, st: True, 0.2)
        assert arm.status().state == "protective_stop"
        twin.inject("contact", force_n=0.0)
        d = dashboard_client.DashboardClient(twin.address)
        d.connect()

        def unlock():
            try:
                d.unlockProtectiveStop()  # the twin refuses it for 0.3 s after the stop
                return True
            except Exception:  # noqa: BLE001 - ur_rtde raises a plain RuntimeError/logic_error
                return False

        assert wait_until(unlock, 5.0, 0.05)
        d.disconnect()
        # the driver re-uploads the script, but still holds: the path stays paused until re-engaged
        st = arm.wait_for(lambda s: s.program_running and s.state == "holding", 10.0)
        assert st.needs_resume
        cmd = op.run_until(lambda cmd, st: True, 0.2)
        assert cmd.state == "paused" and not cmd.moving
        op.engage()
        q_before = arm.status().q_rad.copy()
        op.run_until(lambda cmd, st: st.state == "running" and np.max(np.abs(st.q_rad - q_before)) > 1e-3, 5.0)


def test_emergency_stop_and_its_recovery_through_the_dashboard(twin):
    with URDriver(URDriverConfig(host=twin.address)) as arm:
        assert arm.wait_for(lambda s: s.state in ("holding", "running"), 10.0)
        twin.inject("emergency_stop")
        st = arm.wait_for(lambda s: s.state == "emergency_stop", 3.0)
        assert st.emergency_stopped and st.needs_resume
        twin.inject("release_emergency_stop")
        assert arm.wait_for(lambda s: s.state == "robot_not_running", 3.0)
        d = dashboard_client.DashboardClient(twin.address)
        d.connect()
        d.powerOn()
        d.brakeRelease()
        d.disconnect()
        st = arm.wait_for(lambda s: s.state == "holding" and s.program_running, 10.0)
        arm.resume()
        q0 = st.q_rad.copy()
        moved = lambda s: s.q_rad is not None and s.q_rad[5] > q0[5] + 0.02  # noqa: E731
        drive(arm, lambda t: q0 + np.array([0, 0, 0, 0, 0, 0.05 * min(1.0, 2 * t)]), 5.0, until=moved)
        assert moved(arm.status())


def test_driver_reports_the_lost_controller_and_reconnects_after_the_twin_restarts(twin):
    host = twin.address
    with URDriver(URDriverConfig(host=host)) as arm:
        st = arm.wait_for(lambda s: s.state in ("holding", "running"), 10.0)
        twin.stop()
        st = arm.wait_for(lambda s: s.state == "lost", 5.0)
        assert host in st.fault and "UR5e" in st.fault and "reconnects" in st.fault
        assert st.needs_resume
        arm.set_target_q(UR5E_START_Q)  # harmless while lost: nothing to send it to
        twin2 = URTwinProcess(host, ["--unlock-delay-s", "0.3"]).start()
        try:
            st = arm.wait_for(lambda s: s.state == "holding" and s.program_running, 20.0)
            assert st is not None and st.needs_resume and st.reconnects >= 1
            h = arm.health.snapshot()
            assert h.ok and h.losses >= 1 and h.recoveries >= 1 and host in h.last_problem
            arm.resume()
            q0 = st.q_rad.copy()
            moved = lambda s: s.q_rad is not None and s.q_rad[0] > q0[0] + 0.02  # noqa: E731
            drive(arm, lambda t: q0 + np.array([0.05 * min(1.0, 2 * t), 0, 0, 0, 0, 0]), 5.0, until=moved)
            assert moved(arm.status())
        finally:
            arm.close()
            twin2.stop()


def test_stalled_stream_and_dropped_connections_are_faults_the_driver_recovers_from(twin):
    with URDriver(URDriverConfig(host=twin.address, state_timeout_s=0.2)) as arm:
        assert arm.wait_for(lambda s: s.state in ("holding", "running"), 10.0)
        twin.inject("stall", duration_s=1.0)
        st = arm.wait_for(lambda s: s.state == "lost", 3.0)
        assert "stalled" in st.fault
        st = arm.wait_for(lambda s: s.state == "holding" and s.program_running, 20.0)
        assert st.reconnects == 1
        twin.inject("drop")
        assert arm.wait_for(lambda s: s.state == "lost", 3.0)
        st = arm.wait_for(lambda s: s.state == "holding" and s.program_running, 20.0)
        assert st.reconnects == 2
        arm.resume()
        q0 = st.q_rad.copy()
        moved = lambda s: s.q_rad is not None and s.q_rad[1] > q0[1] + 0.01  # noqa: E731
        drive(arm, lambda t: q0 + np.array([0, 0.03 * min(1.0, 2 * t), 0, 0, 0, 0]), 5.0, until=moved)
        assert moved(arm.status())


def test_sigterm_to_a_process_driving_the_arm_runs_servostop_and_stopscript(twin):
    code = textwrap.dedent(
        f"""
        import time, numpy as np
        from glovity.devices.arm.driver import URDriver, URDriverConfig
        from glovity.runtime.signals import sigterm_as_interrupt
        with sigterm_as_interrupt(), URDriver(URDriverConfig(host="{twin.address}")) as arm:
            st = arm.wait_for(lambda s: s.state in ("holding", "running"), 10.0)
            q0 = st.q_rad.copy()
            print("moving", flush=True)
            t0 = time.monotonic()
            while True:
                arm.set_target_q(q0 + np.array([0.05 * np.sin(time.monotonic() - t0), 0, 0, 0, 0, 0]))
                time.sleep(0.01)
        """
    )
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "moving"
        time.sleep(0.3)  # let it move (what is checked is what happens on SIGTERM)
        os.kill(proc.pid, signal.SIGTERM)
        proc.wait(15.0)
    finally:
        if proc.poll() is None:
            proc.kill()
    ev = events(twin)
    servo_stop = [i for i, e in enumerate(ev) if e.startswith("servoStop")]
    stop_script = [i for i, e in enumerate(ev) if "stopScript" in e]
    assert servo_stop and stop_script and servo_stop[-1] < stop_script[-1]
    assert twin.query("stats")["program_running"] is False
