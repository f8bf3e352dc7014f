"""The protocol benchmark is a gate that can fail: its exit code follows its target checks."""

import os
import subprocess
import sys
from pathlib import Path

BENCH = Path(__file__).resolve().parents[1] / "bench" / "bench_protocol.py"


def _run(impossible: bool) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "GLOVITY_BENCH_IMPOSSIBLE"}
    if impossible:
        env["GLOVITY_BENCH_IMPOSSIBLE"] = "1"
    return subprocess.run([sys.executable, str(BENCH), "--quick"], capture_output=True, text=True, timeout=180, env=env)


def test_bench_protocol_quick_exits_non_zero_when_its_targets_cannot_be_met():
    r = _run(impossible=True)
    assert r.returncode == 1, r.stdout + r.stderr
    assert "targets MISSED" in r.stdout


def test_bench_protocol_quick_exits_zero_when_its_targets_are_met():
    r = _run(impossible=False)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "all 6 targets met" in r.stdout and "bytes allocated by 200 send_state" in r.stdout
