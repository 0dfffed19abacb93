"""Sensor calibration from recordings: magnetometer ellipsoid fit, multi-position accelerometer.

Magnetometer (hard and soft iron). Turned through many orientations in a constant field, a
magnetometer with ``raw = S true + h`` draws the ellipsoid ``(x - h)ᵀ Q (x - h) = 1`` with
``Q ∝ S⁻ᵀ S⁻¹``. :func:`fit_ellipsoid` fits the general quadric
``a x² + b y² + c z² + 2f yz + 2g xz + 2h xy + 2p x + 2q y + 2r z + d = 0`` by least squares
under the constraint ``4J - I² = 1`` (``I = a + b + c``, ``J = ab + bc + ca - f² - g² - h²``),
which admits ellipsoids only (Q. Li and J. G. Griffiths, "Least squares ellipsoid specific
fitting", Proc. Geometric Modeling and Processing 2004, pp. 335-340: a generalised
eigenproblem of the 6×6 quadratic block). The centre is the hard iron; the soft-iron
correction is the symmetric square root of ``Q`` (a symmetric matrix has no rotation part,
which no rotation of the unit could reveal), scaled so that the corrected field keeps the
mean strength of the raw field about the centre. The constraint guarantees an ellipsoid only
when its shortest axis is at least half its longest, far beyond any magnetometer's soft iron.

Coverage. An ellipsoid is determined only by samples around all of it: a band (turns about
one axis) or a cap (small tilts) leaves some axes free. :func:`sphere_coverage` is the
fraction of equal-area cells of the unit sphere (bands of equal height in z, by Archimedes'
hat-box theorem equal in area, times equal sectors in azimuth) that hold at least one
direction; the fit refuses data below ``min_coverage`` of the corrected field directions.
Below about half of the sphere the centre of a cap of directions is poorly determined: the
hard-iron error grows quickly as the cap shrinks.

Accelerometer (multi-position test in the magnitude form of I. Skog and P. Händel,
"Calibration of a MEMS inertial measurement unit", XVIII IMEKO World Congress, 2006). At
rest the corrected specific force has the magnitude of gravity, so each rest ``k`` with mean
raw reading ``a_k`` gives one equation ``|A (a_k - b)| = g``. Magnitudes say
nothing about a rotation of the corrected frame, so ``A`` is taken symmetric (as for the soft
iron): 3 bias + 6 matrix unknowns, which need at least nine rests in well spread
orientations. With fewer, or orientations that do not determine the off-diagonal terms (six
faces: each axis up and down), only the bias and the three scale factors (``A`` diagonal) are
fitted; misalignment then stays zero (it enters the magnitudes of near-axis-aligned rests only
to second order, so the six unknowns are not disturbed by it). :func:`multi_position` solves
by Levenberg-Marquardt (scipy ``least_squares``) from the identity, and judges the geometry by
the dilution: the largest parameter standard deviation per unit error of a rest's magnitude,
from the Jacobian at the solution.

Gyro bias at rest. The mean rate of a rest is the bias plus Earth rate in body axes. The
vertical part of Earth rate, ``Ω sin(lat)`` along the body up direction (known from the
corrected accelerometer), is removed; the horizontal part, ``Ω cos(lat)`` along north (at
45°: 10.6 deg/h = 0.0029 deg/s), is not, because the heading of a rest is unknown (a
GX2-class gyro cannot find north, see ``coarse``). It stays in the estimate, reduced by
averaging when the rests face different directions; :func:`gyro_bias_at_rest` returns the
bound.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from inalign_core import earth
from inalign_core.types import FloatArray

COVERAGE_BANDS = 6
"""Bands of equal height in z of the coverage grid."""
COVERAGE_SECTORS = 12
"""Azimuth sectors of the coverage grid (72 cells of 4π/72 sr each)."""
DEFAULT_MIN_COVERAGE = 0.5
"""Least sphere coverage :func:`fit_ellipsoid` accepts by default."""
MIN_ORIENTATIONS = 6
"""Least distinct rest orientations for :func:`multi_position` (bias and scale factors)."""
MISALIGNMENT_RESTS = 9
"""Least rests (in well spread orientations) for the symmetric matrix, misalignment too."""
EARTH_FIELD_RANGE_T = (10e-6, 100e-6)
"""Field strengths a fit may end with: the Earth's is 22-67 µT, with margin for soft iron."""
DEFAULT_SEPARATION_RAD = math.radians(30.0)
"""Rests whose gravity directions are closer than this are one orientation."""
MAX_DILUTION = 10.0
"""Largest factor by which the rest geometry may amplify errors into the parameters."""


