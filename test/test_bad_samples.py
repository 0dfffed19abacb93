"""Bad samples reaching the nodes are counted and never used; alignment fails with a reason.

Crafted messages go from a test publisher straight into alignment_node and strapdown_node
(no driver): a seeded GX2-class unit at rest, with NaN/Inf, saturated readings, stamps going
backwards, a gap, or no magnetometer at all.
"""

from __future__ import annotations

import dataclasses
import sys
import time
import types
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from nav_msgs.msg import Odometry
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import Imu, MagneticField
from std_srvs.srv import Trigger

from gx2_driver.messages import stamp_parts
from inalign_core import simulate as sim
from inalign_core.alignment import Aligner, AlignmentResult
from inalign_nodes import params
from inalign_nodes.alignment_node import AlignmentNode
from inalign_nodes.conversions import alignment_row, fill
from inalign_nodes.node_support import LATCHED_QOS
from inalign_nodes.strapdown_node import StrapdownNode

ALIGNMENT = {"min_static_s": 2.0, "max_static_s": 3.0, "coarse_s": 1.0}
T0 = 1_700_000_000.0


@dataclass
class Samples:
    """IMU samples (stamps (N,), gyro (N, 3), accel (N, 3), mag (N, 3) with NaN = none)."""

    t: np.ndarray
    w: np.ndarray
    f: np.ndarray
    m: np.ndarray

    def take(self, keep: np.ndarray) -> Samples:
        return Samples(self.t[keep], self.w[keep], self.f[keep], self.m[keep])


def _rest(duration_s: float = 5.0, seed: int = 3) -> Samples:
    scenario = sim.make_scenario("static", duration_s=duration_s, t0_s=T0)
    s = sim.simulate(scenario, "gx2", seed)
    # The stamps as a message carries them (whole nanoseconds), as the nodes see them.
    stamps = np.array([sec + nsec * 1e-9 for sec, nsec in map(stamp_parts, s.stamps)])
    return Samples(stamps, s.gyro_rad_s, s.accel_m_s2, s.mag_t)


def _consumed(samples: Samples) -> Samples:
    """The samples as the nodes pair them: each IMU sample with the previous one's field."""
    m = np.vstack([np.full((1, 3), np.nan), samples.m[:-1]])
    return Samples(samples.t, samples.w, samples.f, m)


def _reference_aligner(samples: Samples) -> Aligner:
    """The core Aligner over paired samples, one at a time as the node feeds it."""
    values = params.resolve(params.ALIGNMENT_PARAMS, ALIGNMENT, "test")
    aligner = Aligner(params.aligner_config(values), params.noise_model(values))
    for k in range(samples.t.shape[0]):
        result = aligner.add(
            samples.t[k : k + 1], samples.w[k : k + 1], samples.f[k : k + 1], samples.m[k : k + 1]
        )
        if result is not None:
            break
    return aligner


def _reference(samples: Samples) -> AlignmentResult:
    """The result of :func:`_reference_aligner` (at the end of the samples if not before)."""
    return _reference_aligner(samples).finish()


