"""`glovity teleop` as a real process on the world twin: SIGTERM stops it like Ctrl-C and every device is
read back safe; a twin process that dies ends the run with exit 1 naming it; the twin process never
outlives the process that started it (SIGKILL included)."""

import json
import os
import signal
import subprocess
import sys
import time

import pytest

# The world twin hosting the glove, RH56, FT300 and forearm (no arm, no operator): the lightest rig with
# every read-back.
LEAN = """
[rig]
name = "lean twin rig"
[twin]
kind = "world"
operator = "none"
[glove]
port = "twin"
[hand]
port = "twin"
[ft300]
port = "twin"
tare = "none"
[forearm]
port = "twin"
device_id = "twin"
rx_timeout_floor_ms = 250
bus_watchdog_ms = 500
"""


@pytest.fixture
def lean(tmp_path):
    p = tmp_path / "lean.toml"
    p.write_text(LEAN)
    return p


def _start(config) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "glovity", "teleop", "--config", str(config), "--json", "--print-hz", "5"]
    return subprocess.Popen([*cmd, "--duration-s", "120"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _first_status(proc, timeout_s: float = 90.0) -> dict:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        if line.startswith("{"):
            st = json.loads(line)
            if st["paths"].get("wrench", {}).get("outputs"):  # the rig is up and commanding
                return st
    proc.kill()
    raise AssertionError(f"teleop printed no status; stderr:\n{proc.stderr.read()}")


def _gone(pid: int, timeout_s: float = 20.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return True
        time.sleep(0.05)
    return False


@pytest.mark.slow
def test_sigterm_stops_teleop_like_ctrl_c_reads_every_device_back_safe_and_stops_the_twin(lean):
    proc = _start(lean)
    st = _first_status(proc)
    twin_pid = st["twin"]["pid"]
    assert st["schema"] == "glovity.teleop.status/1" and set(st["paths"]) == {"hand", "haptics", "wrench"}
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "Traceback" not in err
    assert "applied duty 0.00 0.00 0.00 0.00 0.00 (glove STATE)" in err  # read back from the glove
    assert "Torque Enable 0 0 0 0;" in err and "at neutral" in err  # read back from every servo
    assert "result   ok" in err
    assert _gone(twin_pid)


@pytest.mark.slow
def test_a_twin_that_dies_ends_the_run_with_exit_1_naming_it(lean):
    proc = _start(lean)
    twin_pid = _first_status(proc)["twin"]["pid"]
    os.kill(twin_pid, signal.SIGKILL)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 1
    assert f"twin world (pid {twin_pid}) exited with code -9" in err
    assert "Traceback" not in err
    # every device went with it: nothing can be confirmed safe, and the summary says so (never "left safe")
    assert "NOT confirmed" in err or "not confirmed" in err


def test_a_twin_the_runtime_started_does_not_outlive_its_killed_parent():
    """SIGKILL leaves no cleanup to run: the kernel sends the twin SIGTERM when its parent dies."""
    code = (
        "from glovity.runtime.twins import start_twin_process; import time; "
        "tp = start_twin_process('rh56'); print(tp.pid, flush=True); time.sleep(120)"
    )
    parent = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    twin_pid = int(parent.stdout.readline())
    parent.kill()
    parent.wait(timeout=30)
    assert _gone(twin_pid)
