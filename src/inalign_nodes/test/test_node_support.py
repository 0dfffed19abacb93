"""Magnetometer pairing equals the bag reader's rule, whatever order the callbacks run in."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from inalign_nodes.bagio import IMU_TYPE, MAG_TYPE, BagWriter, ImuBagReader, typestore
from inalign_nodes.node_support import MagPairing


def _stream(n: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A driver's stream: IMU sample k, then (mostly) the magnetometer sample of the same stamp."""
    rng = np.random.default_rng(seed)
    stamps = 1000.0 + np.arange(n) / 100.0
    fields = rng.normal(size=(n, 3)) * 1e-5
    has_mag = rng.random(n) > 0.2
    return stamps, fields, has_mag


def _bag_pairing(tmp_path: Path, stamps: np.ndarray, fields: np.ndarray, has_mag: np.ndarray):
    types = typestore().types
    time_type, header_type = types["builtin_interfaces/msg/Time"], types["std_msgs/msg/Header"]
    vector = types["geometry_msgs/msg/Vector3"]
    zeros = np.zeros(9)
    with BagWriter(tmp_path / "bag") as writer:
        writer.add_topic("/imu/data_raw", IMU_TYPE)
        writer.add_topic("/imu/mag", MAG_TYPE)
        log = 0
        for k, stamp in enumerate(stamps):
            sec = int(stamp)
            header = header_type(
                stamp=time_type(sec=sec, nanosec=round((stamp - sec) * 1e9)), frame_id="imu"
            )
            imu = types[IMU_TYPE](
                header=header,
                orientation=types["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
                orientation_covariance=zeros,
                angular_velocity=vector(x=0.0, y=0.0, z=0.0),
                angular_velocity_covariance=zeros,
                linear_acceleration=vector(x=0.0, y=0.0, z=9.8),
                linear_acceleration_covariance=zeros,
            )
            log += 1
            writer.write("/imu/data_raw", log * 1e-3, imu)
            if has_mag[k]:
                f = fields[k]
                mag = types[MAG_TYPE](
                    header=header,
                    magnetic_field=vector(x=f[0], y=f[1], z=f[2]),
                    magnetic_field_covariance=zeros,
                )
                log += 1
                writer.write("/imu/mag", log * 1e-3, mag)
    with ImuBagReader(tmp_path / "bag") as reader:
        return np.concatenate([b.mag_t for b in reader.blocks()])


def _live_pairing(
    stamps: np.ndarray, fields: np.ndarray, has_mag: np.ndarray, mag_lead: list[int]
) -> np.ndarray:
    """MagPairing when the magnetometer callbacks run ``mag_lead[k]`` messages early.

    The executor may take a backlog of magnetometer messages before the IMU messages
    published between them (a magnetometer message is never taken after the IMU message
    published after it: the subscription order guarantees that).
    """
    n = stamps.shape[0]
    mags = [k for k in range(n) if has_mag[k]]
    pairing = MagPairing()
    out = np.empty((n, 3))
    taken = 0
    for k in range(n):
        # Before IMU sample k, every magnetometer message of samples < k has been taken, and
        # maybe some more (published later, taken early).
        due = sum(1 for j in mags if j < k)
        early = min(len(mags), due + mag_lead[k])
        while taken < early:
            j = mags[taken]
            pairing.add(float(stamps[j]), fields[j])
            taken += 1
        out[k] = pairing.take(float(stamps[k]))
    return out


def test_pairing_in_publishing_order_is_the_bag_readers(tmp_path: Path) -> None:
    stamps, fields, has_mag = _stream(300, seed=1)
    live = _live_pairing(stamps, fields, has_mag, [0] * 300)
    np.testing.assert_array_equal(live, _bag_pairing(tmp_path, stamps, fields, has_mag))
    # The field of sample k goes to sample k + 1 (the first IMU message recorded after it).
    assert np.isnan(live[0]).all()
    k = int(np.flatnonzero(has_mag[:-1])[0])
    np.testing.assert_array_equal(live[k + 1], fields[k])


@settings(max_examples=30, deadline=None)
@given(st.lists(st.integers(min_value=0, max_value=5), min_size=120, max_size=120))
def test_pairing_does_not_depend_on_how_far_magnetometer_callbacks_run_ahead(
    lead: list[int],
) -> None:
    stamps, fields, has_mag = _stream(120, seed=2)
    expected = _live_pairing(stamps, fields, has_mag, [0] * 120)
    np.testing.assert_array_equal(_live_pairing(stamps, fields, has_mag, lead), expected)


def test_a_field_goes_to_the_first_imu_sample_stamped_after_it_and_a_newer_one_wins() -> None:
    pairing = MagPairing()
    a, b, c = np.full(3, 1.0), np.full(3, 2.0), np.full(3, 3.0)
    assert np.isnan(pairing.take(10.0)).all()
    pairing.add(10.0, a)
    pairing.add(10.5, b)
    assert np.isnan(pairing.take(10.0)).all(), "not for the IMU sample of its own stamp"
    np.testing.assert_array_equal(pairing.take(11.0), b)
    assert np.isnan(pairing.take(12.0)).all(), "the older one was replaced, not kept"
    pairing.add(13.0, c)
    np.testing.assert_array_equal(pairing.take(13.5), c)
    assert (pairing.received, pairing.attached) == (3, 2)


def test_the_rclpy_fallback_decodes_as_the_fast_decoder() -> None:
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import Imu

    from inalign_nodes import cdr
    from inalign_nodes.node_support import _deserialised

    message = Imu()
    message.header.frame_id = "imu_link"
    message.header.stamp.sec, message.header.stamp.nanosec = 1_765_000_000, 123_456_789
    message.angular_velocity.x, message.linear_acceleration.z = 0.01, 9.81
    message.orientation_covariance[4] = -1.0
    raw = serialize_message(message)
    fast = cdr.MessageDecoder("sensor_msgs/msg/Imu")(raw)
    assert fast is not None
    assert _deserialised(raw, Imu) == fast


def test_the_filter_nodes_spin_the_events_executor_unless_told_otherwise(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.utilities import try_shutdown

    from inalign_nodes.node_support import make_executor

    context = Context()
    rclpy.init(context=context)
    try:
        monkeypatch.delenv("INALIGN_EXECUTOR", raising=False)
        events = make_executor(context)
        assert type(events).__name__ == "EventsExecutor"
        events.shutdown()
        monkeypatch.setenv("INALIGN_EXECUTOR", "single")
        single = make_executor(context)
        assert isinstance(single, SingleThreadedExecutor)
        single.shutdown()
    finally:
        try_shutdown(context=context)


@pytest.mark.parametrize("ending", ["stop", "context shutdown"])
def test_spinning_ends_on_stop_and_on_the_contexts_shutdown(ending: str) -> None:
    import threading

    import rclpy
    from rclpy.context import Context

    from inalign_nodes.node_support import make_executor, spin

    context = Context()
    rclpy.init(context=context)
    node = rclpy.create_node("spun", context=context)
    executor = make_executor(context)
    executor.add_node(node)
    stop = threading.Event()
    thread = threading.Thread(target=spin, args=(executor, stop))
    thread.start()
    try:
        thread.join(0.3)
        assert thread.is_alive()
        if ending == "stop":
            stop.set()
        else:
            rclpy.shutdown(context=context)
        thread.join(2.0)
        assert not thread.is_alive()
        assert stop.is_set()
    finally:
        stop.set()
        thread.join(2.0)
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=context)


# The restarted driver: a process of its own (discovery across processes takes far longer
# than its first burst), with a short history (what a writer still holds when a reader
# matches may reach it).
_RESTARTED_DRIVER = """
import sys, time, rclpy
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Imu
first, burst, later = (int(a) for a in sys.argv[1:4])
rclpy.init()
node = rclpy.create_node("driver")
qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE)
publisher = node.create_publisher(Imu, "imu/data_raw", qos)
message = Imu()
for k in range(first, first + burst + later):
    if k == first + burst:
        deadline = time.monotonic() + 30.0
        while publisher.get_subscription_count() == 0 and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.05)
    message.header.stamp.sec = k
    publisher.publish(message)
time.sleep(1.0)
"""


@pytest.mark.parametrize("executor_kind", ["events", "single"])
def test_messages_a_restarted_publisher_sent_before_it_was_matched_count_as_lost(
    executor_kind: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A driver restarted while the filters run: its first messages go out before the
    filters' subscriptions have matched it, and no middleware event reports them."""
    import subprocess
    import sys
    import time

    import rclpy
    from rclpy.context import Context
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Imu

    from inalign_nodes.node_support import QosEvents, SensorSubscriptions, make_executor

    monkeypatch.setenv("INALIGN_EXECUTOR", executor_kind)
    before = 300  # the first driver ran longer than the restarted one did before it matched
    context = Context()
    rclpy.init(context=context)
    listener = rclpy.create_node("filter", context=context)
    events = QosEvents(listener)
    stamps: list[float] = []
    SensorSubscriptions(listener, lambda t, *_: stamps.append(t), MagPairing(), events)
    executor = make_executor(context)
    executor.add_node(listener)

    def spin_until(done: Callable[[], bool]) -> None:
        deadline = time.monotonic() + 30.0
        while not done() and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.02)

    restarted: subprocess.Popen[bytes] | None = None
    try:
        first = rclpy.create_node("driver", context=context)
        publisher = first.create_publisher(
            Imu,
            "imu/data_raw",
            QoSProfile(
                history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE
            ),
        )
        spin_until(lambda: publisher.get_subscription_count() > 0)
        message = Imu()
        for k in range(before):
            message.header.stamp.sec = k
            publisher.publish(message)
        spin_until(lambda: len(stamps) == before)
        first.destroy_node()
        burst, later = 200, 20
        restarted = subprocess.Popen(
            [sys.executable, "-c", _RESTARTED_DRIVER, str(before), str(burst), str(later)]
        )
        published = before + burst + later
        spin_until(lambda: len(stamps) + events.lost >= published)
        restarted.wait(timeout=60.0)
        assert stamps[:before] == [float(k) for k in range(before)]
        assert events.lost >= 1, "the restarted driver's first messages all arrived"
        assert len(stamps) + events.lost == published
    finally:
        if restarted is not None and restarted.poll() is None:
            restarted.kill()
            restarted.wait()
        executor.shutdown()
        listener.destroy_node()
        rclpy.try_shutdown(context=context)


def _info(seq: int, source_ns: int) -> dict[str, int]:
    return {"publication_sequence_number": seq, "source_timestamp": source_ns}


def test_sequence_numbers_count_what_a_subscription_missed() -> None:
    from types import SimpleNamespace

    from inalign_nodes.node_support import MissedMessages

    events = SimpleNamespace(lost=0)
    missed = MissedMessages(events)  # type: ignore[arg-type]
    created, ms = missed._since_ns, 1_000_000
    # The first publisher was there before: 1000 messages, the last 50 of them (0.5 s at
    # 100 Hz) after the subscription was created, are not here.
    for k in range(1001, 1006):
        missed.see(_info(k, created + 500 * ms + (k - 1001) * 10 * ms))
    assert events.lost == 50
    missed.see(_info(1009, created + 600 * ms))  # three lost on the way
    assert events.lost == 53
    # A restarted publisher: numbers start over, all it sent before its 7th were missed.
    missed.see(_info(7, created + 5000 * ms))
    assert events.lost == 59
    # Another one, matched after the last message: its first here has a higher number.
    missed.matched(SimpleNamespace(total_count=1))  # type: ignore[arg-type]
    missed.see(_info(20, created + 9000 * ms))
    assert events.lost == 78
    missed.see(_info(21, created + 9010 * ms))  # and goes on
    assert events.lost == 78
