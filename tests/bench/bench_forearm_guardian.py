"""Benchmark: SIGKILL of `glovity wrench run` -> torque off on every servo, by the host-death guardian.

The forearm and FT300 twins run as `glovity twin ...` processes of their own, `wrench run` as another. Each
run drives the servos, is SIGKILLed, and the guardian it started (found from /proc) turns torque off. Per run:
- kill -> death seen: when the guardian noticed (its log's `t_parent_died_mono`; time.monotonic is
  system-wide on Linux, so its clock and ours agree),
- kill -> torque off confirmed: the guardian's log line, written after it read Torque Enable 0 back,
- kill -> guardian gone: taken by this script (the guardian exits only after its read-back), the bound the
  test asserts (tests/host/test_forearm_guardian.py).
After each run the servos are read back here with dynamixel-sdk. Half the runs (`--busy`) keep one core
busy with a spinning process, as `make test` runs on CI.

Targets (exit 1 on a miss): torque off read back on every servo after every run; kill -> guardian gone
<= 1000 ms in every run (the bound documented in devices/forearm/README.md).

Usage: .venv/bin/python tests/bench/bench_forearm_guardian.py [--runs 10]
"""

from __future__ import annotations

import argparse
import json
import os
import select
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
SRC = REPO / "host" / "src"
sys.path.insert(0, str(SRC))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import dynamixel_sdk as dxl  # noqa: E402
from targets import Report  # noqa: E402

from glovity.devices.forearm import guardian, xl330  # noqa: E402

IDS = [1, 2, 3, 4]
BOUND_MS = 1000.0


def env():
    return dict(os.environ, PYTHONUNBUFFERED="1", PYTHONPATH=str(SRC))


def serve_twin(*argv):
    proc = subprocess.Popen(
        [sys.executable, "-m", "glovity", "twin", *argv], stdout=subprocess.PIPE, text=True, env=env()
    )
    line = proc.stdout.readline()
    return proc, json.loads(line)["port"]


def stop(proc):
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def proc_state(pid):
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return None


def guardian_of(pid):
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
            return int(entry)
    return None


def one_run(ft_port, fa_port):
    run = subprocess.Popen(
        [sys.executable, "-m", "glovity", "wrench", "run", "--ft-port", ft_port, "--forearm-port", fa_port]
        + ["--json", "--print-hz", "20"],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
        env=env(),
    )
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        r, _, _ = select.select([run.stdout], [], [], 0.2)
        if r:
            line = run.stdout.readline()
            if line.startswith("{") and max(abs(a - 180.0) for a in json.loads(line).get("command_deg") or [180]) > 3:
                break
    gpid = guardian_of(run.pid)
    if gpid is None:
        run.kill()
        run.wait()
        return {"event": "no guardian found", "seen_ms": None, "off_ms": None, "gone_ms": None, "torque": None}
    t_kill = time.monotonic()
    os.kill(run.pid, signal.SIGKILL)
    run.wait()
    while proc_state(gpid) not in (None, "Z", "X") and time.monotonic() < t_kill + 10:
        time.sleep(0.001)
    t_gone = time.monotonic()
    evs = [e for e in guardian.read_log() if e.get("guardian_pid") == gpid]
    ev = evs[0] if evs else {"event": f"nothing logged by guardian {gpid}"}
    ph = dxl.PortHandler(fa_port)
    ph.openPort()
    ph.setBaudRate(1_000_000)
    pk = dxl.PacketHandler(2.0)
    torque = [pk.read1ByteTxRx(ph, sid, xl330.ADDR_TORQUE_ENABLE)[0] for sid in IDS]
    ph.closePort()
    return {
        "event": ev["event"],
        "seen_ms": (ev["t_parent_died_mono"] - t_kill) * 1000 if "t_parent_died_mono" in ev else None,
        "off_ms": (ev["t_mono"] - t_kill) * 1000 if ev["event"] == "torque_off" else None,
        "gone_ms": (t_gone - t_kill) * 1000,
        "torque": torque,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=10)
    args = ap.parse_args()
    os.environ["GLOVITY_HOME"] = tempfile.mkdtemp(prefix="glovity-bench-guardian-")
    fa, fa_port = serve_twin("forearm", "--return-delay-time", "0")
    ft, ft_port = serve_twin("ft300", "--wrench", "6,0,0,0,0,0")
    rep = Report("forearm host-death guardian (SIGKILL of wrench run)")
    rows = {False: [], True: []}
    try:
        for k in range(args.runs):
            busy = k % 2 == 1
            spinner = subprocess.Popen([sys.executable, "-c", "while True: pass"]) if busy else None
            try:
                row = one_run(ft_port, fa_port)
            finally:
                if spinner is not None:
                    spinner.kill()
                    spinner.wait()
            rows[busy].append(row)
            ms = {k2: "-" if row[k2] is None else f"{row[k2]:.1f}" for k2 in ("seen_ms", "off_ms", "gone_ms")}
            print(
                f"run {k + 1}{' (one core busy)' if busy else ''}: {row['event']}, death seen {ms['seen_ms']} ms, "
                f"torque off confirmed {ms['off_ms']} ms, guardian gone {ms['gone_ms']} ms after the kill; "
                f"Torque Enable read back {row['torque']}",
                flush=True,
            )
    finally:
        stop(ft)
        stop(fa)
    every = rows[False] + rows[True]
    for busy, label in ((False, "idle"), (True, "one core busy")):
        rs = rows[busy]
        if not rs:
            continue
        for key, what in (("seen_ms", "death seen"), ("off_ms", "torque off confirmed"), ("gone_ms", "gone")):
            vals = sorted(r[key] for r in rs if r[key] is not None)
            if not vals:
                continue
            rep.figure(f"{label}: kill -> {what}, median", vals[len(vals) // 2], "ms")
            rep.figure(f"{label}: kill -> {what}, max", vals[-1], "ms")
    rep.check(
        "runs with torque off on every servo (read back)", sum(r["torque"] == [0] * 4 for r in every), "==", len(every)
    )
    gone = [r["gone_ms"] for r in every]
    rep.check("kill -> guardian gone, worst run", None if None in gone else max(gone), "<=", BOUND_MS, "ms")
    return rep.finish()


if __name__ == "__main__":
    sys.exit(main())
