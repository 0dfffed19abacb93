"""The nodes' parameters, declared once: ROS descriptors, parameter files, core configurations.

The alignment and strapdown nodes declare their parameters from the specs below, and
`inalign replay --params FILE` reads the same ROS parameter file through the same specs and
turns them into the same core objects (:func:`aligner_config`, :func:`noise_model`,
:func:`nav_session_config`), so a replay runs with exactly the live graph's settings.
Angles are in degrees and noise in the inertial convention (deg/√h, m/s/√h, deg/h, mg), as
`inalign allan` writes them; the conversion to SI happens here, once.

What the two filter nodes share (the site, the mode, the noise model, the detector) is
written once, in a `/**` section of the parameter file, which ROS 2 gives to every node;
each node's own section holds what is only its own. :func:`load_parameter_file` reads a file
as rclpy does and refuses what rclpy would silently ignore (a misspelt section or key).
"""

from __future__ import annotations

import difflib
import fnmatch
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from inalign_core.alignment import MODES, AlignerConfig
from inalign_core.imu import Calibration, NoiseModel
from inalign_core.pipeline import NavSessionConfig
from inalign_nodes.calibration_io import read_calibration

GX2_NODE = "gx2_node"
ALIGNMENT_NODE = "alignment_node"
STRAPDOWN_NODE = "strapdown_node"
RECORDER_NODE = "inalign_recorder"
# rclpy declares these on every node.
ROS_PARAMETERS = frozenset({"use_sim_time", "start_type_description_service"})
# What gx2_node and inalign_recorder declare in their own modules (a test holds these names
# to the running nodes): a parameter file for the graph may set them too.
GX2_PARAMETERS = (
    "port",
    "baudrate",
    "record",
    "rate_hz",
    "frame_id",
    "use_enu_frame",
    "linear_acceleration_stddev",
    "angular_velocity_stddev",
    "magnetic_field_stddev",
    "orientation_stddev",
    "time_offset",
    "timestamp_source",
    "device_time_scale",
)
RECORDER_PARAMETERS = ("topics", "output", "storage")


class ParameterFileError(ValueError):
    """A parameter file or value that cannot be used (names the file, key and problem)."""


@dataclass(frozen=True)
class ParamSpec:
    """One parameter: name, default (its type is the parameter's type), range, text."""

    name: str
    default: Any
    description: str
    low: float | None = None
    high: float | None = None
    choices: tuple[str, ...] = ()
    read_only: bool = False


_GX2 = NoiseModel.gx2()
_DEG_H = 180.0 / math.pi * 3600.0


def _triple(values: np.ndarray, scale: float = 1.0) -> list[float]:
    return [float(v) * scale for v in values]


# The filter's noise parameters, as written by `inalign allan` (per axis x, y, z of the IMU).
NOISE_PARAMS = (
    ParamSpec(
        "gyro_arw_deg_sqrt_h",
        _triple(_GX2.gyro_arw_rad_sqrt_s, 180.0 / math.pi * 60.0),
        "gyro angle random walk, deg/sqrt(h)",
        0.0,
        1e3,
    ),
    ParamSpec(
        "gyro_bias_instability_deg_h",
        _triple(_GX2.gyro_bias_instability_rad_s, _DEG_H),
        "gyro bias instability (Gauss-Markov sigma), deg/h",
        0.0,
        1e5,
    ),
    ParamSpec(
        "gyro_bias_tau_s",
        _triple(_GX2.gyro_bias_tau_s),
        "gyro bias correlation time, s",
        1e-3,
        1e9,
    ),
    ParamSpec(
        "gyro_bias_sigma_deg_s",
        _triple(_GX2.gyro_bias_sigma_rad_s, 180.0 / math.pi),
        "turn-on gyro bias uncertainty (prior), deg/s",
        1e-9,
        100.0,
    ),
    ParamSpec(
        "accel_vrw_m_s_sqrt_h",
        _triple(_GX2.accel_vrw_m_s_sqrt_s, 60.0),
        "accelerometer velocity random walk, m/s/sqrt(h)",
        0.0,
        1e3,
    ),
    ParamSpec(
        "accel_bias_instability_mg",
        _triple(_GX2.accel_bias_instability_m_s2, 1e3 / 9.80665),
        "accelerometer bias instability (Gauss-Markov sigma), mg",
        0.0,
        1e4,
    ),
    ParamSpec(
        "accel_bias_tau_s",
        _triple(_GX2.accel_bias_tau_s),
        "accelerometer bias correlation time, s",
        1e-3,
        1e9,
    ),
    ParamSpec(
        "accel_bias_sigma_mg",
        _triple(_GX2.accel_bias_sigma_m_s2, 1e3 / 9.80665),
        "turn-on accelerometer bias uncertainty (prior), mg",
        1e-6,
        1e4,
    ),
)

