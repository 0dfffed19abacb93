"""`inalign report OUT... -o DIR`: figures and a table comparing one or more replays.

Each OUT is the output of `inalign replay`: `alignment.json`, `bag/` (what the graph
published: `/odometry/ins`, `/imu/data`, ...) and `filter.npz` (the fine-alignment filter
over the static window). The input bag named in `alignment.json` gives the raw IMU and,
for simulated or instrumented recordings, the truth: `/truth/pose` (attitude of the IMU in
ENU, position in metres in the local ENU frame at the start) and the simulator's sensor
errors (`inalign.truth` in the bag's metadata).

The true bias a filter should find at rest is the part of the reading that is not the true
signal, ``raw - true = (M - I) true + b + b_gm(t)`` (scale factor and misalignment ``M``,
turn-on bias ``b``, Gauss-Markov part ``b_gm``): the simulator is re-run from the metadata
(scenario, sensor model, seed) for the exact path, checked against the bag's first samples
(for a live recording of the simulation, metadata ``recording``: from its ``first_sample``
on, ``stamp_offset_s`` later, to float32 precision); where that fails the reference is
``b + b_gm(0)`` plus ``(M - I)`` times the signal at rest.

Writes `DIR/index.html`, its PNG figures (10 x 6 in at 100 dpi) and `DIR/summary.json`
(the table's numbers).
"""

from __future__ import annotations

import argparse
import dataclasses
import html
import json
import math
import os
import sys
import textwrap
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import yaml

from inalign_core import earth
from inalign_core.imu import STANDARD_GRAVITY_M_S2
from inalign_core.rotation import (
    quat_conjugate,
    quat_from_xyzw,
    quat_multiply,
    quat_rotate,
    quat_to_dcm,
    quat_to_euler,
    quat_to_rotvec,
)
from inalign_core.types import FloatArray
from inalign_nodes import cdr, params
from inalign_nodes.bagio import TRUTH_KEY, BagError, ImuBagReader, open_bag
from inalign_nodes.cli import CliError, output_path
from inalign_nodes.replay import refuse_existing_output

ODOMETRY_TOPIC = "/odometry/ins"
IMU_DATA_TOPIC = "/imu/data"
TRUTH_TOPIC = "/truth/pose"
# The table's position and velocity errors are read this long after the window end.
CHECK_TIMES_S = (10.0, 20.0)
FIGSIZE = (10.0, 6.0)
# The alignment at a glance: the sigma bars above the bias estimates over the window.
GLANCE_FIGSIZE = (10.0, 7.5)
DPI = 100
# Two runs whose positions agree this closely over the same stamps are the same navigation
# (the live graph and the replay of the samples it took), m.
COINCIDE_M = 1e-3
# Legend entries that are references, not runs: listed after the runs.
_REFERENCE_LABELS = frozenset({"truth", "floor the window allows", "turn-on prior"})
_PLOT_POINTS = 20_000
_DEG_H = math.degrees(1.0) * 3600.0
_MG = 1e3 / STANDARD_GRAVITY_M_S2
_COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown")


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "report",
        help="figures of one or more replays side by side",
        description="Read the outputs of one or more `inalign replay` runs (e.g. the same "
        "recording in modes coarse, paper and full) and write DIR/index.html with PNG "
        "figures (biases during the static window, attitude, velocity and position after "
        "it, errors against the truth where the input bag has /truth/pose) and a table.",
    )
    p.add_argument("outputs", nargs="+", type=Path, metavar="OUT", help="replay outputs")
    p.add_argument("-o", "--output", required=True, type=Path, metavar="DIR")
    p.add_argument("--overwrite", action="store_true", help="replace an existing DIR")
    p.set_defaults(run=run)


# ---------------------------------------------------------------------------------- reading


def read_topics(
    bag: Path, wanted: dict[str, list[int]]
) -> dict[str, tuple[FloatArray, FloatArray]]:
    """Stamps (N,) s and the chosen float fields (N, D) of fixed-layout topics, in one pass.

    `wanted` maps a topic to the indices of its float fields to keep (the CDR order of
    :mod:`inalign_nodes.cdr`); only that slice is held, so a long Odometry topic stays small.
    Topics the bag does not have come back empty.
    """
    reader = open_bag(bag)
    stamps: dict[str, list[FloatArray]] = {t: [] for t in wanted}
    values: dict[str, list[FloatArray]] = {t: [] for t in wanted}
    try:
        connections = [c for c in reader.connections if c.topic in wanted]
        types = {c.topic: c.msgtype for c in connections}
        for topic, msgtype in types.items():
            if msgtype not in cdr.DOUBLES:
                raise BagError(f"{bag}: topic {topic} is {msgtype}, which the report cannot read")
        pending: dict[str, list[bytes | memoryview]] = {t: [] for t in types}

        def flush(topic: str) -> None:
            raws, msgtype, keep = pending[topic], types[topic], wanted[topic]
            fast = cdr.decode(msgtype, raws)
            if fast is not None:
                stamps[topic].append(fast[0])
                values[topic].append(fast[1][:, keep].copy())
            else:
                for raw in raws:
                    message: Any = reader.deserialize(bytes(raw), msgtype)
                    stamp = message.header.stamp
                    stamps[topic].append(np.array([stamp.sec + stamp.nanosec * 1e-9]))
                    values[topic].append(np.array([_flatten(message)])[:, keep])
            raws.clear()

        if connections:
            for connection, _, raw in reader.messages(connections=connections):
                batch = pending[connection.topic]
                batch.append(raw)
                if len(batch) == 4096:
                    flush(connection.topic)
            for topic in types:
                if pending[topic]:
                    flush(topic)
    except BagError:
        raise
    except Exception as error:  # storage back ends raise their own types
        raise BagError(f"{bag}: corrupt or truncated recording ({error})") from None
    finally:
        reader.close()
    result: dict[str, tuple[FloatArray, FloatArray]] = {}
    for topic, keep in wanted.items():
        width = len(keep)
        if stamps[topic]:
            t = np.concatenate(stamps[topic])
            v = np.concatenate(values[topic])
            order = np.argsort(t, kind="stable")
            result[topic] = (t[order], v[order])
        else:
            result[topic] = (np.zeros(0), np.zeros((0, width)))
    return result


def _flatten(message: Any) -> list[float]:
    """The float fields of a rosbags message in declaration (CDR) order."""
    out: list[float] = []
    for f in dataclasses.fields(message):
        value = getattr(message, f.name)
        if f.name in ("header", "child_frame_id") or f.name.startswith("__"):
            continue
        if isinstance(value, float | int):
            out.append(float(value))
        elif dataclasses.is_dataclass(value):
            out.extend(_flatten(value))
        else:
            out.extend(float(v) for v in np.asarray(value).reshape(-1))
    return out


def bag_truth(bag: Path) -> dict[str, Any] | None:
    """The simulator's metadata (`inalign.truth`) of a bag, or None."""
    with ImuBagReader(bag, mag_topic=None) as reader:
        truth = reader.truth()
    if truth is not None:
        return truth
    # rosbags keeps the custom data where ImuBagReader.custom_data may not look: read the
    # bag's metadata.yaml (rosbag2 format, custom_data since version 6) directly.
    info_path = bag / "metadata.yaml" if bag.is_dir() else bag.parent / "metadata.yaml"
    try:
        info = yaml.safe_load(info_path.read_text())["rosbag2_bagfile_information"]
        text = (info.get("custom_data") or {}).get(TRUTH_KEY)
    except (OSError, yaml.YAMLError, KeyError, TypeError, AttributeError):
        return None
    return json.loads(text) if text else None


