"""The UR twin's wire protocols from a raw socket client (no ur_rtde): RTDE v2 messages and recipes,
the dashboard's line protocol, the script port, and the hosted clock."""

import socket
import struct
import time

import numpy as np
import pytest

from glovity.devices.arm import rtde_wire as w
from glovity.devices.arm.twin import URTwin
from glovity.devices.arm.twin_controller import URTwinConfig
from glovity.errors import ConfigError


class Rtde:
    def __init__(self, host):
        self.s = socket.create_connection((host, 30004), timeout=3.0)
        self.reader = w.MessageReader()
        self.pending = []

    def send(self, t, payload=b""):
        self.s.sendall(w.pack_message(t, payload))

    def recv(self, want=None, timeout_s=3.0):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for i, (t, _p) in enumerate(self.pending):
                if want is None or t == want:
                    return self.pending.pop(i)
            self.s.settimeout(max(0.01, deadline - time.monotonic()))
            try:
                data = self.s.recv(65536)
            except TimeoutError:
                continue
            if not data:
                return None
            self.pending.extend(self.reader.feed(data))
        raise AssertionError(f"no message {chr(want) if want else ''} in {timeout_s} s")

    def request(self, t, payload=b""):
        self.send(t, payload)
        return self.recv(t)[1]

    def outputs(self, names, hz=500.0):
        return self.request(w.SETUP_OUTPUTS, struct.pack(">d", hz) + ",".join(names).encode())

    def close(self):
        self.s.close()


@pytest.fixture
def twin():
    t = URTwin(URTwinConfig(address="auto", unlock_delay_s=0.0))
    t.start()
    yield t
    t.stop()
    assert t.error is None


def test_version_negotiation_accepts_protocol_2_only_and_reports_controller_5_11(twin):
    c = Rtde(twin.address)
    assert c.request(w.REQUEST_PROTOCOL_VERSION, struct.pack(">H", 1)) == b"\x00"
    assert c.request(w.REQUEST_PROTOCOL_VERSION, struct.pack(">H", 2)) == b"\x01"
    assert struct.unpack(">IIII", c.request(w.GET_URCONTROL_VERSION)) == (5, 11, 6, 108949)
    c.close()


def test_output_recipe_types_not_found_and_data_packages_at_the_recipe_rate(twin):
    c = Rtde(twin.address)
    c.request(w.REQUEST_PROTOCOL_VERSION, struct.pack(">H", 2))
    bad = c.outputs(["timestamp", "actual_qq", "actual_q"])
    assert bad[0] == 0 and bad[1:].decode().split(",") == ["DOUBLE", "NOT_FOUND", "VECTOR6D"]
    ok = c.outputs(["timestamp", "actual_q", "robot_mode", "safety_status_bits", "joint_mode", "payload_cog"], 125.0)
    assert ok[0] == 1
    assert ok[1:].decode().split(",") == ["DOUBLE", "VECTOR6D", "INT32", "UINT32", "VECTOR6INT32", "VECTOR3D"]
    recipe = w.Recipe(
        1,
        ["timestamp", "actual_q", "robot_mode", "safety_status_bits", "joint_mode", "payload_cog"],
        ok[1:].decode().split(","),
    )
    assert c.request(w.START) == b"\x01"
    stamps = []
    for _ in range(20):
        _, p = c.recv(w.DATA_PACKAGE)
        assert p[0] == 1 and len(p) == recipe.size
        v = recipe.unpack(p)
        assert v["robot_mode"] == 7 and v["safety_status_bits"] == 1 and v["joint_mode"] == (253,) * 6
        assert np.allclose(v["actual_q"], twin.config.q_start_rad)
        stamps.append(v["timestamp"])
    steps = np.round(np.diff(stamps) / 0.002).astype(int)
    assert np.median(steps) == 4 and min(steps) >= 1  # 125 Hz: every 4th period (exact in the hosted test)
    assert c.request(w.PAUSE) == b"\x01"
    time.sleep(0.05)
    c.pending.clear()
    c.s.settimeout(0.1)
    try:
        c.pending.extend(c.reader.feed(c.s.recv(65536)))
    except TimeoutError:
        pass
    late = [p for t, p in c.pending if t == w.DATA_PACKAGE]
    assert len(late) <= 2  # at most what was in flight when the pause arrived
    c.close()


def test_input_recipes_write_registers_and_a_second_client_gets_in_use_until_the_first_leaves(twin):
    a, b = Rtde(twin.address), Rtde(twin.address)
    for c in (a, b):
        c.request(w.REQUEST_PROTOCOL_VERSION, struct.pack(">H", 2))
    r = a.request(w.SETUP_INPUTS, b"input_int_register_0,input_double_register_3,external_force_torque,")
    assert r[0] == 1 and r[1:].decode().split(",") == ["INT32", "DOUBLE", "VECTOR6D"]
    assert a.request(w.SETUP_INPUTS, b"no_such_input")[1:] == b"NOT_FOUND"
    assert b.request(w.SETUP_INPUTS, b"input_int_register_0")[1:] == b"IN_USE"
    rec = w.Recipe(
        1, ["input_int_register_0", "input_double_register_3", "external_force_torque"], ["INT32", "DOUBLE", "VECTOR6D"]
    )
    a.send(w.DATA_PACKAGE, rec.pack([42, 1.5, (1, 2, 3, 4, 5, 6)]))
    out = a.outputs(["input_int_register_0", "input_double_register_3"])
    assert out[0] == 1
    a.request(w.START)
    echo = w.Recipe(1, ["input_int_register_0", "input_double_register_3"], ["INT32", "DOUBLE"])
    assert echo.unpack(a.recv(w.DATA_PACKAGE)[1]) == {"input_int_register_0": 42, "input_double_register_3": 1.5}
    a.close()
    time.sleep(0.05)
    assert b.request(w.SETUP_INPUTS, b"input_int_register_0")[:1] == b"\x01"
    b.close()


