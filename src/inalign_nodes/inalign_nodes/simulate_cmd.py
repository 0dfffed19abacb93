"""`inalign simulate SCENARIO -o BAG`: a simulated recording with truth, as a rosbag2."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from inalign_core.rotation import quat_to_xyzw
from inalign_core.simulate import SCENARIOS, SENSOR_MODELS, Simulation, iter_simulation
from inalign_core.simulate import make_scenario as core_make_scenario
from inalign_nodes import cdr
from inalign_nodes.bagio import IMU_TYPE, MAG_TYPE, POSE_TYPE, TRUTH_KEY, BagWriter
from inalign_nodes.cli import output_path

IMU_TOPIC = "/imu/data_raw"
MAG_TOPIC = "/imu/mag"
TRUTH_TOPIC = "/truth/pose"
FRAME_ID = "imu_link"
TRUTH_FRAME_ID = "odom"  # the local ENU frame whose origin is the start


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "simulate",
        help="write a simulated recording with truth",
        description="Simulate an IMU with magnetometer on a scenario and write a rosbag2 with "
        f"{IMU_TOPIC}, {MAG_TOPIC} and {TRUTH_TOPIC}; the true sensor errors go into the "
        f"bag's metadata custom data under {TRUTH_KEY}.",
    )
    p.add_argument(
        "scenario",
        choices=sorted(SCENARIOS),
        metavar="SCENARIO",
        help=f"one of: {', '.join(sorted(SCENARIOS))}",
    )
    p.add_argument("-o", "--output", required=True, type=Path, metavar="BAG")
    p.add_argument("--duration", type=float, metavar="S", help="length, s")
    p.add_argument("--rest", type=float, metavar="S", help="initial rest, s")
    p.add_argument("--rate", type=float, metavar="HZ", help="sample rate, Hz")
    p.add_argument("--latitude", type=float, metavar="DEG")
    p.add_argument("--longitude", type=float, metavar="DEG")
    p.add_argument("--height", type=float, metavar="M")
    p.add_argument("--roll", type=float, metavar="DEG", help="initial roll (REP-103)")
    p.add_argument("--pitch", type=float, metavar="DEG")
    p.add_argument("--yaw", type=float, metavar="DEG", help="initial ENU yaw (0 = east)")
    p.add_argument("--declination", type=float, metavar="DEG", help="magnetic declination")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--ideal", action="store_true", help="no sensor errors at all")
    p.add_argument("--imu", default="gx2", choices=sorted(SENSOR_MODELS), help="sensor preset")
    p.add_argument("--storage", default="mcap", choices=["mcap", "sqlite3"])
    p.set_defaults(run=run)


_OPTION_FIELDS = {
    "duration": "duration_s",
    "rest": "rest_s",
    "rate": "rate_hz",
    "latitude": "lat_deg",
    "longitude": "lon_deg",
    "height": "height_m",
    "roll": "roll_deg",
    "pitch": "pitch_deg",
    "yaw": "yaw_deg",
    "declination": "declination_deg",
}


def scenario_from_args(args: argparse.Namespace) -> Any:
    overrides = {
        field: getattr(args, option)
        for option, field in _OPTION_FIELDS.items()
        if getattr(args, option) is not None
    }
    return core_make_scenario(args.scenario, **overrides)


def write_chunk(writer: BagWriter, chunk: Simulation) -> None:
    """Write one chunk's three topics, block-encoded (see :mod:`inalign_nodes.cdr`)."""
    n = chunk.stamps.shape[0]
    imu = np.zeros((n, 37))
    imu[:, 4] = -1.0  # orientation_covariance[0]: no orientation in imu/data_raw
    imu[:, 13:16] = chunk.gyro_rad_s
    imu[:, 25:28] = chunk.accel_m_s2
    mag = np.zeros((n, 12))
    mag[:, 0:3] = chunk.mag_t
    pose = np.empty((n, 7))
    pose[:, 0:3] = chunk.truth.pos_enu_m
    pose[:, 3:7] = quat_to_xyzw(chunk.truth.q_enu_flu)
    blocks = (
        (IMU_TOPIC, cdr.encode(cdr.layout(IMU_TYPE, FRAME_ID), chunk.stamps, imu)),
        (MAG_TOPIC, cdr.encode(cdr.layout(MAG_TYPE, FRAME_ID), chunk.stamps, mag)),
        (TRUTH_TOPIC, cdr.encode(cdr.layout(POSE_TYPE, TRUTH_FRAME_ID), chunk.stamps, pose)),
    )
    for i in range(n):
        stamp = float(chunk.stamps[i])
        for topic, block in blocks:
            writer.write_raw(topic, stamp, block[i].tobytes())


def run(args: argparse.Namespace) -> int:
    scenario = scenario_from_args(args)
    with output_path(args.output) as target, BagWriter(target, storage=args.storage) as writer:
        writer.add_topic(IMU_TOPIC, IMU_TYPE)
        writer.add_topic(MAG_TOPIC, MAG_TYPE)
        writer.add_topic(TRUTH_TOPIC, POSE_TYPE)
        metadata: dict[str, Any] | None = None
        for chunk in iter_simulation(scenario, imu=args.imu, seed=args.seed, ideal=args.ideal):
            if metadata is None:
                metadata = chunk.metadata()
            write_chunk(writer, chunk)
        writer.set_custom_data(TRUTH_KEY, json.dumps(metadata, allow_nan=False))
    duration = scenario.n_samples / scenario.rate_hz
    print(
        f"wrote {args.output}: {scenario.name}, {scenario.n_samples} samples at "
        f"{scenario.rate_hz:g} Hz ({duration:g} s), imu {args.imu if not args.ideal else 'ideal'}"
        f", seed {args.seed}"
    )
    return 0