@dataclass
class InputData:
    """What the report needs from the input bag of one or more replays."""

    path: Path
    stamps: FloatArray  # (N,) s
    gyro_rad_s: FloatArray  # (N, 3) raw
    accel_m_s2: FloatArray  # (N, 3) raw
    truth_stamps: FloatArray  # (M,) s, M = 0 without /truth/pose
    truth_pos_enu_m: FloatArray  # (M, 3)
    truth_q_enu_flu: FloatArray  # (M, 4)
    truth_vel_enu_m_s: FloatArray  # (M, 3), differentiated from the positions
    metadata: dict[str, Any] | None
    bias_stamps: FloatArray | None = None  # (K,) s: the exact bias path, when re-simulated
    gyro_bias_path: FloatArray | None = None  # (K, 3) rad/s, raw - true without noise
    accel_bias_path: FloatArray | None = None  # (K, 3) m/s^2
    bias_reference: str = "none"

    @property
    def has_truth(self) -> bool:
        return self.truth_stamps.size > 0


def read_input(path: Path, imu_topic: str) -> InputData:
    parts: list[tuple[FloatArray, FloatArray, FloatArray]] = []
    with ImuBagReader(path, imu_topic=imu_topic, mag_topic=None) as reader:
        for block in reader.blocks():
            parts.append((block.stamps, block.gyro_rad_s, block.accel_m_s2))
    stamps = np.concatenate([p[0] for p in parts]) if parts else np.zeros(0)
    gyro = np.concatenate([p[1] for p in parts]) if parts else np.zeros((0, 3))
    accel = np.concatenate([p[2] for p in parts]) if parts else np.zeros((0, 3))
    t_truth, pose = read_topics(path, {TRUTH_TOPIC: list(range(7))})[TRUTH_TOPIC]
    if t_truth.size:
        pos = pose[:, 0:3]
        q = quat_from_xyzw(pose[:, 3:7])
        vel = np.gradient(pos, t_truth, axis=0) if t_truth.size > 1 else np.zeros_like(pos)
    else:
        pos, q, vel = np.zeros((0, 3)), np.zeros((0, 4)), np.zeros((0, 3))
    data = InputData(path, stamps, gyro, accel, t_truth, pos, q, vel, bag_truth(path))
    return data


def resimulate_bias(data: InputData, until_s: float) -> bool:
    """Fill the exact bias path by re-running the simulator; False if it does not reproduce."""
    meta = data.metadata
    if meta is None or meta.get("generator") != "inalign_core.simulate" or data.stamps.size == 0:
        return False
    try:
        from inalign_core.simulate import SENSOR_MODELS, Scenario, iter_simulation

        fields = {f.name: f for f in dataclasses.fields(Scenario)}
        given: dict[str, Any] = {
            k: tuple(v) if isinstance(v, list) else v
            for k, v in meta["scenario"].items()
            if k in fields
        }
        scenario = Scenario(**given)
        model = meta["sensor_errors"]["model"]
        seed = meta["seed"]
        if model not in SENSOR_MODELS or seed is None:
            return False
        # A live recording of the simulation (the GX2 emulator playing it, `inalign_demo`)
        # starts at sample `first_sample` of it, stamped `stamp_offset_s` later by the
        # driver's clock, its values rounded to the float32 of the wire. The driver's
        # stamps follow the device clock through its offset filter, a period or more off
        # it while the filter settles: the values identify the samples, the stamps are
        # checked to a few periods.
        recording = meta.get("recording") or {}
        first = int(recording.get("first_sample", 0))
        offset = float(recording.get("stamp_offset_s", 0.0))
        stamp_tol = 3.0 / scenario.rate_hz if recording else 1e-8
        rtol, atol = (1e-6, 1e-9) if recording else (0.0, 1e-12)
        stamps: list[FloatArray] = []
        gyro: list[FloatArray] = []
        accel: list[FloatArray] = []
        for chunk in iter_simulation(scenario, imu=model, seed=int(seed)):
            if not stamps:
                k = min(200, chunk.stamps.size - first, data.stamps.size)
                sim = slice(first, first + k)
                same = (
                    k > 0
                    and np.allclose(chunk.stamps[sim] + offset, data.stamps[:k], 0.0, stamp_tol)
                    and np.allclose(chunk.gyro_rad_s[sim], data.gyro_rad_s[:k], rtol, atol)
                    and np.allclose(chunk.accel_m_s2[sim], data.accel_m_s2[:k], rtol, atol)
                )
                if not same:
                    return False
            errors = chunk.sensor_errors
            eye = np.eye(3)
            stamps.append(chunk.stamps + offset)
            gyro.append(
                chunk.gyro_bias_rad_s + chunk.truth.gyro_rad_s @ (errors.gyro_matrix - eye).T
            )
            accel.append(
                chunk.accel_bias_m_s2 + chunk.truth.accel_m_s2 @ (errors.accel_matrix - eye).T
            )
            if chunk.stamps[-1] + offset >= until_s:
                break
    except Exception:  # an older or newer simulator: fall back to the metadata's values
        return False
    data.bias_stamps = np.concatenate(stamps)
    data.gyro_bias_path = np.concatenate(gyro)
    data.accel_bias_path = np.concatenate(accel)
    data.bias_reference = "exact path (simulator re-run from the bag's metadata)"
    return True


def reference_bias(data: InputData, stamp_s: float) -> tuple[FloatArray, FloatArray] | None:
    """True gyro (rad/s) and accelerometer (m/s²) bias as the filter sees it at `stamp_s`."""
    if data.bias_stamps is not None and data.gyro_bias_path is not None:
        assert data.accel_bias_path is not None
        k = _nearest(data.bias_stamps, stamp_s)
        if k is not None:
            return data.gyro_bias_path[k], data.accel_bias_path[k]
    meta = data.metadata
    if meta is None or "sensor_errors" not in meta:
        return None
    errors = meta["sensor_errors"]
    try:
        g = errors["gyro"]
        a = errors["accel"]
        gyro = np.asarray(g["bias_rad_s"], float) + np.asarray(g["gauss_markov_initial_rad_s"])
        accel = np.asarray(a["bias_m_s2"], float) + np.asarray(a["gauss_markov_initial_m_s2"])
        m_gyro = np.asarray(g["error_matrix"], float)
        m_accel = np.asarray(a["error_matrix"], float)
    except (KeyError, TypeError, ValueError):
        return None
    k = _nearest(data.truth_stamps, stamp_s) if data.has_truth else None
    if k is not None:
        # At rest the true signals are gravity and Earth rate in body axes.
        lat = math.radians(float(meta.get("lat_deg", 45.0)))
        h = float(meta.get("height_m", 0.0))
        c_flu_enu = quat_to_dcm(data.truth_q_enu_flu[k]).T
        f_true = c_flu_enu @ np.array([0.0, 0.0, float(earth.gravity(lat, h))])
        w_true = c_flu_enu @ earth.earth_rate_enu(lat)
        gyro = gyro + (m_gyro - np.eye(3)) @ w_true
        accel = accel + (m_accel - np.eye(3)) @ f_true
    data.bias_reference = "turn-on bias + initial Gauss-Markov value + (M - I) x signal at rest"
    return gyro, accel


