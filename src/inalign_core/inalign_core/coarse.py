"""Coarse alignment at rest: leveling, tilt-compensated magnetic heading, double-vector (TRIAD).

Leveling. At rest the specific force is ``f^n = [0, 0, g]`` (ENU, up), so in the body
``f^b = C_enu_flu^T f^n = g [-sin θ, sin φ cos θ, cos φ cos θ]`` for
``C_enu_flu = Rz(ψ) Ry(θ) Rx(φ)`` (REP-103, FLU), which gives::

    roll  φ = atan2(f_y, f_z)
    pitch θ = atan2(-f_x, sqrt(f_y² + f_z²))

Heading. The body field rotated into the level frame, ``m^h = Ry(θ) Rx(φ) m^b``, differs
from the ENU field ``m^n = Rz(ψ) m^h`` by the yaw only. Magnetic north lies at a compass
bearing equal to the declination D (positive east), i.e. at an ENU angle ``π/2 - D`` from
east, so::

    ψ = π/2 - D - atan2(m^h_y, m^h_x)

(Groves 2nd ed. §6.1.1, written for ENU/FLU; the same cross-product construction as Fusion's
``FusionCompass`` and imu_tools' stateless orientation). A tilt error δ couples into the
heading as about ``δ tan I`` (I the inclination).

Double vector. Gravity and Earth rate are known in ENU and measured in the body; the TRIAD
construction (Black 1964; PSINS ``dv2atti``) gives ``C_enu_flu`` with the primary vector
(specific force) matched exactly. It needs a gyro that senses Earth rate: see
:func:`analytic_alignment` for the criterion, and :func:`alignment_floors` for the static
limits (PSINS ``test_align_methods_compare``: ``φ_E = -∇_N/g``, ``φ_N = ∇_E/g``,
``φ_U = -ε_E/(ω_ie cos L)``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from inalign_core import earth
from inalign_core.imu import NoiseModel, rad_s_to_deg_h
from inalign_core.rotation import dcm_to_quat, euler_to_quat
from inalign_core.types import FloatArray

# A horizontal field component below this share of the field leaves no usable heading (the
# field is vertical near the magnetic poles, or the magnetometer reads nonsense).
_MIN_HORIZONTAL_FIELD_SHARE = 1e-3

# Two reference vectors closer than this angle (sine) to parallel do not define an attitude.
_MIN_SINE = 1e-6


class CoarseAlignmentError(ValueError):
    """The static data cannot give an attitude (zero, non-finite or parallel vectors)."""


def _vectors(a: npt.ArrayLike, name: str) -> FloatArray:
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim == 0 or arr.shape[-1] != 3:
        raise CoarseAlignmentError(f"{name} must have shape (..., 3), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise CoarseAlignmentError(f"{name} contains NaN or Inf")
    return arr


def level(accel_mean_m_s2: npt.ArrayLike) -> FloatArray:
    """Roll and pitch from the mean specific force at rest.

    Parameters
    ----------
    accel_mean_m_s2 : array_like, shape (..., 3)
        Mean specific force in FLU, m/s² (about +g on the axis pointing up).

    Returns
    -------
    ndarray, shape (..., 2), ``[roll, pitch]`` rad
    """
    f = _vectors(accel_mean_m_s2, "accel_mean_m_s2")
    if np.any(np.linalg.norm(f, axis=-1) == 0.0):
        raise CoarseAlignmentError("mean specific force is zero: no gravity to level on")
    roll = np.arctan2(f[..., 1], f[..., 2])
    pitch = np.arctan2(-f[..., 0], np.hypot(f[..., 1], f[..., 2]))
    return np.stack([roll, pitch], axis=-1)


def _level_frame_field(mag: FloatArray, roll: FloatArray, pitch: FloatArray) -> FloatArray:
    """``Ry(pitch) Rx(roll) m``: the body field in the yaw-only frame; (..., 3)."""
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    my_r = cr * mag[..., 1] - sr * mag[..., 2]
    mz_r = sr * mag[..., 1] + cr * mag[..., 2]
    return np.stack([cp * mag[..., 0] + sp * mz_r, my_r, -sp * mag[..., 0] + cp * mz_r], axis=-1)


def _wrap(angle: FloatArray) -> FloatArray:
    """Wrap to (-π, π]."""
    return np.asarray(np.pi - np.mod(np.pi - angle, 2.0 * np.pi), dtype=np.float64)


def magnetic_yaw(
    mag_mean_t: npt.ArrayLike,
    roll_rad: npt.ArrayLike,
    pitch_rad: npt.ArrayLike,
    declination_rad: float = 0.0,
) -> FloatArray:
    """ENU yaw (true north referenced) from a calibrated magnetic field and the level angles.

    Parameters
    ----------
    mag_mean_t : array_like, shape (..., 3)
        Mean magnetic field in FLU, tesla (hard/soft iron already removed).
    roll_rad, pitch_rad : array_like, shape (...), rad
    declination_rad : float
        Magnetic declination, positive east, rad (0: yaw is referenced to magnetic north).

    Returns
    -------
    ndarray, shape (...), yaw in (-π, π], rad (0 = x east, counter-clockwise)
    """
    m = _vectors(mag_mean_t, "mag_mean_t")
    h = _level_frame_field(m, np.asarray(roll_rad, np.float64), np.asarray(pitch_rad, np.float64))
    horizontal = np.hypot(h[..., 0], h[..., 1])
    if np.any(horizontal <= _MIN_HORIZONTAL_FIELD_SHARE * np.linalg.norm(m, axis=-1)):
        raise CoarseAlignmentError(
            "magnetic field has (almost) no horizontal component: no magnetic heading"
        )
    return _wrap(0.5 * np.pi - declination_rad - np.arctan2(h[..., 1], h[..., 0]))


@dataclass(frozen=True, eq=False)
class CoarseAlignment:
    """Leveling plus magnetic heading.

    Attributes
    ----------
    q_enu_flu : ndarray, shape (..., 4)
    roll_rad, pitch_rad, yaw_rad : ndarray, shape (...), rad (REP-103; yaw true north
        referenced if the declination was given)
    inclination_rad : ndarray, shape (...), rad
        Dip of the measured field below the horizontal (positive down), from the same data;
        a tilt error δ becomes a heading error of about ``δ tan I``.
    """

    q_enu_flu: FloatArray
    roll_rad: FloatArray
    pitch_rad: FloatArray
    yaw_rad: FloatArray
    inclination_rad: FloatArray


def coarse_alignment(
    accel_mean_m_s2: npt.ArrayLike, mag_mean_t: npt.ArrayLike, declination_rad: float = 0.0
) -> CoarseAlignment:
    """Attitude from the mean specific force and magnetic field of a static window.

    Parameters
    ----------
    accel_mean_m_s2 : array_like, shape (..., 3), FLU, m/s²
    mag_mean_t : array_like, shape (..., 3), FLU, tesla (calibrated)
    declination_rad : float, positive east, rad

    Returns
    -------
    CoarseAlignment
    """
    rp = level(accel_mean_m_s2)
    roll, pitch = rp[..., 0], rp[..., 1]
    m = _vectors(mag_mean_t, "mag_mean_t")
    yaw = magnetic_yaw(m, roll, pitch, declination_rad)
    h = _level_frame_field(m, roll, pitch)
    inclination = np.arctan2(-h[..., 2], np.hypot(h[..., 0], h[..., 1]))
    return CoarseAlignment(
        q_enu_flu=euler_to_quat(roll, pitch, yaw),
        roll_rad=roll,
        pitch_rad=pitch,
        yaw_rad=yaw,
        inclination_rad=np.asarray(inclination, dtype=np.float64),
    )


def triad(
    ref1: npt.ArrayLike, ref2: npt.ArrayLike, body1: npt.ArrayLike, body2: npt.ArrayLike
) -> FloatArray:
    """Rotation ``C_ref_body`` from two vectors known in both frames (TRIAD, PSINS dv2atti).

    The first vector is matched exactly; the second only fixes the rotation about it.

    Parameters
    ----------
    ref1, ref2 : array_like, shape (..., 3), the vectors in the reference frame
    body1, body2 : array_like, shape (..., 3), the same vectors measured in the body frame

    Returns
    -------
    ndarray, shape (..., 3, 3), with ``ref ≈ C @ body``
    """

    def frame(v1: FloatArray, v2: FloatArray, what: str) -> FloatArray:
        n1 = np.linalg.norm(v1, axis=-1, keepdims=True)
        cross = np.cross(v1, v2)
        nc = np.linalg.norm(cross, axis=-1, keepdims=True)
        if np.any(n1 == 0.0) or np.any(
            nc <= _MIN_SINE * n1 * np.linalg.norm(v2, axis=-1)[..., None]
        ):
            raise CoarseAlignmentError(f"{what} vectors are zero or parallel: no attitude")
        t1 = v1 / n1
        t2 = cross / nc
        t3 = np.cross(t1, t2)
        return np.stack([t1, t2, t3], axis=-1)  # columns

    m_ref = frame(_vectors(ref1, "ref1"), _vectors(ref2, "ref2"), "reference")
    m_body = frame(_vectors(body1, "body1"), _vectors(body2, "body2"), "body")
    return np.asarray(m_ref @ np.swapaxes(m_body, -1, -2), dtype=np.float64)


@dataclass(frozen=True)
class AlignmentFloors:
    """Limits of static self-alignment (PSINS form, ENU steady state), all in rad.

    Attributes
    ----------
    level_floor_rad : largest turn-on accelerometer bias σ / g (a horizontal bias is a tilt)
    level_noise_rad : VRW / (g √T), the noise part after averaging T seconds
    heading_floor_rad : largest turn-on gyro bias σ / (ω_ie cos L) (gyrocompass; > 1 means
        no heading at all)
    heading_noise_rad : ARW / (ω_ie cos L √T)
    """

    level_floor_rad: float
    level_noise_rad: float
    heading_floor_rad: float
    heading_noise_rad: float


def alignment_floors(
    noise: NoiseModel, lat_rad: float, duration_s: float, gravity_m_s2: float | None = None
) -> AlignmentFloors:
    """Theoretical floors of a static alignment of ``duration_s`` at latitude ``lat_rad``.

    The axes that end up horizontal are not known in advance, so the largest per-axis σ is
    used. ``gravity_m_s2`` defaults to WGS-84 normal gravity at the latitude, height 0.
    """
    if not (math.isfinite(duration_s) and duration_s > 0.0):
        raise CoarseAlignmentError(f"duration_s must be positive, got {duration_s}")
    g = float(earth.gravity(lat_rad, 0.0)) if gravity_m_s2 is None else gravity_m_s2
    w_h = earth.OMEGA_E * abs(math.cos(lat_rad))
    root_t = math.sqrt(duration_s)
    with np.errstate(divide="ignore"):
        return AlignmentFloors(
            level_floor_rad=float(np.max(noise.accel_bias_sigma_m_s2)) / g,
            level_noise_rad=float(np.max(noise.accel_vrw_m_s_sqrt_s)) / (g * root_t),
            heading_floor_rad=float(np.max(noise.gyro_bias_sigma_rad_s) / np.float64(w_h)),
            heading_noise_rad=float(np.max(noise.gyro_arw_rad_sqrt_s) / np.float64(w_h * root_t)),
        )


@dataclass(frozen=True, eq=False)
class AnalyticAlignment:
    """Outcome of the double-vector alignment.

    Attributes
    ----------
    usable : bool
        False when Earth rate cannot be seen through the gyro errors (or the data disagree
        with a unit at rest); then there is no attitude.
    reason : str
        Why, with the numbers (deg/h), in one line.
    q_enu_flu : ndarray, shape (4,), or None when not usable
    heading_sigma_rad : float
        ``σ_ω / (ω_ie cos L)``, the 1-σ heading error the gyro errors allow (small-angle).
    earth_rate_horizontal_rad_s : float
        ``ω_ie cos L``.
    gyro_error_rad_s : float
        σ_ω, the error of one horizontal component of the averaged rate.
    floors : AlignmentFloors
    """

    usable: bool
    reason: str
    q_enu_flu: FloatArray | None
    heading_sigma_rad: float
    earth_rate_horizontal_rad_s: float
    gyro_error_rad_s: float
    floors: AlignmentFloors


def analytic_alignment(
    accel_mean_m_s2: npt.ArrayLike,
    gyro_mean_rad_s: npt.ArrayLike,
    lat_rad: float,
    noise: NoiseModel,
    duration_s: float,
    *,
    n_sigma: float = 3.0,
    gravity_m_s2: float | None = None,
) -> AnalyticAlignment:
    """Attitude from gravity and Earth rate (static double-vector alignment), if the gyro can.

    Criterion. The heading comes from the horizontal Earth rate ``ω_h = ω_ie cos L``. Each
    horizontal component of the averaged rate is off by the gyro bias (turn-on σ_b of the
    noise model; a calibrated unit passes a smaller one) and by white noise ``ARW/√T``:
    ``σ_ω = sqrt(σ_b² + ARW²/T)`` (largest axis). The alignment is usable when
    ``n_sigma · σ_ω < ω_h`` (heading 1-σ below ``1/n_sigma`` rad, 19° for 3), and when the
    measured rate magnitude agrees with ω_ie within ``n_sigma · √3 · σ_ω`` (otherwise the unit
    moved or the bias exceeds the model). A GX2-class gyro (0.2 deg/s = 720 deg/h against
    ω_h = 10.6 deg/h at 45°) fails by a factor of two hundred.

    Parameters
    ----------
    accel_mean_m_s2 : array_like, shape (3,), mean specific force, FLU, m/s²
    gyro_mean_rad_s : array_like, shape (3,), mean angular rate, FLU, rad/s
    lat_rad : float, geodetic latitude, rad
    noise : NoiseModel
    duration_s : float, averaging time of the means, s
    n_sigma : float
    gravity_m_s2 : float, optional (for the floors; WGS-84 at the latitude by default)

    Returns
    -------
    AnalyticAlignment
    """
    f = _vectors(accel_mean_m_s2, "accel_mean_m_s2")
    w = _vectors(gyro_mean_rad_s, "gyro_mean_rad_s")
    if f.shape != (3,) or w.shape != (3,):
        raise CoarseAlignmentError("analytic_alignment takes one mean vector of shape (3,) each")
    if not -0.5 * math.pi <= lat_rad <= 0.5 * math.pi:
        raise CoarseAlignmentError(f"latitude must be within ±π/2 rad, got {lat_rad}")
    floors = alignment_floors(noise, lat_rad, duration_s, gravity_m_s2)
    w_h = earth.OMEGA_E * math.cos(lat_rad)
    bias = float(np.max(noise.gyro_bias_sigma_rad_s))
    white = float(np.max(noise.gyro_arw_rad_sqrt_s)) / math.sqrt(duration_s)
    sigma = math.hypot(bias, white)
    heading_sigma = sigma / w_h if w_h > 0.0 else math.inf

    def deg_h(x: float) -> str:
        return f"{float(rad_s_to_deg_h(x)):.3g} deg/h"

    def result(usable: bool, reason: str, q: FloatArray | None) -> AnalyticAlignment:
        return AnalyticAlignment(usable, reason, q, heading_sigma, w_h, sigma, floors)

    if not n_sigma * sigma < w_h:
        return result(
            False,
            f"unusable: horizontal Earth rate {deg_h(w_h)} is not above {n_sigma:g} x the gyro "
            f"error {deg_h(sigma)} (bias {deg_h(bias)}, noise {deg_h(white)} over "
            f"{duration_s:g} s); heading must come from the magnetometer",
            None,
        )
    measured = float(np.linalg.norm(w))
    if abs(measured - earth.OMEGA_E) > n_sigma * math.sqrt(3.0) * sigma:
        return result(
            False,
            f"unusable: measured rate {deg_h(measured)} differs from Earth rate "
            f"{deg_h(earth.OMEGA_E)} by more than the gyro error allows (moving, or bias "
            f"above the noise model)",
            None,
        )
    c = triad(np.array([0.0, 0.0, 1.0]), earth.earth_rate_enu(lat_rad), f, w)
    return result(
        True,
        f"usable: horizontal Earth rate {deg_h(w_h)} against gyro error {deg_h(sigma)}, "
        f"heading sigma {math.degrees(heading_sigma):.2g} deg",
        dcm_to_quat(c),
    )
