"""Continuous-time INS error model (ENU phi-angle, 15 or 21 states) and its discretisation.

State vector (all in the local ENU navigation frame unless noted)
------------------------------------------------------------------
====================  =======  ==========================================================
slice                 unit     meaning (``computed - true`` unless noted)
====================  =======  ==========================================================
``POS``  0:3          m        position error east, north, up
``VEL``  3:6          m/s      velocity error east, north, up
``ATT``  6:9          rad      phi angle: ``C_nb_true = (I + [phi x]) C_nb_computed``
``GYRO_BIAS``  9:12   rad/s    residual gyro bias in FLU, ``true - estimated``
``ACCEL_BIAS`` 12:15  m/s^2    residual accelerometer bias in FLU, ``true - estimated``
``GYRO_SCALE`` 15:18  1        residual gyro scale factor (option), ``true - estimated``
``ACCEL_SCALE`` 18:21 1        residual accelerometer scale factor (option)
====================  =======  ==========================================================

With the sensor model ``measured = (1 + s) true + b + noise`` and the mechanization fed with
``corrected = (measured - b_est) / (1 + s_est)``, the residual bias and scale states give the
error of the corrected reading, ``corrected - true = db + diag(true) ds``. The sign of each
state is therefore what its closed-loop correction needs: position and velocity are
subtracted, the attitude is rotated by ``rotvec_to_quat(phi)`` from the left (PSINS
``qdelphi``), biases and scale factors are added (see :mod:`inalign_core.ekf`).

The equations are the ENU phi-angle model of PSINS (Yan Gongmin, ``etm.m``; Titterton &
Weston, 2nd ed., §12.3):

    phi' = phi x w_in + dw_in - C_nb dw_ib
    dv'  = f^n x phi + C_nb df - (2 w_ie + w_en) x dv + v x (2 dw_ie + dw_en) + dg

with the position error kept in metres (``dN = (R_M + h) dlat``, ``dE = (R_N + h) cos(lat)
dlon``, ``dU = dh``) for conditioning, and the radial gravity gradient in ``dg``. Sensor
biases are first-order Gauss-Markov processes with driving noise ``2 sigma^2 / tau``; see
:class:`ErrorModel` for the choice between the full Gauss-Markov decay and the random-walk
limit used by default.

Discretisation (:func:`discretize`) is the Taylor series of the Van Loan solution,
``Phi = sum_k (F dt)^k / k!`` and ``Qd = int_0^dt Phi(s) Qc Phi(s)^T ds`` taken term by
term; :func:`van_loan` computes the same pair exactly with a matrix exponential (C. F. Van
Loan, "Computing integrals involving the matrix exponential", IEEE TAC 23(3), 1978) and is
the reference it is tested against.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Literal

import numpy as np
import numpy.typing as npt

from inalign_core import earth
from inalign_core.imu import NoiseModel
from inalign_core.types import FloatArray

POS = slice(0, 3)
VEL = slice(3, 6)
ATT = slice(6, 9)
GYRO_BIAS = slice(9, 12)
ACCEL_BIAS = slice(12, 15)
GYRO_SCALE = slice(15, 18)
ACCEL_SCALE = slice(18, 21)
N_BASE = 15
"""Number of states without scale factors."""
N_WITH_SCALE = 21
"""Number of states with gyro and accelerometer scale factors."""

BiasModel = Literal["random_walk", "gauss_markov"]

# Normal-gravity parameters of TR8350.2 eq. 4-1 and 4-3: Somigliana's k and m = ω²a²b/GM.
_K_SOMIGLIANA = earth.B * earth.GAMMA_P / (earth.A * earth.GAMMA_E) - 1.0
_M_GRAV = earth.OMEGA_E**2 * earth.A**2 * earth.B / earth.GM


# (row, column) of the scalar entries of F, in the order ErrorModel.system_matrix lists them.
_F_ENTRIES = (
    (6, 7), (6, 8), (7, 6), (7, 8), (8, 6), (8, 7),
    (6, 4), (7, 3), (8, 3),
    (7, 1), (8, 1), (6, 2), (7, 2), (8, 2),
    (3, 7), (3, 8), (4, 6), (4, 8), (5, 6), (5, 7),
    (3, 3), (3, 4), (3, 5),
    (4, 3), (4, 4), (4, 5),
    (5, 3), (5, 4),
    (3, 1), (4, 1), (5, 1),
    (3, 2), (4, 2), (5, 2),
    (0, 3), (1, 4), (2, 5),
    (0, 0), (0, 1), (0, 2),
    (1, 1), (1, 2),
    (9, 9), (10, 10), (11, 11), (12, 12), (13, 13), (14, 14),
)  # fmt: skip


class ErrorModelError(ValueError):
    """Invalid noise parameters or inputs given to the error model."""


def _triad(value: npt.ArrayLike, name: str, *, allow_inf: bool = False) -> FloatArray:
    arr = np.broadcast_to(np.asarray(value, dtype=np.float64), (3,)).copy()
    if np.any(np.isnan(arr)) or np.any(arr < 0.0):
        raise ErrorModelError(f"{name} must be non-negative, got {arr.tolist()}")
    if not allow_inf and not np.all(np.isfinite(arr)):
        raise ErrorModelError(f"{name} must be finite, got {arr.tolist()}")
    return arr


@dataclass(frozen=True)
class ProcessNoise:
    """Continuous-time noise densities of the error model, per sensor axis (FLU).

    Attributes
    ----------
    gyro_arw_rad_sqrt_s : (3,) angle random walk, rad/sqrt(s)
    accel_vrw_m_s_sqrt_s : (3,) velocity random walk, m/s/sqrt(s)
    gyro_bias_instability_rad_s : (3,) Gauss-Markov sigma of the gyro bias, rad/s
    gyro_bias_tau_s : (3,) its correlation time, s (``inf``: no Gauss-Markov part)
    gyro_rrw_rad_s_sqrt_s : (3,) rate random walk, rad/s/sqrt(s)
    accel_bias_instability_m_s2 : (3,) Gauss-Markov sigma of the accelerometer bias, m/s^2
    accel_bias_tau_s : (3,) its correlation time, s (``inf`` allowed)
    accel_rrw_m_s2_sqrt_s : (3,) acceleration random walk, m/s^2/sqrt(s)
    gyro_scale_rw_sqrt_s : (3,) random walk of the gyro scale factor, 1/sqrt(s)
    accel_scale_rw_sqrt_s : (3,) random walk of the accelerometer scale factor, 1/sqrt(s)
    """

    gyro_arw_rad_sqrt_s: FloatArray
    accel_vrw_m_s_sqrt_s: FloatArray
    gyro_bias_instability_rad_s: FloatArray = field(default_factory=lambda: np.zeros(3))
    gyro_bias_tau_s: FloatArray = field(default_factory=lambda: np.full(3, np.inf))
    gyro_rrw_rad_s_sqrt_s: FloatArray = field(default_factory=lambda: np.zeros(3))
    accel_bias_instability_m_s2: FloatArray = field(default_factory=lambda: np.zeros(3))
    accel_bias_tau_s: FloatArray = field(default_factory=lambda: np.full(3, np.inf))
    accel_rrw_m_s2_sqrt_s: FloatArray = field(default_factory=lambda: np.zeros(3))
    gyro_scale_rw_sqrt_s: FloatArray = field(default_factory=lambda: np.zeros(3))
    accel_scale_rw_sqrt_s: FloatArray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        for name in (
            "gyro_arw_rad_sqrt_s",
            "accel_vrw_m_s_sqrt_s",
            "gyro_bias_instability_rad_s",
            "gyro_rrw_rad_s_sqrt_s",
            "accel_bias_instability_m_s2",
            "accel_rrw_m_s2_sqrt_s",
            "gyro_scale_rw_sqrt_s",
            "accel_scale_rw_sqrt_s",
        ):
            object.__setattr__(self, name, _triad(getattr(self, name), name))
        for name in ("gyro_bias_tau_s", "accel_bias_tau_s"):
            tau = _triad(getattr(self, name), name, allow_inf=True)
            if np.any(tau == 0.0):
                raise ErrorModelError(f"{name} must be positive, got {tau.tolist()}")
            object.__setattr__(self, name, tau)

    @classmethod
    def from_noise_model(cls, noise: NoiseModel) -> ProcessNoise:
        """The filter's noise densities from an (Allan-derived) sensor noise model."""
        return cls(
            gyro_arw_rad_sqrt_s=noise.gyro_arw_rad_sqrt_s,
            accel_vrw_m_s_sqrt_s=noise.accel_vrw_m_s_sqrt_s,
            gyro_bias_instability_rad_s=noise.gyro_bias_instability_rad_s,
            gyro_bias_tau_s=noise.gyro_bias_tau_s,
            gyro_rrw_rad_s_sqrt_s=noise.gyro_rrw_rad_s_sqrt_s,
            accel_bias_instability_m_s2=noise.accel_bias_instability_m_s2,
            accel_bias_tau_s=noise.accel_bias_tau_s,
            accel_rrw_m_s2_sqrt_s=noise.accel_rrw_m_s2_sqrt_s,
        )


