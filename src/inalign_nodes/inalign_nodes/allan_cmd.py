"""`inalign allan BAG -o OUT`: Allan deviation of a static recording and the nodes' noise file.

The gyro and accelerometer of `/imu/data_raw` are streamed from the bag block by block into
two preallocated arrays (6 floats a sample: one hour at 100 Hz is 17 MB), their overlapping
Allan deviations fitted with :mod:`inalign_core.allan`, and three files written:

* ``OUT/noise.yaml``: a ROS 2 parameter file whose `/**` section gives both filter nodes
  the noise parameters (:data:`inalign_nodes.params.NOISE_PARAMS`, conventional units) and
  the site (``--latitude``, ``--height``, or those of a ``--params`` file), so it loads as it
  is. The turn-on bias sigmas are not visible in one run and stay at the defaults; a
  correlation time the curve does not show stays at its default too; YAML comments say which.
* ``OUT/allan.json``: every fitted value in conventional units, ``null`` where a fit has no
  value (rate random walk not reached, correlation time not visible), and the curves.
* ``OUT/allan.png``: the curves with the fitted -1/2 and +1/2 lines and the floor.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from inalign_core import imu
from inalign_core.allan import (
    BIAS_INSTABILITY_FACTOR,
    AccelAllanReport,
    AllanDeviation,
    AllanError,
    AllanFit,
    GyroAllanReport,
    accel_report,
    allan_deviation,
    fit_allan,
    gyro_report,
)
from inalign_core.types import FloatArray
from inalign_nodes import params
from inalign_nodes.bagio import ImuBagReader
from inalign_nodes.cli import CliError, output_path
from inalign_nodes.replay import refuse_existing_output

# Shorter records give an Allan curve that ends before most MEMS bias floors.
RECOMMENDED_S = 600.0
# A stamp step this many times the median is a gap (the Allan deviation needs even sampling).
GAP_FACTOR = 1.5
# Static check: 1 s means may wander from their median by this many of their own noise
# sigmas, or by these absolute amounts (bias drift, a cable tug), before motion is suspected.
STATIC_SIGMAS = 8.0
STATIC_GYRO_RAD_S = math.radians(0.25)
STATIC_ACCEL_M_S2 = 0.05

_RAD_S_TO_DEG_H = math.degrees(1.0) * 3600.0
_M_S2_TO_MG = 1e3 / imu.STANDARD_GRAVITY_M_S2


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "allan",
        help="Allan deviation of a static recording: noise parameters for the nodes",
        description="Compute the overlapping Allan deviation of the gyro and accelerometer of "
        "a static recording (the IMU at rest, ideally an hour or more) and write OUT/noise.yaml "
        "(a parameter file for the nodes), OUT/allan.json (the fitted values in conventional "
        "units) and OUT/allan.png.",
    )
    p.add_argument("bag", type=Path, metavar="BAG")
    p.add_argument("-o", "--output", required=True, type=Path, metavar="OUT")
    p.add_argument("--topic", default="/imu/data_raw", metavar="TOPIC", help="sensor_msgs/Imu")
    p.add_argument("--max-duration", type=float, metavar="S", help="use only the first S seconds")
    p.add_argument(
        "--latitude", type=float, metavar="DEG", help="site latitude, deg, for noise.yaml"
    )
    p.add_argument(
        "--height", type=float, metavar="M", help="site ellipsoidal height, m, for noise.yaml"
    )
    p.add_argument(
        "--params",
        type=Path,
        metavar="FILE",
        help="the nodes' parameter file: its site (latitude, longitude, height, declination) "
        "goes into noise.yaml; --latitude and --height replace its values",
    )
    p.add_argument("--overwrite", action="store_true", help="replace an existing OUT")
    p.set_defaults(run=run)


@dataclass
class Record:
    """The samples of one static recording.

    Attributes
    ----------
    stamps : (N,) s
    gyro_rad_s, accel_m_s2 : (N, 3)
    dropped : samples left out (non-finite values or stamps that do not increase)
    """

    stamps: FloatArray
    gyro_rad_s: FloatArray
    accel_m_s2: FloatArray
    dropped: int

    @property
    def duration_s(self) -> float:
        return float(self.stamps[-1] - self.stamps[0]) if self.stamps.size else 0.0


def read_record(bag: Path, topic: str, max_duration_s: float | None) -> Record:
    """Stream gyro and accelerometer samples of `topic` into arrays (never the whole bag)."""
    parts: list[tuple[FloatArray, FloatArray, FloatArray]] = []
    with ImuBagReader(bag, imu_topic=topic, mag_topic=None) as reader:
        t_end = math.inf
        for block in reader.blocks():
            take = len(block)
            if max_duration_s is not None:
                if not parts and take:
                    t_end = float(block.stamps[0]) + max_duration_s
                take = int(np.searchsorted(block.stamps, t_end, side="right"))
            parts.append((block.stamps[:take], block.gyro_rad_s[:take], block.accel_m_s2[:take]))
            if take < len(block):
                break
    n = sum(p[0].shape[0] for p in parts)
    if n == 0:
        raise CliError(f"{bag}: topic {topic} has no messages")
    stamps = np.concatenate([p[0] for p in parts])
    gyro = np.concatenate([p[1] for p in parts])
    accel = np.concatenate([p[2] for p in parts])
    del parts
    good = np.isfinite(stamps) & np.isfinite(gyro).all(axis=1) & np.isfinite(accel).all(axis=1)
    # Keep a sample only if its stamp is later than every stamp kept before it.
    running = np.maximum.accumulate(np.where(good, stamps, -np.inf))
    previous = np.concatenate([[-np.inf], running[:-1]])
    good &= stamps > previous
    dropped = int(n - np.count_nonzero(good))
    if dropped:
        stamps, gyro, accel = stamps[good], gyro[good], accel[good]
    return Record(stamps, gyro, accel, dropped)


def sample_rate_hz(stamps: FloatArray) -> float:
    if stamps.size < 2:
        raise CliError(f"only {stamps.size} usable sample(s): too short for an Allan analysis")
    return float(1.0 / np.median(np.diff(stamps)))


def check_record(record: Record, rate_hz: float) -> list[str]:
    """Warnings about a record that is too short, gappy or not at rest (one line each)."""
    warnings: list[str] = []
    duration = record.duration_s
    if duration < RECOMMENDED_S * 0.98:
        warnings.append(
            f"the recording is only {duration / 60.0:.1f} min long; at least "
            f"{RECOMMENDED_S / 60.0:g} min (better hours) are needed for the bias instability"
        )
    if record.dropped:
        warnings.append(f"{record.dropped} sample(s) with NaN/Inf or repeated stamps left out")
    steps = np.diff(record.stamps)
    gaps = steps > GAP_FACTOR / rate_hz
    if np.any(gaps):
        warnings.append(
            f"{int(np.count_nonzero(gaps))} gap(s) in the stamps (longest {steps.max():.3f} s): "
            "the Allan deviation assumes evenly spaced samples"
        )
    motion = static_check(record, rate_hz)
    if motion:
        warnings.append(motion)
    return warnings


def static_check(record: Record, rate_hz: float) -> str | None:
    """A one-line reason if the record does not look like an IMU at rest, else None.

    The 1 s means of a unit at rest stay within their own white-noise scatter (estimated
    from the median spread of the sample-to-sample differences, which neither a slow bias
    drift nor a stretch of motion affects much) plus
    a small allowance for drift; a rotation or a tilt moves them far beyond it.
    """
    per_second = max(1, round(rate_hz))
    blocks = record.stamps.size // per_second
    if blocks < 2:
        return None
    for name, data, floor, unit, scale in (
        ("gyro", record.gyro_rad_s, STATIC_GYRO_RAD_S, "deg/s", math.degrees(1.0)),
        ("accelerometer", record.accel_m_s2, STATIC_ACCEL_M_S2, "m/s^2", 1.0),
    ):
        # Median absolute deviation: motion in part of the record does not inflate it.
        steps = np.diff(data, axis=0)
        mad = np.median(np.abs(steps - np.median(steps, axis=0)), axis=0)
        sample_sigma = 1.4826 * mad / math.sqrt(2.0)
        means = data[: blocks * per_second].reshape(blocks, per_second, 3).mean(axis=1)
        spread = np.abs(means - np.median(means, axis=0)).max(axis=0)
        allowed = np.maximum(STATIC_SIGMAS * sample_sigma / math.sqrt(per_second), floor)
        if np.any(spread > allowed):
            axis = int(np.argmax(spread / allowed))
            return (
                f"the recording does not look static: the {name} 1 s mean on axis "
                f"{'xyz'[axis]} moves by {spread[axis] * scale:.3g} {unit} "
                f"(at rest < {allowed[axis] * scale:.3g}); the noise values may be wrong"
            )
    return None


def _finite_or_none(values: FloatArray) -> list[float | None]:
    return [float(v) if math.isfinite(float(v)) else None for v in values]


def allan_document(
    record: Record,
    rate_hz: float,
    gyro_curve: AllanDeviation,
    accel_curve: AllanDeviation,
    gyro: GyroAllanReport,
    accel: AccelAllanReport,
    gyro_fit: AllanFit,
    accel_fit: AllanFit,
    source: dict[str, Any],
) -> dict[str, Any]:
    """The `allan.json` document (conventional units, null for no value)."""
    return {
        "gyro": {
            "arw_deg_sqrt_h": _finite_or_none(gyro.arw_deg_sqrt_h),
            "bias_instability_deg_h": _finite_or_none(gyro.bias_instability_deg_h),
            "bias_instability_tau_s": _finite_or_none(gyro.bias_instability_tau_s),
            "floor_reached": [bool(v) for v in gyro_fit.floor_reached],
            "rate_random_walk_deg_h_sqrt_h": _finite_or_none(gyro.rrw_deg_h_sqrt_h),
            "gauss_markov_sigma_deg_h": _finite_or_none(gyro.gauss_markov_sigma_deg_h),
            "correlation_time_s": _finite_or_none(gyro.correlation_time_s),
        },
        "accel": {
            "vrw_m_s_sqrt_h": _finite_or_none(accel.vrw_m_s_sqrt_h),
            "bias_instability_mg": _finite_or_none(accel.bias_instability_mg),
            "bias_instability_tau_s": _finite_or_none(accel.bias_instability_tau_s),
            "floor_reached": [bool(v) for v in accel_fit.floor_reached],
            "rate_random_walk_m_s2_sqrt_h": _finite_or_none(accel.rrw_m_s2_sqrt_h),
            "gauss_markov_sigma_mg": _finite_or_none(accel.gauss_markov_sigma_mg),
            "correlation_time_s": _finite_or_none(accel.correlation_time_s),
        },
        "samples": int(record.stamps.size),
        "rate_hz": rate_hz,
        "duration_s": record.duration_s,
        "curve": {
            "tau_s": gyro_curve.tau_s.tolist(),
            "gyro_adev_deg_h": (gyro_curve.adev * _RAD_S_TO_DEG_H).tolist(),
            "accel_adev_mg": (accel_curve.adev * _M_S2_TO_MG).tolist(),
        },
        "input": source,
        "notes": (
            "bias_instability is the IEEE Std 952 value (Allan minimum / 0.664) at "
            "bias_instability_tau_s; gauss_markov_sigma and correlation_time the first-order "
            "Gauss-Markov model fitted to the minimum (what noise.yaml uses); null: not "
            "visible in this record (random walk not reached, correlation time longer than "
            "the curve shows)"
        ),
    }


def _yaml_float(value: float) -> str:
    """A float literal YAML 1.1 (PyYAML, the ROS parser) reads as a double, never a string."""
    text = f"{value:.6g}"
    mantissa, _, exponent = text.partition("e")
    if "." not in mantissa and "inf" not in mantissa and "nan" not in mantissa:
        mantissa += ".0"
    return mantissa + ("e" + exponent if exponent else "")


def _spec(name: str) -> params.ParamSpec:
    return next(s for s in params.ALIGNMENT_PARAMS if s.name == name)


def _in_range(spec: params.ParamSpec, value: float) -> bool:
    low = -math.inf if spec.low is None else spec.low
    high = math.inf if spec.high is None else spec.high
    return math.isfinite(value) and low <= value <= high


def noise_values(
    gyro: GyroAllanReport,
    accel: AccelAllanReport,
    gyro_floor_reached: npt.NDArray[np.bool_],
    accel_floor_reached: npt.NDArray[np.bool_],
) -> tuple[dict[str, list[float]], dict[str, str]]:
    """The NOISE_PARAMS values from the fits, and a comment for each value not fitted."""
    no_floor = {
        "gyro_bias_instability_deg_h": gyro_floor_reached,
        "accel_bias_instability_mg": accel_floor_reached,
    }
    fitted: dict[str, FloatArray | None] = {
        "gyro_arw_deg_sqrt_h": gyro.arw_deg_sqrt_h,
        "gyro_bias_instability_deg_h": gyro.gauss_markov_sigma_deg_h,
        "gyro_bias_tau_s": gyro.correlation_time_s,
        "gyro_bias_sigma_deg_s": None,
        "accel_vrw_m_s_sqrt_h": accel.vrw_m_s_sqrt_h,
        "accel_bias_instability_mg": accel.gauss_markov_sigma_mg,
        "accel_bias_tau_s": accel.correlation_time_s,
        "accel_bias_sigma_mg": None,
    }
    values: dict[str, list[float]] = {}
    notes: dict[str, str] = {}
    for spec in params.NOISE_PARAMS:
        default = [float(v) for v in spec.default]
        source = fitted[spec.name]
        if source is None:
            values[spec.name] = default
            notes[spec.name] = (
                "the turn-on bias uncertainty is not visible in one Allan run: default kept "
                "(gx2 class); set it from the datasheet or run-to-run statistics"
            )
            continue
        chosen = []
        kept = []
        for axis, v in enumerate(source.tolist()):
            if _in_range(spec, v):
                chosen.append(float(v))
            else:
                chosen.append(default[axis])
                kept.append("xyz"[axis])
        values[spec.name] = chosen
        if kept:
            why = (
                "the curve shows no correlation time (longer than the record resolves)"
                if spec.name.endswith("_tau_s")
                else "no usable fit"
            )
            notes[spec.name] = f"axis {', '.join(kept)}: {why}; default kept (gx2 class)"
        if spec.name in no_floor and not np.all(no_floor[spec.name]):
            axes = ", ".join("xyz"[a] for a in np.flatnonzero(~no_floor[spec.name]))
            notes[spec.name] = (
                f"axis {axes}: the curve still falls at its longest tau (record too short "
                "for the floor): an upper bound"
            )
    return values, notes


SITE_PARAMS = ("latitude_deg", "longitude_deg", "height_m", "declination_deg")


def site_values(args: argparse.Namespace) -> dict[str, float]:
    """The site for noise.yaml: what a ``--params`` file sets, then ``--latitude``, ``--height``.

    Both filter nodes get the one site written; a file that gives them different ones is
    refused rather than settled here.
    """
    site: dict[str, float] = {}
    if args.params is not None:
        nodes = params.load_parameter_file(args.params)
        align = params.node_values(
            nodes, params.ALIGNMENT_NODE, params.ALIGNMENT_PARAMS, str(args.params)
        )
        nav = params.node_values(
            nodes, params.STRAPDOWN_NODE, params.STRAPDOWN_PARAMS, str(args.params)
        )
        for name in SITE_PARAMS:
            if align[name] != nav[name]:
                raise CliError(
                    f"{args.params}: {name} is {align[name]} for {params.ALIGNMENT_NODE} but "
                    f"{nav[name]} for {params.STRAPDOWN_NODE}; the two need the same site"
                )
            if any(
                name in nodes.get(n, {}) for n in (params.ALIGNMENT_NODE, params.STRAPDOWN_NODE)
            ):
                site[name] = align[name]
    for name, option, value in (
        ("latitude_deg", "--latitude", args.latitude),
        ("height_m", "--height", args.height),
    ):
        if value is not None:
            site[name] = params.check_value(_spec(name), value, option)
    return site


def noise_yaml(
    values: dict[str, list[float]],
    notes: dict[str, str],
    header: list[str],
    site: dict[str, float],
) -> str:
    """The parameter file text: one `/**` section with the site and the noise values, and
    comments for the values left at their defaults."""
    lines = [f"# {line}" for line in header]
    lines += ["/**:", "  ros__parameters:"]
    if not site:
        defaults = ", ".join(f"{n} {_spec(n).default}" for n in SITE_PARAMS)
        lines.append(
            "    # no site given (inalign allan --latitude, --height or --params): the nodes "
            f"take their defaults, {defaults}"
        )
    for name, value in site.items():
        lines.append(f"    {name}: {_yaml_float(value)}  # {_spec(name).description}")
    for spec in params.NOISE_PARAMS:
        if spec.name in notes:
            lines.append(f"    # {spec.name}: {notes[spec.name]}")
        numbers = ", ".join(_yaml_float(v) for v in values[spec.name])
        lines.append(f"    {spec.name}: [{numbers}]  # {spec.description}")
    return "\n".join(lines) + "\n"


def plot(
    path: Path,
    gyro_curve: AllanDeviation,
    accel_curve: AllanDeviation,
    gyro_fit: AllanFit,
    accel_fit: AllanFit,
    title: str,
) -> None:
    """The two log-log panels with the fitted lines (matplotlib, Agg)."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 5.5), dpi=100)
    panels = (
        (axes[0], gyro_curve, gyro_fit, _RAD_S_TO_DEG_H, "gyro", "Allan deviation, deg/h"),
        (axes[1], accel_curve, accel_fit, _M_S2_TO_MG, "accelerometer", "Allan deviation, mg"),
    )
    colours = ("tab:red", "tab:green", "tab:blue")
    for ax, curve, fit, scale, name, ylabel in panels:
        tau = curve.tau_s
        rate_random_walk = False
        for a, colour in enumerate(colours):
            ax.loglog(tau, curve.adev[:, a] * scale, "o-", ms=3, color=colour, label="xyz"[a])
            white = fit.white_noise[a] * scale / np.sqrt(tau)
            ax.loglog(tau, white, "--", color=colour, lw=0.8)
            floor = fit.bias_instability[a] * BIAS_INSTABILITY_FACTOR * scale
            ax.axhline(floor, color=colour, ls=":", lw=0.8)
            ax.plot([fit.bias_instability_tau_s[a]], [floor], "s", color=colour, mfc="none")
            k = fit.rate_random_walk[a]
            if math.isfinite(float(k)):
                ax.loglog(tau, k * scale * np.sqrt(tau / 3.0), "-.", color=colour, lw=0.8)
                rate_random_walk = True
        # The +1/2 line (rate random walk) is drawn only where the curve reaches it.
        lines = "-1/2 line (--), floor 0.664 B (:)" + (
            ", +1/2 line (-.)" if rate_random_walk else ""
        )
        ax.set_title(f"{name}: {lines}")
        ax.set_xlabel("cluster time tau, s")
        ax.set_ylabel(ylabel)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(loc="best")
        low = float(np.nanmin(curve.adev)) * scale
        high = float(np.nanmax(curve.adev)) * scale
        ax.set_ylim(low / 3.0, high * 3.0)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def warn(message: str) -> None:
    print(f"inalign allan: warning: {message}", file=sys.stderr)


