"""Bad samples reaching the nodes are counted and never used; alignment fails with a reason.

Crafted messages go from a test publisher straight into alignment_node and strapdown_node
(no driver): a seeded GX2-class unit at rest, with NaN/Inf, saturated readings, stamps going
backwards, a gap, or no magnetometer at all.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticStatus
from node_harness import (
    T0,
    Harness,
    Samples,
    assert_same_result,
    at_rest,
    consumed,
    fake_tf2_ros,
    reference,
    reference_aligner,
    result_message,
)
from sensor_msgs.msg import Imu
from std_srvs.srv import Trigger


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


def test_nan_inf_and_saturated_samples_are_counted_and_never_reach_the_filter(
    harness: Harness,
) -> None:
    clean = at_rest()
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
    assert_same_result(harness.results[0], reference(consumed(clean).take(keep)))


def test_stamps_going_backwards_are_counted_and_dropped(harness: Harness) -> None:
    clean = at_rest()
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
    assert_same_result(harness.results[0], reference(consumed(clean)))


def test_a_gap_fails_its_attempt_once_logged_and_counted_and_the_rest_after_it_aligns(
    harness: Harness, capfd: pytest.CaptureFixture[str]
) -> None:
    clean = at_rest(8.0)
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
    expected = reference(consumed(samples))
    assert expected.aligned and expected.failed_attempts == 1
    assert_same_result(harness.results[0], expected)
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
    clean = at_rest()
    w0, f0 = clean.w.mean(axis=0), clean.f.mean(axis=0)
    unit = Samples(clean.t, w0 + 0.1 * (clean.w - w0), f0 + 2.0 * (clean.f - f0), clean.m)
    harness.feed(unit)
    status, values = harness.status(harness.alignment)
    expected = reference_aligner(consumed(unit))
    assert expected.failures and values["failed_attempts"] == str(expected.failed_attempts)
    last = expected.failures[-1].reason
    assert "`inalign allan` on a recording of it at rest" in last
    assert values["last_failure"] == last and last in status.message
    assert status.level == DiagnosticStatus.WARN


def test_a_missing_magnetometer_fails_alignment_instead_of_guessing_the_heading(
    harness: Harness,
) -> None:
    clean = at_rest()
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
    assert_same_result(harness.results[0], reference(consumed(later)))
    _, values = harness.status(harness.alignment)
    assert values["listening_to_mag"] == "False"


def test_strapdown_skips_bad_samples_and_resets_when_time_jumps_back(
    nav_harness: Harness,
) -> None:
    h = nav_harness
    rest = at_rest(8.0)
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
    result = dataclasses.replace(reference(consumed(rest)), window_end_s=T0 + 0.5)
    h.pub_result.publish(result_message(result))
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
    rest = at_rest(8.0)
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
    sent = fake_tf2_ros(monkeypatch)
    h = Harness(strapdown=True)
    try:
        strapdown = h.strapdown
        assert strapdown is not None and strapdown.tf is not None
        rest = at_rest(8.0)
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
