"""`inalign simulate SCENARIO -o BAG`: a simulated recording with truth, as a rosbag2."""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from inalign_core.rotation import quat_to_xyzw
from inalign_core.simulate import (
    SCENARIOS,
    SENSOR_MODELS,
    Scenario,
    SensorErrorModel,
    SensorErrors,
    Simulation,
    iter_simulation,
)
from inalign_core.simulate import make_scenario as core_make_scenario
from inalign_nodes import cdr
from inalign_nodes.bagio import IMU_TYPE, MAG_TYPE, POSE_TYPE, TRUTH_KEY, BagWriter
from inalign_nodes.calibration_io import write_calibration
from inalign_nodes.cli import CliError, output_path

IMU_TOPIC = "/imu/data_raw"
MAG_TOPIC = "/imu/mag"
TRUTH_TOPIC = "/truth/pose"
FRAME_ID = "imu_link"
TRUTH_FRAME_ID = "odom"  # the local ENU frame whose origin is the start
_T_PER_UT = 1e-6


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "simulate",
        help="write a simulated recording with truth",
        description="Simulate an IMU with magnetometer on a scenario and write a rosbag2 with "
        f"{IMU_TOPIC}, {MAG_TOPIC} and {TRUTH_TOPIC}; the true sensor errors go into the "
        f"bag's metadata custom data under {TRUTH_KEY} (with the exact calibration, and the "
        "reported one: what a good but imperfect magnetometer calibration leaves). The "
        "declination given is the true one; tell the filter another to see its error.",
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
    p.add_argument(
        "--declination", type=float, metavar="DEG", help="true magnetic declination, east positive"
    )
    p.add_argument(
        "--turn", type=float, metavar="DEG", help="turn angle (turns, stop-turn-go), + = left"
    )
    p.add_argument(
        "--stop", type=float, metavar="S", help="stop length (stop-and-go, stop-turn-go), s"
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--ideal", action="store_true", help="no sensor errors at all")
    p.add_argument("--imu", default="gx2", choices=sorted(SENSOR_MODELS), help="sensor preset")
    p.add_argument(
        "--mag-residual-hard-iron",
        type=float,
        metavar="UT",
        help="sigma per axis of the hard iron the reported calibration leaves, uT "
        "(preset: gx2 0.3, tactical 0.1)",
    )
    p.add_argument(
        "--mag-residual-soft-iron",
        type=float,
        metavar="F",
        help="sigma of the soft iron it leaves, a fraction (preset: gx2 0.005, tactical 0.001)",
    )
    p.add_argument(
        "--mag-disturbance",
        type=float,
        metavar="UT",
        help="sigma per ENU axis of the local field disturbance (Gauss-Markov), uT "
        "(stop-turn-go 0.3, the others 0)",
    )
    p.add_argument(
        "--mag-disturbance-tau",
        type=float,
        metavar="S",
        help="correlation time of the disturbance, s (60)",
    )
    p.add_argument(
        "--calibration-out",
        type=Path,
        metavar="FILE",
        help="also write the reported calibration: the YAML file `inalign replay "
        "--calibration` reads (mag with the residuals, gyro and accel exact)",
    )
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
    "turn": "turn_deg",
    "stop": "stop_s",
}
# option -> (field, factor to SI, whether 0 is allowed): the magnetic options of the sensor
# model and of the scenario
_MODEL_OPTIONS = {
    "mag_residual_hard_iron": ("mag_residual_hard_iron_sigma_t", _T_PER_UT, True),
    "mag_residual_soft_iron": ("mag_residual_soft_iron_sigma", 1.0, True),
}
_DISTURBANCE_OPTIONS = {
    "mag_disturbance": ("mag_disturbance_sigma_t", _T_PER_UT, True),
    "mag_disturbance_tau": ("mag_disturbance_tau_s", 1.0, False),
}


def _option(name: str) -> str:
    return "--" + name.replace("_", "-")