class Harness:
    """A context with the nodes under test, a feeding publisher and recording subscriptions."""

    def __init__(self, *, strapdown: bool = False) -> None:
        self.context = Context()
        rclpy.init(context=self.context)
        self.alignment = AlignmentNode(
            context=self.context,
            parameter_overrides=[Parameter(k, value=v) for k, v in ALIGNMENT.items()],
        )
        self.nodes: list[Node] = [self.alignment]
        self.strapdown: StrapdownNode | None = None
        if strapdown:
            self.strapdown = StrapdownNode(context=self.context)
            self.nodes.append(self.strapdown)
        self.feeder = rclpy.create_node("feeder", context=self.context)
        self.nodes.append(self.feeder)
        self.pub_imu = self.feeder.create_publisher(Imu, "imu/data_raw", 1000)
        self.pub_mag = self.feeder.create_publisher(MagneticField, "imu/mag", 1000)
        self.pub_result = self.feeder.create_publisher(Imu, "alignment/result", LATCHED_QOS)
        self.results: list[Imu] = []
        self.odometry: list[Odometry] = []
        self.diagnostics: list[DiagnosticArray] = []
        self.feeder.create_subscription(Imu, "alignment/result", self.results.append, LATCHED_QOS)
        self.feeder.create_subscription(Odometry, "odometry/ins", self.odometry.append, 1000)
        self.feeder.create_subscription(
            DiagnosticArray, "/diagnostics", self.diagnostics.append, 50
        )
        self.executor = SingleThreadedExecutor(context=self.context)
        for node in self.nodes:
            self.executor.add_node(node)
        self.spin_for(0.2)

    def spin_until(self, done: Callable[[], bool], timeout_s: float = 10.0) -> bool:
        deadline = time.monotonic() + timeout_s
        while not done() and time.monotonic() < deadline:
            self.executor.spin_once(timeout_sec=0.01)
        return done()

    def spin_for(self, seconds: float) -> None:
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            self.executor.spin_once(timeout_sec=0.01)

    def feed(self, samples: Samples, chunk: int = 50) -> None:
        """Publish each IMU sample then its magnetometer sample, as gx2_node does."""
        nodes = [n for n in (self.alignment, self.strapdown) if n is not None]
        for start in range(0, samples.t.shape[0], chunk):
            stop = min(start + chunk, samples.t.shape[0])
            targets = [n.imu_messages + stop - start for n in nodes]
            for k in range(start, stop):
                imu = Imu()
                imu.header.frame_id = "imu_link"
                imu.header.stamp.sec, imu.header.stamp.nanosec = stamp_parts(samples.t[k])
                imu.orientation_covariance[0] = -1.0
                w, f = samples.w[k], samples.f[k]
                imu.angular_velocity.x, imu.angular_velocity.y, imu.angular_velocity.z = w
                a = imu.linear_acceleration
                a.x, a.y, a.z = f
                self.pub_imu.publish(imu)
                if np.all(np.isfinite(samples.m[k])):
                    mag = MagneticField()
                    mag.header = imu.header
                    field = mag.magnetic_field
                    field.x, field.y, field.z = samples.m[k]
                    self.pub_mag.publish(mag)
            reached = self.spin_until(
                lambda targets=targets: all(
                    n.imu_messages >= target for n, target in zip(nodes, targets, strict=True)
                )
            )
            assert reached, "the nodes did not take the published samples"

    def status(self, node: AlignmentNode | StrapdownNode) -> tuple[Any, dict[str, str]]:
        """The node's newest published diagnostic status and its values."""
        self.diagnostics.clear()
        node.publish_diagnostics()

        def mine() -> list[Any]:
            name = f"{node.get_name()}:"
            return [s for a in self.diagnostics for s in a.status if s.name.startswith(name)]

        self.spin_until(lambda: bool(mine()))
        status = mine()[-1]
        return status, {kv.key: kv.value for kv in status.values}

    def close(self) -> None:
        self.executor.shutdown()
        for node in reversed(self.nodes):
            node.destroy_node()
        rclpy.try_shutdown(context=self.context)


@pytest.fixture
def harness() -> Iterator[Harness]:
    h = Harness()
    yield h
    h.close()


@pytest.fixture
def nav_harness() -> Iterator[Harness]:
    h = Harness(strapdown=True)
    yield h
    h.close()


def _assert_same_result(message: Imu, expected: AlignmentResult) -> None:
    row = np.array(
        [message.orientation.x, message.orientation.y, message.orientation.z, message.orientation.w]
    )
    np.testing.assert_array_equal(row, alignment_row(expected)[0:4])
    stamp = (message.header.stamp.sec, message.header.stamp.nanosec)
    assert stamp == stamp_parts(expected.window_end_s or 0.0)
    np.testing.assert_array_equal(
        [message.angular_velocity.x, message.angular_velocity.y, message.angular_velocity.z],
        expected.gyro_bias_rad_s,
    )


