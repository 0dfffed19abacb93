"""`inalign replay` over the samples the live graph consumed gives the live graph's numbers.

The emulated GX2 stalls for a second early in the rest: the live alignment fails that
attempt and aligns at the rest after it by itself, and so does the replay.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from live_graph import FAST_ALIGNMENT, LiveGraph, scenario_source, stamp_s
from nav_msgs.msg import Odometry
from rclpy.serialization import deserialize_message, serialize_message
from rosbags.highlevel import AnyReader
from sensor_msgs.msg import Imu

from gx2_driver.emulator import Faults
from inalign_core import simulate as sim
from inalign_nodes import cli
from inalign_nodes.bagio import IMU_TYPE, MAG_TYPE, BagWriter, typestore
from inalign_nodes.conversions import row_of

# A GX2-class unit with its noise and biases (seeded), resting, then swinging.
SCENARIO = sim.make_scenario(
    "static-pendulum", rest_s=12.0, duration_s=30.0, roll_deg=-3.0, pitch_deg=1.0, yaw_deg=-60.0
)
# Nothing sent for a second of device time, 2 s into the rest.
STALL = Faults(stall_at_s=2.0, stall_s=1.0)
SPEED = 2.0
NAVIGATED = 400  # odometry messages to compare: into the swing


def _write_params(path: Path) -> Path:
    # The site once, for both nodes (as the shipped file has it); each node's own after it.
    document = {
        "/**": {"ros__parameters": {"latitude_deg": 45.0, "longitude_deg": 9.0, "height_m": 100.0}},
        "alignment_node": {"ros__parameters": FAST_ALIGNMENT},
        "strapdown_node": {"ros__parameters": {"buffer_s": 5.0}},
    }
    path.write_text(yaml.safe_dump(document))
    return path


def _write_input_bag(path: Path, raw: list[Any], mag: list[Any]) -> None:
    """The consumed samples in publishing order (gx2_node: each IMU message, then its mag)."""
    messages = [(stamp_s(m), 0, m) for m in raw] + [(stamp_s(m), 1, m) for m in mag]
    messages.sort(key=lambda item: (item[0], item[1]))
    with BagWriter(path) as writer:
        writer.add_topic("/imu/data_raw", IMU_TYPE)
        writer.add_topic("/imu/mag", MAG_TYPE)
        for i, (_, kind, message) in enumerate(messages):
            topic = "/imu/mag" if kind else "/imu/data_raw"
            writer.write_raw(topic, 1.0 + i * 1e-6, serialize_message(message))


def _bag_rows(path: Path, topic: str, message_type: Any) -> dict[float, np.ndarray]:
    """Stamp -> float fields of each message of a topic (decoded by rclpy, as a node would)."""
    rows: dict[float, np.ndarray] = {}
    with AnyReader([path], default_typestore=typestore()) as reader:
        connections = [c for c in reader.connections if c.topic == topic]
        for _, _, raw in reader.messages(connections=connections):
            message = deserialize_message(bytes(raw), message_type)
            rows[stamp_s(message)] = row_of(message)
    return rows


def test_replay_of_the_consumed_samples_reproduces_the_live_result_and_odometry(
    tmp_path: Path,
) -> None:
    params_file = _write_params(tmp_path / "params.yaml")
    with LiveGraph(
        tmp_path, scenario_source(SCENARIO, seed=7), SPEED, params_file=params_file, faults=STALL
    ) as graph:
        got = graph.probe_data
        graph.spin_until(lambda: bool(got.result) and len(got.odometry) >= NAVIGATED, 60.0)
        graph.stop_source()
        consumed_align = graph.alignment.imu_messages
        consumed_nav = graph.strapdown.imu_messages
        live_result = graph.alignment.aligner.result
        # The /** section reached both nodes (100 m is not the default height).
        assert graph.alignment.aligner.config.h_m == graph.strapdown.config.h_m == 100.0
    assert got.result, "the live graph published no alignment/result"
    assert live_result is not None and live_result.aligned
    # The stall failed one attempt; the next rest aligned by itself.
    assert live_result.failed_attempts == 1
    assert live_result.failures[0].reason.startswith("gap in the data at ")
    # The recording holds exactly what both nodes consumed.
    assert consumed_align == consumed_nav == len(got.raw), (consumed_align, consumed_nav)

    _write_input_bag(tmp_path / "input", got.raw, got.mag)
    out = tmp_path / "replay"
    status = cli.main(
        ["replay", str(tmp_path / "input"), "-o", str(out), "--params", str(params_file)]
    )
    assert status == 0
    document = json.loads((out / "alignment.json").read_text())
    assert document["status"] == "aligned"
    assert document["failed_attempts"] == 1
    assert document["failures"] == [f.to_dict() for f in live_result.failures]
    assert document["input"]["imu_messages"] == len(got.raw)
    assert document["parameters"]["height_m"] == 100.0

    # The same alignment: attitude, biases and their covariances.
    replayed = _bag_rows(out / "bag", "/alignment/result", Imu)
    assert len(replayed) == 1
    ((replay_stamp, replay_row),) = replayed.items()
    live = got.result[0]
    assert replay_stamp == stamp_s(live)
    np.testing.assert_allclose(replay_row, row_of(live), rtol=1e-9, atol=1e-15)
    assert document["static_window"]["end"] == live_result.window_end_s
    np.testing.assert_allclose(
        document["attitude"]["quaternion_xyzw"],
        [live.orientation.x, live.orientation.y, live.orientation.z, live.orientation.w],
        rtol=0,
        atol=1e-12,
    )

    # The same navigation, message by message at equal stamps.
    replay_odometry = _bag_rows(out / "bag", "/odometry/ins", Odometry)
    live_odometry = got.odometry[:NAVIGATED]
    assert len(live_odometry) == NAVIGATED
    for message in live_odometry:
        stamp = stamp_s(message)
        assert stamp in replay_odometry, f"no replayed odometry at {stamp}"
        np.testing.assert_allclose(replay_odometry[stamp], row_of(message), rtol=1e-9, atol=1e-12)
    # ... and that covers the swing, not only the rest.
    roll_rates = [abs(m.twist.twist.angular.x) for m in live_odometry]
    assert max(roll_rates) > 0.2, "the compared odometry never left the rest"
