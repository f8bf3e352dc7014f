"""The real dynamixel-sdk against the forearm twin through a pty."""

import time

# dynamixel-sdk is a hard dependency (host/pyproject.toml): a broken install must fail here, not skip.
import dynamixel_sdk as dxl
import pytest

from glovity.devices.forearm import protocol2 as p2
from glovity.devices.forearm import xl330
from glovity.devices.forearm.twin import ForearmTwin

IDS = [1, 2, 3, 4]
# The twin shares this process (and the GIL) with the SDK's busy-polling reader: on a loaded
# 2-core machine a reply can take longer than the SDK's 34 ms, so wait longer (the SDK is unchanged;
# only its timeout value is raised).
PATIENT_MS = 250.0


class PatientPortHandler(dxl.PortHandler):
    def setPacketTimeout(self, packet_length):
        super().setPacketTimeout(packet_length)
        self.packet_timeout = max(self.packet_timeout, PATIENT_MS)


@pytest.fixture
def bus():
    twin = ForearmTwin(return_delay_time=0, initial_position_deg=[170.0, 175.0, 185.0, 190.0])
    twin.start()
    ph = PatientPortHandler(twin.path)
    assert ph.openPort()
    assert ph.setBaudRate(1_000_000)
    pk = dxl.PacketHandler(2.0)
    yield twin, ph, pk
    ph.closePort()
    twin.stop()
    assert twin.error is None


def wait_until(cond, timeout_s=1.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.005)
    return cond()


def test_ping_reports_xl330_model_1200_and_an_absent_id_times_out(bus):
    twin, ph, pk = bus
    for sid in IDS:
        assert pk.ping(ph, sid) == (1200, dxl.COMM_SUCCESS, 0)
    model, res, _ = pk.ping(ph, 9)
    assert res == dxl.COMM_RX_TIMEOUT


def test_read_and_write_round_trip_and_model_is_read_only(bus):
    twin, ph, pk = bus
    assert pk.read2ByteTxRx(ph, 2, xl330.ADDR_MODEL_NUMBER) == (1200, dxl.COMM_SUCCESS, 0)
    assert pk.write1ByteTxRx(ph, 2, 65, 1) == (dxl.COMM_SUCCESS, 0)  # LED
    assert pk.read1ByteTxRx(ph, 2, 65)[0] == 1
    assert pk.write2ByteTxRx(ph, 2, xl330.ADDR_MODEL_NUMBER, 7) == (dxl.COMM_SUCCESS, p2.ERR_ACCESS)
    assert pk.write4ByteTxRx(ph, 2, xl330.ADDR_PRESENT_POSITION, 7) == (dxl.COMM_SUCCESS, p2.ERR_ACCESS)


def test_writing_part_of_a_multibyte_item_is_a_data_length_error(bus):
    twin, ph, pk = bus
    assert pk.write1ByteTxRx(ph, 1, xl330.ADDR_GOAL_POSITION, 5) == (dxl.COMM_SUCCESS, p2.ERR_DATA_LENGTH)


def test_eeprom_write_is_refused_with_access_error_while_torque_is_on(bus):
    twin, ph, pk = bus
    assert pk.write1ByteTxRx(ph, 1, xl330.ADDR_TORQUE_ENABLE, 1) == (dxl.COMM_SUCCESS, 0)
    assert pk.write1ByteTxRx(ph, 1, xl330.ADDR_OPERATING_MODE, 5) == (dxl.COMM_SUCCESS, p2.ERR_ACCESS)
    assert pk.write4ByteTxRx(ph, 1, xl330.ADDR_MAX_POSITION_LIMIT, 3000) == (dxl.COMM_SUCCESS, p2.ERR_ACCESS)
    assert pk.read1ByteTxRx(ph, 1, xl330.ADDR_OPERATING_MODE)[0] == 3
    assert pk.write1ByteTxRx(ph, 1, xl330.ADDR_TORQUE_ENABLE, 0) == (dxl.COMM_SUCCESS, 0)
    assert pk.write1ByteTxRx(ph, 1, xl330.ADDR_OPERATING_MODE, 5) == (dxl.COMM_SUCCESS, 0)
    assert pk.read1ByteTxRx(ph, 1, xl330.ADDR_OPERATING_MODE)[0] == 5


