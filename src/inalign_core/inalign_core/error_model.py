"""Continuous-time INS error model (ENU phi-angle, 16 or 22 states) and its discretisation.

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
``MAG_BIAS``  last    rad      the magnetic heading reference's residual error (unknown
                               declination, residual iron), ``true - estimated``
====================  =======  ==========================================================

The magnetic reference's error is a state so that heading updates, which it biases all the
same way, cannot average it away: the heading can never be known better than the reference
(a first-order Gauss-Markov process of its sigma and correlation time).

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
term (C. F. Van Loan, "Computing integrals involving the matrix exponential", IEEE TAC
23(3), 1978; the tests compare it with the exact solution by a matrix exponential); steps
longer than a second are taken as a second's series doubled up (:func:`discretize_kernel`).

The numerics are compiled kernels (:mod:`inalign_core.jit`) that fill arrays in place; the
Navigator's loop calls them, and :class:`ErrorModel` wraps them for callers in Python.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import numpy.typing as npt

from inalign_core import earth
from inalign_core.imu import NoiseModel
from inalign_core.jit import kernel
from inalign_core.types import FloatArray

POS = slice(0, 3)
VEL = slice(3, 6)
ATT = slice(6, 9)
GYRO_BIAS = slice(9, 12)
ACCEL_BIAS = slice(12, 15)
GYRO_SCALE = slice(15, 18)
ACCEL_SCALE = slice(18, 21)
MAG_BIAS = -1
"""Index of the magnetic reference's error: the last state."""
N_BASE = 16
"""Number of states without scale factors."""
N_WITH_SCALE = 22
"""Number of states with gyro and accelerometer scale factors."""

BiasModel = Literal["random_walk", "gauss_markov"]

# Normal-gravity parameters of TR8350.2 eq. 4-1 and 4-3: Somigliana's k and m = ω²a²b/GM.
_K_SOMIGLIANA = earth.B * earth.GAMMA_P / (earth.A * earth.GAMMA_E) - 1.0
_M_GRAV = earth.OMEGA_E**2 * earth.A**2 * earth.B / earth.GM
_A = earth.A
_E2 = earth.E2
_F_FLAT = earth.F
_OMEGA_E = earth.OMEGA_E
_GAMMA_E = earth.GAMMA_E
# The longest step one series takes; longer ones are this step's result doubled up.
MAX_SERIES_STEP_S = 1.0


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


