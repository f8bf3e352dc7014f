"""Vive Tracker through SteamVR (`openvr`, extra `vive`), chosen by serial number.

SteamVR must be installed and running (with the null HMD driver when there is no headset: see
this folder's README for the two settings files). `openvr` is only the client.

- `pose_from_openvr(pose)`: a `TrackedDevicePose_t` -> (position m, quaternion wxyz, valid), in
  OpenVR's tracking space (+Y up); `frames.openvr_to_zup` converts for the arm path.
- `select_by_serial(devices, serial)`: the device index of the generic tracker with that serial.
  Discovery order (device indices) changes with the order trackers were switched on, so a rig
  that picked "the first tracker" would swap wrists; the serial (on the tracker's label, also
  `glovity tracker monitor --source vive` lists them) does not change.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from glovity.devices.tracker.common import PoseSourceBase
from glovity.devices.tracker.frames import matrix_to_quat
from glovity.errors import DeviceNotFound, require_package

log = logging.getLogger(__name__)

TRACKING_RESULT_RUNNING_OK = 200  # openvr.TrackingResult_Running_OK
CLASS_GENERIC_TRACKER = 3  # openvr.TrackedDeviceClass_GenericTracker
CLASS_NAMES = {0: "invalid", 1: "HMD", 2: "controller", 3: "generic tracker", 4: "base station", 5: "display"}


def hmd34_to_matrix(m) -> np.ndarray:
    """HmdMatrix34_t (row-major [R | t], 3 x 4) -> 4x4."""
    t = np.eye(4)
    for i in range(3):
        for j in range(4):
            t[i, j] = m[i][j]
    return t


def pose_from_openvr(pose) -> tuple[np.ndarray, np.ndarray, bool]:
    """TrackedDevicePose_t -> (position m, quat wxyz, valid). Valid: connected, pose valid, Running_OK."""
    t = hmd34_to_matrix(pose.mDeviceToAbsoluteTracking)
    valid = bool(pose.bDeviceIsConnected) and bool(pose.bPoseIsValid)
    valid = valid and int(pose.eTrackingResult) == TRACKING_RESULT_RUNNING_OK
    r = t[:3, :3]
    # SteamVR hands out float32 matrices: re-orthonormalise before taking the quaternion
    if valid and abs(np.linalg.det(r) - 1.0) < 0.05:
        u, _, vt = np.linalg.svd(r)
        r = u @ vt
        q = matrix_to_quat(r)
    else:
        valid = False
        q = np.array([1.0, 0.0, 0.0, 0.0])
    return t[:3, 3].copy(), q, valid


@dataclass(frozen=True)
class DeviceInfo:
    index: int
    device_class: int
    serial: str


def select_by_serial(devices: list[DeviceInfo], serial: str) -> int:
    """Device index of the generic tracker whose serial is `serial` (case-insensitive)."""
    trackers = [d for d in devices if d.device_class == CLASS_GENERIC_TRACKER]
    for d in trackers:
        if d.serial.strip().lower() == serial.strip().lower():
            return d.index
    seen = ", ".join(f"{d.serial} ({CLASS_NAMES.get(d.device_class, d.device_class)})" for d in devices) or "none"
    raise DeviceNotFound(
        f"Vive Tracker {serial!r}: no generic tracker with that serial is connected to SteamVR "
        f"(devices seen: {seen}); check the serial on the tracker's label and that its LED is green"
    )


def list_devices(system, max_devices: int = 64) -> list[DeviceInfo]:
    """Every connected device's class and serial (openvr IVRSystem)."""
    openvr = require_package("openvr", "vive", "The Vive Tracker source")
    out = []
    for i in range(max_devices):
        cls = int(system.getTrackedDeviceClass(i))
        if cls == 0:
            continue
        try:
            serial = system.getStringTrackedDeviceProperty(i, openvr.Prop_SerialNumber_String)
        except openvr.OpenVRError:
            serial = ""
        out.append(DeviceInfo(i, cls, serial))
    return out


@dataclass
class ViveConfig:
    serial: str = ""  # required: e.g. "LHR-1A2B3C4D"
    rate_hz: float = 250.0
    stale_after_s: float = 0.1
    universe: str = "standing"  # standing | seated | raw
    predict_s: float = 0.0  # SteamVR's pose prediction; 0 = the pose now


UNIVERSES = {"seated": 0, "standing": 1, "raw": 2}


class ViveTracker(PoseSourceBase):
    """One Vive Tracker as a PoseSource; poses in OpenVR space (+Y up)."""

    def __init__(self, config: ViveConfig, system=None) -> None:
        from glovity.errors import ConfigError

        if not config.serial:
            raise ConfigError("tracker.serial: the Vive Tracker's serial number is required (e.g. LHR-1A2B3C4D)")
        if config.universe not in UNIVERSES:
            raise ConfigError(f"tracker.universe: must be one of {', '.join(UNIVERSES)}, got {config.universe!r}")
        if not 0.0 <= config.predict_s <= 0.1:
            raise ConfigError(f"tracker.predict_s: must be 0..0.1 s, got {config.predict_s}")
        super().__init__(config.rate_hz, config.stale_after_s)
        self.config = config
        self.name = f"Vive Tracker {config.serial}"
        self._system = system  # an IVRSystem; None: openvr.init() on connect
        self._owns_runtime = system is None
        self._index: int | None = None
        self._poses = None

    def _open(self) -> None:
        openvr = require_package("openvr", "vive", "The Vive Tracker source")
        if self._system is None:
            try:
                self._system = openvr.init(openvr.VRApplication_Other)
            except openvr.OpenVRError as exc:
                raise DeviceNotFound(
                    f"{self.name}: SteamVR is not reachable ({exc}); start SteamVR (see devices/tracker/README.md "
                    "for running it without a headset)"
                ) from exc
        self._index = select_by_serial(list_devices(self._system), self.config.serial)
        self._poses = (openvr.TrackedDevicePose_t * openvr.k_unMaxTrackedDeviceCount)()
        log.info("%s is device %d", self.name, self._index)

    def _poll(self):
        poses = self._system.getDeviceToAbsoluteTrackingPose(
            UNIVERSES[self.config.universe], self.config.predict_s, self._poses
        )
        pos, quat, valid = pose_from_openvr(poses[self._index])
        if not math.isfinite(float(pos.sum())):
            valid = False
        return pos, quat, valid, None

    def _close(self) -> None:
        if self._owns_runtime and self._system is not None:
            openvr = require_package("openvr", "vive", "The Vive Tracker source")
            openvr.shutdown()
        if self._owns_runtime:
            self._system = None
