"""Wrench path on real twins through ptys: FT300 twin -> FT300 driver -> path -> Forearm driver -> forearm twin."""

import threading
import time

import numpy as np
import pytest

from glovity.devices.forearm import xl330
from glovity.devices.forearm.bus import Forearm, ForearmConfig, ForearmHardwareError, min_watchdog_ms
from glovity.devices.forearm.calibration import default_calibration
from glovity.devices.forearm.twin import ForearmTwin
from glovity.devices.ft300 import FT300, FT300Config
from glovity.devices.ft300.twin import FT300Twin
from glovity.paths.wrench_filter import DynamicWindowFilter
from glovity.paths.wrench_map import WrenchMapper, load_map_config
from glovity.paths.wrench_path import WrenchPathConfig
from glovity.runtime.wrench import WrenchPath

IDS = [1, 2, 3, 4]
CONTACT = (5.0, 0.0, 0.0, 0.0, 0.0, 0.0)  # +5 N along x: servos 2 and 4 move, 1 and 3 stay
NEUTRAL = np.full(4, 180.0)
TOL = 2 * xl330.DEG_PER_PULSE


class Rig:
    def __init__(self, ramp_s=0.2, slew_deg_per_s=720.0, bias=(0.0,) * 6, tare=None):
        self.wrench = list(CONTACT)
        self.ftt = FT300Twin(wrench_fn=lambda t: self.wrench, bias=bias)
        self.fat = ForearmTwin(return_delay_time=0)
        self.writes: list[tuple[float, np.ndarray]] = []
        self._wl = threading.Lock()
        self.fat.on_sync_write = self._record
        self.ftt.start()
        self.fat.start()
        self.ft = FT300(FT300Config(port=self.ftt.path))
        self.fa = Forearm(
            ForearmConfig(
                port=self.fat.path,
                ramp_s=ramp_s,
                slew_deg_per_s=slew_deg_per_s,
                neutral_settle_s=0.2,
                rx_timeout_floor_ms=250.0,
                bus_watchdog_ms=min_watchdog_ms(250.0),  # the in-process twins share the GIL
            ),
            calibration=default_calibration(IDS, "test"),
        )
        self.ft.connect()
        self.fa.connect()
        cfg = load_map_config()
        self.mapper = WrenchMapper(cfg.with_servo_limits(self.fa.neutral_deg, self.fa.min_deg, self.fa.max_deg))
        self.path = WrenchPath(
            self.ft,
            self.fa,
            self.mapper,
            DynamicWindowFilter(cfg.filter),
            tare=tare,
            config=WrenchPathConfig(stale_after_s=0.05),
        )
        self.target = self.mapper.map(CONTACT)

    def _record(self, t, applied):
        if len(applied) == 4:
            with self._wl:
                self.writes.append((t, np.array([applied[i] for i in IDS]) * xl330.DEG_PER_PULSE))

    def writes_since(self, t0):
        with self._wl:
            return [(t, a) for t, a in self.writes if t >= t0]

    def wait_goals(self, expected, timeout_s=2.0):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if np.allclose(self.fat.goal_positions_deg(), expected, atol=TOL):
                return True
            time.sleep(0.005)
        return False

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
    yield r
    r.close()


def test_mapping_target_of_the_scripted_contact_is_off_neutral(rig):
    # the checks below only mean something if the contact moves some servos away from neutral
    assert np.abs(rig.target - NEUTRAL).max() > 5.0


def test_stalled_ft_stream_puts_the_servos_at_neutral_within_100_ms_until_it_resumes(rig):
    rig.path.start()
    assert rig.wait_goals(rig.target), "the path never reached the mapped angles"
    st = rig.path.stats()
    assert st["samples"] > 10 and st["latency_p50_ms"] is not None

    rig.ftt.stall()
    deadline = time.monotonic() + 1.0
    while not rig.path.stale and time.monotonic() < deadline:
        time.sleep(0.005)
    assert rig.path.stale
    last_frame = rig.path.last_sample_t
    time.sleep(0.25)  # stays at neutral while stalled
    after = rig.writes_since(last_frame)
    neutral_writes = [t for t, a in after if np.allclose(a, NEUTRAL, atol=TOL)]
    assert neutral_writes, "no neutral command reached the servos"
    assert neutral_writes[0] - last_frame < 0.100
    assert all(np.allclose(a, NEUTRAL, atol=TOL) for t, a in after if t >= neutral_writes[0])
    assert np.allclose(rig.fat.goal_positions_deg(), NEUTRAL, atol=TOL)

    t_resume = time.monotonic()
    rig.ftt.resume()
    assert rig.wait_goals(rig.target), "the path did not come back after the stream resumed"
    back = rig.writes_since(t_resume)
    assert np.allclose(back[0][1], NEUTRAL, atol=TOL + 1.0)  # ramps from neutral, no jump
    steps = [np.abs(b[1] - a[1]).max() for a, b in zip(back, back[1:])]
    assert max(steps) < 0.5 * np.abs(rig.target - NEUTRAL).max()
    st = rig.path.stats()
    # at least the stall's episode (a loaded host can add one of its own), and back out of it
    assert st["stale_events"] >= 1 and st["resumes"] >= 1 and not st["stale"]
    assert st["missed_frames"] == 0  # every valid frame was processed, across the stall too


