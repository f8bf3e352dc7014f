"""Forearm driver (dynamixel-sdk) against the forearm twin on a pty."""

import time

import numpy as np
import pytest

from glovity.config import from_mapping
from glovity.devices.forearm import calibration as calib
from glovity.devices.forearm import xl330
from glovity.devices.forearm.bus import Forearm, ForearmConfig, ForearmHardwareError, min_watchdog_ms
from glovity.devices.usb import check_latency_timer
from glovity.devices.forearm.twin import ForearmTwin
from glovity.errors import ConfigError, DeviceError

IDS = [1, 2, 3, 4]
START_DEG = [170.0, 175.0, 185.0, 190.0]
PULSE_DEG = xl330.DEG_PER_PULSE
# The twin shares this process (and the GIL) with the SDK's busy-polling reader: on a loaded
# 2-core machine a reply can take longer than the SDK's 34 ms, so the tests wait longer.
PATIENT_MS = 250.0


class FakeClock:
    def __init__(self, t=100.0):
        self.t = t

    def __call__(self):
        return self.t


_MADE: list = []  # every Forearm a test made: closed before its twin stops, whether or not the test passed


@pytest.fixture
def twin():
    tw = ForearmTwin(return_delay_time=0, initial_position_deg=START_DEG)
    tw.start()
    yield tw
    # regression: a test that failed before its own close() left its port registered as open in this
    # process; the next twin got the same pty path and 25 later tests failed "already open in this program"
    while _MADE:
        _MADE.pop().close()
    tw.stop()
    assert tw.error is None


def make(twin, clock=None, calibration=None, **kw):
    kw.setdefault("neutral_settle_s", 0.3)
    kw.setdefault("rx_timeout_floor_ms", PATIENT_MS)
    kw.setdefault("bus_watchdog_ms", min_watchdog_ms(kw["rx_timeout_floor_ms"]))
    cfg = ForearmConfig(port=twin.path, **kw)
    cal = calibration or calib.default_calibration(IDS, "test")
    fa = Forearm(cfg, calibration=cal, clock=clock or FakeClock())
    _MADE.append(fa)
    return fa


def prime(fa, clock):
    """Run through the start ramp (ramp_s >= 0.1 s is enforced) with a long time step, so the next
    command is shaped by neither the ramp nor the slew limit."""
    fa.set_angles_deg(fa.commanded_deg)
    clock.t += 11.0


def goals(twin):
    return np.array(twin.goal_positions_deg())


