"""`make demo` on real processes: SIGTERM, a twin that dies, and the process that started the twins killed."""

import json
import os
import signal
import subprocess
import sys
import time

DEMO = [sys.executable, "-m", "glovity.demo", "--duration-s", "120", "--json", "--print-hz", "10"]


def _start():
    return subprocess.Popen(DEMO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=dict(os.environ))


def _first_row(proc, timeout_s: float = 60.0) -> dict:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        if line.startswith("{"):
            return json.loads(line)
    proc.kill()
    raise AssertionError(f"the demo printed no status; stderr:\n{proc.stderr.read()}")


def _gone(pid: int, timeout_s: float = 15.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return True
        time.sleep(0.05)
    return False


def test_sigterm_stops_the_demo_like_ctrl_c_reads_the_devices_back_and_stops_every_twin():
    proc = _start()
    pids = [t["pid"] for t in _first_row(proc)["twins"].values()]
    assert len(pids) == 3
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "Traceback" not in err
    assert "applied duty 0.00 0.00 0.00 0.00 0.00 (glove STATE)" in out
    assert "Torque Enable 0 0 0 0;" in out
    assert all(_gone(pid) for pid in pids)


def test_a_twin_that_dies_makes_the_demo_exit_1_and_say_which():
    proc = _start()
    twins = _first_row(proc)["twins"]
    os.kill(twins["rh56"]["pid"], signal.SIGKILL)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 1
    assert f"glovity demo: FAILED: twin rh56 (pid {twins['rh56']['pid']}) exited with code -9" in err
    assert "Torque Enable 0 0 0 0;" in out  # the rest of the rig was still left safe, and read back
    assert all(_gone(t["pid"]) for t in twins.values())


def test_a_twin_the_rig_started_does_not_outlive_its_killed_parent():
    """SIGKILL leaves no cleanup to run: the kernel sends each twin SIGTERM when its parent dies."""
    code = (
        "from glovity.runtime.rig import start_twin_process; import time; "
        "tp = start_twin_process('rh56'); print(tp.pid, flush=True); time.sleep(120)"
    )
    parent = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    twin_pid = int(parent.stdout.readline())
    parent.kill()
    parent.wait(timeout=30)
    assert _gone(twin_pid)
