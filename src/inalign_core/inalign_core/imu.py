"""IMU sample type, sensor calibration (bias, scale, misalignment, hard/soft iron) and noise model.

Calibration is applied to raw readings before anything else:
``corrected = matrix @ (raw - bias)`` for gyro and accelerometer (the matrix holds scale
factors and misalignment), ``corrected = soft_iron @ (raw - hard_iron)`` for the magnetometer.

Noise parameters follow the inertial convention (IEEE Std 952 / Groves §4.4): angle and
velocity random walk, bias instability with a first-order Gauss-Markov correlation time, rate
random walk. All conversions from conventional units (deg/√h, m/s/√h, deg/h, mg) live in this
module and nowhere else; :class:`NoiseModel` holds SI values only.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from inalign_core.types import FloatArray

STANDARD_GRAVITY_M_S2 = 9.80665
"""Conventional g used by sensor specifications (mg, µg); not the local gravity."""

_DEG = math.pi / 180.0
_SQRT_HOUR_S = 60.0  # sqrt(3600 s)
_HOUR_S = 3600.0


# --- unit conversions (the only place conventional noise units are handled) ---------------


def arw_deg_sqrt_h_to_rad_sqrt_s(arw_deg_sqrt_h: npt.ArrayLike) -> FloatArray:
    """Angle random walk deg/√h -> rad/√s (divide by 60 and convert degrees)."""
    return np.asarray(arw_deg_sqrt_h, dtype=np.float64) * (_DEG / _SQRT_HOUR_S)


def arw_rad_sqrt_s_to_deg_sqrt_h(arw_rad_sqrt_s: npt.ArrayLike) -> FloatArray:
    """Angle random walk rad/√s -> deg/√h."""
    return np.asarray(arw_rad_sqrt_s, dtype=np.float64) * (_SQRT_HOUR_S / _DEG)


def vrw_m_s_sqrt_h_to_m_s_sqrt_s(vrw_m_s_sqrt_h: npt.ArrayLike) -> FloatArray:
    """Velocity random walk m/s/√h -> m/s/√s (= m/s²/√Hz)."""
    return np.asarray(vrw_m_s_sqrt_h, dtype=np.float64) / _SQRT_HOUR_S


def vrw_m_s_sqrt_s_to_m_s_sqrt_h(vrw_m_s_sqrt_s: npt.ArrayLike) -> FloatArray:
    """Velocity random walk m/s/√s -> m/s/√h."""
    return np.asarray(vrw_m_s_sqrt_s, dtype=np.float64) * _SQRT_HOUR_S


def deg_h_to_rad_s(rate_deg_h: npt.ArrayLike) -> FloatArray:
    """Angular rate deg/h -> rad/s."""
    return np.asarray(rate_deg_h, dtype=np.float64) * (_DEG / _HOUR_S)


def rad_s_to_deg_h(rate_rad_s: npt.ArrayLike) -> FloatArray:
    """Angular rate rad/s -> deg/h."""
    return np.asarray(rate_rad_s, dtype=np.float64) * (_HOUR_S / _DEG)


def deg_s_to_rad_s(rate_deg_s: npt.ArrayLike) -> FloatArray:
    """Angular rate deg/s -> rad/s."""
    return np.asarray(rate_deg_s, dtype=np.float64) * _DEG


def rrw_deg_h_sqrt_h_to_rad_s_sqrt_s(rrw_deg_h_sqrt_h: npt.ArrayLike) -> FloatArray:
    """Rate random walk deg/h/√h -> rad/s/√s."""
    return np.asarray(rrw_deg_h_sqrt_h, dtype=np.float64) * (_DEG / (_HOUR_S * _SQRT_HOUR_S))


def mg_to_m_s2(accel_mg: npt.ArrayLike) -> FloatArray:
    """Acceleration in milli-g (standard gravity) -> m/s²."""
    return np.asarray(accel_mg, dtype=np.float64) * (1e-3 * STANDARD_GRAVITY_M_S2)


def m_s2_to_mg(accel_m_s2: npt.ArrayLike) -> FloatArray:
    """Acceleration m/s² -> milli-g (standard gravity)."""
    return np.asarray(accel_m_s2, dtype=np.float64) / (1e-3 * STANDARD_GRAVITY_M_S2)


def arw_from_rate_noise_density(density_deg_s_sqrt_hz: npt.ArrayLike) -> FloatArray:
    """Gyro noise density deg/s/√Hz (datasheet form) -> angle random walk rad/√s."""
    return np.asarray(density_deg_s_sqrt_hz, dtype=np.float64) * _DEG


def vrw_from_accel_noise_density(density_ug_sqrt_hz: npt.ArrayLike) -> FloatArray:
    """Accelerometer noise density µg/√Hz (datasheet form) -> velocity random walk m/s/√s."""
    return np.asarray(density_ug_sqrt_hz, dtype=np.float64) * (1e-6 * STANDARD_GRAVITY_M_S2)


def gauss_markov_driving_psd(sigma: npt.ArrayLike, tau_s: npt.ArrayLike) -> FloatArray:
    """White-noise PSD ``q = 2 σ² / τ`` that keeps a first-order Gauss-Markov process
    ``dx/dt = -x/τ + w`` at the steady-state standard deviation ``σ``.

    Parameters
    ----------
    sigma : array_like, shape (...), steady-state standard deviation (any unit U)
    tau_s : array_like, shape (...), correlation time, s (``inf`` gives 0: a random constant)

    Returns
    -------
    ndarray, shape (...), U²/s
    """
    s = np.asarray(sigma, dtype=np.float64)
    tau = np.asarray(tau_s, dtype=np.float64)
    return np.asarray(2.0 * s * s / tau, dtype=np.float64)


def gauss_markov_discrete(
    sigma: npt.ArrayLike, tau_s: npt.ArrayLike, dt_s: float
) -> tuple[FloatArray, FloatArray]:
    """Exact discretisation of a first-order Gauss-Markov process over ``dt_s``.

    ``x[k+1] = phi x[k] + w[k]`` with ``phi = exp(-dt/τ)``, ``var(w) = σ² (1 - phi²)``.

    Returns
    -------
    phi : ndarray, shape (...)
    var_w : ndarray, shape (...), U²
    """
    s = np.asarray(sigma, dtype=np.float64)
    phi = np.exp(-dt_s / np.asarray(tau_s, dtype=np.float64))
    return np.asarray(phi, dtype=np.float64), np.asarray(s * s * (1.0 - phi * phi))


# --- sample ---------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False, slots=True)
class ImuSample:
    """One IMU reading in the FLU body frame, stamped with the message header time.

    Attributes
    ----------
    stamp : float
        Time of the sample, s (``header.stamp`` as float seconds).
    gyro_rad_s : ndarray, shape (3,)
        Angular rate, rad/s.
    accel_m_s2 : ndarray, shape (3,)
        Specific force, m/s².
    mag_t : ndarray, shape (3,), or None
        Magnetic field, tesla, when the record carries it.
    """

    stamp: float
    gyro_rad_s: FloatArray
    accel_m_s2: FloatArray
    mag_t: FloatArray | None = None


# --- calibration ----------------------------------------------------------------------------


class CalibrationError(ValueError):
    """A calibration file or value is malformed; the message names the file, key and problem."""


_SECTIONS: dict[str, tuple[str, str]] = {
    "gyro": ("bias_rad_s", "matrix"),
    "accel": ("bias_m_s2", "matrix"),
    "mag": ("hard_iron_t", "soft_iron"),
}


def _vector3(value: object, where: str) -> FloatArray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        arr = np.empty(0)
    if arr.shape != (3,) or isinstance(value, str | bytes):
        raise CalibrationError(f"{where}: expected a list of 3 numbers, got {value!r}")
    if not np.all(np.isfinite(arr)):
        raise CalibrationError(f"{where}: expected finite numbers, got {value!r}")
    return arr


def _matrix3(value: object, where: str) -> FloatArray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        arr = np.empty(0)
    if arr.shape != (3, 3):
        raise CalibrationError(f"{where}: expected a 3x3 list of lists of numbers, got {value!r}")
    if not np.all(np.isfinite(arr)):
        raise CalibrationError(f"{where}: expected finite numbers, got {value!r}")
    # A singular matrix would silently erase an axis: it is a mistake, not a calibration.
    if abs(float(np.linalg.det(arr))) < 1e-6:
        raise CalibrationError(f"{where}: matrix is singular (determinant ~ 0): {value!r}")
    return arr


def _apply(
    matrix: FloatArray, bias: FloatArray, raw: npt.ArrayLike, what: str, identity: bool
) -> FloatArray:
    arr = np.asarray(raw, dtype=np.float64)
    if arr.ndim == 0 or arr.shape[-1] != 3:
        raise CalibrationError(f"{what} readings must have shape (..., 3), got {arr.shape}")
    if identity:
        # No correction: the readings as they are (a copy, as the product would be).
        return arr.copy()
    # Written out per component rather than as a matrix product: BLAS picks its kernel by
    # the CPU and the number of rows, and a sample must get the same numbers alone or in a
    # block, on any host.
    d = arr - bias
    out = np.empty(d.shape)
    for i in range(3):
        out[..., i] = matrix[i, 0] * d[..., 0] + matrix[i, 1] * d[..., 1] + matrix[i, 2] * d[..., 2]
    return out


def _is_identity(matrix: FloatArray, bias: FloatArray) -> bool:
    return bool(np.array_equal(matrix, np.eye(3)) and not bias.any())


def _zeros3() -> FloatArray:
    return np.zeros(3)


def _eye3() -> FloatArray:
    return np.eye(3)


@dataclass(frozen=True, eq=False)
class Calibration:
    """Sensor calibration; the default is the identity (no correction).

    Attributes
    ----------
    gyro_bias_rad_s : ndarray, shape (3,), rad/s
    gyro_matrix : ndarray, shape (3, 3), scale and misalignment (dimensionless)
    accel_bias_m_s2 : ndarray, shape (3,), m/s²
    accel_matrix : ndarray, shape (3, 3)
    mag_hard_iron_t : ndarray, shape (3,), tesla
    mag_soft_iron : ndarray, shape (3, 3)

    The YAML file has three optional sections; a missing section or key keeps the identity::

        gyro:  {bias_rad_s: [x, y, z], matrix: [[..], [..], [..]]}
        accel: {bias_m_s2: [x, y, z], matrix: [[..], [..], [..]]}
        mag:   {hard_iron_t: [x, y, z], soft_iron: [[..], [..], [..]]}
    """

    gyro_bias_rad_s: FloatArray = field(default_factory=_zeros3)
    gyro_matrix: FloatArray = field(default_factory=_eye3)
    accel_bias_m_s2: FloatArray = field(default_factory=_zeros3)
    accel_matrix: FloatArray = field(default_factory=_eye3)
    mag_hard_iron_t: FloatArray = field(default_factory=_zeros3)
    mag_soft_iron: FloatArray = field(default_factory=_eye3)
    # Per sensor (gyro, accel, mag): no correction at all (set from the fields above).
    _identity: tuple[bool, bool, bool] = field(
        init=False, repr=False, default=(False, False, False)
    )

    def __post_init__(self) -> None:
        for name in ("gyro_bias_rad_s", "accel_bias_m_s2", "mag_hard_iron_t"):
            object.__setattr__(self, name, _vector3(getattr(self, name), name))
        for name in ("gyro_matrix", "accel_matrix", "mag_soft_iron"):
            object.__setattr__(self, name, _matrix3(getattr(self, name), name))
        # Which sensors are left as they are (the default): their readings are not multiplied.
        object.__setattr__(
            self,
            "_identity",
            (
                _is_identity(self.gyro_matrix, self.gyro_bias_rad_s),
                _is_identity(self.accel_matrix, self.accel_bias_m_s2),
                _is_identity(self.mag_soft_iron, self.mag_hard_iron_t),
            ),
        )

    @classmethod
    def from_dict(cls, data: object, source: str = "calibration") -> Calibration:
        """Build from the parsed YAML mapping; ``source`` names the origin in error messages."""
        if data is None:
            return cls()
        if not isinstance(data, Mapping):
            raise CalibrationError(f"{source}: expected a mapping with gyro/accel/mag sections")
        unknown = set(data) - set(_SECTIONS)
        if unknown:
            raise CalibrationError(
                f"{source}: unknown section(s) {sorted(map(str, unknown))}, "
                f"expected some of {list(_SECTIONS)}"
            )
        values: dict[str, FloatArray] = {}
        for section, (vec_key, mat_key) in _SECTIONS.items():
            body = data.get(section)
            if body is None:
                continue
            if not isinstance(body, Mapping):
                raise CalibrationError(
                    f"{source}: {section}: expected a mapping with keys {vec_key}, {mat_key}"
                )
            extra = set(body) - {vec_key, mat_key}
            if extra:
                raise CalibrationError(
                    f"{source}: {section}: unknown key(s) {sorted(map(str, extra))}, "
                    f"expected {vec_key} and/or {mat_key}"
                )
            if vec_key in body:
                values[f"{section}.{vec_key}"] = _vector3(
                    body[vec_key], f"{source}: {section}.{vec_key}"
                )
            if mat_key in body:
                values[f"{section}.{mat_key}"] = _matrix3(
                    body[mat_key], f"{source}: {section}.{mat_key}"
                )
        default = cls()
        return cls(
            gyro_bias_rad_s=values.get("gyro.bias_rad_s", default.gyro_bias_rad_s),
            gyro_matrix=values.get("gyro.matrix", default.gyro_matrix),
            accel_bias_m_s2=values.get("accel.bias_m_s2", default.accel_bias_m_s2),
            accel_matrix=values.get("accel.matrix", default.accel_matrix),
            mag_hard_iron_t=values.get("mag.hard_iron_t", default.mag_hard_iron_t),
            mag_soft_iron=values.get("mag.soft_iron", default.mag_soft_iron),
        )

    def to_dict(self) -> dict[str, dict[str, Any]]:
        """Plain mapping in the YAML file layout (lists of floats)."""
        return {
            "gyro": {
                "bias_rad_s": self.gyro_bias_rad_s.tolist(),
                "matrix": self.gyro_matrix.tolist(),
            },
            "accel": {
                "bias_m_s2": self.accel_bias_m_s2.tolist(),
                "matrix": self.accel_matrix.tolist(),
            },
            "mag": {
                "hard_iron_t": self.mag_hard_iron_t.tolist(),
                "soft_iron": self.mag_soft_iron.tolist(),
            },
        }

    def is_identity(self, sensor: str) -> bool:
        """True when ``sensor`` (gyro, accel or mag) has no correction: its readings are
        used as they are."""
        return self._identity[("gyro", "accel", "mag").index(sensor)]

    def apply_gyro(self, gyro_raw_rad_s: npt.ArrayLike) -> FloatArray:
        """Corrected angular rate ``matrix @ (raw - bias)``; shape (..., 3), rad/s."""
        return _apply(
            self.gyro_matrix, self.gyro_bias_rad_s, gyro_raw_rad_s, "gyro", self._identity[0]
        )

    def apply_accel(self, accel_raw_m_s2: npt.ArrayLike) -> FloatArray:
        """Corrected specific force ``matrix @ (raw - bias)``; shape (..., 3), m/s²."""
        return _apply(
            self.accel_matrix, self.accel_bias_m_s2, accel_raw_m_s2, "accel", self._identity[1]
        )

    def apply_mag(self, mag_raw_t: npt.ArrayLike) -> FloatArray:
        """Corrected magnetic field ``soft_iron @ (raw - hard_iron)``; shape (..., 3), tesla."""
        return _apply(self.mag_soft_iron, self.mag_hard_iron_t, mag_raw_t, "mag", self._identity[2])


# --- noise model ----------------------------------------------------------------------------


class NoiseModelError(ValueError):
    """A noise parameter is malformed (wrong shape, negative, non-finite)."""


def _axes(value: object, name: str, *, positive: bool = False) -> FloatArray:
    try:
        arr = np.broadcast_to(np.asarray(value, dtype=np.float64), (3,)).copy()
    except (TypeError, ValueError) as exc:
        raise NoiseModelError(f"{name}: expected a number or 3 numbers, got {value!r}") from exc
    if np.any(np.isnan(arr)):
        raise NoiseModelError(f"{name}: NaN is not a valid value")
    if positive and np.any(arr <= 0.0):
        raise NoiseModelError(f"{name}: expected > 0 (use inf for a random constant), got {arr}")
    if not positive and (np.any(arr < 0.0) or not np.all(np.isfinite(arr))):
        raise NoiseModelError(f"{name}: expected finite values >= 0, got {arr}")
    return arr


@dataclass(frozen=True, eq=False)
class NoiseModel:
    """Inertial sensor noise, per FLU axis, SI units.

    Every attribute is an ndarray of shape (3,) (a 0-d array given to the constructor is used for
    the three axes). Bias instability is modelled as a first-order Gauss-Markov process of
    steady-state deviation ``*_bias_instability_*`` and correlation time ``*_bias_tau_s``
    (``inf`` makes it a random constant); rate random walk adds a random-walk term on top;
    ``*_bias_sigma_*`` is the uncertainty of the turn-on bias (the initial covariance).

    Attributes
    ----------
    gyro_arw_rad_sqrt_s : angle random walk, rad/√s
    gyro_bias_instability_rad_s : Gauss-Markov σ, rad/s
    gyro_bias_tau_s : correlation time, s
    gyro_rrw_rad_s_sqrt_s : rate random walk, rad/s/√s
    accel_vrw_m_s_sqrt_s : velocity random walk, m/s/√s
    accel_bias_instability_m_s2 : Gauss-Markov σ, m/s²
    accel_bias_tau_s : correlation time, s
    accel_rrw_m_s2_sqrt_s : acceleration random walk, m/s²/√s
    gyro_bias_sigma_rad_s : turn-on gyro bias σ, rad/s
    accel_bias_sigma_m_s2 : turn-on accelerometer bias σ, m/s²
    """

    gyro_arw_rad_sqrt_s: FloatArray
    gyro_bias_instability_rad_s: FloatArray
    gyro_bias_tau_s: FloatArray
    accel_vrw_m_s_sqrt_s: FloatArray
    accel_bias_instability_m_s2: FloatArray
    accel_bias_tau_s: FloatArray
    gyro_bias_sigma_rad_s: FloatArray
    accel_bias_sigma_m_s2: FloatArray
    gyro_rrw_rad_s_sqrt_s: FloatArray = field(default_factory=_zeros3)
    accel_rrw_m_s2_sqrt_s: FloatArray = field(default_factory=_zeros3)

    def __post_init__(self) -> None:
        for name in (
            "gyro_arw_rad_sqrt_s",
            "gyro_bias_instability_rad_s",
            "accel_vrw_m_s_sqrt_s",
            "accel_bias_instability_m_s2",
            "gyro_bias_sigma_rad_s",
            "accel_bias_sigma_m_s2",
            "gyro_rrw_rad_s_sqrt_s",
            "accel_rrw_m_s2_sqrt_s",
        ):
            object.__setattr__(self, name, _axes(getattr(self, name), name))
        for name in ("gyro_bias_tau_s", "accel_bias_tau_s"):
            object.__setattr__(self, name, _axes(getattr(self, name), name, positive=True))

    @classmethod
    def from_conventional_units(
        cls,
        *,
        gyro_arw_deg_sqrt_h: npt.ArrayLike,
        gyro_bias_instability_deg_h: npt.ArrayLike,
        gyro_bias_tau_s: npt.ArrayLike,
        accel_vrw_m_s_sqrt_h: npt.ArrayLike,
        accel_bias_instability_mg: npt.ArrayLike,
        accel_bias_tau_s: npt.ArrayLike,
        gyro_bias_sigma_deg_h: npt.ArrayLike,
        accel_bias_sigma_mg: npt.ArrayLike,
        gyro_rrw_deg_h_sqrt_h: npt.ArrayLike = 0.0,
        accel_rrw_m_s_sqrt_h_per_h: npt.ArrayLike = 0.0,
    ) -> NoiseModel:
        """Build from datasheet/Allan units: deg/√h, deg/h, deg/h/√h, m/s/√h, mg, seconds.

        ``accel_rrw_m_s_sqrt_h_per_h`` is the acceleration random walk in m/s²/√h.
        """
        return cls(
            gyro_arw_rad_sqrt_s=arw_deg_sqrt_h_to_rad_sqrt_s(gyro_arw_deg_sqrt_h),
            gyro_bias_instability_rad_s=deg_h_to_rad_s(gyro_bias_instability_deg_h),
            gyro_bias_tau_s=np.asarray(gyro_bias_tau_s, dtype=np.float64),
            accel_vrw_m_s_sqrt_s=vrw_m_s_sqrt_h_to_m_s_sqrt_s(accel_vrw_m_s_sqrt_h),
            accel_bias_instability_m_s2=mg_to_m_s2(accel_bias_instability_mg),
            accel_bias_tau_s=np.asarray(accel_bias_tau_s, dtype=np.float64),
            gyro_bias_sigma_rad_s=deg_h_to_rad_s(gyro_bias_sigma_deg_h),
            accel_bias_sigma_m_s2=mg_to_m_s2(accel_bias_sigma_mg),
            gyro_rrw_rad_s_sqrt_s=rrw_deg_h_sqrt_h_to_rad_s_sqrt_s(gyro_rrw_deg_h_sqrt_h),
            accel_rrw_m_s2_sqrt_s=vrw_m_s_sqrt_h_to_m_s_sqrt_s(accel_rrw_m_s_sqrt_h_per_h),
        )

    @classmethod
    def gx2(cls) -> NoiseModel:
        """Placeholder profile for a MicroStrain 3DM-GX2 (consumer/industrial MEMS).

        The GX2 datasheet was not found (docs/gx2-protocol.md §14), so these are class values,
        to be replaced by an Allan analysis of the unit: turn-on gyro bias 0.2 deg/s (the
        quoted "bias stability"), ARW 3.5 deg/√h (ADXRS-class rate noise ≈ 0.06 °/s/√Hz),
        bias instability 20 deg/h over 300 s; accelerometer turn-on bias 5 mg (half the
        quoted ±10 mg), VRW 0.12 m/s/√h (≈ 200 µg/√Hz), bias instability 0.5 mg over 100 s.
        """
        return cls.from_conventional_units(
            gyro_arw_deg_sqrt_h=3.5,
            gyro_bias_instability_deg_h=20.0,
            gyro_bias_tau_s=300.0,
            accel_vrw_m_s_sqrt_h=0.12,
            accel_bias_instability_mg=0.5,
            accel_bias_tau_s=100.0,
            gyro_bias_sigma_deg_h=0.2 * 3600.0,
            accel_bias_sigma_mg=5.0,
        )

    @classmethod
    def tactical(cls) -> NoiseModel:
        """Generic tactical-grade IMU (FOG/high-end MEMS): gyro bias 1 deg/h, ARW 0.05 deg/√h,
        instability 0.1 deg/h over 1 h; accelerometer bias 1 mg, VRW 0.03 m/s/√h, instability
        0.05 mg over 1 h. Gyrocompassing works with this class."""
        return cls.from_conventional_units(
            gyro_arw_deg_sqrt_h=0.05,
            gyro_bias_instability_deg_h=0.1,
            gyro_bias_tau_s=3600.0,
            accel_vrw_m_s_sqrt_h=0.03,
            accel_bias_instability_mg=0.05,
            accel_bias_tau_s=3600.0,
            gyro_bias_sigma_deg_h=1.0,
            accel_bias_sigma_mg=1.0,
        )

    def gyro_white_std_rad_s(self, dt_s: float) -> FloatArray:
        """Standard deviation of one rate sample averaged over ``dt_s``: ARW/√dt; (3,) rad/s."""
        return np.asarray(self.gyro_arw_rad_sqrt_s / math.sqrt(dt_s), dtype=np.float64)

    def accel_white_std_m_s2(self, dt_s: float) -> FloatArray:
        """Standard deviation of one specific-force sample over ``dt_s``: VRW/√dt; (3,) m/s²."""
        return np.asarray(self.accel_vrw_m_s_sqrt_s / math.sqrt(dt_s), dtype=np.float64)

    def gyro_bias_driving_psd(self) -> FloatArray:
        """Continuous PSD driving the gyro bias state, 2σ²/τ + RRW²; (3,) rad²/s³."""
        gm = gauss_markov_driving_psd(self.gyro_bias_instability_rad_s, self.gyro_bias_tau_s)
        return np.asarray(gm + self.gyro_rrw_rad_s_sqrt_s**2, dtype=np.float64)

    def accel_bias_driving_psd(self) -> FloatArray:
        """Continuous PSD driving the accelerometer bias state, 2σ²/τ + RRW²; (3,) m²/s⁵."""
        gm = gauss_markov_driving_psd(self.accel_bias_instability_m_s2, self.accel_bias_tau_s)
        return np.asarray(gm + self.accel_rrw_m_s2_sqrt_s**2, dtype=np.float64)
