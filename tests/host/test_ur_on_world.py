"""The UR controller twin on the MuJoCo world's arm (`glovity twin world`): the real ur_rtde, through
our driver, moves the simulated arm; the controller is ticked by the physics loop."""

import json
import subprocess
import sys
import time

import numpy as np

from glovity.devices.arm.driver import URDriver, URDriverConfig


def test_driver_moves_the_world_arm_through_the_ur_twin_hosted_on_the_physics_loop():
    proc = subprocess.Popen(
        [sys.executable, "-m", "glovity", "twin", "world", "--address", "auto", "--print-hz", "0.1"],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        info = json.loads(proc.stdout.readline())
        ur = info["ur"]
        addr = info["address"]
        assert ur["address"] == addr and ur["clock"] == "hosted" and ur["ports"]["rtde"] == 30004
        with URDriver(URDriverConfig(host=addr)) as arm:
            st = arm.wait_for(lambda s: s.state in ("holding", "running") and s.q_rad is not None, 20.0)
            q0 = st.q_rad.copy()
            t0 = time.monotonic()
            while (now := time.monotonic()) - t0 < 1.5:
                arm.set_target_q(q0 + np.array([0.08 * min(1.0, 2 * (now - t0)), 0, 0, 0, 0, 0]), now)
                time.sleep(0.01)
            st = arm.wait_for(lambda s: abs(s.q_rad[0] - q0[0] - 0.08) < 0.005, 3.0)
            assert st is not None, f"the world's arm did not follow: {arm.status()}"
        assert arm.left_safe is True
    finally:
        proc.terminate()
        proc.wait(15)
