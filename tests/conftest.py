"""Shared test setup: repo paths, an isolated GLOVITY_HOME, hypothesis profiles."""

import os
import sys
from pathlib import Path

import pytest
from hypothesis import HealthCheck, settings

REPO = Path(__file__).resolve().parents[1]
FIRMWARE = REPO / "firmware"
PROTOCOL = REPO / "protocol"

# The firmware package runs on CPython too (the glove twin and the host-side
# firmware tests import it).
if str(FIRMWARE) not in sys.path:
    sys.path.insert(0, str(FIRMWARE))

# MuJoCo picks its GL backend once, when first imported: headless EGL for every test.
os.environ.setdefault("MUJOCO_GL", "egl")

settings.register_profile("ci", max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
settings.register_profile("dev", max_examples=100, deadline=None)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci" if os.environ.get("CI") else "dev"))


@pytest.fixture(autouse=True)
def _isolated_home(tmp_path, monkeypatch):
    monkeypatch.setenv("GLOVITY_HOME", str(tmp_path / "glovity-home"))
