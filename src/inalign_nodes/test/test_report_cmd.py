"""`inalign report`: figures and table from simulated replays; errors against truth are physical."""

from __future__ import annotations

import contextlib
import io
import json
import math
import shutil
import struct
import warnings
from dataclasses import dataclass
from html.parser import HTMLParser
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from inalign_nodes import cli, report_cmd
from inalign_nodes.bagio import POSE_TYPE, BagWriter, typestore
from inalign_nodes.report_cmd import read_topics

G = 9.80665


class _Page(HTMLParser):
    """Collects <img src>, <a href> and the cells of every table row, by table id."""

    def __init__(self) -> None:
        super().__init__()
        self.sources: list[str] = []
        self.links: list[str] = []
        self.tables: dict[str, list[list[str]]] = {}
        self._table: str | None = None
        self._row: list[str] | None = None
        self._cell: list[str] | None = None
        self._in_body = False

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        a = dict(attrs)
        if tag == "img" and a.get("src"):
            self.sources.append(str(a["src"]))
        elif tag == "a" and a.get("href"):
            self.links.append(str(a["href"]))
        elif tag == "table":
            self._table = str(a.get("id"))
            self.tables[self._table] = []
        elif tag == "tbody":
            self._in_body = True
        elif tag == "tr" and self._in_body:
            self._row = []
        elif tag == "td" and self._row is not None:
            self._cell = []

    def handle_endtag(self, tag: str) -> None:
        if tag == "td" and self._row is not None and self._cell is not None:
            self._row.append("".join(self._cell).strip())
            self._cell = None
        elif tag == "tr" and self._row is not None and self._table is not None:
            self.tables[self._table].append(self._row)
            self._row = None
        elif tag == "tbody":
            self._in_body = False

    def handle_data(self, data: str) -> None:
        if self._cell is not None:
            self._cell.append(data)


@dataclass
class ReportRun:
    """The replays, the report over them, and each figure as the report drew it."""

    paths: dict[str, Path]
    figures: dict[str, Any]
    stdout: str


@pytest.fixture(scope="module")
def report_run(tmp_path_factory: pytest.TempPathFactory) -> ReportRun:
    """A 25 s rest + 23 s pendulum swing at 50 Hz, replayed in modes coarse and full, and a
    live run that is the full replay of the same samples (as `inalign_demo` makes it)."""
    root = tmp_path_factory.mktemp("report")
    bag = root / "pendulum"
    argv = ["simulate", "static-pendulum", "-o", str(bag), "--rate", "50"]
    assert cli.main([*argv, "--rest", "25", "--duration", "48", "--seed", "2"]) == 0
    paths = {"bag": bag}
    for mode in ("coarse", "full"):
        paths[mode] = root / mode
        assert cli.main(["replay", str(bag), "-o", str(paths[mode]), "--mode", mode]) == 0
    paths["live"] = root / "live"
    shutil.copytree(paths["full"], paths["live"])
    doc = json.loads((paths["live"] / "alignment.json").read_text())
    doc["source"] = "live graph: alignment/result (here a copy of the full replay)"
    (paths["live"] / "alignment.json").write_text(json.dumps(doc))
    paths["report"] = root / "report"
    figures: dict[str, Any] = {}
    save = report_cmd._save

    def keep(fig: Any, path: Path, *args: Any, **kwargs: Any) -> None:
        save(fig, path, *args, **kwargs)
        figures[path.name] = fig

    with pytest.MonkeyPatch.context() as patch, contextlib.redirect_stdout(io.StringIO()) as out:
        patch.setattr(report_cmd, "_save", keep)
        runs = [str(paths[k]) for k in ("coarse", "full", "live")]
        assert cli.main(["report", *runs, "-o", str(paths["report"])]) == 0
    return ReportRun(paths, figures, out.getvalue())


@pytest.fixture(scope="module")
def replays(report_run: ReportRun) -> dict[str, Path]:
    return report_run.paths


def _page(report: Path) -> _Page:
    parser = _Page()
    parser.feed((report / "index.html").read_text())
    return parser


def _numbers(cell: str) -> list[float]:
    return [float(v) for v in cell.split(",")]