class CalibrationFitError(ValueError):
    """The data cannot give a calibration (too little coverage, too few orientations)."""


# --------------------------------------------------------------------------------------------
# Coverage


def sphere_coverage(
    directions: npt.ArrayLike,
    bands: int = COVERAGE_BANDS,
    sectors: int = COVERAGE_SECTORS,
) -> float:
    """Fraction of equal-area cells of the unit sphere that hold at least one direction.

    Parameters
    ----------
    directions : array_like, shape (N, 3)
        Vectors of any length (zero-length and non-finite rows are ignored).
    bands, sectors : int
        The grid: ``bands`` bands of equal height in z times ``sectors`` in azimuth.

    Returns
    -------
    float in [0, 1]
    """
    v = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
    norms = np.linalg.norm(v, axis=1)
    ok = np.isfinite(norms) & (norms > 0.0)
    if bands < 1 or sectors < 1:
        raise ValueError(f"need bands, sectors >= 1, got {bands}, {sectors}")
    if not np.any(ok):
        return 0.0
    u = v[ok] / norms[ok, None]
    band = np.minimum(np.floor((u[:, 2] + 1.0) * 0.5 * bands), bands - 1).astype(np.intp)
    azimuth = np.arctan2(u[:, 1], u[:, 0]) + math.pi  # [0, 2π]
    sector = np.minimum(np.floor(azimuth / (2.0 * math.pi) * sectors), sectors - 1)
    cells = np.unique(band * sectors + sector.astype(np.intp))
    return float(cells.size) / float(bands * sectors)


# --------------------------------------------------------------------------------------------
# Magnetometer


def drop_repeats(mag_t: npt.ArrayLike) -> FloatArray:
    """Samples (N, 3) without non-finite rows and without exact repeats of the previous row.

    A magnetometer slower than its publisher repeats its last reading; the repeats carry no
    information and would weight the poses where the unit lingered.
    """
    m = np.asarray(mag_t, dtype=np.float64).reshape(-1, 3)
    m = m[np.all(np.isfinite(m), axis=1)]
    if m.shape[0] == 0:
        return m
    new = np.concatenate(([True], np.any(m[1:] != m[:-1], axis=1)))
    return np.asarray(m[new], dtype=np.float64)


def field_strength_scatter(mag_t: npt.ArrayLike) -> tuple[float, float]:
    """Mean and standard deviation of the field strength ``|m|`` of samples (N, 3); T, T."""
    strength = np.linalg.norm(np.asarray(mag_t, dtype=np.float64).reshape(-1, 3), axis=1)
    return float(np.mean(strength)), float(np.std(strength))


@dataclass(frozen=True)
class MagFitStats:
    """How well the fitted calibration explains the samples.

    Attributes
    ----------
    samples : int
        Samples used.
    coverage : float
        :func:`sphere_coverage` of the corrected field directions.
    strength_mean_before_t, strength_std_before_t : float
        Mean and standard deviation of ``|raw|``, T.
    strength_mean_after_t, strength_std_after_t : float
        The same of the corrected field, T.
    axis_ratio : float
        Longest over shortest axis of the fitted ellipsoid.
    """

    samples: int
    coverage: float
    strength_mean_before_t: float
    strength_std_before_t: float
    strength_mean_after_t: float
    strength_std_after_t: float
    axis_ratio: float

    @property
    def scatter_before(self) -> float:
        """Relative strength scatter of the raw samples, std/mean."""
        return self.strength_std_before_t / self.strength_mean_before_t

    @property
    def scatter_after(self) -> float:
        """Relative strength scatter after correction, std/mean."""
        return self.strength_std_after_t / self.strength_mean_after_t


