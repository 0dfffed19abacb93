"""strapdown_node: navigation from the latched alignment result, odometry/ins at the IMU rate.

A thin adapter around :class:`inalign_core.pipeline.NavigationSession`. IMU samples (with the
magnetometer sample attached as the alignment node does) are kept for ``buffer_s`` seconds.
When an `alignment/result` arrives, a session starts from it and catches up on the buffered
samples stamped after the result, then takes each new sample; every output becomes an
`odometry/ins` message (pose of base_link in odom, twist in base_link), with the same pose
on /tf as odom -> base_link where tf2_ros is importable (``publish_tf``), and an `imu/data`
message. A newer result while navigating takes over from the present sample
(:func:`inalign_core.pipeline.reinitialise`): a session from it, started where the unit was
at its stamp and carried over the buffered samples since, publishes from the next sample on;
what changed (attitude, position, biases) is logged and counted in the diagnostics. No stamp
on odometry/ins, imu/data or /tf goes back: outputs at or before the last one published are
not published. `strapdown/reset`, or a stamp jumping back by more than a second (a looping
bag, :class:`inalign_core.stamps.Timeline`), goes back to waiting for a result; the jump
also starts the stamps of the outputs again.
"""

from __future__ import annotations

import math
import sys
import time
from collections import deque
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from nav_msgs.msg import Odometry
from rclpy.node import Node
from sensor_msgs.msg import Imu
from std_srvs.srv import Trigger

