"""WGS-84 Earth model: normal gravity, Earth rate, radii of curvature, geodetic <-> ECEF <-> ENU.

Constants and the normal-gravity formula are those of NIMA TR8350.2, "Department of Defense
World Geodetic System 1984" (3rd ed., 2000), §3-4; radii and transport rate as in Groves,
"Principles of GNSS, Inertial, and Multisensor Integrated Navigation Systems" (2nd ed.),
§2.4 and §5.4, written for the ENU navigation frame as in PSINS.

Latitude and longitude are geodetic, in radians; heights are ellipsoidal, in metres. Every
function is vectorised over leading dimensions. A local ENU frame is the east-north-up
tangent frame at a reference point ``lla0 = [lat0_rad, lon0_rad, h0_m]``.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from inalign_core.types import FloatArray, stack_last

A = 6378137.0
"""Semi-major axis, m."""
F = 1.0 / 298.257223563
"""Flattening."""
B = A * (1.0 - F)
"""Semi-minor axis, m."""
E2 = F * (2.0 - F)
"""First eccentricity squared."""
OMEGA_E = 7.2921151467e-5
"""Earth rotation rate, rad/s."""
GM = 3.986004418e14
"""Geocentric gravitational constant (with atmosphere), m^3/s^2."""

GAMMA_E = 9.7803253359
"""Normal gravity at the equator on the ellipsoid, m/s^2."""
GAMMA_P = 9.8321849378
"""Normal gravity at the poles on the ellipsoid, m/s^2."""

_K_SOMIGLIANA = B * GAMMA_P / (A * GAMMA_E) - 1.0
_M = OMEGA_E**2 * A**2 * B / GM


def _f64(a: npt.ArrayLike) -> FloatArray:
    return np.asarray(a, dtype=np.float64)


def _as_vectors(a: npt.ArrayLike, name: str) -> FloatArray:
    arr = _f64(a)
    if arr.ndim == 0 or arr.shape[-1] != 3:
        raise ValueError(f"{name} must have shape (..., 3), got {arr.shape}")
    return arr


def gravity(lat_rad: npt.ArrayLike, h_m: npt.ArrayLike) -> FloatArray:
    """Magnitude of WGS-84 normal gravity (gravitation plus centrifugal) at a point.

    Somigliana's closed formula on the ellipsoid, then the second-order height correction
    ``γ(h) = γ0 [1 - 2/a (1 + f + m - 2 f sin²φ) h + 3 h²/a²]`` (TR8350.2 eq. 4-1, 4-3).

    Parameters
    ----------
    lat_rad : array_like, shape (...), geodetic latitude, rad
    h_m : array_like, shape (...), ellipsoidal height, m (broadcast against ``lat_rad``)

    Returns
    -------
    ndarray, shape (...), m/s^2
    """
    s2 = np.sin(_f64(lat_rad)) ** 2
    h = _f64(h_m)
    g0 = GAMMA_E * (1.0 + _K_SOMIGLIANA * s2) / np.sqrt(1.0 - E2 * s2)
    return _f64(g0 * (1.0 - 2.0 / A * (1.0 + F + _M - 2.0 * F * s2) * h + 3.0 * h * h / A**2))


def gravity_at(lat_rad: float, h_m: float) -> float:
    """:func:`gravity` at one point, on floats (also compiled: it is written in the subset of
    Python numba compiles)."""
    sl = math.sin(lat_rad)
    s2 = sl * sl
    g0 = GAMMA_E * (1.0 + _K_SOMIGLIANA * s2) / math.sqrt(1.0 - E2 * s2)
    return g0 * (1.0 - 2.0 / A * (1.0 + F + _M - 2.0 * F * s2) * h_m + 3.0 * h_m * h_m / A**2)


def gravity_enu(lat_rad: npt.ArrayLike, h_m: npt.ArrayLike) -> FloatArray:
    """Normal gravity vector in ENU, ``[0, 0, -g]``.

    Parameters
    ----------
    lat_rad : array_like, shape (...), rad
    h_m : array_like, shape (...), m

    Returns
    -------
    ndarray, shape (..., 3), m/s^2
    """
    g = gravity(lat_rad, h_m)
    out = np.zeros((*g.shape, 3))
    out[..., 2] = -g
    return out


def earth_rate_enu(lat_rad: npt.ArrayLike) -> FloatArray:
    """Earth rotation rate resolved in ENU, ``[0, Ω cos φ, Ω sin φ]``.

    Parameters
    ----------
    lat_rad : array_like, shape (...), rad

    Returns
    -------
    ndarray, shape (..., 3), rad/s
    """
    lat = _f64(lat_rad)
    return stack_last(0.0, OMEGA_E * np.cos(lat), OMEGA_E * np.sin(lat))


def radii(lat_rad: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Meridian and prime-vertical radii of curvature.

    ``rm = a (1 - e²) / (1 - e² sin²φ)^(3/2)``, ``rn = a / sqrt(1 - e² sin²φ)``.

    Parameters
    ----------
    lat_rad : array_like, shape (...), rad

    Returns
    -------
    rm, rn : ndarray, shape (...), m
    """
    w2 = 1.0 - E2 * np.sin(_f64(lat_rad)) ** 2
    rn = A / np.sqrt(w2)
    rm = rn * (1.0 - E2) / w2
    return _f64(rm), _f64(rn)


