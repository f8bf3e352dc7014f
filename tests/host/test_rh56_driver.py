"""RH56 driver against the RH56 twin over a real pseudo-terminal: transactions, reply matching,
exclusive port, device identification, faults of one transaction."""

import math
import struct
from types import SimpleNamespace

import pytest
from rh56_support import wait_for

from glovity.config import from_mapping
from glovity.devices import usb
from glovity.devices.health import LinkState
from glovity.devices.rh56 import codec as c
from glovity.devices.rh56.driver import (
    RH56,
    RH56ChecksumError,
    RH56Config,
    RH56PortLost,
    RH56Timeout,
    RH56WriteRejected,
)
from glovity.devices.rh56.twin import RH56Twin, VirtualObject
from glovity.errors import ConfigError, DeviceBusy, DeviceNotFound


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
    # Regression (failed under load): the angle reads 0 a little before the motion ends, so
    # STATUS could still say "grasping" (1); wait for both instead of sleeping.
    hand.set_speed([1000, 1000, 1000, 1000, 250, 1000])
    hand.set_angles([0] * 6)
    a = wait_for(lambda: (lambda v: v if v[0] < 1000 else None)(hand.read_angles()))
    # 1000 units in ~0.8 s at speed 1000: under way, and the thumb at a quarter of the speed is behind.
    assert a[0] < 1000 and a[4] > a[0]
    assert wait_for(lambda: hand.read_angles()[0] == 0 and hand.read_status()[0] == 2)
    assert hand.read_angles()[4] < 1000  # the slow thumb is moving too, later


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
    with RH56(RH56Config(port=twin.path, timeout_s=0.3, retries=1)) as h:
        twin.drop_replies(1)
        assert h.read_angles() == (1000,) * 6
        assert h.counters["retries"] == 1


def test_wrong_hand_id_fails_at_connect_with_the_id_in_the_message(twin):
    h = RH56(RH56Config(port=twin.path, hand_id=2, timeout_s=0.05))
    with pytest.raises(RH56Timeout, match=r"hand id 2 on .*hand id is 2"):
        h.connect()
    assert not h.is_connected and h.health.state is LinkState.CLOSED
    assert h.counters["probe_retries"] == 2  # one slow reply does not fail a start; three do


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
    with pytest.raises(ConfigError, match=r"hand_id: 999 is out of range \(allowed: 1\.\.254\)"):
        RH56Config(hand_id=999)
    with pytest.raises(ConfigError, match=r"timeout_s: must be a finite number"):
        from_mapping(RH56Config, {"timeout_s": float("nan")})
    with pytest.raises(ConfigError, match=r"timeout_s: 30.0 is out of range \(allowed: 0\.005\.\.0\.5 s\)"):
        from_mapping(RH56Config, {"timeout_s": 30})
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


def _usb(dev, vid, pid, serial):
    return SimpleNamespace(device=dev, vid=vid, pid=pid, serial_number=serial)


def test_without_a_port_the_hand_is_the_adapter_assigned_to_role_rh56_among_look_alike_ftdi_ones(twin, monkeypatch):
    import serial.tools.list_ports as lp

    # The full rig: the U2D2, the FT300's and the RH56's adapters all carry FTDI ids.
    rig = [
        _usb("/dev/ttyUSB0", 0x0403, 0x6014, "U2D2A"),
        _usb("/dev/ttyUSB1", 0x0403, 0x6001, "FT300B"),
        _usb(twin.path, 0x0403, 0x6001, "RH56C"),
    ]
    monkeypatch.setattr(lp, "comports", lambda: list(rig))
    with pytest.raises(DeviceNotFound, match="more than one adapter could be the Inspire RH56.*ports --assign"):
        RH56(RH56Config()).connect()
    usb.save_assignments({"forearm": {"serial": "U2D2A"}, "ft300": {"serial": "FT300B"}, "rh56": {"serial": "RH56C"}})
    with RH56(RH56Config()) as h:
        assert h.port == twin.path and h.read_angles() == (1000,) * 6


