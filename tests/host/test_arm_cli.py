"""`glovity arm ...` and `glovity twin ur`: what each prints, negative vectors as people type them."""

import json

import numpy as np
import pytest

from glovity.cli.main import main
from glovity.devices.arm import kinematics as kin
from glovity.devices.arm.twin import URTwinProcess
from glovity.devices.arm.twin_controller import UR5E_START_Q
from glovity.runtime.arm_calibration import load_alignment

Q = [0.3, -1.2, 1.4, -1.7, -1.5, 0.2]


def run(capsys, *argv):
    rc = main(list(argv))
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_fk_prints_our_forward_kinematics_and_takes_negative_joints_as_typed(capsys):
    rc, out, _ = run(capsys, "arm", "fk", "--joints", "-0.3,-1.2,1.4,-1.7,-1.5,0.2", "--json")
    assert rc == 0
    d = json.loads(out)
    assert np.allclose(d["pose"], kin.fk_pose([-0.3, -1.2, 1.4, -1.7, -1.5, 0.2]))
    assert d["frame"] == "flange"
    rc, out, _ = run(capsys, "arm", "fk", "--joints", ",".join(map(str, Q)), "--tcp", "--tcp-offset", "0,0,0.1,0,0,0")
    assert rc == 0 and "tcp pose in base" in out


def test_ik_answers_the_branch_nearest_near_and_lists_all_eight(capsys):
    pose = kin.fk_pose(Q)
    text = ",".join(f"{v:.12f}" for v in pose)
    rc, out, _ = run(capsys, "arm", "ik", "--pose", text, "--near", ",".join(map(str, Q)), "--json")
    assert rc == 0
    d = json.loads(out)
    assert np.allclose(d["chosen"], Q, atol=1e-9)
    assert len(d["solutions"]) == 8 and sum(s["reachable"] for s in d["solutions"]) == 8
    assert pose[0] < 0  # the pose starts with a minus: argparse would have read it as an option


def test_ik_with_tcp_uses_the_tool_offset_and_errors_name_the_reason(capsys):
    tool = [0.0, 0.0, 0.12, 0.0, 0.0, 0.0]
    tcp = kin.fk_pose(Q, tool)
    rc, out, _ = run(
        capsys,
        "arm",
        "ik",
        "--pose",
        ",".join(f"{v:.12f}" for v in tcp),
        "--tcp",
        "--tcp-offset",
        "0,0,0.12,0,0,0",
        "--near",
        ",".join(map(str, Q)),
        "--json",
    )
    assert rc == 0 and np.allclose(json.loads(out)["chosen"], Q, atol=1e-9)
    rc, out, err = run(capsys, "arm", "ik", "--pose", "1.5,0,0,0,0,0")
    assert rc == 1 and "out of the UR5e's reach" in err and err.count("\n") == 1


def test_wrench_preview_takes_a_negative_wrench_as_typed(capsys):
    rc, out, _ = run(capsys, "wrench", "preview", "--wrench", "-5,0,0,0,0,0", "--json")
    assert rc == 0 and json.loads(out)["wrench_ft"][0] == -5.0


def test_monitor_and_calibrate_frame_against_a_twin(capsys):
    with URTwinProcess("auto") as twin:
        assert twin.info["ports"] == {"rtde": 30004, "dashboard": 29999, "script": 30003}
        rc, out, _ = run(capsys, "arm", "monitor", "--host", twin.address, "--json", "--duration-s", "0.1")
        assert rc == 0
        last = json.loads(out.strip().splitlines()[-1])
        assert last["state"] == "monitoring" and np.allclose(last["q_rad"], UR5E_START_Q)
        assert last["safety_status_bits"] == 1 and last["robot_mode"] == 7
    rc, out, _ = run(
        capsys, "arm", "calibrate-frame", "--twin", "--step-m", "0.02", "--samples", "5", "--speed-m-s", "0.1", "--json"
    )
    assert rc == 0
    d = json.loads(out)
    assert d["twin_truth"]["rotation_error_deg"] < 0.5 and d["residual_rms_m"] < 0.001
    saved = load_alignment(d["source"])  # saved under the test's GLOVITY_HOME
    assert saved is not None and np.allclose(saved.rotation, d["rotation"])


def test_calibrate_frame_refuses_to_move_a_real_arm_without_a_terminal_or_yes(capsys):
    rc, _, err = run(capsys, "arm", "calibrate-frame", "--host", "127.0.0.9")
    assert rc == 2 and "--yes" in err
    rc, _, err = run(capsys, "arm", "calibrate-frame")
    assert rc == 2 and "--twin" in err


@pytest.mark.parametrize("bad", [["--address", "10.0.0.2"], ["--serial", "abc"]])
def test_twin_ur_refuses_a_non_loopback_address_or_a_bad_serial(capsys, bad):
    rc, _, err = run(capsys, "twin", "ur", *bad)
    # a ConfigError is bad input: exit 2 (the CLI conventions, notes/faults.md)
    assert rc == 2 and ("loopback" in err or "serial_number" in err)
