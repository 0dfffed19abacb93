"""Error-state EKF: covariance prediction, gated Joseph-form update, closed-loop feedback.

The filter holds the error state ``x`` of :mod:`inalign_core.error_model` and its
covariance ``P``. After every accepted update the caller feeds the estimate back into the
mechanization with :func:`feed_back` and zeroes ``x`` (:meth:`ErrorStateEkf.reset_state`),
so the linearisation point is always the corrected solution (a closed-loop, "feedback"
EKF as in KF-GINS and PSINS ``kffeedback`` with full feedback). The covariance is not
transformed at the reset: for the phi-angle attitude error the reset Jacobian is the
identity to first order.

Each measurement is gated with its normalised innovation squared (NIS)
``y^T S^-1 y`` against the chi-square quantile of its dimension (Bar-Shalom, Li &
Kirubarajan, "Estimation with Applications to Tracking and Navigation", §5.4), and the
covariance update uses the Joseph form ``(I - K H) P (I - K H)^T + K R K^T``, which keeps
``P`` symmetric positive semi-definite for any gain. A measurement may carry the
cross-covariance ``M = E[w v^T]`` of its noise with the process noise of the prediction just
made (D. Simon, "Optimal State Estimation", 2006, §7.1); the gain is then
``(P H^T + M) S^-1`` with ``S = H P H^T + H M + M^T H^T + R``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from inalign_core import chi2, earth
from inalign_core.aiding import Measurement
from inalign_core.error_model import (
    ACCEL_BIAS,
    ACCEL_SCALE,
    ATT,
    GYRO_BIAS,
    GYRO_SCALE,
    N_BASE,
    N_WITH_SCALE,
    POS,
    VEL,
)
from inalign_core.types import FloatArray


class EkfError(ValueError):
    """Invalid covariance, matrix shapes or measurement given to the filter."""


@dataclass(frozen=True)
class UpdateResult:
    """Outcome of one measurement update.

    Attributes
    ----------
    name : the measurement's name
    accepted : False when the chi-square gate rejected it (the filter is then unchanged)
    nis : normalised innovation squared ``y^T S^-1 y``
    threshold : gate threshold for this dimension (``inf`` when not gated)
    """

    name: str
    accepted: bool
    nis: float
    threshold: float


@dataclass
class CorrectedState:
    """The quantities the filter's estimate is fed back into (mutated in place).

    Attributes
    ----------
    q_enu_flu : (4,) attitude, scalar first
    v_enu_m_s : (3,) velocity, m/s
    lat_rad, lon_rad : geodetic position, rad
    h_m : ellipsoidal height, m
    gyro_bias_rad_s : (3,) estimated gyro bias (FLU), subtracted from readings
    accel_bias_m_s2 : (3,) estimated accelerometer bias (FLU)
    gyro_scale : (3,) estimated gyro scale-factor error (readings divided by 1 + s)
    accel_scale : (3,) estimated accelerometer scale-factor error
    """

    q_enu_flu: FloatArray
    v_enu_m_s: FloatArray
    lat_rad: float
    lon_rad: float
    h_m: float
    gyro_bias_rad_s: FloatArray
    accel_bias_m_s2: FloatArray
    gyro_scale: FloatArray = field(default_factory=lambda: np.zeros(3))
    accel_scale: FloatArray = field(default_factory=lambda: np.zeros(3))


def correct_attitude(q_enu_flu: FloatArray, phi_rad: FloatArray) -> FloatArray:
    """Remove an estimated phi-angle error: ``q <- rotvec_to_quat(phi) ⊗ q`` (PSINS ``qdelphi``).

    With ``C_nb_true = (I + [phi x]) C_nb_computed``, rotating the computed attitude by
    ``+phi`` in the navigation frame gives the true one. Written on scalars (it runs after
    every update); equal to ``quat_normalize(quat_multiply(rotvec_to_quat(phi), q))``.

    Parameters
    ----------
    q_enu_flu : (4,) computed attitude
    phi_rad : (3,) estimated phi angle, rad

    Returns
    -------
    (4,) corrected, normalised attitude
    """
    px, py, pz = np.asarray(phi_rad, dtype=np.float64).tolist()
    w, x, y, z = np.asarray(q_enu_flu, dtype=np.float64).tolist()
    return np.array(rotate_by_phi(w, x, y, z, px, py, pz))


def rotate_by_phi(
    w: float, x: float, y: float, z: float, px: float, py: float, pz: float
) -> tuple[float, float, float, float]:
    """:func:`correct_attitude` on scalars, in the subset numba compiles (the compiled filter
    epoch of :mod:`inalign_core.filter_kernels` feeds back with it too)."""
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


def feed_back(x: FloatArray, state: CorrectedState) -> None:
    """Apply an error-state estimate to the mechanization and sensor corrections, in place.

    Position and velocity errors (``computed - true``) are subtracted; the attitude is
    corrected by :func:`correct_attitude`; residual biases and scale factors (``true -
    estimated``) are added to the estimates. The position error in ENU metres is converted
    with the radii of curvature at the current latitude.

    Parameters
    ----------
    x : (15,) or (21,) error state
    state : CorrectedState, modified in place
    """
    n = x.shape[0]
    if n not in (N_BASE, N_WITH_SCALE):
        raise EkfError(f"error state must have 15 or 21 entries, got {n}")
    de, dn, du = x[POS].tolist()
    sl = math.sin(state.lat_rad)
    w2 = 1.0 - earth.E2 * sl * sl
    rn = earth.A / math.sqrt(w2)
    rm = rn * (1.0 - earth.E2) / w2
    lat = state.lat_rad
    state.lat_rad = lat - dn / (rm + state.h_m)
    state.lon_rad -= de / ((rn + state.h_m) * math.cos(lat))
    state.h_m -= du
    state.v_enu_m_s = state.v_enu_m_s - x[VEL]
    state.q_enu_flu = correct_attitude(state.q_enu_flu, x[ATT])
    state.gyro_bias_rad_s = state.gyro_bias_rad_s + x[GYRO_BIAS]
    state.accel_bias_m_s2 = state.accel_bias_m_s2 + x[ACCEL_BIAS]
    if n == N_WITH_SCALE:
        state.gyro_scale = state.gyro_scale + x[GYRO_SCALE]
        state.accel_scale = state.accel_scale + x[ACCEL_SCALE]


def _chi2_ppf(probability: float, dof: int) -> float:
    """Chi-square quantile (:func:`inalign_core.chi2.chi2_ppf`)."""
    return chi2.chi2_ppf(probability, dof)


def _spd_inverse(S: FloatArray, name: str) -> FloatArray:
    """Inverse of a small symmetric positive definite matrix (closed form up to 3x3)."""
    m = S.shape[0]
    if m == 1:
        s = float(S[0, 0])
        if not s > 0.0:
            raise EkfError(f"measurement {name!r}: innovation variance {s} is not positive")
        return np.array([[1.0 / s]])
    if m == 3:
        rows: list[list[float]] = S.tolist()
        (a, b, c), (_, d, e), (_, _, f) = rows
        c00 = d * f - e * e
        c01 = c * e - b * f
        c02 = b * e - c * d
        det = a * c00 + b * c01 + c * c02
        # Sylvester's criterion: leading minors a, a d - b^2 and det all positive.
        if not (a > 0.0 and a * d - b * b > 0.0 and det > 0.0):
            raise EkfError(f"measurement {name!r}: innovation covariance is not positive definite")
        c11 = a * f - c * c
        c12 = b * c - a * e
        c22 = a * d - b * b
        inv_det = 1.0 / det
        return np.array([[c00, c01, c02], [c01, c11, c12], [c02, c12, c22]]) * inv_det
    try:
        L = np.linalg.cholesky(S)
    except np.linalg.LinAlgError:
        raise EkfError(
            f"measurement {name!r}: innovation covariance is not positive definite"
        ) from None
    import scipy.linalg  # here: it takes a tenth of a second to import

    L_inv = scipy.linalg.solve_triangular(L, np.eye(m), lower=True, check_finite=False)
    return np.asarray(np.dot(L_inv.T, L_inv), dtype=np.float64)


class ErrorStateEkf:
    """Closed-loop error-state Kalman filter.

    Parameters
    ----------
    P0 : (n, n) initial covariance, symmetric positive definite
    gate_probability : probability of the chi-square gate (a correct measurement is
        rejected with probability ``1 - gate_probability``)

    Attributes
    ----------
    x : (n,) error state (zero after every :meth:`reset_state`)
    P : (n, n) covariance
    accepted, rejected : per-measurement-name counters of gated updates
    """

    def __init__(self, P0: FloatArray, *, gate_probability: float = 0.9999) -> None:
        P = np.array(P0, dtype=np.float64)
        if P.ndim != 2 or P.shape[0] != P.shape[1]:
            raise EkfError(f"P0 must be a square matrix, got shape {P.shape}")
        if not np.all(np.isfinite(P)):
            raise EkfError("P0 contains NaN or Inf")
        if not np.allclose(P, P.T, rtol=1e-12, atol=0.0):
            raise EkfError("P0 is not symmetric")
        try:
            np.linalg.cholesky(P)
        except np.linalg.LinAlgError:
            raise EkfError("P0 is not positive definite") from None
        if not 0.0 < gate_probability < 1.0:
            raise EkfError(f"gate_probability must be in (0, 1), got {gate_probability}")
        self.n_states = P.shape[0]
        self.P: FloatArray = 0.5 * (P + P.T)
        self.x: FloatArray = np.zeros(self.n_states)
        self.gate_probability = gate_probability
        self._thresholds = {m: _chi2_ppf(gate_probability, m) for m in range(1, 7)}
        self._eye = np.eye(self.n_states)
        self.accepted: dict[str, int] = {}
        self.rejected: dict[str, int] = {}
        self._updates_since_predict = 0

    def gate_threshold(self, dim: int) -> float:
        """Chi-square quantile for a measurement of dimension ``dim``."""
        if dim not in self._thresholds:
            self._thresholds[dim] = _chi2_ppf(self.gate_probability, dim)
        return self._thresholds[dim]

    def predict(self, Phi: FloatArray, Qd: FloatArray) -> None:
        """``x <- Phi x``, ``P <- Phi P Phi^T + Qd`` (then symmetrised).

        Parameters
        ----------
        Phi : (n, n) transition matrix over the step
        Qd : (n, n) discrete process noise over the step
        """
        P = np.dot(np.dot(Phi, self.P), Phi.T)
        P += Qd
        P += P.T
        P *= 0.5
        self.P = P
        self._updates_since_predict = 0
        if self.x.any():
            self.x = np.dot(Phi, self.x)

    def update(self, meas: Measurement, *, gate: bool = True) -> UpdateResult:
        """Gated Joseph-form measurement update.

        Parameters
        ----------
        meas : Measurement with innovation (m,), H (m, n), R (m, m)
        gate : apply the chi-square gate

        Returns
        -------
        UpdateResult; when rejected, ``x`` and ``P`` are left unchanged

        Raises
        ------
        EkfError
            On mismatched shapes, a non-finite innovation or an innovation covariance
            that is not positive definite.
        """
        H = meas.H
        R = meas.R
        m = meas.innovation.shape[0]
        if H.shape != (m, self.n_states) or R.shape != (m, m):
            raise EkfError(
                f"measurement {meas.name!r}: H {H.shape} / R {R.shape} do not match "
                f"innovation ({m},) and {self.n_states} states"
            )
        y = meas.innovation - np.dot(H, self.x) if self.x.any() else meas.innovation
        if not np.isfinite(y).all():
            raise EkfError(f"measurement {meas.name!r}: innovation is not finite")
        M = meas.cross_covariance
        if M is not None:
            if M.shape != (self.n_states, m):
                raise EkfError(
                    f"measurement {meas.name!r}: cross_covariance {M.shape} does not match "
                    f"({self.n_states}, {m})"
                )
            if self._updates_since_predict:
                raise EkfError(
                    f"measurement {meas.name!r}: a cross-covariance with the process noise "
                    "is only valid as the first update after a predict"
                )
        PHt = np.dot(self.P, H.T)
        S = np.dot(H, PHt)
        S += R
        if M is not None:
            # Correlated process and measurement noise (D. Simon, "Optimal State
            # Estimation", 2006, §7.1): S gains H M + M^T H^T and the gain P H^T + M.
            HM = np.dot(H, M)
            S += HM + HM.T
            PHt = PHt + M
        S_inv = _spd_inverse(S, meas.name)
        S_inv_y = np.dot(S_inv, y)
        nis = float(np.dot(y, S_inv_y))
        threshold = self.gate_threshold(m) if gate else math.inf
        if not nis <= threshold:
            self.rejected[meas.name] = self.rejected.get(meas.name, 0) + 1
            return UpdateResult(meas.name, False, nis, threshold)
        K = np.dot(PHt, S_inv)
        self.x = self.x + np.dot(PHt, S_inv_y)
        IKH = self._eye - np.dot(K, H)
        P = np.dot(np.dot(IKH, self.P), IKH.T)
        P += np.dot(np.dot(K, R), K.T)
        if M is not None:
            # Joseph form with E[e v^T] = M: - (I-KH) M K^T - K M^T (I-KH)^T.
            cross = np.dot(np.dot(IKH, M), K.T)
            P -= cross + cross.T
        P += P.T
        P *= 0.5
        self.P = P
        self._updates_since_predict += 1
        self.accepted[meas.name] = self.accepted.get(meas.name, 0) + 1
        return UpdateResult(meas.name, True, nis, threshold)

    def adopt(self, P: FloatArray, outcomes: list[tuple[str, bool]]) -> None:
        """Take a prediction and gated updates computed elsewhere (the compiled epoch).

        ``P`` is the covariance after them, ``outcomes`` the (name, accepted) of each
        update in order; their estimates were fed back, so the error state is zero.
        """
        self.P = P
        self.x = np.zeros(self.n_states)
        self._updates_since_predict = 0
        for name, accepted in outcomes:
            if accepted:
                self.accepted[name] = self.accepted.get(name, 0) + 1
                self._updates_since_predict += 1
            else:
                self.rejected[name] = self.rejected.get(name, 0) + 1

    def adopt_counts(
        self,
        P: FloatArray,
        accepted: dict[str, int],
        rejected: dict[str, int],
        last_accepted: int,
    ) -> None:
        """:meth:`adopt` for several epochs computed elsewhere at once: the covariance after
        the last, the updates accepted and rejected per measurement over all of them, and
        how many the last epoch accepted."""
        self.P = P
        self.x = np.zeros(self.n_states)
        self._updates_since_predict = last_accepted
        for counts, total in ((accepted, self.accepted), (rejected, self.rejected)):
            for name, count in counts.items():
                if count:
                    total[name] = total.get(name, 0) + count

    def reset_state(self) -> None:
        """Zero the error state after its estimate has been fed back."""
        self.x = np.zeros(self.n_states)
