"""Overlapping Allan deviation of inertial sensor records and the noise parameters read from it.

The Allan variance of a rate record ``y`` (gyro rad/s or accelerometer m/s²) sampled at
``τ0 = 1/f`` is computed from its integral ``θ_k = τ0 Σ_{i<k} y_i`` (``θ_0 = 0``, N + 1 points)
with every overlapping cluster (IEEE Std 952-1997 Annex C; NIST SP 1065 eq. 11)::

    σ²(m τ0) = Σ_{k=0}^{N-2m} (θ_{k+2m} - 2 θ_{k+m} + θ_k)² / (2 (m τ0)² (N + 1 - 2m))

The parameters are read from the log-log curve with the IEEE Std 952 Annex C conventions:

* white noise (angle / velocity random walk) ``N``: the line of slope -1/2 through the part of
  the curve left of its minimum whose local slope is -1/2, read at τ = 1 s (``σ = N/√τ``);
* bias instability ``B = σ_min / 0.664`` (``0.664 = √(2 ln 2 / π)``, the flicker-noise floor;
  imu_utils divides the same way, allan_variance_ros reports the raw minimum), with the τ of
  the minimum; the minimum is the lowest point before the curve first rises 10 % above its
  running minimum, so the fall after a Gauss-Markov bump does not count as the floor;
* rate random walk ``K``: the line of slope +1/2 through the points right of the minimum that
  have risen at least twice above it (white part removed), read at τ = 3 s
  (``σ = K √(τ/3)``);
* Gauss-Markov σ and correlation time from the value and τ of the minimum:
  :func:`gauss_markov_from_minimum`.

Units: for a gyro record in rad/s, ``N`` is rad/√s, ``B`` rad/s, ``K`` rad/s/√s; for an
accelerometer record in m/s², m/s/√s, m/s², m/s²/√s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from inalign_core import imu
from inalign_core.types import FloatArray

BIAS_INSTABILITY_FACTOR = math.sqrt(2.0 * math.log(2.0) / math.pi)
"""Allan deviation of flicker rate noise of coefficient B is ``0.664 B`` (IEEE Std 952)."""

# The Allan deviation of a first-order Gauss-Markov process peaks at T = 1.8926 τc; the
# white-noise share of the curve at its minimum falls from 1/2 to 0 on (0, _X_PEAK).
_X_PEAK = 1.892567

# A white + Gauss-Markov curve has a local minimum only for T_min/τc below this value (where
# x² g'(x) peaks; the white share there is 0.271). A lower share (a flatter floor, as flicker
# noise makes) is clamped to it: τc ≈ T_min.
_X_MIN_LIMIT = 1.0102

# Below this ratio T_min/τc the white + Gauss-Markov minimum is indistinguishable from a
# white + rate-random-walk one (the white share there is above 0.48, within the ~5 % scatter of
# an Allan estimate): τc is then reported as inf.
_X_IDENTIFIABLE = 0.1

# Points at least this factor above the floor (right of it) are read as rate random walk.
_RRW_RISE = 2.0

# A rise of the curve by this factor above its running minimum ends the search for the floor.
_RISE_FACTOR = 1.1

# Local log-log slope accepted as the -1/2 (white noise) line, measured over ±2 grid points
# (a factor ~2.5 in τ at 10 points per decade).
_SLOPE_TOLERANCE = 0.15
_SLOPE_SPAN = 2


class AllanError(ValueError):
    """The record cannot be analysed (too short, non-finite values, bad rate)."""


@dataclass(frozen=True, eq=False)
class AllanDeviation:
    """Overlapping Allan deviation of one multi-axis record.

    Attributes
    ----------
    tau_s : ndarray, shape (K,)
        Cluster times, s (``m / sample_rate_hz`` for integer m).
    adev : ndarray, shape (K, A)
        Allan deviation per axis, in the unit of the input rate.
    clusters : ndarray, shape (K,)
        Number of overlapping cluster differences that entered each value (N + 1 - 2m).
    sample_rate_hz : float
    n_samples : int
    """

    tau_s: FloatArray
    adev: FloatArray
    clusters: FloatArray
    sample_rate_hz: float
    n_samples: int


@dataclass(frozen=True, eq=False)
class AllanFit:
    """Noise parameters read from an Allan curve, one value per axis (arrays of shape (A,)).

    Attributes
    ----------
    white_noise : N of the -1/2 line read at 1 s, rate·√s (rad/√s or m/s/√s)
    bias_instability : ``σ_min / 0.664``, rate unit (rad/s or m/s²)
    bias_instability_tau_s : τ of the minimum, s
    floor_reached : False where the minimum is the longest τ computed (the curve is still
        falling, so ``bias_instability`` is only an upper bound)
    rate_random_walk : K of the +1/2 line read at 3 s, rate/√s; NaN where the curve does not
        rise to twice its floor
    gauss_markov_sigma : steady-state σ of the Gauss-Markov bias model, rate unit
    correlation_time_s : its correlation time, s; inf where the curve does not show it
    """

    white_noise: FloatArray
    bias_instability: FloatArray
    bias_instability_tau_s: FloatArray
    floor_reached: npt.NDArray[np.bool_]
    rate_random_walk: FloatArray
    gauss_markov_sigma: FloatArray
    correlation_time_s: FloatArray


@dataclass(frozen=True, eq=False)
class GyroAllanReport:
    """Gyro parameters in conventional units, per axis (arrays of shape (3,))."""

    arw_deg_sqrt_h: FloatArray
    bias_instability_deg_h: FloatArray
    bias_instability_tau_s: FloatArray
    rrw_deg_h_sqrt_h: FloatArray
    gauss_markov_sigma_deg_h: FloatArray
    correlation_time_s: FloatArray


@dataclass(frozen=True, eq=False)
class AccelAllanReport:
    """Accelerometer parameters in conventional units, per axis (arrays of shape (3,))."""

    vrw_m_s_sqrt_h: FloatArray
    bias_instability_mg: FloatArray
    bias_instability_tau_s: FloatArray
    rrw_m_s2_sqrt_h: FloatArray
    gauss_markov_sigma_mg: FloatArray
    correlation_time_s: FloatArray


def cluster_sizes(n_samples: int, points_per_decade: int = 10, min_clusters: int = 9) -> FloatArray:
    """Log-spaced integer cluster sizes m = 1 ... n_samples // min_clusters.

    ``min_clusters`` bounds the longest cluster so that at least that many independent
    clusters fit in the record (the relative error of σ there is about ``1/√(2(n/m - 1))``,
    25 % for 9).

    Returns
    -------
    ndarray, shape (K,), float values of the unique integers m, increasing
    """
    if points_per_decade < 1 or min_clusters < 3:
        raise AllanError("points_per_decade must be >= 1 and min_clusters >= 3")
    m_max = n_samples // min_clusters
    if m_max < 1:
        raise AllanError(
            f"record of {n_samples} samples is too short for an Allan analysis "
            f"(need at least {min_clusters})"
        )
    decades = math.log10(m_max)
    count = max(1, math.ceil(decades * points_per_decade) + 1)
    m = np.unique(np.round(np.logspace(0.0, decades, count)))
    return np.asarray(m, dtype=np.float64)


def allan_deviation(
    rate: npt.ArrayLike,
    sample_rate_hz: float,
    *,
    points_per_decade: int = 10,
    min_clusters: int = 9,
    cluster_m: npt.ArrayLike | None = None,
) -> AllanDeviation:
    """Overlapping Allan deviation at log-spaced cluster times.

    Parameters
    ----------
    rate : array_like, shape (N,) or (N, A)
        Rate samples (rad/s, m/s², any unit), evenly spaced, one row per sample.
    sample_rate_hz : float
    points_per_decade : int
        Density of the log-spaced cluster times.
    min_clusters : int
        The longest cluster time is ``N / min_clusters`` samples.
    cluster_m : array_like of int, optional
        Explicit cluster sizes in samples (overrides the two previous arguments).

    Returns
    -------
    AllanDeviation
        ``adev`` has shape (K, A); a 1-D input is one axis (A = 1).
    """
    y = np.asarray(rate, dtype=np.float64)
    if y.ndim == 1:
        y = y[:, None]
    if y.ndim != 2:
        raise AllanError(f"rate must have shape (N,) or (N, A), got {y.shape}")
    if not (math.isfinite(sample_rate_hz) and sample_rate_hz > 0.0):
        raise AllanError(f"sample_rate_hz must be a positive number, got {sample_rate_hz}")
    if not np.all(np.isfinite(y)):
        raise AllanError("rate contains NaN or Inf; remove or fill the bad samples first")
    n = y.shape[0]
    if cluster_m is None:
        m_values = cluster_sizes(n, points_per_decade, min_clusters)
    else:
        m_values = np.unique(np.asarray(cluster_m, dtype=np.float64))
        if m_values.size == 0 or m_values[0] < 1 or np.any(m_values != np.round(m_values)):
            raise AllanError("cluster_m must hold positive integers")
        if 2 * int(m_values[-1]) > n:
            raise AllanError(f"cluster of {int(m_values[-1])} samples is too long for {n}")
    dt = 1.0 / sample_rate_hz
    # The mean rate leaves every second difference unchanged; removing it keeps θ small, so the
    # differences do not cancel digits away.
    theta = np.zeros((n + 1, y.shape[1]))
    np.cumsum((y - y.mean(axis=0)) * dt, axis=0, out=theta[1:])
    adev = np.empty((m_values.size, y.shape[1]))
    clusters = np.empty(m_values.size)
    for i, mf in enumerate(m_values):
        m = int(mf)
        count = n + 1 - 2 * m
        d = theta[2 * m :] - 2.0 * theta[m : n + 1 - m]
        d += theta[:count]
        tau = m * dt
        adev[i] = np.sqrt(np.einsum("ij,ij->j", d, d) / (2.0 * tau * tau * count))
        clusters[i] = count
    return AllanDeviation(
        tau_s=m_values * dt,
        adev=adev,
        clusters=clusters,
        sample_rate_hz=float(sample_rate_hz),
        n_samples=n,
    )


def gauss_markov_allan_variance(x: FloatArray) -> FloatArray:
    """Allan variance of a unit first-order Gauss-Markov process at T = x τc, in σ² units.

    ``σ²(T) = (2 σ² τc / T) [1 - τc/(2T) (3 - 4 e^{-T/τc} + e^{-2T/τc})]`` (IEEE Std 952,
    Table C.2 with q = 2σ²/τc); the series is used for small x, where the bracket cancels.
    """
    x = np.asarray(x, dtype=np.float64)
    small = x < 1e-2
    xs = np.where(small, 1.0, x)
    exact = (2.0 / xs) * (1.0 - (3.0 - 4.0 * np.exp(-xs) + np.exp(-2.0 * xs)) / (2.0 * xs))
    series = x * (2.0 / 3.0) - x * x / 2.0 + (7.0 / 30.0) * x**3 - x**4 / 12.0
    return np.asarray(np.where(small, series, exact), dtype=np.float64)


def _white_share_at_minimum(x: float) -> float:
    """Share of white noise in the Allan variance at the minimum of white + Gauss-Markov.

    At the minimum ``N²/T² = d(σ_GM²)/dT``; with ``g(x)`` the unit GM Allan variance the share
    ``(N²/T) / σ²_min`` equals ``x g'(x) / (x g'(x) + g(x))``: 1/2 as x -> 0 (the GM looks like
    a rate random walk) and 0 at the GM peak.
    """
    h = 1e-6 * x
    g = float(gauss_markov_allan_variance(np.array(x))[()])
    dg = float(
        (
            gauss_markov_allan_variance(np.array(x + h))
            - gauss_markov_allan_variance(np.array(x - h))
        )[()]
    ) / (2.0 * h)
    return x * dg / (x * dg + g)


def gauss_markov_from_minimum(
    white_noise: float, adev_min: float, tau_min_s: float
) -> tuple[float, float]:
    """Gauss-Markov σ and correlation time that put the Allan minimum where it is measured.

    The curve is modelled as white noise ``N`` (known from the -1/2 line) plus a first-order
    Gauss-Markov bias (σ, τc) whose unit Allan variance is ``g(x)``, ``x = T/τc``. The minimum
    lies where the white fall cancels the GM rise, and there the white share of the variance,
    ``R = N² / (T_min σ²_min)``, equals ``x g'(x) / (x g'(x) + g(x))``: a monotonic function of
    ``x = T_min/τc`` alone. The measured R therefore gives x (root finding), then
    ``τc = T_min / x`` and, from the value of the minimum, ``σ² = σ²_min (1 - R) / g(x)``.

    Limits: such a minimum exists only for x < 1.01 (R > 0.271); a lower share, as a flat
    flicker floor gives, is clamped to x = 1.01, i.e. ``τc ≈ T_min`` and
    ``σ ≈ 1.7 σ_min √(1 - R)`` (the common "correlation time = τ of the floor" rule). For
    x < 0.1 (R > 0.48) the minimum is white noise meeting a random walk and τc is not
    visible: ``(B, inf)`` is returned, ``B = σ_min / 0.664``.

    Parameters
    ----------
    white_noise : N, rate·√s
    adev_min : σ at the minimum, rate unit
    tau_min_s : τ of the minimum, s

    Returns
    -------
    sigma : float, rate unit
    tau_c_s : float, s (inf when not identifiable)
    """
    b = adev_min / BIAS_INSTABILITY_FACTOR
    if not (white_noise > 0.0 and adev_min > 0.0 and tau_min_s > 0.0):
        return b, math.inf
    share = white_noise**2 / (tau_min_s * adev_min**2)
    if share >= _white_share_at_minimum(_X_IDENTIFIABLE):
        return b, math.inf
    x_hi = _X_MIN_LIMIT
    if share <= _white_share_at_minimum(x_hi):
        x = x_hi
    else:
        from scipy.optimize import brentq  # here: scipy.optimize takes 0.4 s to import

        x = float(
            brentq(lambda t: _white_share_at_minimum(t) - share, _X_IDENTIFIABLE, x_hi, xtol=1e-10)
        )
    g = float(gauss_markov_allan_variance(np.array(x))[()])
    # σ²_min = N²/T_min + σ² g(x)
    gm_var = adev_min**2 * (1.0 - share) / g
    return math.sqrt(gm_var), tau_min_s / x


def _local_slope(tau: FloatArray, adev: FloatArray) -> FloatArray:
    """Log-log slope at each point, over a baseline of ±_SLOPE_SPAN points (shorter at the ends):
    neighbouring points of a dense grid are too close for the scatter of the estimates."""
    n = tau.size
    idx = np.arange(n)
    lo = np.maximum(idx - _SLOPE_SPAN, 0)
    hi = np.minimum(idx + _SLOPE_SPAN, n - 1)
    log_t = np.log(tau)
    log_s = np.log(adev)
    with np.errstate(invalid="ignore", divide="ignore"):
        slope = (log_s[hi] - log_s[lo]) / (log_t[hi] - log_t[lo])
    return np.asarray(slope, dtype=np.float64)


def _fit_axis(
    tau: FloatArray, adev: FloatArray, clusters: FloatArray
) -> tuple[float, float, float, bool, float, float, float]:
    slope = _local_slope(tau, adev)
    # The floor is the running minimum up to the first clear rise above it: a Gauss-Markov
    # bump is followed by a fall (it looks like white noise at long τ), which may end lower
    # than the floor seen before the bump, but that is not the bias instability.
    running = np.minimum.accumulate(adev)
    rise = np.flatnonzero(adev > _RISE_FACTOR * running)
    end = int(rise[0]) if rise.size else tau.size
    i_min = int(np.argmin(adev[:end]))
    floor_reached = i_min < tau.size - 1
    # Weight by the number of independent clusters (~ n/m): the variance of log σ falls as m/n.
    weight = clusters / (tau / tau[0])

    white_sel = (np.abs(slope + 0.5) < _SLOPE_TOLERANCE) & (np.arange(tau.size) <= i_min)
    if not np.any(white_sel):
        # No -1/2 stretch: use the point whose slope comes closest to it, left of the minimum.
        left = np.abs(slope[: i_min + 1] + 0.5)
        white_sel = np.zeros(tau.size, dtype=bool)
        white_sel[int(np.nanargmin(left)) if np.any(np.isfinite(left)) else 0] = True
    log_n = np.log(adev[white_sel]) + 0.5 * np.log(tau[white_sel])
    white = float(np.exp(np.average(log_n, weights=weight[white_sel])))

    adev_min = float(adev[i_min])
    tau_min = float(tau[i_min])
    b = adev_min / BIAS_INSTABILITY_FACTOR
    if floor_reached:
        gm_sigma, tau_c = gauss_markov_from_minimum(white, adev_min, tau_min)
    else:
        gm_sigma, tau_c = b, math.inf

    # Where the curve has risen well above its floor, the variance is rate random walk to at
    # least 1 - 1/_RRW_RISE² (the white and floor terms are at most σ_min² there); the local
    # slope is too scattered at long τ to pick the +1/2 stretch reliably. A rise inside a
    # Gauss-Markov bump is the GM itself, so only τ beyond the bump counts when τc is known.
    start = tau_min if not math.isfinite(tau_c) else max(tau_min, 2.0 * _X_PEAK * tau_c)
    # The white part is known well; taking it out leaves random walk plus at most the floor.
    excess = adev**2 - white**2 / tau
    rrw_sel = (adev >= _RRW_RISE * adev_min) & (tau > start) & (excess > 0.0)
    if np.any(rrw_sel):
        log_k = 0.5 * np.log(3.0 * excess[rrw_sel] / tau[rrw_sel])
        rrw = float(np.exp(np.average(log_k, weights=weight[rrw_sel])))
    else:
        rrw = math.nan
    return white, b, tau_min, floor_reached, rrw, gm_sigma, tau_c


def fit_allan(curve: AllanDeviation) -> AllanFit:
    """Read white noise, bias instability, rate random walk and Gauss-Markov parameters.

    Parameters
    ----------
    curve : AllanDeviation with K >= 3 cluster times

    Returns
    -------
    AllanFit, arrays of shape (A,)
    """
    if curve.tau_s.size < 3:
        raise AllanError("the Allan curve needs at least 3 cluster times to be fitted")
    if not np.all(curve.adev > 0.0):
        raise AllanError("the Allan deviation is zero somewhere: the record is constant")
    rows = [
        _fit_axis(curve.tau_s, curve.adev[:, a], curve.clusters) for a in range(curve.adev.shape[1])
    ]
    cols = list(zip(*rows, strict=True))
    return AllanFit(
        white_noise=np.array(cols[0], dtype=np.float64),
        bias_instability=np.array(cols[1], dtype=np.float64),
        bias_instability_tau_s=np.array(cols[2], dtype=np.float64),
        floor_reached=np.array(cols[3], dtype=bool),
        rate_random_walk=np.array(cols[4], dtype=np.float64),
        gauss_markov_sigma=np.array(cols[5], dtype=np.float64),
        correlation_time_s=np.array(cols[6], dtype=np.float64),
    )


def _rrw_rad_s_sqrt_s_to_deg_h_sqrt_h(rrw_rad_s_sqrt_s: FloatArray) -> FloatArray:
    # imu.py holds only the forward conversion; it is linear, so its unit value is the factor.
    return np.asarray(rrw_rad_s_sqrt_s / imu.rrw_deg_h_sqrt_h_to_rad_s_sqrt_s(1.0))


def gyro_report(fit: AllanFit) -> GyroAllanReport:
    """Gyro fit (rad/s record) in deg/√h, deg/h, deg/h/√h."""
    return GyroAllanReport(
        arw_deg_sqrt_h=imu.arw_rad_sqrt_s_to_deg_sqrt_h(fit.white_noise),
        bias_instability_deg_h=imu.rad_s_to_deg_h(fit.bias_instability),
        bias_instability_tau_s=fit.bias_instability_tau_s.copy(),
        rrw_deg_h_sqrt_h=_rrw_rad_s_sqrt_s_to_deg_h_sqrt_h(fit.rate_random_walk),
        gauss_markov_sigma_deg_h=imu.rad_s_to_deg_h(fit.gauss_markov_sigma),
        correlation_time_s=fit.correlation_time_s.copy(),
    )


def accel_report(fit: AllanFit) -> AccelAllanReport:
    """Accelerometer fit (m/s² record) in m/s/√h, mg, m/s²/√h."""
    return AccelAllanReport(
        vrw_m_s_sqrt_h=imu.vrw_m_s_sqrt_s_to_m_s_sqrt_h(fit.white_noise),
        bias_instability_mg=imu.m_s2_to_mg(fit.bias_instability),
        bias_instability_tau_s=fit.bias_instability_tau_s.copy(),
        # m/s²/√s -> m/s²/√h is the same √h factor as for velocity random walk.
        rrw_m_s2_sqrt_h=imu.vrw_m_s_sqrt_s_to_m_s_sqrt_h(fit.rate_random_walk),
        gauss_markov_sigma_mg=imu.m_s2_to_mg(fit.gauss_markov_sigma),
        correlation_time_s=fit.correlation_time_s.copy(),
    )


def noise_model_from_allan(
    gyro: AllanFit,
    accel: AllanFit,
    *,
    gyro_bias_sigma_rad_s: npt.ArrayLike,
    accel_bias_sigma_m_s2: npt.ArrayLike,
) -> imu.NoiseModel:
    """Filter noise model from the gyro and accelerometer fits.

    White noise -> ARW/VRW; Gauss-Markov σ and τc -> bias instability and its correlation time
    (τc = inf, a random constant, where the curve does not show it); rate random walk -> RRW
    (0 where no +1/2 stretch was seen). The turn-on bias uncertainty is not visible in an Allan
    curve of one run, so it is an argument (datasheet or run-to-run statistics).

    Parameters
    ----------
    gyro, accel : AllanFit with 3 axes (FLU), from rad/s and m/s² records
    gyro_bias_sigma_rad_s : float or (3,), rad/s
    accel_bias_sigma_m_s2 : float or (3,), m/s²
    """
    for name, fit in (("gyro", gyro), ("accel", accel)):
        if fit.white_noise.shape != (3,):
            raise AllanError(f"{name} fit must have 3 axes, got {fit.white_noise.shape[0]}")
    return imu.NoiseModel(
        gyro_arw_rad_sqrt_s=gyro.white_noise,
        gyro_bias_instability_rad_s=gyro.gauss_markov_sigma,
        gyro_bias_tau_s=gyro.correlation_time_s,
        gyro_rrw_rad_s_sqrt_s=np.nan_to_num(gyro.rate_random_walk, nan=0.0),
        accel_vrw_m_s_sqrt_s=accel.white_noise,
        accel_bias_instability_m_s2=accel.gauss_markov_sigma,
        accel_bias_tau_s=accel.correlation_time_s,
        accel_rrw_m_s2_sqrt_s=np.nan_to_num(accel.rate_random_walk, nan=0.0),
        gyro_bias_sigma_rad_s=np.asarray(gyro_bias_sigma_rad_s, dtype=np.float64),
        accel_bias_sigma_m_s2=np.asarray(accel_bias_sigma_m_s2, dtype=np.float64),
    )
