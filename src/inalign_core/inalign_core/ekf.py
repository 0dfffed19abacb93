"""Error-state EKF: covariance prediction, gated Joseph-form update, closed-loop feedback.

The filter holds the error state ``x`` of :mod:`inalign_core.error_model` and its
covariance ``P``. After every accepted update the estimate is fed back into the
mechanization (:func:`feed_back`) and ``x`` is zeroed, so the linearisation point is always
the corrected solution (a closed-loop, "feedback" EKF as in KF-GINS and PSINS
``kffeedback`` with full feedback). The covariance is not transformed at the reset: for the
phi-angle attitude error the reset Jacobian is the identity to first order.

Each measurement is gated with its normalised innovation squared (NIS) ``y^T S^-1 y``
against the chi-square quantile of its dimension (Bar-Shalom, Li & Kirubarajan, "Estimation
with Applications to Tracking and Navigation", §5.4), and the covariance update is the
Joseph form ``(I - K H) P (I - K H)^T + K R K^T``, which keeps ``P`` symmetric positive
semi-definite for any gain. A measurement may carry the cross-covariance ``M = E[w v^T]`` of
its noise with the process noise of the prediction just made (D. Simon, "Optimal State
Estimation", 2006, §7.1); the gain is then ``(P H^T + M) S^-1`` with ``S = H P H^T + H M +
M^T H^T + R``, and the Joseph form written for a rank-m gain is ``P - K W^T - W K^T + K S
K^T`` with ``W = P H^T + M``: the same expression in O(n² m) instead of O(n³).

The numerics are compiled kernels (:mod:`inalign_core.jit`) working in place on arrays.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from inalign_core import chi2, earth
from inalign_core.error_model import discretize_kernel, matmul
from inalign_core.jit import kernel
from inalign_core.types import FloatArray

# Outcomes of a measurement update (:func:`update`) and of an epoch's measurements.
SKIPPED, ACCEPTED, REJECTED, UNUSABLE, NOT_POSITIVE_DEFINITE, NOT_FINITE = range(6)
_A = earth.A
_E2 = earth.E2


class EkfError(ValueError):
    """Invalid covariance or gate given to the filter, or an update that cannot be made."""


def gate_threshold(probability: float, dim: int) -> float:
    """The chi-square gate of a measurement of dimension ``dim``: a consistent measurement
    is rejected with probability ``1 - probability``."""
    if not 0.0 < probability < 1.0:
        raise EkfError(f"gate_probability must be in (0, 1), got {probability}")
    return chi2.chi2_ppf(probability, dim)


def check_covariance(P: npt.ArrayLike, n: int) -> FloatArray:
    """``P`` as a symmetric positive definite (n, n) float64 array, or EkfError."""
    arr = np.array(P, dtype=np.float64)
    if arr.shape != (n, n):
        raise EkfError(f"covariance must have shape ({n}, {n}), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise EkfError("covariance contains NaN or Inf")
    if not np.allclose(arr, arr.T, rtol=1e-12, atol=0.0):
        raise EkfError("covariance is not symmetric")
    try:
        np.linalg.cholesky(arr)
    except np.linalg.LinAlgError:
        raise EkfError("covariance is not positive definite") from None
    return 0.5 * (arr + arr.T)


def correct_attitude(q_enu_flu: npt.ArrayLike, phi_rad: npt.ArrayLike) -> FloatArray:
    """Remove an estimated phi-angle error: ``q <- rotvec_to_quat(phi) ⊗ q`` (PSINS
    ``qdelphi``), normalised (:func:`rotate_by_phi`).

    With ``C_nb_true = (I + [phi x]) C_nb_computed``, rotating the computed attitude by
    ``+phi`` in the navigation frame gives the true one.
    """
    w, x, y, z = (float(v) for v in np.asarray(q_enu_flu, dtype=np.float64))
    px, py, pz = (float(v) for v in np.asarray(phi_rad, dtype=np.float64))
    return np.array(rotate_by_phi(w, x, y, z, px, py, pz))


@kernel
def rotate_by_phi(
    w: float, x: float, y: float, z: float, px: float, py: float, pz: float
) -> tuple[float, float, float, float]:
    """The quaternion ``(w, x, y, z)`` rotated by the phi angle ``(px, py, pz)`` in the
    navigation frame, normalised (:func:`correct_attitude`)."""
    t2 = px * px + py * py + pz * pz
    if t2 < 1e-8:
        # Series of cos(t/2) and sin(t/2)/t (truncation below 1e-22).
        dw = 1.0 - t2 / 8.0 + t2 * t2 / 384.0
        k = 0.5 - t2 / 48.0 + t2 * t2 / 3840.0
    else:
        t = math.sqrt(t2)
        dw = math.cos(0.5 * t)
        k = math.sin(0.5 * t) / t
    dx, dy, dz = k * px, k * py, k * pz
    r0 = dw * w - dx * x - dy * y - dz * z
    r1 = dw * x + dx * w + dy * z - dz * y
    r2 = dw * y - dx * z + dy * w + dz * x
    r3 = dw * z + dx * y - dy * x + dz * w
    inv = 1.0 / math.sqrt(r0 * r0 + r1 * r1 + r2 * r2 + r3 * r3)
    return r0 * inv, r1 * inv, r2 * inv, r3 * inv


@kernel
def feed_back(
    x: FloatArray,
    q: FloatArray,
    v: FloatArray,
    lla: FloatArray,
    gyro_bias: FloatArray,
    accel_bias: FloatArray,
    gyro_scale: FloatArray,
    accel_scale: FloatArray,
    mag_bias: FloatArray,
) -> None:
    """Apply the error state ``x`` (16 or 22) to the state arrays in place and zero it.

    Position and velocity errors (``computed - true``) are subtracted, the position error
    in ENU metres converted with the radii of curvature at the current latitude; the
    attitude is rotated by phi (:func:`rotate_by_phi`); residual biases, scale factors and
    the magnetic reference's error (``true - estimated``, ``mag_bias`` (1,)) are added to
    the estimates.
    """
    lat, h = lla[0], lla[2]
    sl = math.sin(lat)
    w2 = 1.0 - _E2 * sl * sl
    rn = _A / math.sqrt(w2)
    rm = rn * (1.0 - _E2) / w2
    lla[0] = lat - x[1] / (rm + h)
    lla[1] -= x[0] / ((rn + h) * math.cos(lat))
    lla[2] = h - x[2]
    for i in range(3):
        v[i] -= x[3 + i]
        gyro_bias[i] += x[9 + i]
        accel_bias[i] += x[12 + i]
    n = x.shape[0]
    if n == 22:
        for i in range(3):
            gyro_scale[i] += x[15 + i]
            accel_scale[i] += x[18 + i]
    mag_bias[0] += x[n - 1]
    q[0], q[1], q[2], q[3] = rotate_by_phi(q[0], q[1], q[2], q[3], x[6], x[7], x[8])
    x[:] = 0.0


@kernel
def predict_discrete(P: FloatArray, Phi: FloatArray, Qd: FloatArray) -> None:
    """``P <- Phi P Phi^T + Qd`` in place, symmetrised."""
    n = P.shape[0]
    if not (P.shape[1] == n and Phi.shape == P.shape and Qd.shape == P.shape):
        raise ValueError("ekf.predict_discrete: P, Phi and Qd must have one square shape")
    X = np.empty((n, n))
    Y = np.empty((n, n))
    matmul(Phi, P, X)
    # (Phi X^T) = (X Phi^T)^T: the sparse Phi on the left, where matmul skips its zeros.
    matmul(Phi, X.T, Y)
    for i in range(n):
        for j in range(n):
            P[i, j] = 0.5 * (Y[i, j] + Y[j, i]) + 0.5 * (Qd[i, j] + Qd[j, i])


@kernel
def predict(P: FloatArray, F: FloatArray, Qc: FloatArray, T: float) -> None:
    """Propagate ``P`` in place over ``T`` seconds of the continuous model (F, Qc)
    (:func:`inalign_core.error_model.discretize_kernel`)."""
    n = P.shape[0]
    if not (P.shape[1] == n and F.shape == P.shape and Qc.shape == P.shape):
        raise ValueError("ekf.predict: P, F and Qc must have one square shape")
    Phi = np.empty((n, n))
    Qd = np.empty((n, n))
    discretize_kernel(F, Qc, T, Phi, Qd)
    predict_discrete(P, Phi, Qd)


@kernel
def _innovation(
    P: FloatArray, H: FloatArray, R: FloatArray, y: FloatArray, M: FloatArray, use_m: bool
) -> tuple[int, FloatArray, FloatArray, FloatArray, FloatArray, float]:
    """The innovation's statistics: (outcome, W = P H^T (+ M), S, S^-1, S^-1 y, NIS); the
    outcome is ACCEPTED here unless y is not finite or S not positive definite."""
    n = P.shape[0]
    m = y.shape[0]
    if not (
        P.shape[1] == n
        and 1 <= m <= 3
        and H.shape[0] == m
        and H.shape[1] == n
        and R.shape[0] == m
        and R.shape[1] == m
        and M.shape[0] == n
        and M.shape[1] == m
    ):
        raise ValueError("ekf: the shapes of P, H, R, y and M do not match")
    W = np.zeros((n, m))
    S = np.empty((m, m))
    S_inv = np.empty((m, m))
    S_inv_y = np.zeros(m)
    for a in range(m):
        if not math.isfinite(y[a]):
            return NOT_FINITE, W, S, S_inv, S_inv_y, math.nan
    for a in range(m):
        for k in range(n):
            h = H[a, k]
            if h != 0.0:
                for i in range(n):
                    W[i, a] += P[i, k] * h
    for a in range(m):
        for b in range(m):
            s = R[a, b]
            for k in range(n):
                h = H[a, k]
                if h != 0.0:
                    s += h * W[k, b]
            S[a, b] = s
    if use_m:
        HM = np.zeros((m, m))
        for a in range(m):
            for b in range(m):
                for k in range(n):
                    HM[a, b] += H[a, k] * M[k, b]
        for a in range(m):
            for b in range(m):
                S[a, b] += HM[a, b] + HM[b, a]
        for i in range(n):
            for a in range(m):
                W[i, a] += M[i, a]
    if m == 1:
        if not S[0, 0] > 0.0:
            return NOT_POSITIVE_DEFINITE, W, S, S_inv, S_inv_y, math.nan
        S_inv[0, 0] = 1.0 / S[0, 0]
    elif m == 2:
        det = S[0, 0] * S[1, 1] - S[0, 1] * S[1, 0]
        if not (S[0, 0] > 0.0 and det > 0.0):
            return NOT_POSITIVE_DEFINITE, W, S, S_inv, S_inv_y, math.nan
        S_inv[0, 0] = S[1, 1] / det
        S_inv[1, 1] = S[0, 0] / det
        S_inv[0, 1] = S_inv[1, 0] = -0.5 * (S[0, 1] + S[1, 0]) / det
    else:
        # Closed-form inverse of the symmetric 3 x 3 (Sylvester's criterion first).
        a_, b_, c_ = S[0, 0], S[0, 1], S[0, 2]
        d_, e_, f_ = S[1, 1], S[1, 2], S[2, 2]
        c00 = d_ * f_ - e_ * e_
        c01 = c_ * e_ - b_ * f_
        c02 = b_ * e_ - c_ * d_
        det = a_ * c00 + b_ * c01 + c_ * c02
        if not (a_ > 0.0 and a_ * d_ - b_ * b_ > 0.0 and det > 0.0):
            return NOT_POSITIVE_DEFINITE, W, S, S_inv, S_inv_y, math.nan
        inv_det = 1.0 / det
        S_inv[0, 0] = c00 * inv_det
        S_inv[0, 1] = S_inv[1, 0] = c01 * inv_det
        S_inv[0, 2] = S_inv[2, 0] = c02 * inv_det
        S_inv[1, 1] = (a_ * f_ - c_ * c_) * inv_det
        S_inv[1, 2] = S_inv[2, 1] = (b_ * c_ - a_ * e_) * inv_det
        S_inv[2, 2] = (a_ * d_ - b_ * b_) * inv_det
    for a in range(m):
        for b in range(m):
            S_inv_y[a] += S_inv[a, b] * y[b]
    nis = 0.0
    for a in range(m):
        nis += y[a] * S_inv_y[a]
    return ACCEPTED, W, S, S_inv, S_inv_y, nis


@kernel
def gate_outcome(
    P: FloatArray, H: FloatArray, R: FloatArray, y: FloatArray, threshold: float
) -> int:
    """The gate of :func:`update` without the update: ACCEPTED, REJECTED (the NIS above
    ``threshold``), NOT_FINITE or NOT_POSITIVE_DEFINITE; nothing is changed."""
    outcome, _, _, _, _, nis = _innovation(P, H, R, y, np.zeros((P.shape[0], y.shape[0])), False)
    if outcome == ACCEPTED and not nis <= threshold:
        return REJECTED
    return outcome


@kernel
def update(
    P: FloatArray,
    x: FloatArray,
    H: FloatArray,
    R: FloatArray,
    y: FloatArray,
    M: FloatArray,
    use_m: bool,
    threshold: float,
    bias_gain: FloatArray,
    position_gain: float = 1.0,
) -> tuple[int, float]:
    """Gated Joseph-form update of ``P`` (n, n) and ``x`` (n,) in place.

    ``H`` (m, n), ``R`` (m, m) and the innovation ``y`` (m,) for m of 1 to 3 (the
    innovation is taken at ``x = 0``: the filter is reset after every accepted update);
    ``M`` (n, m) the cross-covariance with the last prediction's noise when ``use_m``.
    ``bias_gain`` (3, 3) multiplies the gain of the accelerometer-bias states: the identity
    for the Kalman update, a projector to make some of their directions consider states
    (the Schmidt-Kalman filter: not estimated, their covariance and correlations kept; the
    Joseph form is the covariance of any gain); ``position_gain`` 0 makes the position a
    consider state in the same way. Returns the outcome (ACCEPTED, REJECTED by
    the gate ``threshold`` on the NIS, or NOT_FINITE / NOT_POSITIVE_DEFINITE, which leave
    the filter unchanged too) and the NIS.
    """
    n = P.shape[0]
    m = y.shape[0]
    if x.shape[0] != n or bias_gain.shape[0] != 3 or bias_gain.shape[1] != 3:
        raise ValueError("ekf.update: x or bias_gain does not match P")
    outcome, W, S, S_inv, _, nis = _innovation(P, H, R, y, M, use_m)
    if outcome != ACCEPTED:
        return outcome, nis
    if not nis <= threshold:
        return REJECTED, nis
    K = np.zeros((n, m))
    for i in range(n):
        for a in range(m):
            for b in range(m):
                K[i, a] += W[i, b] * S_inv[b, a]
    if n >= 15:
        Kb = np.empty((3, m))
        for i in range(3):
            for a in range(m):
                Kb[i, a] = K[12 + i, a]
        for i in range(3):
            for a in range(m):
                K[12 + i, a] = (
                    bias_gain[i, 0] * Kb[0, a]
                    + bias_gain[i, 1] * Kb[1, a]
                    + (bias_gain[i, 2] * Kb[2, a])
                )
    if position_gain != 1.0:
        for i in range(3):
            for a in range(m):
                K[i, a] *= position_gain
    for i in range(n):
        for a in range(m):
            x[i] += K[i, a] * y[a]
    KS = np.zeros((n, m))
    for i in range(n):
        for a in range(m):
            for b in range(m):
                KS[i, a] += K[i, b] * S[b, a]
    for i in range(n):
        for j in range(i, n):
            v = P[i, j]
            u = P[j, i]
            for a in range(m):
                v += KS[i, a] * K[j, a] - K[i, a] * W[j, a] - W[i, a] * K[j, a]
                u += KS[j, a] * K[i, a] - K[j, a] * W[i, a] - W[j, a] * K[i, a]
            avg = 0.5 * (v + u)
            P[i, j] = avg
            P[j, i] = avg
    return ACCEPTED, nis
