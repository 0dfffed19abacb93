"""Navigation after alignment, as the strapdown node and `inalign replay` both run it.

A :class:`NavigationSession` starts a :class:`~inalign_core.navigation.Navigator` from an
:class:`~inalign_core.alignment.AlignmentResult` and feeds it raw samples: the calibration
first, then (mode ``full``) a static detector tuned with the estimated gyro bias, whose
decision on the newest window turns zero velocity and zero angular rate on while the unit
is still; magnetometer heading in mode ``full`` too. Modes ``coarse`` and ``paper`` navigate
unaided after alignment, as the paper did.

A newer result while a session navigates (:func:`reinitialise`) starts a session from it at
its stamp, where the earlier session had the unit (the odometry stays continuous), and
carries it over the samples since to the present: the new attitude and biases hold from the
present sample on, and no output goes back in time.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field, replace

import numpy as np
import numpy.typing as npt

from inalign_core import earth
from inalign_core import error_model as em
from inalign_core.alignment import MODES, AlignmentResult, gravity_sigma
from inalign_core.imu import Calibration, NoiseModel
from inalign_core.navigation import NavConfig, Navigator, NavOutput, finite_rows
from inalign_core.rotation import quat_conjugate, quat_multiply, quat_to_euler, quat_to_rotvec
from inalign_core.static_detector import GlrtConfig, WindowDecision
from inalign_core.types import FloatArray


class SessionError(ValueError):
    """A navigation session that cannot start (failed alignment, bad configuration)."""


@dataclass(frozen=True)
class NavSessionConfig:
    """Settings of navigation after alignment (the strapdown node's parameters, SI units).

    ``filter_rate_hz`` is the EKF rate at rest (zero velocity and zero angular rate
    updates); ``moving_filter_rate_hz`` the covariance propagation rate while moving, when
    only the (rate-limited) magnetometer heading needs the filter: one step of 0.1 s gives
    the same covariance as ten of 0.01 s to a fraction of a per cent (see
    :class:`~inalign_core.navigation.NavConfig`) at a tenth of the cost. None: as at rest.
    Keep ``filter_rate_hz`` at the IMU rate: each zero-rate and zero-velocity update
    averages the interval's samples, and longer intervals let the tilt and velocity errors
    that a rest should remove grow between updates into horizontal error.
    """

    mode: str = "full"
    lat_rad: float = math.radians(45.0)
    lon_rad: float = 0.0
    h_m: float = 0.0
    declination_rad: float = 0.0
    use_mag: bool = True
    filter_rate_hz: float = 100.0
    moving_filter_rate_hz: float | None = 10.0
    detector_window_s: float = 0.2
    detector_false_alarm: float = 1e-3
    detector_margin: float = 1.0
    zupt_sigma_m_s: float = 0.01
    mag_sigma_rad: float = math.radians(3.0)
    mag_rate_hz: float = 1.0
    mag_heading_bias_sigma_rad: float = math.radians(2.0)
    mag_heading_bias_tau_s: float = 600.0
    rest_recovery_s: float = 1.0
    rest_tilt_recovery_s: float = 2.0

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise SessionError(f"mode must be one of {', '.join(MODES)}, got {self.mode!r}")

    def nav_config(self) -> NavConfig:
        aided = self.mode == "full"
        return NavConfig(
            filter_rate_hz=self.filter_rate_hz,
            moving_filter_rate_hz=self.moving_filter_rate_hz,
            zupt_when_static=aided,
            zaru_when_static=aided,
            position_hold_when_static=False,
            rest_check=True,
            keep_position=True,
            rest_recovery_s=self.rest_recovery_s,
            rest_tilt_recovery_s=self.rest_tilt_recovery_s,
            mag_bias_sigma_rad=self.mag_heading_bias_sigma_rad,
            mag_bias_tau_s=self.mag_heading_bias_tau_s,
            mag_heading=aided and self.use_mag,
            mag_rate_hz=self.mag_rate_hz,
            declination_rad=self.declination_rad,
            zupt_sigma_m_s=self.zupt_sigma_m_s,
            mag_sigma_rad=self.mag_sigma_rad,
        )


# Stamps closer than this are the same sample: a stamp sent through a message's integer
# nanoseconds can come back one float64 step away (2.4e-7 s at today's Unix times).
SAME_STAMP_S = 1e-6


@dataclass(frozen=True)
class NavStart:
    """Where a session that continues an earlier one starts, in the earlier one's ENU frame.

    Attributes
    ----------
    origin_lla : (3,) the earlier session's origin ``[lat_rad, lon_rad, h_m]`` (odom's)
    pos_enu_m : (3,) the earlier session's position at the new start, m
    position_cov_m2 : (3, 3) its covariance there, m²
    """

    origin_lla: FloatArray
    pos_enu_m: FloatArray
    position_cov_m2: FloatArray


class NavigationSession:
    """Calibration, static detection and the Navigator on a stream of raw samples.

    Parameters
    ----------
    result : a successful alignment (its attitude, biases and covariances start navigation;
        samples stamped at or before its window end are ignored)
    noise : the IMU noise model
    calibration : applied to every sample first (None: identity)
    config : NavSessionConfig
    rate_hz : IMU rate (for the detector window); default: the alignment's estimate
    start : where it starts when it continues an earlier session (None: at the origin, the
        site of the result)
    track_s : how long the positions it outputs are kept for :meth:`position_at`, s (0: none)
    """

    def __init__(
        self,
        result: AlignmentResult,
        noise: NoiseModel,
        calibration: Calibration | None = None,
        config: NavSessionConfig | None = None,
        rate_hz: float | None = None,
        start: NavStart | None = None,
        track_s: float = 0.0,
    ) -> None:
        if not result.aligned:
            raise SessionError(f"cannot navigate from a failed alignment: {result.reason}")
        self.config = config if config is not None else NavSessionConfig()
        self.calibration = calibration if calibration is not None else Calibration()
        self._uncorrected = tuple(self.calibration.is_identity(s) for s in ("gyro", "accel", "mag"))
        self.result = result
        self.noise = noise
        self.rate_hz = rate_hz
        initial = result.nav_initial_state()
        if start is not None:
            lat, lon, h = (float(v) for v in start.origin_lla)
            initial = replace(
                initial,
                lat_rad=lat,
                lon_rad=lon,
                h_m=h,
                pos_enu_m=np.asarray(start.pos_enu_m, dtype=np.float64),
                position_cov_m2=np.asarray(start.position_cov_m2, dtype=np.float64),
            )
        self.initial = initial
        self.track_s = track_s
        # Blocks of (stamps (N,), positions (N, 3), position covariances (N, 3, 3)).
        self._track: deque[tuple[FloatArray, FloatArray, FloatArray]] = deque()
        self.navigator = Navigator(initial, noise, self.config.nav_config())
        self._start_position_cov = self.navigator.covariance[em.POS, em.POS]
        self.start_s = initial.stamp_s
        self._detector: WindowDecision | None = None
        if self.config.mode == "full":
            rate = rate_hz if rate_hz is not None else result.rate_hz
            assert result.gyro_bias_rad_s is not None and result.gyro_bias_cov is not None
            g = float(earth.gravity(initial.lat_rad, initial.h_m))
            glrt = GlrtConfig.from_noise_model(
                noise,
                rate,
                window_s=self.config.detector_window_s,
                false_alarm=self.config.detector_false_alarm,
                margin=self.config.detector_margin,
                gravity_m_s2=g,
                gravity_sigma_m_s2=gravity_sigma(noise, g),
                gyro_bias_rad_s=result.gyro_bias_rad_s,
                gyro_bias_sigma_rad_s=np.sqrt(np.diag(result.gyro_bias_cov)),
            )
            self._detector = WindowDecision(glrt)
        self._last_stamp = self.start_s
        self.static_samples = 0

    def process(
        self,
        stamps_s: npt.ArrayLike,
        gyro_rad_s: npt.ArrayLike,
        accel_m_s2: npt.ArrayLike,
        mag_t: npt.ArrayLike | None = None,
    ) -> NavOutput:
        """Navigate over raw samples; returns the outputs at the samples it used.

        Samples at or before the alignment's last one (within :data:`SAME_STAMP_S`) are
        ignored and counted in ``navigator.stats.before_start``; the detector takes only
        clean samples after the last one used, and the Navigator drops non-finite ones and
        stamps that do not increase (counted in ``navigator.stats``).
        """
        t = np.asarray(stamps_s, dtype=np.float64).reshape(-1)
        n = t.shape[0]
        gyro = np.asarray(gyro_rad_s, np.float64).reshape(n, 3)
        accel = np.asarray(accel_m_s2, np.float64).reshape(n, 3)
        mag = None if mag_t is None else np.asarray(mag_t, dtype=np.float64).reshape(n, 3)
        early = t <= self.start_s + SAME_STAMP_S
        if early.any():
            # The alignment's last sample (its state is the start) and older ones.
            self.navigator.count_before_start(int(np.count_nonzero(early)))
            keep = ~early
            t, gyro, accel = t[keep], gyro[keep], accel[keep]
            mag = None if mag is None else mag[keep]
            n = t.shape[0]
        # Uncorrected sensors are used as they are (nothing below writes into them).
        cal, same = self.calibration, self._uncorrected
        w, f = gyro, accel
        if not (same[0] and same[1]):
            with np.errstate(invalid="ignore", over="ignore"):  # NaN/Inf rows: dropped below
                w = gyro if same[0] else cal.apply_gyro(gyro)
                f = accel if same[1] else cal.apply_accel(accel)
        m: FloatArray | None = None
        if mag is not None and same[2]:
            m = mag
        elif mag is not None:
            ok = finite_rows(mag)
            if ok.all():
                m = cal.apply_mag(mag)
            else:
                m = mag.copy()
                if ok.any():
                    m[ok] = cal.apply_mag(m[ok])
        static = None
        if self._detector is not None:
            # The detector only takes clean, increasing samples; others get no aiding.
            usable = finite_rows(t, w, f)
            if (
                n
                and usable.all()
                and t[0] > self._last_stamp
                and (n == 1 or bool((t[1:] > t[:-1]).all()))
            ):
                # All of them: the usual case, and every sample of a live node.
                self._last_stamp = float(t[-1])
                _, static = self._detector.update(w, f)
            else:
                static = self._detector_some(t, w, f, usable)
            self.static_samples += int(np.count_nonzero(static))
        out = self.navigator.process(t, w, f, m, static)
        if self.track_s > 0.0 and len(out):
            self._keep_track(out)
        return out

    def _detector_some(
        self, t: FloatArray, w: FloatArray, f: FloatArray, usable: npt.NDArray[np.bool_]
    ) -> npt.NDArray[np.bool_]:
        """The detector's flags when some samples are not clean or do not increase: those
        get False, the others go to the detector."""
        assert self._detector is not None
        increasing: list[int] = []
        last = self._last_stamp
        for k, (clean, stamp) in enumerate(zip(usable.tolist(), t.tolist(), strict=True)):
            if clean and stamp > last:
                increasing.append(k)
                last = stamp
        self._last_stamp = last
        static = np.zeros(t.shape[0], dtype=bool)
        if increasing:
            _, window_static = self._detector.update(w[increasing], f[increasing])
            static[increasing] = window_static
        return static

    def _keep_track(self, out: NavOutput) -> None:
        track = self._track
        track.append(
            (np.array(out.stamp_s), np.array(out.pos_enu_m), np.array(out.pose_cov[:, 0:3, 0:3]))
        )
        oldest = float(out.stamp_s[-1]) - self.track_s
        while len(track) > 1 and float(track[0][0][-1]) < oldest:
            track.popleft()

    def position_at(self, stamp_s: float) -> tuple[FloatArray, FloatArray]:
        """Where the session had the unit at a stamp: the position (3,) m in its ENU frame
        and its covariance (3, 3) m².

        The output at the last sample at or before the stamp; the start at or before the
        start; the oldest output kept if the stamp is older than that (``track_s``); the
        present without a track.
        """
        if stamp_s <= self.start_s + SAME_STAMP_S:
            return np.array(self.initial.pos_enu_m), self._start_position_cov.copy()
        if not self._track:
            return self.navigator.pos_enu_m, self.navigator.covariance[em.POS, em.POS]
        for stamps, pos, cov in reversed(self._track):
            k = int(np.searchsorted(stamps, stamp_s + SAME_STAMP_S, side="right")) - 1
            if k >= 0:
                return pos[k].copy(), cov[k].copy()
        _, pos, cov = self._track[0]
        return pos[0].copy(), cov[0].copy()


@dataclass(frozen=True)
class Reinitialisation:
    """What a newer alignment result changed in a running navigation (:func:`reinitialise`).

    Attributes
    ----------
    result_s : the newer result's stamp (the end of its static window), s
    present_s : the stamp of the earlier session's last output, where the two are compared, s
    samples : samples the new session was carried over, from the result to the present
    attitude_change_rad : the angle between the two attitudes at the present, rad
    rpy_change_rad : (3,) new minus earlier roll, pitch and yaw there (yaw wrapped), rad
    position_change_m : (3,) new minus earlier position there, m
    gyro_bias_change_rad_s, accel_bias_change_m_s2 : (3,) new minus earlier bias estimates
    """

    result_s: float
    present_s: float
    samples: int
    attitude_change_rad: float
    rpy_change_rad: FloatArray = field(default_factory=lambda: np.zeros(3))
    position_change_m: FloatArray = field(default_factory=lambda: np.zeros(3))
    gyro_bias_change_rad_s: FloatArray = field(default_factory=lambda: np.zeros(3))
    accel_bias_change_m_s2: FloatArray = field(default_factory=lambda: np.zeros(3))


def reinitialise(
    earlier: NavigationSession,
    result: AlignmentResult,
    stamps_s: npt.ArrayLike,
    gyro_rad_s: npt.ArrayLike,
    accel_m_s2: npt.ArrayLike,
    mag_t: npt.ArrayLike | None = None,
    *,
    noise: NoiseModel | None = None,
    calibration: Calibration | None = None,
    config: NavSessionConfig | None = None,
    rate_hz: float | None = None,
) -> tuple[NavigationSession, NavOutput, Reinitialisation]:
    """A session from a newer alignment result, taking over from one that navigates.

    It starts at the result's stamp where ``earlier`` had the unit then (its position and
    that position's covariance, in its ENU frame: the odometry does not jump), with the
    result's attitude, biases and their covariances, and is carried over the given raw
    samples (those after the result's stamp: the samples ``earlier`` navigated since, and
    any newer) to the present.

    Parameters
    ----------
    earlier : the running session (best kept with a ``track_s`` that covers the samples)
    result : the newer alignment result
    stamps_s, gyro_rad_s, accel_m_s2, mag_t : raw samples, (N,), (N, 3) each, in stamp order
    noise, calibration, config, rate_hz : of the new session (default: those of ``earlier``)

    Returns
    -------
    the new session (its ``track_s`` that of ``earlier``); its outputs after the earlier
    session's last one (those to publish: no stamp goes back); what changed
    """
    if result.window_end_s is None:
        raise SessionError(f"cannot navigate from a failed alignment: {result.reason}")
    t = np.asarray(stamps_s, dtype=np.float64).reshape(-1)
    later = t > result.window_end_s + SAME_STAMP_S
    t = t[later]
    w = np.asarray(gyro_rad_s, dtype=np.float64).reshape(-1, 3)[later]
    f = np.asarray(accel_m_s2, dtype=np.float64).reshape(-1, 3)[later]
    m = None if mag_t is None else np.asarray(mag_t, dtype=np.float64).reshape(-1, 3)[later]
    pos, cov = earlier.position_at(result.window_end_s)
    start = NavStart(earlier.navigator.lla0, pos, cov)
    session = NavigationSession(
        result,
        noise if noise is not None else earlier.noise,
        calibration if calibration is not None else earlier.calibration,
        config if config is not None else earlier.config,
        rate_hz if rate_hz is not None else earlier.rate_hz,
        start=start,
        track_s=earlier.track_s,
    )
    out = session.process(t, w, f, m)
    old = earlier.navigator
    present = old.stamp_s
    # The new session at the present: its output there, or its start if it has none yet.
    k = int(np.searchsorted(out.stamp_s, present + SAME_STAMP_S, side="right")) - 1
    if k >= 0:
        q_new, pos_new = out.q_enu_flu[k], out.pos_enu_m[k]
    else:
        q_new, pos_new = session.initial.q_enu_flu, np.asarray(pos)
    q_old = old.q_enu_flu
    rpy = quat_to_euler(q_new) - quat_to_euler(q_old)
    rpy[2] = (rpy[2] + math.pi) % (2.0 * math.pi) - math.pi
    change = Reinitialisation(
        result_s=result.window_end_s,
        present_s=present,
        samples=len(out),
        attitude_change_rad=float(
            np.linalg.norm(quat_to_rotvec(quat_multiply(q_new, quat_conjugate(q_old))))
        ),
        rpy_change_rad=rpy,
        position_change_m=np.asarray(pos_new) - old.pos_enu_m,
        gyro_bias_change_rad_s=session.navigator.gyro_bias_rad_s - old.gyro_bias_rad_s,
        accel_bias_change_m_s2=session.navigator.accel_bias_m_s2 - old.accel_bias_m_s2,
    )
    newer = out.stamp_s > present + SAME_STAMP_S
    return session, out if bool(newer.all()) else out.take(newer), change
