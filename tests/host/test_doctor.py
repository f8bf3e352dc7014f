"""`glovity doctor` and `glovity ports --probe` against the twins, and against each failure they must name with its fix."""

from __future__ import annotations

import grp
import json
import os
import stat
import subprocess
import sys

import pytest

from glove_fakes import FirmwareLinkGlove
from glovity.cli.main import main
from glovity.devices.arm.twin import URTwin
from glovity.devices.arm.twin_controller import URTwinConfig
from glovity.devices.forearm.twin import ForearmTwin
from glovity.devices.ft300.twin import FT300Twin
from glovity.devices.rh56.twin import RH56Twin
from glovity.doctor import DoctorOptions, User, check_permissions, run_doctor


@pytest.fixture
def twins():
    glove, ft, forearm, hand = FirmwareLinkGlove(rate_hz=100), FT300Twin(), ForearmTwin(), RH56Twin()
    started = []
    try:
        for t in (glove, ft, forearm, hand):
            t.start()
            started.append(t)
        yield {"glove": glove, "ft300": ft, "forearm": forearm, "rh56": hand}
    finally:
        for t in started:
            t.stop()


@pytest.fixture
def ur():
    twin = URTwin(URTwinConfig(address="auto"))
    twin.start()
    yield twin
    twin.stop()


@pytest.fixture
def no_usb(monkeypatch):
    """No USB serial adapter plugged in (the machine's own list could hold anything)."""
    from serial.tools import list_ports

    monkeypatch.setattr(list_ports, "comports", lambda *a, **k: [])


@pytest.fixture
def priority_granted(monkeypatch):
    """The machine grants the priority a config asks for (CI may not run as root); test_priority.py covers
    the refused case."""
    from glovity import priority

    monkeypatch.setattr(priority, "probe", lambda p: (True, f"{p} allowed"))


def _run(capsys, argv):
    rc = main(argv)
    out = capsys.readouterr()
    return rc, out.out, out.err


def _by_kind(report: dict, role: str, kind: str) -> dict:
    return next(c for c in report["checks"] if c["role"] == role and c["kind"] == kind)


def test_doctor_passes_on_every_twin_and_names_what_answered(twins, ur, no_usb, capsys):
    argv = ["doctor", "--json", "--arm-host", ur.address]
    for role, t in twins.items():
        argv += [f"--{role}-port", t.path]
    rc, out, err = _run(capsys, argv)
    report = json.loads(out)
    assert rc == 0 and report["ok"] and report["problems"] == 0, report
    assert "test-glove-01: protocol 1." in _by_kind(report, "glove", "identity")["detail"]
    assert "Robotiq FT300 TWN-" in _by_kind(report, "ft300", "identity")["detail"]
    assert "4 of 4 XL330 answered" in _by_kind(report, "forearm", "identity")["detail"]
    assert "RH56 hand id 1 at 115200 bps" in _by_kind(report, "rh56", "identity")["detail"]
    assert "Safetystatus: NORMAL" in _by_kind(report, "arm", "identity")["detail"]
    for role in twins:
        assert _by_kind(report, role, "permissions")["ok"] and _by_kind(report, role, "free")["ok"]
    # the text form: the port list first (glovity ports'), then one line per check
    rc, out, _ = _run(capsys, argv[:1] + argv[2:])
    assert rc == 0 and "no serial ports found" in out and out.rstrip().endswith("all checks passed"), out


def test_doctor_takes_the_ports_from_a_rig_config_and_checks_it(twins, tmp_path, capsys):
    cfg = tmp_path / "rig.toml"
    # the runtime's section names: [hand] is the RH56
    cfg.write_text(f'[glove]\nport = "{twins["glove"].path}"\n\n[hand]\nport = "{twins["rh56"].path}"\nhand_id = 1\n')
    rc, out, _ = _run(capsys, ["doctor", "--json", "--config", str(cfg)])
    report = json.loads(out)
    assert rc == 0, report
    assert {c["role"] for c in report["checks"] if c["kind"] == "identity"} == {"glove", "rh56"}
    assert all(c["ok"] for c in report["checks"] if c["kind"] == "config")


