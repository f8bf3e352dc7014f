"""Bad rig configs and bad input to `glovity teleop`: each is one line naming the dotted key (or the option,
or the port and the program holding it), the value and what is allowed, with the CLI's exit code (2 bad
input, 1 a device problem), and nothing is opened before it is refused. The table below is the one in
runtime/README.md ("Bad config and bad input")."""

import dataclasses
import os
import subprocess
import sys

import pytest

from glovity.cli.main import main
from glovity.errors import ConfigError
from glovity.runtime.rig_config import load_rig_config, shipped_configs

HAND = '[glove]\nport = "{a}"\n[hand]\nport = "{b}"\n'
WRENCH = '[ft300]\nport = "{a}"\n[forearm]\nport = "{b}"\n'

# (case, config text ({a}, {b}: two ports that exist), exit code, fragments of the one-line error)
CASES = [
    (
        "missing device",
        '[rig]\npaths = ["wrench"]\n[ft300]\nport = "{a}"\n',
        2,
        ["rig.paths: the wrench path needs [ft300] and [forearm]", "no [forearm]"],
    ),
    ("no device at all", '[rig]\nname = "empty"\n', 2, ["names no device", "allowed sections: glove, hand"]),
    ("a device no path uses", WRENCH + '[glove]\nport = "{a}"\n', 2, ["[glove]: no path", "uses this device"]),
    ("wrong type", WRENCH + '[wrench]\nstale_after_s = "fast"\n', 2, ["wrench.stale_after_s", "expected a number"]),
    (
        "wrong type (a table expected)",
        HAND + "[hand.path]\nhaptics = 3\n",
        2,
        ["hand.path.haptics", "expected a table"],
    ),
    (
        "out-of-range value",
        WRENCH + "[wrench]\nstale_after_s = 1e9\n",
        2,
        ["wrench.stale_after_s", "out of range", "0.015..0.5 s"],
    ),
    (
        "out-of-range value (nested)",
        HAND + "[hand.path]\nforce_threshold_g = -5\n",
        2,
        ["hand.path.force_threshold_g", "-5 is out of range", "1..1000 g"],
    ),
    ("out-of-range value (servo ramp)", WRENCH.replace('"{b}"\n', '"{b}"\nramp_s = 0\n'), 2, ["forearm.ramp_s"]),
    ("not finite", WRENCH + "[wrench.map]\nkappa_fx_deg_per_n = nan\n", 2, ["wrench.map.kappa_fx_deg_per_n", "finite"]),
    (
        "unknown key",
        WRENCH.replace('"{b}"\n', '"{b}"\nram_s = 1.0\n'),
        2,
        ["unknown config field forearm.ram_s", "valid fields:", "ramp_s"],
    ),
    ("unknown section", WRENCH + "[forarm]\nramp_s = 1.0\n", 2, ["unknown config section [forarm]", "forearm"]),
    (
        "a value not among the allowed",
        '[twin]\nkind = "cloud"\n' + WRENCH,
        2,
        ["twin.kind", "must be one of 'world', 'devices'", "'cloud'"],
    ),
    (
        "a twin priority not among the allowed",
        '[twin]\npriority = "urgent"\n' + WRENCH,
        2,
        ["twin.priority", "'realtime'", "'urgent'"],
    ),
    ("a port that is not a port", HAND.replace('"{a}"', '"usb:12:34"'), 2, ["glove.port", "'usb:12:34'", "VID:PID"]),
    ("a twin port without [twin]", HAND.replace('"{a}"', '"twin"'), 2, ['glove.port: "twin" needs a [twin]']),
    (
        "the scripted operator without its tracker",
        '[twin]\noperator = "page-flip"\n' + HAND.replace('"{a}"', '"twin"').replace('"{b}"', '"twin"'),
        2,
        ["twin.operator", "no [tracker]"],
    ),
    (
        "a port that does not exist",
        HAND.replace('"{a}"', '"/dev/ttyGLOVITY-NONE"'),
        2,
        ["glove.port: /dev/ttyGLOVITY-NONE does not exist", "glovity ports"],
    ),
    ("not TOML", "[glove\nport = 1\n", 2, ["is not valid TOML"]),
]


@pytest.fixture
def ptys():
    """Two pseudo-terminals: ports that exist (nothing answers on them)."""
    fds = [os.openpty() for _ in range(2)]
    yield [os.ttyname(s) for _, s in fds]
    for m, s in fds:
        os.close(m)
        os.close(s)


def _one_line(capsys) -> str:
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert "Traceback" not in err
    assert len(lines) == 1, f"expected one line, got:\n{err}"
    return lines[0]


@pytest.mark.parametrize(("case", "text", "code", "fragments"), CASES, ids=[c[0] for c in CASES])
def test_a_bad_rig_config_is_refused_in_one_line_before_any_device_is_opened(
    case, text, code, fragments, ptys, tmp_path, capsys, monkeypatch
):
    from glovity.runtime.runtime import Runtime

    opened = []

    def spy(name):
        real = getattr(Runtime, name)

        def wrapper(self, *a, **kw):
            opened.append(name)
            return real(self, *a, **kw)

        return wrapper

    # no device is opened: the runtime never gets to open its sensors or actuators (a wall-clock bound here
    # failed at load 10, where the import alone took 13 s)
    for name in ("_open_sensors", "_open_actuators"):
        monkeypatch.setattr(Runtime, name, spy(name))
    cfg = tmp_path / "rig.toml"
    cfg.write_text(text.replace("{a}", ptys[0]).replace("{b}", ptys[1]))
    assert main(["teleop", "--config", str(cfg), "--duration-s", "5"]) == code
    line = _one_line(capsys)
    assert line.startswith(f"glovity: error: {cfg}: ") or line.startswith("glovity: error: config file")
    for frag in fragments:
        assert frag in line, f"{frag!r} not in {line!r}"
    assert not opened