def test_a_frame_shorter_than_its_header_closes_the_connection_and_the_twin_keeps_serving(twin):
    c = Rtde(twin.address)
    c.s.sendall(struct.pack(">HB", 1, ord("V")))
    assert c.recv(timeout_s=3.0) is None
    c2 = Rtde(twin.address)
    assert c2.request(w.REQUEST_PROTOCOL_VERSION, struct.pack(">H", 2)) == b"\x01"
    c2.close()


def dashboard(host):
    s = socket.create_connection((host, 29999), timeout=3.0)
    f = s.makefile("rwb", buffering=0)

    def ask(line):
        f.write(line.encode() + b"\n")
        return f.readline().decode().rstrip("\n")

    return s, f, ask


def test_dashboard_answers_like_the_controller_and_unlocks_a_protective_stop(twin):
    s, f, ask = dashboard(twin.address)
    assert f.readline() == b"Connected: Universal Robots Dashboard Server\n"
    assert ask("robotmode") == "Robotmode: RUNNING"
    assert ask("get serial number") == "20235500001"
    assert ask("is in remote control") == "true"
    assert ask("running") == "Program running: false"
    assert ask("make coffee") == "could not understand: 'make coffee'"
    twin.inject_protective_stop("test")
    assert ask("safetymode") == "Safetymode: PROTECTIVE_STOP"
    assert ask("unlock protective stop") == "Protective stop releasing"
    assert ask("safetystatus") == "Safetystatus: NORMAL"
    assert ask("power off") == "Powering off" and ask("robotmode") == "Robotmode: POWER_OFF"
    assert ask("power on") == "Powering on" and ask("robotmode") == "Robotmode: IDLE"
    assert ask("brake release") == "Brake releasing" and ask("robotmode") == "Robotmode: RUNNING"
    assert ask("quit") == "Disconnected"
    assert f.readline() == b""  # closed
    s.close()
    ev = [e for _, e in twin.controller.events]
    assert any("not emulated: dashboard command 'make coffee'" in e for e in ev)


def test_unlock_is_refused_before_the_delay_as_the_e_series_does():
    t = URTwin(URTwinConfig(address="auto", unlock_delay_s=0.5))
    t.start()
    try:
        s, f, ask = dashboard(t.address)
        f.readline()
        t.inject_protective_stop("test")
        assert ask("unlock protective stop").startswith("Cannot unlock protective stop until 0.5s after occurrence")
        time.sleep(0.6)
        assert ask("unlock protective stop") == "Protective stop releasing"
        s.close()
    finally:
        t.stop()


def test_script_port_runs_only_the_rtde_control_script_and_names_what_it_does_not_emulate(twin):
    s = socket.create_connection((twin.address, 30003), timeout=3.0)
    s.sendall(b"def my_program():\n  movej([0,0,0,0,0,0])\nend\nstopl(1)\n")
    deadline = time.monotonic() + 3.0
    while time.monotonic() < deadline:
        ev = [e for _, e in twin.controller.events]
        if sum("not emulated" in e for e in ev) >= 2:
            break
        time.sleep(0.01)
    assert any("URScript program 'def my_program():'" in e for e in ev)
    assert any("one-line URScript 'stopl(1)'" in e for e in ev)
    assert not twin.controller.program_running
    s.close()


def test_hosted_clock_runs_whole_periods_only_when_the_host_ticks():
    t = URTwin(URTwinConfig(address="auto", own_clock=False))
    t.start()
    try:
        c = Rtde(t.address)
        c.request(w.REQUEST_PROTOCOL_VERSION, struct.pack(">H", 2))
        c.outputs(["timestamp"])
        c.request(w.START)
        time.sleep(0.05)
        assert t.controller.ticks == 0  # nobody ticks it: the controller clock stands still
        t.tick(100.0)
        t.tick(100.0 + 0.0021)  # one whole period
        t.tick(100.0 + 0.0101)  # four more
        assert t.controller.ticks == 1 + 1 + 4 and t.controller.time_s == pytest.approx(6 * 0.002)
        stamps = [struct.unpack(">d", c.recv(w.DATA_PACKAGE)[1][1:])[0] for _ in range(3)]
        assert stamps == pytest.approx([0.002, 0.004, 0.012])  # one package per tick() call, the newest
        # a 125 Hz recipe gets exactly every 4th period
        c.outputs(["timestamp"], 125.0)
        for i in range(1, 41):
            t.tick(100.0101 + i * 0.002)
        got = []
        while len(got) < 10:
            typ, p = c.recv(w.DATA_PACKAGE)
            if p[0] == 2:
                got.append(struct.unpack(">d", p[1:])[0])
        assert np.allclose(np.diff(got), 0.008)
        c.close()
        with pytest.raises(Exception, match="hosted"):
            URTwin(URTwinConfig(address="auto")).tick(0.0)
    finally:
        t.stop()


def test_twin_config_binds_loopback_only_and_names_the_field():
    with pytest.raises(ConfigError, match="loopback"):
        URTwin(URTwinConfig(address="192.168.1.5"))
    with pytest.raises(ConfigError, match="serial_number"):
        URTwin(URTwinConfig(serial_number="UR-12"))
