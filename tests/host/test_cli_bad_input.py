"""Every bad input of issue 9 that goes through the command line: one line naming the option (or the
dotted config key), the value and the allowed range, and the exit code of the convention (2 bad input,
1 a device error). Plus the properties that hold for every option of every command, present and future:
finite numbers only, declared ranges enforced, negative numbers and vectors read as values."""

import errno
import json
import math

import pytest

from glovity.cli import _args as A
from glovity.cli.main import CommandTree, build_parser, main, run

DURATION = "(allowed: > 0 and <= 2592000 s)"

# (argv, config file contents or None, exit code, fragments the one-line error must contain)
BAD_INPUTS = [
    # NaN in vectors (the FT300 twin used to crash on it, the others computed with it)
    (["ft", "monitor", "--orientation-rpy-deg", "nan,0,0"], None, 2, ["--orientation-rpy-deg", "'nan'", "finite"]),
    (["wrench", "run", "--twin", "--orientation-rpy-deg", "180,nan,0"], None, 2, ["--orientation-rpy-deg", "'nan'"]),
    (["wrench", "preview", "--wrench", "nan,0,0,0,0,0"], None, 2, ["--wrench", "component 1", "'nan'", "-300..300"]),
    (["twin", "ft300", "--wrench", "0,0,nan,0,0,0"], None, 2, ["--wrench", "component 3", "'nan'"]),
    (["twin", "ft300", "--wrench", "0,0,0,inf,0,0"], None, 2, ["--wrench", "component 4", "'inf'", "-30..30"]),
    # negative, zero or NaN durations (they used to exit 0 at once)
    (["glove", "monitor", "--twin", "--duration-s", "-1"], None, 2, ["--duration-s", "-1", DURATION]),
    (["hand", "run", "--twin", "--duration-s", "nan"], None, 2, ["--duration-s", "'nan'", DURATION]),
    (["wrench", "run", "--twin", "--duration-s", "0"], None, 2, ["--duration-s", "0 is out of range", DURATION]),
    (["ft", "monitor", "--duration-s", "-inf"], None, 2, ["--duration-s", "'-inf'", DURATION]),
    (["hand", "monitor", "--twin", "--duration-s", "-0.5"], None, 2, ["--duration-s", "-0.5", DURATION]),
    # duties outside 0..1
    (["glove", "haptics-test", "--twin", "--duty", "5"], None, 2, ["--duty", "5 is out of range", "(allowed: 0..1)"]),
    (["glove", "haptics-test", "--twin", "--duty", "-1"], None, 2, ["--duty", "-1 is out of range", "0..1"]),
    # safety switched off by a range
    (["wrench", "calibrate", "--yes", "--half-range-deg", "500"], None, 2, ["--half-range-deg", "500", "1..90 deg"]),
    # tracebacks that were: twin constructors and flags that fill a config
    (["twin", "glove", "--loop-hz", "0"], None, 2, ["--loop-hz", "0 is out of range", "10..200 Hz"]),
    (["twin", "forearm", "--baud", "5"], None, 2, ["--baud", "5 is not allowed", "1000000", "4000000"]),
    (["twin", "ft300", "--serial", "x"], None, 2, ["--serial", "'x'", "ABC-1234"]),
    (["twin", "rh56", "--hand-id", "999"], None, 2, ["--hand-id", "999", "1..254"]),
    (["wrench", "run", "--twin", "--baud", "0"], None, 2, ["--baud", "0 is not allowed", "57600"]),
    (["glove", "haptics-test", "--twin", "--pulse-s", "-1"], None, 2, ["--pulse-s", "-1", "> 0 and <= 10 s"]),
    (["glove", "config", "erm.watchdog_ms", "notjson"], None, 2, ["value", "'notjson'", "not a JSON value"]),
    (["glove", "config", "erm.watchdog_ms", "NaN"], None, 2, ["value", "NaN is not a finite number"]),
    (["hand", "run", "--twin", "--baud", "12345"], None, 2, ["--baud", "12345 is not allowed", "115200"]),
    (["glove", "readdress-imu", "--to", "0x90", "--dry-run"], None, 2, ["--to", "0x90", "0x08..0x77"]),
    (["glove", "calibrate", "--twin", "--glove-id", "../../etc"], None, 2, ["--glove-id", "'../../etc'"]),
    # config files through the CLI: refused before any device is touched
    (["wrench", "run", "--twin", "--config", "{cfg}"], "\xff\xfe not utf-8", 2, ["not UTF-8"]),
    (["hand", "run", "--twin", "--config", "{cfg}"], "[1, 2]", 2, ["top level must be a table"]),
    (["wrench", "preview", "--wrench", "0,0,0,0,0,0", "--config", "{cfg}"], "x" * 3, 2, ["is not valid JSON"]),
    (["wrench", "run", "--twin", "--config", "/no/such/file.json"], None, 2, ["--config", "no such file"]),
]


