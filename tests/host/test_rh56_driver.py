"""RH56 driver and bus scheduler against the RH56 twin over a real pseudo-terminal."""

import time

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from glovity.config import from_mapping
from glovity.devices.rh56 import codec as c
from glovity.devices.rh56.bus import FrameClock, HandBus, HandBusConfig
from glovity.devices.rh56.driver import (
    RH56,
    RH56ChecksumError,
    RH56Config,
    RH56Timeout,
    RH56WriteRejected,
)
from glovity.devices.rh56.twin import RH56Twin, VirtualObject
from glovity.errors import ConfigError, DeviceNotFound


def wait_for(pred, timeout_s=3.0, period_s=0.01):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        v = pred()
        if v:
            return v
        time.sleep(period_s)
    return pred()


@pytest.fixture
def twin():
    with RH56Twin(wire_time=False) as t:
        yield t


@pytest.fixture
def hand(twin):
    with RH56(RH56Config(port=twin.path, timeout_s=0.1)) as h:
        yield h


def test_connect_reads_every_register_group_of_a_fresh_hand(hand):
    assert hand.read_angles() == (1000,) * 6
    assert hand.read_forces() == (0,) * 6
    assert hand.read_error() == (0,) * 6
    assert hand.read_status() == (2,) * 6  # position reached
    assert hand.read_temp() == (35,) * 6
    assert hand.read_baud_code() == 0  # 115 200


def test_set_angles_clamps_out_of_range_commands(hand, twin):
    sent = hand.set_angles([-50, 2000, 500, 999.6, None, 0])
    assert sent == (0, 1000, 500, 1000, -1, 0)
    assert twin.angle_set() == (0, 1000, 500, 1000, 1000, 0)  # None left thumb bend unchanged


def test_fingers_move_toward_the_set_angle_at_the_set_speed(hand, twin):
    hand.set_speed([1000, 1000, 1000, 1000, 250, 1000])
    hand.set_angles([0] * 6)
    time.sleep(0.3)
    a = hand.read_angles()
    # 1000 units in ~0.8 s at speed 1000: partly closed after 0.3 s, the slow thumb less so.
    assert 0 < a[0] < 1000 and a[4] > a[0]
    assert wait_for(lambda: hand.read_angles()[0] == 0, 2.0)
    assert hand.read_status()[0] == 2


def test_cylinder_stops_the_fingers_and_force_rises_while_the_command_keeps_closing(hand, twin):
    twin.set_object(VirtualObject.cylinder(contact=600))
    hand.set_force_threshold(800)
    hand.set_angles([900] * 6)
    assert wait_for(lambda: hand.read_angles()[0] == 900)
    assert hand.read_forces()[0] == 0  # not touching yet
    hand.set_angles([580] * 6)
    assert wait_for(lambda: hand.read_status()[0] == 2)
    f_light = hand.read_forces()[0]
    hand.set_angles([560] * 6)
    assert wait_for(lambda: hand.read_status()[0] == 2)
    f_hard = hand.read_forces()[0]
    assert hand.read_angles()[:4] == (600,) * 4  # fingers stay on the object
    assert 0 < f_light < f_hard
    hand.set_angles([0] * 6)
    assert wait_for(lambda: hand.read_status()[0] == 3)  # force reached
    assert hand.read_forces()[0] == 800  # the FORCE_SET threshold stopped the motion


def test_card_between_thumb_and_index_leaves_the_other_fingers_free(hand, twin):
    twin.set_object(VirtualObject.card(index=520, thumb_bend=480))
    hand.set_angles([0] * 6)
    assert wait_for(lambda: hand.read_angles()[0] == 0)
    a, f = hand.read_angles(), hand.read_forces()
    assert a[3] == 520 and a[4] == 480 and f[3] > 0 and f[4] > 0
    assert f[0] == f[1] == f[2] == 0


def test_a_dropped_reply_is_a_timeout_naming_port_hand_id_and_fix(hand, twin):
    twin.drop_replies(1)
    with pytest.raises(RH56Timeout) as ei:
        hand.read_forces()
    msg = str(ei.value)
    assert twin.path in msg and "hand id 1" in msg and "FORCE_ACT" in msg and "Check" in msg
    assert hand.read_forces() == (0,) * 6  # the next transaction works


def test_a_corrupt_reply_is_a_checksum_error_and_never_a_value(hand, twin):
    twin.corrupt_replies(1)
    with pytest.raises(RH56ChecksumError, match="bad checksum"):
        hand.read_angles()
    assert hand.counters["bad_checksums"] == 1


def test_retries_hide_a_single_dropped_reply(twin):
    with RH56(RH56Config(port=twin.path, timeout_s=0.05, retries=1)) as h:
        twin.drop_replies(1)
        assert h.read_angles() == (1000,) * 6
        assert h.counters["retries"] == 1


