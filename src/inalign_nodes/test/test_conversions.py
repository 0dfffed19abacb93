"""odometry/ins and imu/data rows: the mounting rotation, and the lists a live node publishes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from inalign_core.alignment import Aligner, AlignerConfig
from inalign_core.imu import Calibration, NoiseModel
from inalign_core.navigation import NavOutput
from inalign_core.pipeline import NavigationSession, NavSessionConfig
from inalign_core.rotation import quat_from_xyzw, quat_multiply, quat_normalize, quat_to_dcm
from inalign_core.simulate import make_scenario, simulate
from inalign_core.types import FloatArray
from inalign_nodes.conversions import (
    accel_variance,
    mounting_quaternion,
    navigation_imu_rows,
    odometry_rows,
)


def _output(n: int = 4) -> NavOutput:
    rng = np.random.default_rng(5)
    a = rng.normal(size=(n, 6, 6))
    b = rng.normal(size=(n, 6, 6))
    return NavOutput(
        stamp_s=np.arange(n) * 0.01,
        q_enu_flu=quat_normalize(rng.normal(size=(n, 4))),
        pos_enu_m=rng.normal(size=(n, 3)),
        vel_enu_m_s=rng.normal(size=(n, 3)),
        vel_body_m_s=rng.normal(size=(n, 3)),
        omega_body_rad_s=rng.normal(size=(n, 3)),
        pose_cov=a @ np.swapaxes(a, 1, 2),
        twist_cov=b @ np.swapaxes(b, 1, 2),
        accel_bias_m_s2=rng.normal(size=(n, 3)) * 0.01,
    )


def test_a_yawed_mounting_rotates_the_pose_and_the_twist_into_base_link() -> None:
    out = _output()
    q_base_imu = mounting_quaternion([0.0, 0.0, 90.0])  # imu_link x = base_link y
    rows = odometry_rows(out, q_base_imu)
    C = quat_to_dcm(q_base_imu)
    q_enu_base = quat_from_xyzw(rows[:, 3:7])
    # base_link in ENU: the IMU attitude times imu <- base.
    for k in range(len(out)):
        C_enu_base = quat_to_dcm(out.q_enu_flu[k]) @ C.T
        np.testing.assert_allclose(quat_to_dcm(q_enu_base[k]), C_enu_base, atol=1e-12)
    np.testing.assert_allclose(rows[:, 43:46], out.vel_body_m_s @ C.T, atol=1e-12)
    v = out.vel_body_m_s  # forward in imu_link is left in base_link
    np.testing.assert_allclose(
        rows[:, 43:46], np.column_stack([-v[:, 1], v[:, 0], v[:, 2]]), atol=1e-12
    )
    np.testing.assert_allclose(rows[:, 46:49], out.omega_body_rad_s @ C.T, atol=1e-12)
    R = np.zeros((6, 6))
    R[:3, :3] = R[3:, 3:] = C
    np.testing.assert_allclose(
        rows[:, 49:85].reshape(-1, 6, 6), R @ out.twist_cov @ R.T, atol=1e-12
    )
    # Position and pose covariance are of the same point in ENU.
    np.testing.assert_array_equal(rows[:, 0:3], out.pos_enu_m)
    np.testing.assert_array_equal(rows[:, 7:43].reshape(-1, 6, 6), out.pose_cov)


def test_the_identity_mounting_shortcut_equals_the_rotation_it_skips() -> None:
    out = _output()
    fast = odometry_rows(out, np.array([1.0, 0.0, 0.0, 0.0]))
    # The same rotation as the quaternion -1 goes through the general path.
    general = odometry_rows(out, np.array([-1.0, 0.0, 0.0, 0.0]))
    np.testing.assert_allclose(fast[:, 3:7], -general[:, 3:7], atol=1e-15, rtol=0)
    np.testing.assert_allclose(
        fast[:, [0, 1, 2, *range(7, 85)]], general[:, [0, 1, 2, *range(7, 85)]], atol=1e-15, rtol=0
    )
    np.testing.assert_array_equal(
        quat_multiply(out.q_enu_flu, [1.0, 0.0, 0.0, 0.0]), quat_from_xyzw(fast[:, 3:7])
    )


def _session_outputs(
    calibration: Calibration, bad_sample: bool
) -> tuple[NavigationSession, FloatArray, FloatArray, NavOutput]:
    """A session after a simulated alignment and the outputs of its next 60 raw samples."""
    scenario = make_scenario("static-pendulum", duration_s=14.0, rest_s=12.0)
    sim = simulate(scenario, imu="gx2", seed=4)
    lat = math.radians(scenario.lat_deg)
    noise = NoiseModel.gx2()
    aligner = Aligner(
        AlignerConfig(lat_rad=lat, h_m=scenario.height_m, min_static_s=5.0, max_static_s=8.0),
        noise,
    )
    result = aligner.add(sim.stamps, sim.gyro_rad_s, sim.accel_m_s2, sim.mag_t)
    assert result is not None and result.aligned and result.window_end_s is not None
    session = NavigationSession(
        result, noise, calibration, NavSessionConfig(lat_rad=lat, h_m=scenario.height_m)
    )
    k = int(np.searchsorted(sim.stamps, result.window_end_s)) + 1
    t = sim.stamps[k : k + 60].copy()
    f = sim.accel_m_s2[k : k + 60].copy()
    if bad_sample:
        f[7] = np.nan  # dropped: the outputs are a subset of the samples
    out = session.process(t, sim.gyro_rad_s[k : k + 60], f, sim.mag_t[k : k + 60])
    assert len(out) == len(t) - int(bad_sample)
    return session, t, f, out


@pytest.mark.parametrize("bad_sample", [False, True])
@pytest.mark.parametrize("calibrated", [False, True])
def test_imu_data_carries_each_samples_calibrated_acceleration_less_its_bias(
    calibrated: bool, bad_sample: bool
) -> None:
    calibration = (
        Calibration(
            accel_bias_m_s2=np.array([0.01, -0.02, 0.03]),
            accel_matrix=np.array([[1.001, 0.002, 0.0], [0.0, 0.999, 0.001], [0.0, 0.0, 1.0]]),
        )
        if calibrated
        else Calibration()
    )
    session, t, f, out = _session_outputs(calibration, bad_sample)
    rows = navigation_imu_rows(out, session, t, f, 100.0)
    used = np.isfinite(f).all(axis=1)
    expected = calibration.apply_accel(f[used]) - out.accel_bias_m_s2
    np.testing.assert_allclose(rows[:, 25:28], expected, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(rows[:, 28:37:4], accel_variance(session, 100.0))
    np.testing.assert_array_equal(rows[:, 13:16], out.omega_body_rad_s)