def _gm_driving_psd(sigma: FloatArray, tau: FloatArray) -> FloatArray:
    """``2 sigma^2 / tau`` (zero where tau is infinite)."""
    out = np.zeros(3)
    finite = np.isfinite(tau)
    out[finite] = 2.0 * sigma[finite] ** 2 / tau[finite]
    return out


def f_entries(
    ve: float,
    vn: float,
    vu: float,
    fe: float,
    fn: float,
    fu: float,
    lat_rad: float,
    h_m: float,
    gd0: float,
    gd1: float,
    gd2: float,
    ad0: float,
    ad1: float,
    ad2: float,
) -> tuple[float, ...]:
    """The entries of F at ``_F_ENTRIES``, in order, from the velocity and specific force
    (ENU), the position and the bias decay rates (``ErrorModel.system_matrix``).

    Scalar code in the subset numba compiles: the compiled filter epoch
    (:mod:`inalign_core.filter_kernels`) builds F with the same function.
    """
    sl, cl = math.sin(lat_rad), math.cos(lat_rad)
    tl = sl / cl
    w2 = 1.0 - earth.E2 * sl * sl
    rn = earth.A / math.sqrt(w2)
    rm = rn * (1.0 - earth.E2) / w2
    rmh, rnh = rm + h_m, rn + h_m
    om = earth.OMEGA_E
    # w_in = w_ie + w_en, and b = 2 w_ie + w_en (Coriolis plus transport rate).
    a0, a1, a2 = -vn / rmh, om * cl + ve / rnh, om * sl + ve * tl / rnh
    b0, b1, b2 = a0, a1 + om * cl, a2 + om * sl

    # The scalar entries below are the products written out (this runs at the filter
    # rate). Matrices: m_av = d(w_en)/d(dv); m_ie_p, m_en_p = d(w_ie)/d(dpos),
    # d(w_en)/d(dpos) with dlat = dN / rmh, dh = dU.
    # m_av = [[0, -1/rmh, 0], [1/rnh, 0, 0], [tan/rnh, 0, 0]]
    # m_ie_p[:, N] = [0, -om sin/rmh, om cos/rmh]
    # m_en_p[:, N] = [0, 0, ve sec^2/(rnh rmh)], m_en_p[:, U] = [vn/rmh^2, -ve/rnh^2,
    #   -ve tan/rnh^2]

    # Attitude: phi' = -[w_in x] phi + m_av dv + (m_ie_p + m_en_p) dpos - C_nb dbg.
    p_n1 = -om * sl / rmh
    p_n2 = om * cl / rmh
    e_n2 = ve / (cl * cl * rnh * rmh)
    e_u0, e_u1, e_u2 = vn / (rmh * rmh), -ve / (rnh * rnh), -ve * tl / (rnh * rnh)
    # Velocity: dv' = [f x] phi + ([v x] m_av - [b x]) dv + [v x](2 m_ie_p + m_en_p) dpos
    #   + dg + C_nb dba.
    n11, n21 = 2.0 * p_n1, 2.0 * p_n2 + e_n2
    # Normal gravity gradient: g_U = -g(lat, h), so dg_U = -dg/dlat dlat - dg/dh dh.
    ks = 1.0 + _K_SOMIGLIANA * sl * sl
    g0 = earth.GAMMA_E * ks / math.sqrt(w2)
    dg_dh = g0 * (
        -2.0 / earth.A * (1.0 + earth.F + _M_GRAV - 2.0 * earth.F * sl * sl)
        + 6.0 * h_m / earth.A**2
    )
    dg0_dlat = g0 * 2.0 * sl * cl * (_K_SOMIGLIANA / ks + 0.5 * earth.E2 / w2)
    # Position (metres in ENU): dN = rmh dlat, dE = rnh cos(lat) dlon, dU = dh; drn is
    # d(rn)/d(lat) (the same term in rm cancels in the north row).
    drn = rn * earth.E2 * sl * cl / w2
    return (
        # attitude rows 6..8
        a2, -a1, -a2, a0, a1, -a0,
        -1.0 / rmh, 1.0 / rnh, tl / rnh,
        p_n1, p_n2 + e_n2, e_u0, e_u1, e_u2,
        # velocity rows 3..5
        -fu, fn, fu, -fe, -fn, fe,
        (vn * tl - vu) / rnh, b2, -b1,
        -ve * tl / rnh - b2, -vu / rmh, b0,
        ve / rnh + b1, vn / rmh - b0,
        -vu * n11 + vn * n21, -ve * n21, ve * n11 - dg0_dlat / rmh,
        -vu * e_u1 + vn * e_u2, vu * e_u0 - ve * e_u2, -vn * e_u0 + ve * e_u1 - dg_dh,
        # position rows 0..2
        1.0, 1.0, 1.0,
        vu / rnh + vn * (drn / rnh - tl) / rmh, ve * (tl - drn / rnh) / rmh, -ve / rnh,
        vu / rmh, -vn / rmh,
        # bias dynamics (zero for the random-walk model)
        gd0, gd1, gd2, ad0, ad1, ad2,
    )  # fmt: skip


