"""alignment_node: the Aligner of inalign_core on imu/data_raw + imu/mag, result latched.

A thin adapter: each IMU message becomes one sample (its header stamp, its rates and specific
force, the magnetometer sample attached to it by :class:`~inalign_nodes.node_support.MagPairing`)
given to :meth:`inalign_core.alignment.Aligner.add`; everything numeric, including what is a
bad sample and when alignment ends, happens there, as in `inalign replay`. The result goes out
once on `alignment/result` (the Imu bundle of :mod:`inalign_nodes.conversions`) and
`alignment/initial_pose`, reliable and transient-local so a later strapdown node still gets
it. An attempt that fails on the data (a gap, motion before enough rest) is logged once, as a
warning with its reason, and counted in the diagnostics; the Aligner then waits for the next
rest by itself. A failure another rest cannot mend (wrong units, no magnetometer) publishes
nothing but an ERROR diagnostic with its reason, until `alignment/restart`. A stamp jumping
back by more than a second (a looping bag, :class:`inalign_core.stamps.Timeline`) starts a
new alignment too. From a result (or a final failure) to the next restart the node does not
listen to `imu/mag`: nothing needs it, and each message costs the driver a delivery and
this node a wake-up.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseWithCovarianceStamped
from rclpy.node import Node
from sensor_msgs.msg import Imu
from std_srvs.srv import Trigger

from gx2_driver.messages import stamp_parts
from inalign_core.alignment import Aligner, AlignmentResult, AlignmentState, compass_heading_deg
from inalign_core.imu import Calibration
from inalign_core.rotation import quat_to_euler
from inalign_core.stamps import Timeline
from inalign_nodes import params
from inalign_nodes.conversions import alignment_row, fill, initial_pose_row
from inalign_nodes.node_support import (
    LATCHED_QOS,
    MagPairing,
    ParameterUpdates,
    QosEvents,
    SensorSubscriptions,
    declare_specs,
    fmt,
    fmt3,
    run_nodes,
    steady_timer,
)

POSE_FRAME_ID = "odom"
# No IMU message for this long (wall time) makes the diagnostics a warning.
STALE_INPUT_S = 2.0


def build_aligner(values: Mapping[str, Any], calibration: Calibration) -> Aligner:
    """The Aligner of these parameter values (the same calls as `inalign replay`)."""
    return Aligner(params.aligner_config(values), params.noise_model(values), calibration)


class AlignmentNode(Node):
    """Runs one alignment over the IMU stream; see the module docstring."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("alignment_node", **kwargs)
        values = declare_specs(self, params.ALIGNMENT_PARAMS)
        # calibration_file is read-only: read once, so a restart cannot fail on the file.
        self.calibration = params.calibration(values)
        self.aligner = build_aligner(values, self.calibration)
        self.parameters = ParameterUpdates(
            self,
            params.ALIGNMENT_PARAMS,
            values,
            validate=lambda v: (params.aligner_config(v), params.noise_model(v)),
            takes_effect="at the next alignment/restart",
        )
        self.frame_id = ""
        self.mag = MagPairing()
        self.imu_messages = 0
        self.after_result = 0
        self.restarts = 0
        self._failures_logged = 0
        self._last_input = -math.inf
        self.timeline = Timeline()
        self.events = QosEvents(self)
        self.pub_result = self.create_publisher(
            Imu, "alignment/result", LATCHED_QOS, event_callbacks=self.events.publisher()
        )
        self.pub_pose = self.create_publisher(
            PoseWithCovarianceStamped,
            "alignment/initial_pose",
            LATCHED_QOS,
            event_callbacks=self.events.publisher(),
        )
        self.pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.sensors = SensorSubscriptions(self, self._on_imu, self.mag, self.events)
        self.create_service(Trigger, "alignment/restart", self._on_restart)
        steady_timer(self, self.publish_diagnostics)
        cfg = self.aligner.config
        self.get_logger().info(
            f"mode {cfg.mode}: waiting for {cfg.min_static_s:g} to {cfg.max_static_s:g} s of rest"
        )

    # ---------------------------------------------------------------------------- input

    def _on_imu(
        self, stamp: float, gyro: Sequence[float], accel: Sequence[float], frame_id: str
    ) -> None:
        self.imu_messages += 1
        self._last_input = time.monotonic()
        newest = self.timeline.newest_s
        if self.timeline.take(stamp):
            self.get_logger().warning(
                f"stamp {stamp:.3f} s is {newest - stamp:.1f} s before the newest sample "
                "(a restarted recording?): alignment restarted"
            )
            self.restart()
        mag = self.mag.take(stamp)
        if self.aligner.result is not None:
            # Done: the Aligner would keep every further sample as a leftover.
            self.after_result += 1
            return
        self.frame_id = frame_id
        result = self.aligner.add([stamp], [gyro], [accel], [mag])
        if result is not None:
            self._failures_logged = self.aligner.failed_attempts
            self._on_result(result)
        elif self.aligner.failed_attempts > self._failures_logged:
            self._log_failures()

    def _log_failures(self) -> None:
        """One warning per failed attempt not logged yet (the Aligner waits for the next rest)."""
        aligner = self.aligner
        new = aligner.failed_attempts - self._failures_logged
        failures = list(aligner.failures)[-new:]
        first = aligner.failed_attempts - len(failures) + 1
        for number, failure in enumerate(failures, start=first):
            self.get_logger().warning(
                f"alignment attempt {number} failed: {failure.reason}; waiting for the next rest"
            )
        self._failures_logged = aligner.failed_attempts
        self.publish_diagnostics()

    def _on_result(self, result: AlignmentResult) -> None:
        # Done, aligned or not: the magnetometer is not needed again before a restart.
        self.sensors.stop_mag()
        logger = self.get_logger()
        if not result.aligned:
            logger.error(f"alignment failed: {result.reason}")
            self.publish_diagnostics()
            return
        assert result.window_end_s is not None
        sec, nanosec = stamp_parts(result.window_end_s)
        bundle = fill(Imu(), alignment_row(result))
        bundle.header.stamp.sec, bundle.header.stamp.nanosec = sec, nanosec
        bundle.header.frame_id = self.frame_id
        pose = fill(PoseWithCovarianceStamped(), initial_pose_row(result))
        pose.header.stamp.sec, pose.header.stamp.nanosec = sec, nanosec
        pose.header.frame_id = POSE_FRAME_ID
        self.pub_result.publish(bundle)
        self.pub_pose.publish(pose)
        doc = result.to_dict()
        att: Any = doc["attitude"]
        heading = (
            f"heading {att['heading_deg']:.2f}°"
            if att["heading_deg"] is not None
            else "the heading chosen: no magnetometer"
        )
        logger.info(
            f"aligned ({result.reason}): roll {att['roll_deg']:.3f}°, pitch "
            f"{att['pitch_deg']:.3f}°, yaw {att['yaw_deg']:.3f}° ({heading}), stddev "
            f"{fmt3(att['stddev_deg'], 3)}°"
        )
        self.publish_diagnostics()

    def restart(self) -> None:
        """A new Aligner with the current parameters, waiting for rest again.

        The previous result stays latched on alignment/result until a new one replaces it.
        """
        self.aligner = build_aligner(self.parameters.values, self.calibration)
        self.mag.clear()
        self.sensors.start_mag()
        self.after_result = 0
        self._failures_logged = 0
        self.restarts += 1

    def _on_restart(
        self, _request: Trigger.Request, response: Trigger.Response
    ) -> Trigger.Response:
        try:
            self.restart()
        except ValueError as error:
            response.success = False
            response.message = f"cannot restart: {error}"
            return response
        response.success = True
        response.message = "alignment restarted: waiting for rest"
        self.get_logger().info(response.message)
        self.publish_diagnostics()
        return response

    # ---------------------------------------------------------------------- diagnostics

    @property
    def state(self) -> AlignmentState:
        return self.aligner.state

    def diagnostic_status(self) -> DiagnosticStatus:
        """State, reason, counters of rejected samples, and the biases with their stddevs."""
        aligner = self.aligner
        counts = aligner.counts
        result = aligner.result
        status = DiagnosticStatus(name=f"{self.get_name()}: alignment", hardware_id=self.frame_id)
        values: dict[str, object] = {
            "state": aligner.state.value,
            "reason": "" if result is None else result.reason,
            "mode": aligner.config.mode,
            "imu_messages": self.imu_messages,
            "mag_messages": self.mag.received,
            "mag_attached": self.mag.attached,
            "listening_to_mag": self.sensors.listening_to_mag,
            "samples": counts.received,
            "samples_in_window": counts.in_window,
            "mag_in_window": counts.mag_in_window,
            "rejected_non_finite": counts.non_finite,
            "rejected_out_of_range": counts.out_of_range,
            "rejected_non_monotonic": counts.non_monotonic,
            "gaps": counts.gaps,
            "lost_messages": self.events.lost,
            "ignored_after_result": self.after_result,
            "restarts": self.restarts,
            "failed_attempts": aligner.failed_attempts,
            "last_failure": aligner.failures[-1].reason if aligner.failures else "",
            "rate_hz": fmt(aligner.rate_hz),
        }
        stamp_problem = aligner.stamp_problem()
        if result is not None and result.aligned:
            values.update(_result_values(result))
            status.level = DiagnosticStatus.OK
            status.message = f"aligned: {result.reason}"
        elif result is not None:
            status.level = DiagnosticStatus.ERROR
            status.message = f"failed: {result.reason}"
        elif time.monotonic() - self._last_input > STALE_INPUT_S:
            status.level = DiagnosticStatus.WARN
            status.message = f"{aligner.state.value}: no samples on imu/data_raw"
        elif stamp_problem is not None:
            status.level = DiagnosticStatus.WARN
            status.message = f"{aligner.state.value}: {stamp_problem}"
        elif aligner.failures:
            n = aligner.failed_attempts
            status.level = DiagnosticStatus.WARN
            status.message = (
                f"{aligner.state.value} (attempt {n + 1}; {n} failed, the last: "
                f"{aligner.failures[-1].reason})"
            )
        else:
            status.level = DiagnosticStatus.OK
            status.message = aligner.state.value
        status.values = [KeyValue(key=k, value=str(v)) for k, v in values.items()]
        return status

    def publish_diagnostics(self) -> None:
        array = DiagnosticArray()
        array.header.stamp = self.get_clock().now().to_msg()
        array.status = [self.diagnostic_status()]
        self.pub_diag.publish(array)


