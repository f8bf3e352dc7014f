"""`glovity ports`: identification from USB descriptors only, and the role assignments it saves."""

import json
from types import SimpleNamespace

import pytest

from glovity.cli.main import main
from glovity.devices import usb


def _port(dev, vid, pid, serial, desc):
    return SimpleNamespace(device=dev, vid=vid, pid=pid, serial_number=serial, description=desc, manufacturer="x")


RIG = [
    _port("/dev/ttyUSB0", 0x0403, 0x6014, "U2D2A", "USB <-> Serial Converter"),
    _port("/dev/ttyUSB1", 0x0403, 0x6001, "FT300B", "FT232R USB UART"),
    _port("/dev/ttyUSB2", 0x0403, 0x6001, "RH56C", "FT232R USB UART"),
    _port("/dev/ttyACM0", 0x303A, 0x4001, "glove1", "MicroPython"),
    _port("/dev/ttyS0", None, None, None, "n/a"),
]


@pytest.fixture
def rig(monkeypatch):
    import serial
    import serial.tools.list_ports as lp

    monkeypatch.setattr(lp, "comports", lambda: list(RIG))

    def no_opening(*a, **kw):
        raise AssertionError("glovity ports must not open (or write to) any adapter")

    monkeypatch.setattr(serial, "Serial", no_opening)
    monkeypatch.setattr(serial, "serial_for_url", no_opening)


def _json(capsys):
    return json.loads(capsys.readouterr().out)


def test_ports_lists_every_port_with_ids_serial_role_and_likely_device_without_opening_any(rig, capsys):
    assert main(["ports"]) == 0
    out = capsys.readouterr().out
    for p in RIG:
        assert p.device in out
    assert "0403:6014" in out and "U2D2A" in out and "U2D2" in out
    assert "303a:4001" in out and "the glove" in out
    assert "FT300's or the RH56's" in out
    assert main(["ports", "--json"]) == 0
    rows = {r["port"]: r for r in _json(capsys)["ports"]}
    assert rows["/dev/ttyUSB1"]["candidate_roles"] == ["ft300", "rh56"] and rows["/dev/ttyUSB1"]["role"] is None
    assert rows["/dev/ttyUSB0"]["candidate_roles"] == ["forearm", "ft300", "rh56"]
    assert rows["/dev/ttyS0"]["vid_pid"] is None


def test_assign_for_scripts_saves_roles_by_serial_or_port_and_resolve_port_then_finds_each(rig, capsys):
    argv = ["ports", "--assign", "ft300=FT300B", "rh56=/dev/ttyUSB2", "forearm=U2D2A", "--json"]
    assert main(argv) == 0
    saved = _json(capsys)
    assert saved["assignments"]["rh56"]["serial"] == "RH56C"
    assert usb.load_assignments()["ft300"]["serial"] == "FT300B"
    ids = [usb.FTDI_FT232R, usb.FTDI]
    assert usb.resolve_port("ft300", None, ids, "FT300") == "/dev/ttyUSB1"
    assert usb.resolve_port("rh56", None, ids, "RH56") == "/dev/ttyUSB2"
    assert main(["ports", "--json"]) == 0
    rows = {r["port"]: r["role"] for r in _json(capsys)["ports"]}
    assert rows == {
        "/dev/ttyUSB0": "forearm",
        "/dev/ttyUSB1": "ft300",
        "/dev/ttyUSB2": "rh56",
        "/dev/ttyACM0": None,
        "/dev/ttyS0": None,
    }


def test_assign_keeps_other_roles_and_moves_an_adapter_to_its_new_role(rig, capsys):
    assert main(["ports", "--assign", "ft300=FT300B", "rh56=RH56C"]) == 0
    assert main(["ports", "--assign", "ft300=RH56C"]) == 0  # the adapters were swapped on the rig
    got = usb.load_assignments()
    assert got == {"ft300": got["ft300"]} and got["ft300"]["serial"] == "RH56C"
    capsys.readouterr()


def test_interactive_assign_asks_role_by_role(rig, monkeypatch, capsys):
    answers = iter(["1", "3", "", "5"])  # sorted: ttyACM0, ttyS0, ttyUSB0, ttyUSB1, ttyUSB2; ft300 skipped
    monkeypatch.setattr("builtins.input", lambda prompt="": next(answers))
    assert main(["ports", "--assign"]) == 0
    got = {r: v["serial"] for r, v in usb.load_assignments().items()}
    assert got == {"glove": "glove1", "forearm": "U2D2A", "rh56": "RH56C"}
    assert "saved to" in capsys.readouterr().out


def test_assign_dry_run_saves_nothing(rig, capsys):
    assert main(["ports", "--assign", "ft300=FT300B", "--dry-run"]) == 0
    assert "nothing saved" in capsys.readouterr().out
    assert usb.load_assignments() == {} and not usb.assignments_path().exists()


@pytest.mark.parametrize(
    ("values", "fragment"),
    [
        (["ft300=NOPE9"], "no connected adapter has USB serial number or port 'NOPE9'"),
        (["ft300=FT300B", "rh56=FT300B"], "given for both ft300 and rh56"),
        (["ft300=FT300B", "ft300=RH56C"], "a role is given twice"),
        (["arm=FT300B"], "unknown role 'arm'"),
        (["ft300"], "expected ROLE=SERIAL"),
        (["glove=/dev/ttyS0"], "reports no USB serial number"),
    ],
)
def test_a_bad_assignment_is_refused_with_one_line_and_exit_2(rig, values, fragment, capsys):
    assert main(["ports", "--assign", *values]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and fragment in err
    assert usb.load_assignments() == {}