def test_wrong_hand_id_fails_at_connect_with_the_id_in_the_message(twin):
    with pytest.raises(RH56Timeout, match=r"hand id 2 on .*hand id is 2"):
        RH56(RH56Config(port=twin.path, hand_id=2, timeout_s=0.05)).connect()


def test_injected_error_bits_are_read_back_and_clear_error_keeps_over_temperature(hand, twin):
    twin.inject_error(3, c.ERR_STALL | c.ERR_OVER_TEMP)
    errs = hand.read_error()
    assert errs[3] == c.ERR_STALL | c.ERR_OVER_TEMP
    assert hand.read_status()[3] == 7
    hand.clear_error()
    assert hand.read_error()[3] == c.ERR_OVER_TEMP


@pytest.mark.parametrize("ack_payload", [b"", b"\x01\x00", bytes(12)[:0] + b"\x01" + bytes(11)])
def test_write_acks_of_other_lengths_are_accepted(ack_payload):
    with RH56Twin(wire_time=False, ack_payload=ack_payload) as t:
        with RH56(RH56Config(port=t.path)) as h:
            h.set_angles([300] * 6)
            assert t.angle_set() == (300,) * 6


def test_a_nak_is_rejected_unless_the_success_byte_check_is_off():
    with RH56Twin(wire_time=False, ack_payload=b"\x00") as t:
        with RH56(RH56Config(port=t.path)) as h:
            with pytest.raises(RH56WriteRejected, match="ack_success_byte"):
                h.set_angles([300] * 6)
        with RH56(RH56Config(port=t.path, ack_success_byte=None)) as h:
            h.set_angles([200] * 6)
            assert t.angle_set() == (200,) * 6


def test_fire_and_forget_writes_do_not_confuse_the_next_read(twin):
    with RH56(RH56Config(port=twin.path, write_ack=False)) as h:
        for v in (100, 200, 300):
            h.set_angles([v] * 6)
        assert h.read_status() in ((0,) * 6, (1,) * 6, (2,) * 6)
        assert wait_for(lambda: twin.angle_set() == (300,) * 6)


def test_config_errors_name_the_field():
    with pytest.raises(ConfigError, match="baud"):
        from_mapping(RH56Config, {"baud": 9600})
    with pytest.raises(ConfigError, match="ack_len"):
        from_mapping(RH56Config, {"ack_len": 3})
    with pytest.raises(ConfigError, match="baud_register"):
        from_mapping(RH56Config, {"baud_register": 1003})
    assert from_mapping(RH56Config, {"baud_register": 1001, "ack_len": 9}).ack_len == 9


def test_no_adapter_found_says_what_to_do(monkeypatch):
    import serial.tools.list_ports as lp

    monkeypatch.setattr(lp, "comports", lambda: [])
    with pytest.raises(DeviceNotFound, match="RH56.*--port"):
        RH56(RH56Config()).connect()


# -- bus scheduler ---------------------------------------------------------------


def test_bus_writes_every_cycle_and_interleaves_force_reads(hand, twin):
    with HandBus(hand, HandBusConfig(ramp_s=0, idle_period_s=0.005)) as bus:
        bus.command([700] * 6)
        assert wait_for(lambda: bus.stats["force_reads"] >= 20)
        s = bus.stats
    assert twin.angle_set() == (700,) * 6
    # One read per written cycle; forces take every other read.
    assert s["writes"] >= 20
    assert s["force_reads"] >= s["writes"] // 2 - 2
    assert bus.feedback().forces_g == (0,) * 6
    assert bus.feedback().status is not None and bus.feedback().error == (0,) * 6


def test_bus_ramps_the_first_command_from_the_measured_angles(hand, twin):
    with HandBus(hand, HandBusConfig(ramp_s=1.0)) as bus:
        bus.command([0] * 6)
        time.sleep(0.15)
        early = twin.angle_set()[0]
        assert wait_for(lambda: twin.angle_set() == (0,) * 6, 3.0)
    assert 300 < early < 1000


def test_error_bits_make_the_bus_hold_the_last_safe_command_until_cleared(hand, twin):
    with HandBus(hand, HandBusConfig(ramp_s=0, idle_period_s=0.005)) as bus:
        bus.command([600] * 6)
        assert wait_for(lambda: twin.angle_set() == (600,) * 6)
        twin.inject_error(2, c.ERR_OVER_CURRENT)
        assert wait_for(lambda: bus.feedback().holding)
        fault = bus.feedback().fault
        assert "over-current" in fault and twin.path in fault and "hand id 1" in fault
        assert "clear" in fault
        for _ in range(10):
            bus.command([100] * 6)
            time.sleep(0.01)
        assert twin.angle_set() == (600,) * 6  # still the last safe command
        bus.clear_fault()
        assert wait_for(lambda: not bus.feedback().holding)
        bus.command([100] * 6)
        assert wait_for(lambda: twin.angle_set() == (100,) * 6)