class ErrorModel:
    """System matrix F and noise density of the ENU phi-angle INS error model.

    Parameters
    ----------
    noise : ProcessNoise
        Continuous-time sensor noise densities.
    scale_factors : bool
        Append gyro and accelerometer scale-factor states (22 states instead of 16).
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
    mag_bias_sigma_rad, mag_bias_tau_s : the magnetic reference's error, a Gauss-Markov
        process of this sigma and correlation time (``inf``: a random constant)

    Attributes
    ----------
    n_states : 16 or 22
    qc_const : (n, n) the attitude-free part of the noise density (bias and scale-factor
        driving noise), read-only
    gyro_white, accel_white : (3,) white-noise PSDs per body axis (ARW², VRW²), read-only
    decay : (7,) decay rates of the gyro and accelerometer bias states (zero for the
        random-walk model) and of the magnetic reference's error, 1/s, read-only
    """

    def __init__(
        self,
        noise: ProcessNoise,
        *,
        scale_factors: bool = False,
        bias_model: BiasModel = "random_walk",
        mag_bias_sigma_rad: float = math.radians(2.0),
        mag_bias_tau_s: float = math.inf,
    ) -> None:
        if not (math.isfinite(mag_bias_sigma_rad) and mag_bias_sigma_rad >= 0.0):
            raise ErrorModelError(f"mag_bias_sigma_rad must be >= 0, got {mag_bias_sigma_rad!r}")
        if not mag_bias_tau_s > 0.0:
            raise ErrorModelError(f"mag_bias_tau_s must be positive, got {mag_bias_tau_s!r}")
        if bias_model not in ("random_walk", "gauss_markov"):
            raise ErrorModelError(
                f"bias_model must be 'random_walk' or 'gauss_markov', got {bias_model!r}"
            )
        self.noise = noise
        self.scale_factors = scale_factors
        self.bias_model: BiasModel = bias_model
        self.n_states = N_WITH_SCALE if scale_factors else N_BASE
        n = self.n_states
        gyro_bias_psd = (
            _gm_driving_psd(noise.gyro_bias_instability_rad_s, noise.gyro_bias_tau_s)
            + noise.gyro_rrw_rad_s_sqrt_s**2
        )
        accel_bias_psd = (
            _gm_driving_psd(noise.accel_bias_instability_m_s2, noise.accel_bias_tau_s)
            + noise.accel_rrw_m_s2_sqrt_s**2
        )
        decay = np.zeros(7)
        if bias_model == "gauss_markov":
            decay[0:3] = -1.0 / noise.gyro_bias_tau_s
            decay[3:6] = -1.0 / noise.accel_bias_tau_s
        qc = np.zeros((n, n))
        if math.isfinite(mag_bias_tau_s):
            decay[6] = -1.0 / mag_bias_tau_s
            qc[MAG_BIAS, MAG_BIAS] = 2.0 * mag_bias_sigma_rad**2 / mag_bias_tau_s
        self.mag_bias_sigma_rad = float(mag_bias_sigma_rad)
        qc[GYRO_BIAS, GYRO_BIAS] = np.diag(gyro_bias_psd)
        qc[ACCEL_BIAS, ACCEL_BIAS] = np.diag(accel_bias_psd)
        if scale_factors:
            qc[GYRO_SCALE, GYRO_SCALE] = np.diag(noise.gyro_scale_rw_sqrt_s**2)
            qc[ACCEL_SCALE, ACCEL_SCALE] = np.diag(noise.accel_scale_rw_sqrt_s**2)
        self.qc_const = qc
        self.gyro_white = np.array(noise.gyro_arw_rad_sqrt_s**2, dtype=np.float64)
        self.accel_white = np.array(noise.accel_vrw_m_s_sqrt_s**2, dtype=np.float64)
        self.decay = decay
        for part in (self.qc_const, self.gyro_white, self.accel_white, self.decay):
            part.flags.writeable = False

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
    ) -> FloatArray:
        """Continuous-time system matrix F of ``dx/dt = F x + G w`` (:func:`system_matrix`).

        Parameters
        ----------
        C_enu_flu : (3, 3) body-to-ENU attitude (may be the mean over a filter step)
        f_enu_m_s2 : (3,) specific force in ENU, m/s^2
        v_enu_m_s : (3,) velocity in ENU, m/s
        lat_rad : latitude, rad
        h_m : ellipsoidal height, m
        omega_ib_flu_rad_s : (3,) body rate, rad/s (only with scale factors)
        f_flu_m_s2 : (3,) specific force in the body frame, m/s^2 (only with scale factors)

        Returns
        -------
        (n, n) ndarray, 1/s
        """
        if self.scale_factors and (omega_ib_flu_rad_s is None or f_flu_m_s2 is None):
            raise ErrorModelError("the scale-factor model needs omega_ib_flu_rad_s and f_flu_m_s2")
        F = np.zeros((self.n_states, self.n_states))
        system_matrix(
            F,
            np.ascontiguousarray(C_enu_flu, dtype=np.float64),
            np.asarray(f_enu_m_s2, dtype=np.float64),
            np.asarray(v_enu_m_s, dtype=np.float64),
            float(lat_rad),
            float(h_m),
            np.asarray(self.decay),
            np.zeros(3) if omega_ib_flu_rad_s is None else np.asarray(omega_ib_flu_rad_s, float),
            np.zeros(3) if f_flu_m_s2 is None else np.asarray(f_flu_m_s2, float),
        )
        return F

    def gyro_noise_cross_covariance(
        self, F: FloatArray, C_enu_flu: FloatArray, dt: float
    ) -> FloatArray:
        """Correlation of a step's process noise with the gyro noise averaged over the step
        (:func:`gyro_noise_cross_covariance`), (n, 3)."""
        M = np.empty((self.n_states, 3))
        gyro_noise_cross_covariance(
            M,
            np.ascontiguousarray(F, dtype=np.float64),
            np.ascontiguousarray(C_enu_flu, dtype=np.float64),
            np.asarray(self.gyro_white),
            float(dt),
        )
        return M

    def noise_density(self, C_enu_flu: FloatArray) -> FloatArray:
        """Continuous-time process noise density ``G Qc G^T`` (:func:`noise_density`), (n, n)."""
        Qc = np.empty((self.n_states, self.n_states))
        noise_density(
            Qc,
            np.asarray(self.qc_const),
            np.ascontiguousarray(C_enu_flu, dtype=np.float64),
            np.asarray(self.gyro_white),
            np.asarray(self.accel_white),
        )
        return Qc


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
    Phi = np.empty((n, n))
    Qd = np.empty((n, n))
    series(
        np.ascontiguousarray(F, dtype=np.float64),
        np.ascontiguousarray(Qc, dtype=np.float64),
        float(dt),
        int(order),
        Phi,
        Qd,
    )
    return Phi, Qd