def transport_rate_enu(
    lat_rad: npt.ArrayLike, h_m: npt.ArrayLike, v_enu: npt.ArrayLike
) -> FloatArray:
    """Rotation rate of the ENU frame over the Earth due to velocity (ω_en^n).

    ``[-vn/(rm+h), ve/(rn+h), ve tan φ/(rn+h)]``.

    Parameters
    ----------
    lat_rad : array_like, shape (...), rad
    h_m : array_like, shape (...), m
    v_enu : array_like, shape (..., 3), m/s

    Returns
    -------
    ndarray, shape (..., 3), rad/s
    """
    lat = _f64(lat_rad)
    h = _f64(h_m)
    v = _as_vectors(v_enu, "v_enu")
    rm, rn = radii(lat)
    ve, vn = v[..., 0], v[..., 1]
    return stack_last(-vn / (rm + h), ve / (rn + h), ve * np.tan(lat) / (rn + h))


def lla_to_ecef(lat_rad: npt.ArrayLike, lon_rad: npt.ArrayLike, h_m: npt.ArrayLike) -> FloatArray:
    """Earth-centred Earth-fixed coordinates of geodetic points.

    Parameters
    ----------
    lat_rad, lon_rad : array_like, shape (...), rad
    h_m : array_like, shape (...), m

    Returns
    -------
    ndarray, shape (..., 3), m
    """
    lat = _f64(lat_rad)
    lon = _f64(lon_rad)
    h = _f64(h_m)
    _, rn = radii(lat)
    cl = np.cos(lat)
    return stack_last(
        (rn + h) * cl * np.cos(lon),
        (rn + h) * cl * np.sin(lon),
        (rn * (1.0 - E2) + h) * np.sin(lat),
    )


def ecef_to_lla(xyz_m: npt.ArrayLike) -> FloatArray:
    """Geodetic coordinates of ECEF points.

    Bowring's formula iterated on the reduced latitude (three passes reach machine precision
    for any point outside a few kilometres of the Earth's centre); height from the
    projection ``h = p cos φ + z sin φ - a sqrt(1 - e² sin²φ)``, which is well conditioned at
    every latitude including the poles.

    Parameters
    ----------
    xyz_m : array_like, shape (..., 3), m

    Returns
    -------
    ndarray, shape (..., 3), ``[lat_rad, lon_rad, h_m]``
    """
    xyz = _as_vectors(xyz_m, "xyz_m")
    x, y, z = xyz[..., 0], xyz[..., 1], xyz[..., 2]
    p = np.hypot(x, y)
    lon = np.arctan2(y, x)
    ep2 = E2 / (1.0 - E2)
    beta = np.arctan2(z, (1.0 - F) * p)
    lat = beta
    for _ in range(3):
        lat = np.arctan2(
            z + ep2 * B * np.sin(beta) ** 3,
            p - E2 * A * np.cos(beta) ** 3,
        )
        beta = np.arctan2((1.0 - F) * np.sin(lat), np.cos(lat))
    sl = np.sin(lat)
    h = p * np.cos(lat) + z * sl - A * np.sqrt(1.0 - E2 * sl * sl)
    return np.stack([lat, lon, h], axis=-1)


