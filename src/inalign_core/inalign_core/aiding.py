"""Measurement models for the error-state EKF: ZUPT, position hold, ZARU, magnetic heading.

Each model returns a :class:`Measurement` ``(innovation, H, R)`` with the innovation
written as *computed minus measured*, so that ``innovation ~ H x + noise`` for the error
state of :mod:`inalign_core.error_model` (errors ``computed - true``, phi angle with
``C_nb_true = (I + [phi x]) C_nb_computed``, residual biases ``true - estimated``).

The models are the stationary-aiding set of the INS reference (§1.3): zero velocity as in
PSINS ``alignvn`` and OpenShoe, position hold as a zero-lever-arm position fix, zero angular
rate as a direct gyro-bias observation with Earth rate (PX4 PR #21691), and a tilt-compensated
magnetometer heading with the exact Jacobian with respect to the phi angle.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from inalign_core import earth
from inalign_core.error_model import (
    ATT,
    GYRO_BIAS,
    GYRO_SCALE,
    N_BASE,
    N_WITH_SCALE,
    POS,
    VEL,
)
from inalign_core.types import FloatArray

# Below this horizontal share of the magnetic field (|B_h| / |B|) the heading is undefined
# (the field is within about 3 degrees of vertical, or the reading is zero).
_MIN_HORIZONTAL_FRACTION = 0.05


_EYE3 = np.eye(3)


class AidingError(ValueError):
    """A measurement cannot be formed from the given inputs (wrong shape, unusable data)."""


@dataclass(frozen=True)
class Measurement:
    """One linearised measurement of the error state.

    Attributes
    ----------
    name : short identifier ("zupt", "position_hold", "zaru", "mag_heading")
    innovation : (m,) computed minus measured, in the measurement's unit
    H : (m, n) Jacobian of the innovation with respect to the error state
    R : (m, m) measurement noise covariance
    cross_covariance : (n, m) or None; ``E[w v^T]`` between the process noise ``w`` of the
        prediction just made and this measurement's noise ``v``, when both come from the
        same sensor samples (ZARU: the gyro noise that drove the attitude over the interval
        is the noise of the averaged rate). Only valid as the first update after a predict.
    """

    name: str
    innovation: FloatArray
    H: FloatArray
    R: FloatArray
    cross_covariance: FloatArray | None = None


def _check_n(n_states: int) -> None:
    if n_states not in (N_BASE, N_WITH_SCALE):
        raise AidingError(f"n_states must be {N_BASE} or {N_WITH_SCALE}, got {n_states}")


def _vector3(a: FloatArray, name: str) -> FloatArray:
    arr = np.asarray(a, dtype=np.float64)
    if arr.shape != (3,):
        raise AidingError(f"{name} must have shape (3,), got {arr.shape}")
    return arr


def _positive(value: float, name: str) -> float:
    if not value > 0.0 or not math.isfinite(value):
        raise AidingError(f"{name} must be positive and finite, got {value}")
    return float(value)


@lru_cache(maxsize=8)
def _selector(n_states: int, start: int) -> FloatArray:
    """Read-only ``[0 .. I3 .. 0]`` picking three consecutive states."""
    H = np.zeros((3, n_states))
    H[:, start : start + 3] = np.eye(3)
    H.flags.writeable = False
    return H


@lru_cache(maxsize=64)
def _isotropic_r(sigma: float) -> FloatArray:
    R = np.eye(3) * sigma * sigma
    R.flags.writeable = False
    return R


def zero_velocity(v_enu_m_s: FloatArray, sigma_m_s: float, n_states: int = N_BASE) -> Measurement:
    """Zero-velocity update (ZUPT): the unit is at rest, so the true velocity is zero.

    ``z = v_computed - 0``, ``H = [0 I 0 0 0]``.

    Parameters
    ----------
    v_enu_m_s : (3,) computed velocity, m/s
    sigma_m_s : standard deviation of the residual motion (vibration, sway), m/s
    n_states : 15 or 21

    Returns
    -------
    Measurement of dimension 3
    """
    _check_n(n_states)
    v = _vector3(v_enu_m_s, "v_enu_m_s")
    return Measurement(
        "zupt",
        v.copy(),
        _selector(n_states, VEL.start),
        _isotropic_r(_positive(sigma_m_s, "sigma_m_s")),
    )


def position_hold(
    pos_enu_m: FloatArray, pos_hold_enu_m: FloatArray, sigma_m: float, n_states: int = N_BASE
) -> Measurement:
    """Position hold: the unit stays where it was when it came to rest.

    ``z = pos_computed - pos_hold`` (both in the same local ENU frame), ``H = [I 0 0 0 0]``.

    Parameters
    ----------
    pos_enu_m : (3,) computed position, m
    pos_hold_enu_m : (3,) held position, m
    sigma_m : standard deviation of the position hold, m
    n_states : 15 or 21

    Returns
    -------
    Measurement of dimension 3
    """
    _check_n(n_states)
    z = _vector3(pos_enu_m, "pos_enu_m") - _vector3(pos_hold_enu_m, "pos_hold_enu_m")
    return Measurement(
        "position_hold",
        z,
        _selector(n_states, POS.start),
        _isotropic_r(_positive(sigma_m, "sigma_m")),
    )


def zero_angular_rate(
    gyro_corrected_flu_rad_s: FloatArray,
    C_enu_flu: FloatArray,
    lat_rad: float,
    sigma_rad_s: float | FloatArray,
    n_states: int = N_BASE,
    *,
    cross_covariance: FloatArray | None = None,
) -> Measurement:
    """Zero angular rate update (ZARU): at rest the gyro senses only Earth rate.

    ``z = (gyro_measured - bias_est) - C_bn_computed w_ie^n``. With the corrected rate
    ``w + db (+ diag(w) ds)`` and ``C_bn_computed = C_bn (I + [phi x])``, the innovation is
    ``db + C_bn [w_ie x] phi (+ diag(C_bn w_ie) ds)``: a direct observation of the residual
    gyro bias, with the Earth-rate attitude coupling kept (it is small, about 7e-5 rad/s per
    rad, but exact).

    Parameters
    ----------
    gyro_corrected_flu_rad_s : (3,) gyro reading after bias (and scale) correction, rad/s
    C_enu_flu : (3, 3) computed attitude
    lat_rad : latitude, rad
    sigma_rad_s : standard deviation of the reading at rest, scalar or per axis (3,): the
        white noise of a rate averaged over ``T`` seconds is ``ARW / sqrt(T)``; add any
        vibration; rad/s
    n_states : 15 or 21
    cross_covariance : (n, 3) correlation of the reading's noise with the process noise of
        the last prediction (see
        :meth:`inalign_core.error_model.ErrorModel.gyro_noise_cross_covariance`), or None

    Returns
    -------
    Measurement of dimension 3
    """
    _check_n(n_states)
    w = _vector3(gyro_corrected_flu_rad_s, "gyro_corrected_flu_rad_s")
    C = np.asarray(C_enu_flu, dtype=np.float64)
    cl, sl = math.cos(lat_rad), math.sin(lat_rad)
    w_ie = np.array([0.0, earth.OMEGA_E * cl, earth.OMEGA_E * sl])
    w_ie_b = C.T @ w_ie
    H = np.zeros((3, n_states))
    H[:, GYRO_BIAS] = _EYE3
    # C_bn [w_ie x]
    wx = np.array([[0.0, -w_ie[2], w_ie[1]], [w_ie[2], 0.0, 0.0], [-w_ie[1], 0.0, 0.0]])
    H[:, ATT] = np.dot(C.T, wx)
    if n_states == N_WITH_SCALE:
        H[:, GYRO_SCALE] = np.diag(w_ie_b)
    var = np.asarray(sigma_rad_s, dtype=np.float64) ** 2 * np.ones(3)
    if not (np.isfinite(var).all() and (var > 0.0).all()):
        raise AidingError(f"sigma_rad_s must be positive and finite, got {sigma_rad_s!r}")
    if cross_covariance is not None and cross_covariance.shape != (n_states, 3):
        raise AidingError(
            f"cross_covariance must have shape ({n_states}, 3), got {cross_covariance.shape}"
        )
    return Measurement("zaru", w - w_ie_b, H, np.diag(var), cross_covariance)


def field_azimuth_rad(mag_flu: FloatArray, C_enu_flu: FloatArray) -> float:
    """ENU azimuth (from east, counter-clockwise) of the horizontal magnetic field.

    The body-frame reading is rotated into ENU with the computed attitude (tilt
    compensation and heading at once); the result is ``atan2(B_N, B_E)``.

    Parameters
    ----------
    mag_flu : (3,) calibrated magnetometer reading, any unit (tesla)
    C_enu_flu : (3, 3) attitude

    Returns
    -------
    float, rad in (-pi, pi]
    """
    m = np.asarray(C_enu_flu, dtype=np.float64) @ np.asarray(mag_flu, dtype=np.float64)
    return math.atan2(float(m[1]), float(m[0]))


def magnetic_heading(
    mag_flu: FloatArray,
    C_enu_flu: FloatArray,
    declination_rad: float,
    sigma_rad: float,
    n_states: int = N_BASE,
) -> Measurement:
    """Magnetometer heading: the field's azimuth in the computed frame versus magnetic north.

    Magnetic north lies ``declination`` east of true north, i.e. at ENU azimuth
    ``pi/2 - declination``. The innovation is ``wrap(azimuth(C_nb m_b) - (pi/2 -
    declination))``, which equals computed yaw minus magnetometer yaw. Since
    ``C_nb_computed m_b = (I - [phi x]) m^n``, the exact Jacobian with respect to phi is
    ``d az / d m^n @ [m^n x] = [m_U m_E, m_U m_N, -(m_E^2 + m_N^2)] / (m_E^2 + m_N^2)``:
    the last entry is the yaw error, the first two the tilt-to-heading coupling through the
    field's inclination (``tan I``).

    Parameters
    ----------
    mag_flu : (3,) calibrated magnetometer reading (hard and soft iron removed), tesla
    C_enu_flu : (3, 3) computed attitude
    declination_rad : magnetic declination, east positive, rad (0: "north" is magnetic north)
    sigma_rad : heading standard deviation, rad
    n_states : 15 or 21

    Returns
    -------
    Measurement of dimension 1

    Raises
    ------
    AidingError
        If the field is (nearly) vertical or zero, so that no heading can be formed.
    """
    _check_n(n_states)
    m_b = _vector3(mag_flu, "mag_flu")
    m = np.asarray(C_enu_flu, dtype=np.float64) @ m_b
    me, mn, mu = float(m[0]), float(m[1]), float(m[2])
    h2 = me * me + mn * mn
    total2 = h2 + mu * mu
    if not math.isfinite(total2) or h2 <= (_MIN_HORIZONTAL_FRACTION**2) * total2 or total2 == 0.0:
        raise AidingError(
            "magnetic field is (nearly) vertical or zero; no heading can be formed "
            f"(field in ENU {m.tolist()})"
        )
    az = math.atan2(mn, me)
    z = math.remainder(az - (0.5 * math.pi - declination_rad), 2.0 * math.pi)
    H = np.zeros((1, n_states))
    H[0, ATT] = [mu * me / h2, mu * mn / h2, -1.0]
    R = np.array([[_positive(sigma_rad, "sigma_rad") ** 2]])
    return Measurement("mag_heading", np.array([z]), H, R)
