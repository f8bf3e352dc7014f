"""A Vive Tracker through libsurvive (`pysurvive`), where it is installed.

pysurvive's wheels stop at CPython 3.10, so on 3.11+ it is built from source with libsurvive
(this folder's README). It talks to the lighthouse hardware directly, no SteamVR. Poses are in
libsurvive's world frame (its orientation is set by the first base station: UNCONFIRMED), as
position in metres and a (w, x, y, z) quaternion.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from glovity.devices.tracker.common import PoseSourceBase
from glovity.errors import DeviceNotFound

INSTALL_HINT = (
    "pysurvive is not installed for this Python; its wheels stop at 3.10: build libsurvive and its Python "
    "binding from source (see host/src/glovity/devices/tracker/README.md, 'libsurvive')"
)


def pose_from_survive(pos, rot_wxyz) -> tuple[np.ndarray, np.ndarray, bool]:
    """libsurvive's SurvivePose fields (Pos[3], Rot[4] w x y z) -> (position, quat, valid)."""
    p = np.array([float(v) for v in pos[:3]])
    q = np.array([float(v) for v in rot_wxyz[:4]])
    n = float(np.linalg.norm(q))
    valid = bool(np.isfinite(p).all() and np.isfinite(n) and abs(n - 1.0) < 0.1)
    return p, (q / n if valid else np.array([1.0, 0.0, 0.0, 0.0])), valid


@dataclass
class SurviveConfig:
    name: str = ""  # libsurvive's object name, e.g. "T20" (its first tracker); required
    rate_hz: float = 250.0
    stale_after_s: float = 0.1
    args: tuple[str, ...] = ()  # extra libsurvive command-line options


class SurviveTracker(PoseSourceBase):
    def __init__(self, config: SurviveConfig) -> None:
        from glovity.errors import ConfigError

        if not config.name:
            raise ConfigError("tracker.name: the libsurvive object name is required (e.g. T20)")
        super().__init__(config.rate_hz, config.stale_after_s)
        self.config = config
        self.name = f"libsurvive {config.name}"
        self._ctx = None
        self._obj = None

    def _open(self) -> None:
        try:
            import pysurvive
        except ImportError as exc:
            raise ImportError(INSTALL_HINT) from exc
        self._ctx = pysurvive.SimpleContext(["glovity", *self.config.args])
        names = []
        for obj in self._ctx.Objects():
            n = obj.Name().decode() if isinstance(obj.Name(), bytes) else str(obj.Name())
            names.append(n)
            if n == self.config.name:
                self._obj = obj
        if self._obj is None:
            raise DeviceNotFound(f"{self.name}: libsurvive sees no object of that name (it sees: {', '.join(names)})")

    def _poll(self):
        if not self._ctx.Running():
            raise DeviceNotFound(f"{self.name}: libsurvive stopped")
        pose, _timecode = self._obj.Pose()
        return (*pose_from_survive(pose.Pos, pose.Rot), None)

    def _close(self) -> None:
        self._ctx = None
        self._obj = None
