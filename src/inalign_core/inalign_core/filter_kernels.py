"""The Navigator's filter epoch, its per-sample outputs and the GLRT as numba-compiled loops.

The numpy code of :mod:`inalign_core.navigation`, :mod:`inalign_core.error_model`,
:mod:`inalign_core.ekf`, :mod:`inalign_core.aiding` and :mod:`inalign_core.static_detector`
is the reference; these functions do the same arithmetic on float64 arrays in one compiled
call each: a filter epoch (system matrix and noise density, the order-2/3 Van Loan series
and the prediction, then the gated ZARU, ZUPT, position-hold and magnetometer-heading
updates, each fed back into the state before the next is formed), the outputs of a batch
of samples (each sample's covariance carried from its epoch, its body-frame twist, its ENU
position) and the static detector's window statistic (bit for bit); and a whole batch
through the Navigator (:func:`navigate`: its sample loop, strapdown runs, epochs and outputs
in one call, the same numbers as those kernels called from the Python loop, bit for bit).
The filter and outputs agree with the numpy code to rounding (the tests compare them); the
covariance update is the Joseph form written out for a rank-m gain, ``P - K W^T - W K^T +
K S K^T`` with ``W = P H^T + M``, which is the same expression as ``(I - KH) P (I - KH)^T +
K R K^T`` with the cross-covariance terms, in O(n^2 m) instead of O(n^3).

Which code runs is fixed when a Navigator is made (``strapdown.use_compiled("compiled")``
chooses these kernels), so the outputs of a run never depend on how its input was chunked.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
import numpy.typing as npt

from inalign_core import aiding, aot, earth, ekf, strapdown
from inalign_core import error_model as em
from inalign_core.types import FloatArray

IntArray = npt.NDArray[np.int64]

# Per-measurement outcomes of :func:`filter_epoch` (its ``status`` array, one slot each).
SKIPPED, ACCEPTED, REJECTED, UNUSABLE, NOT_POSITIVE_DEFINITE, NOT_FINITE = range(6)
ZARU, ZUPT, POSITION_HOLD, MAG_HEADING = range(4)
MEASUREMENT_NAMES = ("zaru", "zupt", "position_hold", "mag_heading")

# The state vector of :func:`filter_epoch`: q (0:4), v_enu (4:7), lat, lon, h (7:10),
# gyro bias (10:13), accel bias (13:16), gyro scale (16:19), accel scale (19:22).
STATE_SIZE = 22

_A = earth.A
_E2 = earth.E2
_OMEGA_E = earth.OMEGA_E
_MIN_HORIZONTAL_FRACTION2 = aiding._MIN_HORIZONTAL_FRACTION**2
# The error model's F entries, the EKF's attitude feedback, normal gravity and the
# strapdown's mechanization (compiled with the kernels, see Kernels).
em_f_entries = em.f_entries
ekf_rotate_by_phi = ekf.rotate_by_phi
earth_gravity_at = earth.gravity_at
sd_mechanize: Callable[..., None] = strapdown.mechanize  # arrays for its lists


def _dcm(s: FloatArray, C: FloatArray) -> None:
    """``C_enu_flu`` of the quaternion ``s[0:4]`` into ``C`` (3, 3)."""
    w, x, y, z = s[0], s[1], s[2], s[3]
    C[0, 0] = 1.0 - 2.0 * (y * y + z * z)
    C[0, 1] = 2.0 * (x * y - w * z)
    C[0, 2] = 2.0 * (x * z + w * y)
    C[1, 0] = 2.0 * (x * y + w * z)
    C[1, 1] = 1.0 - 2.0 * (x * x + z * z)
    C[1, 2] = 2.0 * (y * z - w * x)
    C[2, 0] = 2.0 * (x * z - w * y)
    C[2, 1] = 2.0 * (y * z + w * x)
    C[2, 2] = 1.0 - 2.0 * (x * x + y * y)


def _matmul(a: FloatArray, b: FloatArray, out: FloatArray) -> None:
    """``out = a @ b``, skipping the zeros of ``a`` (the system matrix is sparse); ``b`` may
    be a transposed view (``a @ c.T``)."""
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


def _predict(P: FloatArray, F: FloatArray, Qc: FloatArray, T: float, order: int) -> FloatArray:
    """``Phi P Phi^T + Qd`` by the truncated Van Loan series (:func:`error_model.discretize`).

    ``G_j = (F T)^j / j!``, ``Phi = sum G_j``, ``Qd = T sum_jk G_j Qc G_k^T / (j + k + 1)``.
    """
    n = F.shape[0]
    G = np.empty((order + 1, n, n))
    for i in range(n):
        for j in range(n):
            G[0, i, j] = 1.0 if i == j else 0.0
            G[1, i, j] = F[i, j] * T
    for k in range(2, order + 1):
        _matmul(G[k - 1], G[1], G[k])
        G[k] *= 1.0 / k
    Phi = G[0] + G[1]
    for k in range(2, order + 1):
        Phi += G[k]
    # H_j = Qc G_j^T = (G_j Qc)^T: the noise density, symmetric and mostly zero, on the
    # left, where _matmul skips its zeros (the same products, summed in the same order).
    H = np.empty((order + 1, n, n))
    for j in range(order + 1):
        _matmul(Qc, G[j].T, H[j])
    Qd = np.zeros((n, n))
    Bt = np.empty((n, n))
    C = np.empty((n, n))
    for k in range(order + 1):
        # B_k^T = sum_j H_j / (j + k + 1); Qd gets G_k B_k^T, the transpose of B_k G_k^T
        # (Qd is symmetrised below).
        Bt[:, :] = 0.0
        for j in range(order + 1):
            Bt += H[j] * (1.0 / (j + k + 1))
        _matmul(G[k], Bt, C)
        Qd += C
    X = np.empty((n, n))
    _matmul(Phi, P, X)
    # (Phi X^T) = (X Phi^T)^T; symmetrised below.
    Pn = np.empty((n, n))
    _matmul(Phi, X.T, Pn)
    out = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            out[i, j] = 0.5 * (Pn[i, j] + Pn[j, i]) + T * 0.5 * (Qd[i, j] + Qd[j, i])
    return out


def _update(
    P: FloatArray,
    x: FloatArray,
    H: FloatArray,
    R: FloatArray,
    y: FloatArray,
    M: FloatArray,
    use_m: bool,
    threshold: float,
    nis_out: FloatArray,
    slot: int,
) -> int:
    """Gated update of ``P`` and ``x`` in place (:meth:`ekf.ErrorStateEkf.update`)."""
    n = P.shape[0]
    m = y.shape[0]
    for a in range(m):
        if not math.isfinite(y[a]):
            return NOT_FINITE
    W = np.zeros((n, m))
    for a in range(m):
        for k in range(n):
            h = H[a, k]
            if h != 0.0:
                for i in range(n):
                    W[i, a] += P[i, k] * h
    S = np.empty((m, m))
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
        W += M
    S_inv = np.empty((m, m))
    if m == 1:
        if not S[0, 0] > 0.0:
            return NOT_POSITIVE_DEFINITE
        S_inv[0, 0] = 1.0 / S[0, 0]
    else:
        a_, b_, c_ = S[0, 0], S[0, 1], S[0, 2]
        d_, e_, f_ = S[1, 1], S[1, 2], S[2, 2]
        c00 = d_ * f_ - e_ * e_
        c01 = c_ * e_ - b_ * f_
        c02 = b_ * e_ - c_ * d_
        det = a_ * c00 + b_ * c01 + c_ * c02
        if not (a_ > 0.0 and a_ * d_ - b_ * b_ > 0.0 and det > 0.0):
            return NOT_POSITIVE_DEFINITE
        inv_det = 1.0 / det
        S_inv[0, 0] = c00 * inv_det
        S_inv[0, 1] = S_inv[1, 0] = c01 * inv_det
        S_inv[0, 2] = S_inv[2, 0] = c02 * inv_det
        S_inv[1, 1] = (a_ * f_ - c_ * c_) * inv_det
        S_inv[1, 2] = S_inv[2, 1] = (b_ * c_ - a_ * e_) * inv_det
        S_inv[2, 2] = (a_ * d_ - b_ * b_) * inv_det
    S_inv_y = np.zeros(m)
    for a in range(m):
        for b in range(m):
            S_inv_y[a] += S_inv[a, b] * y[b]
    nis = 0.0
    for a in range(m):
        nis += y[a] * S_inv_y[a]
    nis_out[slot] = nis
    if not nis <= threshold:
        return REJECTED
    K = np.zeros((n, m))
    for i in range(n):
        for a in range(m):
            for b in range(m):
                K[i, a] += W[i, b] * S_inv[b, a]
        for b in range(m):
            x[i] += W[i, b] * S_inv_y[b]
    # P - K W^T - W K^T + K S K^T, symmetrised.
    KS = np.zeros((n, m))
    for i in range(n):
        for a in range(m):
            for b in range(m):
                KS[i, a] += K[i, b] * S[b, a]
    Pn = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            v = P[i, j]
            for a in range(m):
                v += KS[i, a] * K[j, a] - K[i, a] * W[j, a] - W[i, a] * K[j, a]
            Pn[i, j] = v
    for i in range(n):
        for j in range(i, n):
            v = 0.5 * (Pn[i, j] + Pn[j, i])
            P[i, j] = v
            P[j, i] = v
    return ACCEPTED


def _feed_back(x: FloatArray, s: FloatArray, n: int) -> None:
    """Apply the error state to the state vector and zero it (:func:`ekf.feed_back`)."""
    lat, h = s[7], s[9]
    sl = math.sin(lat)
    w2 = 1.0 - _E2 * sl * sl
    rn = _A / math.sqrt(w2)
    rm = rn * (1.0 - _E2) / w2
    s[7] = lat - x[1] / (rm + h)
    s[8] -= x[0] / ((rn + h) * math.cos(lat))
    s[9] = h - x[2]
    for i in range(3):
        s[4 + i] -= x[3 + i]
        s[10 + i] += x[9 + i]
        s[13 + i] += x[12 + i]
    if n == 21:
        for i in range(3):
            s[16 + i] += x[15 + i]
            s[19 + i] += x[18 + i]
    s[0], s[1], s[2], s[3] = ekf_rotate_by_phi(s[0], s[1], s[2], s[3], x[6], x[7], x[8])
    x[:] = 0.0


# Layout of :func:`filter_epoch`'s ``params`` (few arguments: numba's call overhead grows
# with their number, about 0.7 us each). Per epoch: the step, the accumulated interval
# and its sums (ENU specific force times dt, raw angle and velocity increments), gravity
# (at rest), the last specific force (ENU; for an interval without samples), the magnetic
# field; per Navigator: the rest.
P_T, P_T_ACC, P_GRAVITY, P_ZARU_FLOOR_VAR, P_ZUPT_VAR, P_HOLD_VAR, P_DECLINATION = range(7)
P_MAG_VAR, P_ACC, P_SF_ENU, P_GYRO_WHITE_VAR, P_ACCEL_WHITE_VAR = 7, 8, 17, 20, 23
P_DECAY, P_HOLD_LLA, P_MAG, P_GATES = 26, 32, 35, 38
PARAMS_SIZE = 42
# ``flags``: 1 at rest, 1 with scale-factor states, 1 for isotropic gyro and accelerometer
# white noise, then 1 to apply ZARU, its cross-covariance, ZUPT, position hold,
# magnetometer heading.
F_STATIC, F_SCALE, F_GYRO_ISOTROPIC, F_ACCEL_ISOTROPIC = range(4)
F_ZARU, F_ZARU_CROSS, F_ZUPT, F_HOLD, F_MAG = range(4, 9)
FLAGS_SIZE = 9
# Row and column of each entry of error_model.f_entries.
_F_ROWS = np.array([r for r, _ in em._F_ENTRIES], dtype=np.int64)
_F_COLS = np.array([c for _, c in em._F_ENTRIES], dtype=np.int64)


def _system(
    s: FloatArray, C_prev: FloatArray, qc_const: FloatArray, params: FloatArray, flags: IntArray
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """F, Qc, the mean attitude and the mean raw rate of an epoch; ``C_prev`` becomes the
    attitude now (``Navigator._filter_epoch`` up to the prediction)."""
    n = qc_const.shape[0]
    T_acc = params[P_T_ACC]
    acc = params[P_ACC : P_ACC + 9]
    C_now = np.empty((3, 3))
    _dcm(s, C_now)
    C_mean = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            C_mean[i, j] = (C_now[i, j] + C_prev[i, j]) * 0.5
    f_n = np.empty(3)
    w_b_raw = np.zeros(3)
    f_b_raw = np.empty(3)
    if T_acc > 0.0:
        inv = 1.0 / T_acc
        for i in range(3):
            w_b_raw[i] = acc[3 + i] * inv
            f_b_raw[i] = acc[6 + i] * inv
    else:
        sf = params[P_SF_ENU : P_SF_ENU + 3]
        for i in range(3):
            f_b_raw[i] = C_now[0, i] * sf[0] + C_now[1, i] * sf[1] + C_now[2, i] * sf[2]
    if flags[F_STATIC]:
        # Known specific force and rate at rest (the module docstring of navigation).
        f_n[0] = 0.0
        f_n[1] = 0.0
        f_n[2] = params[P_GRAVITY]
    elif T_acc > 0.0:
        for i in range(3):
            f_n[i] = acc[i] * (1.0 / T_acc)
    else:
        for i in range(3):
            f_n[i] = params[P_SF_ENU + i]
    d = params[P_DECAY : P_DECAY + 6]
    vals = em_f_entries(
        s[4], s[5], s[6], f_n[0], f_n[1], f_n[2], s[7], s[9], d[0], d[1], d[2], d[3], d[4], d[5]
    )
    F = np.zeros((n, n))
    for i in range(_F_ROWS.shape[0]):
        F[_F_ROWS[i], _F_COLS[i]] = vals[i]
    for i in range(3):
        for j in range(3):
            F[6 + i, 9 + j] = -C_mean[i, j]
            F[3 + i, 12 + j] = C_mean[i, j]
    if flags[F_SCALE]:
        w_b = np.empty(3)
        f_b = np.empty(3)
        if flags[F_STATIC]:
            lat = s[7]
            wi1, wi2 = _OMEGA_E * math.cos(lat), _OMEGA_E * math.sin(lat)
            for j in range(3):
                w_b[j] = C_mean[0, j] * 0.0 + C_mean[1, j] * wi1 + C_mean[2, j] * wi2
                f_b[j] = C_mean[0, j] * f_n[0] + C_mean[1, j] * f_n[1] + C_mean[2, j] * f_n[2]
        else:
            for j in range(3):
                w_b[j] = (w_b_raw[j] - s[10 + j]) / (1.0 + s[16 + j])
                f_b[j] = (f_b_raw[j] - s[13 + j]) / (1.0 + s[19 + j])
        for i in range(3):
            for j in range(3):
                F[6 + i, 15 + j] = -C_mean[i, j] * w_b[j]
                F[3 + i, 18 + j] = C_mean[i, j] * f_b[j]
    Qc = qc_const.copy()
    gw = params[P_GYRO_WHITE_VAR : P_GYRO_WHITE_VAR + 3]
    aw = params[P_ACCEL_WHITE_VAR : P_ACCEL_WHITE_VAR + 3]
    for i in range(3):
        for j in range(3):
            if flags[F_GYRO_ISOTROPIC]:
                Qc[6 + i, 6 + j] = gw[0] if i == j else 0.0
            else:
                q = 0.0
                for k in range(3):
                    q += C_mean[i, k] * gw[k] * C_mean[j, k]
                Qc[6 + i, 6 + j] = q
            if flags[F_ACCEL_ISOTROPIC]:
                Qc[3 + i, 3 + j] = aw[0] if i == j else 0.0
            else:
                q = 0.0
                for k in range(3):
                    q += C_mean[i, k] * aw[k] * C_mean[j, k]
                Qc[3 + i, 3 + j] = q
    C_prev[:, :] = C_now
    return F, Qc, C_mean, w_b_raw


def filter_epoch(
    P: FloatArray,
    qc_const: FloatArray,
    s: FloatArray,
    C_prev: FloatArray,
    params: FloatArray,
    flags: IntArray,
    report: FloatArray,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """One filter epoch: the system matrix, the prediction, then the aiding.

    Returns the new P and the epoch's F and Qc. ``P`` is not modified (the outputs keep
    references to earlier covariances); the state ``s`` (:data:`STATE_SIZE` floats) is
    corrected in place after every accepted update, and ``C_prev`` (3, 3) becomes the
    attitude at the epoch (after the updates). ``qc_const`` (n, n) is the attitude-free
    part of the noise density; ``params`` (:data:`PARAMS_SIZE`) and ``flags``
    (:data:`FLAGS_SIZE`) as laid out above, ``params[P_GATES + m]`` the gate of an
    m-dimensional measurement. ``report[i]`` gets the outcome of measurement i
    (:data:`ZARU` ... :data:`MAG_HEADING`), ``report[4 + i]`` its NIS; after a NOT_FINITE
    or NOT_POSITIVE_DEFINITE outcome the epoch stops there.
    """
    n = P.shape[0]
    T = params[P_T]
    T_acc = params[P_T_ACC]
    F, Qc, C_mean, w_b_raw = _system(s, C_prev, qc_const, params, flags)
    Pn = _predict(P, F, Qc, T, 2 if T <= 0.05 else 3)
    x = np.zeros(n)
    status = np.zeros(4, dtype=np.int64)
    nis = report[4:8]
    nis[:] = math.nan
    C = np.empty((3, 3))
    gyro_white_var = params[P_GYRO_WHITE_VAR : P_GYRO_WHITE_VAR + 3]
    gate1, gate3 = params[P_GATES + 1], params[P_GATES + 3]
    empty_m = np.zeros((n, 3))
    if flags[F_ZARU]:
        # Zero angular rate (aiding.zero_angular_rate), first after the prediction: its
        # noise is the gyro noise that drove the attitude over the interval (cross term).
        _dcm(s, C)
        lat = s[7]
        wi1, wi2 = _OMEGA_E * math.cos(lat), _OMEGA_E * math.sin(lat)
        H = np.zeros((3, n))
        R = np.zeros((3, 3))
        y = np.empty(3)
        for a in range(3):
            w_corr = (w_b_raw[a] - s[10 + a]) / (1.0 + s[16 + a])
            w_ie_b = C[1, a] * wi1 + C[2, a] * wi2
            y[a] = w_corr - w_ie_b
            H[a, 9 + a] = 1.0
            # C_bn [w_ie x], [w_ie x] = [[0, -wi2, wi1], [wi2, 0, 0], [-wi1, 0, 0]]
            H[a, 6] = C[1, a] * wi2 - C[2, a] * wi1
            H[a, 7] = -C[0, a] * wi2
            H[a, 8] = C[0, a] * wi1
            if n == 21:
                H[a, 15 + a] = w_ie_b
            sigma = math.sqrt(gyro_white_var[a] / T_acc + params[P_ZARU_FLOOR_VAR])
            R[a, a] = sigma * sigma
        M = empty_m
        if flags[F_ZARU_CROSS]:
            # E[w v^T] = (I + F T/2 + F^2 T^2/6 + F^3 T^3/24) G_g q, G_g = -C_nb on phi.
            Gq = np.zeros((n, 3))
            for i in range(3):
                for a in range(3):
                    Gq[6 + i, a] = -C_mean[i, a] * gyro_white_var[a]
            FGq = np.empty((n, 3))
            F2Gq = np.empty((n, 3))
            F3Gq = np.empty((n, 3))
            _matmul(F, Gq, FGq)
            _matmul(F, FGq, F2Gq)
            _matmul(F, F2Gq, F3Gq)
            M = Gq + FGq * (0.5 * T) + F2Gq * (T * T / 6.0) + F3Gq * (T**3 / 24.0)
        status[ZARU] = _update(Pn, x, H, R, y, M, flags[F_ZARU_CROSS] != 0, gate3, nis, ZARU)
        if status[ZARU] == ACCEPTED:
            _feed_back(x, s, n)
        elif status[ZARU] != REJECTED:
            return _report(status, report, Pn, F, Qc, s, C_prev)
    if flags[F_ZUPT]:
        H = np.zeros((3, n))
        R = np.zeros((3, 3))
        y = np.empty(3)
        for a in range(3):
            H[a, 3 + a] = 1.0
            R[a, a] = params[P_ZUPT_VAR]
            y[a] = s[4 + a]
        status[ZUPT] = _update(Pn, x, H, R, y, empty_m, False, gate3, nis, ZUPT)
        if status[ZUPT] == ACCEPTED:
            _feed_back(x, s, n)
        elif status[ZUPT] != REJECTED:
            return _report(status, report, Pn, F, Qc, s, C_prev)
    if flags[F_HOLD]:
        # Position hold: ENU metres from the held point, to first order (_local_offset).
        lat = s[7]
        sl = math.sin(lat)
        w2 = 1.0 - _E2 * sl * sl
        rn = _A / math.sqrt(w2)
        rm = rn * (1.0 - _E2) / w2
        H = np.zeros((3, n))
        R = np.zeros((3, 3))
        y = np.empty(3)
        hold = params[P_HOLD_LLA : P_HOLD_LLA + 3]
        y[0] = (s[8] - hold[1]) * (rn + s[9]) * math.cos(lat)
        y[1] = (lat - hold[0]) * (rm + s[9])
        y[2] = s[9] - hold[2]
        for a in range(3):
            H[a, a] = 1.0
            R[a, a] = params[P_HOLD_VAR]
        status[POSITION_HOLD] = _update(Pn, x, H, R, y, empty_m, False, gate3, nis, POSITION_HOLD)
        if status[POSITION_HOLD] == ACCEPTED:
            _feed_back(x, s, n)
        elif status[POSITION_HOLD] != REJECTED:
            return _report(status, report, Pn, F, Qc, s, C_prev)
    if flags[F_MAG]:
        # Magnetometer heading (aiding.magnetic_heading).
        _dcm(s, C)
        mag = params[P_MAG : P_MAG + 3]
        me = C[0, 0] * mag[0] + C[0, 1] * mag[1] + C[0, 2] * mag[2]
        mn = C[1, 0] * mag[0] + C[1, 1] * mag[1] + C[1, 2] * mag[2]
        mu = C[2, 0] * mag[0] + C[2, 1] * mag[1] + C[2, 2] * mag[2]
        h2 = me * me + mn * mn
        total2 = h2 + mu * mu
        if not math.isfinite(total2) or h2 <= _MIN_HORIZONTAL_FRACTION2 * total2 or total2 == 0.0:
            status[MAG_HEADING] = UNUSABLE
        else:
            d = math.atan2(mn, me) - (0.5 * math.pi - params[P_DECLINATION])
            two_pi = 2.0 * math.pi
            y = np.empty(1)
            y[0] = d - two_pi * math.floor(d / two_pi + 0.5)
            H = np.zeros((1, n))
            H[0, 6] = mu * me / h2
            H[0, 7] = mu * mn / h2
            H[0, 8] = -1.0
            R = np.empty((1, 1))
            R[0, 0] = params[P_MAG_VAR]
            status[MAG_HEADING] = _update(Pn, x, H, R, y, empty_m, False, gate1, nis, MAG_HEADING)
            if status[MAG_HEADING] == ACCEPTED:
                _feed_back(x, s, n)
    return _report(status, report, Pn, F, Qc, s, C_prev)


def _report(
    status: IntArray,
    report: FloatArray,
    P: FloatArray,
    F: FloatArray,
    Qc: FloatArray,
    s: FloatArray,
    C_prev: FloatArray,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The outcomes into ``report[0:4]`` and, after an accepted update, the corrected
    attitude into ``C_prev``; returns (P, F, Qc)."""
    for i in range(4):
        report[i] = status[i]
        if status[i] == ACCEPTED:
            _dcm(s, C_prev)
    return P, F, Qc