# --- compiled kernels -------------------------------------------------------------------


@kernel
def matmul(a: FloatArray, b: FloatArray, out: FloatArray) -> None:
    """``out = a @ b``, skipping the zeros of ``a`` (the system matrix is sparse); ``b`` may
    be a transposed view (``a @ c.T``). Sums run in a fixed order: the same numbers for the
    same inputs on any host."""
    rows, inner = a.shape
    cols = b.shape[1]
    for i in range(rows):
        for j in range(cols):
            out[i, j] = 0.0
        for k in range(inner):
            aik = a[i, k]
            if aik != 0.0:
                for j in range(cols):
                    out[i, j] += aik * b[k, j]


@kernel
def system_matrix(
    F: FloatArray,
    C: FloatArray,
    f_n: FloatArray,
    v: FloatArray,
    lat: float,
    h: float,
    decay: FloatArray,
    w_b: FloatArray,
    f_b: FloatArray,
) -> None:
    """F of the phi-angle model into ``F`` (n, n; 16 or 22 states), every entry written.

    ``C`` (3, 3) the body-to-ENU attitude, ``f_n`` (3,) the specific force in ENU, ``v``
    (3,) the velocity, ``lat``, ``h`` the position, ``decay`` (7,) the bias decay rates;
    with scale-factor states, ``w_b`` and ``f_b`` (3,) the body rate and specific force.
    The scalar entries are the matrix products of the module docstring written out.
    """
    n = F.shape[0]
    for i in range(n):
        for j in range(n):
            F[i, j] = 0.0
    ve, vn, vu = v[0], v[1], v[2]
    fe, fn, fu = f_n[0], f_n[1], f_n[2]
    sl, cl = math.sin(lat), math.cos(lat)
    tl = sl / cl
    w2 = 1.0 - _E2 * sl * sl
    rn = _A / math.sqrt(w2)
    rm = rn * (1.0 - _E2) / w2
    rmh, rnh = rm + h, rn + h
    om = _OMEGA_E
    # w_in = w_ie + w_en, and b = 2 w_ie + w_en (Coriolis plus transport rate).
    a0, a1, a2 = -vn / rmh, om * cl + ve / rnh, om * sl + ve * tl / rnh
    b0, b1, b2 = a0, a1 + om * cl, a2 + om * sl
    # m_av = d(w_en)/d(dv) = [[0, -1/rmh, 0], [1/rnh, 0, 0], [tan/rnh, 0, 0]];
    # m_ie_p, m_en_p = d(w_ie)/d(dpos), d(w_en)/d(dpos) with dlat = dN / rmh, dh = dU:
    # m_ie_p[:, N] = [0, -om sin/rmh, om cos/rmh], m_en_p[:, N] = [0, 0, ve sec^2/(rnh rmh)],
    # m_en_p[:, U] = [vn/rmh^2, -ve/rnh^2, -ve tan/rnh^2].
    p_n1 = -om * sl / rmh
    p_n2 = om * cl / rmh
    e_n2 = ve / (cl * cl * rnh * rmh)
    e_u0, e_u1, e_u2 = vn / (rmh * rmh), -ve / (rnh * rnh), -ve * tl / (rnh * rnh)
    # Attitude: phi' = -[w_in x] phi + m_av dv + (m_ie_p + m_en_p) dpos - C_nb dbg.
    F[6, 7], F[6, 8], F[7, 6], F[7, 8], F[8, 6], F[8, 7] = a2, -a1, -a2, a0, a1, -a0
    F[6, 4], F[7, 3], F[8, 3] = -1.0 / rmh, 1.0 / rnh, tl / rnh
    F[7, 1], F[8, 1] = p_n1, p_n2 + e_n2
    F[6, 2], F[7, 2], F[8, 2] = e_u0, e_u1, e_u2
    # Velocity: dv' = [f x] phi + ([v x] m_av - [b x]) dv + [v x](2 m_ie_p + m_en_p) dpos
    #   + dg + C_nb dba.
    F[3, 7], F[3, 8], F[4, 6], F[4, 8], F[5, 6], F[5, 7] = -fu, fn, fu, -fe, -fn, fe
    F[3, 3], F[3, 4], F[3, 5] = (vn * tl - vu) / rnh, b2, -b1
    F[4, 3], F[4, 4], F[4, 5] = -ve * tl / rnh - b2, -vu / rmh, b0
    F[5, 3], F[5, 4] = ve / rnh + b1, vn / rmh - b0
    n11, n21 = 2.0 * p_n1, 2.0 * p_n2 + e_n2
    # Normal gravity gradient: g_U = -g(lat, h), so dg_U = -dg/dlat dlat - dg/dh dh.
    ks = 1.0 + _K_SOMIGLIANA * sl * sl
    g0 = _GAMMA_E * ks / math.sqrt(w2)
    dg_dh = g0 * (
        -2.0 / _A * (1.0 + _F_FLAT + _M_GRAV - 2.0 * _F_FLAT * sl * sl) + 6.0 * h / (_A * _A)
    )
    dg0_dlat = g0 * 2.0 * sl * cl * (_K_SOMIGLIANA / ks + 0.5 * _E2 / w2)
    F[3, 1], F[4, 1], F[5, 1] = -vu * n11 + vn * n21, -ve * n21, ve * n11 - dg0_dlat / rmh
    F[3, 2] = -vu * e_u1 + vn * e_u2
    F[4, 2] = vu * e_u0 - ve * e_u2
    F[5, 2] = -vn * e_u0 + ve * e_u1 - dg_dh
    # Position (metres in ENU): dN = rmh dlat, dE = rnh cos(lat) dlon, dU = dh; drn is
    # d(rn)/d(lat) (the same term in rm cancels in the north row).
    drn = rn * _E2 * sl * cl / w2
    F[0, 3], F[1, 4], F[2, 5] = 1.0, 1.0, 1.0
    F[0, 0] = vu / rnh + vn * (drn / rnh - tl) / rmh
    F[0, 1] = ve * (tl - drn / rnh) / rmh
    F[0, 2] = -ve / rnh
    F[1, 1], F[1, 2] = vu / rmh, -vn / rmh
    for i in range(3):
        F[9 + i, 9 + i] = decay[i]
        F[12 + i, 12 + i] = decay[3 + i]
        for j in range(3):
            F[6 + i, 9 + j] = -C[i, j]
            F[3 + i, 12 + j] = C[i, j]
    F[n - 1, n - 1] = decay[6]
    if n == 22:
        for i in range(3):
            for j in range(3):
                F[6 + i, 15 + j] = -C[i, j] * w_b[j]
                F[3 + i, 18 + j] = C[i, j] * f_b[j]


