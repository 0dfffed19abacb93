"""Core results to ROS message fields and back: the one place that knows ROS conventions.

Messages are built as flat rows of float64 in the order of their fields (the CDR order of
:mod:`inalign_nodes.cdr`), one function per message for the live nodes and the replay alike,
so both write the very same numbers. Quaternions change here, and only here, from the
core's scalar-first ``[w, x, y, z]`` to ROS's ``(x, y, z, w)``.

`alignment/result` is a `sensor_msgs/Imu` used as a bundle: ``orientation`` (+ covariance)
is the aligned attitude of the IMU frame in ENU, ``angular_velocity`` (+ covariance) the gyro
bias in rad/s, ``linear_acceleration`` (+ covariance) the accelerometer bias in m/s², the
stamp the end of the static window, the frame id the IMU frame.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import numpy.typing as npt

from inalign_core.alignment import AlignmentResult
from inalign_core.navigation import NavOutput
from inalign_core.pipeline import NavigationSession
from inalign_core.rotation import (
    euler_to_quat,
    quat_conjugate,
    quat_from_xyzw,
    quat_multiply,
    quat_rotate,
    quat_to_dcm,
    quat_to_xyzw,
)
from inalign_core.types import FloatArray

IMU_DOUBLES = 37
POSE_COV_DOUBLES = 43
ODOMETRY_DOUBLES = 85


def stamp_seconds(stamp: Any) -> float:
    """A builtin_interfaces/Time as float seconds."""
    return float(stamp.sec) + float(stamp.nanosec) * 1e-9


def alignment_row(result: AlignmentResult) -> FloatArray:
    """The `alignment/result` Imu bundle as a row of 37 doubles."""
    assert result.q_enu_flu is not None and result.attitude_cov_rad2 is not None
    assert result.gyro_bias_rad_s is not None and result.gyro_bias_cov is not None
    assert result.accel_bias_m_s2 is not None and result.accel_bias_cov is not None
    return np.concatenate(
        [
            quat_to_xyzw(result.q_enu_flu),
            result.attitude_cov_rad2.reshape(9),
            result.gyro_bias_rad_s,
            result.gyro_bias_cov.reshape(9),
            result.accel_bias_m_s2,
            result.accel_bias_cov.reshape(9),
        ]
    )


def result_from_row(
    row: npt.ArrayLike,
    stamp_s: float,
    mode: str,
    lat_rad: float,
    lon_rad: float,
    h_m: float,
    rate_hz: float = 0.0,
    declination_rad: float = 0.0,
    heading_reference: str = "magnetic",
) -> AlignmentResult:
    """An aligned result from an `alignment/result` bundle (what the strapdown node gets);
    ``heading_reference`` "none" when the alignment chose the heading (no magnetometer)."""
    r = np.asarray(row, dtype=np.float64).reshape(IMU_DOUBLES)
    q = quat_from_xyzw(r[0:4])
    return AlignmentResult(
        status="aligned",
        reason="received alignment/result",
        mode=mode,
        window_end_s=stamp_s,
        q_enu_flu=q,
        attitude_cov_rad2=r[4:13].reshape(3, 3),
        coarse_q_enu_flu=q,
        gyro_bias_rad_s=r[13:16].copy(),
        gyro_bias_cov=r[16:25].reshape(3, 3),
        accel_bias_m_s2=r[25:28].copy(),
        accel_bias_cov=r[28:37].reshape(3, 3),
        rate_hz=rate_hz,
        lat_rad=lat_rad,
        lon_rad=lon_rad,
        h_m=h_m,
        declination_rad=declination_rad,
        heading_reference=heading_reference,
    )


def initial_pose_row(result: AlignmentResult) -> FloatArray:
    """`alignment/initial_pose` (PoseWithCovarianceStamped in odom): 43 doubles."""
    assert result.q_enu_flu is not None and result.attitude_cov_rad2 is not None
    cov = np.zeros((6, 6))
    cov[3:6, 3:6] = result.attitude_cov_rad2
    return np.concatenate([np.zeros(3), quat_to_xyzw(result.q_enu_flu), cov.reshape(36)])


def mounting_quaternion(rpy_deg: npt.ArrayLike) -> FloatArray:
    """``q_base_imu``: the rotation of imu_link in base_link, from roll, pitch, yaw in deg."""
    r, p, y = (math.radians(float(v)) for v in np.asarray(rpy_deg, dtype=np.float64))
    return euler_to_quat(r, p, y)


def _rotate_cov(C: FloatArray, cov: FloatArray) -> FloatArray:
    """Covariances (N, 6, 6) of two 3-vectors, both rotated by C (3, 3)."""
    R = np.zeros((6, 6))
    R[0:3, 0:3] = C
    R[3:6, 3:6] = C
    return np.asarray(R @ cov @ R.T)


def odometry_rows(out: NavOutput, q_base_imu: FloatArray) -> FloatArray:
    """`odometry/ins` rows (N, 85): pose of base_link in odom, twist in base_link.

    The pose covariance is over (x, y, z, rotation about the fixed E, N, U axes), as ROS
    defines it; the twist and its covariance are rotated into base_link.
    """
    n = len(out)
    rows = np.empty((n, ODOMETRY_DOUBLES))
    rows[:, 0:3] = out.pos_enu_m
    rows[:, 7:43] = out.pose_cov.reshape(n, 36)
    if is_identity_mounting(q_base_imu):
        # imu_link is base_link (the default): the rotations below would change nothing.
        rows[:, 3:7] = quat_to_xyzw(out.q_enu_flu)
        rows[:, 43:46] = out.vel_body_m_s
        rows[:, 46:49] = out.omega_body_rad_s
        rows[:, 49:85] = out.twist_cov.reshape(n, 36)
        return rows
    q_imu_base = quat_conjugate(q_base_imu)
    q_enu_base = quat_multiply(out.q_enu_flu, np.broadcast_to(q_imu_base, (n, 4)))
    rows[:, 3:7] = quat_to_xyzw(q_enu_base)
    rows[:, 43:46] = quat_rotate(np.broadcast_to(q_base_imu, (n, 4)), out.vel_body_m_s)
    rows[:, 46:49] = quat_rotate(np.broadcast_to(q_base_imu, (n, 4)), out.omega_body_rad_s)
    rows[:, 49:85] = _rotate_cov(quat_to_dcm(q_base_imu), out.twist_cov).reshape(n, 36)
    return rows


def imu_data_rows(out: NavOutput, accel_m_s2: FloatArray, accel_var: float) -> FloatArray:
    """`imu/data` rows (N, 37): navigation attitude, bias-corrected rate and acceleration.

    The angular velocity is the body rate relative to ENU (Earth rate and bias removed),
    with the filter's covariance; ``accel_m_s2`` (N, 3) the bias-corrected specific force.
    """
    n = len(out)
    rows = np.zeros((n, IMU_DOUBLES))
    rows[:, 0:4] = quat_to_xyzw(out.q_enu_flu)
    rows[:, 4:13] = out.pose_cov[:, 3:6, 3:6].reshape(n, 9)
    rows[:, 13:16] = out.omega_body_rad_s
    rows[:, 16:25] = out.twist_cov[:, 3:6, 3:6].reshape(n, 9)
    rows[:, 25:28] = accel_m_s2
    rows[:, 28:37:4] = accel_var
    return rows


def navigation_imu_rows(
    out: NavOutput, session: NavigationSession, t: FloatArray, f_raw: FloatArray, rate_hz: float
) -> FloatArray:
    """`imu/data` rows of a session's outputs, as the strapdown node and the replay write them.

    ``t`` (N,) and ``f_raw`` (N, 3) are the raw samples the session was given: each output
    gets the calibrated reading of its own sample less the filter's accelerometer bias in
    effect at it (the same whether the samples came one by one or in blocks), with the noise
    model's white-noise variance at ``rate_hz`` (1 Hz at least).
    """
    accel = _calibrated_accel(out, session, t, f_raw)
    return imu_data_rows(out, accel - out.accel_bias_m_s2, accel_variance(session, rate_hz))


def accel_variance(session: NavigationSession, rate_hz: float) -> float:
    """imu/data's accelerometer variance: the noise model's white noise at ``rate_hz`` (1 Hz
    at least)."""
    return float(session.navigator.noise.accel_vrw_m_s_sqrt_s.max() ** 2) * max(rate_hz, 1.0)


def _calibrated_accel(
    out: NavOutput, session: NavigationSession, t: FloatArray, f_raw: FloatArray
) -> FloatArray:
    """The calibrated reading of each output's own sample."""
    used = f_raw if len(out) == t.shape[0] else f_raw[np.searchsorted(t, out.stamp_s)]
    return session.calibration.apply_accel(used)


