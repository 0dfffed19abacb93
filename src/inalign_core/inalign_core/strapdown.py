"""ENU quaternion strapdown: attitude, velocity and geodetic position from gyro/accel increments.

The mechanization follows PSINS (Yan Gongmin, ``insupdate``) in the ENU navigation frame with
a FLU body frame, one IMU sample per update:

* attitude: ``q(k) = exp(-ω_in dt) ⊗ q(k-1) ⊗ exp(α_k)`` where the body rotation vector uses
  the two-sample (current plus previous) coning correction
  ``α_k = Δθ_k + (1/12) Δθ_{k-1} × Δθ_k`` (Savage, "Strapdown Inertial Navigation Integration
  Algorithm Design Part 1: Attitude Algorithms", JGCD 21(1), 1998) and ``ω_in = ω_ie + ω_en``;
* velocity: the specific-force increment with the two-sample sculling correction
  ``Δv_b = Δv_k + (1/12)(Δθ_{k-1} × Δv_k + Δv_{k-1} × Δθ_k)`` (Savage, Part 2: Velocity and
  Position Algorithms, JGCD 21(2), 1998) is resolved into ENU with Simpson's mean of the
  attitude matrices at the start, middle and end of the interval,
  ``(C(k-1) + 4 C(k-½) + C(k)) / 6``. This carries the rotation compensation ``½ Δθ × Δv``
  and the navigation-frame rotation ``-½ ω_in dt ×`` of PSINS, plus their second-order terms
  (PSINS drops them, which rectifies under vibration), and is exact for an IMU standing still
  on the rotating Earth. Coriolis ``-(2ω_ie + ω_en) × v`` and WGS-84 normal gravity with height
  are evaluated at the midpoint extrapolated with the previous acceleration, as PSINS does;
* position: latitude, longitude and ellipsoidal height from the mean velocity with the radii
  at the midpoint; a local ENU position relative to the start is produced from them.

Input is either increments (Δθ rad, Δv m/s, dt s) or rates with stamps, converted to
increments by the trapezoidal rule between consecutive samples. One sample is
:func:`mechanize`, a compiled kernel on a :data:`STRAPDOWN_STATE` record; the Navigator calls
it from its own compiled loop, :class:`Strapdown` runs it over batches.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from math import cos, sin, sqrt

import numpy as np
import numpy.typing as npt

from inalign_core import earth
from inalign_core.jit import kernel
from inalign_core.types import FloatArray

_A = earth.A
_E2 = earth.E2
_OMEGA = earth.OMEGA_E
# earth.gravity written out for the scalar loop; the stationary tests pin the two together.
_GE = earth.GAMMA_E
_K = earth.B * earth.GAMMA_P / (earth.A * earth.GAMMA_E) - 1.0
_G_H1 = 2.0 / earth.A * (1.0 + earth.F + earth.OMEGA_E**2 * earth.A**2 * earth.B / earth.GM)
_G_H2 = 2.0 / earth.A * 2.0 * earth.F
_G_H3 = 3.0 / earth.A**2
# Below this squared angle (rad²) the half-angle sine/cosine use their series (error < 1e-22).
_SMALL_ANGLE2 = 1e-8

STRAPDOWN_STATE = np.dtype(
    [
        ("q", np.float64, 4),  # attitude, FLU to ENU, scalar first
        ("v", np.float64, 3),  # velocity over the Earth, ENU, m/s
        ("lla", np.float64, 3),  # latitude, longitude (rad), ellipsoidal height (m)
        ("accel_enu", np.float64, 3),  # last acceleration (midpoint extrapolation), m/s²
        ("prev_dtheta", np.float64, 3),  # previous increments (coning and sculling), rad
        ("prev_dv", np.float64, 3),  # m/s
        ("sf_enu", np.float64, 3),  # mean specific force of the last update, ENU, m/s²
    ]
)
"""The mechanization's state: what one sample needs from the ones before it."""


class StrapdownError(ValueError):
    """Input the mechanization cannot integrate (bad shape, non-finite value, dt <= 0)."""


