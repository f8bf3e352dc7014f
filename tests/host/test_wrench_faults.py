"""Issue 9, wrench devices: one test per device and fault kind (port vanishes, stall, garbage burst, device
returns). Each checks that the fault is reported with the port, that the wrench path (and only it: the
other device stays up) goes to its safe state in time, and that it recovers on the same path.

Twins and drivers share this process (the twins serve stable symlink paths, as /dev/serial/by-id does);
times are taken from the forearm twin's own record of the sync writes it applied.
"""

import threading
import time

import numpy as np
import pytest

from glovity.devices.forearm import xl330
from glovity.devices.forearm.bus import Forearm, ForearmConfig
from glovity.devices.forearm.calibration import default_calibration
from glovity.devices.forearm.twin import ForearmTwin
from glovity.devices.ft300 import FT300, FT300Config
from glovity.devices.ft300.twin import FT300Twin
from glovity.devices.health import LinkState
from glovity.paths.wrench_filter import DynamicWindowFilter
from glovity.paths.wrench_map import WrenchMapper, load_map_config
from glovity.paths.wrench_path import WrenchPathConfig
from glovity.runtime.wrench import WrenchPath

IDS = [1, 2, 3, 4]
CONTACT = (5.0, 0.0, 0.0, 0.0, 0.0, 0.0)  # +5 N along x: servos 2 and 4 leave neutral
NEUTRAL = np.full(4, 180.0)
TOL = 2 * xl330.DEG_PER_PULSE
SAFE_WITHIN_S = 0.100


def wait_for(cond, timeout_s=5.0, step_s=0.002):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(step_s)
    return cond()


class Rig:
    """FT300 twin -> FT300 driver -> wrench path -> forearm driver -> forearm twin, on stable paths."""

    def __init__(self, **fa_kw):
        self.ftt = FT300Twin(wrench_fn=lambda t: CONTACT)
        self.fat = ForearmTwin(return_delay_time=0)
        self.ft_path = self.ftt.use_stable_path()
        self.fa_path = self.fat.use_stable_path()
        self.writes: list[tuple[float, np.ndarray]] = []
        self._wl = threading.Lock()
        self.fat.on_sync_write = self._record
        self.ftt.start()
        self.fat.start()
        fa_kw.setdefault("rx_timeout_floor_ms", 250.0)  # the twins share this process's GIL
        fa_kw.setdefault("bus_watchdog_ms", 600)
        self.ft = FT300(FT300Config(port=self.ft_path, reconnect_interval_s=0.05))
        self.fa = Forearm(
            ForearmConfig(port=self.fa_path, ramp_s=0.1, neutral_settle_s=0.3, reconnect_interval_s=0.05, **fa_kw),
            calibration=default_calibration(IDS, "test"),
        )
        self.ft.connect()
        self.fa.connect()
        cfg = load_map_config()
        self.mapper = WrenchMapper(cfg.with_servo_limits(self.fa.neutral_deg, self.fa.min_deg, self.fa.max_deg))
        self.path = WrenchPath(
            self.ft, self.fa, self.mapper, DynamicWindowFilter(cfg.filter), config=WrenchPathConfig()
        )
        self.target = self.mapper.map(CONTACT)
        assert np.abs(self.target - NEUTRAL).max() > 5.0  # the checks mean something only off neutral

    def _record(self, t, applied):
        if len(applied) == 4:
            with self._wl:
                self.writes.append((t, np.array([applied[i] for i in IDS]) * xl330.DEG_PER_PULSE))

    def first_neutral_after(self, t0):
        with self._wl:
            return next((t for t, a in self.writes if t >= t0 and np.allclose(a, NEUTRAL, atol=TOL)), None)

    def writes_after(self, t0):
        with self._wl:
            return [(t, a) for t, a in self.writes if t >= t0]

    def at_target(self):
        return np.allclose(self.fat.goal_positions_deg(), self.target, atol=TOL)

    def start(self):
        self.path.start()
        assert wait_for(self.at_target), "the path never reached the mapped angles"

    def close(self):
        self.path.stop()
        self.fa.close()
        self.ft.close()
        self.ftt.stop()
        self.fat.stop()
        assert self.ftt.error is None and self.fat.error is None


@pytest.fixture
def rig():
    r = Rig()
    r.start()
    yield r
    r.close()


def _safe_event(rig, device):
    events = [e for e in rig.path.safe_events if device in e["devices"]]
    assert events, f"no safe-state episode for {device}"
    return events[-1]


# -- FT300 -----------------------------------------------------------------------------------------