def test_corrupt_frames_never_reach_the_servos():
    rig = Rig(ramp_s=0.1)
    try:
        rig.path.start()
        assert rig.wait_goals(rig.target)
        t0 = time.monotonic()
        poison = (80.0, 0.0, 0.0, 0.0, 0.0, 0.0)  # would push servo 2 to its minimum, servo 4 to its maximum
        for _ in range(6):
            rig.ftt.inject_bad_crc(2, poison=poison)
            time.sleep(0.1)
        rig.ftt.inject_drop_bytes(3)
        time.sleep(0.2)
        writes = rig.writes_since(t0)
        assert len(writes) > 20
        assert rig.ftt.bad_frames_sent >= 12 and rig.ft.stats["crc_errors"] >= 12
        lo = np.minimum(rig.target, NEUTRAL) - TOL
        hi = np.maximum(rig.target, NEUTRAL) + TOL
        for _, a in writes:  # the scripted contact (or neutral, if a gap went stale); never the poison
            assert np.all(a >= lo) and np.all(a <= hi), a
    finally:
        rig.close()


def test_a_servo_hardware_error_stops_the_path_with_torque_off(rig):
    rig.path.start()
    assert rig.wait_goals(rig.target)
    rig.fat.inject_hardware_error(4, xl330.HW_OVERLOAD)
    deadline = time.monotonic() + 1.0
    while rig.path.fault is None and time.monotonic() < deadline:
        time.sleep(0.01)
    assert isinstance(rig.path.fault, ForearmHardwareError) and rig.path.fault.servo_id == 4
    assert [rig.fat.register(i, "torque_enable") for i in IDS] == [0] * 4
    n = rig.fat.sync_writes
    time.sleep(0.1)
    assert rig.fat.sync_writes == n  # later samples are ignored
    assert "servo id 4" in rig.path.stats()["fault"]


def test_glovity_wrench_run_twin_drives_the_servos_from_the_scripted_contact(capsys):
    import json

    from glovity.cli.main import main

    rc = main(["wrench", "run", "--twin", "--duration-s", "1.6", "--json", "--print-hz", "10"])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    lines = [json.loads(line) for line in captured.out.splitlines() if line.startswith("{")]
    rows = [r for r in lines if "samples" in r]
    assert len(rows) >= 5
    summary = lines[-1]["summary"]
    assert summary["exit_code"] == 0 and summary["readback"]["safe"] is True
    last = rows[-1]
    # (no check of stale_events: a loaded host can stall the in-process twins; the bench measures timing)
    assert last["samples"] > 50 and last["fault"] is None
    assert last["present_deg"] is not None and len(last["command_deg"]) == 4
    # the scripted contact presses along x in the first 2 s: some servo leaves neutral
    assert max(abs(a - 180.0) for r in rows if r["command_deg"] for a in r["command_deg"]) > 1.0


def test_tare_removes_the_sensor_bias_before_the_mapping():
    from glovity.paths.tare import TareResult

    bias = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    bias[1] = 6.0  # a large fy bias the sensor reports on top of the contact
    tare = TareResult(
        bias=bias, mass_kg=0.0, com_m=np.zeros(3), residual_rms_force_n=0.0, residual_rms_torque_nm=0.0, n_samples=10
    )
    for with_tare in (True, False):
        rig = Rig(ramp_s=0.1, bias=bias, tare=tare if with_tare else None)
        try:
            rig.path.start()
            expected = rig.target if with_tare else rig.mapper.map(np.array(CONTACT) + bias)
            assert not np.allclose(rig.target, rig.mapper.map(np.array(CONTACT) + bias), atol=1.0)
            assert rig.wait_goals(expected), (with_tare, rig.fat.goal_positions_deg(), expected)
        finally:
            rig.close()