@dataclass(frozen=True, eq=False)
class MagFit:
    """Hard and soft iron: ``corrected = soft_iron @ (raw - hard_iron_t)``.

    Attributes
    ----------
    hard_iron_t : ndarray, shape (3,), T
    soft_iron : ndarray, shape (3, 3), symmetric positive definite
    stats : MagFitStats
    """

    hard_iron_t: FloatArray
    soft_iron: FloatArray
    stats: MagFitStats

    def apply(self, mag_raw_t: npt.ArrayLike) -> FloatArray:
        """Corrected field of raw samples (..., 3), T."""
        raw = np.asarray(mag_raw_t, dtype=np.float64)
        return np.asarray((raw - self.hard_iron_t) @ self.soft_iron.T, dtype=np.float64)


def _ellipsoid_quadric(x: FloatArray) -> tuple[FloatArray, FloatArray, float]:
    """Li-Griffiths constrained fit on well-scaled points (N, 3): (Q (3, 3), u (3,), d)."""
    px, py, pz = x[:, 0], x[:, 1], x[:, 2]
    quadratic = [px * px, py * py, pz * pz, 2 * py * pz, 2 * px * pz, 2 * px * py]
    design = np.column_stack([*quadratic, 2 * px, 2 * py, 2 * pz, np.ones_like(px)])
    scatter = design.T @ design
    s11, s12, s22 = scatter[:6, :6], scatter[:6, 6:], scatter[6:, 6:]
    # The linear part minimises exactly for a given quadratic part: v2 = -S22⁻¹ S12ᵀ v1.
    lin = np.linalg.lstsq(s22, s12.T, rcond=None)[0]
    reduced = s11 - s12 @ lin
    constraint = np.zeros((6, 6))
    constraint[:3, :3] = np.array([[-1.0, 1.0, 1.0], [1.0, -1.0, 1.0], [1.0, 1.0, -1.0]])
    constraint[3:, 3:] = -4.0 * np.eye(3)
    eigvals, eigvecs = np.linalg.eig(np.linalg.solve(constraint, reduced))
    real = np.isreal(eigvals) & (eigvals.real > 0.0)
    if not np.any(real):
        raise CalibrationFitError("the samples do not determine an ellipsoid")
    k = int(np.flatnonzero(real)[np.argmax(eigvals.real[real])])
    v1 = eigvecs[:, k].real
    v2 = -lin @ v1
    a, b, c, f, g, h = v1
    q = np.array([[a, h, g], [h, b, f], [g, f, c]])
    u, d = v2[:3], float(v2[3])
    if np.trace(q) < 0.0:  # the eigenvector's sign is arbitrary
        q, u, d = -q, -u, -d
    return q, u, d


