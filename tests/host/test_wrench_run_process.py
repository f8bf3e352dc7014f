"""`glovity wrench run` in its own process against twins in this one (issue 9): the Bus Watchdog after
SIGKILL, a second run on the same bus, and a forearm unplugged for good. Read back with dynamixel-sdk.
"""

import json
import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

import dynamixel_sdk as dxl
import numpy as np
import pytest

from glovity.devices.forearm import xl330
from glovity.devices.forearm.bus import ForearmConfig, open_port_handler
from glovity.devices.forearm.twin import ForearmTwin
from glovity.devices.ft300.twin import FT300Twin

IDS = [1, 2, 3, 4]
SRC = Path(__file__).resolve().parents[2] / "host" / "src"
WATCHDOG_S = ForearmConfig().bus_watchdog_ms / 1000.0  # the documented time: 100 ms after the last packet
PATIENT_MS = 250.0  # the driver's rx_timeout_floor_ms for a twin in the same process on a loaded host
TWIN_READ_SLACK_S = 0.05  # how late the in-process twin's thread may read a packet on a loaded host


def wait_for(cond, timeout_s=5.0, step_s=0.002):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(step_s)
    return cond()


def env():
    # built at call time: the test's isolated GLOVITY_HOME (conftest) must reach the child
    return dict(os.environ, PYTHONUNBUFFERED="1", PYTHONPATH=str(SRC))


def wrench_run(ft_port, fa_port, *extra):
    return subprocess.Popen(
        [sys.executable, "-m", "glovity", "wrench", "run", "--ft-port", ft_port, "--forearm-port", fa_port]
        + ["--json", "--print-hz", "20", *extra],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env(),
    )


