"""The node graph in one executor: emulated GX2 -> gx2_node -> alignment_node -> strapdown_node."""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import PoseWithCovarianceStamped
from live_graph import FAST_ALIGNMENT, LiveGraph, scenario_source, stamp_s
from sensor_msgs.msg import Imu

from inalign_core import simulate as sim
from inalign_core.rotation import quat_from_xyzw, quat_to_euler
from inalign_nodes.node_support import LATCHED_QOS

# Rest, then a swing in roll; a tilted, yawed mount so that every angle is non-trivial.
SCENARIO = sim.make_scenario(
    "static-pendulum", rest_s=15.0, duration_s=30.0, roll_deg=2.0, pitch_deg=-1.5, yaw_deg=30.0
)
SPEED = 2.0


def _rpy_deg(q_xyzw: object) -> np.ndarray:
    q = quat_from_xyzw([q_xyzw.x, q_xyzw.y, q_xyzw.z, q_xyzw.w])  # type: ignore[attr-defined]
    return np.degrees(quat_to_euler(q))


def test_graph_aligns_to_the_emulated_attitude_and_navigates_from_it(tmp_path: Path) -> None:
    with LiveGraph(
        tmp_path, scenario_source(SCENARIO, ideal=True), SPEED, alignment=FAST_ALIGNMENT
    ) as graph:
        got = graph.probe_data
        graph.spin_until(lambda: bool(got.result) and len(got.odometry) >= 100, 60.0)
        # A subscriber that joins after the result was published still gets it.
        late: list[Imu] = []
        late_pose: list[PoseWithCovarianceStamped] = []
        graph.probe.create_subscription(Imu, "alignment/result", late.append, LATCHED_QOS)
        graph.probe.create_subscription(
            PoseWithCovarianceStamped, "alignment/initial_pose", late_pose.append, LATCHED_QOS
        )
        graph.spin_until(lambda: bool(late) and bool(late_pose), 10.0)
        graph.alignment.publish_diagnostics()
        graph.strapdown.publish_diagnostics()
        graph.spin_for(0.3)

    assert got.result, "no alignment/result"
    assert len(got.odometry) >= 100, f"only {len(got.odometry)} odometry/ins messages"
    assert got.incompatible == [], f"incompatible QoS: {got.incompatible}"

    raw = got.raw[0]
    assert raw.header.frame_id == "imu_link"
    assert raw.orientation_covariance[0] == -1.0, "imu/data_raw must say it has no orientation"

    result = got.result[0]
    assert len(got.result) == 1, "alignment/result published more than once"
    assert result.header.frame_id == "imu_link"
    # The window ended inside the simulated rest, after at least min_static_s of it.
    rest_start = stamp_s(got.raw[0])
    assert FAST_ALIGNMENT["min_static_s"] < stamp_s(result) - rest_start < SCENARIO.rest_s
    roll, pitch, yaw = _rpy_deg(result.orientation)
    assert roll == pytest.approx(SCENARIO.roll_deg, abs=0.5)
    assert pitch == pytest.approx(SCENARIO.pitch_deg, abs=0.5)
    assert yaw == pytest.approx(SCENARIO.yaw_deg, abs=3.0)
    for covariance in (
        result.orientation_covariance,
        result.angular_velocity_covariance,
        result.linear_acceleration_covariance,
    ):
        assert all(covariance[i] > 0.0 for i in (0, 4, 8)), list(covariance)
    # Ideal sensors: the estimated biases are far inside their own uncertainty.
    gyro_sigma = math.sqrt(result.angular_velocity_covariance[0])
    assert abs(result.angular_velocity.x) < 3.0 * gyro_sigma

    assert late and late[0].orientation == result.orientation, "late joiner missed the result"
    pose = late_pose[0]
    assert pose.header.frame_id == "odom"
    assert pose.header.stamp == result.header.stamp
    assert pose.pose.pose.orientation == result.orientation
    assert (pose.pose.pose.position.x, pose.pose.pose.position.y) == (0.0, 0.0)
    assert pose.pose.covariance[21] == result.orientation_covariance[0]
    assert pose.pose.covariance[35] == result.orientation_covariance[8]

    odometry = got.odometry
    assert all(o.header.frame_id == "odom" and o.child_frame_id == "base_link" for o in odometry)
    assert stamp_s(odometry[0]) > stamp_s(result)
    stamps = [stamp_s(o) for o in odometry]
    assert all(b > a for a, b in itertools.pairwise(stamps))
    # Still at rest after the window: the navigation stays put, level as aligned.
    last = odometry[99]
    assert stamp_s(last) - rest_start < SCENARIO.rest_s
    position = last.pose.pose.position
    assert math.hypot(position.x, position.y) < 0.02
    np.testing.assert_allclose(
        _rpy_deg(last.pose.pose.orientation)[:2], [SCENARIO.roll_deg, SCENARIO.pitch_deg], atol=0.5
    )
    assert all(last.pose.covariance[i] > 0.0 for i in (0, 7, 14, 21, 28, 35))
    assert all(last.twist.covariance[i] > 0.0 for i in (0, 7, 14, 21, 28, 35))

    imu_data = got.imu_data[-1]
    assert imu_data.header.frame_id == "imu_link"
    assert imu_data.orientation_covariance[0] > 0.0, "imu/data carries the navigation attitude"
    assert imu_data.linear_acceleration.z == pytest.approx(9.80, abs=0.05)

    alignment = got.statuses("alignment_node")[-1]
    values = {kv.key: kv.value for kv in alignment.values}
    assert alignment.level == DiagnosticStatus.OK and values["state"] == "aligned", alignment
    assert int(values["rejected_non_finite"]) == 0 and int(values["gaps"]) == 0
    navigation = got.statuses("strapdown_node")[-1]
    nav_values = {kv.key: kv.value for kv in navigation.values}
    assert nav_values["state"] == "navigating"
    assert float(nav_values["horizontal_position_stddev_m"]) > 0.0