def is_identity_mounting(q_base_imu: FloatArray) -> bool:
    """imu_link is base_link (``mounting_rpy_deg`` all zero, the default)."""
    return bool(q_base_imu.tolist() == [1.0, 0.0, 0.0, 0.0])


def fill(message: Any, row: npt.ArrayLike) -> Any:
    """Put a row of doubles into a message's float fields, in declaration order.

    The header and string fields are left to the caller. Returns the message.
    """
    values = iter(np.asarray(row, dtype=np.float64).tolist())

    def visit(obj: Any) -> None:
        for name in obj.get_fields_and_field_types():
            if name in ("header", "child_frame_id"):
                continue
            child = getattr(obj, name)
            if isinstance(child, float):
                setattr(obj, name, next(values))
            elif hasattr(child, "get_fields_and_field_types"):
                visit(child)
            else:
                setattr(obj, name, [next(values) for _ in range(len(child))])

    visit(message)
    return message


def row_of(message: Any) -> FloatArray:
    """The float fields of a message in declaration order (the inverse of :func:`fill`)."""
    values: list[float] = []

    def visit(obj: Any) -> None:
        for name in obj.get_fields_and_field_types():
            if name in ("header", "child_frame_id"):
                continue
            child = getattr(obj, name)
            if isinstance(child, float):
                values.append(child)
            elif hasattr(child, "get_fields_and_field_types"):
                visit(child)
            else:
                values.extend(float(v) for v in child)

    visit(message)
    return np.array(values)