@dataclass(frozen=True, eq=False)
class NavState:
    """Navigation state of the strapdown.

    Attributes
    ----------
    q_enu_flu : ndarray, shape (4,)
        Attitude, body (FLU) to navigation (ENU), scalar first.
    v_enu : ndarray, shape (3,)
        Velocity over the Earth in ENU, m/s.
    lat_rad, lon_rad : float
        Geodetic latitude and longitude, rad.
    h_m : float
        Ellipsoidal height, m.
    """

    q_enu_flu: FloatArray
    v_enu: FloatArray
    lat_rad: float
    lon_rad: float
    h_m: float


@dataclass(frozen=True, eq=False)
class Trajectory:
    """States of a batch run; row 0 is the initial state, row k the state after increment k.

    Attributes
    ----------
    stamp_s : ndarray, shape (N+1,), s
    q_enu_flu : ndarray, shape (N+1, 4)
    v_enu : ndarray, shape (N+1, 3), m/s
    lla : ndarray, shape (N+1, 3), ``[lat_rad, lon_rad, h_m]``
    enu_m : ndarray, shape (N+1, 3), position in the local ENU frame of ``lla0``, m
    lla0 : ndarray, shape (3,), reference of ``enu_m`` (the start unless given)
    """

    stamp_s: FloatArray
    q_enu_flu: FloatArray
    v_enu: FloatArray
    lla: FloatArray
    enu_m: FloatArray
    lla0: FloatArray