def test_bus_marks_the_hand_lost_after_consecutive_failures_and_recovers(hand, twin):
    cfg = HandBusConfig(ramp_s=0, idle_period_s=0.005, max_consecutive_failures=3)
    hand.config.timeout_s = 0.02
    with HandBus(hand, cfg) as bus:
        bus.command([800] * 6)
        twin.drop_replies(8)
        assert wait_for(lambda: bus.feedback().lost)
        assert "no reply" in bus.feedback().fault
        assert wait_for(lambda: not bus.feedback().lost)
        assert bus.stats["RH56Timeout"] >= 3


def test_hand_monitor_cli_prints_one_json_object_per_poll(capsys):
    import json

    from glovity.cli.main import main

    assert main(["hand", "monitor", "--twin", "--object", "card", "--json", "--duration-s", "0.3"]) == 0
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert len(rows) >= 2
    assert rows[-1]["angles"] == [1000] * 6 and rows[-1]["error"] == [0] * 6 and rows[-1]["fault"] is None
    assert rows[-1]["hand_id"] == 1 and rows[-1]["port"].startswith("/dev/")


def test_twin_rh56_cli_prints_port_baud_and_hand_id_then_serves():
    import json
    import signal
    import subprocess
    import sys

    proc = subprocess.Popen(
        [sys.executable, "-m", "glovity", "twin", "rh56", "--hand-id", "3"], stdout=subprocess.PIPE, text=True
    )
    try:
        info = json.loads(proc.stdout.readline())
        assert info["device"] == "rh56" and info["baud"] == 115200 and info["hand_id"] == 3
        with RH56(RH56Config(port=info["port"], hand_id=3)) as h:
            assert h.read_angles() == (1000,) * 6
    finally:
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=10) == 0


# -- read placement: FrameClock (injected times, no wall clock) ---------------------

P = 0.010  # 100 Hz glove
WRITE_END = 0.0028  # a write ends about 2.8 ms after the frame arrives
READ_S = 0.0026


def steady_clock(n=50, delay_s=0.0005, **kw):
    """FrameClock fed n frames sampled on the grid and all delivered delay_s after sampling."""
    fc = FrameClock(**kw)
    for k in range(n):
        fc.note_frame(k * P, 100.0 + k * P + delay_s)
    return fc


def test_next_frame_is_predicted_one_device_period_after_the_newest_plus_the_fastest_transport():
    fc = FrameClock()
    for k, extra in enumerate([0.0003, 0.0, 0.0012, 0.0005] * 10):
        fc.note_frame(k * P, 100.0 + k * P + 0.0004 + extra)
    assert fc.period_s == pytest.approx(P)
    assert fc.offset_s == pytest.approx(100.0004)
    assert fc.next_arrival_s() == pytest.approx(100.0 + 40 * P + 0.0004)


def test_a_read_after_a_frame_that_came_late_is_deferred_because_the_next_one_comes_on_time():
    fc = steady_clock()
    # Frame 50 is held up 4.5 ms on the way in; frame 51 will still be sampled on time.
    arrival = 100.0 + 50 * P + 0.0005 + 0.0045
    fc.note_frame(50 * P, arrival)
    assert fc.next_arrival_s() == pytest.approx(100.0 + 51 * P + 0.0005)
    # The read would end 5.4 ms after the late arrival, past the next frame (5.5 ms, less margin).
    # (Predicting from the arrivals, next = arrival + 10 ms, would have started it.)
    assert not fc.read_fits(arrival + WRITE_END, READ_S)
    # After an on-time frame the same read fits.
    on_time = 100.0 + 51 * P + 0.0005
    fc.note_frame(51 * P, on_time)
    assert fc.read_fits(on_time + WRITE_END, READ_S)


def test_a_late_glove_sample_does_not_shift_the_grid_the_next_sample_comes_on():
    fc = steady_clock()
    fc.note_frame(50 * P + 0.004, 100.0 + 50 * P + 0.004 + 0.0005)  # firmware loop 4 ms late
    assert fc.next_arrival_s() == pytest.approx(100.0 + 51 * P + 0.0005)


def test_read_fits_only_when_it_ends_margin_before_the_predicted_frame():
    fc = steady_clock(margin_s=0.0003)
    nxt = fc.next_arrival_s()
    assert fc.read_fits(nxt - READ_S - 0.0003 - 1e-5, READ_S)
    assert not fc.read_fits(nxt - READ_S - 0.0003 + 1e-5, READ_S)
    assert not fc.read_fits(nxt + 0.001, READ_S)  # the frame is overdue: keep the bus free


