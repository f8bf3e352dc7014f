"""The RH56 bus scheduler (HandBus) against the RH56 twin, and its read placement (FrameClock)."""

import threading
import time

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from rh56_support import wait_for

from glovity.devices.health import LinkState
from glovity.devices.rh56 import codec as c
from glovity.devices.rh56.bus import FrameClock, HandBus, HandBusConfig, _Rate
from glovity.devices.rh56.driver import RH56, RH56Config
from glovity.devices.rh56.twin import RH56Twin
from glovity.errors import ConfigError


@pytest.fixture
def twin():
    t = RH56Twin(wire_time=False)
    t.use_stable_path()  # the same path across unplug()/replug(), like /dev/serial/by-id
    with t:
        yield t


@pytest.fixture
def hand(twin):
    with RH56(RH56Config(port=twin.path, timeout_s=0.1)) as h:
        yield h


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


def angle_writes(twin):
    return [v for _, name, v in list(twin.stats.write_log) if name == "ANGLE_SET"]


def test_bus_ramps_the_first_command_from_the_measured_angles(hand, twin):
    with HandBus(hand, HandBusConfig(ramp_s=0.5, idle_period_s=0.01)) as bus:
        bus.command([0] * 6)
        assert wait_for(lambda: twin.angle_set() == (0,) * 6)
    little = [v[0] for v in angle_writes(twin)]
    # From the measured 1000 down to 0 in steps, never a jump to the target.
    assert little[-1] == 0 and little == sorted(little, reverse=True)
    assert len([x for x in little if 0 < x < 1000]) >= 5
    assert max(a - b for a, b in zip([1000] + little, little)) < 500


def test_error_bits_make_the_bus_hold_the_last_safe_command_until_cleared(hand, twin):
    with HandBus(hand, HandBusConfig(ramp_s=0, idle_period_s=0.005)) as bus:
        bus.command([600] * 6)
        assert wait_for(lambda: twin.angle_set() == (600,) * 6)
        twin.inject_error(2, c.ERR_OVER_CURRENT)
        assert wait_for(lambda: bus.feedback().holding)
        fault = bus.feedback().fault
        assert "over-current" in fault and twin.path in fault and "hand id 1" in fault
        assert "clear" in fault
        assert bus.health.state is LinkState.FAULT and bus.health.snapshot().message == fault
        writes = bus.stats["writes"]
        for _ in range(10):
            bus.command([100] * 6)
        assert wait_for(lambda: bus.stats["writes"] >= writes + 10)
        assert twin.angle_set() == (600,) * 6  # still the last safe command
        assert set(angle_writes(twin)[-10:]) == {(600,) * 6}
        bus.clear_fault()
        assert wait_for(lambda: not bus.feedback().holding)
        assert bus.health.state is LinkState.OK and bus.feedback().fault is None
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
        h = bus.health.snapshot()
        assert h.state is LinkState.OK and h.losses == 1 and h.recoveries == 1 and "no reply" in h.last_problem


# -- faults of the bus (the whole hand path with the glove is in test_rh56_faults.py) ---------


def test_one_failed_transaction_makes_the_hand_stale_and_writes_repeat_the_last_command_until_it_answers(hand, twin):
    with HandBus(hand, HandBusConfig(ramp_s=0, idle_period_s=0.005)) as bus:
        bus.command([700] * 6)
        assert wait_for(lambda: twin.angle_set() == (700,) * 6)
        twin.stall()
        assert wait_for(lambda: bus.health.state is LinkState.STALE)
        assert twin.path in bus.health.snapshot().message and "no reply" in bus.health.snapshot().message
        bus.command([300] * 6)  # a new target while the hand does not answer: it waits
        assert wait_for(lambda: twin.stats.stalled_requests >= 2)
        assert twin.angle_set() == (700,) * 6
        twin.stall(False)
        assert wait_for(lambda: bus.health.state is LinkState.OK)
        bus.command([300] * 6)
        assert wait_for(lambda: twin.angle_set() == (300,) * 6)