def test_nan_inf_and_saturated_samples_are_counted_and_never_reach_the_filter(
    harness: Harness,
) -> None:
    clean = _rest()
    bad = clean.take(np.ones(clean.t.shape[0], dtype=bool))
    bad.w = bad.w.copy()
    bad.f = bad.f.copy()
    spoilt = {50: ("w", np.nan), 120: ("f", np.inf), 200: ("w", -np.inf), 260: ("f", np.nan)}
    saturated = {80: ("f", 500.0), 150: ("w", 100.0)}
    for k, (which, value) in {**spoilt, **saturated}.items():
        getattr(bad, which)[k, 1] = value
    harness.feed(bad)
    assert harness.spin_until(lambda: bool(harness.results))
    _, values = harness.status(harness.alignment)
    assert values["state"] == "aligned"
    assert int(values["rejected_non_finite"]) == len(spoilt)
    assert int(values["rejected_out_of_range"]) == len(saturated)
    # The result is that of the stream without them: nothing of them was integrated.
    keep = np.ones(clean.t.shape[0], dtype=bool)
    keep[list({**spoilt, **saturated})] = False
    _assert_same_result(harness.results[0], _reference(_consumed(clean).take(keep)))


def test_stamps_going_backwards_are_counted_and_dropped(harness: Harness) -> None:
    clean = _rest()
    order = list(range(clean.t.shape[0]))
    # Three stale samples (up to 0.6 s old) re-sent late, and one duplicate.
    for at, old in ((100, 60), (180, 179), (181, 120)):
        order.insert(order.index(at) + 1, old)
    order.insert(order.index(250) + 1, 250)
    harness.feed(clean.take(np.array(order)))
    assert harness.spin_until(lambda: bool(harness.results))
    _, values = harness.status(harness.alignment)
    assert int(values["rejected_non_monotonic"]) == 4
    assert int(values["gaps"]) == 0
    _assert_same_result(harness.results[0], _reference(_consumed(clean)))


def test_a_gap_fails_its_attempt_once_logged_and_counted_and_the_rest_after_it_aligns(
    harness: Harness, capfd: pytest.CaptureFixture[str]
) -> None:
    clean = _rest(8.0)
    keep = (clean.t < T0 + 1.5) | (clean.t > T0 + 2.5)  # one second lost after 1.5 s of rest
    samples = clean.take(keep)
    before_gap = samples.take(samples.t < T0 + 3.0)
    harness.feed(before_gap)
    status, values = harness.status(harness.alignment)
    # The attempt failed; the node waits for (or is in) the next rest by itself.
    assert values["state"] in ("waiting_for_rest", "coarse")
    assert status.level == DiagnosticStatus.WARN
    assert values["failed_attempts"] == "1" and int(values["gaps"]) == 1
    gap_at = float(samples.t[samples.t > T0 + 2.5][0])
    assert values["last_failure"].startswith(f"gap in the data at {gap_at:.3f} s after 1.")
    assert values["last_failure"].endswith("at least 2 s needed")
    assert values["last_failure"] in status.message and "attempt 2" in status.message
    assert harness.results == [], "a failed attempt published a result"

    harness.feed(samples.take(samples.t >= T0 + 3.0))
    assert harness.spin_until(lambda: bool(harness.results)), "no alignment after the gap"
    expected = _reference(_consumed(samples))
    assert expected.aligned and expected.failed_attempts == 1
    _assert_same_result(harness.results[0], expected)
    assert expected.window_start_s is not None and expected.window_start_s > T0 + 2.5
    status, values = harness.status(harness.alignment)
    assert status.level == DiagnosticStatus.OK and values["state"] == "aligned"
    assert values["failed_attempts"] == "1"
    logged = [line for line in capfd.readouterr().err.splitlines() if "attempt 1 failed" in line]
    assert len(logged) == 1 and "gap in the data" in logged[0], logged


def test_a_rest_lost_to_a_noise_model_that_does_not_fit_says_so_in_the_diagnostics(
    harness: Harness,
) -> None:
    # The node's GX2 model against a unit with a ten times quieter gyro and twice the
    # accelerometer noise: the detector loses the rest with nothing moving.
    clean = _rest()
    w0, f0 = clean.w.mean(axis=0), clean.f.mean(axis=0)
    unit = Samples(clean.t, w0 + 0.1 * (clean.w - w0), f0 + 2.0 * (clean.f - f0), clean.m)
    harness.feed(unit)
    status, values = harness.status(harness.alignment)
    expected = _reference_aligner(_consumed(unit))
    assert expected.failures and values["failed_attempts"] == str(expected.failed_attempts)
    last = expected.failures[-1].reason
    assert "`inalign allan` on a recording of it at rest" in last
    assert values["last_failure"] == last and last in status.message
    assert status.level == DiagnosticStatus.WARN


