"""Measurement models for the error-state EKF: ZUPT, position hold, ZARU, magnetic heading.

Each model gives the innovation ``y``, its Jacobian ``H`` and noise covariance ``R``, with
the innovation written as *computed minus measured*, so that ``y ~ H x + noise`` for the
error state of :mod:`inalign_core.error_model` (errors ``computed - true``, phi angle with
``C_nb_true = (I + [phi x]) C_nb_computed``, residual biases ``true - estimated``).

The models are the usual stationary-aiding set: zero velocity as in PSINS ``alignvn`` and
OpenShoe, position hold as a zero-lever-arm position fix, zero angular rate as a direct
gyro-bias observation with Earth rate (PX4 PR #21691), and a tilt-compensated magnetometer
heading with the exact Jacobian with respect to the phi angle.

The models are compiled kernels filling ``H``, ``R`` and ``y`` in place (the Navigator's
loop calls them); the functions without ``_kernel`` wrap them as a :class:`Measurement`
for callers in Python.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from inalign_core import earth
from inalign_core.error_model import N_BASE, N_WITH_SCALE
from inalign_core.jit import kernel
from inalign_core.types import FloatArray

# Below this horizontal share of the magnetic field (|B_h| / |B|) the heading is undefined
# (the field is within about 3 degrees of vertical, or the reading is zero).
MIN_HORIZONTAL_FRACTION = 0.05
_MIN_HORIZONTAL_FRACTION2 = MIN_HORIZONTAL_FRACTION**2
_OMEGA_E = earth.OMEGA_E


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
    """

    name: str
    innovation: FloatArray
    H: FloatArray
    R: FloatArray


def _check_n(n_states: int) -> None:
    if n_states not in (N_BASE, N_WITH_SCALE):
        raise AidingError(f"n_states must be {N_BASE} or {N_WITH_SCALE}, got {n_states}")


def _vector3(a: npt.ArrayLike, name: str) -> FloatArray:
    arr = np.asarray(a, dtype=np.float64)
    if arr.shape != (3,):
        raise AidingError(f"{name} must have shape (3,), got {arr.shape}")
    return arr


def _positive(value: float, name: str) -> float:
    if not value > 0.0 or not math.isfinite(value):
        raise AidingError(f"{name} must be positive and finite, got {value}")
    return float(value)


def _arrays(m: int, n: int) -> tuple[FloatArray, FloatArray, FloatArray]:
    return np.zeros((m, n)), np.zeros((m, m)), np.zeros(m)


def zero_velocity(
    v_enu_m_s: npt.ArrayLike, sigma_m_s: float, n_states: int = N_BASE
) -> Measurement:
    """Zero-velocity update (ZUPT, :func:`zero_velocity_kernel`), dimension 3.

    Parameters
    ----------
    v_enu_m_s : (3,) computed velocity, m/s
    sigma_m_s : standard deviation of the residual motion (vibration, sway), m/s
    n_states : 16 or 22
    """
    _check_n(n_states)
    v = _vector3(v_enu_m_s, "v_enu_m_s")
    H, R, y = _arrays(3, n_states)
    zero_velocity_kernel(v, _positive(sigma_m_s, "sigma_m_s") ** 2, H, R, y)
    return Measurement("zupt", y, H, R)


def position_hold(
    pos_enu_m: npt.ArrayLike,
    pos_hold_enu_m: npt.ArrayLike,
    sigma_m: float,
    n_states: int = N_BASE,
) -> Measurement:
    """Position hold (:func:`position_hold_kernel`), dimension 3.

    Parameters
    ----------
    pos_enu_m : (3,) computed position, m
    pos_hold_enu_m : (3,) held position in the same local ENU frame, m
    sigma_m : standard deviation of the position hold, m
    n_states : 16 or 22
    """
    _check_n(n_states)
    offset = _vector3(pos_enu_m, "pos_enu_m") - _vector3(pos_hold_enu_m, "pos_hold_enu_m")
    H, R, y = _arrays(3, n_states)
    position_hold_kernel(offset, _positive(sigma_m, "sigma_m") ** 2, H, R, y)
    return Measurement("position_hold", y, H, R)