def test_ft300_port_vanishes_is_reported_lost_the_servos_go_neutral_within_100_ms_and_it_reconnects(rig):
    rig.ftt.unplug()
    t_fault = time.monotonic()
    assert wait_for(lambda: rig.ft.health.state is LinkState.LOST, 2.0)
    snap = rig.ft.health.snapshot()
    assert rig.ft_path in snap.message and "Robotiq FT300" in snap.message and "reopens the same port" in snap.message
    assert wait_for(lambda: rig.first_neutral_after(t_fault) is not None, 2.0)
    assert rig.first_neutral_after(t_fault) - t_fault < SAFE_WITHIN_S
    assert rig.fa.health.state is LinkState.OK and rig.fa.torque_on  # only the path went safe
    rig.ftt.replug()
    assert wait_for(lambda: rig.ft.health.state is LinkState.OK, 5.0), rig.ft.health.snapshot()
    assert (
        rig.ft.health.snapshot().recoveries == 1 and rig.ftt.stream_starts >= 2
    )  # started again after the power cycle
    assert wait_for(rig.at_target), "the path did not come back after the FT300 returned"
    assert not rig.path.safe


def test_ft300_stall_is_reported_stale_and_silent_neutral_within_100_ms_of_the_last_frame_then_recovers(rig):
    rig.ftt.stall()
    assert wait_for(lambda: rig.ft.health.state is LinkState.STALE, 2.0)
    msg = rig.ft.health.snapshot().message
    assert rig.ft_path in msg and "the line is silent" in msg and "24 V supply" in msg
    last = rig.path.last_sample_t
    assert wait_for(lambda: rig.first_neutral_after(last) is not None, 2.0)
    assert rig.first_neutral_after(last) - last < SAFE_WITHIN_S
    ev = _safe_event(rig, "ft300")
    assert wait_for(lambda: ev["neutral"] != "pending", 2.0)  # the goals are read back after the write
    assert ev["neutral"] == "confirmed" and ev["fault_to_safe_ms"] < 1000 * SAFE_WITHIN_S
    t_resume = time.monotonic()
    rig.ftt.resume()
    assert wait_for(lambda: rig.ft.health.state is LinkState.OK, 3.0)
    assert wait_for(rig.at_target)
    back = rig.writes_after(t_resume)
    assert np.allclose(back[0][1], NEUTRAL, atol=TOL + 1.0)  # it ramps back from neutral: no jump


def test_ft300_garbage_burst_is_reported_as_corrupt_data_neutral_within_100_ms_then_recovers(rig):
    stop = threading.Event()

    def babble():  # the line carries only noise for a while, at about the line's rate (19200 bps: 1.9 kB/s)
        while not stop.is_set():
            rig.ftt.inject_garbage(20)
            stop.wait(0.01)

    rig.ftt.stall()
    last = rig.path.last_sample_t
    t = threading.Thread(target=babble, daemon=True)
    t.start()
    try:
        assert wait_for(lambda: rig.ft.health.state is LinkState.STALE, 2.0)
        msg = rig.ft.health.snapshot().message
        assert rig.ft_path in msg and "corrupt bytes" in msg and "RS-485 wiring" in msg
        assert wait_for(lambda: rig.first_neutral_after(last) is not None, 2.0)
        assert rig.first_neutral_after(last) - last < SAFE_WITHIN_S
    finally:
        stop.set()
        t.join()
    crc_before = rig.ft.stats["dropped_bytes"]
    rig.ftt.resume()
    assert wait_for(lambda: rig.ft.health.state is LinkState.OK, 3.0)
    assert wait_for(rig.at_target)
    assert crc_before > 0  # the noise was dropped and counted, never used


# -- forearm -----------------------------------------------------------------------------------------


def test_forearm_port_vanishes_is_one_line_naming_the_port_the_path_stops_commanding_and_it_recovers(rig):
    n_before = len(rig.writes_after(0.0))
    rig.fat.unplug()
    t_fault = time.monotonic()
    assert wait_for(lambda: rig.fa.health.state is LinkState.LOST, 2.0)
    msg = rig.fa.health.snapshot().message
    assert rig.fa_path in msg and "reopens the same port" in msg and "\n" not in msg
    assert "Traceback" not in msg
    assert wait_for(lambda: rig.path.safe, 1.0)
    ev = _safe_event(rig, "forearm")
    assert ev["t_safe_s"] - t_fault < SAFE_WITHIN_S  # reported and stopped within 100 ms
    assert rig.ft.health.state is LinkState.OK  # the FT300 keeps streaming
    time.sleep(0.05)  # (nothing to wait for: no write can reach an unplugged bus)
    assert len(rig.writes_after(0.0)) == n_before
    rig.fat.replug()  # power-cycled: torque off, RAM at defaults
    assert wait_for(lambda: rig.fa.health.state is LinkState.OK, 5.0), rig.fa.health.snapshot()
    assert rig.fa.health.snapshot().recoveries == 1
    assert wait_for(rig.at_target), "the servos did not come back to the mapped angles"
    assert [rig.fat.register(i, "torque_enable") for i in IDS] == [1] * 4
    assert [rig.fat.register(i, "bus_watchdog") for i in IDS] == [rig.fa.config.watchdog_units] * 4