def covariance_series(F: FloatArray, P: FloatArray, Qc: FloatArray, out: FloatArray) -> None:
    """The (4, 144) coefficients of one epoch (``navigation._covariance_series``) into ``out``."""
    n = F.shape[0]
    A12 = np.ascontiguousarray(F[:12, :])
    B12 = np.empty((12, n))
    _matmul(A12, F, B12)
    B12 *= 0.5
    AP = np.empty((12, n))
    BP = np.empty((12, n))
    _matmul(A12, P, AP)
    _matmul(B12, P, BP)
    # X Y^T as the transpose of Y X^T: the sparse factor (rows of F) on the left, where
    # _matmul skips its zeros (the same products, summed in the same order).
    AAPt = np.empty((12, 12))
    ABPt = np.empty((12, 12))
    BBPt = np.empty((12, 12))
    _matmul(A12, AP.T, AAPt)
    _matmul(A12, BP.T, ABPt)
    _matmul(B12, BP.T, BBPt)
    for i in range(12):
        for j in range(12):
            k = 12 * i + j
            out[0, k] = AP[i, j] + AP[j, i] + Qc[i, j]
            out[1, k] = BP[i, j] + BP[j, i] + AAPt[j, i]
            out[2, k] = ABPt[j, i] + ABPt[i, j]
            out[3, k] = BBPt[j, i]