def _result_values(result: AlignmentResult) -> dict[str, object]:
    assert result.q_enu_flu is not None and result.attitude_cov_rad2 is not None
    assert result.gyro_bias_rad_s is not None and result.gyro_bias_cov is not None
    assert result.accel_bias_m_s2 is not None and result.accel_bias_cov is not None
    rpy = np.degrees(quat_to_euler(result.q_enu_flu))
    return {
        "window_start_s": f"{result.window_start_s:.6f}",
        "window_end_s": f"{result.window_end_s:.6f}",
        "roll_deg": fmt(float(rpy[0])),
        "pitch_deg": fmt(float(rpy[1])),
        "yaw_deg": fmt(float(rpy[2])),
        "heading_deg": fmt(compass_heading_deg(float(rpy[2]))),
        "attitude_stddev_deg": fmt3(np.degrees(np.sqrt(np.diag(result.attitude_cov_rad2)))),
        "gyro_bias_rad_s": fmt3(result.gyro_bias_rad_s),
        "gyro_bias_stddev_rad_s": fmt3(np.sqrt(np.diag(result.gyro_bias_cov))),
        "accel_bias_m_s2": fmt3(result.accel_bias_m_s2),
        "accel_bias_stddev_m_s2": fmt3(np.sqrt(np.diag(result.accel_bias_cov))),
    }


def main(argv: Sequence[str] | None = None) -> int:
    """`ros2 run inalign_nodes alignment_node`."""
    description = (
        "Initial alignment of the IMU on imu/data_raw and imu/mag: waits for rest, coarse "
        "then fine alignment, and publishes alignment/result and alignment/initial_pose "
        "(latched) and /diagnostics; service alignment/restart. Runs until SIGINT or SIGTERM."
    )
    return run_nodes("alignment_node", description, params.ALIGNMENT_PARAMS, [AlignmentNode], argv)


if __name__ == "__main__":
    sys.exit(main())
