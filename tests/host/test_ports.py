"""Serial ports are opened exclusively; a second opener is refused with the holder's PID."""

import os
import subprocess
import sys

import pytest

from glovity.devices.ports import exclusive_port_handler_class, open_serial
from glovity.errors import DeviceBusy, DeviceNotFound


@pytest.fixture
def pty_path():
    master, slave = os.openpty()
    yield os.ttyname(slave)
    os.close(master)
    os.close(slave)


def test_a_second_process_opening_a_held_port_is_refused_with_the_holders_pid(pty_path):
    ser = open_serial(pty_path, "test device", baudrate=115200, timeout=0)
    try:
        code = (
            "from glovity.devices.ports import open_serial\n"
            "from glovity.errors import DeviceBusy\n"
            "try:\n"
            f"    open_serial({pty_path!r}, 'RH56 hand', baudrate=115200)\n"
            "except DeviceBusy as e:\n"
            "    print(e)\n"
        )
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60).stdout
        assert f"RH56 hand: port {pty_path} is in use by PID {os.getpid()}" in out
        ser.write(b"x")  # the first opener keeps working
    finally:
        ser.close()


def test_the_dynamixel_port_handler_is_exclusive_too(pty_path):
    import dynamixel_sdk as sdk

    ser = open_serial(pty_path, "forearm", baudrate=1_000_000, timeout=0)
    try:
        ph = exclusive_port_handler_class(sdk)(pty_path)
        with pytest.raises(DeviceBusy, match="already open in this program"):
            ph.openPort()
    finally:
        ser.close()
    ph = exclusive_port_handler_class(sdk)(pty_path)
    assert ph.openPort()
    ph.closePort()


def test_a_port_that_does_not_exist_is_not_found_naming_the_port():
    with pytest.raises(DeviceNotFound, match="/dev/does-not-exist"):
        open_serial("/dev/does-not-exist", "FT300")