def zero_angular_rate(
    gyro_corrected_flu_rad_s: npt.ArrayLike,
    C_enu_flu: npt.ArrayLike,
    lat_rad: float,
    sigma_rad_s: float | npt.ArrayLike,
    n_states: int = N_BASE,
) -> Measurement:
    """Zero angular rate update (ZARU, :func:`zero_angular_rate_kernel`), dimension 3.

    Parameters
    ----------
    gyro_corrected_flu_rad_s : (3,) gyro reading after bias (and scale) correction, rad/s
    C_enu_flu : (3, 3) computed attitude
    lat_rad : latitude, rad
    sigma_rad_s : standard deviation of the reading at rest, scalar or per axis (3,): the
        white noise of a rate averaged over ``T`` seconds is ``ARW / sqrt(T)``; add any
        vibration; rad/s
    n_states : 16 or 22
    """
    _check_n(n_states)
    w = _vector3(gyro_corrected_flu_rad_s, "gyro_corrected_flu_rad_s")
    var = np.asarray(sigma_rad_s, dtype=np.float64) ** 2 * np.ones(3)
    if not (np.isfinite(var).all() and (var > 0.0).all()):
        raise AidingError(f"sigma_rad_s must be positive and finite, got {sigma_rad_s!r}")
    H, R, y = _arrays(3, n_states)
    C = np.ascontiguousarray(C_enu_flu, dtype=np.float64)
    zero_angular_rate_kernel(w, C, float(lat_rad), var, H, R, y)
    return Measurement("zaru", y, H, R)


def magnetic_heading(
    mag_flu: npt.ArrayLike,
    C_enu_flu: npt.ArrayLike,
    declination_rad: float,
    sigma_rad: float,
    n_states: int = N_BASE,
    mag_bias_rad: float = 0.0,
) -> Measurement:
    """Magnetometer heading (:func:`magnetic_heading_kernel`), dimension 1.

    Parameters
    ----------
    mag_flu : (3,) calibrated magnetometer reading (hard and soft iron removed), tesla
    C_enu_flu : (3, 3) computed attitude
    declination_rad : magnetic declination, east positive, rad (0: "north" is magnetic north)
    sigma_rad : heading standard deviation, rad
    n_states : 16 or 22
    mag_bias_rad : the estimate of the magnetic reference's error, rad

    Raises
    ------
    AidingError
        If the field is (nearly) vertical or zero, so that no heading can be formed.
    """
    _check_n(n_states)
    m_b = _vector3(mag_flu, "mag_flu")
    H, R, y = _arrays(1, n_states)
    C = np.ascontiguousarray(C_enu_flu, dtype=np.float64)
    variance = _positive(sigma_rad, "sigma_rad") ** 2
    usable = magnetic_heading_kernel(
        m_b, C, float(declination_rad) + float(mag_bias_rad), variance, H, R, y
    )
    if not usable:
        raise AidingError(
            "magnetic field is (nearly) vertical or zero; no heading can be formed "
            f"(field in ENU {(C @ m_b).tolist()})"
        )
    return Measurement("mag_heading", y, H, R)


@kernel
def zero_velocity_kernel(
    v: FloatArray, variance: float, H: FloatArray, R: FloatArray, y: FloatArray
) -> None:
    """ZUPT: the unit is at rest, so the true velocity is zero. ``y = v_computed - 0``,
    ``H = [0 I 0 0 0]``, ``R = variance I``."""
    H[:, :] = 0.0
    R[:, :] = 0.0
    for a in range(3):
        H[a, 3 + a] = 1.0
        R[a, a] = variance
        y[a] = v[a]


@kernel
def position_hold_kernel(
    offset: FloatArray, variance: float, H: FloatArray, R: FloatArray, y: FloatArray
) -> None:
    """Position hold: the unit stays where it came to rest. ``y`` = the computed position's
    ENU offset from the held one, ``H = [I 0 0 0 0]``, ``R = variance I``."""
    H[:, :] = 0.0
    R[:, :] = 0.0
    for a in range(3):
        H[a, a] = 1.0
        R[a, a] = variance
        y[a] = offset[a]