@kernel
def noise_density(
    Qc: FloatArray,
    qc_const: FloatArray,
    C: FloatArray,
    gyro_white: FloatArray,
    accel_white: FloatArray,
) -> None:
    """``G Qc G^T`` into ``Qc`` (n, n): the gyro white noise enters the attitude error through
    ``-C_nb`` and the accelerometer's the velocity error through ``C_nb``, both rotated into
    ENU (``C diag(psd) C^T``); the bias and scale-factor states are driven directly
    (``qc_const``)."""
    n = Qc.shape[0]
    for i in range(n):
        for j in range(n):
            Qc[i, j] = qc_const[i, j]
    gyro_isotropic = gyro_white[0] == gyro_white[1] and gyro_white[1] == gyro_white[2]
    accel_isotropic = accel_white[0] == accel_white[1] and accel_white[1] == accel_white[2]
    for i in range(3):
        for j in range(3):
            if gyro_isotropic:
                Qc[6 + i, 6 + j] = gyro_white[0] if i == j else 0.0
            else:
                q = 0.0
                for k in range(3):
                    q += C[i, k] * gyro_white[k] * C[j, k]
                Qc[6 + i, 6 + j] = q
            if accel_isotropic:
                Qc[3 + i, 3 + j] = accel_white[0] if i == j else 0.0
            else:
                q = 0.0
                for k in range(3):
                    q += C[i, k] * accel_white[k] * C[j, k]
                Qc[3 + i, 3 + j] = q


