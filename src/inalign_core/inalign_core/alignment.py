"""Aligner: waits for rest, coarse-aligns on its first seconds, then fine-aligns with the EKF.

The Aligner is fed IMU samples in stamp order (one at a time or in blocks: the result is
the same for any chunking) and goes through the states

    waiting_for_rest -> coarse -> fine -> aligned | failed
          ^                                          |
          +------ a failed attempt: the next rest ---+

* **waiting_for_rest**: the GLRT detector (:mod:`inalign_core.static_detector`) watches the
  newest window of samples; the first quiet window starts the static window.
* **coarse**: leveling and tilt-compensated magnetic heading (:mod:`inalign_core.coarse`)
  from the mean of the first ``coarse_s`` seconds of rest.
* **fine** (modes ``paper`` and ``full``): the :class:`~inalign_core.navigation.Navigator`
  starts from the coarse attitude at the beginning of the window, with zero biases and the
  noise model's turn-on uncertainty, and runs over every sample of the window with the
  stationary aiding of the mode: ``paper`` = zero velocity + position hold (as the paper),
  ``full`` = those plus zero angular rate and magnetometer heading.
* The window ends when motion is detected (non-quiet windows for longer than
  ``motion_gap_s``; the last ``W`` samples before it, which may already hold the start of
  the motion, are left out) or when it reaches ``max_static_s``. A window shorter than
  ``min_static_s`` fails. In mode ``coarse`` the attitude is the coarse alignment over the
  whole window and the biases are zero with their prior covariances (the paper's baseline).

Samples with NaN/Inf, out of the sensor's range, or whose stamp does not increase are
counted and never used; a gap in the stamps inside the static window ends it.

An attempt that fails on the data (a gap or motion before ``min_static_s`` of rest, a coarse
alignment the readings do not allow, diverging innovations) is recorded
(:attr:`Aligner.failures`, :attr:`Aligner.failed_attempts`) and the Aligner waits for the
next rest: the detector, the rate and the sample counts go on. A failure that another rest
cannot mend (``bad_input``: wrong units, no magnetometer) ends the alignment, as does the
end of the data (:meth:`Aligner.finish`), whose result then carries the last reason and the
number of failed attempts.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from enum import StrEnum

import numpy as np
import numpy.typing as npt

from inalign_core import coarse, earth
from inalign_core import error_model as em
from inalign_core.imu import Calibration, NoiseModel
from inalign_core.navigation import NavConfig, Navigator, NavInitialState
from inalign_core.rotation import (
    euler_to_quat,
    quat_conjugate,
    quat_multiply,
    quat_to_dcm,
    quat_to_euler,
    quat_to_rotvec,
)
from inalign_core.static_detector import GlrtConfig, StreamingStaticDetector
from inalign_core.types import FloatArray

BoolArray = npt.NDArray[np.bool_]
# A sample inside the Aligner: stamp, calibrated gyro, accel, mag, raw gyro, accel, mag.
_Row = tuple[float, FloatArray, FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]

MODES = ("coarse", "paper", "full")

# Readings beyond these are not a unit at rest nor a working sensor (the GX2's ranges are
# ±5 g / ±300 deg/s; 10 g and 30 rad/s leave room for other units).
MAX_ACCEL_M_S2 = 100.0
MAX_GYRO_RAD_S = 30.0
# A specific force this far from gravity at rest means wrong units or a broken sensor.
GRAVITY_TOLERANCE = 0.2
# An uncalibrated accelerometer's scale error changes |f| at rest by this fraction of g
# without any motion; the static detector tolerates it (with the bias σ) in the norm test.
SCALE_TOLERANCE = 0.005
# Without a magnetometer the yaw is a choice: its error at the start is zero but for this
# (the filter's covariance stays positive definite), rad.
YAW_FRAME_SIGMA = 1e-5
# The IMU rate is estimated from this many first usable samples.
RATE_SAMPLES = 21
# The Aligner keeps the reasons of this many most recent failed attempts (it counts them all).
FAILURES_KEPT = 100


class AlignmentState(StrEnum):
    """What the Aligner is doing (diagnostics use the values)."""

    WAITING = "waiting_for_rest"
    COARSE = "coarse"
    FINE = "fine"
    ALIGNED = "aligned"
    FAILED = "failed"


class AlignerError(ValueError):
    """An invalid Aligner configuration."""


@dataclass(frozen=True)
class AlignerConfig:
    """Aligner settings (the alignment node's parameters, SI units).

    Attributes
    ----------
    mode : "coarse", "paper" or "full" (see the module docstring)
    min_static_s : shortest static window that gives a result, s
    max_static_s : alignment ends when the static window is this long, s
    coarse_s : the coarse alignment averages this many seconds of rest, s
    lat_rad, lon_rad, h_m : where the unit stands (gravity, Earth rate), rad, rad, m
    declination_rad : magnetic declination, east positive (0: "north" is magnetic north)
    use_mag : use the magnetometer for heading. Without it the heading is a choice, not a
        measurement (REP-105 lets odom start at any yaw): the attitude starts at
        ``initial_yaw_rad`` with no yaw uncertainty, and the result says the heading is
        unreferenced
    initial_yaw_rad : the ENU yaw of the IMU's x axis at the alignment without a
        magnetometer (0: east, and odom's x axis is the unit's at the start), rad
    detector_window_s, detector_false_alarm, detector_margin, detector_bias_sigmas : the
        GLRT detector (see :meth:`GlrtConfig.from_noise_model`)
    motion_gap_s : a disturbance shorter than this inside a rest is bridged, s
    max_gap_s : a stamp step longer than this is a gap in the data, s
    filter_rate_hz : EKF rate, Hz
    zupt_sigma_m_s, position_hold_sigma_m, mag_sigma_rad, mag_rate_hz : the aiding
    mag_heading_bias_sigma_rad : how far the magnetic reference itself may be off (residual
        hard/soft iron, local disturbance, an unknown declination): the heading can never be
        better, rad
    mag_heading_bias_tau_s : its correlation time (a Gauss-Markov state of the filter), s
    """

    mode: str = "full"
    min_static_s: float = 10.0
    max_static_s: float = 60.0
    coarse_s: float = 5.0
    lat_rad: float = math.radians(45.0)
    lon_rad: float = 0.0
    h_m: float = 0.0
    declination_rad: float = 0.0
    use_mag: bool = True
    initial_yaw_rad: float = 0.0
    detector_window_s: float = 0.2
    detector_false_alarm: float = 1e-3
    detector_margin: float = 1.0
    detector_bias_sigmas: float = 2.0
    motion_gap_s: float = 0.25
    max_gap_s: float = 0.2
    filter_rate_hz: float = 100.0
    zupt_sigma_m_s: float = 0.01
    position_hold_sigma_m: float = 0.01
    mag_sigma_rad: float = math.radians(3.0)
    mag_rate_hz: float = 1.0
    mag_heading_bias_sigma_rad: float = math.radians(2.0)
    mag_heading_bias_tau_s: float = 600.0

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise AlignerError(f"mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        positive = (
            "min_static_s",
            "max_static_s",
            "coarse_s",
            "detector_window_s",
            "detector_false_alarm",
            "detector_margin",
            "max_gap_s",
            "filter_rate_hz",
            "zupt_sigma_m_s",
            "position_hold_sigma_m",
            "mag_sigma_rad",
            "mag_rate_hz",
            "mag_heading_bias_sigma_rad",
            "mag_heading_bias_tau_s",
        )
        for name in positive:
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise AlignerError(f"{name} must be positive, got {value!r}")
        if not self.coarse_s <= self.min_static_s <= self.max_static_s:
            raise AlignerError(
                "need coarse_s <= min_static_s <= max_static_s, got "
                f"{self.coarse_s}, {self.min_static_s}, {self.max_static_s}"
            )
        if not -math.pi / 2 < self.lat_rad < math.pi / 2:
            raise AlignerError(f"latitude must be inside (-90°, 90°), got {self.lat_rad} rad")
        if not (math.isfinite(self.motion_gap_s) and self.motion_gap_s >= 0.0):
            raise AlignerError(f"motion_gap_s must be >= 0, got {self.motion_gap_s!r}")
        if not math.isfinite(self.initial_yaw_rad):
            raise AlignerError(f"initial_yaw_rad must be finite, got {self.initial_yaw_rad!r}")

    def nav_config(self) -> NavConfig:
        """The Navigator settings of the fine alignment in this mode."""
        full = self.mode == "full"
        return NavConfig(
            filter_rate_hz=self.filter_rate_hz,
            zupt_when_static=True,
            zaru_when_static=full,
            position_hold_when_static=True,
            mag_heading=full and self.use_mag,
            mag_rate_hz=self.mag_rate_hz,
            declination_rad=self.declination_rad,
            zupt_sigma_m_s=self.zupt_sigma_m_s,
            position_hold_sigma_m=self.position_hold_sigma_m,
            mag_sigma_rad=self.mag_sigma_rad,
            max_gap_s=self.max_gap_s,
            mag_bias_sigma_rad=self.mag_heading_bias_sigma_rad,
            mag_bias_tau_s=self.mag_heading_bias_tau_s,
            level_from_accel=True,
        )


@dataclass
class SampleCounts:
    """Samples the Aligner was given and what it did with them."""

    received: int = 0
    non_finite: int = 0
    out_of_range: int = 0
    non_monotonic: int = 0
    gaps: int = 0
    in_window: int = 0
    mag_in_window: int = 0

    @property
    def rejected(self) -> int:
        return self.non_finite + self.out_of_range + self.non_monotonic


@dataclass(frozen=True)
class AlignmentFailure:
    """One failed attempt: why, and the static window it had.

    Attributes
    ----------
    reason : why it failed, one line
    window_start_s, window_end_s : its static window (stamps), s; None without one
    samples : IMU samples in that window
    """

    reason: str
    window_start_s: float | None = None
    window_end_s: float | None = None
    samples: int = 0

    def to_dict(self) -> dict[str, object]:
        """Its entry in `alignment.json`'s ``failures``."""
        return {
            "reason": self.reason,
            "static_window": {"start": self.window_start_s, "end": self.window_end_s},
            "samples": self.samples,
        }


@dataclass(frozen=True, eq=False)
class AlignmentResult:
    """The outcome of an alignment.

    When ``status`` is "failed", ``reason`` says why and the attitude and bias fields are
    None: a failed alignment never yields numbers.

    Attributes
    ----------
    status : "aligned" or "failed"
    reason : why the window ended (or failed), one line
    mode : "coarse", "paper" or "full"
    bad_input : True when the failure is the data's fault (wrong units, no magnetometer):
        replay then exits with status 1 rather than 2
    window_start_s, window_end_s : the static window (stamps), s; the result holds at its end
    q_enu_flu : (4,) attitude of the IMU frame in ENU at the window end, scalar first
    attitude_cov_rad2 : (3, 3) covariance of the phi angle about the E, N, U axes
    coarse_q_enu_flu : (4,) the coarse alignment's attitude
    gyro_bias_rad_s, gyro_bias_cov : (3,), (3, 3) gyro bias (FLU) and its covariance
    accel_bias_m_s2, accel_bias_cov : (3,), (3, 3) accelerometer bias and covariance
    samples : IMU samples in the window
    rate_hz : the IMU rate estimated from the stamps
    lat_rad, lon_rad, h_m : where the alignment happened
    declination_rad : the declination used (for the compass heading in reports)
    heading_reference : "magnetic", or "none" when the heading is a choice (no
        magnetometer): then there is no compass heading
    failed_attempts : attempts that failed before this result (and this one, when it is a
        failure of a static window)
    failures : the most recent :data:`FAILURES_KEPT` of those, oldest first
    """

    status: str
    reason: str
    mode: str
    bad_input: bool = False
    window_start_s: float | None = None
    window_end_s: float | None = None
    q_enu_flu: FloatArray | None = None
    attitude_cov_rad2: FloatArray | None = None
    coarse_q_enu_flu: FloatArray | None = None
    gyro_bias_rad_s: FloatArray | None = None
    gyro_bias_cov: FloatArray | None = None
    accel_bias_m_s2: FloatArray | None = None
    accel_bias_cov: FloatArray | None = None
    samples: int = 0
    rate_hz: float = 0.0
    lat_rad: float = 0.0
    lon_rad: float = 0.0
    h_m: float = 0.0
    declination_rad: float = 0.0
    heading_reference: str = "magnetic"
    failed_attempts: int = 0
    failures: tuple[AlignmentFailure, ...] = ()

    @property
    def aligned(self) -> bool:
        return self.status == "aligned"

    def nav_initial_state(self) -> NavInitialState:
        """Where navigation starts from this result (position: where the unit stood)."""
        if not self.aligned:
            raise AlignerError(f"no navigation from a failed alignment ({self.reason})")
        assert self.q_enu_flu is not None and self.window_end_s is not None
        assert self.attitude_cov_rad2 is not None and self.gyro_bias_cov is not None
        assert self.gyro_bias_rad_s is not None and self.accel_bias_m_s2 is not None
        assert self.accel_bias_cov is not None
        return NavInitialState(
            stamp_s=self.window_end_s,
            q_enu_flu=self.q_enu_flu,
            lat_rad=self.lat_rad,
            lon_rad=self.lon_rad,
            h_m=self.h_m,
            attitude_cov_rad2=self.attitude_cov_rad2,
            gyro_bias_cov=self.gyro_bias_cov,
            accel_bias_cov=self.accel_bias_cov,
            gyro_bias_rad_s=self.gyro_bias_rad_s,
            accel_bias_m_s2=self.accel_bias_m_s2,
            heading_from_mag=self.heading_reference == "magnetic",
            level_from_accel=True,
        )

    def to_dict(self) -> dict[str, object]:
        """The `alignment.json` document (`inalign replay`); degrees only in `*_deg` fields."""
        doc: dict[str, object] = {
            "status": self.status,
            "reason": self.reason,
            "mode": self.mode,
            "static_window": {"start": self.window_start_s, "end": self.window_end_s},
            "samples": self.samples,
            "rate_hz": self.rate_hz,
            "heading_reference": self.heading_reference,
            "failed_attempts": self.failed_attempts,
            "failures": [failure.to_dict() for failure in self.failures],
        }
        if not self.aligned:
            doc.update(
                attitude=None,
                coarse=None,
                gyro_bias_rad_s=None,
                gyro_bias_stddev_rad_s=None,
                accel_bias_m_s2=None,
                accel_bias_stddev_m_s2=None,
            )
            return doc
        assert self.q_enu_flu is not None and self.attitude_cov_rad2 is not None
        assert self.coarse_q_enu_flu is not None and self.gyro_bias_rad_s is not None
        assert self.gyro_bias_cov is not None and self.accel_bias_m_s2 is not None
        assert self.accel_bias_cov is not None
        rpy = np.degrees(quat_to_euler(self.q_enu_flu))
        coarse_rpy = np.degrees(quat_to_euler(self.coarse_q_enu_flu))
        w, x, y, z = (float(v) for v in self.q_enu_flu)
        doc.update(
            attitude={
                "quaternion_xyzw": [x, y, z, w],
                "roll_deg": float(rpy[0]),
                "pitch_deg": float(rpy[1]),
                "yaw_deg": float(rpy[2]),
                "heading_deg": (
                    compass_heading_deg(float(rpy[2]))
                    if self.heading_reference == "magnetic"
                    else None
                ),
                "stddev_deg": np.degrees(np.sqrt(np.diag(self.attitude_cov_rad2))).tolist(),
            },
            coarse={
                "roll_deg": float(coarse_rpy[0]),
                "pitch_deg": float(coarse_rpy[1]),
                "yaw_deg": float(coarse_rpy[2]),
            },
            gyro_bias_rad_s=self.gyro_bias_rad_s.tolist(),
            gyro_bias_stddev_rad_s=np.sqrt(np.diag(self.gyro_bias_cov)).tolist(),
            accel_bias_m_s2=self.accel_bias_m_s2.tolist(),
            accel_bias_stddev_m_s2=np.sqrt(np.diag(self.accel_bias_cov)).tolist(),
        )
        return doc


def rate_from_stamps(stamps: npt.ArrayLike) -> float:
    """The IMU rate from the stamps of the first :data:`RATE_SAMPLES` usable samples (finite,
    in range, increasing): one over their median step, Hz."""
    return float(1.0 / np.median(np.diff(np.asarray(stamps, dtype=np.float64)[:RATE_SAMPLES])))


class RateEstimate:
    """:func:`rate_from_stamps` fed one sample at a time, as a node gets them: samples that
    are not usable are left out, as the Aligner leaves them out."""

    def __init__(self) -> None:
        self._stamps: list[float] = []
        self.rate_hz: float | None = None

    def add(self, stamp: float, gyro: Sequence[float], accel: Sequence[float]) -> None:
        if self.rate_hz is not None:
            return
        values = (*gyro, *accel)
        usable = all(map(math.isfinite, (stamp, *values))) and (
            max(map(abs, accel)) <= MAX_ACCEL_M_S2 and max(map(abs, gyro)) <= MAX_GYRO_RAD_S
        )
        if not usable or (self._stamps and not stamp > self._stamps[-1]):
            return
        self._stamps.append(stamp)
        if len(self._stamps) == RATE_SAMPLES:
            self.rate_hz = rate_from_stamps(self._stamps)


def gravity_sigma(noise: NoiseModel, gravity_m_s2: float) -> float:
    """How far |f| at rest may be from gravity without motion: bias and scale error, m/s²."""
    return math.hypot(float(np.max(noise.accel_bias_sigma_m_s2)), SCALE_TOLERANCE * gravity_m_s2)


def compass_heading_deg(yaw_enu_deg: float) -> float:
    """Compass heading (0 = north, clockwise) of an ENU yaw (0 = east, counter-clockwise)."""
    return (90.0 - yaw_enu_deg) % 360.0


# noise_model_hint: bounds, per axis, of a rate about zero and of a specific force about
# its mean that hold no motion a hand makes gently (an IMU held still by hand stays inside
# them, the start of a swing or of a drive leaves them).
QUIET_GYRO_RAD_S = math.radians(2.0)
QUIET_ACCEL_M_S2 = 0.15
# White noise has its one-sample Allan variance as its variance; motion, slow next to the
# sample rate, adds far more to the variance. At rest the ratio scatters about 1 as
# 1/sqrt(N): with fewer than HINT_MIN_SAMPLES samples it crosses this too often to say much.
WHITE_VARIANCE_RATIO = 2.0
HINT_MIN_SAMPLES = 20
# The detector's threshold sits a few tens of percent above the statistic's mean at rest. One
# sensor with twice the variance its model gives adds to that mean as much as a second sensor
# does: past the threshold, or to its edge when the other sensor is far quieter than its model.
NOISY_VARIANCE_RATIO = 2.0


def noise_model_hint(
    gyro_rad_s: npt.ArrayLike, accel_m_s2: npt.ArrayLike, noise: NoiseModel, rate_hz: float
) -> str:
    """What to add to the reason when the static detector ends a rest on samples that look static.

    The samples look static by a plain test that needs no noise model: on every axis the
    variance is at most :data:`WHITE_VARIANCE_RATIO` times the one-sample Allan variance
    (half the mean squared difference of successive samples: white noise and nothing
    slower), the rate stays within :data:`QUIET_GYRO_RAD_S` of zero (RMS, the gyro bias in
    it; a steady turn has no variance) and the specific force within :data:`QUIET_ACCEL_M_S2`
    of its mean (RMS).
    The one-sample Allan variance is also what the noise model predicts for one sample
    (ARW² · rate, VRW² · rate, the detector's σ²) and what smooth motion hardly changes: if
    it is above :data:`NOISY_VARIANCE_RATIO` times that for the gyro or the accelerometer
    (sums over the axes), the model rather than motion is the likely cause.

    Parameters
    ----------
    gyro_rad_s, accel_m_s2 : (N, 3) calibrated samples of the windows the detector rejected,
        rad/s, m/s²
    noise : the noise model the detector was built from
    rate_hz : the IMU rate, Hz

    Returns
    -------
    str, "" or a clause for the end of the reason ("; ...")
    """
    w = np.asarray(gyro_rad_s, dtype=np.float64).reshape(-1, 3)
    f = np.asarray(accel_m_s2, dtype=np.float64).reshape(-1, 3)
    if w.shape[0] < HINT_MIN_SAMPLES or not rate_hz > 0.0:
        return ""
    # The rate about zero (a steady turn has no variance), the specific force about its mean.
    if np.any(np.mean(w**2, axis=0) > QUIET_GYRO_RAD_S**2):
        return ""
    if np.any(f.var(axis=0) > QUIET_ACCEL_M_S2**2):
        return ""
    sensors = (
        ("gyro", w, noise.gyro_arw_rad_sqrt_s, "gyro_arw_deg_sqrt_h"),
        ("accelerometer", f, noise.accel_vrw_m_s_sqrt_s, "accel_vrw_m_s_sqrt_h"),
    )
    noisier = []
    for name, x, random_walk, parameter in sensors:
        white = 0.5 * np.mean(np.diff(x, axis=0) ** 2, axis=0)
        if np.any(x.var(axis=0, ddof=1) > WHITE_VARIANCE_RATIO * white):
            return ""
        model = float(np.sum(np.asarray(random_walk) ** 2)) * rate_hz
        if model > 0.0 and float(np.sum(white)) > NOISY_VARIANCE_RATIO * model:
            ratio = float(np.sum(white)) / model
            noisier.append(f"{name}: {ratio:.1f} times the variance {parameter} gives")
    if not noisier:
        return ""
    return (
        f"; the samples there look static, but noisier than the noise model ({'; '.join(noisier)})"
        f": {MODEL_MAY_NOT_FIT}; {ALLAN_ADVICE}"
    )


# What a failed attempt's reason says when the noise model looks wrong (noise_model_hint),
# and what to do about it.
MODEL_MAY_NOT_FIT = "the model may not fit this IMU"
ALLAN_ADVICE = (
    "`inalign allan` on a recording of it at rest writes one (noise.yaml, for --params or "
    "--params-file)"
)


@dataclass
class _Window:
    """Samples committed to the static window so far."""

    start_s: float
    end_s: float
    samples: int = 0
    accel_sum: FloatArray = field(default_factory=lambda: np.zeros(3))
    mag_sum: FloatArray = field(default_factory=lambda: np.zeros(3))
    mag_count: int = 0


class Aligner:
    """Streaming initial alignment; see the module docstring.

    Parameters
    ----------
    config : AlignerConfig
    noise : NoiseModel of the IMU (Allan analysis); sets the detector, the filter and the
        bias priors
    calibration : applied to every sample before anything else (None: identity)

    Attributes
    ----------
    state : AlignmentState
    result : the final result, None until there is one
    counts : SampleCounts of the input (``in_window``, ``mag_in_window``: of the current
        (or final) window, zero while waiting for the next rest)
    failed_attempts : static windows that failed so far (the final failure's too)
    failures : the most recent :data:`FAILURES_KEPT` of them, AlignmentFailure, oldest first
    rate_hz : the IMU rate, once estimated
    """

    def __init__(
        self,
        config: AlignerConfig | None = None,
        noise: NoiseModel | None = None,
        calibration: Calibration | None = None,
    ) -> None:
        self.config = config if config is not None else AlignerConfig()
        self.noise = noise if noise is not None else NoiseModel.gx2()
        self.calibration = calibration if calibration is not None else Calibration()
        self.gravity_m_s2 = float(earth.gravity(self.config.lat_rad, self.config.h_m))
        self.counts = SampleCounts()
        self.state = AlignmentState.WAITING
        self.result: AlignmentResult | None = None
        self.rate_hz = 0.0
        # Attempts that failed on the data, and the most recent of them.
        self.failed_attempts = 0
        self.failures: deque[AlignmentFailure] = deque(maxlen=FAILURES_KEPT)
        self._ending = False
        self._last_stamp = -math.inf
        # The first finite stamp, and whether every finite stamp so far equals it.
        self._first_stamp: float | None = None
        self._stamps_equal = True
        self._startup: list[
            tuple[
                float, FloatArray, FloatArray, FloatArray, bool, FloatArray, FloatArray, FloatArray
            ]
        ] = []
        self._detector: StreamingStaticDetector | None = None
        self._lag_samples = 0
        # Samples of the current rest not yet committed (the newest W, plus any bridged
        # non-quiet run), as (stamp, gyro, accel, mag) rows.
        self._lag: list[_Row] = []
        self._quiet_lost_at: float | None = None
        self._window: _Window | None = None
        self._coarse_rows: list[_Row] = []
        self._coarse_q: FloatArray | None = None
        self._navigator: Navigator | None = None
        self._leftover: list[tuple[float, FloatArray, FloatArray, FloatArray]] = []
        self._pending_nav: list[_Row] = []

    # ------------------------------------------------------------------------- input

    def add(
        self,
        stamps_s: npt.ArrayLike,
        gyro_rad_s: npt.ArrayLike,
        accel_m_s2: npt.ArrayLike,
        mag_t: npt.ArrayLike | None = None,
    ) -> AlignmentResult | None:
        """Feed samples (raw readings, FLU, SI); returns the result once alignment ends.

        Parameters
        ----------
        stamps_s : (N,) header stamps, s
        gyro_rad_s, accel_m_s2 : (N, 3) raw readings (the calibration is applied here)
        mag_t : (N, 3) raw magnetometer readings, tesla, NaN rows where there is none; or
            None

        After the result, further samples are kept as leftovers (:meth:`leftover`) for the
        navigation that follows.
        """
        t = np.asarray(stamps_s, dtype=np.float64).reshape(-1)
        n = t.shape[0]
        w = np.asarray(gyro_rad_s, dtype=np.float64).reshape(n, 3)
        f = np.asarray(accel_m_s2, dtype=np.float64).reshape(n, 3)
        m = np.full((n, 3), np.nan) if mag_t is None else np.asarray(mag_t, np.float64)
        m = m.reshape(n, 3)
        self.counts.received += n
        if self.result is not None:
            self._leftover.extend(zip(t.tolist(), w, f, m, strict=True))
            return self.result
        keep, gaps = self._screen(t, w, f)
        # Raw copies travel with the samples: what is left after the window goes to the
        # navigation, which applies the calibration itself.
        t, w_raw, f_raw, m_raw = t[keep], w[keep], f[keep], m[keep]
        w = self.calibration.apply_gyro(w_raw)
        f = self.calibration.apply_accel(f_raw)
        m = m_raw.copy()
        has_mag = np.all(np.isfinite(m), axis=1)
        if np.any(has_mag):
            m[has_mag] = self.calibration.apply_mag(m[has_mag])
        if self._detector is None:
            self._startup.extend(
                zip(t.tolist(), w, f, m, gaps.tolist(), w_raw, f_raw, m_raw, strict=True)
            )
            if len(self._startup) < RATE_SAMPLES:
                return None
            rows, self._startup = self._startup, []
            # The first RATE_SAMPLES samples, whatever the chunking (live == replay).
            first = rows[:RATE_SAMPLES]
            magnitude = float(np.median([np.linalg.norm(r[2]) for r in first]))
            if not 0.5 * self.gravity_m_s2 < magnitude < 1.5 * self.gravity_m_s2:
                self._fail(
                    f"specific force of the first samples is {magnitude:.3f}, expected about "
                    f"{self.gravity_m_s2:.3f} m/s^2: accelerometer not in m/s^2 or not working",
                    bad_input=True,
                )
                return self.result
            self._start_detector(np.array([r[0] for r in first]))
            t = np.array([r[0] for r in rows])
            w, f, m = (np.array([r[i] for r in rows]).reshape(-1, 3) for i in (1, 2, 3))
            gaps = np.array([r[4] for r in rows], dtype=bool)
            w_raw, f_raw, m_raw = (np.array([r[i] for r in rows]).reshape(-1, 3) for i in (5, 6, 7))
        assert self._detector is not None
        quiet = self._detector.update(t, w, f).window_static.tolist()
        for k, tk in enumerate(t.tolist()):
            if self.result is not None:
                self._leftover.append((tk, w_raw[k], f_raw[k], m_raw[k]))
                continue
            if gaps[k]:
                self.counts.gaps += 1
                if self._window is not None:
                    self._end_window(f"gap in the data at {tk:.3f} s")
                    if self.result is not None:
                        self._leftover.append((tk, w_raw[k], f_raw[k], m_raw[k]))
                        continue
            self._detect((tk, w[k], f[k], m[k], w_raw[k], f_raw[k], m_raw[k]), quiet[k])
        self._flush_navigator()
        return self.result

    def _screen(self, t: FloatArray, w: FloatArray, f: FloatArray) -> tuple[BoolArray, BoolArray]:
        """Which samples may be used (finite, in range, stamps increasing) and gap flags."""
        counts = self.counts
        finite = np.isfinite(t) & np.all(np.isfinite(w), axis=1) & np.all(np.isfinite(f), axis=1)
        counts.non_finite += int(np.count_nonzero(~finite))
        with np.errstate(invalid="ignore"):
            in_range = (np.abs(f) <= MAX_ACCEL_M_S2).all(axis=1) & (
                np.abs(w) <= MAX_GYRO_RAD_S
            ).all(axis=1)
        counts.out_of_range += int(np.count_nonzero(finite & ~in_range))
        keep = finite & in_range
        stamps = t[np.isfinite(t)]
        if stamps.shape[0]:
            if self._first_stamp is None:
                self._first_stamp = float(stamps[0])
            self._stamps_equal = self._stamps_equal and bool(np.all(stamps == self._first_stamp))
        gaps = np.zeros(t.shape[0], dtype=bool)
        last = self._last_stamp
        max_gap = self.config.max_gap_s
        for k in np.flatnonzero(keep).tolist():
            tk = float(t[k])
            if not tk > last:
                keep[k] = False
                counts.non_monotonic += 1
                continue
            gaps[k] = tk - last > max_gap and last > -math.inf
            last = tk
        self._last_stamp = last
        return keep, gaps[keep]

    def finish(self) -> AlignmentResult:
        """End of the data: close the static window as it stands and return the result.

        With no window open, a failure: that of the last failed attempt if there was one
        (its reason, with the number of failed attempts), else no rest or no valid samples.
        A failure here when at least half of the stamps did not increase says so first
        (:meth:`stamp_problem`) and is bad input.
        """
        self._ending = True
        if self.result is not None:
            return self.result
        if self._window is not None:
            self._end_window("end of data")
        elif self.failures:
            self._fail_after_attempts()
        else:
            valid = self.counts.received > self.counts.rejected
            self._fail("no rest found in the data" if valid else "no valid samples", not valid)
        result = self.result
        assert result is not None
        problem = self.stamp_problem()
        if problem is not None and not result.aligned and not result.bad_input:
            reason = f"{problem}: such samples are dropped; {result.reason}"
            self.result = replace(result, reason=reason, bad_input=True)
        return self.result

    def stamp_problem(self) -> str | None:
        """What is wrong with the stamps, when at least half of the samples were dropped for
        stamps that do not increase (else None): how many, and the value when all are equal."""
        counts = self.counts
        if counts.received == 0 or 2 * counts.non_monotonic < counts.received:
            return None
        text = f"{counts.non_monotonic} of {counts.received} stamps do not increase"
        if self._stamps_equal and self._first_stamp is not None:
            text += f" (all equal {self._first_stamp:.3f} s)"
        return text

    def leftover(self) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """Raw samples given after the window's end: (stamps, gyro, accel, mag)."""
        rows = self._leftover
        if not rows:
            return np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3))
        t = np.array([r[0] for r in rows])
        return (t, *(np.array([r[i] for r in rows]) for i in (1, 2, 3)))  # type: ignore[return-value]

    # --------------------------------------------------------------------- internals

    def _start_detector(self, stamps: FloatArray) -> None:
        self.rate_hz = rate_from_stamps(stamps)
        cfg = self.config
        glrt = GlrtConfig.from_noise_model(
            self.noise,
            self.rate_hz,
            window_s=cfg.detector_window_s,
            false_alarm=cfg.detector_false_alarm,
            bias_sigmas=cfg.detector_bias_sigmas,
            margin=cfg.detector_margin,
            gravity_m_s2=self.gravity_m_s2,
            gravity_sigma_m_s2=gravity_sigma(self.noise, self.gravity_m_s2),
        )
        self._detector = StreamingStaticDetector(glrt)
        self._lag_samples = glrt.window

    def _detect(self, row: _Row, quiet: bool) -> None:
        """One sample through the rest state machine (``quiet``: its window is static).

        ``row``: stamp, calibrated gyro, accel, mag, then the raw gyro, accel, mag.
        """
        t = row[0]
        if self._window is None:
            if quiet:
                self._window = _Window(start_s=t, end_s=t)
                self.state = AlignmentState.COARSE
                self._lag = [row]
                self._quiet_lost_at = None
            return
        self._lag.append(row)
        if quiet:
            self._quiet_lost_at = None
            while len(self._lag) > self._lag_samples:
                self._commit(self._lag.pop(0))
                if self.result is not None:
                    self._leave_lag()
                    return
            return
        if self._quiet_lost_at is None:
            self._quiet_lost_at = t
        # A window is quiet only if all its samples are: a disturbance of d seconds makes
        # d + W non-quiet windows, so the bridge covers motion_gap_s plus one window.
        if t - self._quiet_lost_at > self.config.motion_gap_s + self.config.detector_window_s:
            self._end_window(f"motion detected at {self._quiet_lost_at:.3f} s")
            if self.result is not None:
                self._leave_lag()

    def _leave_lag(self) -> None:
        """The samples not committed to the window go, raw, to the leftovers."""
        self._leftover.extend((r[0], r[4], r[5], r[6]) for r in self._lag)
        self._lag = []

    def _commit(self, row: _Row) -> None:
        """A sample of the static window: into the coarse sums and the filter."""
        t, f, m = row[0], row[2], row[3]
        win = self._window
        assert win is not None
        if win.samples == 0:
            win.start_s = t
        win.end_s = t
        win.samples += 1
        self.counts.in_window += 1
        has_mag = bool(np.all(np.isfinite(m)))
        self.counts.mag_in_window += has_mag
        win.accel_sum += f
        if has_mag:
            win.mag_sum += m
            win.mag_count += 1
        if self._coarse_q is None:
            self._coarse_rows.append(row)
            if t - win.start_s >= self.config.coarse_s:
                self._coarse_alignment()
                if self._window is not win:  # the attempt failed
                    return
        elif self._navigator is not None:
            self._pending_nav.append(row)
        if self.result is None and t - win.start_s >= self.config.max_static_s:
            self._end_window(f"static window reached its maximum of {self.config.max_static_s:g} s")

    def _coarse_alignment(self) -> None:
        win = self._window
        assert win is not None
        accel = win.accel_sum / win.samples
        magnitude = float(np.linalg.norm(accel))
        if abs(magnitude - self.gravity_m_s2) > GRAVITY_TOLERANCE * self.gravity_m_s2:
            self._fail(
                f"specific force at rest is {magnitude:.3f}, expected about "
                f"{self.gravity_m_s2:.3f} m/s^2: accelerometer not in m/s^2 or not working",
                bad_input=True,
            )
            return
        cfg = self.config
        if cfg.use_mag:
            if win.mag_count == 0:
                self._fail(
                    "no magnetometer samples during the rest: heading needs them "
                    "(check the magnetometer topic, or set use_mag false)",
                    bad_input=True,
                )
                return
            mag = win.mag_sum / win.mag_count
        else:
            mag = None
        try:
            self._coarse_q = self._coarse_from(accel, mag)
        except coarse.CoarseAlignmentError as error:
            self._fail(f"coarse alignment impossible: {error}")
            return
        self.state = AlignmentState.FINE if cfg.mode != "coarse" else AlignmentState.COARSE
        if cfg.mode == "coarse":
            self._coarse_rows = []
            return
        P0 = self._coarse_covariance(accel, mag, win.end_s - win.start_s)
        nav_config = replace(
            cfg.nav_config(), mag_bias_sigma_rad=self._mag_reference_sigma(accel, mag)
        )
        self._navigator = Navigator(
            self._initial_state(self._coarse_q, win.start_s, P0), self.noise, nav_config
        )
        rows, self._coarse_rows = self._coarse_rows, []
        self._pending_nav = rows
        self._flush_navigator()

    def _coarse_from(self, accel: FloatArray, mag: FloatArray | None) -> FloatArray:
        """Coarse attitude: leveling plus magnetic heading, or the chosen yaw without one."""
        if mag is not None:
            return coarse.coarse_alignment(accel, mag, self.config.declination_rad).q_enu_flu
        roll, pitch = coarse.level(accel)
        return euler_to_quat(roll, pitch, self.config.initial_yaw_rad)

    def _coarse_covariance(
        self, accel: FloatArray, mag: FloatArray | None, duration_s: float
    ) -> FloatArray:
        """Error covariance (16 states) of a coarse alignment from these window means.

        A horizontal accelerometer bias tilts the leveled frame by bias / g and, through the
        field's inclination, turns the magnetic heading: the attitude error is ``J b`` with
        ``J`` the Jacobian of the coarse attitude with respect to the bias (taken by finite
        differences of the very function used). Keeping that correlation in the prior is
        what stops the filter from claiming a tilt better than bias / g at rest. The
        magnetic heading's error is the reference's own (the last state, fully correlated
        with it) plus the readings' noise averaged over the window; without a magnetometer
        the yaw is the chosen one, exactly.
        """
        noise, cfg = self.noise, self.config
        q0 = self._coarse_from(accel, mag)
        step = 1e-4  # m/s^2: far above rounding, far below the bias
        J = np.empty((3, 3))
        for i in range(3):
            biased = accel.copy()
            biased[i] -= step
            J[:, i] = quat_to_rotvec(
                quat_multiply(self._coarse_from(biased, mag), quat_conjugate(q0))
            )
        J /= step
        if mag is not None:
            # The tilt turns the magnetic heading too, but that share of its error is the
            # reference's (in its sigma): heading updates cannot see it, so the prior must
            # not tie the heading to the accelerometer bias either.
            J[2, :] = 0.0
        P_ba = np.diag(noise.accel_bias_sigma_m_s2**2)
        level_noise = float(np.max(noise.accel_vrw_m_s_sqrt_s)) / (
            self.gravity_m_s2 * math.sqrt(duration_s)
        )
        win = self._window
        mag_samples = max(1, win.mag_count if win is not None else 1)
        reference = self._mag_reference_sigma(accel, mag)
        yaw_noise = (
            cfg.mag_sigma_rad / math.sqrt(mag_samples) if mag is not None else YAW_FRAME_SIGMA
        )
        n = em.N_BASE
        P = np.zeros((n, n))
        P[em.POS, em.POS] = np.eye(3) * 1e-6
        P[em.VEL, em.VEL] = np.eye(3) * 1e-6
        P[em.ATT, em.ATT] = J @ P_ba @ J.T + np.diag([level_noise**2, level_noise**2, yaw_noise**2])
        P[em.ATT, em.ACCEL_BIAS] = J @ P_ba
        P[em.ACCEL_BIAS, em.ATT] = P_ba @ J.T
        P[em.ACCEL_BIAS, em.ACCEL_BIAS] = P_ba
        P[em.GYRO_BIAS, em.GYRO_BIAS] = np.diag(noise.gyro_bias_sigma_rad_s**2)
        P[em.MAG_BIAS, em.MAG_BIAS] = reference**2
        if mag is not None:
            # phi_U = -(heading error) = -(the reference's error) - noise
            P[8, 8] += reference**2
            P[8, em.MAG_BIAS] = P[em.MAG_BIAS, 8] = -(reference**2)
        return 0.5 * (P + P.T)

    def _mag_reference_sigma(self, accel: FloatArray, mag: FloatArray | None) -> float:
        """How far magnetic north may be from where the filter takes it: the reference's
        own error and the share of the unobservable tilt (bias / g) that the field's
        inclination turns into heading (``tan I`` times it), which heading-only updates
        cannot remove either."""
        sigma = self.config.mag_heading_bias_sigma_rad
        if mag is None:
            return sigma
        up = accel / np.linalg.norm(accel)
        vertical = float(np.dot(mag, up))
        horizontal = float(np.linalg.norm(mag - vertical * up))
        tilt_floor = float(np.max(self.noise.accel_bias_sigma_m_s2)) / self.gravity_m_s2
        return math.hypot(sigma, abs(vertical) / max(horizontal, 1e-12) * tilt_floor)

    def _initial_state(self, q: FloatArray, stamp: float, P: FloatArray) -> NavInitialState:
        cfg, noise = self.config, self.noise
        return NavInitialState(
            stamp_s=stamp,
            q_enu_flu=q,
            lat_rad=cfg.lat_rad,
            lon_rad=cfg.lon_rad,
            h_m=cfg.h_m,
            attitude_cov_rad2=P[em.ATT, em.ATT],
            gyro_bias_cov=noise.gyro_bias_sigma_rad_s**2,
            accel_bias_cov=noise.accel_bias_sigma_m_s2**2,
            covariance=P,
        )

    def _flush_navigator(self) -> None:
        nav, rows = self._navigator, self._pending_nav
        if nav is None or not rows or self.state is not AlignmentState.FINE:
            return
        self._pending_nav = []
        t = np.array([r[0] for r in rows])
        nav.process(
            t,
            np.array([r[1] for r in rows]),
            np.array([r[2] for r in rows]),
            np.array([r[3] for r in rows]),
            np.ones(t.shape[0], dtype=bool),
        )

    def _end_window(self, why: str) -> None:
        win = self._window
        cfg = self.config
        duration = 0.0 if win is None or win.samples == 0 else win.end_s - win.start_s
        if win is None or duration < cfg.min_static_s or self._coarse_q is None:
            if self.state is not AlignmentState.FAILED:
                self._fail(
                    f"{why} after {duration:.2f} s of rest; at least {cfg.min_static_s:g} s needed"
                    + self._rejected_rest_hint()
                )
            return
        if cfg.mode == "coarse":
            accel = win.accel_sum / win.samples
            mag = win.mag_sum / win.mag_count if cfg.use_mag and win.mag_count else None
            q = self._coarse_from(accel, mag)
            P = self._coarse_covariance(accel, mag, win.end_s - win.start_s)
            self._finish(why, q=q, P=P, gyro_bias=np.zeros(3), accel_bias=np.zeros(3), coarse_q=q)
            return
        self._flush_navigator()
        nav = self._navigator
        assert nav is not None
        rejected = sum(nav.rejected.values())
        accepted = sum(nav.accepted.values())
        if accepted == 0 or rejected > 0.05 * (accepted + rejected):
            self._fail(
                f"diverging innovations: {rejected} of {accepted + rejected} updates rejected "
                "by the chi-square gate"
            )
            return
        # The level from the accelerometer alone: the whole window's mean specific force.
        nav.level(win.accel_sum / win.samples)
        P = np.array(nav.covariance)
        self._finish(
            why,
            q=nav.q_enu_flu,
            P=P,
            gyro_bias=nav.gyro_bias_rad_s,
            accel_bias=nav.accel_bias_m_s2,
            coarse_q=self._coarse_q,
        )

    def _rejected_rest_hint(self) -> str:
        """:func:`noise_model_hint` on the windows the detector is rejecting, if it is."""
        if self._quiet_lost_at is None:
            return ""
        rows = self._lag
        gyro, accel = np.array([r[1] for r in rows]), np.array([r[2] for r in rows])
        return noise_model_hint(gyro, accel, self.noise, self.rate_hz)

    def _finish(
        self,
        why: str,
        *,
        q: FloatArray,
        P: FloatArray,
        gyro_bias: FloatArray,
        accel_bias: FloatArray,
        coarse_q: FloatArray,
    ) -> None:
        win = self._window
        assert win is not None
        cfg = self.config
        gyro_bias_cov = np.array(P[em.GYRO_BIAS, em.GYRO_BIAS])
        if not cfg.use_mag:
            # With the heading chosen, the Earth rate is removed along a north that may be
            # anywhere: the horizontal rate the filter took for bias is uncertain by the
            # horizontal Earth rate (a unit vector of unknown azimuth times it: that
            # variance on each body axis across the horizontal plane).
            up = quat_to_dcm(q)[2]
            horizontal = (earth.OMEGA_E * math.cos(cfg.lat_rad)) ** 2
            gyro_bias_cov += horizontal * (np.eye(3) - np.outer(up, up))
        self.state = AlignmentState.ALIGNED
        self.result = AlignmentResult(
            status="aligned",
            failed_attempts=self.failed_attempts,
            failures=tuple(self.failures),
            reason=why,
            mode=cfg.mode,
            window_start_s=win.start_s,
            window_end_s=win.end_s,
            q_enu_flu=np.array(q, dtype=np.float64),
            attitude_cov_rad2=np.array(P[em.ATT, em.ATT]),
            coarse_q_enu_flu=np.array(coarse_q, dtype=np.float64),
            gyro_bias_rad_s=np.array(gyro_bias, dtype=np.float64),
            gyro_bias_cov=gyro_bias_cov,
            accel_bias_m_s2=np.array(accel_bias, dtype=np.float64),
            accel_bias_cov=np.array(P[em.ACCEL_BIAS, em.ACCEL_BIAS]),
            samples=win.samples,
            rate_hz=self.rate_hz,
            lat_rad=cfg.lat_rad,
            lon_rad=cfg.lon_rad,
            h_m=cfg.h_m,
            declination_rad=cfg.declination_rad,
            heading_reference="magnetic" if cfg.use_mag else "none",
        )

    def _fail(self, reason: str, bad_input: bool = False) -> None:
        """A failed attempt: the Aligner waits for the next rest, unless another rest cannot
        mend it (``bad_input``) or the data has ended; then it is the result."""
        win = self._window
        if win is not None:
            self.failed_attempts += 1
            self.failures.append(
                AlignmentFailure(
                    reason=reason,
                    window_start_s=win.start_s,
                    window_end_s=win.end_s,
                    samples=win.samples,
                )
            )
        if bad_input or self._ending:
            self._failed(AlignmentFailure(reason, *self._window_span()), bad_input)
            return
        self._next_attempt()

    def _fail_after_attempts(self) -> None:
        """The result at the end of the data after failed attempts: the last one's."""
        self._failed(self.failures[-1], bad_input=False)

    def _window_span(self) -> tuple[float | None, float | None, int]:
        win = self._window
        return (None, None, 0) if win is None else (win.start_s, win.end_s, win.samples)

    def _failed(self, failure: AlignmentFailure, bad_input: bool) -> None:
        """The final result: this failure, with the number of failed attempts if several."""
        n = self.failed_attempts
        reason = failure.reason if n <= 1 else f"{failure.reason} (the last of {n} failed attempts)"
        self.state = AlignmentState.FAILED
        self.result = AlignmentResult(
            status="failed",
            reason=reason,
            mode=self.config.mode,
            bad_input=bad_input,
            window_start_s=failure.window_start_s,
            window_end_s=failure.window_end_s,
            samples=failure.samples,
            rate_hz=self.rate_hz,
            lat_rad=self.config.lat_rad,
            lon_rad=self.config.lon_rad,
            h_m=self.config.h_m,
            declination_rad=self.config.declination_rad,
            failed_attempts=self.failed_attempts,
            failures=tuple(self.failures),
        )

    def _next_attempt(self) -> None:
        """Back to waiting for rest: the window and its filter go; the detector, the rate,
        the stamps and the counts of the input stay."""
        self.state = AlignmentState.WAITING
        self._window = None
        self._lag = []
        self._quiet_lost_at = None
        self._coarse_rows = []
        self._coarse_q = None
        self._navigator = None
        self._pending_nav = []
        self.counts.in_window = 0
        self.counts.mag_in_window = 0