# Columns of :func:`outputs`' ``out``: position (3), body velocity (3), body rate (3), pose
# covariance (36), twist covariance (36), the accelerometer bias in effect (3).
OUT_POS, OUT_VEL_BODY, OUT_OMEGA_BODY, OUT_POSE, OUT_TWIST, OUT_ACCEL_BIAS, OUT_SIZE = (
    0,
    3,
    6,
    9,
    45,
    81,
    84,
)
# What the outputs take from a filter epoch (its record): gyro bias (3), gyro scale (3), the
# sample interval, the accelerometer bias (3); the record in the Navigator's state ends with
# the epoch's stamp.
EPOCH_SIZE = 10
REC_DT, REC_ACCEL_BIAS, REC_STAMP = 6, 7, 10


def outputs(
    samples: FloatArray,
    sel: IntArray,
    P: FloatArray,
    series: FloatArray,
    epochs: FloatArray,
    frame: FloatArray,
    out: FloatArray,
) -> None:
    """The outputs of N samples (``Navigator._outputs``) into ``out`` (N, :data:`OUT_SIZE`).

    ``samples`` (N, 14): q, v, lat, lon, h after each sample, its gyro reading (3) and the
    seconds since its epoch; ``sel`` (N,) its epoch; per epoch ``P`` (K, n, n), ``series``
    (K, 4, 144) (used where that time is positive), ``epochs`` (K, :data:`EPOCH_SIZE`): gyro
    bias (3), gyro scale (3), sample interval, accelerometer bias (3); ``frame`` (15,): white
    gyro variance (3), the ENU origin in ECEF (3), ``c_ecef_enu`` (9, row-major).
    """
    work = _output_work()
    for r in range(samples.shape[0]):
        e = sel[r]
        _output_row(
            samples[r],
            samples[r, 10:13],
            samples[r, 13],
            P[e],
            series[e],
            epochs[e],
            frame,
            out[r],
            work,
        )