COMMON_PARAMS = (
    ParamSpec("mode", "full", "aiding: coarse, paper or full", choices=MODES),
    ParamSpec("latitude_deg", 45.0, "latitude of the site, deg", -89.9, 89.9),
    ParamSpec("longitude_deg", 0.0, "longitude of the site, deg", -180.0, 180.0),
    ParamSpec("height_m", 0.0, "ellipsoidal height of the site, m", -1e4, 1e5),
    ParamSpec("declination_deg", 0.0, "magnetic declination, east positive, deg", -180.0, 180.0),
    ParamSpec("use_mag", True, "use the magnetometer for heading"),
    ParamSpec(
        "calibration_file", "", "sensor calibration YAML applied first ('' = none)", read_only=True
    ),
    ParamSpec(
        "filter_rate_hz",
        100.0,
        "EKF rate at rest (alignment; navigation when still), Hz",
        1.0,
        1000.0,
    ),
    ParamSpec("detector_window_s", 0.2, "static detector window, s", 0.01, 10.0),
    ParamSpec("detector_false_alarm", 1e-3, "static detector false-alarm probability", 1e-12, 0.5),
    ParamSpec("detector_margin", 1.0, "factor on the static detector threshold", 0.1, 1e3),
    ParamSpec("detector_bias_sigmas", 2.0, "gyro-bias sigmas the detector tolerates", 0.0, 100.0),
    ParamSpec("zupt_sigma_m_s", 0.01, "zero-velocity update sigma, m/s", 1e-6, 10.0),
    ParamSpec("mag_sigma_deg", 3.0, "magnetometer heading sigma per update, deg", 0.01, 90.0),
    ParamSpec("mag_rate_hz", 1.0, "magnetometer heading updates per second", 0.01, 100.0),
    ParamSpec(
        "mag_heading_bias_sigma_deg",
        2.0,
        "how far the magnetic reference itself may be off (residual iron, declination), deg",
        0.01,
        180.0,
    ),
    ParamSpec(
        "mag_heading_bias_tau_s",
        600.0,
        "correlation time of that error (it drifts as the unit moves and turns), s",
        1.0,
        1e9,
    ),
    *NOISE_PARAMS,
)

ALIGNMENT_PARAMS = (
    *COMMON_PARAMS,
    ParamSpec("min_static_s", 10.0, "shortest static window that gives a result, s", 0.5, 3600.0),
    ParamSpec("max_static_s", 60.0, "alignment ends when the window is this long, s", 0.5, 86400.0),
    ParamSpec("coarse_s", 5.0, "seconds of rest the coarse alignment averages", 0.1, 3600.0),
    ParamSpec("motion_gap_s", 0.25, "brief motion bridged inside a rest, s", 0.0, 10.0),
    ParamSpec(
        "max_gap_s", 0.2, "a longer step between stamps is a gap in the data, s", 0.001, 10.0
    ),
    ParamSpec(
        "position_hold_sigma_m", 0.01, "position hold sigma during alignment, m", 1e-6, 100.0
    ),
    ParamSpec(
        "initial_yaw_deg",
        0.0,
        "without a magnetometer: the ENU yaw odom starts with (0: x east), deg",
        -360.0,
        360.0,
    ),
)