def test_config_ports_by_usb_id_serial_number_and_twin(tmp_path, no_usb):
    cfg = tmp_path / "rig.toml"
    # valid for the runtime's loader too: the twin ports need [twin], and each device a path that uses it
    cfg.write_text(
        '[twin]\nkind = "world"\noperator = "none"\n\n[glove]\nport = "usb:303a:4001"\n\n[hand]\nport = "A12B3C"\n\n'
        '[ft300]\nport = "twin"\n\n[forearm]\nport = "twin"\n'
    )
    report = run_doctor(DoctorOptions(config=str(cfg)))
    found = {c.role: c for c in report.checks if c.kind == "found"}
    # the runtime's own resolution (runtime.resolve_port_spec), the fix naming the config's field
    assert not found["glove"].ok and "no USB serial port with VID:PID 303a:4001" in found["glove"].detail
    assert found["glove"].fix.endswith(f"or fix glove.port in {cfg}")
    assert not found["rh56"].ok and "no RH56 hand with USB serial number A12B3C is connected" in found["rh56"].detail
    assert found["rh56"].fix.endswith(f"or fix hand.port in {cfg}")
    assert found["forearm"].ok and "on the twin" in found["forearm"].detail


@pytest.mark.parametrize(
    "section, message, fix",
    [
        (
            "[ft300]\nstale_after_s = 5.0\n",
            "ft300.stale_after_s: 5.0 is out of range (allowed: 0.015..0.5 s)",
            "fix: edit ft300.stale_after_s in ",
        ),
        ('[forearm]\ncolour = "red"\n', "unknown config field forearm.colour", "fix: remove or rename forearm.colour"),
        ('[hand]\nhand_id = "one"\n', "hand.hand_id", "fix: edit hand.hand_id in "),
        ("[glove\n", "is not valid TOML", "fix: fix the TOML syntax of "),
        ("[rig]\nname = 'x'\n", "the config names no device", "fix: edit "),
    ],
)
def test_an_invalid_rig_config_fails_naming_the_field_and_exits_2(section, message, fix, tmp_path, no_usb, capsys):
    cfg = tmp_path / "rig.toml"
    cfg.write_text(section)
    rc, out, _ = _run(capsys, ["doctor", "--config", str(cfg), "--no-identify"])
    assert rc == 2  # bad input, as `glovity teleop` would exit on it
    fail = next(line for line in out.splitlines() if line.lstrip().startswith("FAIL"))
    assert message in fail and fix in out and "no Glovity device found" not in out


def test_no_device_is_a_failure_with_the_fix(no_usb, capsys):
    rc, out, _ = _run(capsys, ["doctor"])
    assert rc == 1
    assert "FAIL  devices: no Glovity device found" in out
    assert "fix: plug the devices in and run `glovity ports`" in out


def test_a_port_that_does_not_exist_is_named(no_usb, capsys):
    rc, out, _ = _run(capsys, ["doctor", "--json", "--rh56-port", "/dev/ttyUSB97"])
    report = json.loads(out)
    found = _by_kind(report, "rh56", "found")
    assert rc == 1 and not found["ok"] and "/dev/ttyUSB97 does not exist" in found["detail"]
    assert "--rh56-port PATH" in found["fix"]


def test_wrong_permissions_are_reported_with_the_group_to_join_and_nothing_is_sent(twins, no_usb):
    port = twins["rh56"].path
    st = os.stat(port)
    os.chmod(port, 0o660)  # group read/write: joining the node's group is the fix
    try:
        user = User(uid=4242, gids=frozenset({4242}), name="operator")
        report = run_doctor(DoctorOptions(ports={"rh56": port}, user=user))
    finally:
        os.chmod(port, stat.S_IMODE(st.st_mode))
    perm = next(c for c in report.checks if c.kind == "permissions")
    group = grp.getgrgid(st.st_gid).gr_name
    assert not perm.ok and f"operator is not in group {group}" in perm.detail
    assert perm.fix.startswith(f"sudo usermod -aG {group} operator, then log out and back in")
    assert not any(c.kind == "identity" for c in report.checks)  # a port it cannot open is not probed
    assert not report.ok


def _stat(mode: int, uid: int, gid: int) -> os.stat_result:
    return os.stat_result((stat.S_IFCHR | mode, 1, 1, 1, uid, gid, 0, 0, 0, 0))