def _output_work() -> FloatArray:
    """Scratch space of :func:`_output_row`."""
    return np.zeros(9 + 144 + 54 + 54)


def _output_row(
    state: FloatArray,
    gyro: FloatArray,
    tau: float,
    P: FloatArray,
    series: FloatArray,
    epoch: FloatArray,
    frame: FloatArray,
    out: FloatArray,
    work: FloatArray,
) -> None:
    """One sample's outputs (a row of :func:`outputs`): ``state`` q, v, lat, lon, h after it,
    ``gyro`` its reading, ``tau`` the seconds since its epoch, whose covariance ``P``,
    ``series`` and record (``epoch``, :data:`EPOCH_SIZE`) hold at it."""
    pose_index = (0, 1, 2, 6, 7, 8)
    gyro_white_var = frame[0:3]
    origin_ecef = frame[3:6]
    c_ecef_enu = frame[6:15].reshape((3, 3))
    C = work[0:9].reshape((3, 3))
    Po = work[9:153].reshape((12, 12))
    J = work[153:207].reshape((6, 9))
    JP = work[207:261].reshape((6, 9))
    pose = out[OUT_POSE : OUT_POSE + 36].reshape((6, 6))
    twist = out[OUT_TWIST : OUT_TWIST + 36].reshape((6, 6))
    # The covariance at the sample, P + tau S1 + tau^2 S2 + tau^3 S3 (Horner), on and above
    # the diagonal and mirrored: P and the series are symmetric.
    for i in range(12):
        for j in range(i, 12):
            value = P[i, j]
            if tau > 0.0:
                k = 12 * i + j
                g = series[3, k] * tau
                g += series[2, k]
                g *= tau
                g += series[1, k]
                g *= tau
                g += series[0, k]
                g *= tau
                value += g
            Po[i, j] = value
            Po[j, i] = value
    for i in range(6):
        for j in range(6):
            pose[i, j] = Po[pose_index[i], pose_index[j]]
    _dcm(state, C)
    ve, vn, vu = state[4], state[5], state[6]
    lat, lon, h = state[7], state[8], state[9]
    # Twist error: J = [[C_bn, -C_bn [v x], 0], [0, 0, I]] over (dv, phi, dbg); J P J^T with
    # the zeros and the identity block of J left out.
    for i in range(3):
        c0, c1, c2 = C[0, i], C[1, i], C[2, i]
        J[i, 0] = c0
        J[i, 1] = c1
        J[i, 2] = c2
        J[i, 3] = -(c1 * vu - c2 * vn)
        J[i, 4] = -(c2 * ve - c0 * vu)
        J[i, 5] = -(c0 * vn - c1 * ve)
    for i in range(3):
        for j in range(9):
            acc = 0.0
            for k in range(6):
                acc += J[i, k] * Po[3 + k, 3 + j]
            JP[i, j] = acc
            JP[3 + i, j] = Po[9 + i, 3 + j]
    for i in range(6):
        for j in range(3):
            acc = 0.0
            for k in range(6):
                acc += JP[i, k] * J[j, k]
            twist[i, j] = acc
            twist[i, 3 + j] = JP[i, 6 + j]
    for i in range(3):
        twist[3 + i, 3 + i] += gyro_white_var[i] / epoch[REC_DT]
    for i in range(6):
        for j in range(i + 1, 6):
            avg = 0.5 * (twist[i, j] + twist[j, i])
            twist[i, j] = avg
            twist[j, i] = avg
    # Body velocity, body rate relative to ENU (gyro less Earth and transport rate).
    sl, cl = math.sin(lat), math.cos(lat)
    w2 = 1.0 - _E2 * sl * sl
    rn = _A / math.sqrt(w2)
    rm = rn * (1.0 - _E2) / w2
    wi0 = -vn / (rm + h)
    wi1 = _OMEGA_E * cl + ve / (rn + h)
    wi2 = _OMEGA_E * sl + ve * (sl / cl) / (rn + h)
    for i in range(3):
        out[OUT_VEL_BODY + i] = C[0, i] * ve + C[1, i] * vn + C[2, i] * vu
        w_corr = (gyro[i] - epoch[i]) / (1.0 + epoch[3 + i])
        out[OUT_OMEGA_BODY + i] = w_corr - (C[0, i] * wi0 + C[1, i] * wi1 + C[2, i] * wi2)
    # ENU position: ECEF difference from the origin rotated into ENU.
    d0 = (rn + h) * cl * math.cos(lon) - origin_ecef[0]
    d1 = (rn + h) * cl * math.sin(lon) - origin_ecef[1]
    d2 = (rn * (1.0 - _E2) + h) * sl - origin_ecef[2]
    for j in range(3):
        out[OUT_POS + j] = d0 * c_ecef_enu[0, j] + d1 * c_ecef_enu[1, j] + d2 * c_ecef_enu[2, j]
        out[OUT_ACCEL_BIAS + j] = epoch[REC_ACCEL_BIAS + j]