def test_the_port_vanishing_marks_the_hand_lost_and_the_same_path_is_reopened_when_it_returns(hand, twin):
    speeds = []
    with HandBus(hand, HandBusConfig(ramp_s=0.3, idle_period_s=0.005, reconnect_interval_s=0.02)) as bus:
        bus.add_setup(lambda h: speeds.append(h.set_speed(400)))
        bus.command([200] * 6)
        assert wait_for(lambda: twin.angle_set() == (200,) * 6)
        twin.unplug()
        assert wait_for(lambda: bus.health.state is LinkState.LOST)
        fb = bus.feedback()
        assert fb.lost and twin.path in fb.fault and "unplugged" in fb.fault and "hand id 1" in fb.fault
        assert wait_for(lambda: bus.stats["hand_port_lost"] >= 1)
        twin.replug()  # power-cycled: SPEED_SET back at 1000, fingers where they were
        assert wait_for(lambda: bus.health.state is LinkState.OK)
        assert speeds  # the setup was written again after the reconnect
        assert wait_for(lambda: twin._speed == [400] * 6)
        bus.command([900] * 6)
        assert wait_for(lambda: twin.angle_set() == (900,) * 6)
        s = bus.stats
    assert s["losses"] == 1 and s["recoveries"] == 1 and s["reopens"] >= 1 and s["last_recovery_s"] > 0
    # After the reconnect the command is ramped again from the measured angles (200), not jumped.
    after = [v[0] for v in angle_writes(twin) if v[0] != 200]
    assert len([x for x in after if 200 < x < 900]) >= 3


def test_an_internal_error_on_the_bus_thread_is_a_fault_not_a_silently_dead_thread(hand, twin, monkeypatch):
    with HandBus(hand, HandBusConfig(ramp_s=0, idle_period_s=0.005)) as bus:
        bus.command([500] * 6)
        assert wait_for(lambda: twin.angle_set() == (500,) * 6)

        def broken(reg):
            raise ZeroDivisionError("a bug")

        monkeypatch.setattr(hand, "read_register", broken)
        assert wait_for(lambda: bus.health.state is LinkState.FAULT)
        msg = bus.health.snapshot().message
        assert "internal error" in msg and "ZeroDivisionError" in msg and twin.path in msg
        assert bus.health.snapshot().unrecovered


def test_rate_is_safe_to_read_while_another_thread_marks_it():
    # Regression: `make demo` crashed with "deque mutated during iteration" (269 in 240k calls).
    rate = _Rate()
    done = threading.Event()
    errors = []

    def mark():
        t = 0.0
        while not done.is_set():
            t += 0.001
            rate.mark(t)

    th = threading.Thread(target=mark)
    th.start()
    calls = 0
    deadline = time.monotonic() + 0.6  # the old code failed ~30 times in this long on this machine
    try:
        while time.monotonic() < deadline:
            calls += 1
            try:
                rate.hz(1.0)
            except RuntimeError as exc:  # pragma: no cover - the bug
                errors.append(exc)
    finally:
        done.set()
        th.join()
    assert errors == [] and rate.count > 1000 and calls > 1000


def test_stats_and_feedback_are_safe_to_read_from_two_threads_while_the_bus_runs(hand, twin):
    errors = []
    reads = [0, 0]

    def reader(k):
        deadline = time.monotonic() + 0.8
        while time.monotonic() < deadline:
            try:
                s = bus.stats
                bus.feedback()
                bus.timing()
                assert s["writes"] >= 0
                reads[k] += 1
            except Exception as exc:  # pragma: no cover - the bug
                errors.append(exc)

    with HandBus(hand, HandBusConfig(ramp_s=0, idle_period_s=0.002)) as bus:
        threads = [threading.Thread(target=reader, args=(k,)) for k in range(2)]
        for t in threads:
            t.start()
        k = 0
        while any(t.is_alive() for t in threads):
            k += 1
            bus.command([300 + k % 400] * 6, source_t_s=time.monotonic())
            time.sleep(0.002)
        for t in threads:
            t.join()
        assert bus.stats["writes"] > 10
    assert errors == [] and min(reads) > 20


def test_bus_config_bounds_name_the_field_and_the_range():
    for kw, msg in (
        ({"ramp_s": 60}, r"ramp_s: 60 is out of range \(allowed: 0\.\.10 s\)"),
        ({"max_consecutive_failures": 0}, r"max_consecutive_failures: 0 is out of range \(allowed: 1\.\.50\)"),
        ({"reconnect_interval_s": 0}, r"reconnect_interval_s: 0 is out of range"),
        ({"idle_period_s": float("nan")}, r"idle_period_s: must be a finite number"),
        ({"read_pattern": ("forces", "angles")}, r"read_pattern: must include 'error'"),
    ):
        with pytest.raises(ConfigError, match=msg):
            HandBusConfig(**kw).validate()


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