STRAPDOWN_PARAMS = (
    *COMMON_PARAMS,
    ParamSpec(
        "mounting_rpy_deg",
        [0.0, 0.0, 0.0],
        "roll, pitch, yaw of imu_link in base_link (REP-103), deg",
        -360.0,
        360.0,
    ),
    ParamSpec("odom_frame_id", "odom", "frame of odometry/ins", read_only=True),
    ParamSpec("base_frame_id", "base_link", "child frame of odometry/ins", read_only=True),
    ParamSpec(
        "publish_tf",
        True,
        "broadcast odom_frame_id -> base_frame_id on /tf with each odometry/ins pose (tf2_ros)",
        read_only=True,
    ),
    ParamSpec("buffer_s", 10.0, "IMU samples kept while waiting for a result, s", 0.1, 600.0),
    ParamSpec(
        "moving_filter_rate_hz",
        10.0,
        "covariance propagation rate while moving (filter_rate_hz applies at rest), Hz",
        0.1,
        1000.0,
    ),
    ParamSpec(
        "rest_recovery_s",
        1.0,
        "a rest whose velocity update is refused this long gets the velocity reset, s",
        0.01,
        3600.0,
    ),
    ParamSpec(
        "rest_tilt_recovery_s",
        2.0,
        "a rest whose specific force is refused, steadily, this long gets the tilt reset, s",
        0.01,
        3600.0,
    ),
)


# The parameters of each node of the graph, and those of the two filter nodes by name.
NODE_PARAMETERS: dict[str, frozenset[str]] = {
    GX2_NODE: frozenset(GX2_PARAMETERS),
    ALIGNMENT_NODE: frozenset(s.name for s in ALIGNMENT_PARAMS),
    STRAPDOWN_NODE: frozenset(s.name for s in STRAPDOWN_PARAMS),
    RECORDER_NODE: frozenset(RECORDER_PARAMETERS),
}
GRAPH_PARAMETERS = ROS_PARAMETERS.union(*NODE_PARAMETERS.values())
_SPEC_BY_NAME = {s.name: s for s in (*ALIGNMENT_PARAMS, *STRAPDOWN_PARAMS)}


def check_value(spec: ParamSpec, value: Any, where: str) -> Any:
    """`value` converted to the spec's type and checked against its range and choices."""
    default = spec.default
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ParameterFileError(f"{where}: {spec.name} must be true or false, got {value!r}")
        return value
    if isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ParameterFileError(f"{where}: {spec.name} must be a number, got {value!r}")
        values = [float(value)]
    elif isinstance(default, list):
        ok = isinstance(value, list) and len(value) == len(default)
        if not ok or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in value):
            raise ParameterFileError(
                f"{where}: {spec.name} must be a list of {len(default)} numbers, got {value!r}"
            )
        values = [float(v) for v in value]
    else:
        if not isinstance(value, str):
            raise ParameterFileError(f"{where}: {spec.name} must be a string, got {value!r}")
        if spec.choices and value not in spec.choices:
            raise ParameterFileError(
                f"{where}: {spec.name} must be one of {', '.join(spec.choices)}, got {value!r}"
            )
        return value
    for v in values:
        if not math.isfinite(v) or (
            spec.low is not None and spec.high is not None and not spec.low <= v <= spec.high
        ):
            raise ParameterFileError(
                f"{where}: {spec.name} = {v} is out of range [{spec.low}, {spec.high}]"
            )
    return values[0] if isinstance(default, float) else values


def resolve(specs: tuple[ParamSpec, ...], given: Mapping[str, Any], where: str) -> dict[str, Any]:
    """Defaults overridden by `given`; unknown names and bad values are errors."""
    by_name = {s.name: s for s in specs}
    unknown = sorted(set(given) - set(by_name) - {"use_sim_time"})
    if unknown:
        raise ParameterFileError(f"{where}: unknown parameter(s) {', '.join(unknown)}")
    values = {s.name: s.default for s in specs}
    for name, value in given.items():
        if name in by_name:
            values[name] = check_value(by_name[name], value, where)
    return values