def _layout(*fields: tuple[str, int]) -> tuple[dict[str, int], int]:
    """Offsets of named fields laid out one after the other, and the total size."""
    offsets: dict[str, int] = {}
    size = 0
    for name, width in fields:
        offsets[name] = size
        size += width
    return offsets, size


# The Navigator's state for :func:`navigate`, one float64 array: the strapdown's state (22,
# strapdown.mechanize), its stamp, the sensor corrections (gyro bias, accelerometer bias,
# gyro scale, accelerometer scale), the interval's sums (9) and length, the previous sample
# (stamp, gyro, accel), the last sample interval and static flag, the pending magnetometer
# reading, the attitude at the last epoch (C, 9 row-major), whether the last epoch was at
# rest, the held position, the stamp of the last magnetometer update, the gravity cache
# (lat, h, g), the last epoch's record (gyro bias, gyro scale, sample interval, accelerometer
# bias, stamp),
# whether its covariance series is computed, the sample where the kernel stopped; then
# what stays fixed over the call (the configuration).
_NS, NS_SIZE = _layout(
    ("s", 22),
    ("stamp", 1),
    ("corr", 12),
    ("acc", 9),
    ("acc_dt", 1),
    ("prev", 7),
    ("have_prev", 1),
    ("last_dt", 1),
    ("last_static", 1),
    ("pending", 3),
    ("has_pending", 1),
    ("c_prev", 9),
    ("was_static", 1),
    ("hold", 3),
    ("has_hold", 1),
    ("last_mag", 1),
    ("g_cache", 3),
    ("rec", REC_STAMP + 1),
    ("series_ok", 1),
    ("stop", 1),
    ("start", 1),
    ("max_gap", 1),
    ("rest_period", 1),
    ("moving_period", 1),
    ("mag_period", 1),
    ("period", 1),
    ("use_mag", 1),
    ("hold_height", 1),
    ("zaru", 1),
    ("zupt", 1),
    ("position_hold", 1),
)
NS_S, NS_STAMP, NS_CORR, NS_ACC, NS_ACC_DT = (
    _NS[k] for k in ("s", "stamp", "corr", "acc", "acc_dt")
)
NS_PREV, NS_HAVE_PREV, NS_LAST_DT, NS_LAST_STATIC = (
    _NS[k] for k in ("prev", "have_prev", "last_dt", "last_static")
)
NS_PENDING, NS_HAS_PENDING, NS_C_PREV, NS_WAS_STATIC = (
    _NS[k] for k in ("pending", "has_pending", "c_prev", "was_static")
)
NS_HOLD, NS_HAS_HOLD, NS_LAST_MAG, NS_G_CACHE, NS_REC = (
    _NS[k] for k in ("hold", "has_hold", "last_mag", "g_cache", "rec")
)
NS_SERIES_OK, NS_STOP, NS_START, NS_MAX_GAP = (
    _NS[k] for k in ("series_ok", "stop", "start", "max_gap")
)
NS_REST_PERIOD, NS_MOVING_PERIOD, NS_MAG_PERIOD, NS_PERIOD = (
    _NS[k] for k in ("rest_period", "moving_period", "mag_period", "period")
)
NS_USE_MAG, NS_HOLD_HEIGHT, NS_ZARU, NS_ZUPT, NS_POSITION_HOLD = (
    _NS[k] for k in ("use_mag", "hold_height", "zaru", "zupt", "position_hold")
)
# :func:`navigate`'s counters (int64): NavStats' (samples, before_start, non_monotonic,
# non_finite, gaps, filter_steps, mag_unusable), accepted and rejected updates per
# measurement, the accepted updates of the last epoch, and after a failed update its
# measurement and outcome.
C_SAMPLES, C_BEFORE_START, C_NON_MONOTONIC, C_NON_FINITE, C_GAPS = range(5)
C_FILTER_STEPS, C_MAG_UNUSABLE, C_ACCEPTED, C_REJECTED = 5, 6, 7, 11
C_LAST_ACCEPTED, C_ERROR_MEASUREMENT, C_ERROR_OUTCOME, COUNTS_SIZE = 15, 16, 17, 18
# :func:`navigate`'s status: all samples taken; stopped before sample ``ns[NS_STOP]`` (a
# gap longer than the compiled prediction covers: the caller goes on from there); an
# update failed (counts say which and how).
DONE, STOPPED, FAILED = range(3)
# The longest filter step the compiled prediction takes (order-3 series).
MAX_COMPILED_STEP_S = 1.0
# Columns of :func:`navigate`'s input rows: stamp, gyro (3), accel (3), magnetometer (3),
# static flag (1.0 at rest).
IN_T, IN_GYRO, IN_ACCEL, IN_MAG, IN_STATIC, IN_SIZE = 0, 1, 4, 7, 10, 11


