"""FT sensor tare: bias plus payload gravity, fitted by least squares.

Model for a reading taken with gravity g (3-vector, m/s^2, expressed in the
sensor frame) acting on a payload of mass m whose centre of mass is at c
(sensor frame, m):

    f   = b_f + m g
    tau = b_t + c x (m g) = b_t - [g]_x p,   p = m c

Both lines are linear in the unknowns (b_f, m) and (b_t, p), so each is an
ordinary least-squares problem over N readings; c = p / m. Forces need at
least two distinct gravity directions for m and b_f; torques need gravity
directions that span 3-D (three non-coplanar orientations) for b_t and c.

Online: compensated = raw - b - [m g; c x m g].
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from glovity.errors import ConfigError, GlovityError

STANDARD_GRAVITY_MPS2 = 9.80665


class TareError(GlovityError, ValueError):
    """The readings cannot determine the tare (too few or too similar orientations)."""


class TareFileError(TareError, ConfigError):
    """A saved tare is unreadable, not finite or not plausible (bad input: exit 2)."""


@dataclass
class TareResult:
    bias: np.ndarray  # (6,) [fx_n, fy_n, fz_n, tx_nm, ty_nm, tz_nm]
    mass_kg: float
    com_m: np.ndarray  # (3,) payload centre of mass in the sensor frame
    residual_rms_force_n: float
    residual_rms_torque_nm: float
    n_samples: int
    gravity_mps2: float = STANDARD_GRAVITY_MPS2
    sensor_serial: str = ""
    meta: dict = field(default_factory=dict)

    @property
    def residual_rms(self) -> tuple[float, float]:
        """(force N, torque N*m) RMS of the fit residual per axis."""
        return (self.residual_rms_force_n, self.residual_rms_torque_nm)

    def to_dict(self) -> dict:
        return {
            "bias": [float(v) for v in self.bias],
            "mass_kg": float(self.mass_kg),
            "com_m": [float(v) for v in self.com_m],
            "residual_rms_force_n": float(self.residual_rms_force_n),
            "residual_rms_torque_nm": float(self.residual_rms_torque_nm),
            "n_samples": int(self.n_samples),
            "gravity_mps2": float(self.gravity_mps2),
            "sensor_serial": self.sensor_serial,
            "meta": dict(self.meta),
        }

    @classmethod
    def from_dict(cls, d: dict) -> TareResult:
        try:
            bias = np.asarray(d["bias"], dtype=float).reshape(6)
            com = np.asarray(d["com_m"], dtype=float).reshape(3)
            mass = float(d["mass_kg"])
            res_f = float(d.get("residual_rms_force_n", float("nan")))
            res_t = float(d.get("residual_rms_torque_nm", float("nan")))
            n = int(d.get("n_samples", 0))
            grav = float(d.get("gravity_mps2", STANDARD_GRAVITY_MPS2))
            serial = str(d.get("sensor_serial", ""))
            meta = dict(d.get("meta", {}))
        except (KeyError, TypeError, ValueError, OverflowError) as exc:
            raise TareFileError(f"tare file is invalid ({exc}); run `glovity wrench tare` again") from exc
        out = cls(
            bias=bias,
            mass_kg=mass,
            com_m=com,
            residual_rms_force_n=res_f,
            residual_rms_torque_nm=res_t,
            n_samples=n,
            gravity_mps2=grav,
            sensor_serial=serial,
            meta=meta,
        )
        out.check()
        return out

    # Plausible limits of a payload under an FT300 (rated +-300 N, +-30 N*m): a tare outside them is a
    # corrupt file or a failed fit, and compensating with it would feed the servos a wrong wrench.
    MAX_BIAS_FORCE_N = 300.0
    MAX_BIAS_TORQUE_NM = 30.0
    MAX_MASS_KG = 20.0
    MAX_COM_M = 1.0

    def check(self) -> None:
        """TareError naming the value when the tare is not finite or not plausible."""
        b = np.asarray(self.bias, dtype=float)
        c = np.asarray(self.com_m, dtype=float)
        if not (np.all(np.isfinite(b)) and np.all(np.isfinite(c)) and np.isfinite(self.mass_kg)):
            raise TareFileError("tare is not finite (bias, mass or centre of mass); run `glovity wrench tare` again")
        if np.any(np.abs(b[:3]) > self.MAX_BIAS_FORCE_N) or np.any(np.abs(b[3:]) > self.MAX_BIAS_TORQUE_NM):
            raise TareFileError(
                f"tare bias {[round(float(v), 3) for v in b]} is beyond the sensor's range "
                f"(+-{self.MAX_BIAS_FORCE_N:g} N, +-{self.MAX_BIAS_TORQUE_NM:g} N*m); run `glovity wrench tare` again"
            )
        if not 0.0 <= self.mass_kg <= self.MAX_MASS_KG or np.any(np.abs(c) > self.MAX_COM_M):
            raise TareFileError(
                f"tare payload mass {self.mass_kg:g} kg / centre of mass {[round(float(v), 3) for v in c]} m is not "
                f"plausible (0..{self.MAX_MASS_KG:g} kg, within {self.MAX_COM_M:g} m); run `glovity wrench tare` again"
            )

    @classmethod
    def zero(cls) -> TareResult:
        """No bias, no payload: compensate() returns the raw wrench."""
        return cls(np.zeros(6), 0.0, np.zeros(3), 0.0, 0.0, 0)


def _as_gravity(g, gravity_mps2: float) -> np.ndarray:
    """Rows of g in m/s^2; rows given as unit directions (norm < 2) are scaled by gravity_mps2."""
    g = np.asarray(g, dtype=float)
    one = g.ndim == 1
    g = np.atleast_2d(g)
    if g.shape[1] != 3:
        raise TareError(f"gravity vectors must have 3 components, got shape {g.shape}")
    norms = np.linalg.norm(g, axis=1)
    scale = np.where(norms < 2.0, gravity_mps2, 1.0)
    g = g * scale[:, None]
    return g[0] if one else g


def skew(v) -> np.ndarray:
    x, y, z = v
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def gravity_in_sensor(r_base_sensor, g_base=(0.0, 0.0, -STANDARD_GRAVITY_MPS2)) -> np.ndarray:
    """Gravity in the sensor frame from the sensor's orientation in the base frame (e.g. the arm's TCP pose)."""
    return np.asarray(r_base_sensor, dtype=float).T @ np.asarray(g_base, dtype=float)


def fit_tare(wrenches, gravity_in_sensor, gravity_mps2: float = STANDARD_GRAVITY_MPS2) -> TareResult:
    """Least-squares bias, mass and COM from N readings (N x 6) with gravity in the sensor frame (N x 3).

    Gravity rows may be m/s^2 vectors or unit directions (norm < 2, scaled by
    `gravity_mps2`). Raises TareError when the orientations cannot determine
    the unknowns.
    """
    w = np.asarray(wrenches, dtype=float)
    if w.ndim != 2 or w.shape[1] != 6:
        raise TareError(f"wrenches must be N x 6, got shape {w.shape}")
    g = _as_gravity(gravity_in_sensor, gravity_mps2)
    if g.shape[0] != w.shape[0]:
        raise TareError(f"{w.shape[0]} wrenches but {g.shape[0]} gravity vectors")
    n = w.shape[0]
    if n < 3:
        raise TareError(f"need readings at 3 or more orientations, got {n}")
    # Forces: [I3 | g] [b_f; m] = f
    a_f = np.zeros((3 * n, 4))
    a_t = np.zeros((3 * n, 6))
    for k in range(n):
        a_f[3 * k : 3 * k + 3, :3] = np.eye(3)
        a_f[3 * k : 3 * k + 3, 3] = g[k]
        a_t[3 * k : 3 * k + 3, :3] = np.eye(3)
        a_t[3 * k : 3 * k + 3, 3:] = -skew(g[k])
    y_f = w[:, :3].reshape(-1)
    y_t = w[:, 3:].reshape(-1)
    for name, a in (("force", a_f), ("torque", a_t)):
        sv = np.linalg.svd(a, compute_uv=False)
        if sv[-1] < 1e-3 * sv[0]:
            raise TareError(
                f"the orientations do not determine the {name} fit (condition {sv[0] / max(sv[-1], 1e-300):.3g}); "
                "take readings at three or more clearly different wrist orientations (tilt by 30 degrees or more)"
            )
    x_f, *_ = np.linalg.lstsq(a_f, y_f, rcond=None)
    x_t, *_ = np.linalg.lstsq(a_t, y_t, rcond=None)
    mass = float(x_f[3])
    p = x_t[3:]
    com = p / mass if abs(mass) > 1e-9 else np.zeros(3)
    res_f = y_f - a_f @ x_f
    res_t = y_t - a_t @ x_t
    return TareResult(
        bias=np.concatenate((x_f[:3], x_t[:3])),
        mass_kg=mass,
        com_m=np.asarray(com, dtype=float),
        residual_rms_force_n=float(math.sqrt(np.mean(res_f**2))),
        residual_rms_torque_nm=float(math.sqrt(np.mean(res_t**2))),
        n_samples=n,
        gravity_mps2=gravity_mps2,
    )


def payload_wrench(gravity_in_sensor, tare: TareResult) -> np.ndarray:
    """The payload's gravity wrench in the sensor frame: [m g; c x m g]."""
    gx, gy, gz = (float(v) for v in gravity_in_sensor)
    if math.sqrt(gx * gx + gy * gy + gz * gz) < 2.0:  # a unit direction
        gx, gy, gz = gx * tare.gravity_mps2, gy * tare.gravity_mps2, gz * tare.gravity_mps2
    m = float(tare.mass_kg)
    fx, fy, fz = m * gx, m * gy, m * gz
    cx, cy, cz = (float(v) for v in tare.com_m)
    return np.array([fx, fy, fz, cy * fz - cz * fy, cz * fx - cx * fz, cx * fy - cy * fx])