from gx2_driver.messages import IMU_DOUBLES, MessageBytes
from inalign_core.alignment import AlignmentResult, RateEstimate
from inalign_core.imu import Calibration, NoiseModel
from inalign_core.navigation import NavOutput
from inalign_core.pipeline import (
    SAME_STAMP_S,
    NavigationSession,
    NavSessionConfig,
    Reinitialisation,
    reinitialise,
)
from inalign_core.stamps import Timeline
from inalign_core.types import FloatArray
from inalign_nodes import params
from inalign_nodes.conversions import (
    ODOMETRY_DOUBLES,
    mounting_quaternion,
    navigation_imu_rows,
    odometry_rows,
    result_from_row,
    row_of,
    stamp_seconds,
)
from inalign_nodes.node_support import (
    LATCHED_QOS,
    OUTPUT_QOS,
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
from inalign_nodes.tf_broadcast import odom_broadcaster

WAITING = "waiting_for_alignment"
NAVIGATING = "navigating"
STALE_INPUT_S = 2.0

# stamp s, gyro rad/s, accel m/s², magnetic field T (NaN without one): floats.
Sample = tuple[float, Sequence[float], Sequence[float], Sequence[float]]


class StrapdownNode(Node):
    """Navigates from each alignment result; see the module docstring."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("strapdown_node", **kwargs)
        values = declare_specs(self, params.STRAPDOWN_PARAMS)
        # calibration_file is read-only: read once, so a restart cannot fail on the file.
        self.calibration: Calibration = params.calibration(values)
        self._configure(values)
        self.parameters = ParameterUpdates(
            self,
            params.STRAPDOWN_PARAMS,
            values,
            validate=lambda v: (params.nav_session_config(v), params.noise_model(v)),
            takes_effect="when navigation next starts",
        )
        self.odom_frame: str = values["odom_frame_id"]
        self.base_frame: str = values["base_frame_id"]
        self.frame_id = ""
        self._odom_bytes = MessageBytes(self.odom_frame, ODOMETRY_DOUBLES, self.base_frame)
        self._imu_bytes = ("", MessageBytes("", IMU_DOUBLES))
        self.mag = MagPairing()
        self.buffer: deque[Sample] = deque()
        self.rate = RateEstimate()
        self.session: NavigationSession | None = None
        self._pending: Imu | None = None
        # A newer result while navigating, waiting for a sample stamped after it.
        self._newer: Imu | None = None
        self.timeline = Timeline()
        # The newest stamp published (odometry/ins, imu/data, /tf).
        self._published_s = -math.inf
        self._last_input = -math.inf
        self.imu_messages = 0
        self.discarded_waiting = 0
        self.results = 0
        self.resets = 0
        self.published = 0
        self.reinitialisations = 0
        self.last_change: Reinitialisation | None = None
        self.not_published = 0
        self.last_pose_cov: FloatArray | None = None
        self._growth: tuple[float, float] | None = None
        self._growth_rate = math.nan
        self._frame_warned = False
        self.events = QosEvents(self)
        self.pub_odom = self.create_publisher(
            Odometry, "odometry/ins", OUTPUT_QOS, event_callbacks=self.events.publisher()
        )
        self.pub_imu = self.create_publisher(
            Imu, "imu/data", OUTPUT_QOS, event_callbacks=self.events.publisher()
        )
        self.pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.tf = odom_broadcaster(self, values["publish_tf"], self.odom_frame, self.base_frame)
        self.sensors = SensorSubscriptions(self, self._on_imu, self.mag, self.events)
        self.create_subscription(
            Imu,
            "alignment/result",
            self._on_result,
            LATCHED_QOS,
            event_callbacks=self.events.subscription(),
        )
        self.create_service(Trigger, "strapdown/reset", self._on_reset)
        steady_timer(self, self.publish_diagnostics)

    def _configure(self, values: Mapping[str, Any]) -> None:
        """The core objects of these parameter values (the same calls as `inalign replay`)."""
        self.noise: NoiseModel = params.noise_model(values)
        self.config: NavSessionConfig = params.nav_session_config(values)
        self.values = dict(values)
        self.q_base_imu = mounting_quaternion(values["mounting_rpy_deg"])
        self.buffer_s = float(values["buffer_s"])

    @property
    def state(self) -> str:
        return NAVIGATING if self.session is not None else WAITING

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
                "(a restarted recording?): navigation reset, waiting for a new alignment result"
            )
            self._reset()
        mag = self.mag.take(stamp)
        self.frame_id = frame_id
        self.rate.add(stamp, gyro, accel)
        self.buffer.append((stamp, gyro, accel, mag))
        oldest = self.timeline.newest_s - self.buffer_s
        while self.buffer and self.buffer[0][0] < oldest:
            self.buffer.popleft()
            if self.session is None:
                self.discarded_waiting += 1
        if self.session is not None:
            newer = self._newer
            if newer is not None and stamp > stamp_seconds(newer.header.stamp) + SAME_STAMP_S:
                self._take_over(newer)
            else:
                self._navigate([(stamp, gyro, accel, mag)])
        elif self._pending is not None and self.rate.rate_hz is not None:
            self._start(self._pending)

    def _on_result(self, message: Imu) -> None:
        self.results += 1
        row = row_of(message)
        if not np.all(np.isfinite(row)):
            self.get_logger().error("alignment/result with NaN or Inf fields: ignored")
            return
        frame = message.header.frame_id
        if frame and self.frame_id and frame != self.frame_id and not self._frame_warned:
            self.get_logger().warning(
                f"alignment/result is for frame {frame!r}, the IMU samples are in {self.frame_id!r}"
            )
            self._frame_warned = True
        if self.session is not None:
            self._on_newer_result(message, self.session)
            return
        if self.rate.rate_hz is None:
            # The session's static detector needs the IMU rate: start with the samples.
            self._pending = message
            return
        self._start(message)

    def _on_newer_result(self, message: Imu, session: NavigationSession) -> None:
        """A result while navigating: it takes over from the present sample, once there is
        a sample stamped after it (at once if the buffer has one)."""
        stamp = stamp_seconds(message.header.stamp)
        if stamp <= session.start_s + SAME_STAMP_S:
            self.get_logger().warning(
                f"alignment/result of {stamp:.3f} s is not newer than the one navigation "
                f"started from ({session.start_s:.3f} s): ignored"
            )
            return
        self._newer = message
        if self.buffer and self.buffer[-1][0] > stamp + SAME_STAMP_S:
            self._take_over(message)

    def _result_of(self, message: Imu) -> AlignmentResult:
        """The alignment result an `alignment/result` message carries, with this node's site
        (the parameters as they are now)."""
        self._configure(self.parameters.values)
        v = self.values
        stamp = stamp_seconds(message.header.stamp)
        return result_from_row(
            row_of(message),
            stamp,
            v["mode"],
            math.radians(v["latitude_deg"]),
            math.radians(v["longitude_deg"]),
            v["height_m"],
            rate_hz=self.rate.rate_hz or 0.0,
            declination_rad=math.radians(v["declination_deg"]),
            heading_reference="magnetic" if v["use_mag"] else "none",
        )

    def _start(self, message: Imu) -> None:
        """A new session from an alignment result, caught up on the buffered samples."""
        self._pending = None
        result = self._result_of(message)
        stamp = stamp_seconds(message.header.stamp)
        try:
            self.session = NavigationSession(
                result, self.noise, self.calibration, self.config, track_s=self.buffer_s
            )
        except ValueError as error:
            self.get_logger().error(f"cannot navigate from alignment/result: {error}")
            self.session = None
            return
        self._new_session()
        later = [s for s in self.buffer if s[0] > stamp]
        self._warn_if_older_than_buffer(stamp, "starts across")
        self.get_logger().info(
            f"navigating from the alignment at {stamp:.3f} s ({len(later)} buffered samples)"
        )
        if later:
            self._navigate(later)

    def _take_over(self, message: Imu) -> None:
        """The newer result takes over: carried over the buffered samples after its stamp,
        the session from it publishes what the running one has not."""
        earlier = self.session
        assert earlier is not None
        self._newer = None
        result = self._result_of(message)
        stamp = stamp_seconds(message.header.stamp)
        later = [s for s in self.buffer if s[0] > stamp + SAME_STAMP_S]
        self._warn_if_older_than_buffer(stamp, "carries it over")
        t, w, f, m = _arrays(later)
        try:
            session, out, change = reinitialise(
                earlier,
                result,
                t,
                w,
                f,
                m,
                noise=self.noise,
                calibration=self.calibration,
                config=self.config,
            )
        except ValueError as error:
            self.get_logger().error(f"cannot navigate from alignment/result: {error}")
            return
        self.session = session
        self.reinitialisations += 1
        self.last_change = change
        self._new_session()
        rpy = np.degrees(change.rpy_change_rad)
        self.get_logger().info(
            f"alignment/result of {stamp:.3f} s while navigating: navigation re-initialised "
            f"from it at {change.present_s:.3f} s ({change.samples} buffered samples carried "
            f"over): attitude changed {math.degrees(change.attitude_change_rad):.3f}° (roll "
            f"{rpy[0]:+.3f}°, pitch {rpy[1]:+.3f}°, yaw {rpy[2]:+.3f}°), position "
            f"{float(np.linalg.norm(change.position_change_m)):.3f} m, gyro bias "
            f"{fmt3(change.gyro_bias_change_rad_s, 3)} rad/s, accelerometer bias "
            f"{fmt3(change.accel_bias_change_m_s2, 3)} m/s²"
        )
        if len(out):
            self._publish(out, t, f)

    def _new_session(self) -> None:
        """A session has just started: the position covariance's growth is measured again."""
        self.last_pose_cov = None
        self._growth = None
        self._growth_rate = math.nan

    def _warn_if_older_than_buffer(self, stamp: float, what: str) -> None:
        """Say so when a result's stamp is older than every buffered sample."""
        if self.buffer and self.buffer[0][0] > stamp:
            self.get_logger().warning(
                f"alignment/result ends {self.buffer[0][0] - stamp:.1f} s before the oldest "
                f"buffered sample: navigation {what} that gap"
            )

    def _navigate(self, samples: Sequence[Sample]) -> None:
        session = self.session
        assert session is not None
        t, w, f, m = _arrays(samples)
        # NaN/Inf samples: the session calibrates them without warnings, then drops them.
        out = session.process(t, w, f, m)
        if len(out):
            self._publish(out, t, f)

    def _publish(self, out: NavOutput, t: FloatArray, f: FloatArray) -> None:
        session = self.session
        assert session is not None
        if out.stamp_s[0] <= self._published_s:
            # Published already (a session started again on buffered samples).
            newer = int(np.searchsorted(out.stamp_s, self._published_s, side="right"))
            self.not_published += newer
            if newer == len(out):
                return
            out = out.take(slice(newer, None))
        self._published_s = float(out.stamp_s[-1])
        self.last_pose_cov = out.pose_cov[-1]
        # Serialised here, the bytes a replay writes to its bag, at a fraction of the cost of
        # filling rclpy message objects. Odometry first: it is what the latency is measured
        # on. A topic nobody subscribes to gets nothing: its messages, volatile, would reach
        # nobody.
        stamps = out.stamp_s.tolist()
        if self.pub_odom.get_subscription_count():
            odom = self._odom_bytes
            rows = odometry_rows(out, self.q_base_imu).tolist()
            for stamp, values in zip(stamps, rows, strict=True):
                self.pub_odom.publish(odom(stamp, values))
            self.published += len(out)
            if self.tf is not None:
                self.tf.send(stamps, rows)
        elif self.tf is not None:
            self.tf.send(stamps, odometry_rows(out, self.q_base_imu).tolist())
        if self.pub_imu.get_subscription_count():
            if self._imu_bytes[0] != self.frame_id:
                self._imu_bytes = (self.frame_id, MessageBytes(self.frame_id, IMU_DOUBLES))
            imu = self._imu_bytes[1]
            rate = self.rate.rate_hz or 1.0
            rows = navigation_imu_rows(out, session, t, f, rate).tolist()
            for stamp, values in zip(stamps, rows, strict=True):
                self.pub_imu.publish(imu(stamp, values))

    def _reset(self) -> None:
        """The stream started again: nothing of the earlier one is kept."""
        self.session = None
        self._pending = None
        self._newer = None
        self.buffer.clear()
        self.mag.clear()
        self.rate = RateEstimate()
        self._published_s = -math.inf
        self.resets += 1

    def _on_reset(self, _request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        self.session = None
        self._pending = None
        self._newer = None
        self.resets += 1
        response.success = True
        response.message = "navigation reset: waiting for a new alignment/result"
        self.get_logger().info(response.message)
        return response

    # ---------------------------------------------------------------------- diagnostics

    def diagnostic_status(self) -> DiagnosticStatus:
        """State, covariance growth, samples and what was dropped."""
        status = DiagnosticStatus(name=f"{self.get_name()}: navigation", hardware_id=self.frame_id)
        values: dict[str, object] = {
            "state": self.state,
            "imu_messages": self.imu_messages,
            "mag_messages": self.mag.received,
            "mag_attached": self.mag.attached,
            "lost_messages": self.events.lost,
            "buffered_samples": len(self.buffer),
            "discarded_while_waiting": self.discarded_waiting,
            "results_received": self.results,
            "resets": self.resets,
            "reinitialisations": self.reinitialisations,
            "not_published_again": self.not_published,
            "odometry_messages": self.published,
            "transforms_broadcast": "off" if self.tf is None else self.tf.sent,
            "rate_hz": fmt(self.rate.rate_hz or math.nan),
        }
        session = self.session
        if session is not None:
            nav = session.navigator
            stats = nav.stats
            values.update(
                navigation_start_s=f"{session.start_s:.6f}",
                navigated_s=fmt(nav.stamp_s - session.start_s),
                samples=stats.samples,
                skipped_before_start=stats.before_start,
                skipped_non_finite=stats.non_finite,
                skipped_non_monotonic=stats.non_monotonic,
                gaps=stats.gaps,
                static_samples=session.static_samples,
                rest_refused_epochs=stats.rest_refused,
                rest_recoveries=stats.recoveries,
                gyro_bias_rad_s=fmt3(nav.gyro_bias_rad_s),
                accel_bias_m_s2=fmt3(nav.accel_bias_m_s2),
            )
            if self.last_pose_cov is not None:
                values.update(self._covariance_values(self.last_pose_cov, nav.stamp_s))
        change = self.last_change
        if change is not None:
            values.update(
                last_reinitialisation_s=f"{change.present_s:.6f}",
                last_reinitialisation_result_s=f"{change.result_s:.6f}",
                last_attitude_change_deg=fmt(math.degrees(change.attitude_change_rad)),
                last_rpy_change_deg=fmt3(np.degrees(change.rpy_change_rad)),
                last_position_change_m=fmt(float(np.linalg.norm(change.position_change_m))),
                last_gyro_bias_change_rad_s=fmt3(change.gyro_bias_change_rad_s),
                last_accel_bias_change_m_s2=fmt3(change.accel_bias_change_m_s2),
            )
        if time.monotonic() - self._last_input > STALE_INPUT_S:
            status.level = DiagnosticStatus.WARN
            status.message = f"{self.state}: no samples on imu/data_raw"
        else:
            status.level = DiagnosticStatus.OK
            status.message = self.state
        status.values = [KeyValue(key=k, value=str(v)) for k, v in values.items()]
        return status

    def _covariance_values(self, pose_cov: FloatArray, stamp_s: float) -> dict[str, object]:
        sigma = np.sqrt(np.clip(np.diag(pose_cov), 0.0, None))
        horizontal = float(math.hypot(sigma[0], sigma[1]))
        if self._growth is not None and stamp_s > self._growth[0]:
            self._growth_rate = (horizontal - self._growth[1]) / (stamp_s - self._growth[0])
        self._growth = (stamp_s, horizontal)
        return {
            "position_stddev_m": fmt3(sigma[0:3]),
            "horizontal_position_stddev_m": fmt(horizontal),
            "horizontal_position_stddev_growth_m_s": fmt(self._growth_rate),
            "attitude_stddev_deg": fmt3(np.degrees(sigma[3:6])),
        }

    def publish_diagnostics(self) -> None:
        array = DiagnosticArray()
        array.header.stamp = self.get_clock().now().to_msg()
        array.status = [self.diagnostic_status()]
        self.pub_diag.publish(array)


def _arrays(samples: Sequence[Sample]) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Buffered samples as arrays: stamps (N,), gyro, accel, mag (N, 3)."""
    t = np.array([s[0] for s in samples], dtype=np.float64)
    w = np.array([s[1] for s in samples], dtype=np.float64).reshape(-1, 3)
    f = np.array([s[2] for s in samples], dtype=np.float64).reshape(-1, 3)
    m = np.array([s[3] for s in samples], dtype=np.float64).reshape(-1, 3)
    return t, w, f, m


def main(argv: Sequence[str] | None = None) -> int:
    """`ros2 run inalign_nodes strapdown_node`."""
    description = (
        "Strapdown navigation from alignment/result over imu/data_raw and imu/mag: publishes "
        "odometry/ins, imu/data (to a subscriber) and /diagnostics; service strapdown/reset. "
        "Runs until SIGINT or SIGTERM."
    )
    return run_nodes("strapdown_node", description, params.STRAPDOWN_PARAMS, [StrapdownNode], argv)


if __name__ == "__main__":
    sys.exit(main())
