"""Navigator: quaternion strapdown at the IMU rate plus the closed-loop error-state EKF.

The strapdown (:mod:`inalign_core.strapdown`) integrates every IMU sample after removing the
estimated sensor biases (and scale factors); the EKF (:mod:`inalign_core.ekf`) propagates
the covariance of the error model (:mod:`inalign_core.error_model`) at the filter rate and,
whenever the caller's static detector says the unit is still, applies zero angular rate
(ZARU), zero velocity (ZUPT) and optionally position hold; with a magnetometer it also
applies a heading update. Every accepted update is fed back into the strapdown and the bias
estimates and the error state is zeroed (complementary, closed-loop filter).

Covariance propagation between filter epochs uses one step over the whole interval: the
system matrix is built from the attitude averaged between the two epochs and the specific
force averaged over the interval, and discretised by the Van Loan series. While moving, a
lower ``moving_filter_rate_hz`` may be used; an interval never mixes rest and motion (a
change of the static flag closes it). The covariances published with each sample are the
last epoch's carried over to the sample with that epoch's system matrix (second order,
positive definite), the body-frame twist resolved with the sample's own attitude: at 10 Hz
their standard deviations stay within about 1 % (pose) and 5 % (twist) of a filter at the
IMU rate on a pendulum swing (see the tests). The attitude covariance is that of the phi
angle (rotation-vector error about the ENU axes).

Two details keep the covariance honest at rest. The system matrix uses the known specific
force (gravity) and rate (Earth rate) instead of the measured ones: measured noise used as a
known coefficient would make heading and scale factors look observable. And the ZARU, which
averages the very gyro samples whose noise drove the attitude over the interval, is applied
first after the prediction with that cross-covariance (correlated process and measurement
noise); treated as independent, the tilt drift seen by the ZUPTs and the ZARU would count
the same noise twice and make the horizontal gyro biases overconfident.

The whole per-sample loop is one compiled kernel (:func:`inalign_core.navigation_kernel.
navigate`); the :class:`Navigator` owns its state (named records and the covariance
arrays) and hands it a block of samples at a time: the same numbers for any blocks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from inalign_core import earth, ekf, rotation
from inalign_core import error_model as em
from inalign_core import navigation_kernel as nk
from inalign_core.imu import NoiseModel
from inalign_core.types import FloatArray


class NavigationError(ValueError):
    """Invalid initial state, configuration or input arrays given to the Navigator."""


def _cov3(value: npt.ArrayLike, name: str) -> FloatArray:
    """A (3, 3) covariance from a matrix, a (3,) variance vector or a scalar variance."""
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim <= 1:
        arr = np.diag(np.broadcast_to(arr, (3,)))
    if arr.shape != (3, 3) or not np.all(np.isfinite(arr)):
        raise NavigationError(f"{name} must be a finite (3, 3) covariance, got shape {arr.shape}")
    return np.array(arr)


@dataclass(frozen=True, eq=False)
class NavInitialState:
    """Where navigation starts: attitude, position, velocity, bias estimates, covariances.

    Attributes
    ----------
    stamp_s : time of the state, s (samples before it are ignored)
    q_enu_flu : (4,) attitude, scalar first
    lat_rad, lon_rad, h_m : the origin of the ENU output; the geodetic position too unless
        ``pos_enu_m`` says otherwise
    pos_enu_m : (3,) position in that ENU frame, m (zero: at the origin)
    vel_enu_m_s : (3,) velocity, m/s
    gyro_bias_rad_s, accel_bias_m_s2 : (3,) bias estimates (FLU), subtracted from readings
    attitude_cov_rad2 : (3, 3) covariance of the phi angle (ENU), rad^2
    gyro_bias_cov, accel_bias_cov : (3, 3) bias covariances, (rad/s)^2 and (m/s^2)^2
    position_cov_m2 : (3, 3) ENU position covariance (the origin is the start: small)
    velocity_cov : (3, 3) ENU velocity covariance, (m/s)^2
    gyro_scale, accel_scale : (3,) scale-factor estimates (used with scale-factor states)
    gyro_scale_cov, accel_scale_cov : (3, 3) their covariances
    heading_from_mag : the heading came from the magnetic reference, so that its error is
        the reference's (the last state starts fully correlated with the yaw), not
        independent of it
    level_from_accel : the tilt came from the accelerometer, so that its error is the
        bias across gravity over g: the tilt starts as correlated with the accelerometer
        bias as their variances allow, and the zero-velocity updates, which see only
        their sum, cannot shrink either
    covariance : optional full (n, n) covariance in the error-state order; when given it
        replaces the blocks above (keeps e.g. the tilt / accelerometer-bias correlation
        built up during alignment)

    Any covariance may also be given as a (3,) vector of variances or a scalar.
    """

    stamp_s: float
    q_enu_flu: FloatArray
    lat_rad: float
    lon_rad: float
    h_m: float
    attitude_cov_rad2: FloatArray
    gyro_bias_cov: FloatArray
    accel_bias_cov: FloatArray
    pos_enu_m: FloatArray = field(default_factory=lambda: np.zeros(3))
    vel_enu_m_s: FloatArray = field(default_factory=lambda: np.zeros(3))
    gyro_bias_rad_s: FloatArray = field(default_factory=lambda: np.zeros(3))
    accel_bias_m_s2: FloatArray = field(default_factory=lambda: np.zeros(3))
    position_cov_m2: FloatArray = field(default_factory=lambda: np.eye(3) * 1e-6)
    velocity_cov: FloatArray = field(default_factory=lambda: np.eye(3) * 1e-4)
    gyro_scale: FloatArray = field(default_factory=lambda: np.zeros(3))
    accel_scale: FloatArray = field(default_factory=lambda: np.zeros(3))
    gyro_scale_cov: FloatArray = field(default_factory=lambda: np.eye(3) * 1e-4)
    accel_scale_cov: FloatArray = field(default_factory=lambda: np.eye(3) * 1e-4)
    heading_from_mag: bool = False
    level_from_accel: bool = False
    covariance: FloatArray | None = None

    def initial_covariance(self, n_states: int, mag_bias_var: float) -> FloatArray:
        """The (n, n) initial error-state covariance, ``mag_bias_var`` the variance of the
        magnetic reference's error (rad²)."""
        if self.covariance is not None:
            P = np.asarray(self.covariance, dtype=np.float64)
            if P.shape != (n_states, n_states):
                raise NavigationError(
                    f"covariance must have shape ({n_states}, {n_states}), got {P.shape}"
                )
            return np.array(P)
        P = np.zeros((n_states, n_states))
        P[em.POS, em.POS] = _cov3(self.position_cov_m2, "position_cov_m2")
        P[em.VEL, em.VEL] = _cov3(self.velocity_cov, "velocity_cov")
        P[em.ATT, em.ATT] = _cov3(self.attitude_cov_rad2, "attitude_cov_rad2")
        P[em.GYRO_BIAS, em.GYRO_BIAS] = _cov3(self.gyro_bias_cov, "gyro_bias_cov")
        P[em.ACCEL_BIAS, em.ACCEL_BIAS] = _cov3(self.accel_bias_cov, "accel_bias_cov")
        if n_states == em.N_WITH_SCALE:
            P[em.GYRO_SCALE, em.GYRO_SCALE] = _cov3(self.gyro_scale_cov, "gyro_scale_cov")
            P[em.ACCEL_SCALE, em.ACCEL_SCALE] = _cov3(self.accel_scale_cov, "accel_scale_cov")
        if self.level_from_accel:
            self._correlate_level(P)
        P[em.MAG_BIAS, em.MAG_BIAS] = mag_bias_var
        if self.heading_from_mag and mag_bias_var > 0.0:
            # phi_U = -(the reference's error) + the rest: as correlated as the yaw variance
            # allows (positive definite).
            yaw_var = max(float(P[8, 8]), 0.0)
            P[8, em.MAG_BIAS] = P[em.MAG_BIAS, 8] = -min(
                mag_bias_var, 0.99 * math.sqrt(yaw_var * mag_bias_var)
            )
        return P

    def _correlate_level(self, P: FloatArray) -> None:
        """The attitude / accelerometer-bias correlation of a level taken from the
        accelerometer.

        With the level at gravity's reaction, ``f^n x phi + C_nb b`` has no horizontal part:
        ``phi_E = -(C_nb b)_N / g`` and ``phi_N = (C_nb b)_E / g``, i.e. ``tilt = A b``. The
        tilt's cross-covariance is ``rho A P_b``, with the largest ``rho <= 1`` that keeps
        the tilt's conditional variance positive; the yaw's follows from its regression on
        the tilt (the Earth rate turns a tilt error into a yaw error), so the attitude's
        conditional covariance stays positive definite.
        """
        C = rotation.quat_to_dcm(np.asarray(self.q_enu_flu, dtype=np.float64))
        g = float(earth.gravity(self.lat_rad, self.h_m))
        A = np.zeros((2, 3))
        A[0] = -C[1] / g
        A[1] = C[0] / g
        P_b = P[em.ACCEL_BIAS, em.ACCEL_BIAS]
        tilt = P[6:8, 6:8]
        # rho^2 A P_b A^T <= tilt: rho^2 at most the smallest generalised eigenvalue.
        L_inv = np.linalg.inv(np.linalg.cholesky(tilt))
        ratio = float(np.linalg.eigvalsh(L_inv @ (A @ P_b @ A.T) @ L_inv.T)[-1])
        rho = min(1.0, 0.999 / math.sqrt(ratio)) if ratio > 0.0 else 0.0
        cross = np.zeros((3, 3))
        cross[0:2] = rho * A @ P_b
        cross[2] = P[8, 6:8] @ np.linalg.solve(tilt, cross[0:2])
        P[em.ATT, em.ACCEL_BIAS] = cross
        P[em.ACCEL_BIAS, em.ATT] = cross.T