def test_forearm_stall_is_reported_the_path_goes_neutral_and_recovers():
    r = Rig(rx_timeout_floor_ms=None, bus_watchdog_ms=100, read_period_s=0.02)  # production timing
    try:
        r.start()
        r.fat.stall()  # the daisy chain is cut: nothing is heard or answered
        t_fault = time.monotonic()
        assert wait_for(lambda: r.fa.health.state is not LinkState.OK, 2.0)
        t_reported = time.monotonic()
        msg = r.fa.health.snapshot().message
        assert r.fa_path in msg and "5 V supply" in msg
        assert wait_for(lambda: r.path.safe, 1.0)
        # bound: one status period + one SDK reply timeout (~34 ms) + scheduling on a loaded host
        assert t_reported - t_fault < 0.02 + 0.040 + 0.150
        assert wait_for(lambda: r.fa.health.state is LinkState.LOST, 3.0)  # reconnecting from here
        r.fat.resume()
        assert wait_for(lambda: r.fa.health.state is LinkState.OK, 5.0), r.fa.health.snapshot()
        assert wait_for(r.at_target)
        assert r.ft.health.state is LinkState.OK
    finally:
        r.close()


def test_a_silent_forearm_bus_is_read_on_the_forearm_thread_and_never_stalls_the_ft_stream():
    # Regression (CI, issue 12): the forearm's status read ran on the FT300 reader thread; on a silent or
    # babbling servo bus every read waited out the SDK's reply timeout there, the FT frames waited behind it,
    # the path saw "no valid FT frame for 147 ms" before it saw the forearm, and went safe 147 ms late.
    r = Rig(rx_timeout_floor_ms=None, bus_watchdog_ms=100, read_period_s=0.02)  # production timing
    readers: set[str] = set()
    real = r.fa.read_status

    def spy(*a, **kw):
        readers.add(threading.current_thread().name)
        return real(*a, **kw)

    r.fa.read_status = spy
    try:
        r.start()
        assert wait_for(lambda: len(readers) > 0, 2.0)
        r.fat.stall()
        assert wait_for(lambda: r.fa.health.state is not LinkState.OK, 2.0)
        n0 = r.path.meter.inputs
        assert wait_for(lambda: r.path.meter.inputs >= n0 + 20, 2.0), "the FT stream stopped with the servo bus"
        assert "ft300-reader" not in readers, readers
        assert "forearm" in _safe_event(r, "forearm")["devices"]
        r.fat.resume()
        assert wait_for(lambda: r.fa.health.state is LinkState.OK, 5.0), r.fa.health.snapshot()
        assert wait_for(r.at_target)
    finally:
        r.close()


def test_forearm_garbage_between_replies_is_dropped_and_counted_and_garbled_replies_go_safe_and_recover(rig):
    t0 = time.monotonic()
    for _ in range(10):  # bursts of noise between (and during) the transactions
        rig.fat.inject_garbage(100)
        time.sleep(0.02)
    assert wait_for(lambda: rig.fa.stats()["stray_bytes"] > 0, 2.0)  # thrown away before a request, counted
    # never acted on: every goal written meanwhile is the target, or neutral if the noise hit a reply (it is
    # refused, the path goes safe for a moment), or on the ramp between them
    lo, hi = np.minimum(rig.target, NEUTRAL) - TOL, np.maximum(rig.target, NEUTRAL) + TOL
    assert all(np.all(a >= lo) and np.all(a <= hi) for _, a in rig.writes_after(t0))
    assert wait_for(lambda: rig.fa.health.state is LinkState.OK, 2.0)
    rig.fat.garble_replies(2)  # the next replies arrive as noise
    assert wait_for(lambda: rig.fa.health.snapshot().stale_events >= 1, 2.0)
    assert rig.fa_path in rig.fa.health.snapshot().last_problem
    ok = wait_for(lambda: any("forearm" in e["devices"] for e in rig.path.safe_events), 1.0)
    assert ok, (list(rig.path.safe_events), rig.fa.health.snapshot(), rig.path.stats())
    assert wait_for(lambda: rig.fa.health.state is LinkState.OK, 3.0)
    assert wait_for(rig.at_target)
    assert rig.fat.garbled_replies == 2
