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
force averaged over the interval, and discretised by the Van Loan series (order 2 up to
50 ms, order 3 up to 1 s, the exact Van Loan solution beyond). While moving, a lower
``moving_filter_rate_hz`` may be used; an interval never mixes rest and motion (a change of
the static flag closes it). The covariances published with each sample are the last epoch's
carried over to the sample with that epoch's system matrix (second order, positive
definite), the body-frame twist resolved with the sample's own attitude: at 10 Hz their
standard deviations stay within about 1 % (pose) and 5 % (twist) of a filter at the IMU
rate on a pendulum swing (see the tests). The attitude covariance is that of the phi angle
(rotation-vector error about the ENU axes).

The per-sample work is one loop on plain floats (:func:`inalign_core.strapdown.mechanize`,
compiled by numba when it is installed, with the same numbers); the filter runs only at
its epochs, and the outputs are built for a whole batch at once. With
``strapdown.use_compiled("compiled")`` (the nodes, long replays) a Navigator made from then
on runs its filter epochs and outputs as compiled kernels too
(:mod:`inalign_core.filter_kernels`: the same numbers to rounding, a fraction of the
numpy calls per sample).

Two details keep the covariance honest at rest. The system matrix uses the known specific
force (gravity) and rate (Earth rate) instead of the measured ones: measured noise used as a
known coefficient would make heading and scale factors look observable. And the ZARU, which
averages the very gyro samples whose noise drove the attitude over the interval, is applied
first after the prediction with that cross-covariance (correlated process and measurement
noise); treated as independent, the tilt drift seen by the ZUPTs and the ZARU would count
the same noise twice and make the horizontal gyro biases overconfident.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
import numpy.typing as npt

from inalign_core import aiding, earth, ekf, filter_kernels
from inalign_core import error_model as em
from inalign_core import strapdown as strapdown_loop
from inalign_core.ekf import CorrectedState, ErrorStateEkf
from inalign_core.imu import NoiseModel
from inalign_core.rotation import quat_conjugate, quat_rotate, quat_to_dcm, skew
from inalign_core.strapdown import Strapdown
from inalign_core.types import FloatArray

# Position and phi among the error states (the pose covariance), and a 3 x 3 identity.
_POSE_INDEX = np.r_[0:3, 6:9]
_EYE3 = np.eye(3)
_NAN3 = (math.nan, math.nan, math.nan)