@kernel
def zero_angular_rate_kernel(
    w_corr: FloatArray,
    C: FloatArray,
    lat: float,
    variance: FloatArray,
    H: FloatArray,
    R: FloatArray,
    y: FloatArray,
) -> None:
    """ZARU: at rest the gyro senses only Earth rate.

    ``y = w_corrected - C_bn_computed w_ie^n``. With the corrected rate ``w + db (+ diag(w)
    ds)`` and ``C_bn_computed = C_bn (I + [phi x])``, the innovation is ``db + C_bn [w_ie x]
    phi (+ diag(C_bn w_ie) ds)``: a direct observation of the residual gyro bias, with the
    Earth-rate attitude coupling kept (small, about 7e-5 rad/s per rad, but exact).
    ``variance`` (3,) per axis, rad²/s².
    """
    n = H.shape[1]
    H[:, :] = 0.0
    R[:, :] = 0.0
    wi1, wi2 = _OMEGA_E * math.cos(lat), _OMEGA_E * math.sin(lat)
    for a in range(3):
        w_ie_b = C[1, a] * wi1 + C[2, a] * wi2
        y[a] = w_corr[a] - w_ie_b
        H[a, 9 + a] = 1.0
        # C_bn [w_ie x], [w_ie x] = [[0, -wi2, wi1], [wi2, 0, 0], [-wi1, 0, 0]]
        H[a, 6] = C[1, a] * wi2 - C[2, a] * wi1
        H[a, 7] = -C[0, a] * wi2
        H[a, 8] = C[0, a] * wi1
        if n == 22:
            H[a, 15 + a] = w_ie_b
        R[a, a] = variance[a]


@kernel
def magnetic_heading_kernel(
    m_b: FloatArray,
    C: FloatArray,
    declination: float,
    variance: float,
    H: FloatArray,
    R: FloatArray,
    y: FloatArray,
) -> bool:
    """Magnetometer heading: the field's azimuth in the computed frame versus magnetic north.

    Magnetic north lies ``declination`` (the configured one plus the estimate of the
    reference's error) east of true north, i.e. at ENU azimuth ``pi/2 - declination``. The
    innovation is ``wrap(azimuth(C_nb m_b) - (pi/2 - declination))``, computed yaw minus
    magnetometer yaw: ``y = -phi_U - d_mag``, with ``d_mag`` the reference's residual error
    (the last state). The update corrects heading only: the tilt also turns the projected
    field (by up to ``tan I`` times the tilt error, I the inclination), but the level
    comes from the accelerometer alone; that share of the heading error is constant like
    the reference's and is counted in its sigma, not fed to the tilt. Returns False
    (nothing written) when the field is (nearly) vertical or zero, so that no heading can
    be formed.
    """
    me = C[0, 0] * m_b[0] + C[0, 1] * m_b[1] + C[0, 2] * m_b[2]
    mn = C[1, 0] * m_b[0] + C[1, 1] * m_b[1] + C[1, 2] * m_b[2]
    mu = C[2, 0] * m_b[0] + C[2, 1] * m_b[1] + C[2, 2] * m_b[2]
    h2 = me * me + mn * mn
    total2 = h2 + mu * mu
    if not math.isfinite(total2) or h2 <= _MIN_HORIZONTAL_FRACTION2 * total2 or total2 == 0.0:
        return False
    d = math.atan2(mn, me) - (0.5 * math.pi - declination)
    two_pi = 2.0 * math.pi
    y[0] = d - two_pi * math.floor(d / two_pi + 0.5)
    H[:, :] = 0.0
    H[0, 8] = -1.0
    H[0, H.shape[1] - 1] = -1.0
    R[0, 0] = variance
    return True


@kernel
def gravity_reaction_kernel(
    f_corr: FloatArray,
    C: FloatArray,
    gravity: float,
    variance: float,
    H: FloatArray,
    R: FloatArray,
    y: FloatArray,
) -> None:
    """At rest the specific force is the reaction to gravity: ``y = C_nb f_corrected - (0, 0,
    g)`` in ENU.

    With ``f_corrected = f + db (+ diag(f) ds)`` and ``C_nb_computed = (I - [phi x]) C_nb``,
    ``y = f^n x phi + C_nb db (+ C_nb diag(f) ds)``: the term the velocity error integrates
    at rest. Used as a test, not an update: a rest whose specific force fails its gate is
    an acceleration the static detector could not see (a slow horizontal acceleration
    hardly changes ``|f|``). ``variance`` of each component of the mean reading, (m/s²)².
    """
    n = H.shape[1]
    H[:, :] = 0.0
    R[:, :] = 0.0
    for a in range(3):
        y[a] = C[a, 0] * f_corr[0] + C[a, 1] * f_corr[1] + C[a, 2] * f_corr[2]
        R[a, a] = variance
        for j in range(3):
            H[a, 12 + j] = C[a, j]
            if n == 22:
                H[a, 18 + j] = C[a, j] * f_corr[j]
    y[2] -= gravity
    # (0, 0, g) x phi = (-g phi_N, g phi_E, 0)
    H[0, 7] = -gravity
    H[1, 6] = gravity
