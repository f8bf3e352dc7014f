"""Wrist pose sources: OpenVR pose conversion and serial selection on openvr's own structures,
frames, the replay format, the scripted source, libsurvive's conversion, the monitor CLI."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time

import numpy as np
import openvr
import pytest
from hypothesis import given
from hypothesis import strategies as st

from glovity.devices.tracker import frames
from glovity.devices.tracker.base import PoseSample, PoseSource
from glovity.devices.tracker.replay import PoseStreamWriter, ReplaySource, read_pose_stream
from glovity.devices.tracker.scripted import ScriptedPoseSource
from glovity.devices.tracker.survive import SurviveConfig, SurviveTracker, pose_from_survive
from glovity.devices.tracker.vive import (
    DeviceInfo,
    ViveConfig,
    ViveTracker,
    pose_from_openvr,
    select_by_serial,
)
from glovity.errors import ConfigError, DeviceNotFound

quats = st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(lambda q: np.linalg.norm(q) > 0.1)


def _openvr_pose(r: np.ndarray, p, ok: bool = True) -> openvr.TrackedDevicePose_t:
    """A real TrackedDevicePose_t, filled as SteamVR fills it (float32 [R | t])."""
    pose = openvr.TrackedDevicePose_t()
    for i in range(3):
        for j in range(3):
            pose.mDeviceToAbsoluteTracking[i][j] = float(r[i, j])
        pose.mDeviceToAbsoluteTracking[i][3] = float(p[i])
    pose.bPoseIsValid = 1 if ok else 0
    pose.bDeviceIsConnected = 1
    pose.eTrackingResult = openvr.TrackingResult_Running_OK if ok else openvr.TrackingResult_Running_OutOfRange
    return pose


@given(quats, st.lists(st.floats(-3, 3), min_size=3, max_size=3))
def test_openvr_pose_converts_to_position_and_quaternion(q, p):
    q = np.array(q) / np.linalg.norm(q)
    r = frames.quat_to_matrix(q)
    pos, quat, valid = pose_from_openvr(_openvr_pose(r, p))
    assert valid
    np.testing.assert_allclose(pos, p, atol=1e-6)  # float32 storage
    np.testing.assert_allclose(frames.quat_to_matrix(quat), r, atol=1e-5)
    assert quat[0] >= 0 and abs(np.linalg.norm(quat) - 1) < 1e-12


def test_openvr_pose_not_running_ok_is_invalid():
    pose = _openvr_pose(np.eye(3), [0, 1, 0], ok=False)
    assert pose_from_openvr(pose)[2] is False
    empty = openvr.TrackedDevicePose_t()  # an all-zero slot: no device there
    assert pose_from_openvr(empty)[2] is False


def test_tracker_is_chosen_by_serial_not_by_discovery_order():
    devices = [
        DeviceInfo(0, openvr.TrackedDeviceClass_HMD, "null-hmd"),
        DeviceInfo(1, openvr.TrackedDeviceClass_TrackingReference, "LHB-11111111"),
        DeviceInfo(2, openvr.TrackedDeviceClass_GenericTracker, "LHR-AAAA0001"),
        DeviceInfo(3, openvr.TrackedDeviceClass_GenericTracker, "LHR-BBBB0002"),
    ]
    assert select_by_serial(devices, "LHR-BBBB0002") == 3
    assert select_by_serial(list(reversed(devices)), "LHR-BBBB0002") == 3  # the index follows the device
    assert select_by_serial(devices, "lhr-aaaa0001") == 2
    with pytest.raises(DeviceNotFound, match=r"LHR-CCCC0003.*LHR-AAAA0001.*generic tracker"):
        select_by_serial(devices, "LHR-CCCC0003")
    with pytest.raises(DeviceNotFound):
        select_by_serial(devices, "LHB-11111111")  # a base station is not a tracker


class _SteamVRStandIn:
    """Answers the three IVRSystem calls ViveTracker makes, with openvr's real pose array type.

    SteamVR itself cannot run here; this stands in for it so the source's own loop (selection,
    polling, conversion, staleness) runs. What the real runtime returns is not tested."""

    def __init__(self, devices, poses):
        self.devices, self.poses, self.calls = devices, poses, 0

    def getTrackedDeviceClass(self, i):
        return self.devices.get(i, (0, ""))[0]

    def getStringTrackedDeviceProperty(self, i, prop):
        assert prop == openvr.Prop_SerialNumber_String
        return self.devices[i][1]

    def getDeviceToAbsoluteTrackingPose(self, universe, predict_s, array):
        assert universe == openvr.TrackingUniverseStanding and isinstance(array, openvr.TrackedDevicePose_t * 64)
        self.calls += 1
        for i, pose in self.poses.items():
            array[i] = pose
        return array


def test_vive_tracker_source_polls_the_selected_device_and_goes_stale_when_tracking_is_lost():
    r = frames.quat_to_matrix([0.9, 0.1, 0.3, -0.2])
    sys_ = _SteamVRStandIn(
        {
            0: (openvr.TrackedDeviceClass_GenericTracker, "LHR-AAAA0001"),
            5: (openvr.TrackedDeviceClass_GenericTracker, "LHR-BBBB0002"),
        },
        {0: _openvr_pose(np.eye(3), [9, 9, 9]), 5: _openvr_pose(r, [0.1, 1.2, -0.3])},
    )
    src: PoseSource = ViveTracker(ViveConfig(serial="LHR-BBBB0002", stale_after_s=0.05), system=sys_)
    with src:
        s = src.wait_sample(1.0)
        assert s is not None and s.valid
        np.testing.assert_allclose(s.position_m, [0.1, 1.2, -0.3], atol=1e-6)
        assert not src.is_stale()
        sys_.poses[5] = _openvr_pose(r, [0.1, 1.2, -0.3], ok=False)
        deadline = time.monotonic() + 2
        while not src.is_stale() and time.monotonic() < deadline:
            time.sleep(0.01)
        assert src.is_stale() and src.invalid_samples > 0


def test_vive_tracker_requires_a_serial():
    with pytest.raises(ConfigError, match="serial"):
        ViveTracker(ViveConfig(serial=""))


def test_openvr_y_up_maps_to_z_up_with_x_forward():
    # OpenVR: +Y up, -Z forward, +X right  ->  z-up: +Z up, +X forward, +Y left
    np.testing.assert_allclose(frames.OPENVR_TO_ZUP @ [0, 1, 0], [0, 0, 1])
    np.testing.assert_allclose(frames.OPENVR_TO_ZUP @ [0, 0, -1], [1, 0, 0])
    np.testing.assert_allclose(frames.OPENVR_TO_ZUP @ [-1, 0, 0], [0, 1, 0])
    assert np.linalg.det(frames.OPENVR_TO_ZUP) == pytest.approx(1.0)  # a rotation, no mirror


@given(quats, st.lists(st.floats(-3, 3), min_size=3, max_size=3))
def test_openvr_to_zup_is_a_change_of_space_that_keeps_relative_poses(q, p):
    q = np.array(q) / np.linalg.norm(q)
    p2, q2 = frames.openvr_to_zup(p, q)
    a = frames.pose_matrix(p, q)
    c = np.eye(4)
    c[:3, :3] = frames.OPENVR_TO_ZUP
    np.testing.assert_allclose(frames.pose_matrix(p2, q2), c @ a, atol=1e-9)
    r = frames.quat_to_matrix(q)
    np.testing.assert_allclose(frames.quat_to_matrix(frames.matrix_to_quat(r)), r, atol=1e-9)  # q and -q alike


def test_pose_stream_round_trips_and_replays_with_its_timing(tmp_path):
    path = tmp_path / "wrist.jsonl"
    with PoseStreamWriter(path, frame="openvr", source="test") as w:
        for k in range(50):
            w.write(PoseSample(100.0 + 0.01 * k, np.array([k * 0.001, 1.0, 0.0]), np.array([1.0, 0, 0, 0]), k != 20, k))
    s = read_pose_stream(path)
    assert s.header["frame"] == "openvr" and len(s.t_s) == 50 and not s.valid[20]
    np.testing.assert_allclose(s.t_s[-1], 0.49, atol=1e-6)
    src = ReplaySource(path, speed=2.0)
    got = []
    src.add_listener(got.append)
    t0 = time.monotonic()
    with src:
        deadline = t0 + 3
        while not src.finished and time.monotonic() < deadline:
            time.sleep(0.01)
        elapsed = time.monotonic() - t0
    assert src.finished and 0.2 <= elapsed < 1.5  # 0.49 s of stream at 2x
    assert len(got) >= 40  # 1 kHz polling catches nearly every 100 Hz sample
    assert got[-1].position_m[0] == pytest.approx(0.049)
    assert [g.valid for g in got].count(False) <= 1


@pytest.mark.parametrize(
    "text, match",
    [
        ("", "empty"),
        ('{"format": "other", "version": 1}\n', "not a glovity-pose-stream"),
        ('{"format": "glovity-pose-stream", "version": 9}\n', "version 9"),
        ('{"format": "glovity-pose-stream", "version": 1}\n{"t_s": 0, "p": [1, 2]}\n', ":2: bad sample"),
        (
            '{"format": "glovity-pose-stream", "version": 1}\n{"t_s": 1, "p": [0,0,0], "q": [1,0,0,0]}\n'
            '{"t_s": 0.5, "p": [0,0,0], "q": [1,0,0,0]}\n',
            ":3: t_s goes backwards",
        ),
    ],
)
def test_bad_pose_stream_is_a_clear_error_naming_the_line(tmp_path, text, match):
    path = tmp_path / "bad.jsonl"
    path.write_text(text)
    with pytest.raises(ConfigError, match=match):
        read_pose_stream(path)


def test_scripted_source_samples_its_function_and_marks_lost_tracking():
    src = ScriptedPoseSource(lambda t: ([t, 0, 0], [1, 0, 0, 0], t < 0.15), rate_hz=200, stale_after_s=0.05)
    with src:
        first = src.wait_sample(1.0)
        assert first is not None and first.valid
        time.sleep(0.3)
        assert src.is_stale() and src.invalid_samples > 0 and not src.latest().valid


def test_libsurvive_pose_conversion_and_missing_binding():
    p, q, ok = pose_from_survive([0.1, 0.2, 0.3], [math.cos(0.2), 0, 0, math.sin(0.2)])
    assert ok and np.allclose(p, [0.1, 0.2, 0.3]) and np.allclose(np.linalg.norm(q), 1)
    assert pose_from_survive([0, 0, 0], [0, 0, 0, 0])[2] is False
    try:
        import pysurvive  # noqa: F401
    except ImportError:
        with pytest.raises(ImportError, match="build libsurvive"):
            SurviveTracker(SurviveConfig(name="T20")).connect()


def test_tracker_monitor_cli_prints_json_and_records_a_replayable_stream(tmp_path):
    rec = tmp_path / "rec.jsonl"
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "glovity",
            "tracker",
            "monitor",
            "--source",
            "scripted",
            "--json",
            "--zup",
            "--duration-s",
            "0.5",
            "--record",
            str(rec),
        ],
        capture_output=True,
        text=True,
        timeout=30,
        check=True,
    ).stdout.splitlines()
    recs = [json.loads(x) for x in out]
    assert recs and recs[-1]["frame"] == "zup" and recs[-1]["valid"] and recs[-1]["rate_hz"] > 100
    # the scripted circle is horizontal in OpenVR space (y = 1 m up): z = 1 m in the z-up frame
    assert recs[-1]["position_m"][2] == pytest.approx(1.0)
    s = read_pose_stream(rec)
    assert s.header["frame"] == "zup" and len(s.t_s) > 50
