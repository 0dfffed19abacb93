"""Stationarity detection: the GLRT ("SHOE") statistic over a sliding window, rest periods.

The statistic is the generalised likelihood ratio test of OpenShoe (Skog, Händel, Nilsson,
Rantakokko, "Zero-velocity detection — an algorithm evaluation", IEEE Trans. Biomed. Eng.
57(11), 2010, eq. 13), over the window of the W samples ending at sample k::

    T_k = (1/W) Σ_i [ |ω_i - b_g|² / σ_g² + |a_i - g ā/|ā||² / σ_a² ]

with ``ā`` the window's mean specific force, ``g`` the gravity magnitude, ``σ_g`` and ``σ_a``
the white-noise deviations of one gyro and one accelerometer sample, and ``b_g`` a gyro bias
(OpenShoe has none). The window is at rest when ``T_k < γ``.

Unknown biases. Both sums split exactly about the window means::

    Σ|ω_i - b_g|²        = Σ|ω_i - ω̄|² + W |ω̄ - b_g|²
    Σ|a_i - g ā/|ā||²    = Σ|a_i - ā|² + W (|ā| - g)²

A constant gyro bias only enters through ``|ω̄ - b_g|``, an accelerometer bias along gravity
only through ``|ā| - g``. A GX2 gyro's turn-on bias (about 0.2 deg/s per axis) is far above
the per-sample noise of good MEMS parts, and the first rest after power-up, where alignment
needs the detector, comes before any bias estimate. So the null hypothesis is taken as
composite, "at rest with a gyro bias within ``δ_g`` of ``b_g`` and a gravity magnitude within
``δ_a`` of g"; the GLRT then maximises the likelihood over those nuisance parameters, which
replaces the two mean terms by dead-zones::

    W max(0, |ω̄ - b_g| - δ_g)²   and   W max(0, ||ā| - g| - δ_a)²

Motion that changes within the window keeps the full sensitivity of the variance terms; a
constant rotation is seen once it exceeds ``δ_g``. A running bias estimate inside the
detector is deliberately not used: a slow turn about the vertical would be learnt as bias
and never seen. After alignment a detector with the estimated bias and small tolerances is
much tighter (:meth:`GlrtConfig.from_noise_model` arguments).

Threshold. At rest with white Gaussian noise and the biases within their tolerances, ``W T``
is at most the known-bias statistic, which is χ² with ``6W - 2`` degrees of freedom: 3W for
the gyro, ``3(W - 1)`` for the accelerometer spread about its mean and, to first order in
σ_a/g, one for ``|ā| - g``. The threshold for a false-alarm probability P per window is
``γ = F⁻¹(1 - P; 6W - 2) / W`` (:func:`glrt_threshold`). Real sensors also vibrate, drift
and are not Gaussian: a practical ``margin`` multiplies γ.

Decisions. ``window_static[k]`` is ``T_k < γ`` (no delay: the newest window). A sample is
at rest if any window containing it is (OpenShoe marks the whole window). Runs of such
samples separated by gaps of at most ``max_gap_s`` are merged (hysteresis: a brief spike
does not split a rest), and merged runs shorter than ``min_rest_s`` are dropped. The batch
function :func:`detect_static` and the streaming :class:`StreamingStaticDetector` give
identical statistics and decisions for any chunking of the same samples.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from inalign_core import chi2
from inalign_core.imu import STANDARD_GRAVITY_M_S2, ImuSample, NoiseModel
from inalign_core.jit import kernel
from inalign_core.types import FloatArray

BoolArray = npt.NDArray[np.bool_]


class StaticDetectorError(ValueError):
    """Bad detector parameters or input samples (shapes, non-finite values, time order)."""


def _zeros3() -> FloatArray:
    return np.zeros(3)


@dataclass(frozen=True, eq=False)
class GlrtConfig:
    """Parameters of the GLRT detector.

    Attributes
    ----------
    window : int
        W, samples per window (>= 2).
    sigma_gyro_rad_s : float
        White-noise deviation of one gyro sample, rad/s.
    sigma_accel_m_s2 : float
        White-noise deviation of one accelerometer sample, m/s².
    threshold : float
        γ, on the normalised statistic T (mean per sample; about 6 at rest).
    gravity_m_s2 : float
        Gravity magnitude the specific force is compared with, m/s².
    gyro_bias_rad_s : ndarray, shape (3,)
        Gyro bias removed before the test, rad/s.
    gyro_bias_tolerance_rad_s : float
        δ_g, norm of a constant gyro offset (from ``gyro_bias_rad_s``) still taken as rest.
    gravity_tolerance_m_s2 : float
        δ_a, deviation of the specific-force magnitude from g still taken as rest.
    min_rest_s : float
        Rest periods shorter than this are dropped, s.
    max_gap_s : float
        Non-static gaps of at most this length inside a rest are bridged, s.
    kernel_settings : ndarray, shape (9,)
        The parameters as :func:`glrt_windows` takes them (derived, not given).
    """

    window: int
    sigma_gyro_rad_s: float
    sigma_accel_m_s2: float
    threshold: float
    gravity_m_s2: float = STANDARD_GRAVITY_M_S2
    gyro_bias_rad_s: FloatArray = field(default_factory=_zeros3)
    gyro_bias_tolerance_rad_s: float = 0.0
    gravity_tolerance_m_s2: float = 0.0
    min_rest_s: float = 1.0
    max_gap_s: float = 0.25
    kernel_settings: FloatArray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if int(self.window) != self.window or self.window < 2:
            raise StaticDetectorError(f"window must be an integer >= 2, got {self.window}")
        object.__setattr__(self, "window", int(self.window))
        for name in ("sigma_gyro_rad_s", "sigma_accel_m_s2", "threshold", "gravity_m_s2"):
            value = float(getattr(self, name))
            if not (math.isfinite(value) and value > 0.0):
                raise StaticDetectorError(f"{name} must be a positive number, got {value}")
            object.__setattr__(self, name, value)
        for name in (
            "gyro_bias_tolerance_rad_s",
            "gravity_tolerance_m_s2",
            "min_rest_s",
            "max_gap_s",
        ):
            value = float(getattr(self, name))
            if not (math.isfinite(value) and value >= 0.0):
                raise StaticDetectorError(f"{name} must be a number >= 0, got {value}")
            object.__setattr__(self, name, value)
        bias = np.asarray(self.gyro_bias_rad_s, dtype=np.float64)
        if bias.shape != (3,) or not np.all(np.isfinite(bias)):
            raise StaticDetectorError(f"gyro_bias_rad_s must be 3 finite numbers, got {bias}")
        object.__setattr__(self, "gyro_bias_rad_s", bias.copy())
        settings = [
            float(self.window),
            *bias.tolist(),
            self.gyro_bias_tolerance_rad_s,
            self.gravity_m_s2,
            self.gravity_tolerance_m_s2,
            self.sigma_gyro_rad_s**2,
            self.sigma_accel_m_s2**2,
        ]
        object.__setattr__(self, "kernel_settings", np.array(settings))

    @classmethod
    def from_noise_model(
        cls,
        noise: NoiseModel,
        sample_rate_hz: float,
        *,
        window_s: float = 0.2,
        false_alarm: float = 1e-3,
        margin: float = 1.0,
        bias_sigmas: float = 2.0,
        gyro_bias_rad_s: npt.ArrayLike | None = None,
        gyro_bias_sigma_rad_s: npt.ArrayLike | None = None,
        gravity_m_s2: float = STANDARD_GRAVITY_M_S2,
        gravity_sigma_m_s2: float | None = None,
        min_rest_s: float = 1.0,
        max_gap_s: float = 0.25,
    ) -> GlrtConfig:
        """Detector for a sensor described by a noise model.

        Per-sample deviations are the white noise at the sample rate (ARW √f, VRW √f), RMS over
        the three axes (the statistic sums the three axes). The threshold is
        :func:`glrt_threshold` times ``margin``. The tolerances are ``bias_sigmas`` times the
        uncertainty of what is assumed: ``δ_g = bias_sigmas · |σ_bg|`` (σ_bg per axis: the
        noise model's turn-on σ, or ``gyro_bias_sigma_rad_s`` for a known
        ``gyro_bias_rad_s``) and ``δ_a = bias_sigmas · σ_g`` (the largest turn-on accelerometer
        σ, or ``gravity_sigma_m_s2`` when ``gravity_m_s2`` was measured on this unit).

        Parameters
        ----------
        noise : NoiseModel
        sample_rate_hz : float
        window_s : float
            Window length, s (W = round(window_s · rate), at least 2).
        false_alarm : float
            Probability that a window at rest exceeds γ, in (0, 1).
        margin : float
            Factor (>= 1 in practice) on γ for vibration and non-Gaussian noise.
        bias_sigmas : float
            Number of σ of bias tolerated (0: the biases are known exactly).
        gyro_bias_rad_s : array_like, shape (3,), optional
            Known gyro bias removed before the test, rad/s.
        gyro_bias_sigma_rad_s : array_like, shape (3,) or scalar, optional
            Uncertainty of that bias per axis, rad/s (default: the noise model's turn-on σ).
        gravity_m_s2 : float
            Gravity magnitude: ``earth.gravity(lat, h)``, or the mean specific-force norm
            measured at rest on this unit (which absorbs its accelerometer bias).
        gravity_sigma_m_s2 : float, optional
            Uncertainty of that magnitude (default: the largest turn-on accelerometer σ).
        min_rest_s, max_gap_s : float
            See the class attributes.
        """
        if not (math.isfinite(sample_rate_hz) and sample_rate_hz > 0.0):
            raise StaticDetectorError(f"sample_rate_hz must be positive, got {sample_rate_hz}")
        if not (math.isfinite(window_s) and window_s > 0.0):
            raise StaticDetectorError(f"window_s must be positive, got {window_s}")
        if not (math.isfinite(bias_sigmas) and bias_sigmas >= 0.0):
            raise StaticDetectorError(f"bias_sigmas must be >= 0, got {bias_sigmas}")
        if not (math.isfinite(margin) and margin > 0.0):
            raise StaticDetectorError(f"margin must be positive, got {margin}")
        window = max(2, round(window_s * sample_rate_hz))
        dt = 1.0 / sample_rate_hz
        gyro_sigma = (
            noise.gyro_bias_sigma_rad_s
            if gyro_bias_sigma_rad_s is None
            else np.broadcast_to(np.asarray(gyro_bias_sigma_rad_s, dtype=np.float64), (3,))
        )
        gravity_sigma = (
            float(np.max(noise.accel_bias_sigma_m_s2))
            if gravity_sigma_m_s2 is None
            else float(gravity_sigma_m_s2)
        )
        return cls(
            window=window,
            sigma_gyro_rad_s=float(np.sqrt(np.mean(noise.gyro_white_std_rad_s(dt) ** 2))),
            sigma_accel_m_s2=float(np.sqrt(np.mean(noise.accel_white_std_m_s2(dt) ** 2))),
            threshold=margin * glrt_threshold(window, false_alarm),
            gravity_m_s2=gravity_m_s2,
            gyro_bias_rad_s=(
                np.zeros(3)
                if gyro_bias_rad_s is None
                else np.asarray(gyro_bias_rad_s, dtype=np.float64)
            ),
            gyro_bias_tolerance_rad_s=bias_sigmas * float(np.linalg.norm(gyro_sigma)),
            gravity_tolerance_m_s2=bias_sigmas * gravity_sigma,
            min_rest_s=min_rest_s,
            max_gap_s=max_gap_s,
        )


def glrt_threshold(window: int, false_alarm: float) -> float:
    """γ such that a window at rest exceeds it with probability ``false_alarm``.

    ``W T`` at rest is (at most) χ² with ``6W - 2`` degrees of freedom (module docstring).

    Parameters
    ----------
    window : int, W
    false_alarm : float in (0, 1)

    Returns
    -------
    float, γ on the normalised statistic T
    """
    if window < 2:
        raise StaticDetectorError(f"window must be >= 2, got {window}")
    if not 0.0 < false_alarm < 1.0:
        raise StaticDetectorError(f"false_alarm must be in (0, 1), got {false_alarm}")
    # 2 Q^-1(3w - 1, alpha) / w: the upper quantile of a chi-square of 6w - 2 dof, over w.
    return chi2.chi2_isf(false_alarm, 6 * window - 2) / window


@dataclass(frozen=True)
class RestPeriod:
    """A rest: samples ``start_index ... end_index`` (inclusive) and their stamps, s."""

    start_stamp: float
    end_stamp: float
    start_index: int
    end_index: int

    @property
    def duration_s(self) -> float:
        """``end_stamp - start_stamp``, s."""
        return self.end_stamp - self.start_stamp


@dataclass(frozen=True, eq=False)
class StaticDetection:
    """Result of :func:`detect_static` over N samples.

    Attributes
    ----------
    stamps : ndarray, shape (N,), s
    statistic : ndarray, shape (N,)
        T of the window ending at each sample; NaN for the first W - 1 samples.
    window_static : ndarray of bool, shape (N,)
        ``T < γ`` (False where T is NaN).
    static : ndarray of bool, shape (N,)
        Final per-sample decision (inside a rest period).
    rest_periods : tuple of RestPeriod
    """

    stamps: FloatArray
    statistic: FloatArray
    window_static: BoolArray
    static: BoolArray
    rest_periods: tuple[RestPeriod, ...]


def _check_samples(
    stamps: npt.ArrayLike, gyro_rad_s: npt.ArrayLike, accel_m_s2: npt.ArrayLike
) -> tuple[FloatArray, FloatArray, FloatArray]:
    t = np.asarray(stamps, dtype=np.float64)
    g = np.asarray(gyro_rad_s, dtype=np.float64)
    a = np.asarray(accel_m_s2, dtype=np.float64)
    if t.ndim != 1 or g.shape != (t.size, 3) or a.shape != (t.size, 3):
        raise StaticDetectorError(
            f"expected stamps (N,), gyro (N, 3), accel (N, 3); got {t.shape}, {g.shape}, {a.shape}"
        )
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(g)) and np.all(np.isfinite(a))):
        raise StaticDetectorError("samples contain NaN or Inf; drop bad samples before detection")
    if t.size > 1 and np.any(np.diff(t) < 0.0):
        k = int(np.flatnonzero(np.diff(t) < 0.0)[0])
        raise StaticDetectorError(f"stamps go backwards at sample {k + 1}: {t[k]} -> {t[k + 1]}")
    return t, g, a


def glrt_statistic(
    gyro_rad_s: npt.ArrayLike, accel_m_s2: npt.ArrayLike, config: GlrtConfig
) -> FloatArray:
    """T of every complete window (module docstring).

    Parameters
    ----------
    gyro_rad_s : array_like, shape (N, 3), rad/s
    accel_m_s2 : array_like, shape (N, 3), m/s²
    config : GlrtConfig

    Returns
    -------
    ndarray, shape (max(N - W + 1, 0),)
        Element j is the window of samples j ... j + W - 1.
    """
    g = np.ascontiguousarray(gyro_rad_s, dtype=np.float64)
    a = np.ascontiguousarray(accel_m_s2, dtype=np.float64)
    w = config.window
    if g.shape[0] < w:
        return np.empty(0)
    out = np.empty(g.shape[0] - w + 1)
    glrt_windows(g, a, config.kernel_settings, out)
    return out


@kernel
def glrt_windows(gyro: FloatArray, accel: FloatArray, config: FloatArray, out: FloatArray) -> None:
    """T of the windows of ``gyro``, ``accel`` (M, 3) into ``out`` (M - W + 1,).

    ``config`` (:attr:`GlrtConfig.kernel_settings`): window length, gyro bias (3), gyro bias
    tolerance, gravity, gravity tolerance, gyro and accelerometer variances. Each window is
    summed on its own, oldest sample first: a window's statistic does not depend on which
    other samples came in the same call (streaming equals batch, bit for bit).
    """
    w = int(config[0])
    bias = config[1:4]
    tol_g, gravity, tol_a, var_g, var_a = config[4], config[5], config[6], config[7], config[8]
    mg = np.empty(3)
    ma = np.empty(3)
    for j in range(gyro.shape[0] - w + 1):
        for c in range(3):
            sg = gyro[j, c] - bias[c]
            sa = accel[j, c]
            for i in range(1, w):
                sg += gyro[j + i, c] - bias[c]
                sa += accel[j + i, c]
            mg[c] = sg / w
            ma[c] = sa / w
        norm_g = math.sqrt(mg[0] * mg[0] + mg[1] * mg[1] + mg[2] * mg[2])
        norm_a = math.sqrt(ma[0] * ma[0] + ma[1] * ma[1] + ma[2] * ma[2])
        # Spread about the window means, plus the dead-zoned mean terms (module docstring).
        excess_g = max(norm_g - tol_g, 0.0)
        excess_a = max(abs(norm_a - gravity) - tol_a, 0.0)
        dev_g = 0.0
        dev_a = 0.0
        for i in range(w):
            d0 = (gyro[j + i, 0] - bias[0]) - mg[0]
            d1 = (gyro[j + i, 1] - bias[1]) - mg[1]
            d2 = (gyro[j + i, 2] - bias[2]) - mg[2]
            dev_g += d0 * d0 + d1 * d1 + d2 * d2
            e0 = accel[j + i, 0] - ma[0]
            e1 = accel[j + i, 1] - ma[1]
            e2 = accel[j + i, 2] - ma[2]
            dev_a += e0 * e0 + e1 * e1 + e2 * e2
        s_gyro = dev_g + w * excess_g * excess_g
        s_accel = dev_a + w * excess_a * excess_a
        out[j] = (s_gyro / var_g + s_accel / var_a) / w


def _runs(flags: BoolArray) -> tuple[npt.NDArray[np.intp], npt.NDArray[np.intp]]:
    """Start and end (inclusive) indices of the runs of True."""
    padded = np.concatenate(([False], flags, [False]))
    edges = np.flatnonzero(padded[1:] != padded[:-1])
    return edges[0::2], edges[1::2] - 1


def detect_static(
    stamps: npt.ArrayLike,
    gyro_rad_s: npt.ArrayLike,
    accel_m_s2: npt.ArrayLike,
    config: GlrtConfig,
) -> StaticDetection:
    """Batch detection over a whole record.

    Parameters
    ----------
    stamps : array_like, shape (N,), s, non-decreasing
    gyro_rad_s : array_like, shape (N, 3), rad/s
    accel_m_s2 : array_like, shape (N, 3), m/s²
    config : GlrtConfig

    Returns
    -------
    StaticDetection
    """
    t, g, a = _check_samples(stamps, gyro_rad_s, accel_m_s2)
    n, w = t.size, config.window
    statistic = np.full(n, np.nan)
    statistic[w - 1 :] = glrt_statistic(g, a, config)
    with np.errstate(invalid="ignore"):
        window_static = statistic < config.threshold
    # Sample i is covered by the windows ending at i ... i + W - 1.
    count = np.concatenate(([0], np.cumsum(window_static)))
    idx = np.arange(n)
    covered = count[np.minimum(idx + w, n)] - count[idx] > 0

    starts, ends = _runs(covered)
    if starts.size:
        gap_ok = t[starts[1:]] - t[ends[:-1]] <= config.max_gap_s
        first = np.concatenate(([True], ~gap_ok))
        starts = starts[first]
        ends = ends[np.concatenate((~gap_ok, [True]))]
        keep = t[ends] - t[starts] >= config.min_rest_s
        starts, ends = starts[keep], ends[keep]
    marks = np.zeros(n + 1, dtype=np.int64)
    np.add.at(marks, starts, 1)
    np.add.at(marks, ends + 1, -1)
    static = np.cumsum(marks[:n]) > 0
    rests = tuple(
        RestPeriod(float(t[s]), float(t[e]), int(s), int(e))
        for s, e in zip(starts, ends, strict=True)
    )
    return StaticDetection(t, statistic, window_static, static, rests)


@dataclass(frozen=True, eq=False)
class StaticUpdate:
    """What one call of :class:`StreamingStaticDetector` decided.

    Attributes
    ----------
    statistic : ndarray, shape (K,)
        T of the windows ending at the K samples just given (NaN before the first full window).
    window_static : ndarray of bool, shape (K,)
        ``T < γ`` for those windows: the undelayed decision.
    flags_start_index : int
        Index (from the first sample ever given) of the first element of ``static``.
    static : ndarray of bool, shape (L,)
        Final per-sample decisions that became known with this call, in order (they lag the
        input while a rest might still be bridged, confirmed or dropped).
    rest_periods : tuple of RestPeriod
        Rest periods that ended (final) with this call.
    """

    statistic: FloatArray
    window_static: BoolArray
    flags_start_index: int
    static: BoolArray
    rest_periods: tuple[RestPeriod, ...]


class WindowDecision:
    """The statistic and decision of the newest windows, fed in chunks (no rest periods).

    What :class:`StreamingStaticDetector` computes first, for callers that need only the
    undelayed decision (the navigation's aiding switch): the same numbers for any chunking.
    The samples must be finite and in order (unchecked).
    """

    def __init__(self, config: GlrtConfig) -> None:
        self.config = config
        self._w = config.window
        self._gyro_tail = np.empty((0, 3))
        self._accel_tail = np.empty((0, 3))

    def update(
        self, gyro_rad_s: FloatArray, accel_m_s2: FloatArray
    ) -> tuple[FloatArray, BoolArray]:
        """T (K,) of the windows ending at the K new samples (NaN before the first full
        window) and ``T < γ`` for them."""
        k = gyro_rad_s.shape[0]
        if not k:
            return np.empty(0), np.zeros(0, dtype=bool)
        w = self._w
        gyro = np.concatenate((self._gyro_tail, gyro_rad_s))
        accel = np.concatenate((self._accel_tail, accel_m_s2))
        stat = glrt_statistic(gyro, accel, self.config)
        self._gyro_tail = gyro[-(w - 1) :].copy()
        self._accel_tail = accel[-(w - 1) :].copy()
        if stat.size == k:
            # Past the first window: every new sample ends one.
            return stat, stat < self.config.threshold
        statistic = np.full(k, np.nan)
        if stat.size:
            statistic[k - stat.size :] = stat
        with np.errstate(invalid="ignore"):
            window_static = statistic < self.config.threshold
        return statistic, window_static


class StreamingStaticDetector:
    """The detector fed sample by sample or chunk by chunk (same results as the batch).

    ``window_static`` is immediate; a sample's final flag comes at least W - 1 samples later
    (when the last window holding it is in), and later still while a rest may yet be bridged
    (``max_gap_s``) or is shorter than ``min_rest_s``. Memory is bounded: W - 1 samples plus
    the stamps of the samples whose decision is pending.
    """

    def __init__(self, config: GlrtConfig) -> None:
        self.config = config
        w = config.window
        self._windows = WindowDecision(config)
        # Window decisions of the windows ending at the last W - 1 samples (False before the
        # first full window), for the coverage of samples not yet resolved.
        self._wflag_tail = np.zeros(0, dtype=bool)
        self._n = 0  # samples received
        self._n_resolved = 0  # samples whose coverage (raw rest flag) is known
        self._last_stamp = -math.inf
        # Stamps of the samples from _emitted on (decisions still pending).
        self._pending_stamps = np.empty(0)
        self._emitted = 0
        # Candidate rest (merged runs) not yet final: indices and stamps.
        self._cand_start: int | None = None
        self._cand_start_stamp = 0.0
        self._cand_last = 0
        self._cand_last_stamp = 0.0
        self._window_static = False
        self._w = w

    @property
    def window_static(self) -> bool:
        """Decision on the newest window (no delay); False before W samples."""
        return self._window_static

    @property
    def samples_seen(self) -> int:
        """Number of samples given so far."""
        return self._n

    @property
    def rest_started_at(self) -> float | None:
        """Start stamp of the current rest if it already lasts ``min_rest_s``, else None.

        The rest may still be extended; it ends (and is reported) once motion lasts longer
        than ``max_gap_s``.
        """
        if self._cand_start is None:
            return None
        if self._cand_last_stamp - self._cand_start_stamp >= self.config.min_rest_s:
            return self._cand_start_stamp
        return None

    def add(self, sample: ImuSample) -> StaticUpdate:
        """Feed one sample."""
        return self.update(
            np.array([sample.stamp]),
            np.asarray(sample.gyro_rad_s, dtype=np.float64)[None, :],
            np.asarray(sample.accel_m_s2, dtype=np.float64)[None, :],
        )

    def update(
        self, stamps: npt.ArrayLike, gyro_rad_s: npt.ArrayLike, accel_m_s2: npt.ArrayLike
    ) -> StaticUpdate:
        """Feed K consecutive samples: stamps (K,) s, gyro (K, 3) rad/s, accel (K, 3) m/s²."""
        t, g, a = _check_samples(stamps, gyro_rad_s, accel_m_s2)
        k = t.size
        if k and t[0] < self._last_stamp:
            raise StaticDetectorError(
                f"stamps go backwards between calls: {self._last_stamp} -> {t[0]}"
            )
        w = self._w
        statistic, window_static = self._windows.update(g, a)
        if k:
            self._last_stamp = float(t[-1])
            self._window_static = bool(window_static[-1])
        self._pending_stamps = np.concatenate((self._pending_stamps, t))
        self._n += k
        # Coverage of samples i with i + W - 1 < n is now known.
        wflags = np.concatenate((self._wflag_tail, window_static))
        first = self._n - wflags.size  # sample index of wflags[0]
        resolved = self._resolve(wflags, first, self._n - w + 1)
        self._wflag_tail = wflags[-(w - 1) :].copy()
        return self._advance(statistic, window_static, resolved, final=False)

    def finish(self) -> StaticUpdate:
        """End of the record: resolve every remaining sample and close the last rest."""
        wflags = self._wflag_tail
        first = self._n - wflags.size
        resolved = self._resolve(wflags, first, self._n)
        return self._advance(np.empty(0), np.zeros(0, dtype=bool), resolved, final=True)

    # -- internals ---------------------------------------------------------------------------

    def _resolve(self, wflags: BoolArray, first: int, upto: int) -> BoolArray:
        """Raw rest flags (covered by a static window) of samples _n_resolved ... upto - 1."""
        lo = self._n_resolved
        if upto <= lo:
            return np.zeros(0, dtype=bool)
        count = np.concatenate(([0], np.cumsum(wflags)))
        idx = np.arange(lo, upto)
        # windows ending at i ... min(i + W - 1, n - 1), as positions in wflags
        a = idx - first
        b = np.minimum(idx + self._w, self._n) - first
        covered = count[b] - count[a] > 0
        self._n_resolved = upto
        return np.asarray(covered, dtype=bool)

    def _advance(
        self,
        statistic: FloatArray,
        window_static: BoolArray,
        raw: BoolArray,
        *,
        final: bool,
    ) -> StaticUpdate:
        cfg = self.config
        base = self._n_resolved - raw.size  # sample index of raw[0]
        stamps = self._pending_stamps
        off = self._emitted  # sample index of stamps[0]
        out: list[BoolArray] = []
        rests: list[RestPeriod] = []

        def stamp(i: int) -> float:
            return float(stamps[i - off])

        def emit_until(end: int, value_from: int | None) -> None:
            # Decisions for samples _emitted ... end - 1 (True from value_from on).
            n_out = end - self._emitted
            if n_out <= 0:
                return
            flags = np.zeros(n_out, dtype=bool)
            if value_from is not None:
                flags[max(value_from - self._emitted, 0) :] = True
            out.append(flags)
            self._emitted = end

        def close_candidate() -> None:
            assert self._cand_start is not None
            s, e = self._cand_start, self._cand_last
            if self._cand_last_stamp - self._cand_start_stamp >= cfg.min_rest_s:
                emit_until(s, None)
                emit_until(e + 1, s)
                rests.append(RestPeriod(self._cand_start_stamp, self._cand_last_stamp, s, e))
            self._cand_start = None

        starts, ends = _runs(raw)
        for s_rel, e_rel in zip(starts, ends, strict=True):
            s, e = int(s_rel) + base, int(e_rel) + base
            if self._cand_start is not None and (
                s == self._cand_last + 1 or stamp(s) - self._cand_last_stamp <= cfg.max_gap_s
            ):
                self._cand_last, self._cand_last_stamp = e, stamp(e)
                continue
            if self._cand_start is not None:
                close_candidate()
            self._cand_start, self._cand_start_stamp = s, stamp(s)
            self._cand_last, self._cand_last_stamp = e, stamp(e)
        last_known = self._n_resolved - 1
        # The gap after the candidate can only grow: once longer than max_gap_s, it is final.
        if self._cand_start is not None and (
            final
            or (
                last_known > self._cand_last
                and stamp(last_known) - self._cand_last_stamp > cfg.max_gap_s
            )
        ):
            close_candidate()

        # Everything before an open candidate is final; so is a confirmed candidate's body.
        if self._cand_start is None:
            emit_until(self._n_resolved, None)
        elif self._cand_last_stamp - self._cand_start_stamp >= cfg.min_rest_s:
            emit_until(self._cand_start, None)
            emit_until(self._cand_last + 1, self._cand_start)
        else:
            emit_until(self._cand_start, None)
        flags_start = self._emitted - sum(f.size for f in out)
        self._pending_stamps = stamps[self._emitted - off :].copy()
        return StaticUpdate(
            statistic=statistic,
            window_static=window_static,
            flags_start_index=flags_start,
            static=np.concatenate(out) if out else np.zeros(0, dtype=bool),
            rest_periods=tuple(rests),
        )