def test_every_figure_is_a_valid_png_of_laptop_size(replays: dict[str, Path]) -> None:
    from matplotlib import image

    pngs = sorted(replays["report"].glob("*.png"))
    names = {p.name for p in pngs}
    expected = {"alignment.png", "bias.png", "attitude.png", "velocity.png", "position.png"}
    assert expected | {"errors.png"} <= names
    for png in pngs:
        data = png.read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n", png.name
        width, height = struct.unpack(">II", data[16:24])
        # The alignment at a glance is taller: its sigma bars above the bias traces.
        assert (width, height) == ((1000, 750) if png.name == "alignment.png" else (1000, 600))
        pixels = image.imread(png)
        assert pixels.shape[:2] == (height, width)
        assert float(np.std(pixels)) > 0.0, png.name


def test_every_image_and_link_of_the_page_resolves(replays: dict[str, Path]) -> None:
    report = replays["report"]
    page = _page(report)
    assert len(page.sources) >= 5
    for target in page.sources + page.links:
        assert (report / target).resolve().is_file(), target


def test_the_table_has_one_row_per_replay_with_finite_numbers(replays: dict[str, Path]) -> None:
    rows = _page(replays["report"]).tables["summary"]
    assert [r[0] for r in rows] == ["coarse", "full", "live"]
    assert [r[1] for r in rows] == ["coarse", "full", "full"]
    for row in rows:
        values = [v for cell in row[3:] for v in _numbers(cell)]
        assert len(values) == 1 + 3 + 3 + 3 + 4
        assert all(math.isfinite(v) for v in values)


def _summary(replays: dict[str, Path]) -> dict[str, dict[str, Any]]:
    doc = json.loads((replays["report"] / "summary.json").read_text())
    return {row["label"]: row for row in doc["replays"]}


def test_tilt_error_is_the_horizontal_accelerometer_bias_over_g(
    replays: dict[str, Path],
) -> None:
    # At rest a horizontal accelerometer bias is indistinguishable from tilt: leveling
    # (coarse or filtered) is off by b/g, pitch by +b_x/g and roll by -b_y/g (body axes).
    for row in _summary(replays).values():
        bx, by, _ = (v * 1e-3 * G for v in row["accel_bias_error_mg"])
        assert math.radians(row["pitch_error_deg"]) == pytest.approx(bx / G, abs=1e-3)
        assert math.radians(row["roll_error_deg"]) == pytest.approx(-by / G, abs=1e-3)


def test_fine_alignment_finds_the_observable_errors_within_its_own_sigma(
    replays: dict[str, Path],
) -> None:
    row = _summary(replays)["full"]
    doc = json.loads((replays["full"] / "alignment.json").read_text())
    gyro_sd_deg_h = np.degrees(doc["gyro_bias_stddev_rad_s"]) * 3600.0
    accel_sd_mg = np.asarray(doc["accel_bias_stddev_m_s2"]) / G * 1e3
    assert np.all(np.abs(row["gyro_bias_error_deg_h"]) < 4.0 * gyro_sd_deg_h)
    # z is along gravity: observable at rest, unlike x and y
    assert abs(row["accel_bias_error_mg"][2]) < 4.0 * accel_sd_mg[2]
    # the magnetometer heading: within the filter's own yaw sigma
    assert abs(row["yaw_error_deg"]) < 3.0 * doc["attitude"]["stddev_deg"][2]
    coarse = _summary(replays)["coarse"]
    # coarse has zero biases: its error is minus the true turn-on bias (GX2: 0.1-0.3 deg/s)
    assert np.all(np.abs(coarse["gyro_bias_error_deg_h"]) > 0.09 * 3600.0)


def test_fine_alignment_navigates_better_than_coarse_alone(replays: dict[str, Path]) -> None:
    rows = _summary(replays)
    for key in ("position_error_m_20s", "velocity_error_m_s_20s"):
        assert rows["full"][key] < 0.5 * rows["coarse"][key]


def test_replay_writes_the_filter_trace_over_the_static_window(replays: dict[str, Path]) -> None:
    doc = json.loads((replays["full"] / "alignment.json").read_text())
    with np.load(replays["full"] / "filter.npz") as trace:
        t = trace["stamp_s"]
        assert t.size >= 10 and np.all(np.diff(t) > 0)
        assert doc["static_window"]["start"] <= t[0] and t[-1] == doc["static_window"]["end"]
        np.testing.assert_allclose(trace["gyro_bias_rad_s"][-1], doc["gyro_bias_rad_s"])
        np.testing.assert_allclose(trace["accel_bias_m_s2"][-1], doc["accel_bias_m_s2"])
        np.testing.assert_allclose(
            trace["accel_bias_stddev_m_s2"][-1], doc["accel_bias_stddev_m_s2"], rtol=1e-9
        )
        # the filter learns: the gyro bias sigma shrinks over the window
        sd = trace["gyro_bias_stddev_rad_s"]
        assert np.all(sd[-1] < sd[0])
    with np.load(replays["coarse"] / "filter.npz") as trace:
        assert trace["stamp_s"].shape == (0,) and trace["gyro_bias_rad_s"].shape == (0, 3)


