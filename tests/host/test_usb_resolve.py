"""Devices with look-alike FTDI adapters are found by their assigned USB serial number."""

from types import SimpleNamespace

import pytest

from glovity.devices import usb
from glovity.errors import DeviceNotFound


def _port(dev, vid, pid, serial):
    return SimpleNamespace(device=dev, vid=vid, pid=pid, serial_number=serial)


RIG = [
    _port("/dev/ttyUSB0", 0x0403, 0x6014, "U2D2A"),
    _port("/dev/ttyUSB1", 0x0403, 0x6001, "FT300B"),
    _port("/dev/ttyUSB2", 0x0403, 0x6001, "RH56C"),
    _port("/dev/ttyACM0", 0x303A, 0x4001, "glove1"),
]


@pytest.fixture
def rig(monkeypatch, tmp_path):
    monkeypatch.setenv("GLOVITY_HOME", str(tmp_path))
    import serial.tools.list_ports as lp

    monkeypatch.setattr(lp, "comports", lambda: list(RIG))


def test_the_full_rig_without_assignments_names_every_candidate_and_the_fix(rig):
    with pytest.raises(DeviceNotFound) as exc:
        usb.resolve_port("ft300", None, [usb.FTDI_FT232R, usb.FTDI], "Robotiq FT300")
    msg = str(exc.value)
    assert "/dev/ttyUSB0 (serial U2D2A)" in msg and "/dev/ttyUSB2 (serial RH56C)" in msg
    assert "glovity ports --assign" in msg


def test_assigned_serial_numbers_pick_each_device_and_exclude_the_others(rig):
    usb.save_assignments({"ft300": {"serial": "FT300B"}, "rh56": {"serial": "RH56C"}})
    assert usb.resolve_port("ft300", None, [usb.FTDI_FT232R, usb.FTDI], "FT300") == "/dev/ttyUSB1"
    assert usb.resolve_port("rh56", None, [usb.FTDI_FT232R, usb.FTDI], "RH56") == "/dev/ttyUSB2"
    # the forearm is unassigned, but the only FTDI adapter left is the U2D2
    assert usb.resolve_port("forearm", None, [usb.FTDI, usb.FTDI_FT232R], "forearm") == "/dev/ttyUSB0"
    assert usb.resolve_port("glove", None, usb.GLOVE, "glove") == "/dev/ttyACM0"


def test_an_assigned_adapter_that_is_unplugged_is_reported_by_serial(rig):
    usb.save_assignments({"ft300": {"serial": "GONE9"}})
    with pytest.raises(DeviceNotFound, match="USB serial GONE9"):
        usb.resolve_port("ft300", None, [usb.FTDI_FT232R], "Robotiq FT300")


def test_an_explicit_port_always_wins(rig):
    assert usb.resolve_port("ft300", "/dev/custom", [usb.FTDI], "FT300") == "/dev/custom"
