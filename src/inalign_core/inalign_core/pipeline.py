"""Navigation after alignment, as the strapdown node and `inalign replay` both run it.

A :class:`NavigationSession` starts a :class:`~inalign_core.navigation.Navigator` from an
:class:`~inalign_core.alignment.AlignmentResult` and feeds it raw samples: the calibration
first, then (mode ``full``) a static detector tuned with the estimated gyro bias, whose
decision on the newest window turns zero velocity and zero angular rate on while the unit
is still; magnetometer heading in mode ``full`` too. Modes ``coarse`` and ``paper`` navigate
unaided after alignment, as the paper did.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from inalign_core import earth
from inalign_core.alignment import MODES, AlignmentResult, gravity_sigma
from inalign_core.imu import Calibration, NoiseModel
from inalign_core.navigation import NavConfig, Navigator, NavOutput, finite_rows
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
    """

    def __init__(
        self,
        result: AlignmentResult,
        noise: NoiseModel,
        calibration: Calibration | None = None,
        config: NavSessionConfig | None = None,
        rate_hz: float | None = None,
    ) -> None:
        if not result.aligned:
            raise SessionError(f"cannot navigate from a failed alignment: {result.reason}")
        self.config = config if config is not None else NavSessionConfig()
        self.calibration = calibration if calibration is not None else Calibration()
        self._uncorrected = tuple(self.calibration.is_identity(s) for s in ("gyro", "accel", "mag"))
        self.result = result
        initial = result.nav_initial_state()
        self.navigator = Navigator(initial, noise, self.config.nav_config())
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
        with np.errstate(invalid="ignore", over="ignore"):  # NaN/Inf rows are dropped below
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
        return self.navigator.process(t, w, f, m, static)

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