def compensate(raw, gravity_in_sensor, tare: TareResult) -> np.ndarray:
    """raw - bias - payload gravity wrench in the sensor frame."""
    raw = np.asarray(raw, dtype=float).reshape(6)
    return raw - tare.bias - payload_wrench(gravity_in_sensor, tare)


# -- the routine ---------------------------------------------------------------


def rotation_from_rpy_deg(rpy_deg) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll), angles in degrees (the same convention as the wrench map)."""
    from glovity.paths.wrench_map import rpy_to_matrix

    return rpy_to_matrix(rpy_deg)


# Sensor orientations in the arm base frame, as roll-pitch-yaw degrees. The first
# one is the working pose: tool (sensor +Z) pointing straight down. The others
# tilt it by 45 degrees four ways and turn the wrist, so gravity in the sensor
# frame spans all three axes (what the torque fit needs).
# The FT300 tool pointing straight down in the arm's base frame (roll, pitch, yaw in degrees).
SENSOR_DOWN_RPY_DEG = (180.0, 0.0, 0.0)

SCRIPTED_RPY_DEG = (
    SENSOR_DOWN_RPY_DEG,
    (135.0, 0.0, 0.0),
    (-135.0, 0.0, 0.0),
    (180.0, 45.0, 0.0),
    (180.0, -45.0, 0.0),
    (135.0, 0.0, 90.0),
    (180.0, 45.0, 90.0),
    (90.0, 0.0, 0.0),
)


def scripted_orientations() -> list[np.ndarray]:
    """R_base_sensor for each scripted pose."""
    return [rotation_from_rpy_deg(rpy) for rpy in SCRIPTED_RPY_DEG]


def bias_tare(wrenches, sensor_serial: str = "", meta: dict | None = None) -> TareResult:
    """The tare from readings at one fixed orientation: their mean is the bias (payload gravity
    included), no payload term. Valid while the sensor keeps that orientation (e.g. an arm that only
    translates its wrist, as the world twin's scripted operator does)."""
    w = np.asarray(wrenches, dtype=float).reshape(-1, 6)
    if w.shape[0] < 1:
        raise TareError("bias tare: no reading to average; check the sensor stream (glovity ft monitor)")
    mean = w.mean(axis=0)
    res = w - mean
    out = TareResult(
        bias=mean,
        mass_kg=0.0,
        com_m=np.zeros(3),
        residual_rms_force_n=float(np.sqrt(np.mean(res[:, :3] ** 2))),
        residual_rms_torque_nm=float(np.sqrt(np.mean(res[:, 3:] ** 2))),
        n_samples=int(w.shape[0]),
        sensor_serial=sensor_serial,
        meta={"kind": "bias at rest", **(meta or {})},
    )
    out.check()
    return out