def test_a_second_opener_in_the_same_program_is_refused_and_the_first_keeps_working(hand, twin):
    with pytest.raises(DeviceBusy, match=f"port {twin.path} is already open in this program"):
        RH56(RH56Config(port=twin.path)).connect()
    assert hand.read_angles() == (1000,) * 6


def test_settings_out_of_range_are_refused_naming_the_dof_and_never_clamped(hand, twin):
    # Regression: force_threshold_g -5 was clamped to 0 and written: the hand kept it.
    with pytest.raises(ConfigError, match=r"force_threshold_g\[little\]: -5 is out of range \(allowed: 1\.\.1000 g\)"):
        hand.set_force_threshold(-5)
    with pytest.raises(ConfigError, match=r"speed\[thumb_bend\]: nan is out of range"):
        hand.set_speed([1000, 1000, 1000, 1000, math.nan, 1000])
    with pytest.raises(ConfigError, match=r"speed\[little\]: 0 is out of range \(allowed: 1\.\.1000\)"):
        hand.set_speed(0)
    assert twin.stats.write_log == []  # nothing was written


def test_a_nan_angle_leaves_that_dof_unchanged_and_the_others_follow(hand, twin):
    assert hand.set_angles([500, math.nan, math.inf, 500, 500, 500]) == (500, -1, -1, 500, 500, 500)
    assert twin.angle_set() == (500, 1000, 1000, 500, 500, 500)


# -- replies are checked against the request that asked for them -----------------------


class DecoyTwin(RH56Twin):
    """Before each reply, sends a frame with a good checksum that answers something else."""

    decoy: bytes = b""
    replace = False  # True: the decoy instead of the reply

    def send(self, data):
        return super().send(self.decoy if self.replace else self.decoy + data)


DECOYS = {
    "id": c.build_reply(2, c.CMD_READ, c.ANGLE_ACT.addr, bytes(12)),
    "cmd": c.build_reply(1, c.CMD_WRITE, c.ANGLE_ACT.addr, bytes(12)),
    "addr": c.build_reply(1, c.CMD_READ, c.FORCE_ACT.addr, bytes(12)),
    "length": c.build_reply(1, c.CMD_READ, c.ANGLE_ACT.addr, bytes(10)),
    # right id, command, register and length, but an angle no hand reports (noise that passed the checksum)
    "values": c.build_reply(1, c.CMD_READ, c.ANGLE_ACT.addr, struct.pack("<6h", 0, 0, 0, 0, 0, 30000)),
}


@pytest.mark.parametrize("reason", sorted(DECOYS))
def test_a_reply_that_answers_another_request_is_dropped_and_counted_never_acted_on(reason):
    with DecoyTwin(wire_time=False) as t:
        with RH56(RH56Config(port=t.path)) as h:
            t.set_object(None)
            t.decoy = DECOYS[reason]
            assert h.read_angles() == (1000,) * 6  # the real reply, after the decoy
            assert h.counters[f"dropped_replies_{reason}"] == 1
            t.replace = True
            with pytest.raises(RH56Timeout, match="frame\\(s\\) that answer something else"):
                h.read_angles()
            assert h.counters[f"dropped_replies_{reason}"] == 2


def test_the_port_vanishing_is_port_lost_naming_the_port_and_the_health_says_lost():
    t2 = RH56Twin(wire_time=False)
    t2.use_stable_path()
    with t2:
        h = RH56(RH56Config(port=t2.path))
        h.connect()
        assert h.health.state is LinkState.OK
        t2.unplug()
        with pytest.raises(RH56PortLost, match=f"on {t2.path}.*unplugged") as ei:
            h.read_angles()
        assert not h.is_connected
        snap = h.health.snapshot()
        assert snap.state is LinkState.LOST and snap.message == str(ei.value) and snap.port == t2.path
        t2.replug()
        assert h.reopen() == (0,) * 6 and h.health.state is LinkState.OK
        assert h.read_angles() == (1000,) * 6
        h.close()
        assert h.health.state is LinkState.CLOSED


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
        assert proc.wait(timeout=10) == 130  # Ctrl-C exits 130 everywhere