@dataclass(frozen=True)
class NavConfig:
    """Navigator settings.

    Attributes
    ----------
    filter_rate_hz : covariance propagation / update rate while static (at most the IMU
        rate); also while moving unless ``moving_filter_rate_hz`` is set
    moving_filter_rate_hz : covariance propagation (and magnetometer update) rate while
        not static, or None for ``filter_rate_hz``. Without ZUPT/ZARU nothing needs the
        covariance at the IMU rate, and one longer step (order-3 series) is as accurate
        and far cheaper on long replays. Between epochs the published covariance is
        extrapolated from the last epoch: 10 Hz keeps it within a few per cent of the
        IMU-rate filter on a pendulum swing, 2 Hz does not (the specific force turns too
        much within an interval).
    zupt_when_static, zaru_when_static, position_hold_when_static : aiding applied while
        the caller's static flag is set (position hold keeps the position where the unit
        came to rest)
    mag_heading : apply magnetometer heading updates when magnetometer data is given
    mag_rate_hz : at most this many heading updates per second
    declination_rad : magnetic declination, east positive (0: "north" is magnetic north)
    zupt_sigma_m_s : residual motion allowed by a ZUPT, m/s
    position_hold_sigma_m : position hold standard deviation, m
    zaru_sigma_floor_rad_s : added (root-sum-square) to the white noise of the averaged
        gyro reading in a ZARU, for vibration, rad/s
    mag_sigma_rad : heading measurement standard deviation, rad
    gate_probability : chi-square gate probability of each update
    scale_factors : estimate gyro and accelerometer scale factors (22 states instead of 16)
    bias_model : "random_walk" or "gauss_markov" (see :class:`inalign_core.error_model.ErrorModel`)
    max_gap_s : a larger stamp step is a gap: not integrated, only the covariance grows
        (must exceed the sample interval: 0.2 s suits 100 Hz, not 5 Hz data)
    mag_bias_sigma_rad, mag_bias_tau_s : the magnetic reference's own error (a Gauss-Markov
        state: unknown declination, residual iron): heading updates cannot average it away
    level_from_accel : updates leave the accelerometer bias across gravity as it is (a
        consider state, the Schmidt-Kalman way: its covariance and correlations are kept,
        its estimate not moved): for a static window, where that bias cannot be told from a
        tilt, so that the level stays the accelerometer's and the bias keeps its prior
    keep_position : the updates but a position hold leave the position's estimate and
        variance as they are (a consider state, its correlations kept): rest constrains
        the change of position, not where the unit is
    rest_check : before aiding a rest, test that its specific force is gravity's reaction
        (gated like an update): a slow horizontal acceleration hardly changes ``|f|``, which
        is all a static detector can see before the attitude is known
    rest_accel_sigma_m_s2 : vibration allowed in that test, added to the white noise of
        the interval's mean reading, m/s²
    rest_recovery_s : a rest not aided this long (its zero-velocity update refused by its
        gate), whose specific-force residual is steady, gets the velocity covariance reset
        to take it: a gate never locks a rest out for good. A residual that changes (the
        acceleration of a drive the detector could not see) starts the count again
    rest_tilt_recovery_s : the same for a rest whose specific force keeps failing that
        test: after this long, steady, the tilt drifted beyond its covariance, and the tilt
        and velocity covariances are reset. Longer than ``rest_recovery_s``: over a shorter
        stretch the smooth peak of a drive's acceleration can look steady
    """

    filter_rate_hz: float = 100.0
    moving_filter_rate_hz: float | None = None
    zupt_when_static: bool = True
    zaru_when_static: bool = True
    position_hold_when_static: bool = False
    mag_heading: bool = True
    mag_rate_hz: float = 10.0
    declination_rad: float = 0.0
    zupt_sigma_m_s: float = 0.01
    position_hold_sigma_m: float = 0.01
    zaru_sigma_floor_rad_s: float = 0.0
    mag_sigma_rad: float = math.radians(3.0)
    gate_probability: float = 0.9999
    scale_factors: bool = False
    bias_model: em.BiasModel = "random_walk"
    max_gap_s: float = 0.2
    mag_bias_sigma_rad: float = math.radians(2.0)
    mag_bias_tau_s: float = 600.0
    level_from_accel: bool = False
    keep_position: bool = False
    rest_check: bool = False
    rest_accel_sigma_m_s2: float = 0.02
    rest_recovery_s: float = 1.0
    rest_tilt_recovery_s: float = 2.0

    def __post_init__(self) -> None:
        for name in (
            "rest_accel_sigma_m_s2",
            "rest_recovery_s",
            "rest_tilt_recovery_s",
            "filter_rate_hz",
            "mag_rate_hz",
            "zupt_sigma_m_s",
            "position_hold_sigma_m",
            "mag_sigma_rad",
            "max_gap_s",
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise NavigationError(f"NavConfig.{name} must be positive, got {value!r}")
        moving = self.moving_filter_rate_hz
        if moving is not None and not (math.isfinite(moving) and moving > 0.0):
            raise NavigationError(
                f"NavConfig.moving_filter_rate_hz must be positive or None, got {moving!r}"
            )
        floor = self.zaru_sigma_floor_rad_s
        if not (math.isfinite(floor) and floor >= 0.0):
            raise NavigationError(f"NavConfig.zaru_sigma_floor_rad_s must be >= 0, got {floor!r}")


@dataclass(frozen=True, eq=False)
class NavOutput:
    """Navigation outputs at the accepted input samples (N of them; N = 1 for :meth:`step`).

    Attributes
    ----------
    stamp_s : (N,) s
    q_enu_flu : (N, 4) attitude
    pos_enu_m : (N, 3) position in the ENU frame at the start point, m
    vel_enu_m_s : (N, 3) velocity in ENU, m/s
    vel_body_m_s : (N, 3) velocity in the body frame (FLU), m/s
    omega_body_rad_s : (N, 3) bias-corrected angular velocity of the body relative to ENU,
        in FLU, rad/s
    pose_cov : (N, 6, 6) covariance of [position ENU (m), phi angle ENU (rad)]
    twist_cov : (N, 6, 6) covariance of [vel_body (m/s), omega_body (rad/s)]
    accel_bias_m_s2 : (N, 3) the accelerometer bias estimate in effect at each sample (that
        of the last filter epoch at or before it), m/s²: the same whether the samples come
        one by one or in blocks
    """

    stamp_s: FloatArray
    q_enu_flu: FloatArray
    pos_enu_m: FloatArray
    vel_enu_m_s: FloatArray
    vel_body_m_s: FloatArray
    omega_body_rad_s: FloatArray
    pose_cov: FloatArray
    twist_cov: FloatArray
    accel_bias_m_s2: FloatArray

    def __len__(self) -> int:
        return int(self.stamp_s.shape[0])

    def take(self, rows: slice | npt.NDArray[np.bool_] | npt.NDArray[np.intp]) -> NavOutput:
        """The outputs at some of the samples (a slice, a mask or indices)."""
        return NavOutput(
            **{name: getattr(self, name)[rows] for name in NavOutput.__dataclass_fields__}
        )


def concatenate_outputs(first: NavOutput, second: NavOutput) -> NavOutput:
    """The outputs of two consecutive batches as one."""
    return NavOutput(
        **{
            name: np.concatenate([getattr(first, name), getattr(second, name)])
            for name in NavOutput.__dataclass_fields__
        }
    )


@dataclass
class NavStats:
    """Counters of what the Navigator did with its input.

    Attributes
    ----------
    samples : samples integrated
    before_start : samples older than the initial state, ignored
    non_monotonic : samples whose stamp did not increase, dropped
    non_finite : samples with NaN/Inf in gyro, accel or stamp, dropped
    gaps : stamp steps longer than ``max_gap_s`` (not integrated)
    filter_steps : covariance propagations
    mag_unusable : magnetometer samples with no usable heading (field vertical or zero)
    rest_refused : filter epochs at rest not aided because the specific force showed an
        acceleration
    recoveries : rests aided after the covariance was reset (``NavConfig.rest_recovery_s``)
    """

    samples: int = 0
    before_start: int = 0
    non_monotonic: int = 0
    non_finite: int = 0
    gaps: int = 0
    filter_steps: int = 0
    mag_unusable: int = 0
    rest_refused: int = 0
    recoveries: int = 0


def finite_rows(*arrays: FloatArray) -> npt.NDArray[np.bool_]:
    """True for the rows (samples) where every array, (N,) or (N, 3), is finite."""
    ok = np.isfinite(arrays[0])
    if ok.ndim == 2:
        ok = np.logical_and.reduce(ok, axis=1)
    for a in arrays[1:]:
        fine = np.isfinite(a)
        ok &= np.logical_and.reduce(fine, axis=1) if fine.ndim == 2 else fine
    return np.asarray(ok, dtype=np.bool_)


def _as_series(a: npt.ArrayLike, n: int, name: str) -> FloatArray:
    arr = np.asarray(a, dtype=np.float64)
    if arr.shape != (n, 3):
        raise NavigationError(f"{name} must have shape ({n}, 3), got {arr.shape}")
    return arr


def outputs_of(rows: npt.NDArray[np.void]) -> NavOutput:
    """The :class:`NavOutput` of :data:`~inalign_core.navigation_kernel.OUTPUT` records."""
    return NavOutput(
        stamp_s=rows["stamp"],
        q_enu_flu=rows["q"],
        pos_enu_m=rows["pos"],
        vel_enu_m_s=rows["vel"],
        vel_body_m_s=rows["vel_body"],
        omega_body_rad_s=rows["omega_body"],
        pose_cov=rows["pose_cov"],
        twist_cov=rows["twist_cov"],
        accel_bias_m_s2=rows["accel_bias"],
    )


class Navigator:
    """Strapdown navigation with the closed-loop EKF and stationary / magnetic aiding.

    Parameters
    ----------
    initial : NavInitialState
    noise : NoiseModel of the IMU (Allan-derived); sets the process noise and the ZARU noise
    config : NavConfig

    Notes
    -----
    Inputs are calibrated readings (``Calibration.apply_*`` already applied), gyro in rad/s,
    accelerometer in m/s^2 (specific force), magnetometer in tesla, all in the IMU's FLU
    frame, with stamps in seconds from the sample headers.
    """

    def __init__(
        self, initial: NavInitialState, noise: NoiseModel, config: NavConfig | None = None
    ) -> None:
        self.config = config if config is not None else NavConfig()
        cfg = self.config
        self.noise = noise
        self.model = em.ErrorModel(
            em.ProcessNoise.from_noise_model(noise),
            scale_factors=cfg.scale_factors,
            bias_model=cfg.bias_model,
            mag_bias_sigma_rad=cfg.mag_bias_sigma_rad,
            mag_bias_tau_s=cfg.mag_bias_tau_s,
        )
        n = self.model.n_states
        try:
            P0 = initial.initial_covariance(n, cfg.mag_bias_sigma_rad**2)
            self._P = ekf.check_covariance(P0, n)
        except ekf.EkfError as exc:
            raise NavigationError(f"initial covariance: {exc}") from None
        q0 = np.asarray(initial.q_enu_flu, dtype=np.float64)
        lat, lon, h = float(initial.lat_rad), float(initial.lon_rad), float(initial.h_m)
        if q0.shape != (4,) or not np.all(np.isfinite(q0)) or not np.linalg.norm(q0) > 0.0:
            raise NavigationError(f"q_enu_flu must be a finite non-zero (4,) quaternion, got {q0}")
        if not (math.isfinite(lat) and abs(lat) < 0.5 * math.pi):
            raise NavigationError(f"lat_rad must be inside (-pi/2, pi/2), got {lat}")
        self.lla0 = np.array([lat, lon, h], dtype=np.float64)
        enu = earth.EnuFrame(self.lla0)

        self._state = np.zeros(1, dtype=nk.NAV_STATE)
        s = self._state[0]
        s["sd"]["q"] = q0 / np.linalg.norm(q0)
        s["sd"]["v"] = np.asarray(initial.vel_enu_m_s, dtype=np.float64)
        pos0 = np.asarray(initial.pos_enu_m, dtype=np.float64)
        if pos0.shape != (3,) or not np.all(np.isfinite(pos0)):
            raise NavigationError(f"pos_enu_m must be a finite (3,) vector, got {pos0}")
        s["sd"]["lla"] = earth.enu_to_lla(pos0, self.lla0) if np.any(pos0) else self.lla0
        s["stamp"] = float(initial.stamp_s)
        s["gyro_bias"] = initial.gyro_bias_rad_s
        s["accel_bias"] = initial.accel_bias_m_s2
        if cfg.scale_factors:
            s["gyro_scale"] = initial.gyro_scale
            s["accel_scale"] = initial.accel_scale
        s["last_mag_stamp"] = -math.inf
        C0 = np.empty((3, 3))
        nk.dcm(s["sd"]["q"], C0)
        s["C_epoch"] = C0

        period = 1.0 / cfg.filter_rate_hz
        moving = cfg.moving_filter_rate_hz
        self._params = np.zeros(1, dtype=nk.NAV_PARAMS)
        p = self._params[0]
        p["start_s"] = float(initial.stamp_s)
        p["max_gap_s"] = cfg.max_gap_s
        p["rest_period_s"] = period
        p["moving_period_s"] = period if moving is None else 1.0 / moving
        p["mag_period_s"] = 1.0 / cfg.mag_rate_hz
        p["zaru"] = cfg.zaru_when_static
        p["zupt"] = cfg.zupt_when_static
        p["position_hold"] = cfg.position_hold_when_static
        p["use_mag"] = cfg.mag_heading
        p["level_from_accel"] = cfg.level_from_accel
        p["keep_position"] = cfg.keep_position
        p["rest_check"] = cfg.rest_check
        p["rest_accel_var"] = cfg.rest_accel_sigma_m_s2**2
        p["recovery_s"] = cfg.rest_recovery_s
        p["tilt_recovery_s"] = cfg.rest_tilt_recovery_s
        p["zupt_var"] = cfg.zupt_sigma_m_s**2
        p["hold_var"] = cfg.position_hold_sigma_m**2
        p["zaru_floor_var"] = cfg.zaru_sigma_floor_rad_s**2
        p["mag_var"] = cfg.mag_sigma_rad**2
        p["declination"] = cfg.declination_rad
        p["gate1"] = ekf.gate_threshold(cfg.gate_probability, 1)
        p["gate3"] = ekf.gate_threshold(cfg.gate_probability, 3)
        p["gyro_white"] = self.model.gyro_white
        p["accel_white"] = self.model.accel_white
        p["decay"] = self.model.decay
        p["origin_ecef"] = enu.origin_ecef
        p["c_ecef_enu"] = enu.c_ecef_enu

        self._qc_const = np.array(self.model.qc_const)
        # The first interval's record: at rest at the initial state.
        f0 = np.array([0.0, 0.0, float(earth.gravity(lat, h))])
        self._F = self.model.system_matrix(
            C0,
            f0,
            s["sd"]["v"],
            lat,
            h,
            omega_ib_flu_rad_s=C0.T @ earth.earth_rate_enu(lat),
            f_flu_m_s2=C0.T @ f0,
        )
        self._Qc = self.model.noise_density(C0)
        self._series = np.zeros((4, 144))
        s["epoch_stamp"] = float(initial.stamp_s)
        s["epoch_dt"] = period
        s["epoch_gyro_bias"] = s["gyro_bias"]
        s["epoch_gyro_scale"] = s["gyro_scale"]
        s["epoch_accel_bias"] = s["accel_bias"]

    # --- state ---------------------------------------------------------------------------

    @property
    def n_states(self) -> int:
        """Number of error states (16 or 22)."""
        return self.model.n_states

    @property
    def q_enu_flu(self) -> FloatArray:
        """Current attitude, (4,)."""
        return np.array(self._state[0]["sd"]["q"])

    @property
    def vel_enu_m_s(self) -> FloatArray:
        """Current velocity in ENU, (3,) m/s."""
        return np.array(self._state[0]["sd"]["v"])

    @property
    def lla(self) -> FloatArray:
        """Current ``[lat_rad, lon_rad, h_m]``."""
        return np.array(self._state[0]["sd"]["lla"])

    @property
    def pos_enu_m(self) -> FloatArray:
        """Current position in the ENU frame at the start point, (3,) m."""
        return earth.lla_to_enu(self.lla, self.lla0)

    @property
    def gyro_bias_rad_s(self) -> FloatArray:
        """Current gyro bias estimate (FLU), (3,) rad/s."""
        return np.array(self._state[0]["gyro_bias"])

    @property
    def accel_bias_m_s2(self) -> FloatArray:
        """Current accelerometer bias estimate (FLU), (3,) m/s^2."""
        return np.array(self._state[0]["accel_bias"])

    @property
    def gyro_scale(self) -> FloatArray:
        """Current gyro scale-factor estimate, (3,)."""
        return np.array(self._state[0]["gyro_scale"])

    @property
    def accel_scale(self) -> FloatArray:
        """Current accelerometer scale-factor estimate, (3,)."""
        return np.array(self._state[0]["accel_scale"])

    @property
    def mag_bias_rad(self) -> float:
        """Current estimate of the magnetic reference's error, rad."""
        return float(self._state[0]["mag_bias"][0])

    @property
    def covariance(self) -> FloatArray:
        """Current error-state covariance, (n, n) (a copy)."""
        return self._P.copy()

    @property
    def stamp_s(self) -> float:
        """Time of the current state, s."""
        return float(self._state[0]["stamp"])

    @property
    def stats(self) -> NavStats:
        """What was taken and dropped so far."""
        s = self._state[0]
        return NavStats(**{name: int(s[name]) for name in NavStats.__dataclass_fields__})

    @property
    def accepted(self) -> dict[str, int]:
        """Updates accepted so far, per measurement ("zaru", "zupt", ...) that had any."""
        counts = self._state[0]["accepted"]
        return {name: int(c) for name, c in zip(nk.MEASUREMENTS, counts, strict=True) if c}

    @property
    def rejected(self) -> dict[str, int]:
        """Updates rejected by the chi-square gate so far, per measurement that had any."""
        counts = self._state[0]["rejected"]
        return {name: int(c) for name, c in zip(nk.MEASUREMENTS, counts, strict=True) if c}

    def level(self, mean_specific_force_m_s2: npt.ArrayLike) -> float:
        """At the end of a static window: the level of its mean (calibrated) specific force
        (:func:`~inalign_core.navigation_kernel.level`); returns the tilt taken, rad."""
        f = np.asarray(mean_specific_force_m_s2, dtype=np.float64)
        if f.shape != (3,) or not np.all(np.isfinite(f)) or not np.linalg.norm(f) > 0.0:
            raise NavigationError(f"mean specific force must be 3 finite numbers, got {f}")
        return float(nk.level(self._state, f))

    def count_before_start(self, samples: int) -> None:
        """Count samples a caller dropped as older than the start (``stats.before_start``)."""
        self._state[0]["before_start"] += samples

    # --- processing ----------------------------------------------------------------------

    def step(
        self,
        stamp_s: float,
        gyro_rad_s: npt.ArrayLike,
        accel_m_s2: npt.ArrayLike,
        mag_t: npt.ArrayLike | None = None,
        static: bool = False,
    ) -> NavOutput | None:
        """Process one sample; returns its output, or None if the sample was dropped."""
        out = self.process(
            [stamp_s],
            np.reshape(gyro_rad_s, (1, 3)),
            np.reshape(accel_m_s2, (1, 3)),
            None if mag_t is None else np.reshape(mag_t, (1, 3)),
            [static],
        )
        return out if len(out) == 1 else None

    def process(
        self,
        stamps_s: npt.ArrayLike,
        gyro_rad_s: npt.ArrayLike,
        accel_m_s2: npt.ArrayLike,
        mag_t: npt.ArrayLike | None = None,
        static_flags: npt.ArrayLike | None = None,
    ) -> NavOutput:
        """Process a batch of samples in stamp order.

        Parameters
        ----------
        stamps_s : (N,) sample stamps, s
        gyro_rad_s : (N, 3) calibrated angular rate (FLU), rad/s
        accel_m_s2 : (N, 3) calibrated specific force (FLU), m/s^2
        mag_t : (N, 3) calibrated magnetic field (FLU), tesla, or None; rows with NaN
            are treated as "no magnetometer sample"
        static_flags : (N,) bool, True where the unit is at rest, or None (never at rest)

        Returns
        -------
        NavOutput at the accepted samples (dropped samples are counted in :attr:`stats`)
        """
        t = np.asarray(stamps_s, dtype=np.float64)
        if t.ndim != 1:
            raise NavigationError(f"stamps_s must have shape (N,), got {t.shape}")
        n = t.shape[0]
        samples = np.empty(n, dtype=nk.SAMPLE)
        samples["t"] = t
        samples["gyro"] = _as_series(gyro_rad_s, n, "gyro_rad_s")
        samples["accel"] = _as_series(accel_m_s2, n, "accel_m_s2")
        samples["mag"] = math.nan if mag_t is None else _as_series(mag_t, n, "mag_t")
        if static_flags is None:
            samples["static"] = False
        else:
            st = np.asarray(static_flags, dtype=bool)
            if st.shape != (n,):
                raise NavigationError(f"static_flags must have shape ({n},), got {st.shape}")
            samples["static"] = st
        return self._navigate(samples)

    def _navigate(self, samples: npt.NDArray[np.void]) -> NavOutput:
        """:meth:`process` of samples given as :data:`~inalign_core.navigation_kernel.SAMPLE`
        records (N,), in stamp order."""
        out = np.empty(samples.shape[0], dtype=nk.OUTPUT)
        count = nk.navigate(
            samples,
            self._state,
            self._params,
            self._P,
            self._qc_const,
            self._F,
            self._Qc,
            self._series,
            out,
        )
        s = self._state[0]
        if s["failure"]:
            name = nk.MEASUREMENTS[int(s["failed_measurement"])]
            problem = (
                "innovation is not finite"
                if s["failure"] == ekf.NOT_FINITE
                else "innovation covariance is not positive definite"
            )
            raise ekf.EkfError(f"measurement {name!r}: {problem}")
        return outputs_of(out[:count])


def warm_up() -> None:
    """Run every compiled kernel once, so that a node pays numba's compilation (or loading
    from its cache) at start and not in its first callbacks."""
    from inalign_core.static_detector import GlrtConfig, WindowDecision

    noise = NoiseModel.gx2()
    for scale_factors in (False, True):
        initial = NavInitialState(
            stamp_s=0.0,
            q_enu_flu=np.array([1.0, 0.0, 0.0, 0.0]),
            lat_rad=0.8,
            lon_rad=0.0,
            h_m=0.0,
            attitude_cov_rad2=np.full(3, 1e-4),
            gyro_bias_cov=np.full(3, 1e-6),
            accel_bias_cov=np.full(3, 1e-4),
        )
        config = NavConfig(scale_factors=scale_factors, position_hold_when_static=True)
        navigator = Navigator(initial, noise, config)
        t = np.arange(1, 31) * 0.01
        t[-1] += 1.5  # a gap
        gyro = np.zeros((30, 3))
        accel = np.tile([0.0, 0.0, 9.8], (30, 1))
        mag = np.tile([2e-5, 0.0, -4e-5], (30, 1))
        navigator.process(t, gyro, accel, mag, t < 0.15)
    glrt = GlrtConfig.from_noise_model(noise, 100.0)
    WindowDecision(glrt).update(np.zeros((30, 3)), np.tile([0.0, 0.0, 9.8], (30, 1)))
    from inalign_core.strapdown import Strapdown

    Strapdown(np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3), 0.8, 0.0, 0.0).integrate(
        np.zeros((2, 3)), np.zeros((2, 3)), 0.01
    )