def _si_values(
    args: argparse.Namespace, options: dict[str, tuple[str, float, bool]]
) -> dict[str, float]:
    """The given options as fields in SI units; a value out of range is refused."""
    values: dict[str, float] = {}
    for option, (field, factor, zero_allowed) in options.items():
        value = getattr(args, option)
        if value is None:
            continue
        if not (math.isfinite(value) and (value > 0.0 or (zero_allowed and value == 0.0))):
            bound = ">= 0" if zero_allowed else "> 0"
            raise CliError(f"{_option(option)} must be a number {bound}, got {value}")
        values[field] = value * factor
    return values


def scenario_from_args(args: argparse.Namespace) -> Scenario:
    overrides: dict[str, Any] = {
        field: getattr(args, option)
        for option, field in _OPTION_FIELDS.items()
        if getattr(args, option) is not None
    }
    overrides.update(_si_values(args, _DISTURBANCE_OPTIONS))
    return core_make_scenario(args.scenario, **overrides)


def sensor_model_from_args(args: argparse.Namespace) -> SensorErrorModel | None:
    """The preset with the residual options applied (it keeps the preset's name, so the
    bag's metadata still names what it was built on); None with --ideal."""
    overrides: dict[str, Any] = _si_values(args, _MODEL_OPTIONS)
    if args.ideal:
        if overrides:
            given = ", ".join(_option(o) for o in _MODEL_OPTIONS if getattr(args, o) is not None)
            raise CliError(f"--ideal has no sensor errors to set: drop {given}")
        return None
    return dataclasses.replace(SENSOR_MODELS[args.imu](), **overrides)


def _calibration_path(args: argparse.Namespace) -> Path | None:
    """--calibration-out, refused where writing it would clash with the bag."""
    path: Path | None = args.calibration_out
    if path is None:
        return None
    bag = args.output.resolve()
    target = path.resolve()
    if target == bag or bag in target.parents:
        raise CliError(f"--calibration-out {path}: must be outside the bag {args.output}")
    return target


def write_reported_calibration(path: Path, errors: SensorErrors, note: str) -> None:
    """The reported calibration as the calibration file, under a comment saying what it is."""
    write_calibration(errors.reported_calibration(), path)
    header = (
        f"# inalign simulate ({note}): the reported calibration, what a good but imperfect\n"
        "# calibration of the simulated unit leaves (mag with its residuals; gyro and accel\n"
        f"# exact). The exact one is in the bag's metadata ({TRUTH_KEY}:\n"
        "# sensor_errors.exact_calibration).\n"
    )
    path.write_text(header + path.read_text(encoding="utf-8"), encoding="utf-8")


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
    model = sensor_model_from_args(args)
    calibration_path = _calibration_path(args)
    imu_name = "ideal" if model is None else args.imu
    with contextlib.ExitStack() as stack:
        target = stack.enter_context(output_path(args.output))
        # Staged like the bag, so that a failed run leaves neither (and an existing file is
        # refused before any work).
        cal = stack.enter_context(output_path(calibration_path)) if calibration_path else None
        writer = stack.enter_context(BagWriter(target, storage=args.storage))
        writer.add_topic(IMU_TOPIC, IMU_TYPE)
        writer.add_topic(MAG_TOPIC, MAG_TYPE)
        writer.add_topic(TRUTH_TOPIC, POSE_TYPE)
        metadata: dict[str, Any] | None = None
        imu: str | SensorErrorModel = args.imu if model is None else model
        for chunk in iter_simulation(scenario, imu=imu, seed=args.seed, ideal=args.ideal):
            if metadata is None:
                metadata = chunk.metadata()
                # The distribution the errors were drawn from (the options change it).
                metadata["sensor_model"] = None if model is None else dataclasses.asdict(model)
                if cal is not None:
                    note = f"{scenario.name}, imu {imu_name}, seed {args.seed}"
                    write_reported_calibration(cal, chunk.sensor_errors, note)
            write_chunk(writer, chunk)
        writer.set_custom_data(TRUTH_KEY, json.dumps(metadata, allow_nan=False))
    duration = scenario.n_samples / scenario.rate_hz
    written = f", calibration {args.calibration_out}" if calibration_path is not None else ""
    print(
        f"wrote {args.output}: {scenario.name}, {scenario.n_samples} samples at "
        f"{scenario.rate_hz:g} Hz ({duration:g} s), imu {imu_name}, seed {args.seed}{written}"
    )
    return 0