def test_permission_rules_dialout_membership_a_stale_login_ownership_and_a_closed_mode():
    dialout = grp.getgrnam("dialout").gr_gid
    outsider = User(uid=1000, gids=frozenset({1000}), name="ana")
    member = User(uid=1000, gids=frozenset({1000, dialout}), name="ana")
    stale_login = User(uid=1000, gids=frozenset({1000}), name="ana", listed_in=frozenset({dialout}))
    node = _stat(0o660, 0, dialout)
    c = check_permissions("/dev/ttyUSB0", outsider, node)
    assert not c.ok and c.fix == "sudo usermod -aG dialout ana, then log out and back in (or reboot)"
    assert check_permissions("/dev/ttyUSB0", member, node).ok
    c = check_permissions("/dev/ttyUSB0", stale_login, node)
    assert not c.ok and "newgrp dialout" in c.fix and "started before that" in c.detail
    assert check_permissions("/dev/ttyUSB0", outsider, _stat(0o600, 1000, dialout)).ok  # the owner
    c = check_permissions("/dev/ttyUSB0", member, _stat(0o600, 0, dialout))
    assert not c.ok and c.fix.startswith("sudo chmod 660 /dev/ttyUSB0 && sudo chgrp dialout /dev/ttyUSB0")
    assert check_permissions("/dev/ttyUSB0", User(0, frozenset({0}), "root"), _stat(0o600, 5, 5)).ok


def test_a_latency_timer_of_16_ms_fails_with_the_exact_fix(twins, tmp_path, no_usb):
    port = twins["ft300"].path
    timer = tmp_path / os.path.basename(os.path.realpath(port)) / "latency_timer"
    timer.parent.mkdir()
    timer.write_text("16\n")
    report = run_doctor(DoctorOptions(ports={"ft300": port}, sysfs_root=str(tmp_path)))
    lat = next(c for c in report.checks if c.kind == "latency")
    assert not lat.ok and f"USB latency timer of {port} is 16 ms (> 2 ms)" in lat.detail
    assert lat.fix.startswith(f"echo 1 | sudo tee {timer}") and 'ATTR{latency_timer}="1"' in lat.fix
    timer.write_text("1\n")
    report = run_doctor(DoctorOptions(ports={"ft300": port}, sysfs_root=str(tmp_path)))
    assert report.ok and "at most 2 ms" in next(c for c in report.checks if c.kind == "latency").detail


def test_a_glove_with_another_protocol_major_fails_with_make_deploy(no_usb):
    glove = FirmwareLinkGlove(rate_hz=100)
    glove.major_override = 2
    glove.answer_ping = False
    glove.start()
    try:
        report = run_doctor(DoctorOptions(ports={"glove": glove.path}))
    finally:
        glove.stop()
    ident = next(c for c in report.checks if c.kind == "identity")
    assert not ident.ok and "protocol major 2" in ident.detail and "this host speaks 1." in ident.detail
    assert ident.fix == f"re-deploy the firmware from this checkout: make deploy PORT={glove.path}"