def _one_line_error(capsys) -> str:
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert "Traceback" not in err
    assert len(lines) == 1, f"expected one line, got:\n{err}"
    return lines[0]


@pytest.mark.parametrize(("argv", "cfg", "code", "fragments"), BAD_INPUTS, ids=[" ".join(c[0]) for c in BAD_INPUTS])
def test_bad_input_is_one_line_naming_the_option_value_and_range(argv, cfg, code, fragments, tmp_path, capsys):
    if cfg is not None:
        path = tmp_path / "config.json"
        path.write_bytes(cfg.encode("latin-1"))
        argv = [str(path) if a == "{cfg}" else a for a in argv]
    assert main(argv) == code
    line = _one_line_error(capsys)
    assert line.startswith("glovity: error: ")
    for frag in fragments:
        assert frag in line, f"{frag!r} not in {line!r}"


# Config values issue 9 names whose bounds belong to the device engineers' config dataclasses
# (`config.bounded`): refused through the CLI with the dotted key, before any device moves.
CONFIG_BOUNDS = [
    (["hand", "run", "--twin", "--duration-s", "0.1"], {"force_threshold_g": -5}, "force_threshold_g"),
    (["wrench", "run", "--twin", "--duration-s", "0.1"], {"path": {"stale_after_s": 1e9}}, "path.stale_after_s"),
    (["wrench", "run", "--twin", "--duration-s", "0.1"], {"forearm": {"ramp_s": 0}}, "forearm.ramp_s"),
]


@pytest.mark.parametrize(("argv", "data", "key"), CONFIG_BOUNDS, ids=[c[2] for c in CONFIG_BOUNDS])
def test_a_config_value_that_switches_safety_off_is_refused_naming_its_dotted_key(argv, data, key, tmp_path, capsys):
    path = tmp_path / "run.json"
    path.write_text(json.dumps(data))
    assert main([*argv, "--config", str(path)]) == 2
    line = _one_line_error(capsys)
    assert key in line and "range" in line