def test_frames_that_come_early_against_the_prediction_widen_the_margin():
    fc = steady_clock(n=200)
    nxt = fc.next_arrival_s()
    assert fc.early_s == 0.0 and fc.read_fits(nxt - READ_S - 0.0004, READ_S)
    # The glove's clock runs 3 % fast against the host's: each frame arrives 0.3 ms earlier
    # than its device time and the fastest transport seen so far predict.
    for k in range(200, 300):
        fc.note_frame(k * P, 100.0 + 200 * P + (k - 200) * P * 0.97 + 0.0005)
    assert fc.early_s == pytest.approx(0.0003, abs=1e-5)
    nxt = fc.next_arrival_s()
    assert not fc.read_fits(nxt - READ_S - 0.0004, READ_S)
    assert fc.read_fits(nxt - READ_S - 0.0003 - 0.00031, READ_S)


def test_unknown_timing_leaves_room_for_reads_and_a_device_clock_step_back_starts_over():
    fc = FrameClock()
    assert fc.read_fits(0.0, READ_S)
    fc.note_frame(0.0, 5.0)
    assert fc.next_arrival_s() is None  # one frame: no period yet
    fc = steady_clock()
    fc.note_frame(0.001, 200.0)  # the glove rebooted: its clock restarted
    assert fc.next_arrival_s() is None and fc.read_fits(200.0, READ_S)


@settings(max_examples=200, deadline=None)
@given(delays=st.lists(st.floats(0.0, 0.008), min_size=10, max_size=300), next_extra=st.floats(0.0, 0.008))
def test_a_frame_no_faster_than_the_transport_already_seen_never_arrives_before_its_prediction(delays, next_extra):
    fc = FrameClock(window=1000)
    for k, d in enumerate(delays):
        fc.note_frame(k * P, 50.0 + k * P + d)
    n = len(delays)
    arrival = 50.0 + n * P + min(delays) + next_extra
    assert fc.next_arrival_s() <= arrival + 1e-9


def test_bus_learns_the_glove_period_from_the_device_clock_not_the_arrivals(hand, twin):
    with HandBus(hand, HandBusConfig(ramp_s=0)) as bus:
        for k in range(30):
            # Arrivals bunch up irregularly; the device times are on a 5 ms grid.
            bus.command([500] * 6, source_t_s=time.monotonic(), device_t_s=k * 0.005)
            time.sleep(0.002 if k % 3 else 0.012)
        assert wait_for(lambda: bus.clock.frames == 30)
        assert bus.clock.period_s == pytest.approx(0.005)


def test_bus_config_rejects_bad_read_margins_naming_the_field():
    for field_, value in (("read_margin_s", -0.001), ("early_quantile", 1.5), ("clock_window", 2)):
        with pytest.raises(ConfigError, match=field_):
            HandBusConfig(**{field_: value}).validate()


def test_a_command_to_an_idle_bus_is_written_on_the_callers_thread_before_it_returns(hand, twin):
    with HandBus(hand, HandBusConfig(ramp_s=0, idle_period_s=1.0)) as bus:
        bus.command([400] * 6)
        assert wait_for(lambda: twin.angle_set() == (400,) * 6)
        assert wait_for(lambda: bus._parked and not bus._claimed)  # read done, bus thread waiting
        before = bus.stats.get("caller_writes", 0)
        bus.command([300] * 6)
        # No hand-off to the bus thread: the hand has the command when command() returns.
        assert twin.angle_set() == (300,) * 6
        assert bus.stats["caller_writes"] == before + 1
        assert bus.feedback().commanded == (300,) * 6
        # The bus thread still places the read after that write.
        reads = bus.stats["hand_tx_frames"]
        assert wait_for(lambda: bus.stats["hand_tx_frames"] > reads)


def test_a_command_written_on_the_callers_thread_while_a_fault_holds_keeps_the_safe_command(hand, twin):
    with HandBus(hand, HandBusConfig(ramp_s=0, idle_period_s=0.01)) as bus:
        bus.command([600] * 6)
        assert wait_for(lambda: twin.angle_set() == (600,) * 6)
        twin.inject_error(1, c.ERR_STALL)
        assert wait_for(lambda: bus.feedback().holding)
        before = bus.stats.get("caller_writes", 0)
        for _ in range(20):
            wait_for(lambda: bus._parked and not bus._claimed, 0.5, 0.001)
            bus.command([50] * 6)
        assert bus.stats["caller_writes"] > before
        assert twin.angle_set() == (600,) * 6