def _hold(port: str) -> subprocess.Popen:
    code = (
        "import serial, sys, time\n"
        f"s = serial.Serial({port!r}, exclusive=True)\n"
        "print('held', flush=True)\n"
        "time.sleep(60)\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "held"
    return proc


def test_a_port_held_by_another_program_names_its_pid_and_is_not_probed(twins, no_usb, capsys):
    port = twins["ft300"].path
    holder = _hold(port)
    try:
        report = run_doctor(DoctorOptions(ports={"ft300": port}))
        rc, out, _ = _run(capsys, ["ports", "--probe", port, "--json"])
    finally:
        holder.kill()
        holder.wait()
    free = next(c for c in report.checks if c.kind == "free")
    assert not free.ok and f"in use by PID {holder.pid}" in free.detail and "serial.Serial" in free.detail
    assert free.fix.startswith("stop that program") and not any(c.kind == "identity" for c in report.checks)
    answers = json.loads(out)["ports"][0]["answers"]
    assert rc == 0 and not answers["answered"] and f"PID {holder.pid}" in answers["problem"]


def test_an_arm_in_protective_stop_names_the_unlock(ur, no_usb):
    ur.inject_protective_stop()
    report = run_doctor(DoctorOptions(arm_host=ur.address))
    arm = next(c for c in report.checks if c.role == "arm")
    assert not arm.ok and "protective stop" in arm.detail
    assert arm.fix == f"clear the cause, then `glovity arm unlock --host {ur.address}`"
    # an address with nothing on it (regression: the fixed 127.0.0.254 was, once in 253 runs, the twin's own
    # randomly chosen address, in protective stop)
    silent = _silent_loopback(exclude=ur.address)
    report = run_doctor(DoctorOptions(arm_host=silent))
    arm = next(c for c in report.checks if c.role == "arm")
    assert not arm.ok and f"no dashboard server at {silent}:29999" in arm.detail


def _silent_loopback(exclude: str) -> str:
    import socket

    for i in range(254, 1, -1):
        host = f"127.0.0.{i}"
        if host == exclude:
            continue
        with socket.socket() as s:
            s.settimeout(0.2)
            if s.connect_ex((host, 29999)) != 0:
                return host
    raise AssertionError("every 127.0.0.x answers on 29999")


def test_ports_probe_says_what_answers_on_each_twin(twins, no_usb, capsys):
    ports = [twins[r].path for r in ("glove", "ft300", "rh56")]
    rc, out, _ = _run(capsys, ["ports", "--probe", *ports, "--json"])
    rows = {r["port"]: r["answers"] for r in json.loads(out)["ports"]}
    assert rc == 0
    assert rows[ports[0]]["role"] == "glove" and "test-glove-01" in rows[ports[0]]["what"]
    assert rows[ports[1]]["role"] == "ft300" and rows[ports[2]]["role"] == "rh56"
    rc, out, _ = _run(capsys, ["ports", "--probe", ports[0]])
    assert rc == 0 and "answers" in out.splitlines()[0] and "glove test-glove-01" in out


def test_ports_probe_refuses_a_missing_port_and_assign_at_once(no_usb, capsys):
    rc, _, err = _run(capsys, ["ports", "--probe", "/dev/ttyUSB98"])
    assert rc == 2 and "--probe: /dev/ttyUSB98 does not exist" in err
    rc, _, err = _run(capsys, ["ports", "--probe", "--assign", "glove=X"])
    assert rc == 2 and "--probe and --assign" in err


def test_the_shipped_twin_config_passes_with_the_runtimes_loader_and_every_device_on_the_twin(
    no_usb, priority_granted, capsys
):
    from glovity.runtime.rig_config import default_config_path

    rc, out, _ = _run(capsys, ["doctor", "--json", "--config", str(default_config_path())])
    report = json.loads(out)
    assert rc == 0 and report["ok"] and report["exit_code"] == 0, report
    assert {c["role"] for c in report["checks"] if c["kind"] == "found"} == {"glove", "forearm", "ft300", "rh56", "arm"}
    assert all("on the twin" in c["detail"] for c in report["checks"] if c["kind"] == "found")
    assert {c["name"] for c in report["checks"] if c["kind"] == "software"} == {
        "software mujoco",
        "software rtde_control",
    }


def test_the_papers_rig_config_without_hardware_names_each_missing_adapter_and_the_config_field_to_fix(
    no_usb, priority_granted, capsys
):
    from glovity.runtime.rig_config import shipped_configs

    cfg = next(str(p) for p in shipped_configs() if p.name == "ur5e-rh56-ft300.toml")
    rc, out, _ = _run(capsys, ["doctor", "--config", cfg, "--no-identify"])
    assert rc == 1, out
    lines = out.splitlines()
    for role, section in (("glove", "glove"), ("forearm", "forearm"), ("ft300", "ft300"), ("rh56", "hand")):
        i = next(i for i, ln in enumerate(lines) if ln.startswith(f"  FAIL  {role}: found: no "))
        assert "no USB serial port with VID:PID" in lines[i]
        assert lines[i + 1].strip().startswith("fix: plug ") and lines[i + 1].endswith(
            f"or fix {section}.port in {cfg}"
        )
    assert "arm 192.168.1.10" not in out  # --no-identify: not even the UR's dashboard is asked
    assert lines[-1] == "4 problems found (each with its fix above)"


def test_a_missing_optional_package_is_named_with_the_pip_line_that_installs_it(
    no_usb, priority_granted, monkeypatch, capsys
):
    import importlib.util

    from glovity.runtime.rig_config import default_config_path

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "mujoco" else real(name, *a))
    rc, out, _ = _run(capsys, ["doctor", "--config", str(default_config_path())])
    assert rc == 1
    assert "FAIL  software mujoco: not installed: the world twin (`glovity twin world`) needs it" in out
    assert "fix: pip install -e 'host[sim]'" in out