def _nearest(stamps: FloatArray, t: float) -> int | None:
    """Index of the sample nearest to t, None when t is outside the samples' span."""
    if stamps.size == 0:
        return None
    step = float(np.median(np.diff(stamps))) if stamps.size > 1 else 0.0
    if t < stamps[0] - step or t > stamps[-1] + step:
        return None
    k = int(np.clip(np.searchsorted(stamps, t), 1, stamps.size - 1)) if stamps.size > 1 else 0
    if stamps.size > 1 and abs(stamps[k - 1] - t) <= abs(stamps[k] - t):
        k -= 1
    return k


@dataclass
class Replay:
    """One replay output as the report uses it."""

    out: Path
    label: str
    doc: dict[str, Any]
    nav_stamps: FloatArray = field(default_factory=lambda: np.zeros(0))  # (N,)
    nav_pos_enu_m: FloatArray = field(default_factory=lambda: np.zeros((0, 3)))
    nav_vel_enu_m_s: FloatArray = field(default_factory=lambda: np.zeros((0, 3)))
    att_stamps: FloatArray = field(default_factory=lambda: np.zeros(0))
    att_q_enu_flu: FloatArray = field(default_factory=lambda: np.zeros((0, 4)))
    trace: dict[str, FloatArray] | None = None
    input: InputData | None = None
    # The label of an earlier run whose navigation this one repeats (see mark_coincident).
    coincides_with: str | None = None

    @property
    def live(self) -> bool:
        """A live graph's run (its alignment.json made from alignment/result), not a replay."""
        return str(self.doc.get("source", "")).startswith("live graph")

    @property
    def mode(self) -> str:
        return str(self.doc.get("mode", "?"))

    @property
    def aligned(self) -> bool:
        return self.doc.get("status") == "aligned"

    @property
    def window(self) -> tuple[float, float] | None:
        w = self.doc.get("static_window") or {}
        if w.get("start") is None or w.get("end") is None:
            return None
        return float(w["start"]), float(w["end"])


def read_replay(out: Path, label: str) -> Replay:
    doc_path = out / "alignment.json"
    if not doc_path.is_file():
        raise CliError(f"{out}: no alignment.json (not the output of `inalign replay`)")
    try:
        doc = json.loads(doc_path.read_text())
    except (OSError, ValueError) as error:
        raise CliError(f"{doc_path}: not readable JSON ({error})") from None
    if not isinstance(doc, dict) or "status" not in doc:
        raise CliError(f"{doc_path}: not an alignment result (no status)")
    replay = Replay(out=out, label=label, doc=doc)
    bag = out / "bag"
    if bag.exists():
        # Odometry: position 0:3, orientation 3:7, covariance, twist linear 43:46 (kept as
        # 7:10). /imu/data carries the attitude of the IMU frame itself (no mounting): 0:4.
        odom_fields = [*range(7), 43, 44, 45]
        topics = read_topics(bag, {ODOMETRY_TOPIC: odom_fields, IMU_DATA_TOPIC: [0, 1, 2, 3]})
        t, odom = topics[ODOMETRY_TOPIC]
        if t.size:
            q_enu_base = quat_from_xyzw(odom[:, 3:7])
            replay.nav_stamps = t
            replay.nav_pos_enu_m = odom[:, 0:3]
            replay.nav_vel_enu_m_s = quat_rotate(q_enu_base, odom[:, 7:10])
        t, imu = topics[IMU_DATA_TOPIC]
        if t.size:
            replay.att_stamps = t
            replay.att_q_enu_flu = quat_from_xyzw(imu[:, 0:4])
    elif replay.aligned:
        raise CliError(f"{out}: no bag/ (the replay's published topics)")
    trace_path = out / "filter.npz"
    if trace_path.is_file():
        try:
            with np.load(trace_path) as npz:
                replay.trace = {k: np.asarray(npz[k], dtype=np.float64) for k in npz.files}
        except (OSError, ValueError) as error:
            raise CliError(f"{trace_path}: not readable ({error})") from None
    return replay


def locate_input(replay: Replay) -> Path | None:
    """The replay's input bag: as recorded, or relative to the replay's parent directory."""
    name = (replay.doc.get("input") or {}).get("bag")
    if not name:
        return None
    path = Path(name)
    for candidate in (path, replay.out.parent / path, replay.out / path):
        if candidate.exists():
            return candidate.resolve()
    return None


# ---------------------------------------------------------------------------------- numbers


def _wrap_deg(angle: FloatArray) -> FloatArray:
    return np.asarray((angle + 180.0) % 360.0 - 180.0, dtype=np.float64)


def _rpy_deg(q: FloatArray) -> FloatArray:
    return np.asarray(np.degrees(quat_to_euler(q)), dtype=np.float64)


def _at(stamps: FloatArray, values: FloatArray, t: float) -> FloatArray | None:
    k = _nearest(stamps, t)
    return None if k is None else values[k]


def _truth_relative_pos(data: InputData, t0: float) -> FloatArray | None:
    """Truth positions relative to where the unit was at `t0` (the navigation origin)."""
    origin = _at(data.truth_stamps, data.truth_pos_enu_m, t0)
    return None if origin is None else data.truth_pos_enu_m - origin


def summary_row(replay: Replay) -> dict[str, Any]:
    """The table's numbers for one replay (None where not available)."""
    doc = replay.doc
    row: dict[str, Any] = {
        "label": replay.label,
        "out": str(replay.out),
        "mode": replay.mode,
        "status": doc.get("status"),
        "window_s": None,
        "roll_error_deg": None,
        "pitch_error_deg": None,
        "yaw_error_deg": None,
        "gyro_bias_error_deg_h": None,
        "accel_bias_error_mg": None,
    }
    for t in CHECK_TIMES_S:
        row[f"position_error_m_{t:g}s"] = None
        row[f"velocity_error_m_s_{t:g}s"] = None
    window = replay.window
    if window is not None:
        row["window_s"] = window[1] - window[0]
    data = replay.input
    if not replay.aligned or window is None or data is None or not data.has_truth:
        return row
    t_end = window[1]
    q_true = _at(data.truth_stamps, data.truth_q_enu_flu, t_end)
    attitude = doc.get("attitude") or {}
    if q_true is not None and attitude:
        est = np.array([attitude["roll_deg"], attitude["pitch_deg"], attitude["yaw_deg"]])
        err = _wrap_deg(est - _rpy_deg(q_true))
        row["roll_error_deg"], row["pitch_error_deg"], row["yaw_error_deg"] = err.tolist()
    reference = reference_bias(data, t_end)
    if reference is not None and doc.get("gyro_bias_rad_s") is not None:
        gyro_err = np.asarray(doc["gyro_bias_rad_s"]) - reference[0]
        accel_err = np.asarray(doc["accel_bias_m_s2"]) - reference[1]
        row["gyro_bias_error_deg_h"] = (gyro_err * _DEG_H).tolist()
        row["accel_bias_error_mg"] = (accel_err * _MG).tolist()
    rel = _truth_relative_pos(data, t_end)
    for dt in CHECK_TIMES_S:
        t = t_end + dt
        pos = _at(replay.nav_stamps, replay.nav_pos_enu_m, t)
        vel = _at(replay.nav_stamps, replay.nav_vel_enu_m_s, t)
        pos_true = None if rel is None else _at(data.truth_stamps, rel, t)
        vel_true = _at(data.truth_stamps, data.truth_vel_enu_m_s, t)
        if pos is not None and pos_true is not None:
            row[f"position_error_m_{dt:g}s"] = float(np.linalg.norm(pos - pos_true))
        if vel is not None and vel_true is not None:
            row[f"velocity_error_m_s_{dt:g}s"] = float(np.linalg.norm(vel - vel_true))
    return row