class _Epoch(NamedTuple):
    """What the outputs need from a filter epoch (they hold until the next one)."""

    P: FloatArray  # (n, n) error-state covariance after the epoch's updates
    dt: float  # the sample interval (white gyro noise of the published rate)
    gyro_bias: list[float]
    gyro_scale: list[float]
    stamp_s: float
    F: FloatArray  # (n, n) system matrix and (n, n) noise density of the epoch's step:
    Qc: FloatArray  # they carry P to the samples until the next epoch
    accel_bias: list[float]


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
    lat_rad, lon_rad, h_m : geodetic position; also the origin of the ENU output
    vel_enu_m_s : (3,) velocity, m/s
    gyro_bias_rad_s, accel_bias_m_s2 : (3,) bias estimates (FLU), subtracted from readings
    attitude_cov_rad2 : (3, 3) covariance of the phi angle (ENU), rad^2
    gyro_bias_cov, accel_bias_cov : (3, 3) bias covariances, (rad/s)^2 and (m/s^2)^2
    position_cov_m2 : (3, 3) ENU position covariance (the origin is the start: small)
    velocity_cov : (3, 3) ENU velocity covariance, (m/s)^2
    gyro_scale, accel_scale : (3,) scale-factor estimates (used with scale-factor states)
    gyro_scale_cov, accel_scale_cov : (3, 3) their covariances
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
    vel_enu_m_s: FloatArray = field(default_factory=lambda: np.zeros(3))
    gyro_bias_rad_s: FloatArray = field(default_factory=lambda: np.zeros(3))
    accel_bias_m_s2: FloatArray = field(default_factory=lambda: np.zeros(3))
    position_cov_m2: FloatArray = field(default_factory=lambda: np.eye(3) * 1e-6)
    velocity_cov: FloatArray = field(default_factory=lambda: np.eye(3) * 1e-4)
    gyro_scale: FloatArray = field(default_factory=lambda: np.zeros(3))
    accel_scale: FloatArray = field(default_factory=lambda: np.zeros(3))
    gyro_scale_cov: FloatArray = field(default_factory=lambda: np.eye(3) * 1e-4)
    accel_scale_cov: FloatArray = field(default_factory=lambda: np.eye(3) * 1e-4)
    covariance: FloatArray | None = None

    def initial_covariance(self, n_states: int) -> FloatArray:
        """The (n, n) initial error-state covariance."""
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
        return P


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
    scale_factors : estimate gyro and accelerometer scale factors (21 states)
    bias_model : "random_walk" or "gauss_markov" (see :class:`inalign_core.error_model.ErrorModel`)
    max_gap_s : a larger stamp step is a gap: not integrated, only the covariance grows
        (must exceed the sample interval: 0.2 s suits 100 Hz, not 5 Hz data)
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

    def __post_init__(self) -> None:
        for name in (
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
    """

    samples: int = 0
    before_start: int = 0
    non_monotonic: int = 0
    non_finite: int = 0
    gaps: int = 0
    filter_steps: int = 0
    mag_unusable: int = 0


def _dcm(q: FloatArray | list[float]) -> FloatArray:
    """``C_enu_flu`` of a unit quaternion, on scalars (``rotation.quat_to_dcm`` for one)."""
    w, x, y, z = q.tolist() if isinstance(q, np.ndarray) else q
    return np.array(
        [
            [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)],
            [2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x)],
            [2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)],
        ]
    )


def _covariance_series(records: list[_Epoch]) -> FloatArray:
    """Coefficients ``M_i`` of ``P(tau) = P + sum_{i=1..4} M_i tau^i`` of K epochs, (4, K, 144).

    ``P(tau) = Phi P Phi^T + Qc tau`` with the second-order ``Phi = I + A tau + B tau^2``
    (``A = F``, ``B = F^2 / 2``): ``Phi P Phi^T = P + (AP + PA^T) tau + (BP + PB^T + APA^T)
    tau^2 + (BPA^T + APB^T) tau^3 + BPB^T tau^4``, positive definite like P. Only the first
    12 states (position, velocity, phi, gyro bias) are formed: ``[i, k]`` holds epoch k's
    flattened 12 x 12 ``M_(i+1)``.
    """
    A = np.stack([r.F for r in records])
    P = np.stack([r.P for r in records])
    A12 = A[:, :12, :]
    A12t = np.swapaxes(A12, 1, 2)
    B12 = 0.5 * (A12 @ A)
    AP = A12 @ P
    BP = B12 @ P
    BPAt = BP @ A12t
    AP12 = AP[:, :, :12]
    BP12 = BP[:, :, :12]
    out = np.empty((4, len(records), 12, 12))
    out[0] = AP12 + np.swapaxes(AP12, 1, 2)
    out[0] += np.stack([r.Qc[:12, :12] for r in records])
    out[1] = BP12 + np.swapaxes(BP12, 1, 2) + AP @ A12t
    out[2] = BPAt + np.swapaxes(BPAt, 1, 2)
    out[3] = BP @ np.swapaxes(B12, 1, 2)
    return out.reshape(4, len(records), 144)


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


class _Resident(NamedTuple):
    """The compiled Navigator's state between its calls (:meth:`Navigator._sync`)."""

    ns: FloatArray
    counts: npt.NDArray[np.int64]
    P: FloatArray
    record: tuple[FloatArray, FloatArray, FloatArray]
    series: FloatArray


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
        )
        n = self.model.n_states
        try:
            self._ekf = ekf.ErrorStateEkf(
                initial.initial_covariance(n), gate_probability=cfg.gate_probability
            )
        except ekf.EkfError as exc:
            raise NavigationError(f"initial covariance: {exc}") from None
        q0 = np.asarray(initial.q_enu_flu, dtype=np.float64)
        self._strapdown = Strapdown(
            q0,
            np.asarray(initial.vel_enu_m_s, dtype=np.float64),
            float(initial.lat_rad),
            float(initial.lon_rad),
            float(initial.h_m),
            stamp_s=float(initial.stamp_s),
        )
        self.lla0 = np.array([initial.lat_rad, initial.lon_rad, initial.h_m], dtype=np.float64)
        self._enu = earth.EnuFrame(self.lla0)
        self._series_cache: tuple[_Epoch, FloatArray] | None = None
        self._start_stamp = float(initial.stamp_s)
        self._bg = [float(v) for v in initial.gyro_bias_rad_s]
        self._ba = [float(v) for v in initial.accel_bias_m_s2]
        self._sg = [float(v) for v in initial.gyro_scale] if cfg.scale_factors else [0.0] * 3
        self._sa = [float(v) for v in initial.accel_scale] if cfg.scale_factors else [0.0] * 3
        self._period = 1.0 / cfg.filter_rate_hz
        self._moving_period = (
            self._period if cfg.moving_filter_rate_hz is None else 1.0 / cfg.moving_filter_rate_hz
        )
        self._mag_period = 1.0 / cfg.mag_rate_hz
        self._gyro_white_var = noise.gyro_arw_rad_sqrt_s**2
        # Previous raw sample (stamp, gyro, accel) for the trapezoidal increments.
        self._prev: tuple[float, list[float], list[float]] | None = None
        self._last_dt = 0.0
        # Accumulators over the current filter interval.
        self._acc_dt = 0.0
        # ENU specific force times dt (3), raw angle increments (3), raw velocity
        # increments (3), summed over the interval.
        self._acc = [0.0] * 9
        self._C_prev_epoch = _dcm(q0)
        self._last_mag_stamp = -math.inf
        # Latest usable magnetometer reading of the current filter interval.
        self._pending_mag: list[float] | None = None
        self._was_static = False
        # Static flag of the last integrated sample (a flag change closes the interval).
        self._last_static = False
        self._hold_lla: tuple[float, float, float] | None = None
        self._stats = NavStats()
        # The state in the compiled Navigator's arrays after a compiled call (see _sync).
        self._resident: _Resident | None = None
        # (P, q, v, sample dt) at the last filter epoch: the outputs' covariances.
        # The first interval's system matrix: at rest at the initial state.
        C0 = _dcm(q0)
        f0 = np.array([0.0, 0.0, float(earth.gravity(initial.lat_rad, initial.h_m))])
        F0 = self.model.system_matrix(
            C0,
            f0,
            self._strapdown.v_enu,
            float(initial.lat_rad),
            float(initial.h_m),
            omega_ib_flu_rad_s=C0.T @ earth.earth_rate_enu(float(initial.lat_rad)),
            f_flu_m_s2=C0.T @ f0,
        )
        self._epoch_record = self._record(self._start_stamp, F0, self.model.noise_density(C0))
        self._g_cache = (math.nan, math.nan, 0.0)
        # The compiled filter epoch and outputs when chosen (strapdown.use_compiled
        # "compiled"), for the Navigator's whole life: its numbers never depend on chunking.
        self._kernels = filter_kernels.load() if strapdown_loop.compiled_chosen() else None
        fk = filter_kernels
        params = np.zeros(fk.PARAMS_SIZE)
        params[fk.P_ZARU_FLOOR_VAR] = cfg.zaru_sigma_floor_rad_s**2
        params[fk.P_ZUPT_VAR] = cfg.zupt_sigma_m_s**2
        params[fk.P_HOLD_VAR] = cfg.position_hold_sigma_m**2
        params[fk.P_DECLINATION] = cfg.declination_rad
        params[fk.P_MAG_VAR] = cfg.mag_sigma_rad**2
        qc_const, gyro_psd, accel_psd, decay = self.model.noise_parts
        params[fk.P_GYRO_WHITE_VAR : fk.P_GYRO_WHITE_VAR + 3] = self._gyro_white_var
        params[fk.P_ACCEL_WHITE_VAR : fk.P_ACCEL_WHITE_VAR + 3] = accel_psd
        params[fk.P_DECAY : fk.P_DECAY + 6] = decay
        params[fk.P_GATES + 1] = self._ekf.gate_threshold(1)
        params[fk.P_GATES + 3] = self._ekf.gate_threshold(3)
        self._kernel_params = params
        self._kernel_qc = qc_const.copy()  # writable, as the kernels were compiled for
        self._kernel_flags = [0] * fk.FLAGS_SIZE
        self._kernel_flags[fk.F_SCALE] = int(cfg.scale_factors)
        self._kernel_flags[fk.F_GYRO_ISOTROPIC] = int(np.all(gyro_psd == gyro_psd[0]))
        self._kernel_flags[fk.F_ACCEL_ISOTROPIC] = int(np.all(accel_psd == accel_psd[0]))
        self._kernel_frame = np.concatenate(
            [self._gyro_white_var, self._enu.origin_ecef, self._enu.c_ecef_enu.ravel()]
        )
        self._kernel_series: tuple[_Epoch, FloatArray] | None = None
        self._kernel_flag_array = np.array(self._kernel_flags, dtype=np.int64)
        # The whole batch in one compiled call (filter_kernels.navigate) where every filter
        # step it can meet but a long gap's is within the compiled prediction's reach.
        longest = max(self._period, self._moving_period) + cfg.max_gap_s
        self._navigate_compiled = self._kernels is not None and longest <= fk.MAX_COMPILED_STEP_S

    # --- state ---------------------------------------------------------------------------

    @property
    def n_states(self) -> int:
        """Number of error states (15 or 21)."""
        return self.model.n_states

    @property
    def q_enu_flu(self) -> FloatArray:
        """Current attitude, (4,)."""
        self._sync()
        return self._strapdown.q_enu_flu

    @property
    def vel_enu_m_s(self) -> FloatArray:
        """Current velocity in ENU, (3,) m/s."""
        self._sync()
        return self._strapdown.v_enu

    @property
    def lla(self) -> FloatArray:
        """Current ``[lat_rad, lon_rad, h_m]``."""
        self._sync()
        return self._strapdown.lla

    @property
    def pos_enu_m(self) -> FloatArray:
        """Current position in the ENU frame at the start point, (3,) m."""
        self._sync()
        return self._enu.from_lla(self._strapdown.lla)

    @property
    def gyro_bias_rad_s(self) -> FloatArray:
        """Current gyro bias estimate (FLU), (3,) rad/s."""
        self._sync()
        return np.array(self._bg)

    @property
    def accel_bias_m_s2(self) -> FloatArray:
        """Current accelerometer bias estimate (FLU), (3,) m/s^2."""
        self._sync()
        return np.array(self._ba)

    @property
    def gyro_scale(self) -> FloatArray:
        """Current gyro scale-factor estimate, (3,)."""
        self._sync()
        return np.array(self._sg)

    @property
    def accel_scale(self) -> FloatArray:
        """Current accelerometer scale-factor estimate, (3,)."""
        self._sync()
        return np.array(self._sa)

    @property
    def covariance(self) -> FloatArray:
        """Current error-state covariance, (n, n) (a copy)."""
        self._sync()
        return self._ekf.P.copy()

    @property
    def stamp_s(self) -> float:
        """Time of the current state, s."""
        self._sync()
        return float(self._strapdown.stamp_s)

    @property
    def stats(self) -> NavStats:
        """What was taken and dropped so far."""
        self._sync()
        return self._stats

    @property
    def ekf(self) -> ErrorStateEkf:
        """The error-state filter (covariance, update counts)."""
        self._sync()
        return self._ekf

    def _sync(self) -> None:
        """The Python state from the compiled Navigator's, when it holds it.

        Between compiled calls the state stays in the kernel's arrays (:class:`_Resident`):
        handing it to Python attributes and back took a live node a sixth of its time per
        sample. Whatever reads or changes the state in Python comes through here first.
        """
        resident = self._resident
        if resident is not None:
            self._resident = None
            self._take_kernel_state(*resident)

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
            np.array([stamp_s], dtype=np.float64),
            np.asarray(gyro_rad_s, dtype=np.float64).reshape(1, 3),
            np.asarray(accel_m_s2, dtype=np.float64).reshape(1, 3),
            None if mag_t is None else np.asarray(mag_t, dtype=np.float64).reshape(1, 3),
            np.array([static]),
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
        w = _as_series(gyro_rad_s, n, "gyro_rad_s")
        f = _as_series(accel_m_s2, n, "accel_m_s2")
        m = None if mag_t is None else _as_series(mag_t, n, "mag_t")
        if static_flags is None:
            st = np.zeros(n, dtype=bool)
        else:
            st = np.asarray(static_flags, dtype=bool)
            if st.shape != (n,):
                raise NavigationError(f"static_flags must have shape ({n},), got {st.shape}")
        if self._compiled_next():
            assert self._kernels is not None
            fk = filter_kernels
            inp = np.empty((n, fk.IN_SIZE))
            inp[:, fk.IN_T] = t
            inp[:, fk.IN_GYRO : fk.IN_GYRO + 3] = w
            inp[:, fk.IN_ACCEL : fk.IN_ACCEL + 3] = f
            inp[:, fk.IN_MAG : fk.IN_MAG + 3] = math.nan if m is None else m
            inp[:, fk.IN_STATIC] = st
            return self._navigate(self._kernels, inp, m is not None)
        return self._process(t, w, f, m, st)

    def _compiled_next(self) -> bool:
        """The next samples go to the compiled Navigator (whose state may be there still)."""
        return self._navigate_compiled and (self._resident is not None or not self._ekf.x.any())

    def process_sample(
        self,
        stamp_s: float,
        gyro_rad_s: Sequence[float],
        accel_m_s2: Sequence[float],
        mag_t: Sequence[float] | None,
        static: bool,
    ) -> NavOutput:
        """:meth:`process` of one sample given as floats: the same outputs, counts and state.

        A live node's call at the IMU rate: the compiled Navigator gets its input as one
        array made from the floats, where the array code of :meth:`process` makes it with
        half a dozen numpy calls (at 100 Hz, numpy's cost per call on a node's cold caches,
        5 to 10 us, is most of what a node spends).
        """
        if not self._compiled_next():
            return self.process(
                [stamp_s], [gyro_rad_s], [accel_m_s2], None if mag_t is None else [mag_t], [static]
            )
        assert self._kernels is not None
        # The kernel's input layout (IN_T, IN_GYRO, IN_ACCEL, IN_MAG, IN_STATIC) in one row.
        row = [stamp_s, *gyro_rad_s, *accel_m_s2, *(_NAN3 if mag_t is None else mag_t), static]
        return self._navigate(self._kernels, np.array([row], dtype=np.float64), mag_t is not None)

    def _process(
        self,
        t: FloatArray,
        w: FloatArray,
        f: FloatArray,
        m: FloatArray | None,
        st: npt.NDArray[np.bool_],
    ) -> NavOutput:
        """:meth:`process` on checked arrays, sample by sample in Python."""
        self._sync()
        n = t.shape[0]
        finite = finite_rows(t, w, f)
        mag_ok = np.zeros(n, dtype=bool) if m is None else finite_rows(m)
        t_list = t.tolist()
        w_list = w.tolist()
        f_list = f.tolist()
        finite_list = finite.tolist()
        static_list = st.tolist()
        mag_ok_list = mag_ok.tolist()
        use_mag = m is not None and self.config.mag_heading
        m_list: list[list[float]] = [] if m is None else m.tolist()

        stats = self._stats
        sd = self._strapdown
        start = self._start_stamp
        max_gap = self.config.max_gap_s
        rest_period, moving_period = self._period, self._moving_period
        # Outputs: the batch index of each accepted sample, its state after the sample
        # (10 floats each: q, v, lat, lon, h) and the filter epoch whose covariance and
        # biases hold at it (an index into ``covs``).
        out_index: list[int] = []
        states: list[float] = []
        out_epoch: list[int] = []
        covs = [self._epoch_record]
        # Raw increments (7 floats each) not yet integrated: the samples since the last
        # epoch run through the strapdown in one call, with the same biases.
        run: list[float] = []
        prev = self._prev
        if prev is None:
            prev_t, prev_w, prev_f = math.nan, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]
        else:
            prev_t, prev_w, prev_f = prev
        have_prev = prev is not None
        acc_dt = self._acc_dt
        stamp = sd.stamp_s
        last_dt = self._last_dt
        last_static = self._last_static
        for k in range(n):
            if not finite_list[k]:
                stats.non_finite += 1
                continue
            tk = t_list[k]
            if tk < start:
                stats.before_start += 1
                continue
            wk = w_list[k]
            fk = f_list[k]
            if have_prev:
                dt = tk - prev_t
                if not dt > 0.0:
                    stats.non_monotonic += 1
                    continue
                if dt > max_gap:
                    stats.gaps += 1
                    if run:
                        self._run_strapdown(run, states)
                        run = []
                    # Not integrated: the state is held and the covariance grows over the gap.
                    self._acc_dt = acc_dt
                    self._last_dt = last_dt
                    self._filter_epoch(acc_dt + dt, static=False, mag=None, stamp=tk)
                    acc_dt = 0.0
                    covs.append(self._epoch_record)
                    stamp = tk
                    states.extend(sd.state_row())
                else:
                    is_static = static_list[k]
                    if is_static is not last_static and acc_dt > 0.0:
                        # A filter interval never mixes rest and motion: the samples pending
                        # since the last epoch get theirs now, before this one (their outputs,
                        # maybe returned by an earlier call already, stay as they were).
                        self._run_strapdown(run, states)
                        run = []
                        self._acc_dt = acc_dt
                        self._last_dt = last_dt
                        self._filter_epoch(
                            acc_dt, static=last_static, mag=self._pending_mag, stamp=prev_t
                        )
                        acc_dt = 0.0
                        covs.append(self._epoch_record)
                    last_static = is_static
                    h = 0.5 * dt
                    run += (
                        (prev_w[0] + wk[0]) * h,
                        (prev_w[1] + wk[1]) * h,
                        (prev_w[2] + wk[2]) * h,
                        (prev_f[0] + fk[0]) * h,
                        (prev_f[1] + fk[1]) * h,
                        (prev_f[2] + fk[2]) * h,
                        dt,
                    )
                    last_dt = dt
                    acc_dt += dt
                    stamp += dt
                    if use_mag and mag_ok_list[k]:
                        self._pending_mag = m_list[k]
                    if acc_dt + 0.5 * dt >= (rest_period if is_static else moving_period):
                        self._run_strapdown(run, states)
                        run = []
                        self._acc_dt = acc_dt
                        self._last_dt = last_dt
                        self._filter_epoch(
                            acc_dt, static=is_static, mag=self._pending_mag, stamp=tk
                        )
                        acc_dt = 0.0
                        covs.append(self._epoch_record)
                        # The sample's output is the state after the epoch's feedback.
                        states[-10:] = sd.state_row()
            else:
                have_prev = True
                stamp = tk
                states.extend(sd.state_row())
            prev_t, prev_w, prev_f = tk, wk, fk
            out_index.append(k)
            out_epoch.append(len(covs) - 1)
        if run:
            self._run_strapdown(run, states)
        if have_prev:
            self._prev = (prev_t, prev_w, prev_f)
        self._acc_dt = acc_dt
        self._last_dt = last_dt
        self._last_static = last_static
        sd.stamp_s = stamp
        stats.samples += len(out_index)
        return self._outputs(t, w, out_index, states, out_epoch, covs)

    # --- internals -----------------------------------------------------------------------

    def _navigate(
        self, kernels: filter_kernels.Kernels, inp: FloatArray, has_mag: bool
    ) -> NavOutput:
        """:meth:`process` in one compiled call (:func:`filter_kernels.navigate`), with the
        Navigator's state handed to the kernel and taken back after it.

        ``inp`` (N, IN_SIZE): the samples in the kernel's layout (NaN magnetometer fields
        without one); ``has_mag``: a magnetometer series was given (``mag_t`` not None).
        """
        fk = filter_kernels
        t = inp[:, fk.IN_T]
        use_mag = has_mag and self.config.mag_heading
        resident = self._resident
        if resident is not None:
            # The kernel's arrays as the last call left them: its state, the covariance, the
            # last epoch and its series (valid where it says so), the counts accumulating.
            ns, counts, P, record_arrays, series = resident
            ns[fk.NS_STOP] = 0.0
            ns[fk.NS_USE_MAG] = float(use_mag)
        else:
            ns = self._kernel_state(use_mag)
            record = self._epoch_record
            cached = self._kernel_series
            if cached is not None and cached[0] is record:
                series = cached[1]
                ns[fk.NS_SERIES_OK] = 1.0
            else:
                series = np.empty((4, 144))
            counts = np.zeros(fk.COUNTS_SIZE, dtype=np.int64)
            P, record_arrays = self._ekf.P, (record.P, record.F, record.Qc)
        status, P, record_arrays, series, out, index = kernels.navigate(
            inp,
            ns,
            P,
            record_arrays,
            series,
            self._kernel_qc,
            self._kernel_params,
            self._kernel_flag_array,
            self._kernel_frame,
            counts,
        )
        self._resident = _Resident(ns, counts, P, record_arrays, series)
        if status != fk.DONE:
            self._sync()  # a failure's state, or the Python loop's turn
        if status == fk.FAILED:
            name = fk.MEASUREMENT_NAMES[counts[fk.C_ERROR_MEASUREMENT]]
            problem = (
                "innovation is not finite"
                if counts[fk.C_ERROR_OUTCOME] == fk.NOT_FINITE
                else "innovation covariance is not positive definite"
            )
            raise ekf.EkfError(f"measurement {name!r}: {problem}")
        k = out.shape[0]
        result = NavOutput(
            stamp_s=t[index],
            q_enu_flu=out[:, 0:4],
            pos_enu_m=out[:, 10 + fk.OUT_POS : 13 + fk.OUT_POS],
            vel_enu_m_s=out[:, 4:7],
            vel_body_m_s=out[:, 10 + fk.OUT_VEL_BODY : 13 + fk.OUT_VEL_BODY],
            omega_body_rad_s=out[:, 10 + fk.OUT_OMEGA_BODY : 13 + fk.OUT_OMEGA_BODY],
            pose_cov=out[:, 10 + fk.OUT_POSE : 46 + fk.OUT_POSE].reshape(k, 6, 6),
            twist_cov=out[:, 10 + fk.OUT_TWIST : 46 + fk.OUT_TWIST].reshape(k, 6, 6),
            accel_bias_m_s2=out[:, 10 + fk.OUT_ACCEL_BIAS : 13 + fk.OUT_ACCEL_BIAS],
        )
        if status == fk.STOPPED:
            # A gap longer than the compiled prediction covers: the rest in Python.
            first = int(ns[fk.NS_STOP])
            left = inp[first:]  # copied apart: the compiled outputs take contiguous arrays
            rest = self._process(
                left[:, fk.IN_T].copy(),
                left[:, fk.IN_GYRO : fk.IN_GYRO + 3].copy(),
                left[:, fk.IN_ACCEL : fk.IN_ACCEL + 3].copy(),
                left[:, fk.IN_MAG : fk.IN_MAG + 3].copy() if has_mag else None,
                left[:, fk.IN_STATIC] != 0.0,
            )
            result = concatenate_outputs(result, rest)
        return result

    def _kernel_state(self, use_mag: bool) -> FloatArray:
        """The Navigator's state as :func:`filter_kernels.navigate` takes it (``ns``)."""
        cfg = self.config
        sd = self._strapdown
        prev = self._prev
        pending = self._pending_mag
        hold = self._hold_lla
        record = self._epoch_record
        state = [
            *sd.mechanization_state(),
            sd.stamp_s,
            *self._bg,
            *self._ba,
            *self._sg,
            *self._sa,
            *self._acc,
            self._acc_dt,
            *(
                (math.nan, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
                if prev is None
                else (prev[0], *prev[1], *prev[2])
            ),
            float(prev is not None),
            self._last_dt,
            float(self._last_static),
            *((0.0, 0.0, 0.0) if pending is None else pending),
            float(pending is not None),
            *self._C_prev_epoch.ravel().tolist(),
            float(self._was_static),
            *((0.0, 0.0, 0.0) if hold is None else hold),
            float(hold is not None),
            self._last_mag_stamp,
            *self._g_cache,
            *record.gyro_bias,
            *record.gyro_scale,
            record.dt,
            *record.accel_bias,
            record.stamp_s,
            0.0,  # series_ok
            0.0,  # stop
            self._start_stamp,
            cfg.max_gap_s,
            self._period,
            self._moving_period,
            self._mag_period,
            self._period,
            float(use_mag),
            float(sd.hold_height),
            float(cfg.zaru_when_static),
            float(cfg.zupt_when_static),
            float(cfg.position_hold_when_static),
        ]
        return np.array(state, dtype=np.float64)

    def _take_kernel_state(
        self,
        ns: FloatArray,
        counts: npt.NDArray[np.int64],
        P: FloatArray,
        record: tuple[FloatArray, FloatArray, FloatArray],
        series: FloatArray,
    ) -> None:
        """The state, counters and last epoch back from :func:`filter_kernels.navigate`."""
        fk = filter_kernels
        v = ns.tolist()
        sd = self._strapdown
        sd.set_mechanization_state(v[fk.NS_S : fk.NS_S + 22])
        sd.stamp_s = v[fk.NS_STAMP]
        c = fk.NS_CORR
        self._bg, self._ba = v[c : c + 3], v[c + 3 : c + 6]
        self._sg, self._sa = v[c + 6 : c + 9], v[c + 9 : c + 12]
        self._acc[:] = v[fk.NS_ACC : fk.NS_ACC + 9]
        self._acc_dt = v[fk.NS_ACC_DT]
        if v[fk.NS_HAVE_PREV]:
            p = fk.NS_PREV
            self._prev = (v[p], v[p + 1 : p + 4], v[p + 4 : p + 7])
        self._last_dt = v[fk.NS_LAST_DT]
        self._last_static = bool(v[fk.NS_LAST_STATIC])
        if v[fk.NS_HAS_PENDING]:
            self._pending_mag = v[fk.NS_PENDING : fk.NS_PENDING + 3]
        else:
            self._pending_mag = None
        self._C_prev_epoch = ns[fk.NS_C_PREV : fk.NS_C_PREV + 9].reshape(3, 3).copy()
        self._was_static = bool(v[fk.NS_WAS_STATIC])
        if v[fk.NS_HAS_HOLD]:
            h = fk.NS_HOLD
            self._hold_lla = (v[h], v[h + 1], v[h + 2])
        self._last_mag_stamp = v[fk.NS_LAST_MAG]
        g = fk.NS_G_CACHE
        self._g_cache = (v[g], v[g + 1], v[g + 2])
        stats = self._stats
        c = counts.tolist()  # ints; a numpy scalar each would cost more
        stats.samples += c[fk.C_SAMPLES]
        stats.before_start += c[fk.C_BEFORE_START]
        stats.non_monotonic += c[fk.C_NON_MONOTONIC]
        stats.non_finite += c[fk.C_NON_FINITE]
        stats.gaps += c[fk.C_GAPS]
        stats.mag_unusable += c[fk.C_MAG_UNUSABLE]
        epochs = c[fk.C_FILTER_STEPS]
        stats.filter_steps += epochs
        if epochs:
            r = fk.NS_REC
            self._ekf.adopt_counts(
                P,
                {name: c[fk.C_ACCEPTED + i] for i, name in enumerate(fk.MEASUREMENT_NAMES)},
                {name: c[fk.C_REJECTED + i] for i, name in enumerate(fk.MEASUREMENT_NAMES)},
                c[fk.C_LAST_ACCEPTED],
            )
            self._epoch_record = _Epoch(
                record[0],
                v[r + fk.REC_DT],
                v[r : r + 3],
                v[r + 3 : r + 6],
                v[r + fk.REC_STAMP],
                record[1],
                record[2],
                v[r + fk.REC_ACCEL_BIAS : r + fk.REC_ACCEL_BIAS + 3],
            )
        if v[fk.NS_SERIES_OK]:
            self._kernel_series = (self._epoch_record, series)

    def _run_strapdown(self, run: list[float], states: list[float]) -> None:
        """Integrate raw increments with the current sensor corrections; states to ``states``."""
        bg, ba, sg, sa = self._bg, self._ba, self._sg, self._sa
        corrections = [
            *bg,
            *ba,
            1.0 + sg[0],
            1.0 + sg[1],
            1.0 + sg[2],
            1.0 + sa[0],
            1.0 + sa[1],
            1.0 + sa[2],
        ]
        self._strapdown.integrate_raw(run, corrections, self._acc, states)

    def _filter_epoch(
        self, T: float, *, static: bool, mag: list[float] | None, stamp: float
    ) -> None:
        """Propagate the covariance over ``T`` seconds, then apply the aiding and feed back."""
        if (
            self._kernels is not None
            and T <= filter_kernels.MAX_COMPILED_STEP_S
            and not self._ekf.x.any()
        ):
            self._compiled_epoch(self._kernels, T, static, mag, stamp)
            return
        cfg = self.config
        sd = self._strapdown
        row = sd.state_row()
        v = row[4:7]
        lat, lon, h = row[7], row[8], row[9]
        C_now = _dcm(row[0:4])
        C_mean = C_now + self._C_prev_epoch
        C_mean *= 0.5
        T_acc = self._acc_dt
        acc = self._acc
        if static:
            # At rest the true specific force is the reaction to gravity and the true rate
            # Earth rate. The measured ones carry sensor noise (and the attitude error);
            # used as known coefficients (f x phi, diag(w) ds) they would make heading and
            # scale factors look observable from noise, which they are not.
            f_n: FloatArray | list[float] = [0.0, 0.0, self._gravity(lat, h)]
        elif T_acc > 0.0:
            inv = 1.0 / T_acc
            f_n = [acc[0] * inv, acc[1] * inv, acc[2] * inv]
        else:
            # A gap right after an epoch: no samples in the interval.
            f_n = sd.specific_force_enu
        # Mean raw rate and specific force (FLU) over the interval.
        if T_acc > 0.0:
            inv = 1.0 / T_acc
            w_b_raw = np.array(acc[3:6]) * inv
            f_b_raw = np.array(acc[6:9]) * inv
        else:
            w_b_raw = np.zeros(3)
            f_b_raw = C_now.T @ sd.specific_force_enu
        if not cfg.scale_factors:
            w_b = f_b = None
        elif static:
            w_b = C_mean.T @ earth.earth_rate_enu(lat)
            f_b = C_mean.T @ np.asarray(f_n)
        else:
            w_b = (w_b_raw - np.array(self._bg)) / (1.0 + np.array(self._sg))
            f_b = (f_b_raw - np.array(self._ba)) / (1.0 + np.array(self._sa))
        F = self.model.system_matrix(C_mean, f_n, v, lat, h, omega_ib_flu_rad_s=w_b, f_flu_m_s2=f_b)
        Qc = self.model.noise_density(C_mean)
        if T <= 0.05:
            Phi, Qd = em.discretize(F, Qc, T, order=2)
        elif T <= 1.0:
            Phi, Qd = em.discretize(F, Qc, T, order=3)
        else:
            Phi, Qd = em.van_loan(F, Qc, T)
        self._ekf.predict(Phi, Qd)
        self._C_prev_epoch = C_now
        use_mag = self._close_interval(static, mag, stamp, (lat, lon, h))
        if not (static or use_mag):
            self._epoch_record = self._record(stamp, F, Qc)
            return

        n = self.model.n_states
        state = ekf.CorrectedState(
            q_enu_flu=np.array(row[0:4]),
            v_enu_m_s=np.array(v),
            lat_rad=lat,
            lon_rad=lon,
            h_m=h,
            gyro_bias_rad_s=np.array(self._bg),
            accel_bias_m_s2=np.array(self._ba),
            gyro_scale=np.array(self._sg),
            accel_scale=np.array(self._sa),
        )
        changed = False

        def apply(meas: aiding.Measurement) -> None:
            nonlocal changed
            if self._ekf.update(meas).accepted:
                ekf.feed_back(self._ekf.x, state)
                self._ekf.reset_state()
                changed = True

        if static:
            # ZARU first: its noise is correlated with the process noise of the prediction
            # just made (the same gyro samples), which only the first update can account for.
            if cfg.zaru_when_static and T_acc > 0.0:
                # Mean corrected rate over the interval (white noise ARW / sqrt(T)).
                w_corr = (w_b_raw - state.gyro_bias_rad_s) / (1.0 + state.gyro_scale)
                sigma = np.sqrt(self._gyro_white_var / T_acc + cfg.zaru_sigma_floor_rad_s**2)
                cross = (
                    self.model.gyro_noise_cross_covariance(F, C_mean, T_acc) if T_acc == T else None
                )
                apply(
                    aiding.zero_angular_rate(
                        w_corr,
                        _dcm(state.q_enu_flu),
                        state.lat_rad,
                        sigma,
                        n,
                        cross_covariance=cross,
                    )
                )
            if cfg.zupt_when_static:
                apply(aiding.zero_velocity(state.v_enu_m_s, cfg.zupt_sigma_m_s, n))
            if cfg.position_hold_when_static and self._hold_lla is not None:
                apply(
                    aiding.position_hold(
                        self._local_offset(state, self._hold_lla),
                        np.zeros(3),
                        cfg.position_hold_sigma_m,
                        n,
                    )
                )
        if use_mag and mag is not None:
            try:
                meas = aiding.magnetic_heading(
                    np.array(mag), _dcm(state.q_enu_flu), cfg.declination_rad, cfg.mag_sigma_rad, n
                )
            except aiding.AidingError:
                self._stats.mag_unusable += 1
            else:
                apply(meas)
        if changed:
            self._take_corrections(
                state.q_enu_flu,
                state.v_enu_m_s,
                (state.lat_rad, state.lon_rad, state.h_m),
                state.gyro_bias_rad_s,
                state.accel_bias_m_s2,
                state.gyro_scale,
                state.accel_scale,
            )
            self._C_prev_epoch = _dcm(state.q_enu_flu)
        self._epoch_record = self._record(stamp, F, Qc)

    def _close_interval(
        self,
        static: bool,
        mag: list[float] | None,
        stamp: float,
        lla: tuple[float, float, float],
    ) -> bool:
        """An epoch's bookkeeping: the interval's sums reset, the held position taken at the
        start of a rest; returns whether the epoch uses the magnetometer reading (which is
        then consumed)."""
        self._stats.filter_steps += 1
        self._acc_dt = 0.0
        self._acc[:] = [0.0] * 9
        if static and not self._was_static:
            self._hold_lla = lla
        self._was_static = static
        use_mag = mag is not None and stamp - self._last_mag_stamp >= self._mag_period - 1e-9
        if use_mag:
            self._last_mag_stamp = stamp
            self._pending_mag = None
        return use_mag

    def _take_corrections(
        self,
        q_enu_flu: FloatArray,
        v_enu_m_s: FloatArray,
        lla: tuple[float, float, float],
        gyro_bias: FloatArray,
        accel_bias: FloatArray,
        gyro_scale: FloatArray,
        accel_scale: FloatArray,
    ) -> None:
        """The filter-corrected state and sensor corrections into the strapdown."""
        self._strapdown.set_filter_state(q_enu_flu, v_enu_m_s, *lla)
        self._bg = gyro_bias.tolist()
        self._ba = accel_bias.tolist()
        if self.config.scale_factors:
            self._sg = gyro_scale.tolist()
            self._sa = accel_scale.tolist()

    def _compiled_epoch(
        self,
        kernels: filter_kernels.Kernels,
        T: float,
        static: bool,
        mag: list[float] | None,
        stamp: float,
    ) -> None:
        """:meth:`_filter_epoch` (system matrix, prediction, aiding) in one compiled call."""
        cfg = self.config
        fk = filter_kernels
        sd = self._strapdown
        row = sd.state_row()
        lat, lon, h = row[7], row[8], row[9]
        T_acc = self._acc_dt
        params = self._kernel_params
        params[fk.P_T] = T
        params[fk.P_T_ACC] = T_acc
        params[fk.P_ACC : fk.P_ACC + 9] = self._acc
        if static:
            params[fk.P_GRAVITY] = self._gravity(lat, h)
        elif not T_acc > 0.0:
            params[fk.P_SF_ENU : fk.P_SF_ENU + 3] = sd.specific_force_enu
        flags = self._kernel_flags.copy()
        flags[fk.F_STATIC] = int(static)
        if self._close_interval(static, mag, stamp, (lat, lon, h)):
            assert mag is not None
            flags[fk.F_MAG] = 1
            params[fk.P_MAG : fk.P_MAG + 3] = mag
        if static:
            if cfg.zaru_when_static and T_acc > 0.0:
                flags[fk.F_ZARU] = 1
                flags[fk.F_ZARU_CROSS] = int(T_acc == T)
            flags[fk.F_ZUPT] = int(cfg.zupt_when_static)
            if cfg.position_hold_when_static and self._hold_lla is not None:
                flags[fk.F_HOLD] = 1
                params[fk.P_HOLD_LLA : fk.P_HOLD_LLA + 3] = self._hold_lla
        s = np.array([*row, *self._bg, *self._ba, *self._sg, *self._sa])
        report = np.empty(8)
        P, F, Qc = kernels.filter_epoch(
            self._ekf.P,
            self._kernel_qc,
            s,
            self._C_prev_epoch,
            params,
            np.array(flags, dtype=np.int64),
            report,
        )
        outcomes = []
        for name, outcome in zip(fk.MEASUREMENT_NAMES, report[0:4].tolist(), strict=True):
            if outcome == fk.UNUSABLE:
                self._stats.mag_unusable += 1
            elif outcome in (fk.ACCEPTED, fk.REJECTED):
                outcomes.append((name, outcome == fk.ACCEPTED))
            elif outcome != fk.SKIPPED:
                self._ekf.adopt(P, outcomes)
                problem = (
                    "innovation is not finite"
                    if outcome == fk.NOT_FINITE
                    else "innovation covariance is not positive definite"
                )
                raise ekf.EkfError(f"measurement {name!r}: {problem}")
        self._ekf.adopt(P, outcomes)
        if any(accepted for _, accepted in outcomes):
            # (The kernel has put the corrected attitude into _C_prev_epoch.)
            self._take_corrections(
                s[0:4],
                s[4:7],
                (float(s[7]), float(s[8]), float(s[9])),
                s[10:13],
                s[13:16],
                s[16:19],
                s[19:22],
            )
        self._epoch_record = self._record(stamp, F, Qc)

    def _gravity(self, lat: float, h: float) -> float:
        """Normal gravity, recomputed only when the position has moved (about 1e-9 relative)."""
        lat_c, h_c, g = self._g_cache
        if not (abs(lat - lat_c) < 1e-6 and abs(h - h_c) < 1e-2):
            g = earth.gravity_at(lat, h)
            self._g_cache = (lat, h, g)
        return g

    @staticmethod
    def _local_offset(state: CorrectedState, ref: tuple[float, float, float]) -> FloatArray:
        """ENU metres of the state from a nearby reference point (first order)."""
        sl = math.sin(state.lat_rad)
        w2 = 1.0 - earth.E2 * sl * sl
        rn = earth.A / math.sqrt(w2)
        rm = rn * (1.0 - earth.E2) / w2
        return np.array(
            [
                (state.lon_rad - ref[1]) * (rn + state.h_m) * math.cos(state.lat_rad),
                (state.lat_rad - ref[0]) * (rm + state.h_m),
                state.h_m - ref[2],
            ]
        )

    def _series(self, records: list[_Epoch]) -> FloatArray:
        """:func:`_covariance_series` of the records; one epoch's is kept for the next call.

        Sample by sample (the strapdown node), every call until the next epoch needs the
        series of the same epoch.
        """
        cached = self._series_cache
        if len(records) == 1 and cached is not None and cached[0] is records[0]:
            return cached[1]
        series = _covariance_series(records)
        if len(records) == 1:
            self._series_cache = (records[0], series)
        return series

    def _record(self, stamp: float, F: FloatArray, Qc: FloatArray) -> _Epoch:
        """What the outputs need from a filter epoch (P is never modified in place)."""
        dt = self._last_dt if self._last_dt > 0.0 else self._period
        return _Epoch(self._ekf.P, dt, self._bg, self._sg, stamp, F, Qc, self._ba)

    def _output_covariances(
        self,
        records: list[_Epoch],
        sel: npt.NDArray[np.intp],
        stamps: FloatArray,
        q: FloatArray,
        v: FloatArray,
    ) -> tuple[FloatArray, FloatArray]:
        """Pose (position, phi) and body-twist covariances at N samples, (N, 6, 6) each.

        ``sel`` (N,) picks each sample's filter epoch, ``stamps`` (N,) s, ``q`` (N, 4) and
        ``v`` (N, 3) are the samples' stamps, attitude and velocity. A sample after its
        epoch gets the epoch's covariance carried over the ``tau`` seconds in between with
        the epoch's system matrix, ``Phi P Phi^T + Qc tau`` with ``Phi = I + F tau + F^2
        tau^2 / 2`` (:func:`_covariance_series`); the body-frame twist covariance is resolved
        with each sample's own attitude.
        """
        P = np.stack([r.P for r in records])
        dt = np.array([r.dt for r in records])
        tau = stamps - np.array([r.stamp_s for r in records])[sel]
        # Only the states the outputs need: position, velocity, phi, gyro bias.
        P_out = P[:, :12, :12][sel]
        later = np.flatnonzero(tau > 0.0)
        if later.size:
            epochs, inverse = np.unique(sel[later], return_inverse=True)
            series = self._series([records[e] for e in epochs.tolist()])
            # Horner in tau, element by element: a sample's numbers do not depend on which
            # other samples share the call (the chunking of the input).
            x = tau[later][:, None]
            grown = np.take(series[3], inverse, axis=0)
            grown *= x
            for i in (2, 1, 0):
                grown += np.take(series[i], inverse, axis=0)
                grown *= x
            P_out[later] += grown.reshape(-1, 12, 12)
        pose = P_out[:, _POSE_INDEX[:, None], _POSE_INDEX[None, :]]
        # v_b = C_bn v has the error C_bn (dv - [v x] phi); omega_b the residual gyro bias:
        # the twist depends on the velocity, attitude and gyro-bias errors (states 3..11).
        k = q.shape[0]
        C_bn = np.swapaxes(quat_to_dcm(q), 1, 2)
        J = np.zeros((k, 6, 9))
        J[:, 0:3, 0:3] = C_bn
        J[:, 0:3, 3:6] = -C_bn @ skew(v)
        J[:, 3, 6] = J[:, 4, 7] = J[:, 5, 8] = 1.0
        twist = J @ P_out[:, 3:12, 3:12] @ np.swapaxes(J, 1, 2)
        white = self._gyro_white_var[None, :] / dt[sel, None]
        twist[:, 3:6, 3:6] += white[:, :, None] * _EYE3
        twist = 0.5 * (twist + np.swapaxes(twist, 1, 2))
        return pose, twist

    def _compiled_outputs(
        self,
        kernels: filter_kernels.Kernels,
        t: FloatArray,
        w: FloatArray,
        out_index: list[int],
        rows: FloatArray,
        out_epoch: list[int],
        covs: list[_Epoch],
    ) -> NavOutput:
        """:meth:`_outputs` in one compiled call (:func:`filter_kernels.outputs`)."""
        fk = filter_kernels
        k = rows.shape[0]
        index = np.array(out_index, dtype=np.intp)
        stamps = t[index]
        samples = np.empty((k, 14))
        samples[:, 0:10] = rows
        samples[:, 10:13] = w[index]
        epoch_stamps = [r.stamp_s for r in covs]
        tau = samples[:, 13]
        tau[:] = stamps
        tau -= np.array(epoch_stamps)[out_epoch]
        # Covariance series of the epochs with samples after them (the last one is kept:
        # sample by sample, the calls until the next epoch need the same).
        series = np.zeros((len(covs), 4, 144))
        cached = self._kernel_series
        later = {e for e, after in zip(out_epoch, tau.tolist(), strict=True) if after > 0.0}
        for e in sorted(later):
            record = covs[e]
            if cached is not None and cached[0] is record:
                series[e] = cached[1]
            else:
                kernels.covariance_series(record.F, record.P, record.Qc, series[e])
                cached = (record, series[e].copy())
        self._kernel_series = cached
        epochs = np.array([[*r.gyro_bias, *r.gyro_scale, r.dt, *r.accel_bias] for r in covs])
        out = np.empty((k, fk.OUT_SIZE))
        kernels.outputs(
            samples,
            np.array(out_epoch, dtype=np.int64),
            np.array([r.P for r in covs]),
            series,
            epochs,
            self._kernel_frame,
            out,
        )
        return NavOutput(
            stamp_s=stamps,
            q_enu_flu=rows[:, 0:4],
            pos_enu_m=out[:, fk.OUT_POS : fk.OUT_POS + 3],
            vel_enu_m_s=rows[:, 4:7],
            vel_body_m_s=out[:, fk.OUT_VEL_BODY : fk.OUT_VEL_BODY + 3],
            omega_body_rad_s=out[:, fk.OUT_OMEGA_BODY : fk.OUT_OMEGA_BODY + 3],
            pose_cov=out[:, fk.OUT_POSE : fk.OUT_POSE + 36].reshape(k, 6, 6),
            twist_cov=out[:, fk.OUT_TWIST : fk.OUT_TWIST + 36].reshape(k, 6, 6),
            accel_bias_m_s2=out[:, fk.OUT_ACCEL_BIAS : fk.OUT_ACCEL_BIAS + 3],
        )

    def _outputs(
        self,
        t: FloatArray,
        w: FloatArray,
        out_index: list[int],
        states: list[float],
        out_epoch: list[int],
        covs: list[_Epoch],
    ) -> NavOutput:
        k = len(out_index)
        rows = np.array(states, dtype=np.float64).reshape(k, 10)
        if self._kernels is not None and k:
            return self._compiled_outputs(self._kernels, t, w, out_index, rows, out_epoch, covs)
        q = rows[:, 0:4]
        v = rows[:, 4:7]
        lla = rows[:, 7:10]
        index = np.array(out_index, dtype=np.intp)
        sel = np.array(out_epoch, dtype=np.intp)
        # Gyro readings corrected with the biases (and scale factors) of their epoch.
        bg = np.array([r.gyro_bias for r in covs], dtype=np.float64).reshape(-1, 3)
        sg = np.array([r.gyro_scale for r in covs], dtype=np.float64).reshape(-1, 3)
        w_corr = (w[index] - bg[sel]) / (1.0 + sg[sel])
        q_bn = quat_conjugate(q)
        v_b = quat_rotate(q_bn, v)
        w_in = earth.earth_rate_enu(lla[:, 0]) + earth.transport_rate_enu(lla[:, 0], lla[:, 2], v)
        omega_b = w_corr - quat_rotate(q_bn, w_in)
        stamps = t[index]
        pose_cov, twist_cov = self._output_covariances(covs, sel, stamps, q, v)
        return NavOutput(
            stamp_s=stamps,
            q_enu_flu=q,
            pos_enu_m=self._enu.from_lla(lla) if k else np.zeros((0, 3)),
            vel_enu_m_s=v,
            vel_body_m_s=v_b,
            omega_body_rad_s=omega_b,
            pose_cov=pose_cov,
            twist_cov=twist_cov,
            accel_bias_m_s2=np.array([r.accel_bias for r in covs], dtype=np.float64).reshape(-1, 3)[
                sel
            ],
        )
