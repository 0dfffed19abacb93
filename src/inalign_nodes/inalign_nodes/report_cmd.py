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
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from inalign_core import earth
from inalign_core.imu import STANDARD_GRAVITY_M_S2
from inalign_core.rotation import quat_from_xyzw, quat_rotate, quat_to_dcm, quat_to_euler
from inalign_core.types import FloatArray
from inalign_nodes import cdr
from inalign_nodes.bagio import TRUTH_KEY, BagError, ImuBagReader, open_bag
from inalign_nodes.cli import CliError, output_path

ODOMETRY_TOPIC = "/odometry/ins"
IMU_DATA_TOPIC = "/imu/data"
TRUTH_TOPIC = "/truth/pose"
# The table's position and velocity errors are read this long after the window end.
CHECK_TIMES_S = (10.0, 20.0)
FIGSIZE = (10.0, 6.0)
DPI = 100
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


def _save(fig: Any, path: Path) -> None:
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    _pyplot().close(fig)


def figure_imu(path: Path, data: InputData, replays: list[Replay]) -> None:
    """Raw gyro and accelerometer of an input bag, the static windows shaded."""
    plt = _pyplot()
    fig, axes = plt.subplots(2, 1, figsize=FIGSIZE, sharex=True)
    t0 = float(data.stamps[0]) if data.stamps.size else 0.0
    s = _stride(data.stamps.size)
    t = data.stamps[::s] - t0
    for a, name in enumerate("xyz"):
        axes[0].plot(t, np.degrees(data.gyro_rad_s[::s, a]), lw=0.6, label=name)
        axes[1].plot(t, data.accel_m_s2[::s, a], lw=0.6, label=name)
    windows: dict[tuple[float, float], list[str]] = {}
    for replay in replays:
        if replay.window is not None:
            windows.setdefault(replay.window, []).append(replay.label)
    for (start, end), labels in windows.items():
        for ax in axes:
            ax.axvspan(
                start - t0,
                end - t0,
                color="grey",
                alpha=0.15,
                label=f"static window ({', '.join(labels)})" if ax is axes[0] else None,
            )
    axes[0].set_ylabel("gyro, deg/s")
    axes[1].set_ylabel("accelerometer, m/s²")
    axes[1].set_xlabel(f"time from the first sample ({t0:.3f} s), s")
    axes[0].set_title(f"raw IMU of {data.path.name}")
    for ax in axes:
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper right", fontsize=8, ncol=2)
    _save(fig, path)


