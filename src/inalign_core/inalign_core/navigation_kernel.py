"""The Navigator's sample loop, compiled: strapdown, filter epochs and per-sample outputs.

:func:`navigate` takes a block of samples (:data:`SAMPLE` records) and the Navigator's
state (:data:`NAV_STATE`, :data:`NAV_PARAMS` and the covariance arrays) and, sample by
sample: drops and counts what cannot be used, integrates the strapdown, closes a filter
interval when it is long enough (or at a change between rest and motion, or over a gap) with
an epoch of the error-state filter (prediction, then the aiding of the rest, each accepted
update fed back), and writes the sample's outputs (:data:`OUTPUT`). A block gives the same
numbers whatever its length: the state between samples is all in these arrays.

The published covariance of a sample is the last epoch's carried over to the sample with
that epoch's system matrix (second order, positive definite; :func:`covariance_series`),
the body-frame twist resolved with the sample's own attitude.
"""

from __future__ import annotations

import math

import numpy as np

from inalign_core import earth
from inalign_core.aiding import (
    gravity_reaction_kernel,
    magnetic_heading_kernel,
    position_hold_kernel,
    zero_angular_rate_kernel,
    zero_velocity_kernel,
)
from inalign_core.ekf import (
    ACCEPTED,
    REJECTED,
    feed_back,
    gate_outcome,
    predict,
    rotate_by_phi,
    update,
)
from inalign_core.error_model import (
    gyro_noise_cross_covariance,
    matmul,
    noise_density,
    system_matrix,
)
from inalign_core.jit import kernel
from inalign_core.strapdown import STRAPDOWN_STATE, forget_history, mechanize
from inalign_core.types import FloatArray

f8 = np.float64

SAMPLE = np.dtype(
    [
        ("t", f8),  # stamp, s
        ("gyro", f8, 3),  # calibrated angular rate, FLU, rad/s
        ("accel", f8, 3),  # calibrated specific force, FLU, m/s²
        ("mag", f8, 3),  # calibrated magnetic field, FLU, T (NaN: none with this sample)
        ("static", np.bool_),  # the unit is at rest (the static detector's decision)
    ]
)
"""One input sample of :func:`navigate`."""

OUTPUT = np.dtype(
    [
        ("stamp", f8),  # s
        ("q", f8, 4),  # attitude, FLU to ENU, scalar first
        ("pos", f8, 3),  # ENU position from the start point, m
        ("vel", f8, 3),  # ENU velocity, m/s
        ("vel_body", f8, 3),  # velocity in FLU, m/s
        ("omega_body", f8, 3),  # bias-corrected rate of the body relative to ENU, FLU, rad/s
        ("pose_cov", f8, (6, 6)),  # [position ENU (m), phi ENU (rad)]
        ("twist_cov", f8, (6, 6)),  # [vel_body (m/s), omega_body (rad/s)]
        ("accel_bias", f8, 3),  # the accelerometer bias in effect at the sample, m/s²
    ]
)
"""The outputs of one accepted sample."""

MEASUREMENTS = ("zaru", "zupt", "position_hold", "mag_heading")
ZARU, ZUPT, POSITION_HOLD, MAG_HEADING = range(4)

NAV_STATE = np.dtype(
    [
        ("sd", STRAPDOWN_STATE),
        ("stamp", f8),  # time of the state, s
        # sensor corrections: readings have the bias removed, then are divided by 1 + scale
        ("gyro_bias", f8, 3),
        ("accel_bias", f8, 3),
        ("gyro_scale", f8, 3),
        ("accel_scale", f8, 3),
        ("mag_bias", f8, 1),  # the magnetic reference's error, rad
        # the last sample taken (the trapezoidal increments need it)
        ("have_prev", np.bool_),
        ("prev_t", f8),
        ("prev_gyro", f8, 3),
        ("prev_accel", f8, 3),
        ("last_dt", f8),
        ("last_static", np.bool_),
        # the filter interval since the last epoch: its length, the ENU specific force
        # times dt, the raw angle and velocity increments
        ("interval_s", f8),
        ("sum_sf_dt", f8, 3),
        ("sum_dtheta", f8, 3),
        ("sum_dv", f8, 3),
        ("mag", f8, 3),  # the interval's latest usable magnetometer reading
        ("has_mag", np.bool_),
        ("last_mag_stamp", f8),
        ("C_epoch", f8, (3, 3)),  # the attitude at the last epoch
        ("was_static", np.bool_),
        ("hold_lla", f8, 3),  # where the current rest began
        ("has_hold", np.bool_),
        ("refused_s", f8),  # how long the current rest has gone without its aiding
        # the horizontal specific-force residuals of its epochs: count, sum, sum of squares
        # (steady, as at rest, or changing, as in a drive the detector could not see?)
        ("refused_n", np.int64),
        ("refused_sum", f8, 2),
        ("refused_sum2", f8, 2),
        # the last epoch, whose covariance the outputs carry to the samples after it
        ("epoch_stamp", f8),
        ("epoch_dt", f8),  # the sample interval (the white gyro noise of the output rate)
        ("epoch_gyro_bias", f8, 3),
        ("epoch_gyro_scale", f8, 3),
        ("epoch_accel_bias", f8, 3),
        ("series_ready", np.bool_),  # the covariance series of the epoch is computed
        # counts (NavStats), updates per measurement, and a failed update
        ("samples", np.int64),
        ("before_start", np.int64),
        ("non_monotonic", np.int64),
        ("non_finite", np.int64),
        ("gaps", np.int64),
        ("filter_steps", np.int64),
        ("mag_unusable", np.int64),
        ("rest_refused", np.int64),  # epochs at rest whose specific force was not at rest
        ("recoveries", np.int64),  # rests aided after their covariance was reset
        ("accepted", np.int64, 4),
        ("rejected", np.int64, 4),
        ("failure", np.int64),  # 0, or the outcome (ekf.NOT_FINITE, ...) that stopped it
        ("failed_measurement", np.int64),
    ]
)
"""Everything the Navigator carries from one sample to the next (but the covariances)."""