def test_goal_position_is_ignored_while_torque_is_off(bus):
    twin, ph, pk = bus
    before = pk.read4ByteTxRx(ph, 1, xl330.ADDR_PRESENT_POSITION)[0]
    assert pk.write4ByteTxRx(ph, 1, xl330.ADDR_GOAL_POSITION, before + 300) == (dxl.COMM_SUCCESS, 0)
    time.sleep(0.1)
    assert abs(pk.read4ByteTxRx(ph, 1, xl330.ADDR_PRESENT_POSITION)[0] - before) <= 1
    assert pk.read4ByteTxRx(ph, 1, xl330.ADDR_GOAL_POSITION)[0] != before + 300


def test_position_limits_refuse_goals_outside_with_data_limit_error_and_motion_follows_goals(bus):
    twin, ph, pk = bus
    assert pk.write4ByteTxRx(ph, 3, xl330.ADDR_MIN_POSITION_LIMIT, 1900)[1] == 0
    assert pk.write4ByteTxRx(ph, 3, xl330.ADDR_MAX_POSITION_LIMIT, 2300)[1] == 0
    assert pk.write1ByteTxRx(ph, 3, xl330.ADDR_TORQUE_ENABLE, 1)[1] == 0
    assert pk.write4ByteTxRx(ph, 3, xl330.ADDR_GOAL_POSITION, 2400) == (dxl.COMM_SUCCESS, p2.ERR_DATA_LIMIT)
    assert pk.write4ByteTxRx(ph, 3, xl330.ADDR_GOAL_POSITION, 1800) == (dxl.COMM_SUCCESS, p2.ERR_DATA_LIMIT)
    assert pk.write4ByteTxRx(ph, 3, xl330.ADDR_GOAL_POSITION, 2250) == (dxl.COMM_SUCCESS, 0)
    assert wait_until(lambda: abs(pk.read4ByteTxRx(ph, 3, xl330.ADDR_PRESENT_POSITION)[0] - 2250) <= 2)


def test_current_based_position_mode_stops_at_a_contact_where_current_reaches_goal_current(bus):
    twin, ph, pk = bus
    twin.set_contact(2, contact_deg=180.0, direction=1, stiffness_ma_per_deg=20.0)
    assert pk.write1ByteTxRx(ph, 2, xl330.ADDR_OPERATING_MODE, 5)[1] == 0
    assert pk.write2ByteTxRx(ph, 2, xl330.ADDR_GOAL_CURRENT, 200)[1] == 0
    assert pk.write1ByteTxRx(ph, 2, xl330.ADDR_TORQUE_ENABLE, 1)[1] == 0
    assert pk.write4ByteTxRx(ph, 2, xl330.ADDR_GOAL_POSITION, xl330.deg_to_pulse(220.0))[1] == 0
    # 200 mA at 20 mA/deg: stops 10 deg into the contact, not at the 220 deg goal
    assert wait_until(lambda: abs(twin.present_positions_deg()[1] - 190.0) < 0.5)
    cur = xl330.to_signed(pk.read2ByteTxRx(ph, 2, xl330.ADDR_PRESENT_CURRENT)[0], 2)
    assert 150 <= cur <= 200


