"""One convention across commands (issue 10): exit codes, -v anywhere, Ctrl-C and SIGTERM exit 130 with the
devices left safe, no traceback without -v, `--yes`, `--dry-run` changes nothing, one name for the display
rate, ANSI only on a terminal, each warning once, preview takes the run file. (The self-test's exit code is
pinned in test_glove_cli.py.)"""

import json
import logging
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from glovity.cli.main import build_parser, main, run, setup_logging, verbosity
from glovity.errors import ConfigError, DeviceError

REPO = Path(__file__).resolve().parents[2]
GLOVITY = [sys.executable, "-m", "glovity"]


def _tree():
    return build_parser()._glovity_tree.parsers()


def _option_strings(p) -> set[str]:
    return {s for a in p._actions for s in a.option_strings if a.help != "==SUPPRESS=="}


# -- exit codes and error lines ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("exc", "code", "fragment"),
    [
        (ConfigError("forearm.baud: 5 is out of range"), 2, "glovity: error: forearm.baud: 5 is out of range"),
        (DeviceError("RH56 on /dev/ttyUSB2: no reply; check the 24 V supply"), 1, "RH56 on /dev/ttyUSB2: no reply"),
        (EOFError(), 2, "stdin is closed"),
        (KeyboardInterrupt(), 130, None),
        (ZeroDivisionError("division by zero"), 1, "internal error: ZeroDivisionError: division by zero"),
    ],
)
def test_each_expected_error_is_one_line_with_the_exit_code_of_the_convention(exc, code, fragment, capsys):
    def command(args):
        raise exc

    assert run(command, None) == code
    err = capsys.readouterr().err
    assert "Traceback" not in err
    if fragment is None:
        assert err == ""
    else:
        assert len(err.strip().splitlines()) == 1 and fragment in err
    assert run(command, None, verbose=1) == code
    if fragment is not None:
        assert "Traceback" in capsys.readouterr().err  # -v shows where it came from


def test_v_is_accepted_before_and_after_the_noun_and_the_verb(capsys):
    parser = build_parser()
    w = ["--wrench", "0,5,0,0,0,0", "--json"]
    assert verbosity(parser.parse_args(["-v", "wrench", "preview", *w])) == 1
    assert verbosity(parser.parse_args(["wrench", "-v", "preview", *w])) == 1
    assert verbosity(parser.parse_args(["wrench", "preview", *w, "-vv"])) == 2
    assert verbosity(parser.parse_args(["-v", "wrench", "-v", "preview", "-v", *w])) == 3
    assert main(["wrench", "preview", "-v", *w]) == 0
    assert json.loads(capsys.readouterr().out)["servo_deg"]
    assert verbosity(parser.parse_args(["ports", "-v"])) == 1


def test_a_repeated_warning_is_printed_once(capsys):
    setup_logging(0)
    lg = logging.getLogger("glovity.test")
    for _ in range(50):
        lg.warning("could not send haptics to the glove: %s", "port gone")
    lg.warning("another one")
    run(lambda args: 0, None)
    err = capsys.readouterr().err.splitlines()
    assert err.count("glovity: warning: could not send haptics to the glove: port gone") == 1
    assert "glovity: warning: another one" in err
    assert any("49 repeated log messages not shown" in line for line in err)


def test_a_second_signal_while_unwinding_is_ignored_and_a_third_forces(capsys):
    from glovity.runtime.signals import stop_on_signals

    seen = []
    with stop_on_signals():
        try:
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(1.0)
        except KeyboardInterrupt:
            seen.append("first")
            os.kill(os.getpid(), signal.SIGINT)  # an impatient second Ctrl-C during the safe shutdown
            time.sleep(0.05)
            seen.append("cleanup finished")
            try:
                os.kill(os.getpid(), signal.SIGINT)
                time.sleep(1.0)
            except KeyboardInterrupt:
                seen.append("forced")
    assert seen == ["first", "cleanup finished", "forced"]
    assert "leaving the devices safe first" in capsys.readouterr().err


# -- signals and pipes on real processes ---------------------------------------------------------------------


def _spawn(*argv) -> subprocess.Popen:
    return subprocess.Popen(
        [*GLOVITY, *argv], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=dict(os.environ)
    )


def _wait_line(proc, pred, timeout_s: float = 30.0) -> str:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        if pred(line):
            return line
    proc.kill()
    raise AssertionError(f"no expected line; stderr: {proc.stderr.read()}")


def test_json_into_a_pipe_that_closes_exits_quietly_without_a_traceback():
    proc = _spawn("glove", "monitor", "--twin", "--json")
    _wait_line(proc, lambda s: s.startswith("{"))
    proc.stdout.close()  # `| head -1` has what it wanted and goes away
    rc = proc.wait(timeout=30)
    err = proc.stderr.read()
    assert rc == 0 and "Traceback" not in err and "BrokenPipe" not in err and "Exception ignored" not in err, err