def test_wrench_run_on_separate_twins_leaves_neutral_and_torque_off_when_terminated():
    import json
    import os
    import signal
    import subprocess
    import sys
    from pathlib import Path

    import dynamixel_sdk as dxl

    src = Path(__file__).resolve().parents[2] / "host" / "src"
    env = dict(os.environ, PYTHONUNBUFFERED="1", PYTHONPATH=str(src))
    py = [sys.executable, "-m", "glovity"]
    procs = []
    try:
        ftp = subprocess.Popen(
            py + ["twin", "ft300", "--wrench", "6,0,0,0,0,0"], stdout=subprocess.PIPE, text=True, env=env
        )
        procs.append(ftp)
        fap = subprocess.Popen(
            py + ["twin", "forearm", "--return-delay-time", "0"], stdout=subprocess.PIPE, text=True, env=env
        )
        procs.append(fap)
        ft_port = json.loads(ftp.stdout.readline())["port"]
        fa_port = json.loads(fap.stdout.readline())["port"]
        run = subprocess.Popen(
            py + ["wrench", "run", "--ft-port", ft_port, "--forearm-port", fa_port, "--json", "--print-hz", "20"],
            stdout=subprocess.PIPE,
            text=True,
            env=env,
        )
        procs.append(run)
        moved = False
        deadline = time.monotonic() + 10.0
        while not moved and time.monotonic() < deadline:
            line = run.stdout.readline()
            if line.startswith("{"):
                row = json.loads(line)
                moved = row["command_deg"] is not None and max(abs(a - 180.0) for a in row["command_deg"]) > 3.0
        assert moved, "wrench run never moved the servos"
        run.send_signal(signal.SIGTERM)
        assert run.wait(timeout=10) == 130
        ph = dxl.PortHandler(fa_port)
        assert ph.openPort()
        pk = dxl.PacketHandler(2.0)
        try:
            for sid in IDS:
                assert pk.read1ByteTxRx(ph, sid, xl330.ADDR_TORQUE_ENABLE)[:2] == (0, dxl.COMM_SUCCESS)
                goal = pk.read4ByteTxRx(ph, sid, xl330.ADDR_GOAL_POSITION)[0]
                assert abs(goal * xl330.DEG_PER_PULSE - 180.0) <= TOL
        finally:
            ph.closePort()
    finally:
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
                try:
                    p.wait(timeout=5)
                except subprocess.TimeoutExpired:
                    p.kill()


def test_a_hardware_error_while_the_ft_stream_is_stale_is_still_caught(rig):
    rig.path.start()
    assert rig.wait_goals(rig.target)
    rig.ftt.stall()
    deadline = time.monotonic() + 1.0
    while not rig.path.stale and time.monotonic() < deadline:
        time.sleep(0.005)
    assert rig.path.stale
    rig.fat.inject_hardware_error(1, xl330.HW_ELECTRICAL_SHOCK)
    deadline = time.monotonic() + 1.0
    while rig.path.fault is None and time.monotonic() < deadline:
        time.sleep(0.01)
    assert isinstance(rig.path.fault, ForearmHardwareError) and rig.path.fault.servo_id == 1
    assert [rig.fat.register(i, "torque_enable") for i in IDS] == [0] * 4


def test_run_config_file_splits_mapping_forearm_and_path_sections_and_errors_name_the_field(tmp_path):
    from glovity.paths.wrench_path import load_run_config
    from glovity.config import from_mapping
    from glovity.errors import ConfigError

    good = tmp_path / "run.toml"
    good.write_text(
        "kappa_fx_deg_per_n = 2.0\n[forearm]\nbaud = 4000000\nslew_deg_per_s = 90.0\n[path]\nstale_after_s = 0.04\n"
    )
    map_cfg, fa, path_cfg = load_run_config(str(good))
    assert map_cfg.kappa_fx_deg_per_n == 2.0 and path_cfg.stale_after_s == 0.04
    assert from_mapping(ForearmConfig, fa, "forearm").baud == 4_000_000
    bad = tmp_path / "bad.toml"
    bad.write_text('[path]\nstale_after_s = "soon"\n')
    with pytest.raises(ConfigError, match=r"path\.stale_after_s"):
        load_run_config(str(bad))
    with pytest.raises(ConfigError, match=r"forearm\.baud"):
        from_mapping(ForearmConfig, {"baud": 250000}, "forearm")


def test_frames_that_piled_up_behind_a_slow_cycle_are_marked_and_only_the_newest_is_commanded(rig):
    # Regression: one slow forearm status read on the FT reader thread left several FT frames in the next
    # read; commanding each in turn (with its status read) delayed the newest by whole cycles, and make demo
    # showed the wrench path 69 times at neutral in 30 s with a p99 of 500 ms.
    seen, stalled = [], threading.Event()

    def slow_once(sample):
        seen.append(sample)
        if len(seen) == 20 and not stalled.is_set():
            stalled.set()
            time.sleep(0.035)  # the reader is busy: 3-4 frames wait in the port (stale only after 50 ms)

    def newest_of_read(s):  # the frames after s from the same read (the reader publishes them one by one)
        return [n for n in list(seen) if n.seq > s.seq and n.t_s == s.t_s]

    def read_done() -> bool:  # some frames piled up, and the newest of their read has been published too
        piled = [s for s in list(seen) if s.superseded]
        return bool(piled) and all(any(not n.superseded for n in newest_of_read(s)) for s in piled)

    rig.path.start()
    rig.ft.add_listener(slow_once)
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline and not read_done():
        time.sleep(0.01)
    rig.ft.remove_listener(slow_once)
    piled = [s for s in seen if s.superseded]
    assert piled, "no frames piled up behind the slow listener"
    for s in piled:  # each superseded frame has a newer one from the same read, which is not superseded
        newer = newest_of_read(s)
        assert newer and not newer[-1].superseded
    assert 1 <= rig.path.superseded <= len(piled) + 5  # counted, not commanded (a few more may pile later)