BAD_ARGS = [
    (["--config", "/no/such/rig.toml"], ["--config", "no such file"]),
    (["--duration-s", "-1"], ["--duration-s", "-1"]),
    (["--duration-s", "nan"], ["--duration-s", "'nan'"]),
]


@pytest.mark.parametrize(("argv", "fragments"), BAD_ARGS, ids=[" ".join(a) for a, _ in BAD_ARGS])
def test_a_bad_argument_exits_2_naming_it(argv, fragments, capsys):
    assert main(["teleop", *argv]) == 2
    line = _one_line(capsys)
    for frag in fragments:
        assert frag in line


def test_a_port_held_by_another_program_is_refused_naming_its_pid_and_the_holder_keeps_it(ptys, tmp_path, capsys):
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import serial, sys, time; s = serial.Serial(sys.argv[1], exclusive=True); print('held', flush=True); "
            "time.sleep(60)",
            ptys[0],
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout.readline().strip() == "held"
        cfg = tmp_path / "rig.toml"
        cfg.write_text(HAND.replace("{a}", ptys[0]).replace("{b}", ptys[1]))
        assert main(["teleop", "--config", str(cfg), "--duration-s", "5"]) == 1
        line = _one_line(capsys)
        assert f"port {ptys[0]} is in use by PID {holder.pid}" in line and "glove" in line
        assert holder.poll() is None  # the first program keeps its port
    finally:
        holder.kill()
        holder.wait()


def test_the_shipped_configs_load_and_name_the_paths_they_run():
    by_name = {p.name: load_rig_config(p) for p in shipped_configs()}
    assert set(by_name) == {"sim.toml", "sim-camera.toml", "ur5e-rh56-ft300.toml"}
    for cfg in by_name.values():
        assert cfg.paths == ("hand", "haptics", "wrench", "arm")
    assert by_name["sim.toml"].twin.kind == "world" and by_name["ur5e-rh56-ft300.toml"].twin is None
    assert set(by_name["sim.toml"].twin_devices()) == {"glove", "rh56", "ft300", "forearm", "ur"}
    # sim-camera.toml is sim.toml (by extends) plus the twin's scene camera for the recorder
    sim, cam = by_name["sim.toml"], by_name["sim-camera.toml"]
    assert sim.camera is None and cam.camera.kind == "twin" and cam.camera.device == "scene"
    assert dataclasses.replace(cam, camera=None, source=sim.source) == sim


def test_a_config_extends_its_base_table_by_table_and_a_bad_extends_names_the_file(tmp_path):
    base = tmp_path / "base.toml"
    base.write_text(
        WRENCH.replace("{a}", "/dev/null").replace("{b}", "/dev/null") + "\n[wrench]\nstale_after_s = 0.07\n"
    )
    child = tmp_path / "child.toml"
    child.write_text('extends = "base.toml"\n[wrench]\nwatchdog_period_s = 0.005\n')
    cfg = load_rig_config(child)
    assert cfg.paths == ("wrench",)
    assert cfg.wrench[0].stale_after_s == 0.07 and cfg.wrench[0].watchdog_period_s == 0.005  # merged key by key
    loop = tmp_path / "loop.toml"
    loop.write_text('extends = "loop.toml"\n')
    with pytest.raises(ConfigError, match="loop"):
        load_rig_config(loop)
    missing = tmp_path / "m.toml"
    missing.write_text('extends = "nowhere.toml"\n')
    with pytest.raises(ConfigError, match="nowhere.toml does not exist"):
        load_rig_config(missing)
    bad = tmp_path / "b.toml"
    bad.write_text("extends = 3\n")
    with pytest.raises(ConfigError, match=r"b\.toml: extends: 3 is not a \.toml file"):
        load_rig_config(bad)


SUBSETS = [
    ("glove and hand only", HAND, ("hand", "haptics")),
    ("wrench feedback only", WRENCH, ("wrench",)),
    (
        "arm and tracker only",
        '[arm]\nhost = "127.0.0.9"\nalignment = "{f}"\n[tracker]\nsource = "scripted"\n',
        ("arm",),
    ),
    ("the hand without its haptics", '[rig]\npaths = ["hand"]\n' + HAND, ("hand",)),
]


@pytest.mark.parametrize(("case", "text", "paths"), SUBSETS, ids=[c[0] for c in SUBSETS])
def test_any_subset_of_the_rig_is_a_config(case, text, paths, ptys, tmp_path):
    al = tmp_path / "al.json"
    al.write_text('{"rotation": [[1,0,0],[0,1,0],[0,0,1]], "translation_m": [0,0,0]}')
    cfg = tmp_path / "rig.toml"
    cfg.write_text(text.replace("{a}", ptys[0]).replace("{b}", ptys[1]).replace("{f}", str(al)))
    assert load_rig_config(cfg).paths == paths