def _lines(ax: Any) -> dict[str, Any]:
    return {line.get_label(): line for line in ax.get_lines()}


def test_each_mode_gets_its_own_panels_and_scale_for_position_and_velocity(
    report_run: ReportRun,
) -> None:
    for name in ("position.png", "velocity.png"):
        axes = np.array(report_run.figures[name].axes).reshape(3, -1)
        assert [ax.get_title() for ax in axes[0]] == ["mode coarse", "mode full"], name
        assert set(_lines(axes[0, 1])) >= {"full", "truth"}
    for row in np.array(report_run.figures["position.png"].axes).reshape(3, -1):
        coarse, full = (np.ptp(ax.get_ylim()) for ax in row)
        # Coarse alone drifts far more: on a shared axis full would be a flat line.
        assert coarse > 3.0 * full


def test_a_live_run_that_repeats_a_replay_is_drawn_dashed_on_it_and_said_to_coincide(
    report_run: ReportRun,
) -> None:
    label = "live (coincides with full)"
    for name, ax in (
        ("position.png", report_run.figures["position.png"].axes[1]),
        ("attitude.png", report_run.figures["attitude.png"].axes[0]),
        ("errors.png", report_run.figures["errors.png"].axes[0]),
    ):
        lines = _lines(ax)
        assert label in lines, (name, list(lines))
        assert lines[label].get_linestyle() == "--" and lines["full"].get_linestyle() == "-"
        np.testing.assert_allclose(lines[label].get_ydata(), lines["full"].get_ydata())
    page = (report_run.paths["report"] / "index.html").read_text()
    assert "live coincides with full" in page
    assert "<h1>inalign report: 2 replays and 1 live run</h1>" in page
    assert report_run.stdout.strip().endswith("(7 figures, 2 replays and 1 live run)")


def test_attitude_errors_are_the_rotation_from_truth_to_estimate(report_run: ReportRun) -> None:
    # Independent of the figure's formula: the angle between two attitudes is
    # 2 acos |<q_est, q_true>|; the three plotted components are that angle's vector.
    fig = report_run.figures["errors.png"]
    doc = json.loads((report_run.paths["coarse"] / "alignment.json").read_text())
    t_end = doc["static_window"]["end"]
    parts = [_lines(ax)["coarse"] for ax in fig.axes[:3]]
    t = parts[0].get_xdata() + t_end
    err = np.column_stack([line.get_ydata() for line in parts])
    after = t > t_end
    est = read_topics(report_run.paths["coarse"] / "bag", {"/imu/data": [3, 0, 1, 2]})
    truth = read_topics(report_run.paths["bag"], {"/truth/pose": [6, 3, 4, 5]})
    q_est = est["/imu/data"][1][np.searchsorted(est["/imu/data"][0], t[after])]
    q_true = truth["/truth/pose"][1][np.searchsorted(truth["/truth/pose"][0], t[after])]
    angle = np.degrees(2.0 * np.arccos(np.clip(np.abs(np.sum(q_est * q_true, axis=1)), 0, 1)))
    np.testing.assert_allclose(np.linalg.norm(err[after], axis=1), angle, atol=1e-4)
    assert np.all(np.abs(err) <= 180.0)


def test_the_alignment_at_a_glance_holds_each_sigma_against_its_floor(
    report_run: ReportRun,
) -> None:
    fig = report_run.figures["alignment.png"]
    attitude, gyro, accel = fig.axes[:3]
    # At rest the tilt cannot be known better than the horizontal accelerometer bias over
    # g (5 mg: 0.2865 deg), the heading not better than the magnetic reference (2 deg); the
    # gyro and accelerometer priors are 0.2 deg/s (720 deg/h) and 5 mg.
    for ax, expected in (
        (attitude, [0.2865, 0.2865, 2.0]),
        (gyro, [720.0] * 3),
        (accel, [5.0] * 3),
    ):
        (marks,) = [c for c in ax.collections if c.get_label() in report_cmd._REFERENCE_LABELS]
        x = [segment[0, 0] for segment in marks.get_segments()]
        np.testing.assert_allclose(x, expected, rtol=2e-3)
    doc = json.loads((report_run.paths["full"] / "alignment.json").read_text())
    full_bars = [bar.get_width() for bar in attitude.containers[1]]
    np.testing.assert_allclose(full_bars, doc["attitude"]["stddev_deg"])
    # The coincident live run adds nothing: two runs, and the full one's biases below.
    assert len(attitude.containers) == 2
    assert len(fig.axes) == 9
    page = (report_run.paths["report"] / "index.html").read_text()
    assert 'src="alignment.png"' in page