NAV_PARAMS = np.dtype(
    [
        ("start_s", f8),  # samples before it are ignored
        ("max_gap_s", f8),
        ("rest_period_s", f8),  # filter interval at rest and while moving, s
        ("moving_period_s", f8),
        ("mag_period_s", f8),
        ("zaru", np.bool_),  # aiding at rest
        ("zupt", np.bool_),
        ("position_hold", np.bool_),
        ("use_mag", np.bool_),
        ("hold_height", np.bool_),
        ("level_from_accel", np.bool_),  # the bias across gravity a consider state
        ("keep_position", np.bool_),  # updates leave the position a consider state
        ("rest_check", np.bool_),  # test a rest's specific force before aiding it
        ("rest_accel_var", f8),  # added to the mean reading's noise in that test, (m/s²)²
        ("recovery_s", f8),  # a rest refused this long gets its velocity covariance reset
        ("tilt_recovery_s", f8),  # its specific force refused this long: the tilt's too
        ("zupt_var", f8),
        ("hold_var", f8),
        ("zaru_floor_var", f8),
        ("mag_var", f8),
        ("declination", f8),
        ("gate1", f8),  # chi-square gates of 1- and 3-dimensional updates
        ("gate3", f8),
        ("gyro_white", f8, 3),  # white-noise PSDs, ARW² and VRW² per axis
        ("accel_white", f8, 3),
        ("decay", f8, 7),  # bias decay rates (zero for random walks), 1/s
        ("origin_ecef", f8, 3),  # the ENU output frame
        ("c_ecef_enu", f8, (3, 3)),
    ]
)
"""What stays fixed over a Navigator's life."""

_A = earth.A
_E2 = earth.E2
# Normal gravity compiled from its one source (earth stays free of numba: the emulator and
# the other tools that need no kernel import it without numba's start-up).
_gravity_at = kernel(earth.gravity_at)
_OMEGA_E = earth.OMEGA_E
_POSE = (0, 1, 2, 6, 7, 8)
MAX_GAP_GROWTH_S = 600.0


