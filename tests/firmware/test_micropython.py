"""Run every firmware test script (tests/firmware/mp/test_*.py) on CPython,
the MicroPython unix port and the 32-bit WebAssembly port.

On the MicroPython ports the firmware is the mpy-cross -march=xtensawin
output, i.e. the bytes `make deploy` puts on the glove.
"""

import re
import sys
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import run_mp  # noqa: E402

SCRIPTS = sorted((HERE / "mp").glob("test_*.py"))
INTERPS = ["cpython", "unix", "wasm"]


@pytest.mark.micropython
@pytest.mark.parametrize("interp", INTERPS)
@pytest.mark.parametrize("script", SCRIPTS, ids=[s.stem for s in SCRIPTS])
def test_firmware_script(script, interp, compiled_lib):
    res = run_mp.run(script, interp, timeout_s=240, lib=None if interp == "cpython" else compiled_lib)
    out = res.stdout + res.stderr
    m = re.search(r"(\d+) passed, (\d+) failed", res.stdout)
    assert m, f"no result line from {interp}:\n{out}"
    assert int(m.group(2)) == 0 and res.returncode == 0, f"{script.name} on {interp}:\n{out}"
    assert int(m.group(1)) > 0, f"{script.name} ran no test on {interp}"


def test_every_firmware_file_compiles_for_the_esp32(tmp_path):
    """mpy-cross -march=xtensawin accepts every firmware source file."""
    import subprocess

    files = sorted((run_mp.FIRMWARE).rglob("*.py"))
    assert files
    bad = []
    for f in files:
        r = subprocess.run(
            [run_mp.tool("mpy-cross"), "-march=xtensawin", "-o", str(tmp_path / "x.mpy"), str(f)],
            capture_output=True,
            text=True,
        )
        if r.returncode:
            bad.append(f"{f}: {r.stderr.strip()}")
    assert not bad, "\n".join(bad)