def figure_bias(path: Path, replays: list[Replay]) -> bool:
    """The filter's bias estimates ±σ over the static window, the truth dashed."""
    traced = [r for r in replays if r.trace is not None and r.trace["stamp_s"].size > 0]
    if not traced:
        return False
    plt = _pyplot()
    fig, axes = plt.subplots(2, 3, figsize=FIGSIZE, sharex=True)
    rows = (
        ("gyro_bias_rad_s", "gyro_bias_stddev_rad_s", _DEG_H, "gyro bias {}, deg/h"),
        ("accel_bias_m_s2", "accel_bias_stddev_m_s2", _MG, "accel bias {}, mg"),
    )
    truth_drawn: set[tuple[str, float]] = set()
    for k, replay in enumerate(replays):
        if replay.trace is None or replay.trace["stamp_s"].size == 0 or replay.window is None:
            continue
        colour = _COLOURS[k % len(_COLOURS)]
        t0 = replay.window[0]
        t = replay.trace["stamp_s"] - t0
        for i, (key, sd_key, scale, ylabel) in enumerate(rows):
            value = replay.trace[key] * scale
            sd = replay.trace[sd_key] * scale
            for a in range(3):
                ax = axes[i, a]
                ax.plot(t, value[:, a], color=colour, label=replay.label)
                ax.fill_between(
                    t, value[:, a] - sd[:, a], value[:, a] + sd[:, a], color=colour, alpha=0.2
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
    axes[0, 0].legend(loc="best", fontsize=8)
    fig.suptitle("fine-alignment filter: bias estimate ±1σ during the static window")
    _save(fig, path)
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


def _attitude_series(replay: Replay) -> tuple[FloatArray, FloatArray]:
    """Stamps and roll, pitch, yaw (deg) from the window's filter and then the navigation."""
    parts_t: list[FloatArray] = []
    parts_q: list[FloatArray] = []
    if replay.trace is not None and replay.trace["stamp_s"].size:
        parts_t.append(replay.trace["stamp_s"])
        parts_q.append(replay.trace["q_enu_flu"])
    if replay.att_stamps.size:
        parts_t.append(replay.att_stamps)
        parts_q.append(replay.att_q_enu_flu)
    if not parts_t:
        return np.zeros(0), np.zeros((0, 3))
    return np.concatenate(parts_t), _rpy_deg(np.concatenate(parts_q))


def _for_each_truth(replays: list[Replay]) -> list[tuple[InputData, float]]:
    """(input, window end) pairs with truth, each once."""
    seen: dict[tuple[str, float], tuple[InputData, float]] = {}
    for replay in replays:
        data, window = replay.input, replay.window
        if data is not None and data.has_truth and window is not None and replay.aligned:
            seen.setdefault((str(data.path), window[1]), (data, window[1]))
    return list(seen.values())


def figure_attitude(path: Path, replays: list[Replay]) -> None:
    plt = _pyplot()
    fig, axes = plt.subplots(3, 1, figsize=FIGSIZE, sharex=True)
    for k, replay in enumerate(replays):
        if replay.window is None:
            continue
        t, rpy = _attitude_series(replay)
        if t.size == 0:
            continue
        s = _stride(t.size)
        rpy[:, 2] = np.degrees(np.unwrap(np.radians(rpy[:, 2])))
        for a in range(3):
            axes[a].plot(
                t[::s] - replay.window[1],
                rpy[::s, a],
                color=_COLOURS[k % len(_COLOURS)],
                lw=1.0,
                label=replay.label,
            )
    for data, t_end in _for_each_truth(replays):
        s = _stride(data.truth_stamps.size)
        rpy = _rpy_deg(data.truth_q_enu_flu[::s])
        rpy[:, 2] = np.degrees(np.unwrap(np.radians(rpy[:, 2])))
        for a in range(3):
            axes[a].plot(data.truth_stamps[::s] - t_end, rpy[:, a], "k--", lw=0.8, label="truth")
    for a, name in enumerate(("roll", "pitch", "yaw (ENU)")):
        axes[a].set_ylabel(f"{name}, deg")
        axes[a].grid(True, alpha=0.3)
        axes[a].axvline(0.0, color="grey", lw=0.8)
    axes[0].legend(loc="best", fontsize=8)
    axes[2].set_xlabel("time from the end of the static window, s (before 0: the filter)")
    fig.suptitle("attitude of the IMU through the static window and the motion")
    _save(fig, path)


def figure_navigation(path: Path, replays: list[Replay], what: str) -> None:
    """Velocity or position (ENU) after the window, one line per replay, truth dashed."""
    plt = _pyplot()
    fig, axes = plt.subplots(3, 1, figsize=FIGSIZE, sharex=True)
    unit = "m/s" if what == "velocity" else "m"
    for k, replay in enumerate(replays):
        if replay.window is None or replay.nav_stamps.size == 0:
            continue
        values = replay.nav_vel_enu_m_s if what == "velocity" else replay.nav_pos_enu_m
        s = _stride(replay.nav_stamps.size)
        for a in range(3):
            axes[a].plot(
                replay.nav_stamps[::s] - replay.window[1],
                values[::s, a],
                color=_COLOURS[k % len(_COLOURS)],
                lw=1.0,
                label=replay.label,
            )
    for data, t_end in _for_each_truth(replays):
        if what == "velocity":
            truth: FloatArray | None = data.truth_vel_enu_m_s
        else:
            truth = _truth_relative_pos(data, t_end)
        if truth is None:
            continue
        sel = data.truth_stamps >= t_end
        for a in range(3):
            axes[a].plot(
                data.truth_stamps[sel] - t_end, truth[sel, a], "k--", lw=0.8, label="truth"
            )
    for a, name in enumerate(("east", "north", "up")):
        axes[a].set_ylabel(f"{name}, {unit}")
        axes[a].grid(True, alpha=0.3)
    axes[0].legend(loc="best", fontsize=8)
    axes[2].set_xlabel("time from the end of the static window, s")
    origin = " (from where the unit stood at the window end)" if what == "position" else ""
    fig.suptitle(f"{what} in ENU{origin}")
    _save(fig, path)


def figure_errors(path: Path, replays: list[Replay]) -> bool:
    """Errors against the truth: attitude angles, speed error, horizontal and vertical."""
    with_truth = [r for r in replays if r.input is not None and r.input.has_truth and r.aligned]
    if not with_truth:
        return False
    plt = _pyplot()
    fig, axes = plt.subplots(2, 3, figsize=FIGSIZE, sharex=True)
    for k, replay in enumerate(replays):
        data, window = replay.input, replay.window
        if replay not in with_truth or data is None or window is None:
            continue
        colour = _COLOURS[k % len(_COLOURS)]
        t_end = window[1]
        t, rpy = _attitude_series(replay)
        if t.size:
            idx = np.clip(np.searchsorted(data.truth_stamps, t), 0, data.truth_stamps.size - 1)
            err = _wrap_deg(rpy - _rpy_deg(data.truth_q_enu_flu[idx]))
            for a in range(3):
                axes[0, a].plot(t - t_end, err[:, a], color=colour, lw=1.0, label=replay.label)
        rel = _truth_relative_pos(data, t_end)
        if replay.nav_stamps.size and rel is not None:
            t = replay.nav_stamps
            idx = np.clip(np.searchsorted(data.truth_stamps, t), 0, data.truth_stamps.size - 1)
            dv = replay.nav_vel_enu_m_s - data.truth_vel_enu_m_s[idx]
            dp = replay.nav_pos_enu_m - rel[idx]
            axes[1, 0].plot(t - t_end, np.linalg.norm(dv, axis=1), color=colour, lw=1.0)
            axes[1, 1].plot(t - t_end, np.linalg.norm(dp[:, :2], axis=1), color=colour, lw=1.0)
            axes[1, 2].plot(t - t_end, dp[:, 2], color=colour, lw=1.0)
    labels = (
        ("roll error, deg", "pitch error, deg", "yaw error, deg"),
        ("|velocity error|, m/s", "horizontal position error, m", "vertical position error, m"),
    )
    for i in range(2):
        for a in range(3):
            axes[i, a].set_ylabel(labels[i][a])
            axes[i, a].grid(True, alpha=0.3)
            axes[i, a].axvline(0.0, color="grey", lw=0.8)
    for ax in axes[1]:
        ax.set_xlabel("time from the window end, s")
    axes[0, 0].legend(loc="best", fontsize=8)
    fig.suptitle("errors against the truth (/truth/pose)")
    _save(fig, path)
    return True


# ---------------------------------------------------------------------------------- page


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
<h1>inalign report: {len(replays)} replay(s)</h1>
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
    with output_path(args.output, overwrite=args.overwrite) as out_dir:
        out_dir.mkdir()
        final_dir = args.output.resolve()
        figures: list[tuple[str, str]] = []
        if figure_bias(out_dir / "bias.png", replays):
            figures.append(("bias.png", "bias estimates ±1σ of the fine-alignment filter"))
        else:
            notes.append("no filter trace (mode coarse, or replays without filter.npz)")
        figure_attitude(out_dir / "attitude.png", replays)
        figures.append(("attitude.png", "roll, pitch and yaw through the window and the motion"))
        figure_navigation(out_dir / "velocity.png", replays, "velocity")
        figures.append(
            ("velocity.png", "velocity after the window, without and with fine alignment")
        )
        figure_navigation(out_dir / "position.png", replays, "position")
        figures.append(("position.png", "position after the window"))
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
                "/odometry/ins"
            )
        for data in inputs.values():
            if data.metadata is not None and data.bias_reference != "none":
                notes.append(f"true bias of {data.path.name}: {data.bias_reference}")
        html_text = page(replays, summary, figures, notes, final_dir)
        (out_dir / "index.html").write_text(html_text)
        document = {"replays": summary, "check_times_s": list(CHECK_TIMES_S), "notes": notes}
        text = json.dumps(_json_safe(document), indent=2, allow_nan=False)
        (out_dir / "summary.json").write_text(text + "\n")
    print(f"wrote {args.output}/index.html ({len(figures)} figures, {len(replays)} replay(s))")
    return 0


def _json_safe(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_safe(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value