def fit_ellipsoid(
    mag_t: npt.ArrayLike,
    min_coverage: float = DEFAULT_MIN_COVERAGE,
    strength_range_t: tuple[float, float] = EARTH_FIELD_RANGE_T,
) -> MagFit:
    """Hard and soft iron from magnetometer samples taken in many orientations.

    Parameters
    ----------
    mag_t : array_like, shape (N, 3)
        Raw magnetometer samples, T (rows with NaN are ignored).
    min_coverage : float
        Least :func:`sphere_coverage` of the corrected directions accepted.
    strength_range_t : (float, float)
        Least and largest mean field strength about the fitted centre accepted, T (a fit to
        a unit that did not turn ends on its noise; samples in µT end far above).

    Returns
    -------
    MagFit

    Raises
    ------
    CalibrationFitError
        Too few samples, no ellipsoid, coverage below ``min_coverage``, a field strength
        outside ``strength_range_t`` or an implausibly flat ellipsoid.
    """
    m = np.asarray(mag_t, dtype=np.float64).reshape(-1, 3)
    m = m[np.all(np.isfinite(m), axis=1)]
    if m.shape[0] < 10:
        raise CalibrationFitError(
            f"{m.shape[0]} magnetometer samples; an ellipsoid needs many (at least 10, "
            "in practice thousands over all orientations)"
        )
    # Centre and scale first: the design matrix mixes squares and ones.
    mean = m.mean(axis=0)
    scale = float(np.sqrt(np.mean(np.sum((m - mean) ** 2, axis=1))))
    if not scale > 0.0:
        raise CalibrationFitError("the magnetometer samples are all equal")
    x = (m - mean) / scale
    q, u, d = _ellipsoid_quadric(x)
    try:
        centre = -np.linalg.solve(q, u)
    except np.linalg.LinAlgError:
        raise CalibrationFitError("the samples do not determine an ellipsoid") from None
    level = float(centre @ q @ centre - d)
    eig, vec = np.linalg.eigh(q / level if level != 0.0 else q)
    if level <= 0.0 or np.any(eig <= 0.0):
        raise CalibrationFitError("the samples do not determine an ellipsoid")
    unit = vec @ np.diag(np.sqrt(eig)) @ vec.T  # maps the ellipsoid (scaled data) to the sphere
    hard_iron = mean + scale * centre
    strength_raw_about_centre = float(np.mean(np.linalg.norm(m - hard_iron, axis=1)))
    soft_iron = unit * (strength_raw_about_centre / scale)
    corrected = (m - hard_iron) @ soft_iron.T
    coverage = sphere_coverage(corrected)
    axis_ratio = float(math.sqrt(eig.max() / eig.min()))
    before = field_strength_scatter(m)
    after = field_strength_scatter(corrected)
    stats = MagFitStats(
        samples=int(m.shape[0]),
        coverage=coverage,
        strength_mean_before_t=before[0],
        strength_std_before_t=before[1],
        strength_mean_after_t=after[0],
        strength_std_after_t=after[1],
        axis_ratio=axis_ratio,
    )
    if coverage < min_coverage:
        raise CalibrationFitError(
            f"the orientations cover {coverage:.0%} of the sphere of field directions, "
            f"need {min_coverage:.0%}: turn the unit through all orientations (every face "
            "up and down, and around), slowly, away from iron"
        )
    low, high = strength_range_t
    if not low <= strength_raw_about_centre <= high:
        raise CalibrationFitError(
            f"the fitted field strength is {strength_raw_about_centre * 1e6:.3g} µT, not an "
            f"Earth field ({low * 1e6:g} to {high * 1e6:g} µT): samples not in tesla, or the "
            "unit was not turned"
        )
    if axis_ratio > 2.0:
        raise CalibrationFitError(
            f"the fitted ellipsoid's axes differ by a factor {axis_ratio:.2f}: not a "
            "magnetometer in a steady field (magnetic disturbance, or wrong data)"
        )
    return MagFit(hard_iron_t=hard_iron, soft_iron=soft_iron, stats=stats)


# --------------------------------------------------------------------------------------------
# Accelerometer