class ErrorModel:
    """System matrix F and noise density of the ENU phi-angle INS error model.

    Parameters
    ----------
    noise : ProcessNoise
        Continuous-time sensor noise densities.
    scale_factors : bool
        Append gyro and accelerometer scale-factor states (21 states instead of 15).
    bias_model : {"random_walk", "gauss_markov"}
        Dynamics of the residual-bias states. ``"gauss_markov"`` is the first-order
        Gauss-Markov process ``db' = -db / tau + w`` with ``E[w w] = 2 sigma^2 / tau``; its
        variance tends to ``sigma^2`` (the bias instability) whatever its prior. That is
        right for an in-run bias around zero, but the turn-on bias of a MEMS unit is a
        random constant far larger than its instability: in the directions a static window
        cannot observe (horizontal accelerometer bias, east gyro bias) the decay would
        shrink the prior to ``sigma`` within a few ``tau`` and make the filter overconfident.
        ``"random_walk"`` (default) keeps the same Gauss-Markov driving noise
        ``2 sigma^2 / tau`` (plus the rate random walk) but drops the decay, i.e. the
        ``t << tau`` limit of the Gauss-Markov process added to a random constant: the
        unobservable bias components never fall below their prior.
    """

    def __init__(
        self,
        noise: ProcessNoise,
        *,
        scale_factors: bool = False,
        bias_model: BiasModel = "random_walk",
    ) -> None:
        if bias_model not in ("random_walk", "gauss_markov"):
            raise ErrorModelError(
                f"bias_model must be 'random_walk' or 'gauss_markov', got {bias_model!r}"
            )
        self.noise = noise
        self.scale_factors = scale_factors
        self.bias_model: BiasModel = bias_model
        self.n_states = N_WITH_SCALE if scale_factors else N_BASE
        n = self.n_states
        self._gyro_white = noise.gyro_arw_rad_sqrt_s**2
        self._accel_white = noise.accel_vrw_m_s_sqrt_s**2
        self._gyro_bias_psd = (
            _gm_driving_psd(noise.gyro_bias_instability_rad_s, noise.gyro_bias_tau_s)
            + noise.gyro_rrw_rad_s_sqrt_s**2
        )
        self._accel_bias_psd = (
            _gm_driving_psd(noise.accel_bias_instability_m_s2, noise.accel_bias_tau_s)
            + noise.accel_rrw_m_s2_sqrt_s**2
        )
        if bias_model == "gauss_markov":
            self._gyro_decay = -1.0 / noise.gyro_bias_tau_s
            self._accel_decay = -1.0 / noise.accel_bias_tau_s
        else:
            self._gyro_decay = np.zeros(3)
            self._accel_decay = np.zeros(3)
        # Constant part of Qc: the bias and scale-factor blocks do not depend on attitude.
        self._qc_const = np.zeros((n, n))
        self._qc_const[GYRO_BIAS, GYRO_BIAS] = np.diag(self._gyro_bias_psd)
        self._qc_const[ACCEL_BIAS, ACCEL_BIAS] = np.diag(self._accel_bias_psd)
        if scale_factors:
            self._qc_const[GYRO_SCALE, GYRO_SCALE] = np.diag(noise.gyro_scale_rw_sqrt_s**2)
            self._qc_const[ACCEL_SCALE, ACCEL_SCALE] = np.diag(noise.accel_scale_rw_sqrt_s**2)
        self._f_index = np.ravel_multi_index(np.array(_F_ENTRIES).T, (n, n))
        self._gyro_isotropic = bool(np.all(self._gyro_white == self._gyro_white[0]))
        self._accel_isotropic = bool(np.all(self._accel_white == self._accel_white[0]))

    @property
    def noise_parts(self) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """What :meth:`noise_density` and :meth:`system_matrix` are built from (read-only):
        the attitude-free part of Qc (n, n), the gyro and accelerometer white-noise PSDs (3,)
        each, and the bias decay rates (6,: gyro, accelerometer; zero for random walk)."""
        parts = (
            self._qc_const.copy(),
            np.array(self._gyro_white, dtype=np.float64),
            np.array(self._accel_white, dtype=np.float64),
            np.concatenate([self._gyro_decay, self._accel_decay]).astype(np.float64),
        )
        for part in parts:
            part.flags.writeable = False
        return parts

    def system_matrix(
        self,
        C_enu_flu: FloatArray,
        f_enu_m_s2: FloatArray | Sequence[float],
        v_enu_m_s: FloatArray | Sequence[float],
        lat_rad: float,
        h_m: float,
        *,
        omega_ib_flu_rad_s: FloatArray | None = None,
        f_flu_m_s2: FloatArray | None = None,
        out: FloatArray | None = None,
    ) -> FloatArray:
        """Continuous-time system matrix F of ``dx/dt = F x + G w``.

        Parameters
        ----------
        C_enu_flu : (3, 3) body-to-ENU attitude (may be the mean over a filter step)
        f_enu_m_s2 : (3,) specific force in ENU, m/s^2
        v_enu_m_s : (3,) velocity in ENU, m/s
        lat_rad : latitude, rad
        h_m : ellipsoidal height, m
        omega_ib_flu_rad_s : (3,) body rate, rad/s (only with scale factors)
        f_flu_m_s2 : (3,) specific force in the body frame, m/s^2 (only with scale factors)
        out : (n, n) optional array to fill in place (its other entries are overwritten)

        Returns
        -------
        (n, n) ndarray, 1/s
        """
        n = self.n_states
        if out is None:
            F = np.zeros((n, n))
        else:
            F = out
            F.fill(0.0)
        gd, ad = self._gyro_decay, self._accel_decay
        # The entries in the order of _F_ENTRIES (one assignment: this runs at the filter rate).
        F.flat[self._f_index] = f_entries(
            float(v_enu_m_s[0]),
            float(v_enu_m_s[1]),
            float(v_enu_m_s[2]),
            float(f_enu_m_s2[0]),
            float(f_enu_m_s2[1]),
            float(f_enu_m_s2[2]),
            lat_rad,
            h_m,
            float(gd[0]),
            float(gd[1]),
            float(gd[2]),
            float(ad[0]),
            float(ad[1]),
            float(ad[2]),
        )
        F[ATT, GYRO_BIAS] = -C_enu_flu
        F[VEL, ACCEL_BIAS] = C_enu_flu

        if self.scale_factors:
            if omega_ib_flu_rad_s is None or f_flu_m_s2 is None:
                raise ErrorModelError(
                    "the scale-factor model needs omega_ib_flu_rad_s and f_flu_m_s2"
                )
            F[ATT, GYRO_SCALE] = -C_enu_flu * np.asarray(omega_ib_flu_rad_s)[None, :]
            F[VEL, ACCEL_SCALE] = C_enu_flu * np.asarray(f_flu_m_s2)[None, :]
        return F

    def gyro_noise_cross_covariance(
        self, F: FloatArray, C_enu_flu: FloatArray, dt: float
    ) -> FloatArray:
        """Correlation of a step's process noise with the gyro noise averaged over the step.

        With ``w`` the process noise accumulated over a prediction step of ``dt`` and ``v``
        the white gyro noise averaged over the same step (the noise of a zero-rate
        measurement formed from those samples), ``E[w v^T] = (1/dt) int_0^dt Phi(dt - s)
        G_g q ds = (I + F dt/2 + F^2 dt^2/6 + F^3 dt^3/24) G_g q`` (series to the same order
        as the order-3 discretisation), where ``G_g = -C_nb`` on the attitude rows and ``q``
        the ARW^2 per axis.

        Parameters
        ----------
        F : (n, n) system matrix of the step
        C_enu_flu : (3, 3) attitude over the step
        dt : step, s

        Returns
        -------
        (n, 3) ndarray, state unit times rad/s
        """
        n = self.n_states
        Gq = np.zeros((n, 3))
        Gq[ATT, :] = -C_enu_flu * self._gyro_white[None, :]
        FGq = np.dot(F, Gq)
        F2Gq = np.dot(F, FGq)
        out: FloatArray = (
            Gq + FGq * (0.5 * dt) + F2Gq * (dt * dt / 6.0) + np.dot(F, F2Gq) * (dt**3 / 24.0)
        )
        return out

    def noise_density(self, C_enu_flu: FloatArray) -> FloatArray:
        """Continuous-time process noise density ``G Qc G^T``.

        The gyro white noise enters the attitude error through ``-C_nb`` and the
        accelerometer white noise the velocity error through ``C_nb``; the bias and
        scale-factor states are driven directly.

        Parameters
        ----------
        C_enu_flu : (3, 3) body-to-ENU attitude

        Returns
        -------
        (n, n) ndarray; units of the state squared per second
        """
        Q = self._qc_const.copy()
        if self._gyro_isotropic:
            Q[6, 6] = Q[7, 7] = Q[8, 8] = self._gyro_white[0]
        else:
            Q[ATT, ATT] = (C_enu_flu * self._gyro_white[None, :]) @ C_enu_flu.T
        if self._accel_isotropic:
            Q[3, 3] = Q[4, 4] = Q[5, 5] = self._accel_white[0]
        else:
            Q[VEL, VEL] = (C_enu_flu * self._accel_white[None, :]) @ C_enu_flu.T
        return Q


