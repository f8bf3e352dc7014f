"""Frame calibration, tracker world -> robot base: drive the TCP through pure translations (the
orientation held), average the tracker at each station, fit the rotation and translation
(paths.arm.fit_alignment), and save it per tracker with glovity.storage.

With the tracker rigid on the tool, a translation of the TCP moves the tracker by the same vector
in the other frame, whatever the mount offset: the rotation comes out exact, and the offset only
shifts the translation (which the clutch's relative motion does not use).
"""

from __future__ import annotations

import logging
import time

import numpy as np

from glovity import storage
from glovity.devices.arm import kinematics as kin
from glovity.errors import DeviceError
from glovity.paths.arm import FrameAlignment, fit_alignment

log = logging.getLogger(__name__)

STATION_AXES = ((0, 0, 0), (1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1))


def _move_to(driver, target: np.ndarray, speed_m_s: float, timeout_s: float) -> None:
    """Straight TCP move at speed_m_s through the driver, then wait until the arm is there and still."""
    st = driver.status()
    start = st.tcp_pose.copy()
    dist = float(np.linalg.norm(target[:3] - start[:3]))
    dur = max(dist / speed_m_s, 0.05)
    t0 = time.monotonic()
    deadline = t0 + dur + timeout_s
    while True:
        now = time.monotonic()
        u = min(1.0, (now - t0) / dur)
        pose = start.copy()
        pose[:3] = start[:3] + u * (target[:3] - start[:3])
        driver.set_target_pose(pose, now)
        st = driver.status()
        if u >= 1.0 and st.tcp_pose is not None:
            err = float(np.linalg.norm(st.tcp_pose[:3] - target[:3]))
            if err < 5e-4 and st.qd_rad_s is not None and float(np.max(np.abs(st.qd_rad_s))) < 1e-3:
                return
        if not st.ok:
            raise DeviceError(f"UR5e at {driver.config.host}: {st.state} during the calibration move ({st.fault})")
        if now > deadline:
            raise DeviceError(f"UR5e at {driver.config.host}: did not reach the calibration station {target[:3]}")
        time.sleep(0.01)


def calibrate_frame(driver, source, step_m: float = 0.05, samples: int = 20, speed_m_s: float = 0.05) -> FrameAlignment:
    """Seven stations (start, +-x, +-y, +-z by step_m in the base frame); returns the fitted alignment
    with the residual. The arm ends where it started."""
    st = driver.wait_for(lambda s: s.ok and s.tcp_pose is not None, 10.0)
    if st is None:
        raise DeviceError(f"UR5e at {driver.config.host}: not ready for the calibration ({driver.status().state})")
    driver.resume()
    home = st.tcp_pose.copy()
    tracker_pts, robot_pts = [], []
    try:
        for axis in STATION_AXES:
            target = home.copy()
            target[:3] = home[:3] + step_m * np.asarray(axis, dtype=float)
            _move_to(driver, target, speed_m_s, 10.0)
            got, tcp = [], []
            while len(got) < samples:
                s = source.wait_sample(1.0)
                if s is None:
                    raise DeviceError(f"{source.name}: no pose for 1 s during the calibration (is it tracking?)")
                if s.valid:
                    got.append(np.asarray(s.position_m, dtype=float))
                    tcp.append(driver.status().tcp_pose[:3].copy())
            tracker_pts.append(np.mean(got, axis=0))
            robot_pts.append(np.mean(tcp, axis=0))
            log.info("calibration station %s: tracker %s, TCP %s", axis, tracker_pts[-1], robot_pts[-1])
    finally:
        try:
            _move_to(driver, home, speed_m_s, 10.0)
        except DeviceError as exc:
            log.error("calibration: could not return to the start pose: %s", exc)
    al = fit_alignment(tracker_pts, robot_pts)
    al.source = source.name
    al.meta = {
        "stations": len(tracker_pts),
        "step_m": step_m,
        "samples_per_station": samples,
        "start_tcp_pose": [float(v) for v in home],
        "created_unix_s": time.time(),
        "rotation_vector": [float(v) for v in kin.matrix_to_rotvec(al.rotation)],
    }
    return al


def alignment_path(source_name: str):
    return storage.calibration_path("arm_frame", source_name)


def save_alignment(al: FrameAlignment):
    return storage.save_json(alignment_path(al.source or "default"), al.to_dict())


def load_alignment(source_name: str) -> FrameAlignment | None:
    """The saved alignment for this tracker, or None when it was never calibrated."""
    try:
        return FrameAlignment.from_dict(storage.load_json(alignment_path(source_name)))
    except FileNotFoundError:
        return None