def test_sync_write_moves_all_four_and_sync_read_and_fast_sync_read_agree(bus):
    twin, ph, pk = bus
    for sid in IDS:
        assert pk.write1ByteTxRx(ph, sid, xl330.ADDR_TORQUE_ENABLE, 1)[1] == 0
    goals = {1: 2000, 2: 2100, 3: 2200, 4: 1900}
    gsw = dxl.GroupSyncWrite(ph, pk, xl330.ADDR_GOAL_POSITION, 4)
    for sid, g in goals.items():
        assert gsw.addParam(sid, list(g.to_bytes(4, "little")))
    assert gsw.txPacket() == dxl.COMM_SUCCESS
    assert wait_until(lambda: all(twin.register(s, "present_position") == g for s, g in goals.items()))
    gsr = dxl.GroupSyncRead(ph, pk, xl330.ADDR_PRESENT_POSITION, 4)
    for sid in IDS:
        assert gsr.addParam(sid)
    assert gsr.txRxPacket() == dxl.COMM_SUCCESS
    slow = {sid: gsr.getData(sid, xl330.ADDR_PRESENT_POSITION, 4) for sid in IDS}
    assert gsr.fastSyncRead() == dxl.COMM_SUCCESS
    fast = {sid: gsr.getData(sid, xl330.ADDR_PRESENT_POSITION, 4) for sid in IDS}
    assert all(abs(slow[s] - goals[s]) <= 2 for s in IDS)
    assert fast == slow
    assert twin.counts["sync write"] == 1 and twin.counts["fast sync read"] == 1


def test_fast_sync_read_is_accepted_with_either_intermediate_crc_convention(bus):
    twin, ph, pk = bus
    twin.fast_read_intermediate_crc = "block"
    gsr = dxl.GroupSyncRead(ph, pk, xl330.ADDR_MODEL_NUMBER, 2)
    for sid in IDS:
        gsr.addParam(sid)
    assert gsr.fastSyncRead() == dxl.COMM_SUCCESS
    assert [gsr.getData(s, 0, 2) for s in IDS] == [1200] * 4


def test_byte_stuffing_survives_a_value_that_contains_the_header(bus):
    twin, ph, pk = bus
    value = 0x00FDFFFF  # little-endian bytes FF FF FD 00
    assert pk.write4ByteTxRx(ph, 4, 104, value) == (dxl.COMM_SUCCESS, 0)  # Goal Velocity
    assert twin.servo(4).get("goal_velocity") == value
    assert pk.read4ByteTxRx(ph, 4, 104) == (value, dxl.COMM_SUCCESS, 0)


def test_injected_hardware_error_sets_alert_turns_torque_off_and_only_reboot_clears_it(bus):
    twin, ph, pk = bus
    assert pk.write1ByteTxRx(ph, 2, xl330.ADDR_TORQUE_ENABLE, 1)[1] == 0
    twin.inject_hardware_error(2, xl330.HW_OVERLOAD | xl330.HW_OVERHEATING)
    bits, res, err = pk.read1ByteTxRx(ph, 2, xl330.ADDR_HARDWARE_ERROR_STATUS)
    assert res == dxl.COMM_SUCCESS and err & p2.ERR_ALERT
    assert xl330.hardware_error_names(bits) == ["overheating", "overload"]
    assert pk.read1ByteTxRx(ph, 2, xl330.ADDR_TORQUE_ENABLE)[0] == 0
    assert pk.write1ByteTxRx(ph, 2, xl330.ADDR_TORQUE_ENABLE, 1)[1] & 0x7F == p2.ERR_RESULT_FAIL
    assert pk.ping(ph, 1) == (1200, dxl.COMM_SUCCESS, 0)  # the others are fine
    res, err = pk.reboot(ph, 2)
    assert res == dxl.COMM_SUCCESS
    assert pk.read1ByteTxRx(ph, 2, xl330.ADDR_HARDWARE_ERROR_STATUS) == (0, dxl.COMM_SUCCESS, 0)
    assert pk.write1ByteTxRx(ph, 2, xl330.ADDR_TORQUE_ENABLE, 1) == (dxl.COMM_SUCCESS, 0)


