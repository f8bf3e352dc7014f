#!/usr/bin/env python3
"""Precompile the glove firmware for the ESP32-S3.

Every module of firmware/glovefw/ is compiled with `mpy-cross -march=xtensawin`
into <out>/lib/glovefw/<name>.mpy, and firmware/main.py (the entry point:
config, board, link, App; it must stay source, the board runs main.py by name)
is copied to <out>/main.py. `make firmware-build` and `make deploy` run this;
deploy then copies <out>/lib and <out>/main.py with mpremote.

--native additionally compiles the integer hot path (filters.py, fusion.py)
with `-X emit=native` (Xtensa machine code, roughly twice as fast as
bytecode). It is off by default: native .mpy files cannot run on the unix or
wasm test ports, so that build is not covered by the firmware tests.

usage: build.py [--out build/device] [--mpy-cross PATH] [--native]
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
from pathlib import Path

FIRMWARE = Path(__file__).resolve().parents[1]
PACKAGE = "glovefw"
HOT = ("filters", "fusion")


def find_mpy_cross(explicit: str | None) -> str:
    if explicit:
        return explicit
    cand = Path(sys.executable).with_name("mpy-cross")
    if cand.exists():
        return str(cand)
    found = shutil.which("mpy-cross")
    if not found:
        sys.exit("build.py: mpy-cross not found; run `make firmware-build` (it installs the dev tools into .venv)")
    return found


def build(out: Path, mpy_cross: str, native: bool = False) -> list[Path]:
    lib = out / "lib" / PACKAGE
    if lib.exists():
        shutil.rmtree(lib)  # no stale modules from an older tree
    lib.mkdir(parents=True)
    made = []
    for src in sorted((FIRMWARE / PACKAGE).glob("*.py")):
        dst = lib / (src.stem + ".mpy")
        cmd = [mpy_cross, "-march=xtensawin"]
        if native and src.stem in HOT:
            cmd += ["-X", "emit=native"]
        r = subprocess.run(cmd + ["-o", str(dst), str(src)], capture_output=True, text=True)
        if r.returncode != 0:
            sys.exit(f"build.py: mpy-cross failed on {src}:\n{r.stderr}")
        made.append(dst)
    shutil.copy2(FIRMWARE / "main.py", out / "main.py")
    made.append(out / "main.py")
    return made


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="build/device", help="output directory (default build/device)")
    ap.add_argument("--mpy-cross", help="mpy-cross executable (default: the one next to this Python)")
    ap.add_argument("--native", action="store_true", help="emit native Xtensa code for filters.py and fusion.py")
    args = ap.parse_args(argv)
    made = build(Path(args.out), find_mpy_cross(args.mpy_cross), args.native)
    total = sum(p.stat().st_size for p in made)
    print(f"built {len(made)} files ({total} bytes) into {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