@pytest.mark.parametrize(
    ("argv", "ready", "sig"),
    [
        (["glove", "haptics-test", "--twin", "--pulse-s", "10"], "ERM thumb", signal.SIGTERM),
        (["hand", "run", "--twin", "--json"], '{"command"', signal.SIGTERM),
        (["hand", "monitor", "--twin", "--json"], '{"t_s"', signal.SIGINT),
    ],
    ids=["haptics-test SIGTERM", "hand run SIGTERM", "hand monitor Ctrl-C"],
)
def test_sigterm_and_ctrl_c_exit_130_after_a_clean_stop(argv, ready, sig):
    proc = _spawn(*argv)
    _wait_line(proc, lambda s: s.startswith(ready))
    proc.send_signal(sig)
    rc = proc.wait(timeout=30)
    err = proc.stderr.read()
    assert rc == 130, err
    assert "Traceback" not in err


# -- one spelling per idea --------------------------------------------------------------------------------------


def test_one_flag_for_non_interactive_use():
    for cmd, p in _tree():
        opts = _option_strings(p)
        assert not opts & {"--no-prompt", "--non-interactive", "--noninteractive", "--batch", "--assume-yes"}, cmd
    prompting = {"glove calibrate", "glove calibrate-hall", "wrench calibrate"}
    for cmd, p in _tree():
        if cmd in prompting:
            assert "--yes" in _option_strings(p), cmd


def test_one_name_for_the_display_rate_and_every_live_command_has_it():
    live = 0
    for cmd, p in _tree():
        opts = _option_strings(p)
        assert not opts & {"--period-s", "--refresh-s", "--refresh-hz", "--rate-hz", "--display-hz", "--hz"}, cmd
        if "--duration-s" in opts:
            assert "--print-hz" in opts, cmd
            live += 1
    assert live >= 5


def test_every_dry_run_is_described_as_changing_nothing():
    found = 0
    for cmd, p in _tree():
        for a in p._actions:
            if "--dry-run" in a.option_strings:
                assert a.help.startswith("change nothing"), f"{cmd}: {a.help}"
                found += 1
    assert found >= 4


def test_glove_calibrate_dry_run_saves_nothing(monkeypatch, capsys):
    from glovity.cli import glove
    from glovity.paths.retarget import RetargetCalibration

    captured = []

    def capture(link, glove_id, hold_s, before_step, **kw):  # the five poses: not what this test is about
        captured.append(glove_id)
        return RetargetCalibration(glove_id=glove_id)

    monkeypatch.setattr(glove, "run_calibration", capture)
    home = Path(os.environ["GLOVITY_HOME"])
    argv = ["glove", "calibrate", "--twin", "--yes", "--wait-s", "0", "--hold-s", "0.05"]
    assert main([*argv, "--dry-run"]) == 0
    assert json.loads(capsys.readouterr().out)["glove_id"] == captured[0]
    assert not home.exists() or not any(p.is_file() for p in home.rglob("*"))
    assert main(argv) == 0  # without --dry-run the same run saves
    assert "saved to" in capsys.readouterr().err and any(p.is_file() for p in home.rglob("*"))


def test_setup_servo_dry_run_writes_nothing_to_the_servo(capsys):
    from glovity.devices.forearm.twin import ForearmTwin

    with ForearmTwin(servo_ids=[1], baud=57600) as twin:
        before = bytes(twin.servos[1].table)
        argv = ["wrench", "setup-servo", "--id", "3", "--dry-run", "--port", twin.path]
        assert main([*argv, "--scan-bauds", "57600", "--scan-ids", "1", "--rx-timeout-ms", "500"]) == 0
        after = bytes(twin.servos[1].table)
    assert "dry run: nothing written" in capsys.readouterr().out
    eeprom = 64  # ID, baud, limits, modes: everything setup-servo could change lives below Torque Enable
    assert after[:eeprom] == before[:eeprom]


def test_live_views_into_a_pipe_have_no_screen_control_and_each_warning_once(capsys):
    assert main(["wrench", "run", "--twin", "--duration-s", "0.6", "--print-hz", "10"]) == 0
    out, err = capsys.readouterr()
    assert "\x1b" not in out and "rate" in out
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == len(set(lines)), err


def test_wrench_preview_takes_every_file_wrench_run_takes(tmp_path, capsys):
    run_file = tmp_path / "run.json"
    run_file.write_text(
        json.dumps(
            {
                "kappa_fy_deg_per_n": 2.0,
                "weighting": "none",
                "forearm": {"ramp_s": 0.5},
                "path": {"stale_after_s": 0.05},
            }
        )
    )
    assert main(["wrench", "preview", "--wrench", "0,5,0,0,0,0", "--config", str(run_file), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["servo_deg"][0] == pytest.approx(190.0)


def test_make_firmware_check_points_at_a_readme_section_that_exists():
    text = (REPO / "Makefile").read_text()
    recipe = text[text.index("firmware-check:") :].split("\n\n")[0]
    m = re.search(r"see ([\w/.-]+\.md), section '([^']+)'", recipe)
    assert m, recipe
    doc = (REPO / m.group(1)).read_text()
    headings = [ln.lstrip("#").strip() for ln in doc.splitlines() if ln.startswith("#")]
    assert any(h.startswith(m.group(2)) for h in headings), (m.group(2), headings)