# ---------------------------------------------------------------------------------- figures


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    return plt


def _stride(n: int) -> int:
    return max(1, n // _PLOT_POINTS)


def _save(fig: Any, path: Path, top: float = 1.0) -> None:
    """Save at the report's resolution; ``top``: the height fraction the axes may take (a
    figure legend above them, which tight_layout does not see)."""
    fig.tight_layout(rect=(0.0, 0.0, 1.0, top))
    fig.savefig(path, dpi=DPI)
    _pyplot().close(fig)


def _figure_legend(fig: Any, axes: Any) -> float:
    """One legend for the whole figure, under its title where it hides no data: each label
    once, from all ``axes``, the runs first. Returns the height fraction left for the axes
    (for :func:`_save`)."""
    handles: dict[str, Any] = {}
    for ax in np.ravel(axes):
        for handle, label in zip(*ax.get_legend_handles_labels(), strict=True):
            handles.setdefault(label, handle)
    if not handles:
        return 0.97
    labels = sorted(handles, key=lambda label: label in _REFERENCE_LABELS)
    columns = min(len(labels), 5)
    rows = -(-len(labels) // columns)
    # Title and legend rows in figure fractions (fonts in points, 72 to the inch).
    inch = float(fig.get_figheight()) * 72.0
    title, row = 20.0 / inch, 13.0 / inch
    fig.legend(
        [handles[label] for label in labels],
        labels,
        loc="upper center",
        bbox_to_anchor=(0.5, 1.0 - title),
        ncol=columns,
        fontsize=8,
        frameon=False,
    )
    # tight_layout keeps the title's height free below the top given it: the legend rows only.
    return 1.0 - rows * row


def _style(k: int, replay: Replay) -> dict[str, Any]:
    """Line style of replay k: its colour; dashed on top when it coincides with an earlier
    one (the live graph and the replay of its samples), so both stay visible."""
    style: dict[str, Any] = {"color": _COLOURS[k % len(_COLOURS)], "lw": 1.0}
    if replay.coincides_with is None:
        style["label"] = replay.label
    else:
        style.update(ls=(0, (3, 3)), lw=1.6, zorder=3)
        style["label"] = f"{replay.label} (coincides with {replay.coincides_with})"
    return style


def coincidence(a: Replay, b: Replay) -> float | None:
    """The largest position difference (m) between two runs whose navigation is the same
    (same mode and window, the same odometry stamps for the most part, positions within
    :data:`COINCIDE_M`), else None."""
    if a.mode != b.mode or not (a.aligned and b.aligned) or a.window is None or b.window is None:
        return None
    if abs(a.window[1] - b.window[1]) > 1e-6 or a.nav_stamps.size == 0 or b.nav_stamps.size == 0:
        return None
    _, ia, ib = np.intersect1d(a.nav_stamps, b.nav_stamps, return_indices=True)
    if ia.size < 0.9 * min(a.nav_stamps.size, b.nav_stamps.size):
        return None
    difference = float(np.max(np.abs(a.nav_pos_enu_m[ia] - b.nav_pos_enu_m[ib])))
    return difference if difference <= COINCIDE_M else None


def mark_coincident(replays: list[Replay]) -> list[str]:
    """Mark each run that coincides with an earlier one; a note for each."""
    notes = []
    for k, replay in enumerate(replays):
        for earlier in replays[:k]:
            if earlier.coincides_with is not None:
                continue
            difference = coincidence(earlier, replay)
            if difference is not None:
                replay.coincides_with = earlier.label
                notes.append(
                    f"{replay.label} coincides with {earlier.label} (positions within "
                    f"{difference:.1g} m): drawn dashed on top of it"
                )
                break
    return notes


def figure_imu(path: Path, data: InputData, replays: list[Replay]) -> None:
    """Raw gyro and accelerometer of an input bag, the static windows shaded; the legends
    beside the axes, where they hide no data."""
    plt = _pyplot()
    fig, axes = plt.subplots(2, 1, figsize=FIGSIZE, sharex=True)
    t0 = float(data.stamps[0]) if data.stamps.size else 0.0
    s = _stride(data.stamps.size)
    t = data.stamps[::s] - t0
    for a, name in enumerate("xyz"):
        axes[0].plot(t, np.degrees(data.gyro_rad_s[::s, a]), lw=0.6, label=name)
        axes[1].plot(t, data.accel_m_s2[::s, a], lw=0.6, label=name)
    # Runs whose windows agree to a millisecond share one shading.
    windows: dict[tuple[float, float], list[str]] = {}
    for replay in replays:
        if replay.window is not None:
            key = (round(replay.window[0], 3), round(replay.window[1], 3))
            windows.setdefault(key, []).append(replay.label)
    for (start, end), labels in windows.items():
        label = textwrap.fill(f"static window: {', '.join(labels)}", 24)
        for ax in axes:
            ax.axvspan(start - t0, end - t0, color="grey", alpha=0.15, label=label)
    axes[0].set_ylabel("gyro, deg/s")
    axes[1].set_ylabel("accelerometer, m/s²")
    axes[1].set_xlabel(f"time from the first sample ({t0:.3f} s), s")
    axes[0].set_title(f"raw IMU of {data.path.name}")
    for ax in axes:
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0, fontsize=8)
    _save(fig, path)


_BIAS_ROWS = (
    ("gyro_bias_rad_s", "gyro_bias_stddev_rad_s", _DEG_H, "gyro bias {}, deg/h"),
    ("accel_bias_m_s2", "accel_bias_stddev_m_s2", _MG, "accel bias {}, mg"),
)


def _traced(replays: list[Replay]) -> list[int]:
    """Indices of the runs with a filter trace over their window."""
    return [
        k
        for k, r in enumerate(replays)
        if r.trace is not None and r.trace["stamp_s"].size > 0 and r.window is not None
    ]


def _draw_bias_traces(axes: Any, replays: list[Replay], chosen: list[int]) -> None:
    """Bias estimates ±σ of the chosen runs over their windows on a 2 x 3 grid (gyro, accel
    by axis), the true bias dashed where the input has one."""
    truth_drawn: set[tuple[str, float]] = set()
    for k in chosen:
        replay = replays[k]
        assert replay.trace is not None and replay.window is not None
        style = _style(k, replay)
        t0 = replay.window[0]
        t = replay.trace["stamp_s"] - t0
        for i, (key, sd_key, scale, ylabel) in enumerate(_BIAS_ROWS):
            value = replay.trace[key] * scale
            sd = replay.trace[sd_key] * scale
            for a in range(3):
                ax = axes[i, a]
                ax.plot(t, value[:, a], **style)
                ax.fill_between(
                    t,
                    value[:, a] - sd[:, a],
                    value[:, a] + sd[:, a],
                    color=style["color"],
                    alpha=0.2,
                )
                ax.set_ylabel(ylabel.format("xyz"[a]))
        data = replay.input
        key_truth = (str(data.path) if data else "", t0)
        if data is not None and key_truth not in truth_drawn:
            truth_drawn.add(key_truth)
            _draw_bias_truth(axes, data, replay, t0)
    for ax in axes[1]:
        ax.set_xlabel("time from the window start, s")
    for ax in axes.flat:
        ax.grid(True, alpha=0.3)


def figure_bias(path: Path, replays: list[Replay]) -> bool:
    """The filter's bias estimates ±σ over the static window, the truth dashed."""
    chosen = _traced(replays)
    if not chosen:
        return False
    plt = _pyplot()
    fig, axes = plt.subplots(2, 3, figsize=FIGSIZE, sharex=True)
    _draw_bias_traces(axes, replays, chosen)
    fig.suptitle("fine-alignment filter: bias estimate ±1σ during the static window")
    _save(fig, path, top=_figure_legend(fig, axes))
    return True


def _draw_bias_truth(axes: Any, data: InputData, replay: Replay, t0: float) -> None:
    window = replay.window
    assert window is not None
    if data.bias_stamps is not None and data.gyro_bias_path is not None:
        assert data.accel_bias_path is not None
        sel = (data.bias_stamps >= window[0]) & (data.bias_stamps <= window[1])
        t = data.bias_stamps[sel] - t0
        paths = (data.gyro_bias_path[sel] * _DEG_H, data.accel_bias_path[sel] * _MG)
        for i, path_values in enumerate(paths):
            for a in range(3):
                axes[i, a].plot(t, path_values[:, a], "k--", lw=1.0, label="truth")
        return
    reference = reference_bias(data, window[1])
    if reference is None:
        return
    for i, (values, scale) in enumerate(((reference[0], _DEG_H), (reference[1], _MG))):
        for a in range(3):
            axes[i, a].axhline(values[a] * scale, color="k", ls="--", lw=1.0, label="truth")


def alignment_parameters(replay: Replay) -> tuple[dict[str, Any], bool]:
    """The alignment node's parameters a run used (alignment.json), or the defaults; and
    whether they were recorded."""
    given = replay.doc.get("parameters")
    defaults = {s.name: s.default for s in params.ALIGNMENT_PARAMS}
    if isinstance(given, dict):
        return {**defaults, **given}, True
    return defaults, False


@dataclass(frozen=True)
class GlanceRow:
    """σ of one group of states of one run at the window end, and the reference for each:
    what the window allows at best (attitude) or the turn-on prior (biases)."""

    sigma: FloatArray  # (3,)
    reference: FloatArray  # (3,), NaN where there is none


def glance_rows(replay: Replay) -> dict[str, GlanceRow] | None:
    """Attitude σ (deg, about E, N, U), gyro bias σ (deg/h), accel bias σ (mg) of an aligned
    run at the window end against their references; None without the numbers.

    At rest a horizontal accelerometer bias is a tilt: the tilt about east cannot be known
    better than the north bias over g (north about east likewise), and both biases keep
    their prior. The heading cannot be better than the magnetic reference itself.
    """
    doc = replay.doc
    attitude = doc.get("attitude") or {}
    keys = ("gyro_bias_stddev_rad_s", "accel_bias_stddev_m_s2")
    if (
        not replay.aligned
        or attitude.get("stddev_deg") is None
        or any(doc.get(k) is None for k in keys)
    ):
        return None
    values, _ = alignment_parameters(replay)
    accel_prior = np.asarray(values["accel_bias_sigma_mg"], float) / _MG
    q = quat_from_xyzw(np.asarray(attitude["quaternion_xyzw"], float))
    c_enu_flu = quat_to_dcm(q)
    cov_enu = c_enu_flu @ np.diag(accel_prior**2) @ c_enu_flu.T
    level = np.sqrt(np.diag(cov_enu))[[1, 0]] / STANDARD_GRAVITY_M_S2
    heading = math.radians(values["mag_heading_bias_sigma_deg"]) if values["use_mag"] else math.nan
    return {
        "attitude": GlanceRow(
            np.asarray(attitude["stddev_deg"], float), np.degrees([*level, heading])
        ),
        "gyro": GlanceRow(
            np.asarray(doc["gyro_bias_stddev_rad_s"], float) * _DEG_H,
            np.asarray(values["gyro_bias_sigma_deg_s"], float) * 3600.0,
        ),
        "accel": GlanceRow(
            np.asarray(doc["accel_bias_stddev_m_s2"], float) * _MG, accel_prior * _MG
        ),
    }


_GLANCE_PANELS = (
    (
        "attitude",
        ("tilt about E", "tilt about N", "heading (about U)"),
        "attitude σ, deg",
        "floor the window allows",
    ),
    ("gyro", ("x", "y", "z"), "gyro bias σ, deg/h", "turn-on prior"),
    ("accel", ("x", "y", "z"), "accel bias σ, mg", "turn-on prior"),
)


def figure_alignment(path: Path, replays: list[Replay]) -> bool:
    """The alignment at a glance: each run's σ per state at the window end (bars, log scale)
    against the floor the window allows or the prior, and the bias estimates ±σ over the
    window of the fine alignment (the full mode's, if there is one)."""
    rows = {k: glance_rows(r) for k, r in enumerate(replays) if r.coincides_with is None}
    shown = {k: row for k, row in rows.items() if row is not None}
    traced = [k for k in _traced(replays) if replays[k].coincides_with is None]
    if not shown:
        return False
    plt = _pyplot()
    from matplotlib import ticker

    fig = plt.figure(figsize=GLANCE_FIGSIZE)
    grid = fig.add_gridspec(3 if traced else 1, 3, height_ratios=[1.3, 1, 1] if traced else [1])
    height = 0.8 / len(shown)
    for j, (group, names, xlabel, reference_label) in enumerate(_GLANCE_PANELS):
        ax = fig.add_subplot(grid[0, j])
        drawn: list[float] = []
        for n, (k, row) in enumerate(shown.items()):
            sigma = row[group].sigma
            y = np.arange(3) + (n - (len(shown) - 1) / 2.0) * height
            colour = _COLOURS[k % len(_COLOURS)]
            ax.barh(y, sigma, height=height * 0.9, color=colour, label=replays[k].label)
            for value, at in zip(sigma, y, strict=True):
                text = f"{value:.2g}" if value < 100.0 else f"{value:.0f}"
                ax.text(value * 1.08, at, text, va="center", fontsize=6)
            drawn += [float(v) for v in sigma]
        reference = shown[next(iter(shown))][group].reference
        states = np.flatnonzero(np.isfinite(reference))
        if states.size:
            ax.vlines(
                reference[states],
                states - 0.45,
                states + 0.45,
                color="k",
                lw=2.5,
                ls="-" if group == "attitude" else (0, (1, 1)),
                label=reference_label,
            )
            drawn += [float(v) for v in reference[states]]
        finite = [v for v in drawn if math.isfinite(v) and v > 0.0]
        ax.set_xscale("log")
        low, high = (min(finite) / 2.0, max(finite) * 4.0) if finite else (0.1, 10.0)
        ax.set_xlim(low, high)
        subs = (1.0, 2.0, 5.0) if high / low < 300.0 else (1.0,)
        ax.xaxis.set_major_locator(ticker.LogLocator(subs=subs))
        ax.xaxis.set_major_formatter(ticker.FuncFormatter(lambda v, _: f"{v:g}"))
        ax.xaxis.set_minor_formatter(ticker.NullFormatter())
        ax.set_yticks(range(3), names if group == "attitude" else [f"axis {x}" for x in names])
        ax.invert_yaxis()
        ax.set_xlabel(xlabel)
        ax.grid(True, axis="x", which="major", alpha=0.3)
    if traced:
        chosen = next((k for k in traced if replays[k].mode == "full"), traced[-1])
        axes = np.array([[fig.add_subplot(grid[1 + i, a]) for a in range(3)] for i in range(2)])
        _draw_bias_traces(axes, replays, [chosen])
        for ax in axes[0]:
            ax.set_xlabel("")
        replay = replays[chosen]
        assert replay.window is not None
        length = replay.window[1] - replay.window[0]
        axes[0, 0].set_title(
            f"{replay.label}: bias estimate ±1σ over the {length:.1f} s window",
            loc="left",
            fontsize=9,
        )
    fig.suptitle("alignment at a glance: σ at the window end against what the window allows")
    _save(fig, path, top=_figure_legend(fig, fig.axes))
    return True


def _attitude_series(replay: Replay) -> tuple[FloatArray, FloatArray]:
    """Stamps and attitude ``q_enu_flu`` from the window's filter and then the navigation."""
    parts_t: list[FloatArray] = []
    parts_q: list[FloatArray] = []
    if replay.trace is not None and replay.trace["stamp_s"].size:
        parts_t.append(replay.trace["stamp_s"])
        parts_q.append(replay.trace["q_enu_flu"])
    if replay.att_stamps.size:
        parts_t.append(replay.att_stamps)
        parts_q.append(replay.att_q_enu_flu)
    if not parts_t:
        return np.zeros(0), np.zeros((0, 4))
    return np.concatenate(parts_t), np.concatenate(parts_q)


def _for_each_truth(
    replays: list[Replay], members: list[int] | None = None
) -> list[tuple[InputData, float]]:
    """(input, window end) pairs with truth, each once (of the runs `members`, or all)."""
    seen: dict[tuple[str, float], tuple[InputData, float]] = {}
    for k, replay in enumerate(replays):
        if members is not None and k not in members:
            continue
        data, window = replay.input, replay.window
        if data is not None and data.has_truth and window is not None and replay.aligned:
            seen.setdefault((str(data.path), window[1]), (data, window[1]))
    return list(seen.values())


def _truth_match(
    truth_stamps: FloatArray, t: FloatArray
) -> tuple[npt.NDArray[np.intp], npt.NDArray[np.bool_]]:
    """The truth sample nearest to each stamp, and whether it is within half a truth period
    (the optical truth loses samples where the markers are hidden)."""
    if truth_stamps.size < 2:
        return np.zeros(t.size, dtype=np.intp), np.zeros(t.size, dtype=bool)
    step = float(np.median(np.diff(truth_stamps)))
    right = np.clip(np.searchsorted(truth_stamps, t), 1, truth_stamps.size - 1)
    left = right - 1
    idx = np.where(np.abs(truth_stamps[left] - t) <= np.abs(truth_stamps[right] - t), left, right)
    ok = np.abs(truth_stamps[idx] - t) <= 0.5 * step + 1e-9
    return idx, ok


def _unwrapped_deg(angle_deg: FloatArray) -> FloatArray:
    return np.asarray(np.degrees(np.unwrap(np.radians(angle_deg))), dtype=np.float64)


def figure_attitude(path: Path, replays: list[Replay]) -> None:
    """Roll, pitch and yaw through the window and the motion. Roll and yaw are continuous
    (no ±180° jumps): the truth unwrapped, each run drawn within ±180° of it (of the first
    run where there is no truth), so a run is as far from the truth as its error."""
    plt = _pyplot()
    fig, axes = plt.subplots(3, 1, figsize=FIGSIZE, sharex=True)
    references: dict[str, tuple[FloatArray, FloatArray]] = {}
    for data, t_end in _for_each_truth(replays):
        s = _stride(data.truth_stamps.size)
        t = data.truth_stamps[::s]
        rpy = _rpy_deg(data.truth_q_enu_flu[::s])
        for a in (0, 2):
            rpy[:, a] = _unwrapped_deg(rpy[:, a])
        references.setdefault(str(data.path), (t, rpy))
        for a in range(3):
            axes[a].plot(t - t_end, rpy[:, a], "k--", lw=0.8, label="truth", zorder=4)
    first: tuple[FloatArray, FloatArray] | None = None
    for k, replay in enumerate(replays):
        if replay.window is None:
            continue
        t, q = _attitude_series(replay)
        if t.size == 0:
            continue
        s = _stride(t.size)
        t, rpy = t[::s], _rpy_deg(q[::s])
        own = references.get(str(replay.input.path)) if replay.input is not None else None
        reference = own if own is not None else first
        for a in (0, 2):
            if reference is None:
                rpy[:, a] = _unwrapped_deg(rpy[:, a])
            else:
                near = np.interp(t, reference[0], reference[1][:, a])
                rpy[:, a] = near + _wrap_deg(rpy[:, a] - near)
        if first is None:
            first = (t, rpy)
        style = _style(k, replay)
        for a in range(3):
            axes[a].plot(t - replay.window[1], rpy[:, a], **style)
    for a, name in enumerate(("roll", "pitch", "yaw (ENU)")):
        axes[a].set_ylabel(f"{name}, deg")
        axes[a].grid(True, alpha=0.3)
        axes[a].axvline(0.0, color="grey", lw=0.8)
    axes[2].set_xlabel("time from the end of the static window, s (before 0: the filter)")
    fig.suptitle("attitude of the IMU through the static window and the motion")
    _save(fig, path, top=_figure_legend(fig, axes))


def _mode_columns(replays: list[Replay]) -> list[tuple[str, list[int]]]:
    """The runs with navigation output grouped by mode, in the order of their first run."""
    columns: dict[str, list[int]] = {}
    for k, replay in enumerate(replays):
        if replay.window is not None and replay.nav_stamps.size:
            columns.setdefault(replay.mode, []).append(k)
    return list(columns.items())


def figure_navigation(path: Path, replays: list[Replay], what: str) -> bool:
    """Velocity or position (ENU) after the window: a column per mode, each on its own
    scale (coarse alone drifts kilometres where fine alignment drifts metres), truth dashed."""
    columns = _mode_columns(replays)
    if not columns:
        return False
    plt = _pyplot()
    fig, axes = plt.subplots(3, len(columns), figsize=FIGSIZE, sharex=True, squeeze=False)
    unit = "m/s" if what == "velocity" else "m"
    for j, (mode, members) in enumerate(columns):
        for data, t_end in _for_each_truth(replays, members):
            if what == "velocity":
                truth: FloatArray | None = data.truth_vel_enu_m_s
            else:
                truth = _truth_relative_pos(data, t_end)
            if truth is None:
                continue
            sel = data.truth_stamps >= t_end
            for a in range(3):
                axes[a, j].plot(
                    data.truth_stamps[sel] - t_end,
                    truth[sel, a],
                    "k--",
                    lw=0.8,
                    label="truth",
                    zorder=4,
                )
        for k in members:
            replay = replays[k]
            assert replay.window is not None
            values = replay.nav_vel_enu_m_s if what == "velocity" else replay.nav_pos_enu_m
            s = _stride(replay.nav_stamps.size)
            style = _style(k, replay)
            for a in range(3):
                axes[a, j].plot(replay.nav_stamps[::s] - replay.window[1], values[::s, a], **style)
        axes[0, j].set_title(f"mode {mode}", fontsize=10)
        axes[2, j].set_xlabel("time from the window end, s")
    for a, name in enumerate(("east", "north", "up")):
        axes[a, 0].set_ylabel(f"{name}, {unit}")
    for ax in axes.flat:
        ax.grid(True, alpha=0.3)
    origin = " (from where the unit stood at the window end)" if what == "position" else ""
    fig.suptitle(f"{what} in ENU{origin}, each mode on its own scale")
    _save(fig, path, top=_figure_legend(fig, axes))
    return True


def attitude_errors_deg(replay: Replay) -> tuple[FloatArray, FloatArray]:
    """Stamps and the attitude error (deg) about E, N, U against the truth: the rotation
    from the true attitude to the estimate, so never beyond 180° and free of the Euler
    angles' jumps and of their blow-up near ±90° pitch."""
    data = replay.input
    t, q = _attitude_series(replay)
    if data is None or not data.has_truth or t.size == 0:
        return np.zeros(0), np.zeros((0, 3))
    idx, ok = _truth_match(data.truth_stamps, t)
    q_err = quat_multiply(q[ok], quat_conjugate(data.truth_q_enu_flu[idx[ok]]))
    return t[ok], np.degrees(quat_to_rotvec(q_err))


def figure_errors(path: Path, replays: list[Replay]) -> bool:
    """Errors against the truth: attitude (rotation error about E, N, U), speed error and
    horizontal and vertical position error on log scales (coarse and fine differ by
    orders of magnitude)."""
    with_truth = [
        k for k, r in enumerate(replays) if r.input is not None and r.input.has_truth and r.aligned
    ]
    if not with_truth:
        return False
    plt = _pyplot()
    fig, axes = plt.subplots(2, 3, figsize=FIGSIZE, sharex=True)
    for k in with_truth:
        replay = replays[k]
        data, window = replay.input, replay.window
        if data is None or window is None:
            continue
        style = _style(k, replay)
        t_end = window[1]
        t, err = attitude_errors_deg(replay)
        for a in range(3):
            axes[0, a].plot(t - t_end, err[:, a], **style)
        rel = _truth_relative_pos(data, t_end)
        if replay.nav_stamps.size and rel is not None:
            idx, ok = _truth_match(data.truth_stamps, replay.nav_stamps)
            t = replay.nav_stamps[ok] - t_end
            dv = replay.nav_vel_enu_m_s[ok] - data.truth_vel_enu_m_s[idx[ok]]
            dp = replay.nav_pos_enu_m[ok] - rel[idx[ok]]
            axes[1, 0].plot(t, np.linalg.norm(dv, axis=1), **style)
            axes[1, 1].plot(t, np.linalg.norm(dp[:, :2], axis=1), **style)
            axes[1, 2].plot(t, np.abs(dp[:, 2]), **style)
    labels = (
        (
            "attitude error about E, deg",
            "attitude error about N, deg",
            "attitude error about U, deg",
        ),
        ("|velocity error|, m/s", "horizontal position error, m", "|vertical position error|, m"),
    )
    for i in range(2):
        for a in range(3):
            axes[i, a].set_ylabel(labels[i][a])
            axes[i, a].grid(True, alpha=0.3)
            axes[i, a].axvline(0.0, color="grey", lw=0.8)
    for ax in axes[1]:
        ax.set_yscale("log")
        # The first samples after the window end are errors of micrometres: five decades
        # below the largest error are enough.
        low, high = ax.get_ylim()
        ax.set_ylim(max(low, high * 1e-5), high)
        ax.set_xlabel("time from the window end, s")
    fig.suptitle("errors against the truth (/truth/pose)")
    _save(fig, path, top=_figure_legend(fig, axes))
    return True


# ---------------------------------------------------------------------------------- page

GLANCE_CAPTION = (
    "the alignment at a glance: each run's σ at the end of the static window (bars, log "
    "scale) against what the window allows: the tilt cannot be known better than the "
    "horizontal accelerometer bias over g, nor the heading better than the magnetic "
    "reference; the bias σ against their turn-on priors (how much the rest taught the "
    "filter); below, the bias estimates ±1σ over the window"
)


def _fmt(value: Any, digits: int = 3) -> str:
    if value is None:
        return "n/a"
    if isinstance(value, list):
        return ", ".join(_fmt(v, digits) for v in value)
    if isinstance(value, float):
        return f"{value:.{digits}g}" if abs(value) >= 1e-3 or value == 0 else f"{value:.2e}"
    return html.escape(str(value))


def _table(rows: list[list[str]], header: list[str], table_id: str) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    body = "\n".join("<tr>" + "".join(f"<td>{c}</td>" for c in row) + "</tr>" for row in rows)
    return (
        f'<table id="{table_id}">\n<thead><tr>{head}</tr></thead>\n'
        f"<tbody>\n{body}\n</tbody></table>"
    )


def page(
    replays: list[Replay],
    summary: list[dict[str, Any]],
    figures: list[tuple[str, str]],
    notes: list[str],
    final_dir: Path,
) -> str:
    header = ["replay", "mode", "status", "window, s", "roll err, deg", "pitch err, deg"]
    header += ["yaw err, deg", "gyro bias err x, y, z, deg/h", "accel bias err x, y, z, mg"]
    for t in CHECK_TIMES_S:
        header += [f"|pos err| +{t:g} s, m", f"|vel err| +{t:g} s, m/s"]
    rows = []
    for replay, row in zip(replays, summary, strict=True):
        link = os.path.relpath(replay.out.resolve() / "alignment.json", final_dir)
        cells = [
            f'<a href="{html.escape(link)}">{html.escape(replay.label)}</a>',
            _fmt(row["mode"]),
            _fmt(row["status"]),
            _fmt(row["window_s"], 4),
            _fmt(row["roll_error_deg"]),
            _fmt(row["pitch_error_deg"]),
            _fmt(row["yaw_error_deg"]),
            _fmt(row["gyro_bias_error_deg_h"]),
            _fmt(row["accel_bias_error_mg"]),
        ]
        for t in CHECK_TIMES_S:
            cells += [
                _fmt(row[f"position_error_m_{t:g}s"]),
                _fmt(row[f"velocity_error_m_s_{t:g}s"]),
            ]
        rows.append(cells)
    est_header = ["replay", "roll, deg", "pitch, deg", "yaw (ENU), deg", "heading, deg"]
    est_header += ["attitude σ (E, N, U), deg", "gyro bias ±σ, deg/h", "accel bias ±σ, mg"]
    est_rows = []
    for replay in replays:
        doc = replay.doc
        att = doc.get("attitude") or {}
        cells = [html.escape(replay.label)]
        cells += [_fmt(att.get(k)) for k in ("roll_deg", "pitch_deg", "yaw_deg", "heading_deg")]
        cells.append(_fmt(att.get("stddev_deg")))
        for key, scale in (("gyro_bias", _DEG_H), ("accel_bias", _MG)):
            unit = "rad_s" if key == "gyro_bias" else "m_s2"
            value, sd = doc.get(f"{key}_{unit}"), doc.get(f"{key}_stddev_{unit}")
            if value is None or sd is None:
                cells.append("n/a")
            else:
                cells.append(
                    ", ".join(
                        f"{v * scale:.3g} ± {s * scale:.3g}" for v, s in zip(value, sd, strict=True)
                    )
                )
        est_rows.append(cells)
    imgs = "\n".join(
        f'<figure><img src="{html.escape(name)}" alt="{html.escape(caption)}" width="1000">'
        f"<figcaption>{html.escape(caption)}</figcaption></figure>"
        for name, caption in figures
    )
    note_items = "\n".join(f"<li>{html.escape(n)}</li>" for n in notes)
    style = (
        "body{font-family:sans-serif;margin:1.5em;max-width:1100px}"
        "table{border-collapse:collapse;font-size:0.85em;margin:0.5em 0 1.5em}"
        "td,th{border:1px solid #bbb;padding:0.25em 0.5em;text-align:right}"
        "td:first-child,th:first-child{text-align:left}th{background:#eee}"
        "figure{margin:1em 0}figcaption{font-size:0.9em;color:#444}"
        "img{max-width:100%;height:auto}"
    )
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>inalign report</title>
<style>{style}</style></head>
<body>
<h1>inalign report: {run_count(replays)}</h1>
<h2>Errors against the truth</h2>
<p>Attitude error at the end of the static window (estimate minus truth, Euler angles
REP-103); bias errors: estimate minus the true bias at the window end; position and velocity
errors (3-D norms) the given time after it. n/a: no truth, or the record ends earlier.
The numbers are also in <a href="summary.json">summary.json</a>.</p>
{_table(rows, header, "summary")}
<h2>Estimates (alignment.json)</h2>
{_table(est_rows, est_header, "estimates")}
<h2>Figures</h2>
{imgs}
<h2>Notes</h2>
<ul>
{note_items}
</ul>
</body></html>
"""


def _labels(outputs: list[Path]) -> list[str]:
    names = [p.resolve().name for p in outputs]
    labels = []
    for k, path in enumerate(outputs):
        name = names[k]
        if names.count(name) > 1:
            name = f"{path.resolve().parent.name}/{name}"
        if name in labels:
            name = f"{name} ({k + 1})"
        labels.append(name)
    return labels


def run(args: argparse.Namespace) -> int:
    refuse_existing_output(args.output, args.overwrite)
    outputs: list[Path] = list(args.outputs)
    replays = [
        read_replay(out, label) for out, label in zip(outputs, _labels(outputs), strict=True)
    ]
    notes: list[str] = []
    inputs: dict[Path, InputData] = {}
    for replay in replays:
        path = locate_input(replay)
        if path is None:
            name = (replay.doc.get("input") or {}).get("bag")
            message = f"{replay.label}: input bag {name!r} not found: no raw IMU nor truth"
            print(f"inalign report: warning: {message}", file=sys.stderr)
            notes.append(message)
            continue
        if path not in inputs:
            topic = (replay.doc.get("input") or {}).get("imu_topic") or "/imu/data_raw"
            inputs[path] = read_input(path, topic)
        replay.input = inputs[path]
    for data in inputs.values():
        ends = [r.window[1] for r in replays if r.input is data and r.window is not None]
        if data.metadata is not None and ends:
            resimulate_bias(data, max(ends) + 1.0)
    summary = [summary_row(r) for r in replays]
    notes += mark_coincident(replays)
    with output_path(args.output, overwrite=args.overwrite) as out_dir:
        out_dir.mkdir()
        final_dir = args.output.resolve()
        figures: list[tuple[str, str]] = []
        if figure_alignment(out_dir / "alignment.png", replays):
            figures.append(("alignment.png", GLANCE_CAPTION))
            if any(not alignment_parameters(r)[1] for r in replays if r.aligned):
                notes.append(
                    "alignment.png: a run without parameters in its alignment.json is drawn "
                    "against the default priors"
                )
        if figure_bias(out_dir / "bias.png", replays):
            figures.append(("bias.png", "bias estimates ±1σ of the fine-alignment filter"))
        else:
            notes.append("no filter trace (mode coarse, or replays without filter.npz)")
        if any(r.window is not None for r in replays):
            figure_attitude(out_dir / "attitude.png", replays)
            figures.append(
                ("attitude.png", "roll, pitch and yaw through the window and the motion")
            )
        if figure_navigation(out_dir / "velocity.png", replays, "velocity"):
            figures.append(
                ("velocity.png", "velocity after the window, without and with fine alignment")
            )
            figure_navigation(out_dir / "position.png", replays, "position")
            figures.append(("position.png", "position after the window, a column per mode"))
        else:
            notes.append("no navigation output (no run aligned)")
        if figure_errors(out_dir / "errors.png", replays):
            figures.append(("errors.png", "errors against the truth"))
        for k, data in enumerate(inputs.values()):
            name = f"imu_{k + 1}.png"
            figure_imu(out_dir / name, data, [r for r in replays if r.input is data])
            figures.append((name, f"raw IMU of {data.path}"))
        if any(data.has_truth for data in inputs.values()):
            notes.append(
                "truth: attitude and position from /truth/pose, velocity its time derivative; "
                "the estimated attitude is /imu/data (the IMU frame), position and velocity "
                "/odometry/ins; the attitude error is the rotation from the true attitude to "
                "the estimate, about E, N and U"
            )
        for data in inputs.values():
            if data.metadata is not None and data.bias_reference != "none":
                notes.append(f"true bias of {data.path.name}: {data.bias_reference}")
        html_text = page(replays, summary, figures, notes, final_dir)
        (out_dir / "index.html").write_text(html_text)
        document = {"replays": summary, "check_times_s": list(CHECK_TIMES_S), "notes": notes}
        text = json.dumps(_json_safe(document), indent=2, allow_nan=False)
        (out_dir / "summary.json").write_text(text + "\n")
    print(f"wrote {args.output}/index.html ({len(figures)} figures, {run_count(replays)})")
    return 0


def run_count(replays: list[Replay]) -> str:
    """'3 replays and 1 live run': what the report holds."""
    live = sum(r.live for r in replays)
    parts = [f"{len(replays) - live} replay{'s' if len(replays) - live != 1 else ''}"]
    if live:
        parts.append(f"{live} live run{'s' if live != 1 else ''}")
    return " and ".join(parts)


def _json_safe(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_safe(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value
