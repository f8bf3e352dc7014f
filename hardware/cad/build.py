#!/usr/bin/env python3
"""Regenerate every printed part's STL and the manifest from the parametric CAD.

    python hardware/cad/build.py --out hardware/stl         # all parts (what `make stl` runs)
    python hardware/cad/build.py --out /tmp/stl --only horn_pad

Needs build123d (the `cad` extra of host/pyproject.toml; `make stl` installs
it). Writes binary STLs and hardware/cad/manifest.json: material, quantity,
print settings, parameters, the components each part holds and every
pocket's clearance and frame. The output is deterministic, so re-running the
build on unchanged sources changes no file.
"""

from __future__ import annotations

import argparse
import hashlib
import inspect
import json
import logging
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
HARDWARE = HERE.parent
sys.path.insert(0, str(HERE))

log = logging.getLogger("hardware.cad.build")

BED_MM = (220.0, 220.0, 250.0)
ANGULAR_TOLERANCE_RAD = 0.2
PRINT_PROFILES = {
    "PLA": {
        "layer_height_mm": 0.2,
        "nozzle_mm": 0.4,
        "walls": 3,
        "top_bottom_layers": 4,
        "infill_percent": 25,
        "infill_pattern": "gyroid",
        "nozzle_c": 210,
        "bed_c": 60,
        "supports": "none",
    },
    "TPU": {
        "layer_height_mm": 0.2,
        "nozzle_mm": 0.4,
        "walls": 3,
        "top_bottom_layers": 4,
        "infill_percent": 100,
        "infill_pattern": "rectilinear",
        "nozzle_c": 225,
        "bed_c": 50,
        "speed_mm_s": 20,
        "material_note": "TPU 95A",
        "supports": "none",
    },
}


SOURCES = ("components.py", "parts.py", "build.py")


def source_digest(folder: Path = HERE) -> str:
    """sha256 over the CAD sources, so a test can tell when the STLs are older than the code."""
    h = hashlib.sha256()
    for name in SOURCES:
        h.update(name.encode() + b"\0" + (folder / name).read_bytes().replace(b"\r\n", b"\n") + b"\0")
    return h.hexdigest()


def _params(fn) -> dict:
    return {
        k: v.default for k, v in inspect.signature(fn).parameters.items() if v.default is not inspect.Parameter.empty
    }


def build(out: Path, manifest_path: Path, only: list[str] | None = None) -> dict:
    try:
        from build123d import export_stl
    except ImportError as exc:
        raise SystemExit(
            "error: build123d is not installed; run `make stl` (installs the `cad` extra: pip install -e 'host[cad]')"
        ) from exc
    import components
    import parts

    out.mkdir(parents=True, exist_ok=True)
    entries = []
    for name, (fn, subsystem, material, qty, holds, notes) in parts.PARTS.items():
        t0 = time.monotonic()
        solid, pockets = fn()
        if not solid.is_valid:
            raise SystemExit(f"error: part {name} is not a valid solid; check its parameters")
        bb = solid.bounding_box()
        stl = out / f"{name}.stl"
        if only is None or name in only:
            if not export_stl(
                solid, str(stl), tolerance=parts.STL_TOLERANCE_MM, angular_tolerance=ANGULAR_TOLERANCE_RAD
            ):
                raise SystemExit(f"error: STL export of {name} to {stl} failed")
            log.info("%s: %.1f s, %d bytes", name, time.monotonic() - t0, stl.stat().st_size)
        try:
            rel = stl.resolve().relative_to(HARDWARE).as_posix()
        except ValueError:
            rel = str(stl)
        entries.append(
            {
                "name": name,
                "file": rel,
                "subsystem": subsystem,
                "material": material,
                "qty": qty,
                "holds": holds,
                "print": {"profile": material, "orientation": notes},
                "volume_mm3": round(solid.volume, 1),
                "bbox_mm": [round(v, 3) for v in (bb.min.X, bb.min.Y, bb.min.Z, bb.max.X, bb.max.Y, bb.max.Z)],
                "parameters": _params(fn),
                "pockets": [p.spec() for p in pockets],
            }
        )
    manifest = {
        "generator": "hardware/cad/build.py (build123d); do not edit by hand, run `make stl`",
        "source_sha256": source_digest(),
        "units": "mm",
        "frame": "z up, z = 0 is the print bed; parts are modelled in print orientation",
        "bed_mm": list(BED_MM),
        "stl_tolerance_mm": parts.STL_TOLERANCE_MM,
        "stl_angular_tolerance_rad": ANGULAR_TOLERANCE_RAD,
        "print_profiles": PRINT_PROFILES,
        "components": {k: c.as_dict() for k, c in components.ALL.items()},
        "parts": entries,
    }
    manifest_path.write_text(json.dumps(manifest, indent=1) + "\n", encoding="utf-8")
    return manifest


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=HARDWARE / "stl", help="STL output folder")
    ap.add_argument("--manifest", type=Path, default=HERE / "manifest.json")
    ap.add_argument("--only", nargs="*", help="export only these parts (the manifest lists all)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    m = build(args.out, args.manifest, args.only)
    print(f"{len(m['parts'])} parts -> {args.out}, manifest {args.manifest}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
