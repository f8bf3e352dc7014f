"""Is headless OpenGL rendering available for the MuJoCo camera? `make` runs this.

    python -m glovity.record.gl            check; exit 1 naming the missing packages
    python -m glovity.record.gl --install  as root on Debian: apt-get install what is missing, then check

The check renders a small scene in a subprocess (MuJoCo reads MUJOCO_GL at import) with
EGL and, failing that, OSMesa, and requires a frame that is not one flat colour.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys

from glovity.record.cameras import GL_PACKAGES

OSMESA_PACKAGES = "libosmesa6"

_PROBE = r"""
import mujoco
xml = '''<mujoco><worldbody><light pos="0 0 2"/><geom type="plane" size="1 1 .1" rgba=".9 .9 .9 1"/>
<geom type="box" pos="0 0 .1" size=".1 .1 .1" rgba="1 0 0 1"/>
<camera name="c" pos="0 -.8 .5" xyaxes="1 0 0 0 .5 1"/></worldbody></mujoco>'''
m = mujoco.MjModel.from_xml_string(xml)
d = mujoco.MjData(m)
mujoco.mj_forward(m, d)
r = mujoco.Renderer(m, 48, 64)
r.update_scene(d, camera="c")
img = r.render()
assert img.shape == (48, 64, 3), img.shape
assert int(img.max()) != int(img.min()), "blank frame"
print("ok", int(img.min()), int(img.max()))
"""


def probe(backend: str, timeout_s: float = 60.0) -> tuple[bool, str]:
    env = dict(os.environ, MUJOCO_GL=backend)
    env.pop("PYOPENGL_PLATFORM", None)
    try:
        p = subprocess.run(
            [sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True, timeout=timeout_s, check=False
        )
    except subprocess.TimeoutExpired:
        return False, f"{backend}: the probe render did not finish in {timeout_s:g} s"
    if p.returncode == 0:
        return True, f"{backend}: {p.stdout.strip()}"
    lines = [ln for ln in (p.stderr or p.stdout).strip().splitlines() if ln.strip()]
    return False, f"{backend}: {lines[-1] if lines else f'exit {p.returncode}'}"


def _apt_install(packages: str) -> bool:
    if os.geteuid() != 0 or shutil.which("apt-get") is None:
        return False
    print(f"installing {packages} (headless rendering for the MuJoCo camera)", flush=True)
    env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
    ok = subprocess.run(["apt-get", "install", "-y", "-qq", *packages.split()], env=env, check=False).returncode == 0
    if not ok:
        subprocess.run(["apt-get", "update", "-qq"], env=env, check=False)
        ok = (
            subprocess.run(["apt-get", "install", "-y", "-qq", *packages.split()], env=env, check=False).returncode == 0
        )
    return ok


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m glovity.record.gl", description=__doc__.splitlines()[0])
    ap.add_argument("--install", action="store_true", help="apt-get install what is missing (root, Debian)")
    args = ap.parse_args(argv)
    wanted = os.environ.get("MUJOCO_GL", "egl") or "egl"
    ok, detail = probe(wanted)
    if ok:
        print(f"headless rendering works ({detail})")
        return 0
    if args.install and wanted == "egl" and _apt_install(GL_PACKAGES):
        ok, detail = probe("egl")
        if ok:
            print(f"headless rendering works after installing {GL_PACKAGES} ({detail})")
            return 0
    print(
        f"error: headless rendering for the MuJoCo camera does not work ({detail}).\n"
        f"  EGL:    sudo apt-get install {GL_PACKAGES}\n"
        f"  OSMesa: sudo apt-get install {OSMESA_PACKAGES}, then export MUJOCO_GL=osmesa\n"
        "  then run `make test` again (this check: python -m glovity.record.gl)",
        file=sys.stderr,
    )
    return 1


if __name__ == "__main__":
    raise SystemExit(main())