def distinct_orientations(
    rest_means: npt.ArrayLike,
    separation_rad: float = DEFAULT_SEPARATION_RAD,
) -> npt.NDArray[np.intp]:
    """Group rests whose mean specific-force directions are within ``separation_rad``.

    Parameters
    ----------
    rest_means : array_like, shape (K, 3)
        Mean specific force of each rest (any unit).
    separation_rad : float
        A rest closer than this to the first rest of a group joins that group.

    Returns
    -------
    ndarray of int, shape (K,)
        The group of each rest, numbered 0, 1, ... in order of first appearance.
    """
    a = np.asarray(rest_means, dtype=np.float64).reshape(-1, 3)
    directions = a / np.linalg.norm(a, axis=1, keepdims=True)
    cos_sep = math.cos(separation_rad)
    leaders: list[int] = []
    group = np.empty(a.shape[0], dtype=np.intp)
    for k in range(a.shape[0]):
        for j, lead in enumerate(leaders):
            if float(directions[k] @ directions[lead]) > cos_sep:
                group[k] = j
                break
        else:
            group[k] = len(leaders)
            leaders.append(k)
    return group


@dataclass(frozen=True, eq=False)
class AccelFit:
    """Accelerometer calibration: ``corrected = matrix @ (raw - bias_m_s2)``.

    Attributes
    ----------
    bias_m_s2 : ndarray, shape (3,), m/s²
    matrix : ndarray, shape (3, 3)
        Symmetric (misalignment estimated) or diagonal (scale factors only).
    misalignment_estimated : bool
        Whether the off-diagonal terms were fitted (at least nine rests determining them).
    orientations : int
        Distinct orientations among the rests.
    rests : int
        Rests used (one equation each).
    residual_rms_m_s2 : float
        RMS of ``|A (a_k - b)| - g`` over the rests (0 when exactly determined).
    dilution : float
        Largest standard deviation of a parameter per unit error of a rest magnitude (bias in
        m/s² per m/s², matrix entries in 1/g per m/s²): below 1 for six faces.
    """

    bias_m_s2: FloatArray
    matrix: FloatArray
    misalignment_estimated: bool
    orientations: int
    rests: int
    residual_rms_m_s2: float
    dilution: float

    @property
    def error_matrix(self) -> FloatArray:
        """``matrix⁻¹ = I + diag(scale factors) + misalignment`` (raw = M true + bias)."""
        return np.asarray(np.linalg.inv(self.matrix), dtype=np.float64)

    @property
    def scale_factors(self) -> FloatArray:
        """Scale-factor errors, the diagonal of :attr:`error_matrix` minus one; (3,)."""
        return np.asarray(np.diag(self.error_matrix) - 1.0, dtype=np.float64)


_SYM_INDEX = (np.array([0, 1, 2, 0, 0, 1]), np.array([0, 1, 2, 1, 2, 2]))


def _matrix_from(params: FloatArray, symmetric: bool) -> FloatArray:
    if not symmetric:
        return np.diag(params)
    m = np.zeros((3, 3))
    m[_SYM_INDEX] = params
    m[_SYM_INDEX[1], _SYM_INDEX[0]] = params
    return m