def load_parameter_file(path: str | Path) -> dict[str, dict[str, Any]]:
    """The parameters each node of the graph gets from a ROS 2 parameter file, by node name.

    Read as rclpy reads it: a section applies to the nodes its name matches
    (`alignment_node`, `/alignment_node`, `/robot/alignment_node`; `/**` to every node, and
    the node part of a name may hold the wildcards `*` and `?`); the sections apply in file
    order, a later value replacing an earlier one; a node keeps the keys it declares. A node
    of the graph that gets nothing from the file is left out.

    Stricter than rclpy, which ignores what no node declares: a section that names no node
    of the graph, a key that none of its nodes declares, a value out of its range and a
    node's own value that a later wildcard section replaces (dead in ROS as well) are each a
    :class:`ParameterFileError` naming the file, the section and the key.
    """
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text())
    except OSError as error:
        raise ParameterFileError(f"{path}: cannot read ({error.strerror})") from None
    except yaml.YAMLError as error:
        raise ParameterFileError(f"{path}: not valid YAML ({error})") from None
    if not isinstance(data, dict):
        raise ParameterFileError(f"{path}: expected '<node>: ros__parameters: ...' mappings")
    nodes: dict[str, dict[str, Any]] = {}
    # Where each node's value of a key came from: (section, whether it was a wildcard).
    origin: dict[tuple[str, str], tuple[str, bool]] = {}
    for key, body in data.items():
        section = str(key)
        where = f"{path}: {section}"
        if not isinstance(body, dict) or not isinstance(body.get("ros__parameters"), dict):
            raise ParameterFileError(f"{where} has no ros__parameters mapping")
        matched, wildcard = _section_nodes(section, where)
        values = _flattened(body["ros__parameters"])
        _check_keys(values, matched, where)
        for name, value in values.items():
            if name in ROS_PARAMETERS:
                continue
            spec = _SPEC_BY_NAME.get(name)
            checked = check_value(spec, value, where) if spec is not None else value
            for node in matched:
                if name not in NODE_PARAMETERS[node]:
                    continue
                before = origin.get((node, name))
                if wildcard and before is not None and not before[1]:
                    raise ParameterFileError(
                        f"{path}: {name} of section {before[0]} is replaced by the later "
                        f"section {section} (ROS 2 applies the sections in file order): put "
                        f"{section} first"
                    )
                origin[(node, name)] = (section, wildcard)
                nodes.setdefault(node, {})[name] = checked
    return nodes


def _section_nodes(section: str, where: str) -> tuple[tuple[str, ...], bool]:
    """The graph's nodes a section name matches, and whether it matches them by a wildcard."""
    name = section.rstrip("/").rsplit("/", 1)[-1]
    wildcard = any(c in name for c in "*?[")
    pattern = "*" if name == "**" else name
    matched = tuple(n for n in NODE_PARAMETERS if fnmatch.fnmatchcase(n, pattern))
    if not matched:
        nodes = ", ".join(NODE_PARAMETERS)
        raise ParameterFileError(
            f"{where}: no node of the graph has this name (did you mean "
            f"{_closest(name, NODE_PARAMETERS)}?); the nodes are {nodes}, and /** is all of them"
        )
    return matched, wildcard


def _check_keys(values: Mapping[str, Any], matched: tuple[str, ...], where: str) -> None:
    """Every key declared by one of the section's nodes, or an error naming each that is not."""
    known = set(ROS_PARAMETERS).union(*(NODE_PARAMETERS[n] for n in matched))
    problems = []
    for name in values:
        if name in known:
            continue
        owners = [n for n in NODE_PARAMETERS if name in NODE_PARAMETERS[n]]
        if owners:
            problems.append(
                f"{name} is a parameter of {' and '.join(owners)}, not of "
                f"{' or '.join(matched)} (move it there, or to /** if the nodes share it)"
            )
        else:
            problems.append(f"unknown parameter {name} (did you mean {_closest(name, known)}?)")
    if problems:
        raise ParameterFileError(f"{where}: {'; '.join(problems)}")


def _flattened(values: Mapping[Any, Any], prefix: str = "") -> dict[str, Any]:
    """Nested mappings as dotted names, as ROS 2 reads them (`a: {b: 1}` is `a.b`)."""
    flat: dict[str, Any] = {}
    for key, value in values.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            flat.update(_flattened(value, f"{name}."))
        else:
            flat[name] = value
    return flat


def _closest(name: str, candidates: Iterable[str]) -> str:
    return difflib.get_close_matches(name, sorted(candidates), n=1, cutoff=0.0)[0]


def unknown_parameter_warnings(undeclared: Iterable[str]) -> list[str]:
    """One line for each parameter a node was given but did not declare, unless another
    node of the graph declares it (a shared `/**` section holds the other nodes' keys).

    rclpy does not say which section a value came from, so a key put into the wrong node's
    section passes here; `inalign replay --params FILE` refuses it.
    """
    known = GRAPH_PARAMETERS - ROS_PARAMETERS
    return [
        f"parameter {name} (from --params-file or -p) is declared by no node of the graph: "
        f"ignored (did you mean {_closest(name, known)}?)"
        for name in sorted(set(undeclared) - GRAPH_PARAMETERS)
    ]