def test_a_missing_magnetometer_fails_alignment_instead_of_guessing_the_heading(
    harness: Harness,
) -> None:
    clean = _rest()
    harness.feed(Samples(clean.t, clean.w, clean.f, np.full_like(clean.m, np.nan)))
    status, values = harness.status(harness.alignment)
    assert values["state"] == "failed"
    assert status.level == DiagnosticStatus.ERROR
    assert "no magnetometer samples" in status.message
    assert values["mag_messages"] == "0"
    harness.spin_for(0.2)
    assert harness.results == []
    # Failed: it no longer listens to imu/mag, until a restart.
    assert values["listening_to_mag"] == "False"
    assert harness.spin_until(lambda: harness.pub_mag.get_subscription_count() == 0)

    # alignment/restart starts over; with the magnetometer back it aligns.
    client = harness.feeder.create_client(Trigger, "alignment/restart")
    future = client.call_async(Trigger.Request())
    assert harness.spin_until(future.done)
    assert future.result().success
    _, values = harness.status(harness.alignment)
    assert values["state"] == "waiting_for_rest" and values["samples"] == "0"
    assert values["listening_to_mag"] == "True"
    assert harness.spin_until(lambda: harness.pub_mag.get_subscription_count() == 1)
    later = Samples(clean.t + 10.0, clean.w, clean.f, clean.m)
    harness.feed(later)
    assert harness.spin_until(lambda: bool(harness.results))
    # The magnetometer subscribed again pairs as before (the heading is the same).
    _assert_same_result(harness.results[0], _reference(_consumed(later)))
    _, values = harness.status(harness.alignment)
    assert values["listening_to_mag"] == "False"


def _result_message(result: AlignmentResult) -> Imu:
    message = fill(Imu(), alignment_row(result))
    message.header.frame_id = "imu_link"
    message.header.stamp.sec, message.header.stamp.nanosec = stamp_parts(result.window_end_s or 0.0)
    return message


def test_strapdown_skips_bad_samples_and_resets_when_time_jumps_back(
    nav_harness: Harness,
) -> None:
    h = nav_harness
    rest = _rest(8.0)
    h.feed(rest.take(rest.t < T0 + 4.0))
    assert h.spin_until(lambda: bool(h.results)), "no alignment"
    assert h.spin_until(lambda: bool(h.odometry)), "no navigation from the latched result"
    h.spin_for(0.2)
    strapdown = h.strapdown
    assert strapdown is not None
    later = rest.take(rest.t >= T0 + 4.0)
    later.w = later.w.copy()
    bad_stamps = later.t[[20, 70]]
    later.w[20, 0] = np.nan
    later.f[70, 2] = np.inf
    h.odometry.clear()
    h.feed(later)
    h.spin_for(0.2)
    _, values = h.status(strapdown)
    assert values["state"] == "navigating"
    assert int(values["skipped_non_finite"]) == 2
    stamps = {m.header.stamp.sec + m.header.stamp.nanosec * 1e-9 for m in h.odometry}
    assert len(h.odometry) == later.t.shape[0] - 2
    assert not any(abs(s - b) < 1e-6 for s in stamps for b in bad_stamps)
    for message in h.odometry:
        p = message.pose.pose.position
        assert np.isfinite([p.x, p.y, p.z]).all()

    # A looping bag: the stamps start over, 8 s earlier. Navigation stops and waits.
    h.odometry.clear()
    h.feed(rest.take(rest.t < T0 + 1.0))
    _, values = h.status(strapdown)
    assert values["state"] == "waiting_for_alignment"
    assert values["resets"] == "1"
    assert h.odometry == []
    _, values = h.status(h.alignment)
    assert values["restarts"] == "1" and values["state"] in ("waiting_for_rest", "coarse")

    # A new result (re-published) starts navigation again, from the buffered samples on.
    result = dataclasses.replace(_reference(_consumed(rest)), window_end_s=T0 + 0.5)
    h.pub_result.publish(_result_message(result))
    assert h.spin_until(lambda: bool(h.odometry)), "no navigation from the new result"
    client = h.feeder.create_client(Trigger, "strapdown/reset")
    future = client.call_async(Trigger.Request())
    assert h.spin_until(future.done) and future.result().success
    _, values = h.status(strapdown)
    assert values["state"] == "waiting_for_alignment"