def _c_ecef_enu(lat0: float, lon0: float) -> FloatArray:
    """Rotation matrix whose columns are the east, north and up axes in ECEF."""
    sl, cl = np.sin(lat0), np.cos(lat0)
    so, co = np.sin(lon0), np.cos(lon0)
    return np.array(
        [
            [-so, -sl * co, cl * co],
            [co, -sl * so, cl * so],
            [0.0, cl, sl],
        ]
    )


def _reference(lla0: npt.ArrayLike) -> tuple[float, float, float]:
    ref = _f64(lla0)
    if ref.shape != (3,):
        raise ValueError(f"lla0 must have shape (3,) [lat_rad, lon_rad, h_m], got {ref.shape}")
    return float(ref[0]), float(ref[1]), float(ref[2])


class EnuFrame:
    """The local ENU frame at a reference point, for many conversions to it.

    Parameters
    ----------
    lla0 : array_like, shape (3,), reference point ``[lat_rad, lon_rad, h_m]``

    Attributes
    ----------
    origin_ecef : (3,) ECEF coordinates of the reference point, m
    c_ecef_enu : (3, 3) rotation with ``enu = (ecef - origin_ecef) @ c_ecef_enu``
    """

    def __init__(self, lla0: npt.ArrayLike) -> None:
        lat0, lon0, h0 = _reference(lla0)
        self.origin_ecef = lla_to_ecef(lat0, lon0, h0)
        self.c_ecef_enu = _c_ecef_enu(lat0, lon0)

    def from_lla(self, lla: npt.ArrayLike) -> FloatArray:
        """ENU coordinates (..., 3) m of geodetic points (..., 3) ``[lat_rad, lon_rad, h_m]``."""
        pts = _as_vectors(lla, "lla")
        d = lla_to_ecef(pts[..., 0], pts[..., 1], pts[..., 2]) - self.origin_ecef
        return _f64(d @ self.c_ecef_enu)


def lla_to_enu(lla: npt.ArrayLike, lla0: npt.ArrayLike) -> FloatArray:
    """Coordinates of geodetic points in the local ENU frame at ``lla0``.

    Parameters
    ----------
    lla : array_like, shape (..., 3), ``[lat_rad, lon_rad, h_m]``
    lla0 : array_like, shape (3,), reference point ``[lat_rad, lon_rad, h_m]``

    Returns
    -------
    ndarray, shape (..., 3), ``[east, north, up]`` m
    """
    return EnuFrame(lla0).from_lla(lla)


def enu_to_lla(enu_m: npt.ArrayLike, lla0: npt.ArrayLike) -> FloatArray:
    """Geodetic coordinates of points given in the local ENU frame at ``lla0``.

    Parameters
    ----------
    enu_m : array_like, shape (..., 3), ``[east, north, up]`` m
    lla0 : array_like, shape (3,), reference point ``[lat_rad, lon_rad, h_m]``

    Returns
    -------
    ndarray, shape (..., 3), ``[lat_rad, lon_rad, h_m]``
    """
    enu = _as_vectors(enu_m, "enu_m")
    lat0, lon0, h0 = _reference(lla0)
    xyz = lla_to_ecef(lat0, lon0, h0) + enu @ _c_ecef_enu(lat0, lon0).T
    return ecef_to_lla(xyz)