def run(args: argparse.Namespace) -> int:
    if args.max_duration is not None and not args.max_duration > 0.0:
        raise CliError(f"--max-duration must be positive, got {args.max_duration}")
    refuse_existing_output(args.output, args.overwrite)
    site = site_values(args)
    record = read_record(args.bag, args.topic, args.max_duration)
    rate_hz = sample_rate_hz(record.stamps)
    for line in check_record(record, rate_hz):
        warn(line)
    try:
        gyro_curve = allan_deviation(record.gyro_rad_s, rate_hz)
        accel_curve = allan_deviation(record.accel_m_s2, rate_hz)
        gyro_fit = fit_allan(gyro_curve)
        accel_fit = fit_allan(accel_curve)
    except AllanError as error:
        raise CliError(f"{args.bag}: {error}") from None
    gyro = gyro_report(gyro_fit)
    accel = accel_report(accel_fit)
    source = {"bag": str(args.bag), "topic": args.topic, "max_duration_s": args.max_duration}
    document = allan_document(
        record, rate_hz, gyro_curve, accel_curve, gyro, accel, gyro_fit, accel_fit, source
    )
    values, notes = noise_values(gyro, accel, gyro_fit.floor_reached, accel_fit.floor_reached)
    rrw = ", ".join(
        "none" if v is None else f"{v:.3g}"
        for v in document["gyro"]["rate_random_walk_deg_h_sqrt_h"]
    )
    header = [
        f"Noise parameters from `inalign allan` of {args.bag} ({args.topic}):",
        f"{record.stamps.size} samples at {rate_hz:.6g} Hz over {record.duration_s:.1f} s.",
        "Per IMU axis x, y, z; the fitted values (and the curves) are in allan.json.",
        "*_bias_instability_*: the Gauss-Markov sigma fitted to the Allan minimum.",
        f"Gyro rate random walk (deg/h/sqrt(h)): {rrw}; the nodes have no parameter for it.",
    ]
    with output_path(args.output, overwrite=args.overwrite) as out_dir:
        out_dir.mkdir()
        (out_dir / "noise.yaml").write_text(noise_yaml(values, notes, header, site))
        text = json.dumps(document, indent=2, allow_nan=False)
        (out_dir / "allan.json").write_text(text + "\n")
        plot(
            out_dir / "allan.png",
            gyro_curve,
            accel_curve,
            gyro_fit,
            accel_fit,
            f"Allan deviation of {Path(args.bag).name} ({record.duration_s:.0f} s at "
            f"{rate_hz:.4g} Hz)",
        )
    arw = ", ".join(f"{v:.3g}" for v in gyro.arw_deg_sqrt_h)
    vrw = ", ".join(f"{v:.3g}" for v in accel.vrw_m_s_sqrt_h)
    print(
        f"ARW {arw} deg/sqrt(h), VRW {vrw} m/s/sqrt(h); wrote {args.output}/noise.yaml, "
        f"{args.output}/allan.json and {args.output}/allan.png"
    )
    return 0