@kernel
def dcm(q: FloatArray, C: FloatArray) -> None:
    """``C_enu_flu`` (3, 3) of the unit quaternion ``q`` (4,), scalar first."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    C[0, 0] = 1.0 - 2.0 * (y * y + z * z)
    C[0, 1] = 2.0 * (x * y - w * z)
    C[0, 2] = 2.0 * (x * z + w * y)
    C[1, 0] = 2.0 * (x * y + w * z)
    C[1, 1] = 1.0 - 2.0 * (x * x + z * z)
    C[1, 2] = 2.0 * (y * z - w * x)
    C[2, 0] = 2.0 * (x * z - w * y)
    C[2, 1] = 2.0 * (y * z + w * x)
    C[2, 2] = 1.0 - 2.0 * (x * x + y * y)


@kernel
def navigate(
    samples: np.ndarray,
    state: np.ndarray,
    params: np.ndarray,
    P: FloatArray,
    qc_const: FloatArray,
    F: FloatArray,
    Qc: FloatArray,
    series: FloatArray,
    out: np.ndarray,
) -> int:
    """Run the Navigator over ``samples``; returns how many outputs were written to ``out``.

    ``state`` and ``params`` are one-record arrays of :data:`NAV_STATE` and
    :data:`NAV_PARAMS`; ``P`` (n, n) the error-state covariance, ``qc_const`` (n, n) the
    attitude-free part of the noise density, ``F`` and ``Qc`` (n, n) the last epoch's system
    matrix and noise density, ``series`` (4, 144) that epoch's covariance series (valid when
    ``state['series_ready']``), all updated in place. ``out`` holds at least one
    :data:`OUTPUT` record per sample. A failed update (``state['failure']`` set) stops the
    run at its sample.
    """
    n = P.shape[0]
    if not (
        (n == 16 or n == 22)
        and P.shape[1] == n
        and qc_const.shape == P.shape
        and F.shape == P.shape
        and Qc.shape == P.shape
        and series.shape[0] == 4
        and series.shape[1] == 144
        and out.shape[0] >= samples.shape[0]
        and state.shape[0] == 1
        and params.shape[0] == 1
    ):
        raise ValueError("navigate: the arrays do not have the Navigator's shapes")
    s = state[0]
    p = params[0]
    count = 0
    for k in range(samples.shape[0]):
        row = samples[k]
        t = row["t"]
        g = row["gyro"]
        a = row["accel"]
        if not (
            math.isfinite(t)
            and math.isfinite(g[0] + g[1] + g[2])
            and math.isfinite(a[0] + a[1] + a[2])
        ):
            s["non_finite"] += 1
            continue
        if t < p["start_s"]:
            s["before_start"] += 1
            continue
        if s["have_prev"]:
            dt = t - s["prev_t"]
            if not dt > 0.0:
                s["non_monotonic"] += 1
                continue
            if dt > p["max_gap_s"]:
                if not _gap(s, p, P, qc_const, F, Qc, s["interval_s"] + dt, t):
                    break
            else:
                static = row["static"]
                # A filter interval never mixes rest and motion: at a change, the interval
                # so far ends at the previous sample.
                change = static != s["last_static"] and s["interval_s"] > 0.0
                T = s["interval_s"]
                if change and not _epoch(
                    s, p, P, qc_const, F, Qc, T, s["last_static"], True, s["prev_t"], False
                ):
                    break
                s["last_static"] = static
                _integrate(s, g, a, dt, t, p["hold_height"])
                m = row["mag"]
                if p["use_mag"] and math.isfinite(m[0] + m[1] + m[2]):
                    for i in range(3):
                        s["mag"][i] = m[i]
                    s["has_mag"] = True
                period = p["rest_period_s"] if static else p["moving_period_s"]
                if s["interval_s"] + 0.5 * dt >= period and not _epoch(
                    s, p, P, qc_const, F, Qc, s["interval_s"], static, True, t, False
                ):
                    break
        else:
            # The first sample: a gap if it comes long after the initial state (a node
            # started after the alignment's result).
            s["have_prev"] = True
            if t - s["stamp"] > p["max_gap_s"] and not _gap(
                s, p, P, qc_const, F, Qc, t - s["stamp"], t
            ):
                break
            s["stamp"] = t
        s["prev_t"] = t
        for i in range(3):
            s["prev_gyro"][i] = g[i]
            s["prev_accel"][i] = a[i]
        _output(s, p, P, F, Qc, series, t, g, out[count])
        count += 1
    s["samples"] += count
    return count


@kernel
def _gap(
    s: np.void,
    p: np.void,
    P: FloatArray,
    qc_const: FloatArray,
    F: FloatArray,
    Qc: FloatArray,
    T: float,
    t: float,
) -> bool:
    """A gap of ``T`` seconds up to the sample at ``t``: not integrated, the state held and
    the covariance grown over it; then the position's error is made independent of the
    others. Whatever happened in the gap moved the unit by an amount no later rest can
    tell: rest constrains the change of position, not the position itself (with the
    correlations of the prediction over the gap, the first zero-velocity updates would
    have taken the position's sigma from metres to millimetres). The errors grow over
    :data:`MAX_GAP_GROWTH_S` at most: past the vertical channel's time constant (9.5 min)
    the linear error model means nothing, and a position sigma of kilometres says all.
    """
    s["gaps"] += 1
    if not _epoch(s, p, P, qc_const, F, Qc, min(T, MAX_GAP_GROWTH_S), False, False, t, True):
        return False
    n = P.shape[0]
    for i in range(3):
        for j in range(3, n):
            P[i, j] = 0.0
            P[j, i] = 0.0
    s["series_ready"] = False
    forget_history(s["sd"])
    s["stamp"] = t
    return True


@kernel
def _integrate(
    s: np.void, gyro: FloatArray, accel: FloatArray, dt: float, t: float, hold_height: bool
) -> None:
    """One sample into the strapdown (trapezoidal increments from the last sample, the
    sensor corrections removed) and into the filter interval's sums."""
    sd = s["sd"]
    dtheta = np.empty(3)
    dv = np.empty(3)
    half = 0.5 * dt
    for i in range(3):
        raw_theta = (s["prev_gyro"][i] + gyro[i]) * half
        raw_v = (s["prev_accel"][i] + accel[i]) * half
        s["sum_dtheta"][i] += raw_theta
        s["sum_dv"][i] += raw_v
        dtheta[i] = (raw_theta - s["gyro_bias"][i] * dt) / (1.0 + s["gyro_scale"][i])
        dv[i] = (raw_v - s["accel_bias"][i] * dt) / (1.0 + s["accel_scale"][i])
    mechanize(sd, dtheta, dv, dt, hold_height)
    for i in range(3):
        s["sum_sf_dt"][i] += sd["sf_enu"][i] * dt
    s["last_dt"] = dt
    s["interval_s"] += dt
    s["stamp"] = t


@kernel
def _epoch(
    s: np.void,
    p: np.void,
    P: FloatArray,
    qc_const: FloatArray,
    F: FloatArray,
    Qc: FloatArray,
    T: float,
    static: bool,
    with_mag: bool,
    stamp: float,
    held: bool,
) -> bool:
    """One filter epoch over the ``T`` seconds since the last: the system matrix of the
    interval, the prediction, then (at rest) zero angular rate, zero velocity and position
    hold, and the magnetometer heading, each accepted update fed back before the next is
    formed. ``held``: the interval is a gap, over which the state was held, and its errors
    grow as those of a unit at rest. Returns False when an update failed (``s['failure']``
    says how)."""
    n = P.shape[0]
    sd = s["sd"]
    lla = sd["lla"]
    lat, h = lla[0], lla[2]
    T_acc = s["interval_s"]
    C_now = np.empty((3, 3))
    dcm(sd["q"], C_now)
    C_mean = 0.5 * (C_now + s["C_epoch"])
    f_n = np.empty(3)
    w_raw = np.zeros(3)
    f_raw = np.zeros(3)
    if T_acc > 0.0:
        for i in range(3):
            w_raw[i] = s["sum_dtheta"][i] / T_acc
            f_raw[i] = s["sum_dv"][i] / T_acc
    if static or held:
        # At rest the true specific force is the reaction to gravity and the true rate
        # Earth rate. The measured ones carry sensor noise (and the attitude error); used
        # as known coefficients (f x phi, diag(w) ds) they would make heading and scale
        # factors look observable from noise, which they are not. (Over a gap nothing is
        # measured: with no specific force the tilt would not feed the velocity error while
        # the bias does, and the first rest after it would tell one from the other.)
        f_n[0] = 0.0
        f_n[1] = 0.0
        f_n[2] = _gravity_at(lat, h)
    else:
        # Moving: an interval of samples (only a gap has none).
        for i in range(3):
            f_n[i] = s["sum_sf_dt"][i] / T_acc
    w_b = np.zeros(3)
    f_b = np.zeros(3)
    if n == 22:
        if static or held:
            wi1, wi2 = _OMEGA_E * math.cos(lat), _OMEGA_E * math.sin(lat)
            for j in range(3):
                w_b[j] = C_mean[1, j] * wi1 + C_mean[2, j] * wi2
                f_b[j] = C_mean[0, j] * f_n[0] + C_mean[1, j] * f_n[1] + C_mean[2, j] * f_n[2]
        else:
            for j in range(3):
                w_b[j] = (w_raw[j] - s["gyro_bias"][j]) / (1.0 + s["gyro_scale"][j])
                f_b[j] = (f_raw[j] - s["accel_bias"][j]) / (1.0 + s["accel_scale"][j])
    system_matrix(F, C_mean, f_n, sd["v"], lat, h, p["decay"], w_b, f_b)
    noise_density(Qc, qc_const, C_mean, p["gyro_white"], p["accel_white"])
    predict(P, F, Qc, T)
    s["C_epoch"][:, :] = C_now
    # The interval's bookkeeping.
    s["filter_steps"] += 1
    s["interval_s"] = 0.0
    for i in range(3):
        s["sum_sf_dt"][i] = 0.0
        s["sum_dtheta"][i] = 0.0
        s["sum_dv"][i] = 0.0
    if static and not s["was_static"]:
        for i in range(3):
            s["hold_lla"][i] = lla[i]
        s["has_hold"] = True
    s["was_static"] = static
    use_mag = with_mag and s["has_mag"] and stamp - s["last_mag_stamp"] >= p["mag_period_s"] - 1e-9
    if use_mag:
        s["last_mag_stamp"] = stamp
        s["has_mag"] = False

    x = np.zeros(n)
    H3 = np.zeros((3, n))
    R3 = np.zeros((3, 3))
    y3 = np.zeros(3)
    no_cross = np.zeros((n, 3))
    ok = True
    if static:
        w_corr = np.empty(3)
        f_corr = np.empty(3)
        for i in range(3):
            w_corr[i] = (w_raw[i] - s["gyro_bias"][i]) / (1.0 + s["gyro_scale"][i])
            f_corr[i] = (f_raw[i] - s["accel_bias"][i]) / (1.0 + s["accel_scale"][i])
        g = f_n[2]
        at_rest = True
        recoverable = True
        if p["rest_check"] and T_acc > 0.0:
            white = max(p["accel_white"][0], p["accel_white"][1], p["accel_white"][2])
            variance = p["rest_accel_var"] + white / T_acc
            gravity_reaction_kernel(f_corr, C_now, g, variance, H3, R3, y3)
            at_rest = gate_outcome(P, H3, R3, y3, p["gate3"]) == ACCEPTED
            if not at_rest:
                s["rest_refused"] += 1
            _note_residual(s, y3)
            if s["refused_s"] + T >= p["recovery_s"]:
                if not _steady(s, variance):
                    # The residual changes as the acceleration of a drive the detector
                    # could not see does: no recovery. Only a steady stretch from this
                    # epoch on may be taken for a rest gone wrong.
                    recoverable = False
                    s["refused_s"] = 0.0
                    s["refused_n"] = 0
                    _note_residual(s, y3)
                elif not at_rest and s["refused_s"] + T >= p["tilt_recovery_s"]:
                    # The detector has said "rest" for long while the specific force,
                    # steady, says otherwise: the tilt drifted beyond its covariance,
                    # which is reset to take it.
                    _recover(s, P, y3, g, True)
                    at_rest = True
        aided = False
        if at_rest and p["zaru"] and T_acc > 0.0:
            # First after the prediction: its noise is the gyro noise that drove the
            # attitude over the interval (the cross-covariance with the process noise).
            variance3 = np.empty(3)
            for i in range(3):
                variance3[i] = p["gyro_white"][i] / T_acc + p["zaru_floor_var"]
            zero_angular_rate_kernel(w_corr, C_now, lat, variance3, H3, R3, y3)
            M = np.zeros((n, 3))
            with_cross = T_acc == T
            if with_cross:
                gyro_noise_cross_covariance(M, F, C_mean, p["gyro_white"], T)
            ok = _apply(s, p, P, x, H3, R3, y3, M, with_cross, p["gate3"], ZARU)
        if ok and at_rest and p["zupt"]:
            zero_velocity_kernel(sd["v"], p["zupt_var"], H3, R3, y3)
            before = s["accepted"][ZUPT]
            ok = _apply(s, p, P, x, H3, R3, y3, no_cross, False, p["gate3"], ZUPT)
            aided = s["accepted"][ZUPT] > before
            if ok and not aided and recoverable and s["refused_s"] + T >= p["recovery_s"]:
                # Its gate has refused this rest, steady, for too long: the velocity drifted
                # beyond its covariance, which is reset to take it.
                _recover(s, P, y3, g, False)
                ok = _apply(s, p, P, x, H3, R3, y3, no_cross, False, p["gate3"], ZUPT)
                aided = s["accepted"][ZUPT] > before
        if ok and at_rest and p["position_hold"] and s["has_hold"]:
            offset = np.empty(3)
            _local_offset(sd["lla"], s["hold_lla"], offset)
            position_hold_kernel(offset, p["hold_var"], H3, R3, y3)
            ok = _apply(s, p, P, x, H3, R3, y3, no_cross, False, p["gate3"], POSITION_HOLD)
        s["refused_s"] = 0.0 if aided or not p["zupt"] else s["refused_s"] + T
    else:
        s["refused_s"] = 0.0
    if s["refused_s"] == 0.0:
        s["refused_n"] = 0
    if ok and use_mag:
        H1 = np.zeros((1, n))
        R1 = np.zeros((1, 1))
        y1 = np.zeros(1)
        C = np.empty((3, 3))
        dcm(sd["q"], C)
        declination = p["declination"] + s["mag_bias"][0]
        if magnetic_heading_kernel(s["mag"], C, declination, p["mag_var"], H1, R1, y1):
            ok = _apply(s, p, P, x, H1, R1, y1, np.zeros((n, 1)), False, p["gate1"], MAG_HEADING)
        else:
            s["mag_unusable"] += 1
    if not ok:
        return False
    dcm(sd["q"], s["C_epoch"])
    # The epoch's record: what the outputs of the samples until the next epoch use.
    s["epoch_stamp"] = stamp
    s["epoch_dt"] = s["last_dt"] if s["last_dt"] > 0.0 else p["rest_period_s"]
    for i in range(3):
        s["epoch_gyro_bias"][i] = s["gyro_bias"][i]
        s["epoch_gyro_scale"][i] = s["gyro_scale"][i]
        s["epoch_accel_bias"][i] = s["accel_bias"][i]
    s["series_ready"] = False
    return True


@kernel
def level(state: np.ndarray, f_mean: FloatArray) -> float:
    """At the end of a static window: tilt the attitude so that the body's up axis is the
    direction of the window's mean specific force ``f_mean`` (3,), calibrated, with the
    bias estimate removed. Returns the tilt it took, rad.

    For a unit at rest the whole window's mean is the best estimate of the level, and the
    level is in the accelerometer alone (the bias across gravity is not estimated: a
    consider state during alignment): the zero-velocity updates follow the attitude that
    the gyro noise moves, with a memory shorter than the window. Only the tilt changes
    (about the horizontal axes): the heading, the biases and the covariance stay.
    """
    s = state[0]
    sd = s["sd"]
    f = np.empty(3)
    for i in range(3):
        f[i] = (f_mean[i] - s["accel_bias"][i]) / (1.0 + s["accel_scale"][i])
    C = np.empty((3, 3))
    dcm(sd["q"], C)
    t = np.empty(3)
    for i in range(3):
        t[i] = C[i, 0] * f[0] + C[i, 1] * f[1] + C[i, 2] * f[2]
    norm = math.sqrt(t[0] * t[0] + t[1] * t[1] + t[2] * t[2])
    # The rotation taking t (the specific force in ENU) to the up axis: about t x e_U.
    ax, ay = t[1] / norm, -t[0] / norm
    sin_angle = math.sqrt(ax * ax + ay * ay)
    angle = math.atan2(sin_angle, t[2] / norm)
    if sin_angle > 0.0:
        q = sd["q"]
        px, py = ax / sin_angle * angle, ay / sin_angle * angle
        q[0], q[1], q[2], q[3] = rotate_by_phi(q[0], q[1], q[2], q[3], px, py, 0.0)
        dcm(q, s["C_epoch"])
    return angle


@kernel
def _bias_gain(s: np.void, p: np.void) -> FloatArray:
    """The accelerometer-bias gain's factor (:func:`inalign_core.ekf.update`): with
    ``level_from_accel`` the projector on the body's up axis (the bias across gravity is a
    consider state), else the identity."""
    G = np.eye(3)
    if p["level_from_accel"]:
        C = np.empty((3, 3))
        dcm(s["sd"]["q"], C)
        for i in range(3):
            for j in range(3):
                G[i, j] = C[2, i] * C[2, j]
    return G


@kernel
def _recover(s: np.void, P: FloatArray, y: FloatArray, gravity: float, tilt: bool) -> None:
    """Reset the covariance of what a refused rest shows to be off: the velocity (its
    variance grown by its square) and, with ``tilt``, the tilt that the rest's specific-force
    residual ``y`` (ENU) implies; their correlations go."""
    n = P.shape[0]
    v = s["sd"]["v"]
    for i in range(3):
        _reset_variance(P, 3 + i, v[i] * v[i] + P[3 + i, 3 + i])
    if tilt:
        tilt_n = y[0] / gravity  # y_E = -g phi_N
        tilt_e = y[1] / gravity
        _reset_variance(P, 6, tilt_e * tilt_e + P[6, 6])
        _reset_variance(P, 7, tilt_n * tilt_n + P[7, 7])
    for i in range(n):
        for j in range(i + 1, n):
            P[j, i] = P[i, j]
    s["recoveries"] += 1


@kernel
def _note_residual(s: np.void, y: FloatArray) -> None:
    """Add an epoch's specific-force residual (ENU, m/s²) to its rest's sums."""
    if s["refused_n"] == 0:
        for i in range(2):
            s["refused_sum"][i] = 0.0
            s["refused_sum2"][i] = 0.0
    s["refused_n"] += 1
    for i in range(2):
        s["refused_sum"][i] += y[i]
        s["refused_sum2"][i] += y[i] * y[i]


@kernel
def _steady(s: np.void, variance: float) -> bool:
    """Whether the rest's horizontal residuals scatter about their mean no more than their
    noise (``variance`` per component, (m/s²)²) allows: the sum of squared deviations,
    chi-square with 2(n-1) degrees of freedom for a constant residual, within its mean plus
    five standard deviations. At rest the residual is constant (a tilt error, or nothing);
    in a drive it is the drive's changing acceleration. Too few epochs tell nothing: steady."""
    n = int(s["refused_n"])
    if n < 3:
        return True
    scatter = 0.0
    for i in range(2):
        total = s["refused_sum"][i]
        scatter += s["refused_sum2"][i] - total * total / n
    dof = 2.0 * (n - 1)
    return bool(scatter / variance <= dof + 5.0 * math.sqrt(2.0 * dof))


@kernel
def _reset_variance(P: FloatArray, i: int, variance: float) -> None:
    """State i uncorrelated with the others, with this variance."""
    for j in range(P.shape[0]):
        P[i, j] = 0.0
        P[j, i] = 0.0
    P[i, i] = variance


@kernel
def _apply(
    s: np.void,
    p: np.void,
    P: FloatArray,
    x: FloatArray,
    H: FloatArray,
    R: FloatArray,
    y: FloatArray,
    M: FloatArray,
    use_m: bool,
    gate: float,
    which: int,
) -> bool:
    """One gated update, counted, its estimate fed back; False (and ``s['failure']``) if
    it could not be made."""
    position_gain = 0.0 if p["keep_position"] and which != POSITION_HOLD else 1.0
    outcome, _ = update(P, x, H, R, y, M, use_m, gate, _bias_gain(s, p), position_gain)
    if outcome == ACCEPTED:
        s["accepted"][which] += 1
        sd = s["sd"]
        feed_back(
            x,
            sd["q"],
            sd["v"],
            sd["lla"],
            s["gyro_bias"],
            s["accel_bias"],
            s["gyro_scale"],
            s["accel_scale"],
            s["mag_bias"],
        )
        return True
    if outcome == REJECTED:
        s["rejected"][which] += 1
        return True
    s["failure"] = outcome
    s["failed_measurement"] = which
    return False


@kernel
def _local_offset(lla: FloatArray, ref: FloatArray, out: FloatArray) -> None:
    """ENU metres of ``lla`` from a nearby reference point ``ref`` (first order)."""
    lat, h = lla[0], lla[2]
    sl = math.sin(lat)
    w2 = 1.0 - _E2 * sl * sl
    rn = _A / math.sqrt(w2)
    rm = rn * (1.0 - _E2) / w2
    out[0] = (lla[1] - ref[1]) * (rn + h) * math.cos(lat)
    out[1] = (lat - ref[0]) * (rm + h)
    out[2] = h - ref[2]


@kernel
def covariance_series(F: FloatArray, P: FloatArray, Qc: FloatArray, out: FloatArray) -> None:
    """Coefficients of ``P(tau) = P + sum_{i=1..4} M_i tau^i``, (4, 144) into ``out``.

    ``P(tau) = Phi P Phi^T + Qc tau`` with the second-order ``Phi = I + A tau + B tau^2``
    (``A = F``, ``B = F^2 / 2``): ``Phi P Phi^T = P + (AP + PA^T) tau + (BP + PB^T + APA^T)
    tau^2 + (BPA^T + APB^T) tau^3 + BPB^T tau^4``, positive definite like P. Only the first
    12 states (position, velocity, phi, gyro bias) are formed: ``out[i]`` holds the
    flattened 12 x 12 ``M_(i+1)``.
    """
    n = F.shape[0]
    A12 = np.ascontiguousarray(F[:12, :])
    B12 = np.empty((12, n))
    matmul(A12, F, B12)
    B12 *= 0.5
    AP = np.empty((12, n))
    BP = np.empty((12, n))
    matmul(A12, P, AP)
    matmul(B12, P, BP)
    # X Y^T as the transpose of Y X^T: the sparse factor (rows of F) on the left.
    AAPt = np.empty((12, 12))
    ABPt = np.empty((12, 12))
    BBPt = np.empty((12, 12))
    matmul(A12, AP.T, AAPt)
    matmul(A12, BP.T, ABPt)
    matmul(B12, BP.T, BBPt)
    for i in range(12):
        for j in range(12):
            k = 12 * i + j
            out[0, k] = AP[i, j] + AP[j, i] + Qc[i, j]
            out[1, k] = BP[i, j] + BP[j, i] + AAPt[j, i]
            out[2, k] = ABPt[j, i] + ABPt[i, j]
            out[3, k] = BBPt[j, i]


@kernel
def _output(
    s: np.void,
    p: np.void,
    P: FloatArray,
    F: FloatArray,
    Qc: FloatArray,
    series: FloatArray,
    t: float,
    gyro: FloatArray,
    row: np.void,
) -> None:
    """The outputs of the sample just taken (stamp ``t``, gyro reading ``gyro``) into
    ``row``: its state, the last epoch's covariance carried over the time since it, the
    body-frame twist, the ENU position."""
    sd = s["sd"]
    q, v, lla = sd["q"], sd["v"], sd["lla"]
    tau = t - s["epoch_stamp"]
    if tau > 0.0 and not s["series_ready"]:
        covariance_series(F, P, Qc, series)
        s["series_ready"] = True
    # The covariance at the sample, P + tau M1 + tau^2 M2 + tau^3 M3 + tau^4 M4 (Horner),
    # on and above the diagonal and mirrored: P and the series are symmetric.
    Po = np.empty((12, 12))
    for i in range(12):
        for j in range(i, 12):
            value = P[i, j]
            if tau > 0.0:
                k = 12 * i + j
                grown = series[3, k] * tau
                grown += series[2, k]
                grown *= tau
                grown += series[1, k]
                grown *= tau
                grown += series[0, k]
                grown *= tau
                value += grown
            Po[i, j] = value
            Po[j, i] = value
    pose = row["pose_cov"]
    for i in range(6):
        for j in range(6):
            pose[i, j] = Po[_POSE[i], _POSE[j]]
    C = np.empty((3, 3))
    dcm(q, C)
    ve, vn, vu = v[0], v[1], v[2]
    # Twist error: J = [[C_bn, -C_bn [v x], 0], [0, 0, I]] over (dv, phi, dbg); J P J^T with
    # the zeros and the identity block of J left out.
    J = np.empty((3, 6))
    for i in range(3):
        c0, c1, c2 = C[0, i], C[1, i], C[2, i]
        J[i, 0] = c0
        J[i, 1] = c1
        J[i, 2] = c2
        J[i, 3] = -(c1 * vu - c2 * vn)
        J[i, 4] = -(c2 * ve - c0 * vu)
        J[i, 5] = -(c0 * vn - c1 * ve)
    JP = np.empty((6, 9))
    for i in range(3):
        for j in range(9):
            acc = 0.0
            for k in range(6):
                acc += J[i, k] * Po[3 + k, 3 + j]
            JP[i, j] = acc
            JP[3 + i, j] = Po[9 + i, 3 + j]
    twist = row["twist_cov"]
    for i in range(6):
        for j in range(3):
            acc = 0.0
            for k in range(6):
                acc += JP[i, k] * J[j, k]
            twist[i, j] = acc
            twist[i, 3 + j] = JP[i, 6 + j]
    for i in range(3):
        twist[3 + i, 3 + i] += p["gyro_white"][i] / s["epoch_dt"]
    for i in range(6):
        for j in range(i + 1, 6):
            avg = 0.5 * (twist[i, j] + twist[j, i])
            twist[i, j] = avg
            twist[j, i] = avg
    # Body velocity, body rate relative to ENU (gyro less Earth and transport rate).
    lat, lon, h = lla[0], lla[1], lla[2]
    sl, cl = math.sin(lat), math.cos(lat)
    w2 = 1.0 - _E2 * sl * sl
    rn = _A / math.sqrt(w2)
    rm = rn * (1.0 - _E2) / w2
    wi0 = -vn / (rm + h)
    wi1 = _OMEGA_E * cl + ve / (rn + h)
    wi2 = _OMEGA_E * sl + ve * (sl / cl) / (rn + h)
    row["stamp"] = t
    for i in range(4):
        row["q"][i] = q[i]
    for i in range(3):
        row["vel"][i] = v[i]
        row["vel_body"][i] = C[0, i] * ve + C[1, i] * vn + C[2, i] * vu
        w_corr = (gyro[i] - s["epoch_gyro_bias"][i]) / (1.0 + s["epoch_gyro_scale"][i])
        row["omega_body"][i] = w_corr - (C[0, i] * wi0 + C[1, i] * wi1 + C[2, i] * wi2)
        row["accel_bias"][i] = s["epoch_accel_bias"][i]
    # ENU position: the ECEF difference from the origin rotated into ENU.
    origin = p["origin_ecef"]
    c_ecef_enu = p["c_ecef_enu"]
    d0 = (rn + h) * cl * math.cos(lon) - origin[0]
    d1 = (rn + h) * cl * math.sin(lon) - origin[1]
    d2 = (rn * (1.0 - _E2) + h) * sl - origin[2]
    for j in range(3):
        row["pos"][j] = d0 * c_ecef_enu[0, j] + d1 * c_ecef_enu[1, j] + d2 * c_ecef_enu[2, j]
