"""The host-death guardian (devices/forearm/guardian.py, issue 9): when `glovity wrench run` dies without
closing the forearm (SIGKILL), a separate process turns torque off on every servo within the documented
time; a clean exit dismisses it without touching the bus; and it does not fight a program that took the bus.

Real processes throughout: the forearm twin and the FT300 twin run as `glovity twin ...` processes of their
own, `wrench run` as another, and the test reads the servos back with dynamixel-sdk.
"""

import json
import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

import dynamixel_sdk as dxl
import pytest

from glovity.devices.forearm import guardian, xl330
from glovity.devices.ports import exclusive_port_handler_class

IDS = [1, 2, 3, 4]
SRC = Path(__file__).resolve().parents[2] / "host" / "src"
# The documented bound (devices/forearm/README.md, "Host-death guardian"): torque off on every servo within
# this long after the host died. Measured by tests/bench/bench_forearm_guardian.py.
TORQUE_OFF_WITHIN_S = 1.0


def env():
    return dict(os.environ, PYTHONUNBUFFERED="1", PYTHONPATH=str(SRC))  # the test's own GLOVITY_HOME


def wait_for(cond, timeout_s=10.0, step_s=0.002):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(step_s)
    return cond()


def serve_twin(*argv) -> tuple[subprocess.Popen, dict]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "glovity", "twin", *argv], stdout=subprocess.PIPE, text=True, env=env()
    )
    r, _, _ = select.select([proc.stdout], [], [], 30.0)
    line = proc.stdout.readline() if r else ""
    if not line.startswith("{"):
        proc.kill()
        pytest.fail(f"glovity twin {argv[0]} did not start")
    return proc, json.loads(line)


@pytest.fixture
def rig(tmp_path):
    procs = []
    fa_twin, fa_info = serve_twin("forearm", "--return-delay-time", "0")
    procs.append(fa_twin)
    ft_twin, ft_info = serve_twin("ft300", "--wrench", "6,0,0,0,0,0")
    procs.append(ft_twin)
    yield {
        "forearm": fa_info["port"],
        "ft300": ft_info["port"],
        "forearm_twin": fa_twin,
        "procs": procs,
        "tmp": tmp_path,
    }
    for p in reversed(procs):
        if p.poll() is None:
            try:
                os.kill(p.pid, signal.SIGCONT)  # a twin a test stopped must be able to exit
            except ProcessLookupError:
                pass
            p.send_signal(signal.SIGINT)
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=10)


# The forearm settings for a twin in another process on a loaded host (devices/forearm/README.md): patient
# replies, and a watchdog that one late reply does not trip.
PATIENT = "[forearm]\nrx_timeout_floor_ms = 250\nbus_watchdog_ms = 500\n"


def wrench_run(rig, *extra, forearm_config: str = "") -> subprocess.Popen:
    cfg = Path(rig["tmp"]) / f"run-{len(rig['procs'])}.toml"
    cfg.write_text(PATIENT + forearm_config)
    proc = subprocess.Popen(
        [sys.executable, "-m", "glovity", "wrench", "run", "--ft-port", rig["ft300"], "--forearm-port"]
        + [rig["forearm"], "--json", "--print-hz", "20", "--config", str(cfg), *extra],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env(),
    )
    rig["procs"].append(proc)
    return proc


def wait_until_it_drives_the_servos(proc, timeout_s=30.0) -> dict:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        r, _, _ = select.select([proc.stdout], [], [], 0.2)
        if not r:
            if proc.poll() is not None:
                break
            continue
        line = proc.stdout.readline()
        if line.startswith("{"):
            row = json.loads(line)
            if row.get("command_deg") and max(abs(a - 180.0) for a in row["command_deg"]) > 3.0:
                return row
    pytest.fail(f"wrench run never moved the servos; stderr: {proc.stderr.read() if proc.poll() is not None else ''}")


def state(pid: int) -> str | None:
    """The process's state letter (None: no such process)."""
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError, IndexError):
        return None


def gone(pid: int) -> bool:
    return state(pid) in (None, "Z", "X")  # an orphan nobody reaps stays a zombie: it runs no code


def guardian_of(pid: int) -> int:
    """The guardian process `pid` started (found from /proc, not from the program under test)."""
    found = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as fh:
                ppid = int(fh.read().rsplit(")", 1)[1].split()[1])
            with open(f"/proc/{entry}/cmdline", "rb") as fh:
                cmd = fh.read()
        except (OSError, ValueError, IndexError):
            continue
        if ppid == pid and b"glovity.devices.forearm.guardian" in cmd:
            found.append(int(entry))
    assert len(found) == 1, f"expected one guardian of PID {pid}, found {found}"
    return found[0]


def read_torque(port_handler) -> list[int | None]:
    pk = dxl.PacketHandler(2.0)
    out = []
    for sid in IDS:
        value, res, _err = pk.read1ByteTxRx(port_handler, sid, xl330.ADDR_TORQUE_ENABLE)
        out.append(value if res == dxl.COMM_SUCCESS else None)
    return out


def open_sdk(port: str, exclusive: bool = True):
    ph = (exclusive_port_handler_class(dxl) if exclusive else dxl.PortHandler)(port)
    assert ph.openPort() and ph.setBaudRate(1_000_000)
    return ph