@lru_cache(maxsize=8)
def _hilbert(m: int) -> FloatArray:
    """The m x m Hilbert matrix ``1 / (j + k + 1)`` (read-only)."""
    j = np.arange(float(m))
    H = 1.0 / (j[:, None] + j[None, :] + 1.0)
    H.flags.writeable = False
    return H


def discretize(
    F: FloatArray, Qc: FloatArray, dt: float, order: int = 2
) -> tuple[FloatArray, FloatArray]:
    """Transition matrix and discrete process noise by a truncated Van Loan series.

    ``Phi = sum_{j<=order} (F dt)^j / j!`` and, with ``Phi(s)`` truncated the same way,
    ``Qd = int_0^dt Phi(s) Qc Phi(s)^T ds = sum_{j,k<=order} F^j Qc F^kT dt^(j+k+1) /
    (j! k! (j+k+1))``. The error model's largest couplings form the chain
    position <- velocity <- attitude <- bias (``F`` entries 1, g, 1): order 2 is accurate to
    a few parts in 1e5 at a 0.01 s step; order 3 captures the whole chain and stays close to
    the exact Van Loan result up to steps of about a second (see the tests).

    Parameters
    ----------
    F : (n, n) system matrix, 1/s
    Qc : (n, n) noise density ``G Qc G^T``
    dt : step, s (> 0)
    order : truncation order (>= 1)

    Returns
    -------
    Phi : (n, n)
    Qd : (n, n), symmetric
    """
    if not dt > 0.0 or not math.isfinite(dt):
        raise ErrorModelError(f"discretisation step must be positive and finite, got {dt}")
    if order < 1:
        raise ErrorModelError(f"series order must be at least 1, got {order}")
    n = F.shape[0]
    if order == 2:
        # The general loop below written out for the order used at the filter rate.
        dt2, dt3 = dt * dt, dt * dt * dt
        F2 = np.dot(F, F)
        Phi = F * dt
        Phi += F2 * (0.5 * dt2)
        Phi.flat[:: n + 1] += 1.0
        A1 = np.dot(F, Qc)
        A2 = np.dot(F, A1)
        B0 = Qc * dt
        B0 += A1 * (0.5 * dt2)
        B0 += A2 * (dt3 / 6.0)
        B1 = Qc * (0.5 * dt2)
        B1 += A1 * (dt3 / 3.0)
        B1 += A2 * (dt2 * dt2 / 8.0)
        B2 = Qc * (dt3 / 6.0)
        B2 += A1 * (dt2 * dt2 / 8.0)
        B2 += A2 * (dt2 * dt3 / 20.0)
        Qd = B0
        Qd += np.dot(B1, F.T)
        Qd += np.dot(B2, F2.T)
    else:
        # G_j = (F dt)^j / j!, so F^j Qc F^kT dt^(j+k+1) / (j! k! (j+k+1)) = dt G_j Qc G_k^T
        # / (j+k+1): the coefficients form a Hilbert matrix, and the double sum is three
        # matrix products over the stacked powers.
        G = np.empty((order + 1, n, n))
        G[0] = np.eye(n)
        np.multiply(F, dt, out=G[1])
        for k in range(2, order + 1):
            np.dot(G[k - 1], G[1], out=G[k])
            G[k] *= 1.0 / k
        Phi = G.sum(axis=0)
        B = np.dot(_hilbert(order + 1), np.matmul(G, Qc).reshape(order + 1, n * n))
        Qd = np.matmul(B.reshape(order + 1, n, n), G.transpose(0, 2, 1)).sum(axis=0)
        Qd *= dt
    Qd += Qd.T
    Qd *= 0.5
    return Phi, Qd


def van_loan(F: FloatArray, Qc: FloatArray, dt: float) -> tuple[FloatArray, FloatArray]:
    """Exact ``Phi = expm(F dt)`` and ``Qd = int_0^dt Phi(s) Qc Phi(s)^T ds`` (Van Loan 1978).

    Parameters
    ----------
    F : (n, n) system matrix, 1/s
    Qc : (n, n) noise density ``G Qc G^T``
    dt : step, s (> 0)

    Returns
    -------
    Phi : (n, n)
    Qd : (n, n), symmetric
    """
    if not dt > 0.0 or not math.isfinite(dt):
        raise ErrorModelError(f"discretisation step must be positive and finite, got {dt}")
    n = F.shape[0]
    M = np.zeros((2 * n, 2 * n))
    M[:n, :n] = -F
    M[:n, n:] = Qc
    M[n:, n:] = F.T
    import scipy.linalg  # here: it takes a tenth of a second to import

    E = scipy.linalg.expm(M * dt)
    Phi = E[n:, n:].T
    Qd = Phi @ E[:n, n:]
    return np.ascontiguousarray(Phi), 0.5 * (Qd + Qd.T)
