"""`inalign calibrate mag|imu BAG -o FILE`: the calibration file from a recording.

`mag` fits hard and soft iron to the magnetometer samples of a recording in which the unit is
turned through all orientations; `imu` finds the rests of a recording with the unit still in
at least six orientations and fits accelerometer bias, scale factors (and misalignment, from
nine rests in well spread orientations) and the gyro bias. The numerics are in
:mod:`inalign_core.calibration`.
An existing FILE is merged into: the sections this command does not estimate are kept.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import re
from pathlib import Path
from typing import Any

import numpy as np

from inalign_core import calibration as fit
from inalign_core import earth
from inalign_core.imu import Calibration, m_s2_to_mg
from inalign_core.static_detector import GlrtConfig, detect_static
from inalign_core.types import FloatArray
from inalign_nodes import cdr, params
from inalign_nodes.bagio import MAG_TYPE, BagError, ImuBagReader, open_bag
from inalign_nodes.calibration_io import read_calibration, write_calibration
from inalign_nodes.cli import CliError, output_path

# An uncalibrated MEMS accelerometer can be some percent off g: the detector must still see
# its rests (this is the tolerance on |f| - g, in g).
_GRAVITY_TOLERANCE_G = 0.02
# Seconds cut from each end of a rest beyond the detector window (the motion fades in/out).
_REST_TRIM_S = 0.25
_NOTE = re.compile(r"^# (gyro|accel|mag): ")
_UT = 1e6


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "calibrate",
        help="write the calibration file from a recording",
        description="Estimate sensor calibration from a rosbag2 recording and write (or merge "
        "into) the calibration YAML file read by the nodes' calibration_file parameter and by "
        "`inalign replay --calibration`.",
    )
    kinds = p.add_subparsers(dest="kind", required=True, metavar="KIND", parser_class=type(p))
    mag = kinds.add_parser(
        "mag",
        help="magnetometer hard and soft iron from a tumbling recording",
        description="Fit an ellipsoid to the magnetometer samples of a recording in which the "
        "unit is turned slowly through all orientations (every face up and down, and round), "
        "away from iron. Writes the mag section of FILE (other sections of an existing FILE "
        "are kept).",
    )
    mag.add_argument("bag", type=Path, metavar="BAG")
    mag.add_argument("-o", "--output", required=True, type=Path, metavar="FILE")
    mag.add_argument("--topic", default="/imu/mag", metavar="T", help="MagneticField topic")
    mag.add_argument(
        "--min-coverage",
        type=float,
        default=fit.DEFAULT_MIN_COVERAGE,
        metavar="F",
        help="least fraction of the sphere of field directions the samples must cover "
        f"(default {fit.DEFAULT_MIN_COVERAGE:g})",
    )
    mag.set_defaults(run=run_mag)

    imu = kinds.add_parser(
        "imu",
        help="accelerometer bias/scale/misalignment and gyro bias from a multi-position recording",
        description="Find the rests of a recording in which the unit stands still (a few "
        "seconds each) in at least six distinct orientations, e.g. on each of its six faces, "
        "and fit accelerometer bias and scale factors (misalignment too from nine or more "
        "rests in well spread orientations) and the gyro bias. Writes the accel section and "
        "the gyro bias of FILE (the gyro matrix and the mag section of an existing FILE are kept).",
    )
    imu.add_argument("bag", type=Path, metavar="BAG")
    imu.add_argument("-o", "--output", required=True, type=Path, metavar="FILE")
    imu.add_argument("--topic", default="/imu/data_raw", metavar="T", help="Imu topic")
    imu.add_argument(
        "--latitude", type=float, metavar="DEG", help="site latitude (default 45, or --params)"
    )
    imu.add_argument("--height", type=float, metavar="M", help="site height (default 0)")
    imu.add_argument(
        "--params",
        type=Path,
        metavar="FILE",
        help="the nodes' parameter file: noise model and detector settings for finding rests",
    )
    imu.add_argument(
        "--min-rest", type=float, default=2.0, metavar="S", help="shortest rest used, s"
    )
    imu.set_defaults(run=run_imu)


# ------------------------------------------------------------------------------------ input


def read_mag(path: Path, topic: str) -> FloatArray:
    """All magnetometer samples of a topic, (N, 3) T, in recording order."""
    if not path.exists():
        raise BagError(f"{path}: no such bag")
    reader = open_bag(path)
    try:
        topics = {c.topic: c.msgtype for c in reader.connections}
        if topic not in topics:
            listed = ", ".join(sorted(topics)) or "none"
            raise BagError(f"{path}: no topic {topic} (topics: {listed})")
        if topics[topic] != MAG_TYPE:
            raise BagError(f"{path}: topic {topic} is {topics[topic]}, expected {MAG_TYPE}")
        connections = [c for c in reader.connections if c.topic == topic]
        raws: list[bytes | memoryview] = []
        try:
            for entry in reader.messages(connections=connections):
                raws.append(entry[2])
        except Exception as error:  # storage plugins raise their own types
            raise BagError(f"{path}: corrupt or truncated recording ({error})") from None
        if not raws:
            raise BagError(f"{path}: topic {topic} has no messages")
        fast = cdr.decode(MAG_TYPE, raws)
        if fast is not None:
            return np.ascontiguousarray(fast[1][:, :3])
        out = np.empty((len(raws), 3))
        for i, raw in enumerate(raws):
            message: Any = reader.deserialize(bytes(raw), MAG_TYPE)
            f = message.magnetic_field
            out[i] = (f.x, f.y, f.z)
        return out
    finally:
        reader.close()


def read_imu(path: Path, topic: str) -> tuple[FloatArray, FloatArray, FloatArray, int]:
    """Stamps (N,), raw gyro (N, 3), raw accel (N, 3) of the usable samples, and how many
    were dropped (non-finite, or stamps not increasing)."""
    stamps: list[FloatArray] = []
    gyro: list[FloatArray] = []
    accel: list[FloatArray] = []
    with ImuBagReader(path, imu_topic=topic, mag_topic=None) as reader:
        for block in reader.blocks():
            stamps.append(block.stamps)
            gyro.append(block.gyro_rad_s)
            accel.append(block.accel_m_s2)
    if not stamps:
        raise BagError(f"{path}: topic {topic} has no messages")
    t = np.concatenate(stamps)
    w = np.concatenate(gyro)
    f = np.concatenate(accel)
    ok = np.isfinite(t) & np.all(np.isfinite(w), axis=1) & np.all(np.isfinite(f), axis=1)
    # Keep strictly increasing stamps only (a duplicate or a step back is never averaged in).
    keep = np.zeros(t.shape[0], dtype=bool)
    last = -math.inf
    for k in np.flatnonzero(ok).tolist():
        if t[k] > last:
            keep[k] = True
            last = float(t[k])
    return t[keep], w[keep], f[keep], int(t.shape[0] - np.count_nonzero(keep))


# ----------------------------------------------------------------------------------- output


def _existing(path: Path) -> tuple[Calibration, dict[str, str]]:
    """The calibration already in `path` (identity if none) and its per-section notes."""
    if not path.exists():
        return Calibration(), {}
    if path.is_dir():
        raise CliError(f"{path} is a directory, expected a calibration file")
    base = read_calibration(path)
    notes: dict[str, str] = {}
    for line in path.read_text(encoding="utf-8").splitlines():
        match = _NOTE.match(line)
        if match:
            notes[match.group(1)] = line
    return base, notes


def write_merged(path: Path, calibration: Calibration, notes: dict[str, str]) -> None:
    """Write the calibration file with one comment line per section saying where it came from."""
    with output_path(path, overwrite=True) as target:
        write_calibration(calibration, target)
        body = target.read_text(encoding="utf-8")
        header = ["# inalign calibration file: corrected = matrix @ (raw - bias)"]
        header += [notes[s] for s in ("gyro", "accel", "mag") if s in notes]
        target.write_text("\n".join(header) + "\n" + body, encoding="utf-8")


def _vector(values: FloatArray, scale: float, fmt: str) -> str:
    return "[" + ", ".join(format(float(v) * scale, fmt) for v in values) + "]"


# ----------------------------------------------------------------------------------- mag


def run_mag(args: argparse.Namespace) -> int:
    if not 0.0 <= args.min_coverage <= 1.0:
        raise CliError(f"--min-coverage must be in [0, 1], got {args.min_coverage}")
    base, notes = _existing(args.output)
    samples = fit.drop_repeats(read_mag(args.bag, args.topic))
    try:
        result = fit.fit_ellipsoid(samples, min_coverage=args.min_coverage)
    except fit.CalibrationFitError as error:
        raise CliError(f"{args.bag}: {error}") from None
    st = result.stats
    calibration = dataclasses.replace(
        base, mag_hard_iron_t=result.hard_iron_t, mag_soft_iron=result.soft_iron
    )
    notes["mag"] = (
        f"# mag: inalign calibrate mag {args.bag.name}: {st.samples} samples, coverage "
        f"{st.coverage:.0%}, field strength scatter {st.scatter_before:.2%} -> "
        f"{st.scatter_after:.2%}"
    )
    write_merged(args.output, calibration, notes)
    print(f"magnetometer: {st.samples} samples, coverage {st.coverage:.0%} of the sphere")
    print(
        f"field strength before: {st.strength_mean_before_t * _UT:.2f} uT, scatter "
        f"{st.strength_std_before_t * _UT:.3f} uT ({st.scatter_before:.2%})"
    )
    print(
        f"field strength after:  {st.strength_mean_after_t * _UT:.2f} uT, scatter "
        f"{st.strength_std_after_t * _UT:.3f} uT ({st.scatter_after:.2%})"
    )
    print(
        f"hard iron {_vector(result.hard_iron_t, _UT, '.3f')} uT; soft iron axis ratio "
        f"{st.axis_ratio:.4f}"
    )
    print(f"wrote {args.output} (mag section; gyro and accel sections kept)")
    return 0


# ----------------------------------------------------------------------------------- imu


@dataclasses.dataclass(frozen=True)
class Rests:
    """Mean raw readings of the rests found: accel (K, 3) m/s², gyro (K, 3) rad/s, samples (K,)."""

    accel_m_s2: FloatArray
    gyro_rad_s: FloatArray
    samples: FloatArray
    durations_s: list[float]


def find_rests(
    t: FloatArray,
    w: FloatArray,
    f: FloatArray,
    config: GlrtConfig,
    rate_hz: float,
) -> Rests:
    """The rests of a recording (static detector), each trimmed at both ends."""
    detection = detect_static(t, w, f, config)
    trim = config.window + round(_REST_TRIM_S * rate_hz)
    accel: list[FloatArray] = []
    gyro: list[FloatArray] = []
    count: list[float] = []
    durations: list[float] = []
    for rest in detection.rest_periods:
        start, end = rest.start_index + trim, rest.end_index - trim
        if end - start + 1 < max(10, round(0.5 * rate_hz)):
            continue
        accel.append(f[start : end + 1].mean(axis=0))
        gyro.append(w[start : end + 1].mean(axis=0))
        count.append(float(end - start + 1))
        durations.append(float(t[end] - t[start]))
    return Rests(
        np.array(accel).reshape(-1, 3), np.array(gyro).reshape(-1, 3), np.array(count), durations
    )


def run_imu(args: argparse.Namespace) -> int:
    if not (math.isfinite(args.min_rest) and args.min_rest > 0.0):
        raise CliError(f"--min-rest must be positive, got {args.min_rest}")
    nodes = params.load_parameter_file(args.params) if args.params else {}
    where = str(args.params) if args.params else "defaults"
    values = params.node_values(nodes, params.ALIGNMENT_NODE, params.ALIGNMENT_PARAMS, where)
    lat_deg = float(values["latitude_deg"] if args.latitude is None else args.latitude)
    height_m = float(values["height_m"] if args.height is None else args.height)
    if not -90.0 < lat_deg < 90.0:
        raise CliError(f"--latitude must be inside (-90, 90), got {lat_deg}")
    lat_rad = math.radians(lat_deg)
    gravity = float(earth.gravity(lat_rad, height_m))
    noise = params.noise_model(values)
    base, notes = _existing(args.output)

    t, w, f, dropped = read_imu(args.bag, args.topic)
    if t.shape[0] < 2:
        raise CliError(f"{args.bag}: {t.shape[0]} usable samples on {args.topic}")
    rate_hz = 1.0 / float(np.median(np.diff(t)))
    config = GlrtConfig.from_noise_model(
        noise,
        rate_hz,
        window_s=values["detector_window_s"],
        false_alarm=values["detector_false_alarm"],
        margin=values["detector_margin"],
        bias_sigmas=values["detector_bias_sigmas"],
        gravity_m_s2=gravity,
        gravity_sigma_m_s2=_GRAVITY_TOLERANCE_G * gravity,
        min_rest_s=args.min_rest,
    )
    rests = find_rests(t, w, f, config, rate_hz)
    if rests.samples.size == 0:
        raise CliError(
            f"{args.bag}: no rest of at least {args.min_rest:g} s found: keep the unit still "
            "for a few seconds in each orientation"
        )
    try:
        accel = fit.multi_position(rests.accel_m_s2, gravity)
    except fit.CalibrationFitError as error:
        raise CliError(f"{args.bag}: {len(rests.durations_s)} rest(s) found; {error}") from None
    up = (rests.accel_m_s2 - accel.bias_m_s2) @ accel.matrix.T
    gyro_bias, unresolved = fit.gyro_bias_at_rest(rests.gyro_rad_s, up, rests.samples, lat_rad)

    calibration = dataclasses.replace(
        base,
        accel_bias_m_s2=accel.bias_m_s2,
        accel_matrix=accel.matrix,
        gyro_bias_rad_s=gyro_bias,
    )
    what = "bias, scale, misalignment" if accel.misalignment_estimated else "bias, scale"
    unknowns = 9 if accel.misalignment_estimated else 6
    residual = (
        f"residual {m_s2_to_mg(accel.residual_rms_m_s2):.3f} mg RMS"
        if accel.rests > unknowns
        else f"exactly determined ({accel.rests} rests, {unknowns} unknowns)"
    )
    notes["accel"] = (
        f"# accel: inalign calibrate imu {args.bag.name}: {what} from {accel.rests} rests in "
        f"{accel.orientations} orientations, g = {gravity:.5f} m/s^2 (latitude {lat_deg:g} "
        f"deg, height {height_m:g} m), {residual}"
    )
    notes["gyro"] = (
        f"# gyro: inalign calibrate imu {args.bag.name}: bias = mean rate at rest minus the "
        f"vertical Earth rate; horizontal Earth rate (<= {math.degrees(unresolved):.4f} deg/s) "
        "not removed (heading unknown); matrix kept"
    )
    write_merged(args.output, calibration, notes)

    print(
        f"imu: {t.shape[0]} samples at {rate_hz:.1f} Hz ({dropped} dropped), "
        f"{len(rests.durations_s)} rests ({min(rests.durations_s):.1f} to "
        f"{max(rests.durations_s):.1f} s) in {accel.orientations} distinct orientations"
    )
    print(f"accel bias {_vector(m_s2_to_mg(accel.bias_m_s2), 1.0, '.3f')} mg")
    print(f"accel scale factor errors {_vector(accel.scale_factors, 1e6, '.0f')} ppm")
    if accel.misalignment_estimated:
        mis = accel.error_matrix - np.diag(np.diag(accel.error_matrix))
        print(
            "accel misalignment (symmetric part) [yz, xz, xy] "
            f"{_vector(np.array([mis[1, 2], mis[0, 2], mis[0, 1]]), 1e3, '.3f')} mrad"
        )
    else:
        print(
            f"accel misalignment not estimated: {accel.rests} rests in {accel.orientations} "
            "orientations determine bias and scale factors only (misalignment needs at least "
            f"{fit.MISALIGNMENT_RESTS} rests in well spread orientations, not just the six faces)"
        )
    print(
        f"accel: {residual} (|f| - g at rest; g = {gravity:.5f} m/s^2 at latitude {lat_deg:g} "
        f"deg, height {height_m:g} m)"
    )
    print(
        f"gyro bias {_vector(gyro_bias, math.degrees(1.0), '.4f')} deg/s (vertical Earth rate "
        f"removed; the horizontal part, up to {math.degrees(unresolved):.4f} deg/s, is not: "
        "the heading of the rests is unknown)"
    )
    print(f"wrote {args.output} (accel section and gyro bias; gyro matrix and mag kept)")
    return 0