@kernel
def gyro_noise_cross_covariance(
    M: FloatArray, F: FloatArray, C: FloatArray, gyro_white: FloatArray, dt: float
) -> None:
    """Correlation of a step's process noise with the gyro noise averaged over it, into ``M``.

    With ``w`` the process noise accumulated over a prediction step of ``dt`` and ``v`` the
    white gyro noise averaged over the same step (the noise of a zero-rate measurement
    formed from those samples), ``E[w v^T] = (1/dt) int_0^dt Phi(dt - s) G_g q ds = (I + F
    dt/2 + F^2 dt^2/6 + F^3 dt^3/24) G_g q`` (series to the order of the order-3
    discretisation), where ``G_g = -C_nb`` on the attitude rows and ``q`` the ARW² per
    axis. ``M`` (n, 3), state unit times rad/s.
    """
    n = F.shape[0]
    Gq = np.zeros((n, 3))
    for i in range(3):
        for a in range(3):
            Gq[6 + i, a] = -C[i, a] * gyro_white[a]
    FGq = np.empty((n, 3))
    F2Gq = np.empty((n, 3))
    F3Gq = np.empty((n, 3))
    matmul(F, Gq, FGq)
    matmul(F, FGq, F2Gq)
    matmul(F, F2Gq, F3Gq)
    c1, c2, c3 = 0.5 * dt, dt * dt / 6.0, dt * dt * dt / 24.0
    for i in range(n):
        for a in range(3):
            M[i, a] = Gq[i, a] + FGq[i, a] * c1 + F2Gq[i, a] * c2 + F3Gq[i, a] * c3


@kernel
def series(
    F: FloatArray, Qc: FloatArray, T: float, order: int, Phi: FloatArray, Qd: FloatArray
) -> None:
    """The truncated Van Loan series of :func:`discretize` into ``Phi`` and ``Qd`` (n, n).

    ``G_j = (F T)^j / j!``, ``Phi = sum G_j``, ``Qd = T sum_jk G_j Qc G_k^T / (j + k + 1)``
    (the coefficients of the double sum form a Hilbert matrix), symmetrised.
    """
    n = F.shape[0]
    G = np.empty((order + 1, n, n))
    for i in range(n):
        for j in range(n):
            G[0, i, j] = 1.0 if i == j else 0.0
            G[1, i, j] = F[i, j] * T
    for k in range(2, order + 1):
        matmul(G[k - 1], G[1], G[k])
        G[k] *= 1.0 / k
    for i in range(n):
        for j in range(n):
            s = 0.0
            for k in range(order + 1):
                s += G[k, i, j]
            Phi[i, j] = s
    # H_j = Qc G_j^T = (G_j Qc)^T: the noise density, symmetric and mostly zero, on the
    # left, where matmul skips its zeros.
    H = np.empty((order + 1, n, n))
    for j in range(order + 1):
        matmul(Qc, G[j].T, H[j])
    Bt = np.empty((n, n))
    C = np.empty((n, n))
    acc = np.zeros((n, n))
    for k in range(order + 1):
        # B_k^T = sum_j H_j / (j + k + 1); Qd gets G_k B_k^T.
        Bt[:, :] = 0.0
        for j in range(order + 1):
            Bt += H[j] * (1.0 / (j + k + 1))
        matmul(G[k], Bt, C)
        acc += C
    for i in range(n):
        for j in range(n):
            Qd[i, j] = T * 0.5 * (acc[i, j] + acc[j, i])


@kernel
def discretize_kernel(
    F: FloatArray, Qc: FloatArray, T: float, Phi: FloatArray, Qd: FloatArray
) -> None:
    """``Phi`` and ``Qd`` of a filter step of ``T`` seconds, into the (n, n) arrays.

    The order-2 series up to 50 ms, order 3 up to :data:`MAX_SERIES_STEP_S`; a longer step
    is ``2^k`` steps of ``T / 2^k`` (at most that long) by doubling, ``Phi(2t) = Phi(t)^2``
    and ``Qd(2t) = Phi(t) Qd(t) Phi(t)^T + Qd(t)``, exact for a constant F.
    """
    doublings = 0
    t = T
    while t > MAX_SERIES_STEP_S:
        t *= 0.5
        doublings += 1
    series(F, Qc, t, 2 if t <= 0.05 else 3, Phi, Qd)
    if doublings:
        n = F.shape[0]
        X = np.empty((n, n))
        Y = np.empty((n, n))
        for _ in range(doublings):
            matmul(Phi, Qd, X)
            matmul(Phi, X.T, Y)
            for i in range(n):
                for j in range(n):
                    Qd[i, j] = 0.5 * (Y[i, j] + Y[j, i]) + Qd[i, j]
            matmul(Phi, Phi, X)
            Phi[:, :] = X