def multi_position(
    rest_means_m_s2: npt.ArrayLike,
    gravity_m_s2: float,
    separation_rad: float = DEFAULT_SEPARATION_RAD,
) -> AccelFit:
    """Accelerometer bias, scale factors (and misalignment) from rests in many orientations.

    Parameters
    ----------
    rest_means_m_s2 : array_like, shape (K, 3)
        Mean raw specific force of each rest, m/s² (each rest is one equation, equally
        weighted: with rests of seconds, bias drift rather than white noise sets their error).
    gravity_m_s2 : float
        Local gravity magnitude (``earth.gravity(lat, h)``), m/s².
    separation_rad : float
        Rests closer than this count as one orientation (:func:`distinct_orientations`).

    Returns
    -------
    AccelFit

    Raises
    ------
    CalibrationFitError
        Fewer than six distinct orientations, or orientations that do not determine the
        parameters (all near one plane or one hemisphere).
    """
    a = np.asarray(rest_means_m_s2, dtype=np.float64).reshape(-1, 3)
    if not np.all(np.isfinite(a)):
        raise CalibrationFitError("the rest means contain NaN or Inf")
    k = int(np.max(distinct_orientations(a, separation_rad), initial=-1)) + 1
    if k < MIN_ORIENTATIONS:
        raise CalibrationFitError(
            f"the rests are in {k} distinct orientation(s), need at least {MIN_ORIENTATIONS}: "
            "rest the unit still for a few seconds on each of its six faces"
        )
    g = float(gravity_m_s2)

    def solve(symmetric: bool) -> tuple[FloatArray, FloatArray, float, float]:
        n_m = 6 if symmetric else 3
        start = np.concatenate([np.zeros(3), np.ones(3), np.zeros(n_m - 3)])

        def residual(p: FloatArray) -> FloatArray:
            matrix = _matrix_from(p[3:], symmetric)
            return np.asarray(np.linalg.norm((a - p[:3]) @ matrix.T, axis=1) - g)

        from scipy import optimize  # here: it takes 0.4 s to import

        sol = optimize.least_squares(residual, start, method="lm", xtol=1e-14, ftol=1e-14)
        jac = np.asarray(sol.jac, dtype=np.float64).copy()
        jac[:, 3:] /= g  # matrix entries per 1/g: both blocks in m/s² per m/s²
        try:
            cov = np.linalg.inv(jac.T @ jac)
            dilution = float(math.sqrt(max(float(np.max(np.diag(cov))), 0.0)))
        except np.linalg.LinAlgError:
            dilution = math.inf
        if not math.isfinite(dilution):
            dilution = math.inf
        p = np.asarray(sol.x, dtype=np.float64)
        rms = float(np.sqrt(np.mean(residual(p) ** 2)))
        return p[:3].copy(), _matrix_from(p[3:], symmetric), rms, dilution

    # The symmetric model whenever the rests determine it (the dilution says so).
    if a.shape[0] >= MISALIGNMENT_RESTS:
        bias, matrix, rms, dilution = solve(symmetric=True)
        if dilution <= MAX_DILUTION:
            return AccelFit(bias, matrix, True, k, a.shape[0], rms, dilution)
    bias, matrix, rms, dilution = solve(symmetric=False)
    if dilution > MAX_DILUTION:
        raise CalibrationFitError(
            f"the {k} orientations do not determine bias and scale factors (errors amplified "
            f"{dilution:.0f}-fold): rest the unit with each axis pointing up and down"
        )
    return AccelFit(bias, matrix, False, k, a.shape[0], rms, dilution)


# --------------------------------------------------------------------------------------------
# Gyro


def gyro_bias_at_rest(
    rest_gyro_means_rad_s: npt.ArrayLike,
    rest_up_directions: npt.ArrayLike,
    weights: npt.ArrayLike,
    lat_rad: float,
) -> tuple[FloatArray, float]:
    """Gyro bias from the mean rates of rests, vertical Earth rate removed.

    Parameters
    ----------
    rest_gyro_means_rad_s : array_like, shape (K, 3)
        Mean raw rate of each rest, rad/s.
    rest_up_directions : array_like, shape (K, 3)
        Up in body axes at each rest (the corrected mean specific force; any length).
    weights : array_like, shape (K,)
        Samples per rest.
    lat_rad : float
        Latitude, rad.

    Returns
    -------
    bias_rad_s : ndarray, shape (3,)
        Weighted mean of ``rate - Ω sin(lat) up``.
    unresolved_rad_s : float
        ``Ω cos(lat)``: the largest error left by the horizontal Earth rate.
    """
    w = np.asarray(rest_gyro_means_rad_s, dtype=np.float64).reshape(-1, 3)
    up = np.asarray(rest_up_directions, dtype=np.float64).reshape(-1, 3)
    up = up / np.linalg.norm(up, axis=1, keepdims=True)
    n = np.asarray(weights, dtype=np.float64).reshape(-1)
    vertical = earth.OMEGA_E * math.sin(lat_rad) * up
    bias = np.sum((w - vertical) * n[:, None], axis=0) / float(np.sum(n))
    return np.asarray(bias, dtype=np.float64), earth.OMEGA_E * math.cos(lat_rad)