def _gravity(ns: FloatArray, lat: float, h: float) -> float:
    """``Navigator._gravity``: normal gravity, recomputed only when the position moved."""
    c = NS_G_CACHE
    if not (abs(lat - ns[c]) < 1e-6 and abs(h - ns[c + 1]) < 1e-2):
        ns[c] = lat
        ns[c + 1] = h
        ns[c + 2] = earth_gravity_at(lat, h)
    return float(ns[c + 2])


def _epoch(
    T: float,
    static: bool,
    with_mag: bool,
    stamp: float,
    ns: FloatArray,
    s: FloatArray,
    acc: FloatArray,
    P: FloatArray,
    qc_const: FloatArray,
    params: FloatArray,
    base_flags: IntArray,
    C_prev: FloatArray,
    counts: IntArray,
) -> tuple[bool, FloatArray, FloatArray, FloatArray]:
    """``Navigator._compiled_epoch`` on :func:`navigate`'s state: the parameters of
    :func:`filter_epoch`, the interval's bookkeeping, the epoch, the corrections taken
    into the strapdown state ``s`` and the epoch's record; ``acc`` the interval's sums (zeroed
    here). Returns (ok, P, F, Qc)."""
    T_acc = ns[NS_ACC_DT]
    lat, lon, h = s[7], s[8], s[9]
    params[P_T] = T
    params[P_T_ACC] = T_acc
    for i in range(9):
        params[P_ACC + i] = acc[i]
    if static:
        params[P_GRAVITY] = _gravity(ns, lat, h)
    elif not T_acc > 0.0:
        for i in range(3):
            params[P_SF_ENU + i] = s[19 + i]
    flags = base_flags.copy()
    flags[F_STATIC] = 1 if static else 0
    # Navigator._close_interval
    counts[C_FILTER_STEPS] += 1
    ns[NS_ACC_DT] = 0.0
    acc[:] = 0.0
    if static and ns[NS_WAS_STATIC] == 0.0:
        ns[NS_HOLD] = lat
        ns[NS_HOLD + 1] = lon
        ns[NS_HOLD + 2] = h
        ns[NS_HAS_HOLD] = 1.0
    ns[NS_WAS_STATIC] = 1.0 if static else 0.0
    if (
        with_mag
        and ns[NS_HAS_PENDING] != 0.0
        and stamp - ns[NS_LAST_MAG] >= ns[NS_MAG_PERIOD] - 1e-9
    ):
        ns[NS_LAST_MAG] = stamp
        ns[NS_HAS_PENDING] = 0.0
        flags[F_MAG] = 1
        for i in range(3):
            params[P_MAG + i] = ns[NS_PENDING + i]
    if static:
        if ns[NS_ZARU] != 0.0 and T_acc > 0.0:
            flags[F_ZARU] = 1
            flags[F_ZARU_CROSS] = 1 if T_acc == T else 0
        flags[F_ZUPT] = 1 if ns[NS_ZUPT] != 0.0 else 0
        if ns[NS_POSITION_HOLD] != 0.0 and ns[NS_HAS_HOLD] != 0.0:
            flags[F_HOLD] = 1
            for i in range(3):
                params[P_HOLD_LLA + i] = ns[NS_HOLD + i]
    fs = np.empty(STATE_SIZE)
    for i in range(10):
        fs[i] = s[i]
    for i in range(12):
        fs[10 + i] = ns[NS_CORR + i]
    report = np.empty(8)
    Pn, F, Qc = filter_epoch(P, qc_const, fs, C_prev, params, flags, report)
    accepted = 0
    for i in range(4):
        outcome = int(report[i])
        if outcome == UNUSABLE:
            counts[C_MAG_UNUSABLE] += 1
        elif outcome == ACCEPTED:
            counts[C_ACCEPTED + i] += 1
            accepted += 1
        elif outcome == REJECTED:
            counts[C_REJECTED + i] += 1
        elif outcome != SKIPPED:
            counts[C_ERROR_MEASUREMENT] = i
            counts[C_ERROR_OUTCOME] = outcome
            return False, Pn, F, Qc
    counts[C_LAST_ACCEPTED] = accepted
    if accepted:
        # Navigator._take_corrections (Strapdown.set_filter_state normalises q).
        w, x, y, z = fs[0], fs[1], fs[2], fs[3]
        norm = math.sqrt(w * w + x * x + y * y + z * z)
        for i in range(4):
            s[i] = fs[i] / norm
        for i in range(4, 10):
            s[i] = fs[i]
        for i in range(12):
            ns[NS_CORR + i] = fs[10 + i]
    # Navigator._record
    rec = NS_REC
    for i in range(3):
        ns[rec + i] = ns[NS_CORR + i]
        ns[rec + 3 + i] = ns[NS_CORR + 6 + i]
        ns[rec + REC_ACCEL_BIAS + i] = ns[NS_CORR + 3 + i]
    ns[rec + REC_DT] = ns[NS_LAST_DT] if ns[NS_LAST_DT] > 0.0 else ns[NS_PERIOD]
    ns[rec + REC_STAMP] = stamp
    ns[NS_SERIES_OK] = 0.0
    return True, Pn, F, Qc


def _corrections(ns: FloatArray, corr: FloatArray) -> None:
    """The strapdown's corrections (biases, 1 + scale factors) from the state."""
    for i in range(6):
        corr[i] = ns[NS_CORR + i]
    for i in range(6, 12):
        corr[i] = 1.0 + ns[NS_CORR + i]