def test_reboot_keeps_eeprom_and_resets_ram(bus):
    twin, ph, pk = bus
    assert pk.write1ByteTxRx(ph, 1, xl330.ADDR_OPERATING_MODE, 5)[1] == 0
    assert pk.write1ByteTxRx(ph, 1, 65, 1)[1] == 0
    assert pk.reboot(ph, 1)[0] == dxl.COMM_SUCCESS
    assert pk.read1ByteTxRx(ph, 1, xl330.ADDR_OPERATING_MODE)[0] == 5
    assert pk.read1ByteTxRx(ph, 1, 65)[0] == 0


def test_dropped_replies_time_out_once_and_the_bus_recovers(bus):
    twin, ph, pk = bus
    twin.drop_replies(1, servo_id=3)
    assert pk.ping(ph, 3)[1] == dxl.COMM_RX_TIMEOUT
    assert pk.ping(ph, 3) == (1200, dxl.COMM_SUCCESS, 0)
    gsr = dxl.GroupSyncRead(ph, pk, xl330.ADDR_PRESENT_POSITION, 4)
    for sid in IDS:
        gsr.addParam(sid)
    twin.drop_replies(1, servo_id=4)
    assert gsr.fastSyncRead() != dxl.COMM_SUCCESS
    assert gsr.fastSyncRead() == dxl.COMM_SUCCESS
    assert twin.replies_dropped == 2


def test_a_packet_with_a_bad_crc_gets_a_crc_error_status(bus):
    twin, ph, pk = bus
    bad = bytearray(p2.build_instruction(1, p2.INST_PING))
    bad[-1] ^= 0xFF
    ph.clearPort()
    ph.writePort(bad)
    parser = p2.PacketParser()
    got = []
    deadline = time.monotonic() + 1.0
    while not got and time.monotonic() < deadline:
        got = parser.feed(ph.readPort(64))
    assert got and got[0].packet_id == 1 and got[0].error == p2.ERR_CRC
    assert twin.crc_errors == 1


def test_status_return_level_zero_answers_only_pings(bus):
    twin, ph, pk = bus
    assert pk.write1ByteTxRx(ph, 4, xl330.ADDR_STATUS_RETURN_LEVEL, 0) == (dxl.COMM_SUCCESS, 0)
    assert pk.read1ByteTxRx(ph, 4, 65)[1] == dxl.COMM_RX_TIMEOUT
    assert pk.ping(ph, 4) == (1200, dxl.COMM_SUCCESS, 0)


def test_twin_settings_give_what_a_client_needs():
    twin = ForearmTwin(baud=4_000_000)
    with twin:
        info = twin.info()
    assert info["device"] == "forearm" and info["port"].startswith("/dev/")
    assert info["baud"] == 4_000_000 and info["servo_ids"] == IDS and info["model"] == 1200


def test_glovity_twin_forearm_prints_its_settings_serves_the_sdk_and_stops_on_sigint():
    import json
    import os
    import signal
    import subprocess
    import sys
    from pathlib import Path

    src = Path(__file__).resolve().parents[2] / "host" / "src"
    env = dict(os.environ, PYTHONUNBUFFERED="1", PYTHONPATH=str(src))
    proc = subprocess.Popen(
        [sys.executable, "-m", "glovity", "twin", "forearm", "--baud", "4000000", "--return-delay-time", "0"],
        stdout=subprocess.PIPE,
        text=True,
        env=env,
    )
    try:
        info = json.loads(proc.stdout.readline())
        assert info["device"] == "forearm" and info["baud"] == 4_000_000
        assert info["servo_ids"] == IDS and info["model"] == 1200
        ph = PatientPortHandler(info["port"])
        assert ph.openPort() and ph.setBaudRate(info["baud"])
        pk = dxl.PacketHandler(2.0)
        assert [pk.ping(ph, i)[0] for i in info["servo_ids"]] == [1200] * 4
        ph.closePort()
    finally:
        proc.send_signal(signal.SIGINT)
        rc = proc.wait(timeout=10)
    assert rc == 130  # Ctrl-C exits 130 everywhere