def goals_reach(twin, expected, timeout_s=1.0):
    """A sync write has no reply: poll until the twin has applied it."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if np.allclose(goals(twin), expected, atol=PULSE_DEG):
            return True
        time.sleep(0.005)
    return np.allclose(goals(twin), expected, atol=PULSE_DEG)


def torque(twin):
    return [twin.register(i, "torque_enable") for i in IDS]


def test_config_errors_name_the_field():
    with pytest.raises(ConfigError, match="baud"):
        from_mapping(ForearmConfig, {"baud": 12345})
    with pytest.raises(ConfigError, match="servo_ids"):
        from_mapping(ForearmConfig, {"servo_ids": [1, 2, 2, 3]})
    with pytest.raises(ConfigError, match="operating_mode"):
        from_mapping(ForearmConfig, {"operating_mode": "velocity"})
    assert from_mapping(ForearmConfig, {"baud": 4_000_000}).baud == 4_000_000


def test_connect_writes_mode_goal_current_and_the_calibrated_limits_into_the_servo_registers(twin):
    cal = calib.ForearmCalibration(
        "test", [calib.ServoCalibration(1, 175.0, 160.0, 200.0)] + [calib.ServoCalibration(i) for i in (2, 3, 4)]
    )
    with make(twin, calibration=cal, goal_current_ma=250.0):
        assert [twin.register(i, "operating_mode") for i in IDS] == [5] * 4
        assert [twin.register(i, "goal_current") for i in IDS] == [250] * 4
        assert twin.register(1, "min_position_limit") == xl330.deg_to_pulse(160.0)
        assert twin.register(1, "max_position_limit") == xl330.deg_to_pulse(200.0)
        assert twin.register(2, "max_position_limit") == xl330.deg_to_pulse(210.0)
        assert torque(twin) == [1] * 4


def test_position_mode_option_selects_operating_mode_3(twin):
    with make(twin, operating_mode="position"):
        assert [twin.register(i, "operating_mode") for i in IDS] == [3] * 4


def test_torque_on_holds_the_present_position(twin):
    with make(twin):
        assert goals_reach(twin, START_DEG)


def test_commands_are_clamped_to_the_calibrated_range_and_nan_means_neutral(twin):
    clock = FakeClock()
    with make(twin, clock) as fa:
        prime(fa, clock)
        sent = fa.set_angles_deg([0.0, 400.0, float("nan"), 195.0])
        assert np.allclose(sent, [150.0, 210.0, 180.0, 195.0])
        assert goals_reach(twin, sent)


def test_slew_limit_bounds_the_step_per_elapsed_time(twin):
    clock = FakeClock()
    with make(twin, clock, ramp_s=0.1, slew_deg_per_s=100.0) as fa:
        prime(fa, clock)
        fa.set_angles_deg(START_DEG)
        clock.t += 0.01
        sent = fa.set_angles_deg([200.0] * 4)
        assert np.allclose(sent, np.array(START_DEG) + 1.0, atol=PULSE_DEG)
        clock.t += 0.05
        sent = fa.set_angles_deg([200.0] * 4)
        assert np.allclose(sent, np.minimum(np.array(START_DEG) + 6.0, 200.0), atol=PULSE_DEG)
        assert goals_reach(twin, sent)


def test_first_command_ramps_from_the_present_position(twin):
    clock = FakeClock()
    with make(twin, clock, ramp_s=1.0, slew_deg_per_s=720.0) as fa:
        start = np.array(START_DEG)
        assert np.allclose(fa.set_angles_deg([200.0] * 4), start, atol=PULSE_DEG)  # t = 0 into the ramp
        clock.t += 0.5
        assert np.allclose(fa.set_angles_deg([200.0] * 4), (start + 200.0) / 2, atol=PULSE_DEG)
        clock.t += 0.6
        assert np.allclose(fa.set_angles_deg([200.0] * 4), 200.0)
        # restart_ramp (after a stale stream) ramps again from where it is
        fa.go_neutral()
        fa.restart_ramp()
        clock.t += 0.1
        assert np.allclose(fa.set_angles_deg([200.0] * 4), 180.0)
        clock.t += 0.25
        assert np.allclose(fa.set_angles_deg([200.0] * 4), 185.0)


def test_close_goes_to_neutral_then_turns_torque_off_and_is_idempotent(twin):
    clock = FakeClock()
    fa = make(twin, clock)
    fa.connect()
    prime(fa, clock)
    fa.set_angles_deg([200.0, 160.0, 200.0, 160.0])
    fa.close()
    assert np.allclose(goals(twin), 180.0, atol=PULSE_DEG)
    assert np.allclose(twin.present_positions_deg(), 180.0, atol=2.0)
    assert torque(twin) == [0] * 4
    fa.close()
    assert not fa.connected


@pytest.mark.parametrize("exc", [RuntimeError, KeyboardInterrupt])
def test_an_exception_or_ctrl_c_inside_the_context_leaves_neutral_and_torque_off(twin, exc):
    clock = FakeClock()
    with pytest.raises(exc):
        with make(twin, clock) as fa:
            prime(fa, clock)
            fa.set_angles_deg([205.0] * 4)
            raise exc()
    assert np.allclose(goals(twin), 180.0, atol=PULSE_DEG)
    assert torque(twin) == [0] * 4


def test_hardware_error_turns_torque_off_and_names_the_servo_and_the_bits(twin):
    with make(twin) as fa:
        twin.inject_hardware_error(3, xl330.HW_OVERLOAD | xl330.HW_INPUT_VOLTAGE)
        with pytest.raises(ForearmHardwareError) as info:
            fa.read_status()
        e = info.value
        assert e.servo_id == 3 and e.names == ["input voltage error", "overload"]
        assert "servo id 3" in str(e) and "overload" in str(e) and "input voltage error" in str(e)
        assert torque(twin) == [0] * 4
        assert not fa.torque_on
        with pytest.raises(DeviceError):
            fa.set_angles_deg([180.0] * 4)


def test_connect_refuses_a_servo_already_in_shutdown(twin):
    twin.inject_hardware_error(2, xl330.HW_OVERHEATING)
    with pytest.raises(ForearmHardwareError, match="servo id 2.*overheating"):
        make(twin).connect()
    assert torque(twin) == [0] * 4


def test_status_reports_position_current_and_temperature_with_either_read(twin):
    twin.set_contact(1, contact_deg=165.0, direction=1, stiffness_ma_per_deg=10.0)
    for fast in (True, False):
        with make(twin, fast_sync_read=fast) as fa:
            st = fa.read_status()
            assert np.allclose(st.position_deg, twin.present_positions_deg(), atol=PULSE_DEG)
            assert st.hardware_error == [0] * 4
            assert np.all(st.temperature_c == 30)
            assert st.current_ma[0] > 0 and st.current_ma[1] == 0  # servo 1 presses into its contact


def test_missing_servo_fails_connect_naming_the_id_and_the_port(twin):
    twin.set_responsive(2, False)
    with pytest.raises(DeviceError, match=r"no reply from servo id 2") as info:
        make(twin).connect()
    assert twin.path in str(info.value)


def test_a_servo_of_another_model_is_refused(twin):
    twin.servo(4).set("model_number", 1030)
    with pytest.raises(DeviceError, match="servo id 4 is model 1030"):
        make(twin).connect()


def test_return_delay_time_is_warned_with_the_fix_or_written_when_configured():
    with ForearmTwin(return_delay_time=250) as tw:
        with make(tw) as fa:
            assert any("Return Delay Time" in w and "register 9 = 0" in w for w in fa.warnings)
        with make(tw, return_delay_time_us=0) as fa:
            assert not any("Return Delay Time" in w for w in fa.warnings)
        assert [tw.register(i, "return_delay_time") for i in IDS] == [0] * 4


def test_latency_timer_check_reads_sysfs_and_gives_the_exact_fix(tmp_path, monkeypatch):
    d = tmp_path / "ttyUSB7"
    d.mkdir()
    (d / "latency_timer").write_text("16\n")
    msg = check_latency_timer("/dev/ttyUSB7", 1, "forearm", sysfs_root=tmp_path)
    assert f"echo 1 | sudo tee {d / 'latency_timer'}" in msg and "16 ms" in msg and msg.startswith("forearm:")
    (d / "latency_timer").write_text("1\n")
    assert check_latency_timer("/dev/ttyUSB7", 1, "forearm", sysfs_root=tmp_path) is None
    # a pty has no latency timer: skipped quietly
    assert check_latency_timer("/dev/pts/9", 1, "forearm", sysfs_root=tmp_path) is None


def test_saved_calibration_is_loaded_by_device_id(twin):
    cal = calib.ForearmCalibration("rig-7", [calib.ServoCalibration(i, 170.0, 150.0, 190.0) for i in IDS])
    path = calib.save(cal)
    assert path.name == "rig-7.json"
    fa = Forearm(
        ForearmConfig(
            port=twin.path, device_id="rig-7", neutral_settle_s=0.2, rx_timeout_floor_ms=PATIENT_MS, bus_watchdog_ms=500
        )
    )
    with fa:
        assert np.allclose(fa.min_deg, 150.0) and np.allclose(fa.max_deg, 190.0)
        assert np.allclose(fa.neutral_deg, 170.0)
        assert twin.register(2, "max_position_limit") == xl330.deg_to_pulse(190.0)


def test_invalid_calibration_is_rejected_naming_the_servo():
    with pytest.raises(ConfigError, match="servo 2"):
        calib.save(calib.ForearmCalibration("x", [calib.ServoCalibration(2, 100.0, 150.0, 190.0)]))


# -- glovity wrench calibrate ---------------------------------------------------------


def test_calibrate_non_interactive_captures_present_positions_as_neutral(twin, capsys):
    import json

    from glovity.cli.main import main

    for sid, deg in zip(IDS, [176.0, 181.0, 184.0, 179.0]):
        twin.move_by_hand(sid, deg)
    rc = main(
        [
            "wrench",
            "calibrate",
            "--port",
            twin.path,
            "--yes",
            "--half-range-deg",
            "20",
            "--device-id",
            "rig-1",
            "--rx-timeout-ms",
            str(PATIENT_MS),
            "--json",
        ]
    )
    assert rc == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    saved = calib.load("rig-1", IDS)
    assert out["path"].endswith("rig-1.json")
    for s, deg in zip(saved.servos, [176.0, 181.0, 184.0, 179.0]):
        assert abs(s.neutral_deg - deg) <= PULSE_DEG
        assert abs(s.min_deg - (deg - 20.0)) <= PULSE_DEG and abs(s.max_deg - (deg + 20.0)) <= PULSE_DEG
    assert torque(twin) == [0] * 4  # limp during and after calibration


def test_calibrate_interactive_captures_neutral_and_both_limits_at_each_enter(twin, monkeypatch, capsys):
    from glovity.cli.main import main

    # the wearer: at each prompt, servos are where the wearer put them before pressing Enter
    poses = iter([[180.0, 182.0, 178.0, 180.0], [150.0, 200.0, 160.0, 205.0], [210.0, 165.0, 195.0, 150.0]])

    def wearer(prompt=""):
        for sid, deg in zip(IDS, next(poses)):
            twin.move_by_hand(sid, deg)
        return ""

    monkeypatch.setattr("builtins.input", wearer)
    assert (
        main(["wrench", "calibrate", "--port", twin.path, "--device-id", "rig-2", "--rx-timeout-ms", str(PATIENT_MS)])
        == 0
    )
    saved = {s.servo_id: s for s in calib.load("rig-2", IDS).servos}
    assert abs(saved[2].neutral_deg - 182.0) <= PULSE_DEG
    assert abs(saved[2].min_deg - 165.0) <= PULSE_DEG and abs(saved[2].max_deg - 200.0) <= PULSE_DEG
    assert abs(saved[4].min_deg - 150.0) <= PULSE_DEG and abs(saved[4].max_deg - 205.0) <= PULSE_DEG
    assert "saved" in capsys.readouterr().out


def test_calibrate_refuses_a_neutral_outside_the_captured_limits(twin, monkeypatch):
    from glovity.cli.main import main

    poses = iter([[180.0] * 4, [150.0] * 4, [170.0] * 4])  # neutral 180 is beyond both ends

    def wearer(prompt=""):
        for sid, deg in zip(IDS, next(poses)):
            twin.move_by_hand(sid, deg)
        return ""

    monkeypatch.setattr("builtins.input", wearer)
    assert (
        main(["wrench", "calibrate", "--port", twin.path, "--device-id", "rig-3", "--rx-timeout-ms", str(PATIENT_MS)])
        == 1
    )
    assert not calib.storage.calibration_path("forearm", "rig-3").exists()


def test_no_command_leaves_the_safe_range_or_exceeds_the_slew_limit():
    from hypothesis import given, settings, strategies as st

    clock = FakeClock()
    slew = 200.0
    cal = calib.ForearmCalibration(
        "p",
        [
            calib.ServoCalibration(1, 180.0, 150.0, 200.0),
            calib.ServoCalibration(2, 170.0, 160.0, 190.0),
            calib.ServoCalibration(3, 180.0, 120.0, 240.0),
            calib.ServoCalibration(4, 185.0, 175.0, 195.0),
        ],
    )
    angle = st.one_of(st.floats(-1e6, 1e6), st.just(float("nan")), st.just(float("inf")))
    with ForearmTwin(return_delay_time=0) as tw:
        fa = make(tw, clock, calibration=cal, ramp_s=0.3, slew_deg_per_s=slew)
        with fa:
            lo, hi = fa.min_deg, fa.max_deg

            @settings(max_examples=60, deadline=None)
            @given(
                st.lists(
                    st.tuples(st.lists(angle, min_size=4, max_size=4), st.floats(0.0, 0.2)), min_size=1, max_size=8
                )
            )
            def check(commands):
                prev = fa.commanded_deg
                for angles, dt in commands:
                    clock.t += dt
                    sent = fa.set_angles_deg(angles)
                    # a servo may still be ramping in from outside its range; it never moves further out
                    out_lo = np.minimum(prev, lo)
                    out_hi = np.maximum(prev, hi)
                    assert np.all(sent >= out_lo - 1e-9) and np.all(sent <= out_hi + 1e-9)
                    assert np.all(np.abs(sent - prev) <= slew * dt + 1e-9)
                    prev = sent

            check()
            assert np.all(fa.commanded_deg >= lo - 1e-9) and np.all(fa.commanded_deg <= hi + 1e-9)


def test_a_servo_reporting_a_position_beyond_one_turn_is_refused_before_torque_on():
    with ForearmTwin(return_delay_time=0, initial_position_deg=[180.0, 540.0, 180.0, 180.0]) as tw:
        with pytest.raises(DeviceError, match="servo id 2 reports 540.0 deg"):
            make(tw).connect()
        assert [tw.register(i, "torque_enable") for i in IDS] == [0] * 4


def test_without_fast_sync_read_in_the_firmware_the_driver_falls_back_to_sync_read():
    with ForearmTwin(return_delay_time=0, initial_position_deg=START_DEG) as tw:
        tw.supports_fast_sync_read = False
        with make(tw) as fa:  # three fast reads time out before the fallback
            assert any("using Sync Read" in w for w in fa.warnings)
            st = fa.read_status()
            assert st is not None and np.allclose(st.position_deg, START_DEG, atol=PULSE_DEG)
        assert tw.counts["sync read"] >= 2


def test_a_port_that_does_not_exist_fails_connect_naming_the_port_and_the_fix(tmp_path):
    port = str(tmp_path / "ttyUSB-nope")
    with pytest.raises(DeviceError, match="cannot open .*ttyUSB-nope.*dialout"):
        Forearm(ForearmConfig(port=port)).connect()


def _replay_port_handler(sdk):
    class ReplayPortHandler(sdk.PortHandler):
        """The bytes that arrive after each request, from a queue; an empty queue is an instant timeout."""

        def __init__(self):
            super().__init__("replay")
            self.is_open, self.baudrate, self.tx_time_per_byte = True, 1_000_000, 0.01
            self.replies: list[bytes] = []
            self._rx = b""

        def clearPort(self):  # noqa: N802
            pass

        def writePort(self, packet):  # noqa: N802
            self._rx += self.replies.pop(0) if self.replies else b""
            return len(packet)

        def readPort(self, length):  # noqa: N802
            out, self._rx = self._rx[:length], self._rx[length:]
            return out

        def isPacketTimeout(self):  # noqa: N802
            return not self._rx

    return ReplayPortHandler()


def test_a_late_reply_of_another_read_never_passes_for_the_hardware_error_read():
    """Regression: a late 1-byte reply of the Bus Watchdog read (value 5) was taken as Hardware Error Status
    0x05 (input voltage + overheating) by the next read and turned every servo off. The reads of a status
    cycle have distinct reply lengths, and a hardware error is confirmed before it is acted on."""
    import dynamixel_sdk as sdk

    from glovity.devices.forearm import protocol2 as p2

    fa = Forearm(ForearmConfig(port="replay"), calibration=calib.default_calibration(IDS, "test"))
    ph = _replay_port_handler(sdk)
    fa.attach(ph, sdk.PacketHandler(2.0), sdk)
    late_watchdog = p2.build_fast_sync_read_status([(0, sid, bytes([5])) for sid in IDS])
    ph.replies = [late_watchdog]
    assert fa.read_status() is None  # refused: the hardware-error read returns 2 bytes per servo
    assert fa.hardware_fault is None and fa.status_read_failures == 1
    # a 2-byte reply that claims an error is asked again; a servo that then reads 0 is not shut down
    claims = p2.build_fast_sync_read_status([(0, sid, bytes([0, 5 if sid == 2 else 0])) for sid in IDS])
    ph.replies = [claims, p2.build_status(2, 0, bytes([0]))]
    assert fa.read_status() is None and fa.hardware_fault is None


def test_stop_confirms_neutral_from_each_servos_registers_when_the_group_status_read_gets_no_reply(twin):
    """Regression (e2e on a loaded machine): the one group status read after neutral got no reply in time and
    the forearm was reported "not left safe" although every servo then read back torque off at neutral.
    The register read-back of each servo now decides; a servo that cannot confirm still fails."""
    clock = FakeClock()
    fa = make(twin, clock)
    fa.connect()
    prime(fa, clock)
    fa.set_angles_deg([200.0, 160.0, 200.0, 160.0])
    real = fa._read_status_once
    fa._read_status_once = lambda check: None  # every group status read goes unanswered
    fa.close()
    fa._read_status_once = real
    assert fa.safe_error is None, fa.safe_error
    rb = fa.last_readback
    assert rb.torque_off and rb.at_neutral, rb.summary()
    assert torque(twin) == [0] * 4


def test_stop_without_any_reply_is_not_confirmed_safe(twin):
    clock = FakeClock()
    fa = make(twin, clock)
    fa.connect()
    prime(fa, clock)
    fa._read_status_once = lambda check: None

    def no_reply(*a, **k):
        raise fa._link_error("read", "no reply")

    fa._read_once = no_reply  # and no register read-back is answered either
    fa.close()
    assert fa.safe_error is not None and "not left safe" in str(fa.safe_error)


def test_neutral_after_a_fired_bus_watchdog_clears_it_and_is_confirmed_and_stop_leaves_safe(twin):
    # Regression (test_wrench_run_process under load): after a host stall the Bus Watchdog had fired, so the
    # goals were read-only; the stop's neutral then failed ("Goal Position reads 175.8 deg, commanded 180.0")
    # and the watchdog was cleared only afterwards, so the stop said "not left safe".
    clock = FakeClock()
    fa = make(twin, clock, bus_watchdog_ms=1000, read_period_s=0.5)  # the keeper's reads come late
    fa.connect()
    prime(fa, clock)
    fa.set_angles_deg([200.0, 160.0, 200.0, 160.0])
    assert goals_reach(twin, [200.0, 160.0, 200.0, 160.0])
    twin.fire_bus_watchdog(2)
    assert fa.go_neutral(verify=True) is not None  # confirmed by reading the goals back
    assert np.allclose(goals(twin), 180.0, atol=PULSE_DEG)
    assert twin.register(2, "bus_watchdog") == fa.config.watchdog_units  # cleared and re-armed
    fa.set_angles_deg([200.0, 160.0, 200.0, 160.0])
    twin.fire_bus_watchdog(3)
    fa.close()
    assert fa.safe_error is None and fa.last_readback is not None and fa.last_readback.safe
    assert np.allclose(goals(twin), 180.0, atol=PULSE_DEG) and torque(twin) == [0] * 4