def navigate(
    inp: FloatArray,
    ns: FloatArray,
    P: FloatArray,
    record: tuple[FloatArray, FloatArray, FloatArray],
    series: FloatArray,
    qc_const: FloatArray,
    params: FloatArray,
    base_flags: IntArray,
    frame: FloatArray,
    counts: IntArray,
) -> tuple[
    int, FloatArray, tuple[FloatArray, FloatArray, FloatArray], FloatArray, FloatArray, IntArray
]:
    """``Navigator.process`` in one compiled call: strapdown, filter epochs and outputs.

    ``inp`` (N, :data:`IN_SIZE`) the samples (NaN magnetometer rows: none); ``ns``
    (:data:`NS_SIZE`) the Navigator's state, updated in place; ``P`` its covariance;
    ``record`` (P, F, Qc) of the last epoch and ``series`` (4, 144) its covariance series
    (valid where ``ns[NS_SERIES_OK]``); ``qc_const``, ``params``, ``base_flags`` as for
    :func:`filter_epoch`, ``frame`` as for :func:`outputs`; ``counts``
    (:data:`COUNTS_SIZE`) accumulated.

    Returns (status, P, record, series, out, index): ``out`` (M, 10 + :data:`OUT_SIZE`)
    holds each accepted sample's q, v, lat, lon, h, then its :func:`outputs` row, and
    ``index`` (M,) its row in ``inp``. The samples run as in ``Navigator.process``: the
    same increments reach the strapdown in the same runs, so the numbers are those of the
    Navigator's compiled epochs.
    """
    n_in = inp.shape[0]
    out = np.empty((n_in, 10 + OUT_SIZE))
    index = np.empty(n_in, dtype=np.int64)
    run = np.empty(7 * n_in + 7)
    states = np.empty(10 * n_in + 10)
    s = ns[NS_S : NS_S + 22].copy()
    acc = ns[NS_ACC : NS_ACC + 9].copy()
    C_prev = ns[NS_C_PREV : NS_C_PREV + 9].copy().reshape((3, 3))
    corr = np.empty(12)
    _corrections(ns, corr)
    work = _output_work()
    rec_P, rec_F, rec_Qc = record
    hold_height = ns[NS_HOLD_HEIGHT] != 0.0
    use_mag = ns[NS_USE_MAG] != 0.0
    start = ns[NS_START]
    max_gap = ns[NS_MAX_GAP]
    status = DONE
    slot = 0  # outputs so far
    run_len = 0  # samples in the run not yet integrated (the last run_len slots)
    emitted = 0  # outputs written (the slots before the run)
    for k in range(n_in):
        tk = inp[k, IN_T]
        finite = math.isfinite(tk)
        for c in range(1, 7):
            finite = finite and math.isfinite(inp[k, c])
        if not finite:
            counts[C_NON_FINITE] += 1
            continue
        if tk < start:
            counts[C_BEFORE_START] += 1
            continue
        epoch_here = False
        if ns[NS_HAVE_PREV] != 0.0:
            dt = tk - ns[NS_PREV]
            if not dt > 0.0:
                counts[C_NON_MONOTONIC] += 1
                continue
            gap = dt > max_gap
            if gap and ns[NS_ACC_DT] + dt > MAX_COMPILED_STEP_S:
                status = STOPPED
                ns[NS_STOP] = k
                break
            if gap or (
                (inp[k, IN_STATIC] != 0.0) != (ns[NS_LAST_STATIC] != 0.0) and ns[NS_ACC_DT] > 0.0
            ):
                # The run so far is integrated and output before the epoch: a gap (not
                # integrated: the state is held, the covariance grows over it), or a change
                # between rest and motion (a filter interval never mixes them).
                if run_len:
                    sd_mechanize(s, run, 0, run_len, states, slot - run_len, hold_height, corr, acc)
                    run_len = 0
                emitted = _emit(
                    emitted,
                    slot,
                    inp,
                    index,
                    states,
                    rec_P,
                    series,
                    ns,
                    rec_F,
                    rec_Qc,
                    frame,
                    out,
                    work,
                )
                if gap:
                    counts[C_GAPS] += 1
                    # Over the gap, as moving, without the magnetometer, ending at this sample.
                    T, at_rest, with_mag, stamp = ns[NS_ACC_DT] + dt, False, False, tk
                else:
                    # The interval so far, ending at the previous sample.
                    T, at_rest, with_mag, stamp = (
                        ns[NS_ACC_DT],
                        ns[NS_LAST_STATIC] != 0.0,
                        True,
                        ns[NS_PREV],
                    )
                ok, P, F, Qc = _epoch(
                    T,
                    at_rest,
                    with_mag,
                    stamp,
                    ns,
                    s,
                    acc,
                    P,
                    qc_const,
                    params,
                    base_flags,
                    C_prev,
                    counts,
                )
                rec_P, rec_F, rec_Qc = P, F, Qc
                _corrections(ns, corr)
                if not ok:
                    status = FAILED
                    break
            if gap:
                ns[NS_STAMP] = tk
                for i in range(10):
                    states[10 * slot + i] = s[i]
            else:
                is_static = inp[k, IN_STATIC] != 0.0
                ns[NS_LAST_STATIC] = 1.0 if is_static else 0.0
                h = 0.5 * dt
                j = 7 * run_len
                for i in range(3):
                    run[j + i] = (ns[NS_PREV + 1 + i] + inp[k, IN_GYRO + i]) * h
                    run[j + 3 + i] = (ns[NS_PREV + 4 + i] + inp[k, IN_ACCEL + i]) * h
                run[j + 6] = dt
                run_len += 1
                ns[NS_LAST_DT] = dt
                ns[NS_ACC_DT] += dt
                ns[NS_STAMP] += dt
                if use_mag:
                    mag_ok = True
                    for c in range(IN_MAG, IN_MAG + 3):
                        mag_ok = mag_ok and math.isfinite(inp[k, c])
                    if mag_ok:
                        for i in range(3):
                            ns[NS_PENDING + i] = inp[k, IN_MAG + i]
                        ns[NS_HAS_PENDING] = 1.0
                period = ns[NS_REST_PERIOD] if is_static else ns[NS_MOVING_PERIOD]
                epoch_here = ns[NS_ACC_DT] + 0.5 * dt >= period
        else:
            ns[NS_HAVE_PREV] = 1.0
            ns[NS_STAMP] = tk
            for i in range(10):
                states[10 * slot + i] = s[i]
        ns[NS_PREV] = tk
        for i in range(3):
            ns[NS_PREV + 1 + i] = inp[k, IN_GYRO + i]
            ns[NS_PREV + 4 + i] = inp[k, IN_ACCEL + i]
        index[slot] = k
        slot += 1
        if epoch_here:
            sd_mechanize(s, run, 0, run_len, states, slot - run_len, hold_height, corr, acc)
            run_len = 0
            # The samples before this one hold the last epoch's covariance; this one gets
            # the new epoch's, and its state after the epoch's feedback.
            emitted = _emit(
                emitted,
                slot - 1,
                inp,
                index,
                states,
                rec_P,
                series,
                ns,
                rec_F,
                rec_Qc,
                frame,
                out,
                work,
            )
            ok, P, F, Qc = _epoch(
                ns[NS_ACC_DT],
                inp[k, IN_STATIC] != 0.0,
                True,
                tk,
                ns,
                s,
                acc,
                P,
                qc_const,
                params,
                base_flags,
                C_prev,
                counts,
            )
            rec_P, rec_F, rec_Qc = P, F, Qc
            _corrections(ns, corr)
            if not ok:
                status = FAILED
                break
            for i in range(10):
                states[10 * (slot - 1) + i] = s[i]
        if run_len == 0:
            emitted = _emit(
                emitted,
                slot,
                inp,
                index,
                states,
                rec_P,
                series,
                ns,
                rec_F,
                rec_Qc,
                frame,
                out,
                work,
            )
    if run_len:
        sd_mechanize(s, run, 0, run_len, states, slot - run_len, hold_height, corr, acc)
    emitted = _emit(
        emitted, slot, inp, index, states, rec_P, series, ns, rec_F, rec_Qc, frame, out, work
    )
    counts[C_SAMPLES] += slot
    for i in range(22):
        ns[NS_S + i] = s[i]
    for i in range(9):
        ns[NS_ACC + i] = acc[i]
    for i in range(3):
        for j in range(3):
            ns[NS_C_PREV + 3 * i + j] = C_prev[i, j]
    return status, P, (rec_P, rec_F, rec_Qc), series, out[:slot], index[:slot]


def _emit(
    first: int,
    last: int,
    inp: FloatArray,
    index: IntArray,
    states: FloatArray,
    rec_P: FloatArray,
    series: FloatArray,
    ns: FloatArray,
    rec_F: FloatArray,
    rec_Qc: FloatArray,
    frame: FloatArray,
    out: FloatArray,
    work: FloatArray,
) -> int:
    """Outputs ``first ... last - 1`` of :func:`navigate` (their states and
    :func:`_output_row`) with the last epoch's record, whose covariance series is computed at
    its first later sample; returns ``last``."""
    for r in range(first, last):
        k = index[r]
        tau = inp[k, IN_T] - ns[NS_REC + REC_STAMP]
        if tau > 0.0 and ns[NS_SERIES_OK] == 0.0:
            covariance_series(rec_F, rec_P, rec_Qc, series)
            ns[NS_SERIES_OK] = 1.0
        row = out[r]
        for i in range(10):
            row[i] = states[10 * r + i]
        _output_row(
            row[0:10],
            inp[k, IN_GYRO : IN_GYRO + 3],
            tau,
            rec_P,
            series,
            ns[NS_REC : NS_REC + EPOCH_SIZE],
            frame,
            row[10:],
            work,
        )
    return last