def events_of(pid: int) -> list[dict]:
    return [e for e in guardian.read_log() if e.get("guardian_pid") == pid]


def test_sigkill_of_wrench_run_the_guardian_turns_torque_off_on_every_servo_within_the_documented_time(rig):
    run = wrench_run(rig)
    wait_until_it_drives_the_servos(run)
    gpid = guardian_of(run.pid)
    t_kill = time.monotonic()
    os.kill(run.pid, signal.SIGKILL)
    run.wait(timeout=10)
    # The guardian is gone within the bound: it exits only after it read torque off back (or gave up), so
    # this bound on its exit, taken by this test, bounds the moment torque went off.
    assert wait_for(lambda: gone(gpid), 10.0), "the guardian never finished"
    t_gone = time.monotonic()
    assert t_gone - t_kill <= TORQUE_OFF_WITHIN_S, f"guardian done {t_gone - t_kill:.3f} s after the SIGKILL"
    # What it logged: it saw the death, and read Torque Enable 0 back from every servo.
    (ev,) = events_of(gpid)
    assert ev["event"] == "torque_off" and ev["parent_pid"] == run.pid and ev["port"] == rig["forearm"]
    assert ev["torque_enable"] == {str(i): 0 for i in IDS}
    assert t_kill <= ev["t_parent_died_mono"] <= ev["t_mono"] <= t_gone
    # and said so on stderr (the dead program's stderr, which the guardian inherited)
    err = run.stderr.read()
    assert f"guardian (PID {gpid})" in err and "torque off on every servo" in err, err
    # Read back with the real dynamixel-sdk from here: torque off on every servo.
    ph = open_sdk(rig["forearm"], exclusive=False)
    try:
        assert read_torque(ph) == [0] * 4
    finally:
        ph.closePort()


def test_a_clean_exit_dismisses_the_guardian_which_leaves_the_bus_untouched(rig):
    run = wrench_run(rig, "--duration-s", "60")
    wait_until_it_drives_the_servos(run)
    gpid = guardian_of(run.pid)
    assert state(gpid) not in (None, "Z")  # armed and waiting
    run.send_signal(signal.SIGINT)
    out, err = run.communicate(timeout=30)
    assert run.returncode == 130, err
    # gone when the program is: the run waited for it, while it still held the port
    assert gone(gpid)
    # it never acted: nothing logged, nothing said; the run itself left the servos safe (its summary is a
    # read-back), and the servos say the same to the real SDK
    assert events_of(gpid) == []
    assert "guardian" not in err, err
    (line,) = [row for row in out.splitlines() if row.startswith('{"summary"')]
    assert json.loads(line)["summary"]["readback"]["torque_off"] is True
    ph = open_sdk(rig["forearm"])
    try:
        assert read_torque(ph) == [0] * 4
    finally:
        ph.closePort()


def test_a_guardian_whose_parent_dies_while_another_program_holds_the_port_does_not_fight_it_and_says_so(rig):
    run = wrench_run(rig, forearm_config="reconnect = false\n")  # once lost, the run leaves the port alone
    wait_until_it_drives_the_servos(run)
    gpid = guardian_of(run.pid)
    # The daisy chain goes silent (the twin process stops): the run loses the forearm and closes its port...
    twin = rig["forearm_twin"]
    os.kill(twin.pid, signal.SIGSTOP)
    holder = exclusive_port_handler_class(dxl)(rig["forearm"])
    try:
        assert wait_for(lambda: _try_open(holder), 20.0), "the run never let go of the port"
        # ...and another program (this test) takes the bus and drives the servos: torque on.
        os.kill(twin.pid, signal.SIGCONT)
        assert holder.setBaudRate(1_000_000)
        pk = dxl.PacketHandler(2.0)
        for sid in IDS:  # (the resumed twin first works through what the run sent while it was stopped)
            assert wait_for(lambda s=sid: _write_ok(pk, holder, s, xl330.ADDR_BUS_WATCHDOG, 0), 10.0)
            assert wait_for(lambda s=sid: _write_ok(pk, holder, s, xl330.ADDR_TORQUE_ENABLE, 1), 10.0)
        assert read_torque(holder) == [1] * 4
        os.kill(run.pid, signal.SIGKILL)
        run.wait(timeout=10)
        assert wait_for(lambda: gone(gpid), 10.0), "the guardian never finished"
        (ev,) = events_of(gpid)
        assert ev["event"] == "bus_taken"
        assert [h["pid"] for h in ev["holders"]] == [os.getpid()]
        assert f"held by PID {os.getpid()}" in ev["message"] and "nothing was written" in ev["message"]
        err = run.stderr.read()
        assert f"guardian (PID {gpid})" in err and "someone else has the bus" in err, err
        # It wrote nothing: the servos are still as the holder left them.
        assert read_torque(holder) == [1] * 4
        for sid in IDS:
            pk.write1ByteTxRx(holder, sid, xl330.ADDR_TORQUE_ENABLE, 0)
        assert read_torque(holder) == [0] * 4
    finally:
        holder.closePort()


def _write_ok(pk, ph, sid, address, value) -> bool:
    res, err = pk.write1ByteTxRx(ph, sid, address, value)
    return res == dxl.COMM_SUCCESS and err == 0


def _try_open(ph) -> bool:
    from glovity.errors import DeviceBusy

    try:
        return bool(ph.openPort())
    except DeviceBusy:
        return False