def test_imu_data_is_built_only_while_somebody_subscribes(
    nav_harness: Harness, monkeypatch: pytest.MonkeyPatch
) -> None:
    from inalign_nodes import strapdown_node

    built: list[int] = []
    build = strapdown_node.navigation_imu_rows

    def counted(*args: Any) -> Any:
        rows = build(*args)
        built.append(len(rows))
        return rows

    monkeypatch.setattr(strapdown_node, "navigation_imu_rows", counted)
    h = nav_harness
    rest = _rest(8.0)
    h.feed(rest.take(rest.t < T0 + 4.0))
    assert h.spin_until(lambda: bool(h.odometry)), "no navigation"
    h.feed(rest.take((rest.t >= T0 + 4.0) & (rest.t < T0 + 5.0)))
    assert built == [], "imu/data built with no subscriber"
    received: list[Imu] = []
    h.feeder.create_subscription(Imu, "imu/data", received.append, 1000)
    strapdown = h.strapdown
    assert strapdown is not None
    assert h.spin_until(lambda: strapdown.pub_imu.get_subscription_count() == 1)
    later = rest.take(rest.t >= T0 + 5.0)
    h.feed(later)
    assert h.spin_until(lambda: len(received) == later.t.shape[0])
    assert sum(built) == later.t.shape[0]
    assert received[0].header.frame_id == "imu_link"


def test_each_odometry_pose_goes_to_tf2_ros_with_its_stamp_even_with_nobody_on_odometry(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    sent: list[Any] = []

    class Broadcaster:  # tf2_ros.TransformBroadcaster's interface
        def __init__(self, node: Node) -> None:
            self.node = node

        def sendTransform(self, transforms: list[Any]) -> None:
            sent.extend(transforms)

    fake = types.ModuleType("tf2_ros")
    fake.TransformBroadcaster = Broadcaster  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "tf2_ros", fake)
    h = Harness(strapdown=True)
    try:
        strapdown = h.strapdown
        assert strapdown is not None and strapdown.tf is not None
        rest = _rest(8.0)
        h.feed(rest.take(rest.t < T0 + 5.0))
        assert h.spin_until(lambda: bool(h.odometry)), "no navigation"
        h.spin_for(0.2)
        # One transform per odometry message built (a burst may drop some on the way here).
        assert len(sent) == strapdown.published
        by_stamp = {(t.header.stamp.sec, t.header.stamp.nanosec): t for t in sent}
        for message in h.odometry:
            transform = by_stamp[message.header.stamp.sec, message.header.stamp.nanosec]
            assert transform.header == message.header
            assert transform.child_frame_id == message.child_frame_id == "base_link"
            p, t = message.pose.pose.position, transform.transform.translation
            q, r = message.pose.pose.orientation, transform.transform.rotation
            assert (t.x, t.y, t.z, r.x, r.y, r.z, r.w) == (p.x, p.y, p.z, q.x, q.y, q.z, q.w)
        # tf consumers do not subscribe to odometry/ins: the transforms go on without it.
        (odometry,) = [s for s in h.feeder.subscriptions if s.topic_name == "/odometry/ins"]
        h.feeder.destroy_subscription(odometry)
        assert h.spin_until(lambda: strapdown.pub_odom.get_subscription_count() == 0)
        before, published = len(sent), strapdown.published
        later = rest.take(rest.t >= T0 + 5.0)
        h.feed(later)
        assert len(sent) - before == later.t.shape[0]
        assert strapdown.published == published
        _, values = h.status(strapdown)
        assert values["transforms_broadcast"] == str(len(sent))
    finally:
        h.close()