def glrt_windows(gyro: FloatArray, accel: FloatArray, config: FloatArray, out: FloatArray) -> None:
    """The GLRT statistic of the windows of ``gyro``, ``accel`` (M, 3) into ``out``.

    ``static_detector.glrt_statistic`` with the same order of operations (window sums
    added oldest first): the same numbers. ``config``: window length, gyro bias (3), gyro
    bias tolerance, gravity, gravity tolerance, gyro and accelerometer variances.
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


class Kernels:
    """The compiled kernels: numba's JIT dispatchers, or the functions of the module built
    ahead of time (:mod:`inalign_core.aot`), each behind its argument check."""

    def __init__(
        self,
        filter_epoch: Callable[..., Any],
        covariance_series: Callable[..., Any],
        outputs: Callable[..., Any],
        navigate: Callable[..., Any],
        glrt_windows: Callable[..., Any],
    ) -> None:
        self.filter_epoch = filter_epoch
        self.covariance_series = covariance_series
        self.outputs = outputs
        self.navigate = navigate
        self.glrt_windows = glrt_windows


_JIT: list[Kernels] = []


def jit_kernels() -> Kernels:
    """numba's JIT of the kernels (compiled, or loaded from its cache, at first call).

    Raises RuntimeError without numba.
    """
    if not _JIT:
        numba = strapdown.numba_module()
        if numba is None:
            raise RuntimeError("numba is not installed (or INALIGN_NO_NUMBA is set)")

        def jit(func: Callable[..., Any]) -> Any:
            return strapdown.jit(numba, func)

        # The helpers become compiled functions in this module's namespace before the
        # kernels that call them are compiled (numba resolves globals at compile time).
        g = globals()
        g["em_f_entries"] = jit(em.f_entries)
        g["ekf_rotate_by_phi"] = jit(ekf.rotate_by_phi)
        g["earth_gravity_at"] = jit(earth.gravity_at)
        g["sd_mechanize"] = strapdown.jit_mechanize()
        for name in (
            "_system",
            "_dcm",
            "_matmul",
            "_predict",
            "_update",
            "_feed_back",
            "_report",
            "_output_work",
            "_output_row",
            "_gravity",
            "_corrections",
            "_emit",
        ):
            g[name] = jit(g[name])
        g["filter_epoch"] = jit(filter_epoch)
        g["covariance_series"] = jit(covariance_series)
        g["_epoch"] = jit(_epoch)
        _JIT.append(
            Kernels(
                g["filter_epoch"],
                g["covariance_series"],
                jit(outputs),
                jit(navigate),
                jit(glrt_windows),
            )
        )
    return _JIT[0]


_LOADED: list[Kernels | None] = []


def warm_up() -> bool:
    """Compile the kernels and the strapdown's now (or load them from numba's cache).

    Otherwise each is compiled at its first call: seconds the first time, a few tenths of
    a second from the cache, which a node would spend inside its first callbacks. With the
    module built ahead of time nothing is compiled (a millisecond). Returns False without
    compiled kernels.
    """
    kernels = load()
    mechanize = strapdown.compiled_kernel()
    if kernels is None or mechanize is None:
        return False
    exercise(kernels, mechanize)
    return True


def exercise(kernels: Kernels, mechanize: Callable[..., Any]) -> dict[str, tuple[Any, ...]]:
    """One call of each kernel, with the argument types the Navigator and detector use;
    returns each one's arguments."""
    calls: dict[str, tuple[Any, ...]] = {}

    def call(name: str, *args: Any) -> Any:
        calls[name] = args
        function = mechanize if name == "mechanize" else getattr(kernels, name)
        return function(*args)

    n = 15
    eye = np.eye(n)
    s = np.zeros(STATE_SIZE)
    s[0] = 1.0
    params = np.zeros(PARAMS_SIZE)
    params[P_T] = params[P_T_ACC] = 0.01
    params[P_GRAVITY] = 9.8
    params[P_ZUPT_VAR] = params[P_HOLD_VAR] = params[P_MAG_VAR] = 1.0
    params[P_GYRO_WHITE_VAR : P_GYRO_WHITE_VAR + 3] = 1.0
    params[P_GATES : P_GATES + 4] = 100.0
    params[P_MAG] = 1.0
    flags = np.ones(FLAGS_SIZE, dtype=np.int64)
    flags[F_SCALE] = 0
    P, _, _ = call("filter_epoch", eye, 0.0 * eye, s, np.eye(3), params, flags, np.empty(8))
    series = np.zeros((1, 4, 144))
    call("covariance_series", np.zeros((n, n)), P, eye, series[0])
    samples = np.zeros((1, 14))
    samples[0, 0] = 1.0
    epochs = np.ones((1, EPOCH_SIZE))
    call(
        "outputs",
        samples,
        np.zeros(1, dtype=np.int64),
        P[None].copy(),
        series,
        epochs,
        np.zeros(15),
        np.empty((1, OUT_SIZE)),
    )
    ns = np.zeros(NS_SIZE)
    ns[NS_S] = 1.0
    ns[NS_MAX_GAP] = ns[NS_REST_PERIOD] = ns[NS_MOVING_PERIOD] = ns[NS_PERIOD] = 0.01
    ns[NS_REC + REC_DT] = 0.01
    inp = np.zeros((2, IN_SIZE))
    inp[1, IN_T] = 0.01
    call(
        "navigate",
        inp,
        ns,
        P,
        (P, eye, eye),
        np.empty((4, 144)),
        eye,
        params,
        flags,
        np.zeros(15),
        np.zeros(COUNTS_SIZE, dtype=np.int64),
    )
    config = np.array([2.0, 0.0, 0.0, 0.0, 0.0, 9.8, 0.0, 1.0, 1.0])
    call("glrt_windows", np.zeros((2, 3)), np.zeros((2, 3)), config, np.empty(1))
    state = np.zeros(22)
    state[0] = 1.0
    corr = np.array([0.0] * 6 + [1.0] * 6)
    call("mechanize", state, np.zeros(7), 0, 0, np.empty(0), 0, False, corr, np.zeros(9))
    return calls


def _jit_kernel(name: str) -> Callable[[], Callable[..., Any]]:
    def kernel() -> Callable[..., Any]:
        function: Callable[..., Any] = getattr(jit_kernels(), name)
        return function

    return kernel


def load() -> Kernels | None:
    """The compiled kernels: the module built ahead of time where it is there for these
    sources (:mod:`inalign_core.aot`), else numba's JIT; None without numba (or with
    ``INALIGN_NO_NUMBA=1``)."""
    if not _LOADED:
        names = ("filter_epoch", "covariance_series", "outputs", "navigate", "glrt_windows")
        built = [aot.checked(name, _jit_kernel(name)) for name in names]
        if all(f is not None for f in built):
            _LOADED.append(Kernels(*built))  # type: ignore[arg-type]
        else:
            _LOADED.append(None if strapdown.numba_module() is None else jit_kernels())
    return _LOADED[0]
