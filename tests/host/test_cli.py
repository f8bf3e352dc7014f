"""The CLI framework: discovery, help text, errors, optional-package hints."""

import subprocess
import sys

import pytest

from glovity.cli.main import build_parser, main
from glovity.errors import require_package


def _commands():
    parser = build_parser()
    tree = parser._glovity_tree
    return [(*cmd.split(" ", 1), p) if " " in cmd else (cmd, "", p) for cmd, p in tree.parsers()]


def test_every_command_has_help_and_a_handler():
    cmds = _commands()
    assert ("glove", "monitor") in [(n, v) for n, v, _ in cmds] and ("ports", "") in [(n, v) for n, v, _ in cmds]
    for noun, verb, p in cmds:
        assert p.description and len(p.description) > 10, f"{noun} {verb} needs a description"
        assert p.get_default("func") is not None, f"{noun} {verb} has no handler"


def test_noun_without_verb_prints_help_and_returns_2(capsys):
    assert main(["glove"]) == 2
    assert "monitor" in capsys.readouterr().out


def test_console_script_help_runs():
    r = subprocess.run([sys.executable, "-m", "glovity", "--help"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "twin" in r.stdout


def test_device_errors_become_one_line_messages_and_exit_1(capsys, monkeypatch):
    import serial.tools.list_ports as lp

    monkeypatch.setattr(lp, "comports", lambda: [])
    assert main(["glove", "monitor", "--duration-s", "0.1"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("glovity: error: no glove found") and "--port" in err


def test_missing_optional_sdk_names_the_extra_to_install():
    with pytest.raises(ImportError, match=r"pip install 'glovity\[ur\]'"):
        require_package("definitely_not_installed_rtde", "ur", "The UR5e driver")