def test_the_imu_legends_are_beside_the_data(report_run: ReportRun) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    fig = report_run.figures["imu_1.png"]
    renderer = FigureCanvasAgg(fig).get_renderer()
    for ax in fig.axes:
        legend = ax.get_legend()
        assert legend is not None
        assert not legend.get_window_extent(renderer).overlaps(ax.get_window_extent(renderer))


def test_a_report_on_a_failed_replay_prints_no_library_warning(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bag = tmp_path / "swing"
    assert cli.main(["simulate", "pendulum", "-o", str(bag), "--duration", "12"]) == 0
    assert cli.main(["replay", str(bag), "-o", str(tmp_path / "failed")]) == 2
    capsys.readouterr()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert cli.main(["report", str(tmp_path / "failed"), "-o", str(tmp_path / "r")]) == 0
    assert [str(w.message) for w in caught] == []
    out, err = capsys.readouterr()
    assert err == "" and "1 replay)" in out
    for target in _page(tmp_path / "r").sources:
        assert (tmp_path / "r" / target).is_file()


def test_an_existing_report_is_refused_naming_overwrite(
    replays: dict[str, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["report", str(replays["full"]), "-o", str(replays["report"])]
    assert cli.main(argv) == cli.EXIT_BAD_INPUT
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert "exists already" in line and "--overwrite" in line


def test_a_replay_whose_input_bag_is_gone_is_reported_without_truth(
    replays: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    moved = tmp_path / "coarse"
    shutil.copytree(replays["coarse"], moved)
    doc = json.loads((moved / "alignment.json").read_text())
    doc["input"]["bag"] = str(tmp_path / "gone")
    (moved / "alignment.json").write_text(json.dumps(doc))
    report = tmp_path / "report"
    assert cli.main(["report", str(moved), "-o", str(report)]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not found" in err[0]
    rows = _page(report).tables["summary"]
    assert len(rows) == 1 and rows[0][4] == "n/a"
    for target in _page(report).sources:
        assert (report / target).is_file()


def test_not_a_replay_output_exits_1_with_one_line(
    replays: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "report"
    assert cli.main(["report", str(replays["bag"]), "-o", str(out)]) == cli.EXIT_BAD_INPUT
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no alignment.json" in err[0]
    assert not out.exists()


def test_topics_of_mixed_layouts_are_read_through_the_deserialiser(tmp_path: Path) -> None:
    # Two frame ids in one topic: no single CDR layout, so every message is deserialised.
    types = typestore().types
    rng = np.random.default_rng(4)
    rows = rng.normal(size=(50, 7))
    with BagWriter(tmp_path / "bag") as writer:
        writer.add_topic("/pose", POSE_TYPE)
        for k, row in enumerate(rows):
            stamp = 100.0 + 0.01 * k
            header = types["std_msgs/msg/Header"](
                stamp=types["builtin_interfaces/msg/Time"](sec=100, nanosec=k * 10_000_000),
                frame_id="odom" if k % 2 else "map",
            )
            pose = types["geometry_msgs/msg/Pose"](
                position=types["geometry_msgs/msg/Point"](x=row[0], y=row[1], z=row[2]),
                orientation=types["geometry_msgs/msg/Quaternion"](
                    x=row[3], y=row[4], z=row[5], w=row[6]
                ),
            )
            writer.write("/pose", stamp, types[POSE_TYPE](header=header, pose=pose))
    got = read_topics(tmp_path / "bag", {"/pose": [0, 1, 2, 6], "/absent": [0]})
    t, values = got["/pose"]
    np.testing.assert_allclose(t, 100.0 + 0.01 * np.arange(50), atol=1e-9)
    np.testing.assert_array_equal(values, rows[:, [0, 1, 2, 6]])
    assert got["/absent"][0].shape == (0,) and got["/absent"][1].shape == (0, 1)
