"""Starting again: a newer result while navigating, a stream that starts again, nodes and replay.

Crafted messages go from a test publisher into alignment_node and strapdown_node (no
driver), as in test_bad_samples; the same samples, written as a recording, go through
`inalign replay`.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from nav_msgs.msg import Odometry
from node_harness import ALIGNMENT, T0, Harness, Samples, at_rest, fake_tf2_ros
from rclpy.serialization import deserialize_message
from rosbags.highlevel import AnyReader
from sensor_msgs.msg import Imu
from std_srvs.srv import Trigger

from inalign_nodes import cdr, cli
from inalign_nodes.bagio import IMU_TYPE, MAG_TYPE, BagWriter, typestore
from inalign_nodes.conversions import row_of


def _stamp(message: Any) -> float:
    return float(message.header.stamp.sec) + float(message.header.stamp.nanosec) * 1e-9


def _assert_increasing(stamps: list[float], topic: str) -> None:
    steps = np.diff(stamps)
    assert np.all(steps > 0.0), f"{topic}: {int(np.count_nonzero(steps <= 0.0))} stamps go back"


def test_a_newer_result_while_navigating_takes_over_and_no_stamp_goes_back(
    monkeypatch: pytest.MonkeyPatch, capfd: pytest.CaptureFixture[str]
) -> None:
    transforms = fake_tf2_ros(monkeypatch)
    h = Harness(strapdown=True)
    try:
        strapdown = h.strapdown
        assert strapdown is not None and strapdown.tf is not None
        imu_data: list[Imu] = []
        h.feeder.create_subscription(Imu, "imu/data", imu_data.append, 1000)
        assert h.spin_until(lambda: strapdown.pub_imu.get_subscription_count() == 1)
        rest = at_rest(9.0)
        h.feed(rest.take(rest.t < T0 + 4.0))
        assert h.spin_until(lambda: bool(h.results) and bool(h.odometry)), "no navigation"
        # alignment/restart while navigating at rest: a second result 3 s later.
        client = h.feeder.create_client(Trigger, "alignment/restart")
        future = client.call_async(Trigger.Request())
        assert h.spin_until(future.done) and future.result().success
        h.feed(rest.take(rest.t >= T0 + 4.0))
        assert h.spin_until(lambda: len(h.results) == 2), "no second result"
        h.spin_for(0.3)
        first, second = (_stamp(m) for m in h.results)
        assert T0 + 4.0 < second < T0 + 9.0

        odometry = [_stamp(m) for m in h.odometry]
        _assert_increasing(odometry, "odometry/ins")
        _assert_increasing([_stamp(m) for m in imu_data], "imu/data")
        _assert_increasing([_stamp(t) for t in transforms], "/tf")
        # Every sample after the first result published once, across the take-over.
        after = rest.t[rest.t > first + 1e-6]
        np.testing.assert_allclose(odometry, after, rtol=0.0, atol=1e-6)
        _, values = h.status(strapdown)
        assert values["reinitialisations"] == "1" and values["results_received"] == "2"
        assert float(values["last_reinitialisation_result_s"]) == pytest.approx(second, abs=1e-6)
        present = float(values["last_reinitialisation_s"])
        assert second < present < T0 + 9.0
        # Both results from the same rest: the attitude hardly changes, the unit stays put.
        assert 0.0 <= float(values["last_attitude_change_deg"]) < 0.5
        assert float(values["last_position_change_m"]) < 0.01
        assert float(values["navigation_start_s"]) == pytest.approx(second, abs=1e-6)
        logged = [
            line
            for line in capfd.readouterr().err.splitlines()
            if "navigation re-initialised from it at" in line
        ]
        assert len(logged) == 1 and "attitude changed" in logged[0], logged
    finally:
        h.close()


def _write_bag(path: Path, samples: Samples) -> None:
    """The samples as gx2_node publishes them (each IMU message, then its magnetometer
    message), recorded in that order whatever their stamps."""
    n = samples.t.shape[0]
    imu = np.zeros((n, 37))
    imu[:, 4] = -1.0
    imu[:, 13:16] = samples.w
    imu[:, 25:28] = samples.f
    mag = np.zeros((n, 12))
    mag[:, 0:3] = samples.m
    imu_block = cdr.encode(cdr.layout(IMU_TYPE, "imu_link"), samples.t, imu)
    mag_block = cdr.encode(cdr.layout(MAG_TYPE, "imu_link"), samples.t, mag)
    with BagWriter(path) as writer:
        writer.add_topic("/imu/data_raw", IMU_TYPE)
        writer.add_topic("/imu/mag", MAG_TYPE)
        for i in range(n):
            writer.write_raw("/imu/data_raw", 1.0 + 2e-3 * i, imu_block[i].tobytes())
            writer.write_raw("/imu/mag", 1.0 + 2e-3 * i + 1e-3, mag_block[i].tobytes())


def _bag_rows(path: Path, topic: str, message_type: Any) -> list[tuple[float, np.ndarray]]:
    with AnyReader([path], default_typestore=typestore()) as reader:
        connections = [c for c in reader.connections if c.topic == topic]
        messages = [
            deserialize_message(bytes(raw), message_type)
            for _, _, raw in reader.messages(connections)
        ]
    return [(_stamp(m), row_of(m)) for m in messages]


def test_a_stream_that_starts_again_gives_the_nodes_and_the_replay_the_same_results(
    tmp_path: Path,
) -> None:
    # Aligned and navigating; then the stamps jump back 15 min (a looping source).
    first = at_rest(6.0, seed=3)
    again = at_rest(6.0, seed=4)
    again.t = again.t - 900.0
    stream = Samples(
        *(
            np.concatenate([a, b])
            for a, b in zip(vars(first).values(), vars(again).values(), strict=True)
        )
    )
    h = Harness(strapdown=True)
    try:
        # The alignment node listens to imu/mag again from the jump on: the rest once it
        # does (a source in real time gives it the time, this one is faster).
        n = first.t.shape[0] + 1
        h.feed(stream.take(np.arange(n)))
        assert h.spin_until(lambda: h.pub_mag.get_subscription_count() == 2)
        h.feed(stream.take(np.arange(n, stream.t.shape[0])))
        assert h.spin_until(lambda: len(h.results) == 2), "no result after the jump"
        h.spin_for(0.3)
        live_results = [(_stamp(m), row_of(m)) for m in h.results]
        live_odometry = [(_stamp(m), row_of(m)) for m in h.odometry]
        strapdown = h.strapdown
        assert strapdown is not None
        _, nav = h.status(strapdown)
        _, align = h.status(h.alignment)
    finally:
        h.close()
    assert nav["resets"] == "1" and align["restarts"] == "1"

    _write_bag(tmp_path / "stream", stream)
    params = tmp_path / "params.yaml"
    params.write_text(json.dumps({"alignment_node": {"ros__parameters": ALIGNMENT}}))
    code = cli.main(
        ["replay", str(tmp_path / "stream"), "-o", str(tmp_path / "out"), "--params", str(params)]
    )
    assert code == 0
    doc = json.loads((tmp_path / "out" / "alignment.json").read_text())
    ((restart),) = doc["restarts"]
    assert restart["stamp_s"] == pytest.approx(again.t[0], abs=1e-6)
    assert restart["before"]["status"] == "aligned"

    replayed = _bag_rows(tmp_path / "out" / "bag", "/alignment/result", Imu)
    assert [s for s, _ in replayed] == [s for s, _ in live_results]
    for (_, row), (_, live) in zip(replayed, live_results, strict=True):
        np.testing.assert_allclose(row, live, rtol=1e-9, atol=1e-15)
    odometry = _bag_rows(tmp_path / "out" / "bag", "/odometry/ins", Odometry)
    assert [s for s, _ in odometry] == [s for s, _ in live_odometry]
    # Both stretches navigated: before the jump and after it.
    assert odometry[0][0] > T0 and odometry[-1][0] < T0 - 890.0
    for (_, row), (_, live) in zip(odometry, live_odometry, strict=True):
        np.testing.assert_allclose(row, live, rtol=1e-9, atol=1e-12)