def test_vectors_take_negative_numbers_as_typed(capsys):
    assert main(["wrench", "preview", "--wrench", "-5,0,0,0,0,0", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["wrench_ft"] == [-5.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    assert main(["wrench", "preview", "--wrench", "-1e-3,-.5,0,0,0,-0.25", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["wrench_ft"][:2] == [-0.001, -0.5]


def test_a_negative_positional_value_is_a_value_too():
    args = build_parser().parse_args(["glove", "config", "fusion.bias_gain", "-1e-3"])
    assert args.value == -0.001


def test_options_added_later_by_any_group_take_negative_vectors_too():
    """An `arm` group registered like every group (cli.add) gets the same parsing, with no code of its own."""
    parser = A.GlovityArgumentParser(prog="glovity")
    tree = CommandTree(parser)
    p = tree.add("arm", "move", help="move the arm")
    p.add_argument("--pose", type=A.float_vector(6))
    p.add_argument("--near", type=A.float_vector(6))
    p.add_argument("--speed", type=A.number(0.0, 0.25, "m/s"))
    args = parser.parse_args(["arm", "move", "--pose", "-0.1,0.4,-0.3,0,3.14,0", "--near", "-1,-2,-3,-4,-5,-6"])
    assert args.pose == [-0.1, 0.4, -0.3, 0.0, 3.14, 0.0] and args.near[0] == -1.0
    assert parser.parse_args(["arm", "move", "--speed", "-0"]).speed == 0.0


def test_the_device_vanishing_mid_command_is_one_line_and_exit_1_with_the_traceback_only_under_v(capsys):
    def unplugged(args):
        raise OSError(errno.EIO, "Input/output error")

    assert run(unplugged, None) == 1
    line = _one_line_error(capsys)
    assert "[Errno 5] Input/output error" in line and "cable" in line
    assert run(unplugged, None, verbose=1) == 1
    err = capsys.readouterr().err
    assert "Traceback" in err and err.rstrip().splitlines()[-1].startswith("glovity: error: device I/O failed")


def test_a_calibration_prompt_without_stdin_is_one_line_and_exit_2(monkeypatch, capsys):
    import io

    from glovity.devices.glove.twin import GloveTwin

    monkeypatch.setattr("sys.stdin", io.StringIO(""))  # stdin closed: input() raises EOFError
    with GloveTwin(motion="rest") as twin:  # a glove on a port: the command asks the wearer to hold each pose
        assert main(["glove", "calibrate", "--port", twin.path, "--hold-s", "0.05"]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert err.strip().splitlines()[-1] == (
        "glovity: error: this command waits for an answer at a prompt, but stdin is closed (no terminal): "
        "run it in a terminal, or pass --yes where the command has it"
    )


# -- properties of the whole command tree ----------------------------------------------------------------

VALUE_ACTIONS = ("_StoreAction", "_AppendAction")


def _options():
    """(command, option string, action) for every option that takes a value, in every command."""
    tree = build_parser()._glovity_tree
    for cmd, p in tree.parsers():
        for action in p._actions:
            if type(action).__name__ in VALUE_ACTIONS:
                yield cmd, (action.option_strings or [action.dest])[0], action


OPTIONS = list(_options())


def test_every_option_value_passes_through_a_type_of_the_validation_layer():
    unchecked = [
        f"{cmd} {opt}"
        for cmd, opt, a in OPTIONS
        if not A.is_checked(a.type) and not (a.type is None and a.choices is not None)
    ]
    assert not unchecked, f"options without a cli/_args.py type: {unchecked}"


NUMBERS = [(cmd, opt, a) for cmd, opt, a in OPTIONS if getattr(a.type, "glovity_checked", "") == "number"]


def test_every_numeric_option_declares_a_range_with_an_upper_bound():
    assert len(NUMBERS) > 25
    open_ended = [f"{cmd} {opt}" for cmd, opt, a in NUMBERS if a.type.glovity_range.get("hi") is None]
    assert not open_ended, f"numeric options without an upper bound: {open_ended}"


def _prefix(cmd: str) -> list[str]:
    return cmd.split()


@pytest.mark.parametrize("value", ["nan", "inf", "-inf", "above", "below"])
def test_every_numeric_option_of_every_command_refuses_non_finite_and_out_of_range_values(value, capsys):
    parser = build_parser()
    checked = 0
    for cmd, opt, a in NUMBERS:
        if not opt.startswith("-"):
            continue
        rng = a.type.glovity_range
        if value == "above":
            text = str(rng["hi"] * 2 + 1)
        elif value == "below":
            if rng.get("lo") is None:
                continue
            text = str(rng["lo"] - 1) if not rng.get("lo_open") else str(rng["lo"])
        else:
            text = value
        with pytest.raises(SystemExit) as exc:
            parser.parse_args([*_prefix(cmd), f"{opt}={text}"])
        assert exc.value.code == 2
        line = _one_line_error(capsys)
        assert opt in line and "allowed" in line, line
        checked += 1
    assert checked > 20


def test_a_value_inside_the_range_is_accepted_for_every_numeric_option():
    for cmd, opt, a in NUMBERS:
        rng = a.type.glovity_range
        lo = rng.get("lo")
        v = rng["hi"] if lo is None else (lo + rng["hi"]) / 2
        if rng.get("integer"):
            v = int(math.floor(v))
        got = a.type(str(v))
        assert math.isfinite(got) and got == pytest.approx(v), f"{cmd} {opt}"