def _vec(a: npt.ArrayLike, n: int, name: str) -> FloatArray:
    arr = np.asarray(a, dtype=np.float64)
    if arr.shape != (n,):
        raise StrapdownError(f"{name} must have shape ({n},), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise StrapdownError(f"{name} must be finite, got {arr}")
    return arr


def _series(a: npt.ArrayLike, name: str) -> FloatArray:
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise StrapdownError(f"{name} must have shape (N, 3), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        bad = int(np.argmax(~np.all(np.isfinite(arr), axis=1)))
        raise StrapdownError(f"{name} has a non-finite value at row {bad}")
    return arr


def _check_dt(dt: FloatArray, what: str) -> None:
    bad = ~(np.isfinite(dt) & (dt > 0.0))
    if np.any(bad):
        i = int(np.argmax(bad))
        raise StrapdownError(f"{what} must be finite and > 0; row {i} has {float(dt[i])!r}")


def rates_to_increments(
    stamp_s: npt.ArrayLike, gyro_rad_s: npt.ArrayLike, accel_m_s2: npt.ArrayLike
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Angle and velocity increments between consecutive rate samples (trapezoidal rule).

    Parameters
    ----------
    stamp_s : array_like, shape (N,), strictly increasing sample times, s
    gyro_rad_s : array_like, shape (N, 3), angular rate, rad/s
    accel_m_s2 : array_like, shape (N, 3), specific force, m/s²

    Returns
    -------
    dtheta_rad : ndarray, shape (N-1, 3)
    dv_m_s : ndarray, shape (N-1, 3)
    dt_s : ndarray, shape (N-1,)

    Raises
    ------
    StrapdownError
        If shapes disagree, a value is not finite, or the stamps are not strictly increasing.
    """
    t = np.asarray(stamp_s, dtype=np.float64)
    w = _series(gyro_rad_s, "gyro_rad_s")
    f = _series(accel_m_s2, "accel_m_s2")
    if t.ndim != 1 or t.shape[0] != w.shape[0] or f.shape[0] != w.shape[0]:
        raise StrapdownError(
            f"stamp_s {t.shape}, gyro_rad_s {w.shape} and accel_m_s2 {f.shape} must have "
            "the same number of samples"
        )
    dt = np.diff(t)
    _check_dt(dt, "stamp differences")
    half_dt = 0.5 * dt[:, None]
    return (w[1:] + w[:-1]) * half_dt, (f[1:] + f[:-1]) * half_dt, dt


class Strapdown:
    """Strapdown mechanization with explicit state.

    Feed it one sample at a time with :meth:`update` (increments) or :meth:`update_rates`
    (rates with stamps), or many at once with :meth:`integrate`. The previous increments are
    kept for the coning and sculling corrections.

    Parameters
    ----------
    q_enu_flu : array_like, shape (4,), initial attitude
    v_enu : array_like, shape (3,), initial velocity, m/s
    lat_rad, lon_rad : float, initial position, rad
    h_m : float, initial height, m
    stamp_s : float, time of the initial state, s
    lla0 : array_like, shape (3,), optional
        Reference of the local ENU output; the initial position by default.
    hold_height : bool
        Keep the height and zero the vertical velocity (PSINS height-fixed mode). Unaided, the
        vertical channel is unstable (time constant sqrt(R / 2g) ≈ 9.5 min), so pure-inertial
        runs longer than minutes need this or external height aiding.
    """

    def __init__(
        self,
        q_enu_flu: npt.ArrayLike,
        v_enu: npt.ArrayLike,
        lat_rad: float,
        lon_rad: float,
        h_m: float,
        *,
        stamp_s: float = 0.0,
        lla0: npt.ArrayLike | None = None,
        hold_height: bool = False,
    ) -> None:
        self.hold_height = bool(hold_height)
        self._sd = np.zeros(1, dtype=STRAPDOWN_STATE)
        self.set_state(q_enu_flu, v_enu, lat_rad, lon_rad, h_m)
        self.stamp_s = float(stamp_s)
        self.lla0: FloatArray = (
            np.array([lat_rad, lon_rad, h_m], dtype=np.float64)
            if lla0 is None
            else _vec(lla0, 3, "lla0")
        )
        self._last_rates: tuple[float, FloatArray, FloatArray] | None = None

    @classmethod
    def from_state(
        cls,
        state: NavState,
        *,
        stamp_s: float = 0.0,
        lla0: npt.ArrayLike | None = None,
        hold_height: bool = False,
    ) -> Strapdown:
        """Start from a :class:`NavState` (keywords as for the constructor)."""
        return cls(
            state.q_enu_flu,
            state.v_enu,
            state.lat_rad,
            state.lon_rad,
            state.h_m,
            stamp_s=stamp_s,
            lla0=lla0,
            hold_height=hold_height,
        )

    # --- state ---------------------------------------------------------------------------

    def set_state(
        self,
        q_enu_flu: npt.ArrayLike,
        v_enu: npt.ArrayLike,
        lat_rad: float,
        lon_rad: float,
        h_m: float,
    ) -> None:
        """Overwrite the navigation state (the coning/sculling memory is kept)."""
        q = _vec(q_enu_flu, 4, "q_enu_flu")
        norm = float(np.linalg.norm(q))
        if norm == 0.0:
            raise StrapdownError("q_enu_flu must be a non-zero quaternion")
        v = _vec(v_enu, 3, "v_enu")
        pos = _vec([lat_rad, lon_rad, h_m], 3, "lat_rad, lon_rad, h_m")
        if abs(pos[0]) >= 0.5 * math.pi:
            raise StrapdownError(f"lat_rad must be inside (-pi/2, pi/2), got {pos[0]}")
        sd = self._sd[0]
        sd["q"] = q / norm
        sd["v"] = v
        sd["lla"] = pos

    @property
    def state(self) -> NavState:
        """Current state as a :class:`NavState` (copies)."""
        sd = self._sd[0]
        lat, lon, h = (float(x) for x in sd["lla"])
        return NavState(sd["q"].copy(), sd["v"].copy(), lat, lon, h)

    @property
    def q_enu_flu(self) -> FloatArray:
        """Attitude, shape (4,)."""
        return np.array(self._sd[0]["q"])

    @property
    def v_enu(self) -> FloatArray:
        """Velocity in ENU, shape (3,), m/s."""
        return np.array(self._sd[0]["v"])

    @property
    def lat_rad(self) -> float:
        """Geodetic latitude, rad."""
        return float(self._sd[0]["lla"][0])

    @property
    def lon_rad(self) -> float:
        """Longitude, rad."""
        return float(self._sd[0]["lla"][1])

    @property
    def h_m(self) -> float:
        """Ellipsoidal height, m."""
        return float(self._sd[0]["lla"][2])

    @property
    def lla(self) -> FloatArray:
        """``[lat_rad, lon_rad, h_m]``, shape (3,)."""
        return np.array(self._sd[0]["lla"])

    @property
    def enu_m(self) -> FloatArray:
        """Position in the local ENU frame of :attr:`lla0`, shape (3,), m."""
        return earth.lla_to_enu(self.lla, self.lla0)

    @property
    def specific_force_enu(self) -> FloatArray:
        """Mean specific force over the last update resolved in ENU, shape (3,), m/s²."""
        return np.array(self._sd[0]["sf_enu"])

    def apply_correction(
        self, dpos_enu_m: npt.ArrayLike, dv_enu_m_s: npt.ArrayLike, phi_rad: npt.ArrayLike
    ) -> None:
        """Remove estimated errors (closed-loop feedback of the error-state filter).

        Errors are computed minus true: ``pos <- pos - dpos``, ``v <- v - dv``; the attitude
        error is the phi angle with ``C_true = (I + [phi×]) C_computed``, so
        ``q_enu_flu <- rotvec_to_quat(phi) ⊗ q_enu_flu`` (PSINS ``qdelphi``).

        Parameters
        ----------
        dpos_enu_m : array_like, shape (3,), position error in local ENU metres
        dv_enu_m_s : array_like, shape (3,), velocity error, m/s
        phi_rad : array_like, shape (3,), attitude error, rad
        """
        from inalign_core.ekf import correct_attitude

        dpos = _vec(dpos_enu_m, 3, "dpos_enu_m")
        dv = _vec(dv_enu_m_s, 3, "dv_enu_m_s")
        phi = _vec(phi_rad, 3, "phi_rad")
        lat, lon, h = self.lat_rad, self.lon_rad, self.h_m
        rm, rn = (float(r) for r in earth.radii(lat))
        self.set_state(
            correct_attitude(self.q_enu_flu, phi),
            self.v_enu - dv,
            lat - float(dpos[1]) / (rm + h),
            lon - float(dpos[0]) / ((rn + h) * math.cos(lat)),
            h - float(dpos[2]),
        )

    def forget_history(self) -> None:
        """Drop the previous increments, acceleration and rate sample (e.g. after a data gap).

        The next update then runs without coning/sculling memory, and :meth:`update_rates`
        treats its next sample as the first.
        """
        forget_history(self._sd[0])
        self._last_rates = None

    # --- updates -------------------------------------------------------------------------

    def update(self, dtheta_rad: npt.ArrayLike, dv_m_s: npt.ArrayLike, dt_s: float) -> None:
        """Advance by one increment.

        Parameters
        ----------
        dtheta_rad : array_like, shape (3,), angle increment over the interval, rad
        dv_m_s : array_like, shape (3,), velocity (specific-force) increment, m/s
        dt_s : float, length of the interval, s
        """
        dt = float(dt_s)
        if not (math.isfinite(dt) and dt > 0.0):
            raise StrapdownError(f"dt_s must be finite and > 0, got {dt_s!r}")
        dth = _vec(dtheta_rad, 3, "dtheta_rad")
        dv = _vec(dv_m_s, 3, "dv_m_s")
        self._run(np.concatenate([dth, dv, [dt]])[None, :])
        self.stamp_s += dt

    def update_rates(
        self, stamp_s: float, gyro_rad_s: npt.ArrayLike, accel_m_s2: npt.ArrayLike
    ) -> None:
        """Advance to a new rate sample; the first call only stores it.

        The increment since the previous sample is the trapezoidal integral of the two
        samples. The first sample's stamp becomes the time of the current state.

        Raises
        ------
        StrapdownError
            If the stamp does not increase, or a value is not finite.
        """
        t = float(stamp_s)
        w = _vec(gyro_rad_s, 3, "gyro_rad_s")
        f = _vec(accel_m_s2, 3, "accel_m_s2")
        if not math.isfinite(t):
            raise StrapdownError(f"stamp_s must be finite, got {stamp_s!r}")
        last = self._last_rates
        if last is not None and not t > last[0]:
            raise StrapdownError(f"stamp_s must increase: {t!r} after {last[0]!r}")
        self._last_rates = (t, w, f)
        if last is None:
            self.stamp_s = t
            return
        t0, w0, f0 = last
        dt = t - t0
        h = 0.5 * dt
        self._run(np.concatenate([(w0 + w) * h, (f0 + f) * h, [dt]])[None, :])
        self.stamp_s = t

    def integrate(
        self,
        dtheta_rad: npt.ArrayLike,
        dv_m_s: npt.ArrayLike,
        dt_s: npt.ArrayLike,
    ) -> Trajectory:
        """Advance by N increments and return every state.

        Parameters
        ----------
        dtheta_rad : array_like, shape (N, 3), rad
        dv_m_s : array_like, shape (N, 3), m/s
        dt_s : float or array_like, shape (N,), s

        Returns
        -------
        Trajectory
            N+1 states, the first being the state before the call.
        """
        dth = _series(dtheta_rad, "dtheta_rad")
        dv = _series(dv_m_s, "dv_m_s")
        if dv.shape != dth.shape:
            raise StrapdownError(
                f"dtheta_rad {dth.shape} and dv_m_s {dv.shape} must have the same shape"
            )
        dt = np.broadcast_to(np.asarray(dt_s, dtype=np.float64), (dth.shape[0],))
        _check_dt(dt, "dt_s")
        first = np.concatenate([self.q_enu_flu, self.v_enu, self.lla])
        out = np.vstack([first, self._run(np.column_stack([dth, dv, dt]))])
        stamps = self.stamp_s + np.concatenate([[0.0], np.cumsum(dt)])
        self.stamp_s = float(stamps[-1])
        return Trajectory(
            stamp_s=stamps,
            q_enu_flu=out[:, 0:4],
            v_enu=out[:, 4:7],
            lla=out[:, 7:10],
            enu_m=earth.lla_to_enu(out[:, 7:10], self.lla0),
            lla0=self.lla0.copy(),
        )

    def integrate_rates(
        self, stamp_s: npt.ArrayLike, gyro_rad_s: npt.ArrayLike, accel_m_s2: npt.ArrayLike
    ) -> Trajectory:
        """Advance through N rate samples; the state is taken to be at ``stamp_s[0]``.

        Returns
        -------
        Trajectory
            N states, at the N stamps.
        """
        dth, dv, dt = rates_to_increments(stamp_s, gyro_rad_s, accel_m_s2)
        stamps = np.array(stamp_s, dtype=np.float64)
        self.stamp_s = float(stamps[0])
        traj = self.integrate(dth, dv, dt)
        # The sampled stamps themselves, not their reconstruction from the differences.
        self.stamp_s = float(stamps[-1])
        w = _series(gyro_rad_s, "gyro_rad_s")
        f = _series(accel_m_s2, "accel_m_s2")
        self._last_rates = (self.stamp_s, w[-1].copy(), f[-1].copy())
        return replace(traj, stamp_s=stamps)

    def _run(self, increments: FloatArray) -> FloatArray:
        """:func:`integrate_increments_kernel` over (N, 7) increments; the (N, 10) states."""
        out = np.empty((increments.shape[0], 10))
        integrate_increments_kernel(
            self._sd, np.ascontiguousarray(increments), out, self.hold_height
        )
        return out


def integrate_increments(
    state: NavState,
    dtheta_rad: npt.ArrayLike,
    dv_m_s: npt.ArrayLike,
    dt_s: npt.ArrayLike,
    *,
    stamp0_s: float = 0.0,
    lla0: npt.ArrayLike | None = None,
    hold_height: bool = False,
) -> Trajectory:
    """Run the strapdown from ``state`` through N increments (see :meth:`Strapdown.integrate`).

    Parameters
    ----------
    state : NavState, the state at ``stamp0_s``
    dtheta_rad : array_like, shape (N, 3), rad
    dv_m_s : array_like, shape (N, 3), m/s
    dt_s : float or array_like, shape (N,), s
    stamp0_s : float, time of ``state``, s
    lla0 : array_like, shape (3,), optional, reference of the ENU output (default: start)
    hold_height : bool, see :class:`Strapdown`

    Returns
    -------
    Trajectory, N+1 states
    """
    sd = Strapdown.from_state(state, stamp_s=stamp0_s, lla0=lla0, hold_height=hold_height)
    return sd.integrate(dtheta_rad, dv_m_s, dt_s)


def integrate_rates(
    state: NavState,
    stamp_s: npt.ArrayLike,
    gyro_rad_s: npt.ArrayLike,
    accel_m_s2: npt.ArrayLike,
    *,
    lla0: npt.ArrayLike | None = None,
    hold_height: bool = False,
) -> Trajectory:
    """Run the strapdown from ``state`` (at ``stamp_s[0]``) through N rate samples.

    Parameters
    ----------
    state : NavState
    stamp_s : array_like, shape (N,), s
    gyro_rad_s : array_like, shape (N, 3), rad/s
    accel_m_s2 : array_like, shape (N, 3), m/s²
    lla0 : array_like, shape (3,), optional
    hold_height : bool, see :class:`Strapdown`

    Returns
    -------
    Trajectory, N states at the stamps
    """
    sd = Strapdown.from_state(state, lla0=lla0, hold_height=hold_height)
    return sd.integrate_rates(stamp_s, gyro_rad_s, accel_m_s2)


@kernel
def forget_history(sd: np.void) -> None:
    """Zero the coning/sculling memory, the last acceleration and specific force of ``sd``."""
    for i in range(3):
        sd["accel_enu"][i] = 0.0
        sd["prev_dtheta"][i] = 0.0
        sd["prev_dv"][i] = 0.0
        sd["sf_enu"][i] = 0.0


@kernel
def integrate_increments_kernel(
    sd_arr: npt.NDArray[np.void], inc: FloatArray, out: FloatArray, hold_height: bool
) -> None:
    """:func:`mechanize` over the increments ``inc`` (N, 7: Δθ, Δv, dt); ``out`` (N, 10) gets
    q, v, lat, lon, h after each."""
    sd = sd_arr[0]
    for k in range(inc.shape[0]):
        mechanize(sd, inc[k, 0:3], inc[k, 3:6], inc[k, 6], hold_height)
        for i in range(4):
            out[k, i] = sd["q"][i]
        for i in range(3):
            out[k, 4 + i] = sd["v"][i]
            out[k, 7 + i] = sd["lla"][i]


@kernel
def mechanize(
    sd: np.void, dtheta: FloatArray, dv: FloatArray, dt: float, hold_height: bool
) -> None:
    """One update of the strapdown state ``sd`` (a :data:`STRAPDOWN_STATE` record), in place.

    Parameters
    ----------
    sd : the state; ``sf_enu`` gets the mean specific force of this update
    dtheta : (3,) angle increment over the interval, corrected for bias and scale, rad
    dv : (3,) velocity (specific-force) increment, corrected, m/s
    dt : the interval, s (> 0)
    hold_height : keep the height and zero the vertical velocity
    """
    a_ = _A
    e2 = _E2
    om = _OMEGA
    ge = _GE
    kk = _K
    gh1 = _G_H1
    gh2 = _G_H2
    gh3 = _G_H3
    small2 = _SMALL_ANGLE2
    q = sd["q"]
    vel = sd["v"]
    lla = sd["lla"]
    q0, q1, q2, q3 = q[0], q[1], q[2], q[3]
    ve, vn, vu = vel[0], vel[1], vel[2]
    lat, lon, h = lla[0], lla[1], lla[2]
    acc = sd["accel_enu"]
    ae, an, au = acc[0], acc[1], acc[2]
    prev_th = sd["prev_dtheta"]
    px, py, pz = prev_th[0], prev_th[1], prev_th[2]
    prev_v = sd["prev_dv"]
    ux, uy, uz = prev_v[0], prev_v[1], prev_v[2]
    wx, wy, wz = dtheta[0], dtheta[1], dtheta[2]
    fx, fy, fz = dv[0], dv[1], dv[2]
    c12 = 1.0 / 12.0
    c6 = 1.0 / 6.0
    half = 0.5 * dt
    # Midpoint position and velocity, extrapolated with the last acceleration (PSINS).
    sl = sin(lat)
    w2 = 1.0 - e2 * sl * sl
    rm = a_ * (1.0 - e2) / (w2 * sqrt(w2))
    vem = ve + ae * half
    vnm = vn + an * half
    vum = vu + au * half
    hm = h + vum * half
    latm = lat + vnm * half / (rm + h)
    sl = sin(latm)
    cl = cos(latm)
    s2 = sl * sl
    w2 = 1.0 - e2 * s2
    isw = 1.0 / sqrt(w2)
    rn = a_ * isw
    rm = rn * (1.0 - e2) / w2
    rmh = rm + hm
    rnh = rn + hm
    # ω_ie and ω_en in ENU at the midpoint.
    wie_n = om * cl
    wie_u = om * sl
    wen_e = -vnm / rmh
    wen_n = vem / rnh
    wen_u = wen_n * sl / cl
    g = ge * (1.0 + kk * s2) * isw * (1.0 - (gh1 - gh2 * s2) * hm + gh3 * hm * hm)

    # Body rotation vector with the coning correction.
    ax = wx + (py * wz - pz * wy) * c12
    ay = wy + (pz * wx - px * wz) * c12
    az = wz + (px * wy - py * wx) * c12
    # Half-step quaternion b = exp(α/2) = [cos(|α|/4), sin(|α|/4)/|α| α].
    t2 = ax * ax + ay * ay + az * az
    if t2 < small2:
        u2 = 0.25 * t2
        bw = 1.0 - u2 / 8.0 + u2 * u2 / 384.0
        bk = 0.5 * (0.5 - u2 / 48.0 + u2 * u2 / 3840.0)
    else:
        t = sqrt(t2)
        bw = cos(0.25 * t)
        bk = sin(0.25 * t) / t
    bx = bk * ax
    by = bk * ay
    bz = bk * az
    # Half-step navigation-frame rotation n = exp(-ω_in dt / 2).
    ze = wen_e * dt
    zn = (wie_n + wen_n) * dt
    zu = (wie_u + wen_u) * dt
    t2 = ze * ze + zn * zn + zu * zu
    if t2 < small2:
        u2 = 0.25 * t2
        nw = 1.0 - u2 / 8.0 + u2 * u2 / 384.0
        nk = -0.5 * (0.5 - u2 / 48.0 + u2 * u2 / 3840.0)
    else:
        t = sqrt(t2)
        nw = cos(0.25 * t)
        nk = -sin(0.25 * t) / t
    nx = nk * ze
    ny = nk * zn
    nz = nk * zu
    # Mid-interval attitude m = n ⊗ q ⊗ b, then the new attitude n ⊗ m ⊗ b.
    r0 = q0 * bw - q1 * bx - q2 * by - q3 * bz
    r1 = q0 * bx + q1 * bw + q2 * bz - q3 * by
    r2 = q0 * by - q1 * bz + q2 * bw + q3 * bx
    r3 = q0 * bz + q1 * by - q2 * bx + q3 * bw
    m0 = nw * r0 - nx * r1 - ny * r2 - nz * r3
    m1 = nw * r1 + nx * r0 + ny * r3 - nz * r2
    m2 = nw * r2 - nx * r3 + ny * r0 + nz * r1
    m3 = nw * r3 + nx * r2 - ny * r1 + nz * r0
    r0 = m0 * bw - m1 * bx - m2 * by - m3 * bz
    r1 = m0 * bx + m1 * bw + m2 * bz - m3 * by
    r2 = m0 * by - m1 * bz + m2 * bw + m3 * bx
    r3 = m0 * bz + m1 * by - m2 * bx + m3 * bw
    n0 = nw * r0 - nx * r1 - ny * r2 - nz * r3
    n1 = nw * r1 + nx * r0 + ny * r3 - nz * r2
    n2 = nw * r2 - nx * r3 + ny * r0 + nz * r1
    n3 = nw * r3 + nx * r2 - ny * r1 + nz * r0
    inv = 1.0 / sqrt(n0 * n0 + n1 * n1 + n2 * n2 + n3 * n3)
    n0 *= inv
    n1 *= inv
    n2 *= inv
    n3 *= inv

    # Specific-force increment in the body frame with the sculling correction.
    dx = fx + ((py * fz - pz * fy) + (uy * wz - uz * wy)) * c12
    dy = fy + ((pz * fx - px * fz) + (uz * wx - ux * wz)) * c12
    dz = fz + ((px * fy - py * fx) + (ux * wy - uy * wx)) * c12
    # Resolve with Simpson's mean of the old, mid and new attitude matrices
    # (v' = v + 2w(u×v) + 2u×(u×v) for each).
    tx = 2.0 * (q2 * dz - q3 * dy)
    ty = 2.0 * (q3 * dx - q1 * dz)
    tz = 2.0 * (q1 * dy - q2 * dx)
    de = q0 * tx + (q2 * tz - q3 * ty)
    dn = q0 * ty + (q3 * tx - q1 * tz)
    du = q0 * tz + (q1 * ty - q2 * tx)
    tx = 2.0 * (m2 * dz - m3 * dy)
    ty = 2.0 * (m3 * dx - m1 * dz)
    tz = 2.0 * (m1 * dy - m2 * dx)
    de += 4.0 * (m0 * tx + (m2 * tz - m3 * ty))
    dn += 4.0 * (m0 * ty + (m3 * tx - m1 * tz))
    du += 4.0 * (m0 * tz + (m1 * ty - m2 * tx))
    tx = 2.0 * (n2 * dz - n3 * dy)
    ty = 2.0 * (n3 * dx - n1 * dz)
    tz = 2.0 * (n1 * dy - n2 * dx)
    de = dx + (de + n0 * tx + (n2 * tz - n3 * ty)) * c6
    dn = dy + (dn + n0 * ty + (n3 * tx - n1 * tz)) * c6
    du = dz + (du + n0 * tz + (n1 * ty - n2 * tx)) * c6

    # Coriolis and transport: (2 ω_ie + ω_en) × v at the midpoint.
    ce = wen_e
    cn = 2.0 * wie_n + wen_n
    cu = 2.0 * wie_u + wen_u
    idt = 1.0 / dt
    fe = de * idt
    fn = dn * idt
    fu = du * idt
    ae = fe - (cn * vum - cu * vnm)
    an = fn - (cu * vem - ce * vum)
    au = fu - (ce * vnm - cn * vem) - g
    ve1 = ve + ae * dt
    vn1 = vn + an * dt
    if hold_height:
        au = 0.0
    vu1 = vu + au * dt if not hold_height else 0.0

    lla[0] = lat + 0.5 * (vn + vn1) * dt / rmh
    lla[1] = lon + 0.5 * (ve + ve1) * dt / (rnh * cl)
    if not hold_height:
        lla[2] = h + 0.5 * (vu + vu1) * dt
    vel[0] = ve1
    vel[1] = vn1
    vel[2] = vu1
    q[0] = n0
    q[1] = n1
    q[2] = n2
    q[3] = n3
    acc[0] = ae
    acc[1] = an
    acc[2] = au
    prev_th[0] = wx
    prev_th[1] = wy
    prev_th[2] = wz
    prev_v[0] = fx
    prev_v[1] = fy
    prev_v[2] = fz
    sf = sd["sf_enu"]
    sf[0] = fe
    sf[1] = fn
    sf[2] = fu
