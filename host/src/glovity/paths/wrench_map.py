"""The paper's wrench -> servo mapping (Eq. 1 and 2), configurable and clamped.

For servo i in 1..4 (see paths/README.md for every symbol and the geometry):

    theta_i = theta_init_i + sum_{j in (f_y, f_x, f_z, tau_z)} w_j * kappa_j * s_ji * c_ji * j      (1)
    c_ji    = max(c_min, 1 + sigma_ij * kappa_r * (r_j + delta))                                      (2)
    c_ji    = min(c_max, c_ji)        (our addition, not the paper's: c_max = None restores Eq. 2 as published)

with r_fy = tau_x / f_y, r_fx = tau_y / f_x, c = 1 for f_z and tau_z, and c = 1
for the f_y (f_x) terms while |f_y| (|f_x|) is below ratio_force_threshold_n.
The wrench is rotated from the FT300 frame to the hand frame first; the
result is clamped to each servo's safe range.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from glovity.config import bounded, check_fields
from glovity.errors import ConfigError
from glovity.paths.wrench_filter import WrenchFilterConfig

# Widest safe range of one servo (deg): the pads slide on the skin, and a typo (a 500 deg half range)
# must not give them the whole turn.
MAX_SAFE_RANGE_DEG = 180.0

# Column order of the sign matrix and of every per-component vector: the j order.
COMPONENTS = ("fy", "fx", "fz", "tz")
N_SERVOS = 4

# Default sign matrix, rows = servos 1..4 (volar, radial, dorsal, ulnar pads),
# columns = COMPONENTS. Each column is one of the device's base modes; the
# columns are mutually orthogonal. Derivation in paths/README.md.
DEFAULT_SIGN = (
    (+1.0, 0.0, +1.0, +1.0),  # servo 1, volar pad (+x side)
    (0.0, -1.0, -1.0, +1.0),  # servo 2, radial pad (+y side)
    (-1.0, 0.0, +1.0, +1.0),  # servo 3, dorsal pad (-x side)
    (0.0, +1.0, -1.0, +1.0),  # servo 4, ulnar pad (-y side)
)


def rpy_to_matrix(rpy_deg) -> np.ndarray:
    """Rotation matrix R = Rz(yaw) @ Ry(pitch) @ Rx(roll) from [roll, pitch, yaw] in degrees."""
    r, p, y = (math.radians(float(a)) for a in rpy_deg)
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


@dataclass
class WrenchMapConfig:
    # kappa_j: gain per component, servo degrees per unit of the (hand-frame) component.
    kappa_fy_deg_per_n: float = bounded(1.5, -50.0, 50.0, "deg/N")
    kappa_fx_deg_per_n: float = bounded(1.5, -50.0, 50.0, "deg/N")
    kappa_fz_deg_per_n: float = bounded(1.5, -50.0, 50.0, "deg/N")
    kappa_tz_deg_per_nm: float = bounded(15.0, -500.0, 500.0, "deg/(N*m)")
    # s_ji: rows servo 1..4, columns (fy, fx, fz, tz); entries in [-1, 1].
    sign_matrix: tuple[tuple[float, ...], ...] = bounded(DEFAULT_SIGN, -1.0, 1.0)
    # sigma_ij: sign of the ratio term per servo, columns (fy, fx); entries in [-1, 1].
    sigma: tuple[tuple[float, ...], ...] = bounded(((1.0, 1.0), (1.0, 1.0), (1.0, 1.0), (1.0, 1.0)), -1.0, 1.0)
    kappa_r_per_m: float = bounded(5.0, -100.0, 100.0, "1/m")  # kappa_r: gain of the ratio r (a lever arm, m)
    delta_m: float = bounded(0.0, -1.0, 1.0, "m")  # delta: offset added to r (m)
    c_min: float = bounded(0.2, 0.0, 1.0)  # lower bound of the coefficient c (the paper's)
    # Upper bound of c: our addition to the paper (with the defaults, f_y = 0.5 N and tau_x = 1 N*m give
    # c = 11 in the paper's form, so a small force with a large torque would dominate the display).
    # None restores the paper's Eq. 2 (no upper bound).
    c_max: float | None = bounded(2.0, 1.0, 10.0)
    ratio_force_threshold_n: float = bounded(0.5, 0.01, 100.0, "N")  # |f| below this: r undefined, c = 1
    weighting: Literal["proportional", "none"] = "proportional"
    theta_init_deg: tuple[float, float, float, float] = bounded((180.0, 180.0, 180.0, 180.0), 0.0, 360.0, "deg")
    safe_min_deg: tuple[float, float, float, float] = bounded((135.0, 135.0, 135.0, 135.0), 0.0, 360.0, "deg")
    safe_max_deg: tuple[float, float, float, float] = bounded((225.0, 225.0, 225.0, 225.0), 0.0, 360.0, "deg")
    # FT300 frame -> hand frame (x through the palm, y the finger-flexion axis, z = x cross y).
    # ft_to_hand_matrix (3x3, rows) wins when given; otherwise roll-pitch-yaw in degrees.
    ft_to_hand_rpy_deg: tuple[float, float, float] = bounded((0.0, 0.0, 0.0), -360.0, 360.0, "deg")
    ft_to_hand_matrix: tuple[tuple[float, ...], ...] | None = bounded(None, -1.0, 1.0)
    filter: WrenchFilterConfig = field(default_factory=WrenchFilterConfig)

    def kappa(self) -> np.ndarray:
        """kappa_j in COMPONENTS order."""
        return np.array(
            [self.kappa_fy_deg_per_n, self.kappa_fx_deg_per_n, self.kappa_fz_deg_per_n, self.kappa_tz_deg_per_nm]
        )

    def rotation(self) -> np.ndarray:
        """R_hand_ft: a vector in the FT frame times this gives the hand frame."""
        if self.ft_to_hand_matrix is not None:
            return np.array(self.ft_to_hand_matrix, dtype=float)
        return rpy_to_matrix(self.ft_to_hand_rpy_deg)

    def with_servo_limits(self, theta_init_deg, safe_min_deg, safe_max_deg) -> WrenchMapConfig:
        """Copy with neutral and safe range replaced (e.g. from the forearm calibration)."""
        cfg = dataclasses.replace(
            self,
            theta_init_deg=tuple(float(v) for v in theta_init_deg),
            safe_min_deg=tuple(float(v) for v in safe_min_deg),
            safe_max_deg=tuple(float(v) for v in safe_max_deg),
        )
        cfg.validate()
        return cfg

    def validate(self) -> None:
        check_fields(self)
        if self.c_max is not None and self.c_max < self.c_min:
            raise ConfigError(f"c_max: {self.c_max:g} must be >= c_min ({self.c_min:g})")
        for name in (
            "kappa_fy_deg_per_n",
            "kappa_fx_deg_per_n",
            "kappa_fz_deg_per_n",
            "kappa_tz_deg_per_nm",
            "kappa_r_per_m",
            "delta_m",
            "c_min",
        ):
            v = getattr(self, name)
            if not math.isfinite(v):
                raise ConfigError(f"{name}: must be finite, got {v}")
        if self.c_min < 0:
            raise ConfigError(f"c_min: must be >= 0, got {self.c_min}")
        if not self.ratio_force_threshold_n > 0:
            raise ConfigError(
                f"ratio_force_threshold_n: must be > 0 (the ratio needs a force), got {self.ratio_force_threshold_n}"
            )
        if self.weighting not in ("proportional", "none"):
            raise ConfigError(f"weighting: must be 'proportional' or 'none', got {self.weighting!r}")
        _check_matrix("sign_matrix", self.sign_matrix, N_SERVOS, len(COMPONENTS), bound=1.0)
        _check_matrix("sigma", self.sigma, N_SERVOS, 2, bound=1.0)
        for name in ("theta_init_deg", "safe_min_deg", "safe_max_deg"):
            v = getattr(self, name)
            if len(v) != N_SERVOS or not all(math.isfinite(x) for x in v):
                raise ConfigError(f"{name}: expected {N_SERVOS} finite angles, got {v!r}")
        for i in range(N_SERVOS):
            lo, hi, init = self.safe_min_deg[i], self.safe_max_deg[i], self.theta_init_deg[i]
            if not 0.0 <= lo < hi <= 360.0:
                raise ConfigError(
                    f"safe_min_deg/safe_max_deg: servo {i + 1} range [{lo}, {hi}] must satisfy 0 <= min < max <= 360"
                )
            if hi - lo > MAX_SAFE_RANGE_DEG:
                raise ConfigError(
                    f"safe_min_deg/safe_max_deg: servo {i + 1} range [{lo}, {hi}] is {hi - lo:g} deg wide "
                    f"(allowed: at most {MAX_SAFE_RANGE_DEG:g} deg)"
                )
            if not lo <= init <= hi:
                raise ConfigError(
                    f"theta_init_deg: servo {i + 1} neutral {init} is outside its safe range [{lo}, {hi}]"
                )
        if len(self.ft_to_hand_rpy_deg) != 3:
            raise ConfigError("ft_to_hand_rpy_deg: expected [roll, pitch, yaw] in degrees")
        if self.ft_to_hand_matrix is not None:
            _check_matrix("ft_to_hand_matrix", self.ft_to_hand_matrix, 3, 3, bound=None)
            r = np.array(self.ft_to_hand_matrix, dtype=float)
            if not np.allclose(r @ r.T, np.eye(3), atol=1e-6) or not abs(np.linalg.det(r) - 1) < 1e-6:
                raise ConfigError("ft_to_hand_matrix: must be a rotation (orthonormal rows, det +1)")
        self.filter.validate()


def _check_matrix(name, m, rows, cols, bound) -> None:
    if len(m) != rows or any(len(r) != cols for r in m):
        raise ConfigError(f"{name}: expected {rows} rows of {cols} numbers")
    for i, row in enumerate(m):
        for j, v in enumerate(row):
            if not math.isfinite(v) or (bound is not None and abs(v) > bound):
                lim = f" within [-{bound}, {bound}]" if bound is not None else ""
                raise ConfigError(f"{name}[{i}][{j}]: must be finite{lim}, got {v}")


def default_config_path() -> Path:
    return Path(__file__).resolve().parent.parent / "data" / "wrench_default.json"


def load_map_config(path=None) -> WrenchMapConfig:
    """Mapping config from a JSON/TOML file (top-level keys = WrenchMapConfig fields).

    With no path: the packaged default, glovity/data/wrench_default.json.
    """
    from glovity.config import load

    p = Path(path) if path is not None else default_config_path()
    if not p.exists() and path is None:
        return WrenchMapConfig()
    return load(WrenchMapConfig, p)


class WrenchMapper:
    """Eq. 1-2: wrench in the FT frame -> four servo angles (deg), clamped to the safe range.

    The per-frame path (`map`) uses plain floats: a few microseconds instead of
    dozens of small numpy calls.
    """

    def __init__(self, cfg: WrenchMapConfig | None = None) -> None:
        self.cfg = cfg or WrenchMapConfig()
        self.cfg.validate()
        c = self.cfg
        self._r_np = c.rotation()
        self._r = [[float(v) for v in row] for row in self._r_np]
        self._kappa = [float(v) for v in c.kappa()]
        self._s = [[float(v) for v in row] for row in c.sign_matrix]  # (4 servos, 4 components)
        self._sigma = [[float(v) for v in row] for row in c.sigma]  # (4 servos, 2: fy, fx)
        self._init = [float(v) for v in c.theta_init_deg]
        self._lo = [float(v) for v in c.safe_min_deg]
        self._hi = [float(v) for v in c.safe_max_deg]
        self._proportional = c.weighting == "proportional"

    # -- pieces (also used by `glovity wrench preview`) ----------------------
    def to_hand(self, wrench_ft) -> np.ndarray:
        """Rotate [f; tau] from the FT frame into the hand frame."""
        return np.array(self._to_hand(wrench_ft))

    def _to_hand(self, wrench_ft) -> list[float]:
        w = [float(v) for v in wrench_ft]
        if len(w) != 6:
            raise ValueError(f"a wrench has 6 components, got {len(w)}")
        r = self._r
        f0, f1, f2, t0, t1, t2 = w
        return [
            r[0][0] * f0 + r[0][1] * f1 + r[0][2] * f2,
            r[1][0] * f0 + r[1][1] * f1 + r[1][2] * f2,
            r[2][0] * f0 + r[2][1] * f1 + r[2][2] * f2,
            r[0][0] * t0 + r[0][1] * t1 + r[0][2] * t2,
            r[1][0] * t0 + r[1][1] * t1 + r[1][2] * t2,
            r[2][0] * t0 + r[2][1] * t1 + r[2][2] * t2,
        ]

    def _coefficients(self, w) -> list[list[float]]:
        fx, fy, _fz, tx, ty, _tz = w
        c = self.cfg
        out = [[1.0, 1.0, 1.0, 1.0] for _ in range(N_SERVOS)]
        for col, (force, torque) in enumerate(((fy, tx), (fx, ty))):
            if not abs(force) >= c.ratio_force_threshold_n:
                continue  # ratio undefined near zero force: c = 1
            r = torque / force
            for i in range(N_SERVOS):
                coef = max(c.c_min, 1.0 + self._sigma[i][col] * c.kappa_r_per_m * (r + c.delta_m))
                out[i][col] = coef if c.c_max is None else min(c.c_max, coef)
        return out

    def _weights(self, w) -> list[float]:
        if not self._proportional:
            return [1.0, 1.0, 1.0, 1.0]
        comp = (w[1], w[0], w[2], w[5])
        scaled = [abs(k * v) for k, v in zip(self._kappa, comp)]
        total = sum(scaled)
        if total == 0.0:
            return [0.0, 0.0, 0.0, 0.0]
        return [v / total for v in scaled]

    def _offsets(self, w) -> list[float]:
        comp = (w[1], w[0], w[2], w[5])  # fy, fx, fz, tz
        wt = self._weights(w)
        terms = [wt[j] * self._kappa[j] * comp[j] for j in range(4)]
        coef = self._coefficients(w)
        return [sum(self._s[i][j] * coef[i][j] * terms[j] for j in range(4)) for i in range(N_SERVOS)]

    def coefficients(self, wrench_hand) -> np.ndarray:
        """c_ji as a (4 servos, 4 components) array for a hand-frame wrench (Eq. 2)."""
        return np.array(self._coefficients([float(v) for v in wrench_hand]))

    def weights(self, wrench_hand) -> np.ndarray:
        """w_j in COMPONENTS order."""
        return np.array(self._weights([float(v) for v in wrench_hand]))

    def offsets_deg(self, wrench_hand) -> np.ndarray:
        """theta_i - theta_init_i before clamping, for a hand-frame wrench."""
        return np.array(self._offsets([float(v) for v in wrench_hand]))

    def _clamped(self, w) -> np.ndarray:
        out = []
        for i, off in enumerate(self._offsets(w)):
            theta = self._init[i] + off
            if not math.isfinite(theta):
                theta = self._init[i]  # never command NaN
            out.append(min(self._hi[i], max(self._lo[i], theta)))
        return np.array(out)

    def map_hand(self, wrench_hand) -> np.ndarray:
        """Servo angles (deg) for a wrench already in the hand frame, clamped to the safe range."""
        w = [float(v) for v in wrench_hand]
        if len(w) != 6:
            raise ValueError(f"a wrench has 6 components, got {len(w)}")
        return self._clamped(w)

    def map(self, wrench_ft) -> np.ndarray:
        """Servo angles (deg) for a wrench in the FT300 frame, clamped to the safe range."""
        return self._clamped(self._to_hand(wrench_ft))

    @property
    def neutral_deg(self) -> np.ndarray:
        return np.array(self._init)


def combined_limits(map_cfg, forearm):
    """Neutral from the calibration; safe range = tighter of calibration and mapping config."""
    import numpy as np

    from glovity.errors import ConfigError

    lo = np.maximum(forearm.min_deg, np.array(map_cfg.safe_min_deg, dtype=float))
    hi = np.minimum(forearm.max_deg, np.array(map_cfg.safe_max_deg, dtype=float))
    for i, (a, b) in enumerate(zip(lo, hi)):
        if not a < b:
            raise ConfigError(
                f"servo {forearm.config.servo_ids[i]}: the calibrated range and the mapping's "
                f"safe range do not overlap ({a:.1f} >= {b:.1f} deg); recalibrate or fix the config"
            )
    neutral = np.clip(forearm.neutral_deg, lo, hi)
    return neutral, lo, hi