def wait_until_it_drives_the_servos(proc, timeout_s=20.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        r, _, _ = select.select([proc.stdout], [], [], 0.2)
        if not r:
            if proc.poll() is not None:
                break
            continue
        line = proc.stdout.readline()
        if line.startswith("{"):
            row = json.loads(line)
            if row.get("command_deg") and max(abs(a - 180.0) for a in row["command_deg"]) > 3.0:
                return row
    pytest.fail(f"wrench run never moved the servos; stderr: {proc.stderr.read() if proc.poll() is not None else ''}")


@pytest.fixture
def twins():
    ftt = FT300Twin(wrench=(6.0, 0.0, 0.0, 0.0, 0.0, 0.0))
    fat = ForearmTwin(return_delay_time=0)
    fat.use_stable_path()
    ftt.start()
    fat.start()
    procs = []
    yield ftt, fat, procs
    for p in procs:
        if p.poll() is None:
            p.kill()
            p.wait(timeout=10)
    ftt.stop()
    fat.stop()
    assert ftt.error is None and fat.error is None


def test_sigkill_of_wrench_run_the_bus_watchdog_stops_every_servo_within_its_time_read_with_dynamixel_sdk(
    twins, tmp_path
):
    ftt, fat, procs = twins
    # The watchdog alone, the layer under the host-death guardian (which would turn torque off before it
    # fires: tests/host/test_forearm_guardian.py)
    cfg = tmp_path / "no-guardian.toml"
    cfg.write_text("[forearm]\nguardian = false\n")
    run = wrench_run(ftt.path, fat.path, "--config", str(cfg))
    procs.append(run)
    wait_until_it_drives_the_servos(run)
    assert [fat.register(i, "bus_watchdog") for i in IDS] == [round(WATCHDOG_S * 1000) // 20] * 4  # armed
    os.kill(run.pid, signal.SIGKILL)
    run.wait(timeout=10)
    t_dead = time.monotonic()  # (SIGKILL lands asynchronously: a last packet can follow os.kill)
    assert wait_for(lambda: len(fat.watchdog_fires) >= 4, 2.0), fat.watchdog_fires
    for sid, silence_s, t_fire in fat.watchdog_fires:
        # every servo stops exactly WATCHDOG_S after the last packet it got...
        assert silence_s == pytest.approx(WATCHDOG_S, abs=1e-3)
        # ...and that packet went out before the death: the twin stamps a packet when its thread reads it,
        # which load can delay past the moment this test saw the death, by a scheduling delay (not 100 ms)
        t_last_packet = t_fire - silence_s
        assert t_last_packet - t_dead <= TWIN_READ_SLACK_S, (sid, t_fire - t_dead)
    # Read back with the real SDK (the dead process's exclusive lock went with it), with the driver's patient
    # reply timeout: the twin shares this process, and under load a reply can miss the SDK's 34 ms (a failed
    # read returned 0 for Present Position once, and the check below compared that)
    _, ph = open_port_handler(dxl, fat.path, PATIENT_MS, "test read-back")
    assert ph.setBaudRate(1_000_000)
    pk = dxl.PacketHandler(2.0)

    def read(sid, address, size):
        value, res, _err = getattr(pk, f"read{size}ByteTxRx")(ph, sid, address)
        assert res == dxl.COMM_SUCCESS, (sid, address, pk.getTxRxResult(res))
        return value

    try:
        for sid in IDS:
            wd = read(sid, xl330.ADDR_BUS_WATCHDOG, 1)
            assert xl330.to_signed(wd, 1) == xl330.BUS_WATCHDOG_ERROR
            moving = read(sid, xl330.ADDR_MOVING, 1)
            goal = read(sid, xl330.ADDR_GOAL_POSITION, 4)
            present = read(sid, xl330.ADDR_PRESENT_POSITION, 4)
            torque = read(sid, xl330.ADDR_TORQUE_ENABLE, 1)
            # what the XL330 does (e-Manual, Bus Watchdog): it stops where it is, torque stays on
            assert moving == 0 and abs(goal - present) <= 1 and torque == 1
            # and ignores new goals until register 98 is written 0 (Data Range Error)
            res, err = pk.write4ByteTxRx(ph, sid, xl330.ADDR_GOAL_POSITION, goal + 100)
            assert res == dxl.COMM_SUCCESS and err & 0x7F == 0x04
            assert read(sid, xl330.ADDR_GOAL_POSITION, 4) == goal
    finally:
        ph.closePort()
    # a new run clears the fired watchdog and takes over
    rerun = wrench_run(ftt.path, fat.path, "--duration-s", "0.5")
    procs.append(rerun)
    assert rerun.wait(timeout=30) == 0, rerun.stderr.read()
    assert [fat.register(i, "torque_enable") for i in IDS] == [0] * 4
    assert [fat.register(i, "bus_watchdog") for i in IDS] == [0] * 4


def test_a_second_wrench_run_on_the_same_bus_is_refused_naming_the_first_ones_pid_and_the_first_keeps_working(
    twins, tmp_path
):
    ftt, fat, procs = twins
    # The twin shares this process with the two refused runs starting up: patient replies (the driver's
    # documented setting for a loaded host), or the first run can lose the bus to load, not to the second run
    cfg = tmp_path / "patient.toml"
    cfg.write_text("[forearm]\nrx_timeout_floor_ms = 250\nbus_watchdog_ms = 500\n")
    first = wrench_run(ftt.path, fat.path, "--config", str(cfg))
    procs.append(first)
    wait_until_it_drives_the_servos(first)
    writes = fat.sync_writes
    spare_ft, spare_fa = FT300Twin(), ForearmTwin(return_delay_time=0)
    with spare_ft, spare_fa:
        # the same forearm bus (a free FT300): refused before a byte reaches the servos
        second = subprocess.run(
            [sys.executable, "-m", "glovity", "wrench", "run", "--ft-port", spare_ft.path, "--forearm-port", fat.path]
            + ["--duration-s", "1"],
            capture_output=True,
            text=True,
            env=env(),
            timeout=60,
        )
        assert second.returncode == 1
        assert f"port {fat.path} is in use by PID {first.pid}" in second.stderr, second.stderr
        assert "Traceback" not in second.stderr
        # the same FT300 (a free forearm): refused too
        third = subprocess.run(
            [sys.executable, "-m", "glovity", "wrench", "run", "--ft-port", ftt.path, "--forearm-port", spare_fa.path]
            + ["--duration-s", "1"],
            capture_output=True,
            text=True,
            env=env(),
            timeout=60,
        )
        assert third.returncode == 1
        assert f"port {ftt.path} is in use by PID {first.pid}" in third.stderr, third.stderr
    # the first one never noticed: torque on, still commanding the mapped goals
    assert [fat.register(i, "torque_enable") for i in IDS] == [1] * 4
    assert wait_for(lambda: fat.sync_writes > writes + 20, 5.0)
    # (a frame of the FT300 twin late under load sends the path to neutral for a moment: it comes back)
    assert wait_for(lambda: np.abs(np.array(fat.goal_positions_deg()) - 180.0).max() > 3.0, 5.0)
    assert first.poll() is None
    first.send_signal(signal.SIGINT)
    out, err = first.communicate(timeout=20)
    assert first.returncode == 130, err
    assert [fat.register(i, "torque_enable") for i in IDS] == [0] * 4


def test_forearm_unplugged_for_good_is_one_line_naming_the_port_and_the_fix_and_the_run_exits_1(twins):
    ftt, fat, procs = twins
    run = wrench_run(ftt.path, fat.path, "--duration-s", "2.5")
    procs.append(run)
    wait_until_it_drives_the_servos(run)
    fat.unplug()
    out, err = run.communicate(timeout=30)
    assert run.returncode == 1
    assert "Traceback" not in err and "(5, 'Input/output error')" not in err
    lost = [line for line in err.splitlines() if "LOST, not recovered" in line]
    assert len(lost) == 1 and fat.path in lost[0] and "U2D2's USB cable" in lost[0]
    summary = json.loads(out.strip().splitlines()[-1])["summary"]
    assert summary["exit_code"] == 1 and summary["devices"]["forearm"]["state"] == "lost"
    assert summary["devices"]["ft300"]["state"] == "ok"  # only the forearm was lost
    assert any("NOT left safe" in line and "could not be confirmed" in line for line in summary["summary"])