def node_values(
    nodes: Mapping[str, Mapping[str, Any]], node: str, specs: tuple[ParamSpec, ...], where: str
) -> dict[str, Any]:
    """The resolved values of one node from a loaded parameter file."""
    return resolve(specs, nodes.get(node, {}), f"{where} ({node})")


def noise_model(values: Mapping[str, Any]) -> NoiseModel:
    """The IMU noise model from the nodes' (conventional-unit) noise parameters."""
    return NoiseModel.from_conventional_units(
        gyro_arw_deg_sqrt_h=values["gyro_arw_deg_sqrt_h"],
        gyro_bias_instability_deg_h=values["gyro_bias_instability_deg_h"],
        gyro_bias_tau_s=values["gyro_bias_tau_s"],
        accel_vrw_m_s_sqrt_h=values["accel_vrw_m_s_sqrt_h"],
        accel_bias_instability_mg=values["accel_bias_instability_mg"],
        accel_bias_tau_s=values["accel_bias_tau_s"],
        gyro_bias_sigma_deg_h=[v * 3600.0 for v in values["gyro_bias_sigma_deg_s"]],
        accel_bias_sigma_mg=values["accel_bias_sigma_mg"],
    )


def calibration(values: Mapping[str, Any], override: str | Path | None = None) -> Calibration:
    """The calibration named by `calibration_file` (or `override`); identity when empty."""
    name = str(override) if override else str(values.get("calibration_file", ""))
    if not name:
        return Calibration()
    return read_calibration(name)


def aligner_config(values: Mapping[str, Any]) -> AlignerConfig:
    """The Aligner's configuration from the alignment node's parameters."""
    return AlignerConfig(
        mode=values["mode"],
        min_static_s=values["min_static_s"],
        max_static_s=values["max_static_s"],
        coarse_s=values["coarse_s"],
        lat_rad=math.radians(values["latitude_deg"]),
        lon_rad=math.radians(values["longitude_deg"]),
        h_m=values["height_m"],
        declination_rad=math.radians(values["declination_deg"]),
        use_mag=values["use_mag"],
        detector_window_s=values["detector_window_s"],
        detector_false_alarm=values["detector_false_alarm"],
        detector_margin=values["detector_margin"],
        detector_bias_sigmas=values["detector_bias_sigmas"],
        motion_gap_s=values["motion_gap_s"],
        max_gap_s=values["max_gap_s"],
        filter_rate_hz=values["filter_rate_hz"],
        zupt_sigma_m_s=values["zupt_sigma_m_s"],
        position_hold_sigma_m=values["position_hold_sigma_m"],
        mag_sigma_rad=math.radians(values["mag_sigma_deg"]),
        mag_rate_hz=values["mag_rate_hz"],
        mag_heading_bias_sigma_rad=math.radians(values["mag_heading_bias_sigma_deg"]),
        mag_heading_bias_tau_s=values["mag_heading_bias_tau_s"],
        initial_yaw_rad=math.radians(values["initial_yaw_deg"]),
    )


def nav_session_config(values: Mapping[str, Any]) -> NavSessionConfig:
    """The navigation session's configuration from the strapdown node's parameters."""
    return NavSessionConfig(
        mode=values["mode"],
        lat_rad=math.radians(values["latitude_deg"]),
        lon_rad=math.radians(values["longitude_deg"]),
        h_m=values["height_m"],
        declination_rad=math.radians(values["declination_deg"]),
        use_mag=values["use_mag"],
        filter_rate_hz=values["filter_rate_hz"],
        moving_filter_rate_hz=values["moving_filter_rate_hz"],
        detector_window_s=values["detector_window_s"],
        detector_false_alarm=values["detector_false_alarm"],
        detector_margin=values["detector_margin"],
        zupt_sigma_m_s=values["zupt_sigma_m_s"],
        mag_sigma_rad=math.radians(values["mag_sigma_deg"]),
        mag_rate_hz=values["mag_rate_hz"],
        mag_heading_bias_sigma_rad=math.radians(values["mag_heading_bias_sigma_deg"]),
        mag_heading_bias_tau_s=values["mag_heading_bias_tau_s"],
        rest_recovery_s=values["rest_recovery_s"],
        rest_tilt_recovery_s=values["rest_tilt_recovery_s"],
    )
