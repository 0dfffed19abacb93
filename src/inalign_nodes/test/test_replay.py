"""`inalign replay`: outputs, exit statuses, one-line errors, bad samples, rates, storages."""

from __future__ import annotations

import io
import json
import re
import sys
from pathlib import Path

import numpy as np
import pytest
from rosbags.highlevel import AnyReader

from inalign_core.simulate import make_scenario, simulate
from inalign_nodes import cdr, cli
from inalign_nodes.bagio import IMU_TYPE, MAG_TYPE, BagWriter, typestore


def write_bag(
    path: Path,
    stamps: np.ndarray,
    gyro: np.ndarray,
    accel: np.ndarray,
    mag: np.ndarray | None,
    storage: str = "mcap",
    recorded_s: np.ndarray | None = None,
) -> Path:
    """A bag with /imu/data_raw (and /imu/mag) from arrays, as a driver would record it:
    recorded at the stamps, or at ``recorded_s`` (the recorder's clock, in the bag's order)."""
    n = stamps.shape[0]
    recorded = stamps if recorded_s is None else recorded_s
    imu = np.zeros((n, 37))
    imu[:, 4] = -1.0
    imu[:, 13:16] = gyro
    imu[:, 25:28] = accel
    imu_block = cdr.encode(cdr.layout(IMU_TYPE, "imu_link"), stamps, imu)
    mag_block = None
    if mag is not None:
        m = np.zeros((n, 12))
        m[:, 0:3] = mag
        mag_block = cdr.encode(cdr.layout(MAG_TYPE, "imu_link"), stamps, m)
    with BagWriter(path, storage=storage) as writer:
        writer.add_topic("/imu/data_raw", IMU_TYPE)
        if mag_block is not None:
            writer.add_topic("/imu/mag", MAG_TYPE)
        for i in range(n):
            writer.write_raw("/imu/data_raw", float(recorded[i]), imu_block[i].tobytes())
            if mag_block is not None:
                writer.write_raw("/imu/mag", float(recorded[i]), mag_block[i].tobytes())
    return path


def _sim(rate_hz: float = 100.0, rest_s: float = 14.0, swing_s: float = 4.0, seed: int = 1):
    scenario = make_scenario(
        "static-pendulum", duration_s=rest_s + swing_s, rest_s=rest_s, rate_hz=rate_hz
    )
    return simulate(scenario, imu="gx2", seed=seed)


def _replay(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str, str]:
    code = cli.main(["replay", *args])
    out, err = capsys.readouterr()
    return code, out, err


def _params(tmp_path: Path) -> Path:
    path = tmp_path / "params.yaml"
    path.write_text(
        "alignment_node:\n  ros__parameters:\n    min_static_s: 5.0\n    max_static_s: 30.0\n"
        "    coarse_s: 2.0\n"
    )
    return path


def test_replay_writes_the_result_and_what_the_live_graph_publishes(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    sim = _sim()
    bag = write_bag(tmp_path / "bag", sim.stamps, sim.gyro_rad_s, sim.accel_m_s2, sim.mag_t)
    code, out, err = _replay(
        capsys, str(bag), "-o", str(tmp_path / "out"), "--params", str(_params(tmp_path))
    )
    assert code == 0, err
    assert out.startswith("aligned")
    doc = json.loads((tmp_path / "out" / "alignment.json").read_text())
    assert doc["status"] == "aligned" and doc["mode"] == "full"
    assert doc["input"]["imu_messages"] == len(sim.stamps)
    with AnyReader([tmp_path / "out" / "bag"], default_typestore=typestore()) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
        latched = {
            c.topic: c.ext.offered_qos_profiles[0].durability.name for c in reader.connections
        }
    assert counts["/alignment/result"] == 1 and counts["/alignment/initial_pose"] == 1
    end = doc["static_window"]["end"]
    after = int(np.count_nonzero(sim.stamps > end))
    assert counts["/odometry/ins"] == after and counts["/imu/data"] == after
    assert latched["/alignment/result"] == "TRANSIENT_LOCAL"


def test_sqlite3_input_and_other_rates_work(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    for rate, storage in ((50.0, "sqlite3"), (500.0, "mcap")):
        sim = _sim(rate_hz=rate, rest_s=12.0, swing_s=2.0)
        bag = write_bag(
            tmp_path / f"bag{rate:g}",
            sim.stamps,
            sim.gyro_rad_s,
            sim.accel_m_s2,
            sim.mag_t,
            storage=storage,
        )
        out = tmp_path / f"out{rate:g}"
        code, _, err = _replay(capsys, str(bag), "-o", str(out), "--params", str(_params(tmp_path)))
        assert code == 0, err
        doc = json.loads((out / "alignment.json").read_text())
        assert doc["rate_hz"] == pytest.approx(rate, rel=1e-6)


def test_bad_samples_are_skipped_and_counted(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    sim = _sim()
    accel = sim.accel_m_s2.copy()
    stamps = sim.stamps.copy()
    accel[300] = np.nan
    accel[1500] = np.inf  # after the window: the navigation must skip it too
    stamps[600] = stamps[598]  # goes backwards
    bag = write_bag(tmp_path / "bag", stamps, sim.gyro_rad_s, accel, sim.mag_t)
    code, _, err = _replay(
        capsys, str(bag), "-o", str(tmp_path / "out"), "--params", str(_params(tmp_path))
    )
    assert code == 0, err
    doc = json.loads((tmp_path / "out" / "alignment.json").read_text())
    assert doc["input"]["skipped_non_finite"] == 1
    assert doc["input"]["skipped_non_monotonic"] == 1
    assert doc["navigation"]["skipped_non_finite"] == 1
    assert all(np.isfinite(doc["attitude"]["quaternion_xyzw"]))


def test_failed_alignment_exits_2_with_its_reason(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    sim = simulate(make_scenario("pendulum", duration_s=12.0), imu="gx2", seed=0)
    bag = write_bag(tmp_path / "bag", sim.stamps, sim.gyro_rad_s, sim.accel_m_s2, sim.mag_t)
    code, _, _ = _replay(capsys, str(bag), "-o", str(tmp_path / "out"))
    assert code == 2
    doc = json.loads((tmp_path / "out" / "alignment.json").read_text())
    assert doc["status"] == "failed" and doc["reason"]
    assert doc["attitude"] is None


@pytest.mark.parametrize(
    ("case", "message"),
    [
        ("missing_bag", "no such bag"),
        ("missing_topic", "no topic /imu/nothing"),
        ("truncated", "corrupt|not a readable"),
        ("units_g", "not in m/s"),
        ("no_mag", "no magnetometer samples"),
    ],
)
def test_bad_input_is_one_line_exit_1_and_no_output(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], case: str, message: str
) -> None:
    sim = _sim(rest_s=12.0, swing_s=1.0)
    args = []
    bag = tmp_path / "bag"
    if case == "missing_bag":
        bag = tmp_path / "nothing"
    else:
        accel = sim.accel_m_s2 / 9.80665 if case == "units_g" else sim.accel_m_s2
        mag = None if case == "no_mag" else sim.mag_t
        write_bag(bag, sim.stamps, sim.gyro_rad_s, accel, mag)
    if case == "missing_topic":
        args = ["--imu-topic", "/imu/nothing"]
    if case == "truncated":
        storage = next(bag.glob("*.mcap"))
        storage.write_bytes(storage.read_bytes()[:-20000])
    code, _, err = _replay(
        capsys, str(bag), "-o", str(tmp_path / "out"), *args, "--params", str(_params(tmp_path))
    )
    assert code == 1
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    assert lines[0].startswith("inalign replay: ")

    assert re.search(message, lines[0]), lines[0]
    assert not (tmp_path / "out").exists()
    assert not list(tmp_path.glob(".out.partial-*"))


@pytest.mark.parametrize(
    ("text", "section", "key", "closest"),
    [
        (
            "alignment_nod:\n  ros__parameters:\n    latitude_deg: 52.5\n",
            "alignment_nod",
            "",
            "alignment_node",
        ),
        (
            "alignment_node:\n  ros__parameters:\n    latitude_dge: 52.5\n",
            "alignment_node",
            "latitude_dge",
            "latitude_deg",
        ),
        ("/**:\n  ros__parameters:\n    min_static: 5.0\n", "/**", "min_static", "min_static_s"),
    ],
    ids=["section", "key", "wildcard key"],
)
def test_a_misspelt_section_or_key_is_one_line_exit_1_and_no_output(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    text: str,
    section: str,
    key: str,
    closest: str,
) -> None:
    sim = _sim(rest_s=12.0, swing_s=1.0)
    bag = write_bag(tmp_path / "bag", sim.stamps, sim.gyro_rad_s, sim.accel_m_s2, sim.mag_t)
    path = tmp_path / "params.yaml"
    path.write_text(text)
    code, _, err = _replay(capsys, str(bag), "-o", str(tmp_path / "out"), "--params", str(path))
    assert code == 1
    (line,) = err.strip().splitlines()
    assert line.startswith(f"inalign replay: {path}: {section}: ")
    assert key in line and f"did you mean {closest}?" in line
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    ("storage", "compression"),
    [
        ("mcap", "file"),
        ("mcap", "message"),
        ("mcap", "storage"),
        ("sqlite3", "file"),
        ("sqlite3", "message"),
        ("sqlite3", "none"),
    ],
)
def test_a_compressed_or_plain_bag_cut_in_half_is_one_line_exit_1(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], storage: str, compression: str
) -> None:
    from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer

    sim = _sim(rest_s=12.0, swing_s=1.0)
    plain = write_bag(tmp_path / "plain", sim.stamps, sim.gyro_rad_s, sim.accel_m_s2, sim.mag_t)
    bag = tmp_path / "bag"
    writer = Writer(bag, version=9, storage_plugin=StoragePlugin[storage.upper()])
    if compression != "none":
        writer.set_compression(CompressionMode[compression.upper()], CompressionFormat.ZSTD)
    with AnyReader([plain], default_typestore=typestore()) as reader, writer:
        ids = {
            c.id: writer.add_connection(c.topic, c.msgtype, typestore=typestore())
            for c in reader.connections
        }
        for connection, stamp, raw in reader.messages():
            writer.write(ids[connection.id], stamp, raw)
    (stored,) = [p for p in bag.iterdir() if p.name != "metadata.yaml"]
    stored.write_bytes(stored.read_bytes()[: stored.stat().st_size // 2])
    code, _, err = _replay(capsys, str(bag), "-o", str(tmp_path / "out"))
    lines = err.strip().splitlines()
    assert code == cli.EXIT_BAD_INPUT
    assert len(lines) == 1 and "Traceback" not in err, err
    assert re.match(r"inalign replay: .*(corrupt|not a readable)", lines[0]), lines[0]
    assert not (tmp_path / "out").exists()


def test_existing_output_is_not_overwritten_without_asking(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "out").mkdir()
    sim = _sim(rest_s=12.0, swing_s=1.0)
    bag = write_bag(tmp_path / "bag", sim.stamps, sim.gyro_rad_s, sim.accel_m_s2, sim.mag_t)
    code, _, err = _replay(capsys, str(bag), "-o", str(tmp_path / "out"))
    assert code == 1
    (line,) = err.strip().splitlines()
    assert "out exists already" in line and "--overwrite" in line, line
    assert not list((tmp_path / "out").iterdir())
    code, _, _ = _replay(capsys, str(bag), "-o", str(tmp_path / "out"), "--overwrite")
    assert code == 0 and (tmp_path / "out" / "alignment.json").is_file()


class _Terminal(io.StringIO):
    """stderr as a terminal: the replay draws its progress bar."""

    def isatty(self) -> bool:
        return True


def test_the_progress_bar_ends_at_100_percent_and_its_line_before_an_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    from inalign_nodes import bagio, replay

    bag, params = _swing_bag(tmp_path)
    terminal = _Terminal()
    monkeypatch.setattr(sys, "stderr", terminal)
    code, out, _ = _replay(capsys, str(bag), "-o", str(tmp_path / "out"), "--params", params)
    assert code == 0 and out.startswith("aligned: ")
    frames = terminal.getvalue().split("\r")
    assert len(frames) > 3, frames
    assert frames[-1] == f"[{'#' * 30}] 100.0 %\n", frames[-3:]
    assert sum("100.0 %" in frame for frame in frames) == 1, "100 % only when done"
    doc = json.loads((tmp_path / "out" / "alignment.json").read_text())
    assert doc["parameters"]["min_static_s"] == 5.0, "the parameters the replay ran with"

    blocks = bagio.ImuBagReader.blocks

    def failing_blocks(self):  # type: ignore[no-untyped-def]
        for count, block in enumerate(blocks(self)):
            if count == 5:
                raise bagio.BagError("bag: corrupt or truncated recording (test)")
            yield block

    monkeypatch.setattr(bagio.ImuBagReader, "blocks", failing_blocks)
    monkeypatch.setattr(replay, "ALIGNMENT_BLOCK", 10)
    terminal = _Terminal()
    monkeypatch.setattr(sys, "stderr", terminal)
    code, _, _ = _replay(capsys, str(bag), "-o", str(tmp_path / "failed"), "--params", params)
    assert code == 1
    text = terminal.getvalue()
    assert " %\ninalign replay: bag: corrupt" in text, text[-120:]


def _swing_bag(tmp_path: Path) -> tuple[Path, str]:
    """A bag of 12 s at rest and a 6 s swing, and the short-window parameter file."""
    sim = _sim(rest_s=12.0, swing_s=6.0)
    bag = write_bag(tmp_path / "bag", sim.stamps, sim.gyro_rad_s, sim.accel_m_s2, sim.mag_t)
    return bag, str(_params(tmp_path))


def _sequential_navigation(self, writer, reader, blocks, progress) -> None:  # type: ignore[no-untyped-def]
    """`Replay.navigate_blocks` in one thread: each block read, navigated and written."""
    for block in blocks:
        self.frame_id = self.imu_frame(reader)
        self.navigate(writer, block.stamps, block.gyro_rad_s, block.accel_m_s2, block.mag_t)


def test_navigation_in_three_threads_writes_what_one_thread_writes(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    from inalign_nodes import replay

    bag, params = _swing_bag(tmp_path)
    # Many short blocks: the reader, the Navigator and the writer overlap all the way.
    monkeypatch.setattr(replay, "NAVIGATION_BLOCK", 37)
    code, _, err = _replay(capsys, str(bag), "-o", str(tmp_path / "threads"), "--params", params)
    assert code == 0, err
    monkeypatch.setattr(replay.Replay, "navigate_blocks", _sequential_navigation)
    code, _, err = _replay(capsys, str(bag), "-o", str(tmp_path / "one"), "--params", params)
    assert code == 0, err
    doc = json.loads((tmp_path / "one" / "alignment.json").read_text())
    assert doc["navigation"]["odometry_messages"] > 500
    for name in ("alignment.json", "bag/metadata.yaml", "bag/bag.mcap"):
        one = (tmp_path / "one" / name).read_bytes()
        assert (tmp_path / "threads" / name).read_bytes() == one, name


@pytest.mark.parametrize("where", ["read", "write"])
def test_an_error_while_navigating_in_threads_is_one_line_exit_1_and_no_output(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch, where: str
) -> None:
    import threading

    from inalign_nodes import bagio, replay

    bag, params = _swing_bag(tmp_path)
    monkeypatch.setattr(replay, "NAVIGATION_BLOCK", 37)
    threads: list[str] = []
    if where == "read":
        blocks = bagio.ImuBagReader.blocks

        def failing_blocks(self):  # type: ignore[no-untyped-def]
            for block in blocks(self):
                if self.block_size == 37:  # navigating
                    threads.append(threading.current_thread().name)
                    if len(threads) == 3:
                        raise bagio.BagError("bag: corrupt or truncated recording (test)")
                yield block

        monkeypatch.setattr(bagio.ImuBagReader, "blocks", failing_blocks)
        message = "corrupt or truncated recording"
    else:
        write_block = bagio.BagWriter.write_block

        def failing_write(self, *args):  # type: ignore[no-untyped-def]
            threads.append(threading.current_thread().name)
            if len(threads) == 3:
                raise OSError(28, "No space left on device")
            return write_block(self, *args)

        monkeypatch.setattr(bagio.BagWriter, "write_block", failing_write)
        message = "cannot write the output bag \\(No space left on device\\)"
    code, _, err = _replay(capsys, str(bag), "-o", str(tmp_path / "out"), "--params", params)
    assert code == 1
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    assert re.search(message, lines[0]), lines[0]
    assert not (tmp_path / "out").exists()
    assert not list(tmp_path.glob(".out.partial-*"))
    # The failing block was on its own thread, and nothing ran on after the error.
    assert threads[-1].startswith(f"inalign-{where}"), threads
    assert not [t for t in threading.enumerate() if t.name.startswith("inalign-")]


def test_imu_data_takes_each_samples_own_accelerometer_bias_whatever_the_block(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    # One sample at a time is how the strapdown node runs: the replay's blocks must give
    # the same imu/data (the filter's accelerometer bias in effect at each sample, not the
    # one after the block).
    from inalign_nodes import replay

    bag, params = _swing_bag(tmp_path)
    rows = {}
    for block in (4096, 1):
        monkeypatch.setattr(replay, "NAVIGATION_BLOCK", block)
        out = tmp_path / f"out{block}"
        code, _, err = _replay(capsys, str(bag), "-o", str(out), "--params", params)
        assert code == 0, err
        with AnyReader([out / "bag"], default_typestore=typestore()) as reader:
            wanted = [c for c in reader.connections if c.topic == "/imu/data"]
            raws = [raw for _, _, raw in reader.messages(connections=wanted)]
        decoded = cdr.decode(IMU_TYPE, raws)
        assert decoded is not None
        rows[block] = decoded[1]
    assert rows[1].shape == rows[4096].shape and rows[1].shape[0] > 500
    np.testing.assert_allclose(rows[4096][:, 25:28], rows[1][:, 25:28], rtol=0, atol=1e-12)


def test_a_stop_and_go_replay_counts_its_rests_and_stops_at_each(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # What a user of the stop-and-go recipe gets: at the end of every later rest the
    # published speed is back to nothing, and alignment.json counts what the rests did.
    scenario = make_scenario("stop-and-go", duration_s=75.0, rest_s=20.0)
    sim = simulate(scenario, imu="gx2", seed=4)
    bag = write_bag(tmp_path / "bag", sim.stamps, sim.gyro_rad_s, sim.accel_m_s2, sim.mag_t)
    params = tmp_path / "params.yaml"
    params.write_text(
        "/**:\n  ros__parameters:\n    use_mag: false\n"
        f"    latitude_deg: {scenario.lat_deg}\n    height_m: {scenario.height_m}\n"
        "alignment_node:\n  ros__parameters:\n    min_static_s: 10.0\n    max_static_s: 18.0\n"
    )
    code, _, err = _replay(capsys, str(bag), "-o", str(tmp_path / "out"), "--params", str(params))
    assert code == 0, err
    doc = json.loads((tmp_path / "out" / "alignment.json").read_text())
    navigation = doc["navigation"]
    assert navigation["static_samples"] > 2000 and navigation["rest_refused_epochs"] > 0
    assert navigation["rest_recoveries"] >= 0
    with AnyReader([tmp_path / "out" / "bag"]) as reader:
        wanted = [c for c in reader.connections if c.topic == "/odometry/ins"]
        rows = [cdr.decode(cdr.ODOMETRY_TYPE, [raw]) for _, _, raw in reader.messages(wanted)]
    stamps = np.concatenate([r[0] for r in rows if r is not None])
    twist = np.concatenate([r[1] for r in rows if r is not None])[:, 43:46]
    start = float(sim.stamps[0])
    ends = [start + b for a, b in scenario.rest_windows_s() if a > 20.0 and b - a >= 2.0]
    assert len(ends) >= 5
    speeds = [float(np.linalg.norm(twist[np.searchsorted(stamps, e) - 1])) for e in ends]
    assert max(speeds) <= 0.05, speeds


def test_a_gap_early_in_the_rest_fails_one_attempt_and_the_replay_aligns_on_the_rest_after_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # 60 s at rest with a second lost 5 s in, the default windows (10 to 60 s).
    sim = simulate(make_scenario("static", duration_s=60.0), imu="gx2", seed=1)
    lost = (sim.stamps - sim.stamps[0] >= 5.0) & (sim.stamps - sim.stamps[0] < 6.0)
    keep = ~lost
    gap_end = float(sim.stamps[np.flatnonzero(lost)[-1] + 1])
    arrays = (sim.stamps[keep], sim.gyro_rad_s[keep], sim.accel_m_s2[keep], sim.mag_t[keep])
    bag = write_bag(tmp_path / "bag", *arrays)
    code, out, err = _replay(capsys, str(bag), "-o", str(tmp_path / "out"))
    assert code == 0, err
    assert out.startswith("aligned: end of data; 1 earlier attempt failed; "), out
    doc = json.loads((tmp_path / "out" / "alignment.json").read_text())
    assert doc["status"] == "aligned" and doc["failed_attempts"] == 1
    (failure,) = doc["failures"]
    assert failure["reason"].startswith(f"gap in the data at {gap_end:.3f} s after 4.")
    assert failure["static_window"]["end"] < gap_end
    # The 54 s after the gap.
    assert doc["static_window"]["start"] == gap_end
    assert doc["static_window"]["end"] - doc["static_window"]["start"] > 53.0
    assert doc["input"]["gaps"] == 1


def test_a_replay_whose_rests_all_fail_exits_2_with_the_last_reason_and_the_count(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    sim = simulate(make_scenario("static", duration_s=16.0), imu="gx2", seed=2)
    keep = (sim.stamps - sim.stamps[0]) % 4.0 < 3.0  # 3 s of data, then a second lost
    arrays = (sim.stamps[keep], sim.gyro_rad_s[keep], sim.accel_m_s2[keep], sim.mag_t[keep])
    bag = write_bag(tmp_path / "bag", *arrays)
    params = str(_params(tmp_path))  # at least 5 s of rest
    code, out, _ = _replay(capsys, str(bag), "-o", str(tmp_path / "out"), "--params", params)
    assert code == 2
    doc = json.loads((tmp_path / "out" / "alignment.json").read_text())
    assert doc["status"] == "failed" and doc["attitude"] is None
    assert doc["failed_attempts"] == 4 == len(doc["failures"])
    reasons = [f["reason"] for f in doc["failures"]]
    assert all(r.startswith("gap in the data at ") for r in reasons[:3]), reasons
    assert reasons[3].startswith("end of data after 2.") and reasons[3].endswith("5 s needed")
    assert doc["reason"] == f"{reasons[3]} (the last of 4 failed attempts)"
    assert out.startswith(f"failed: {doc['reason']}; ")


def _odometry_stamps(bag: Path) -> np.ndarray:
    with AnyReader([bag], default_typestore=typestore()) as reader:
        wanted = [c for c in reader.connections if c.topic == "/odometry/ins"]
        raws = [raw for _, _, raw in reader.messages(connections=wanted)]
    decoded = cdr.decode(cdr.ODOMETRY_TYPE, raws) if raws else None
    return np.zeros(0) if decoded is None else decoded[0]


def test_stamps_jumping_back_start_the_replay_again_as_the_nodes_start_again(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # 60 s at rest, recorded in order, whose stamps jump back 15 min after 15 s (a looping
    # source): the nodes start again there, align on the 45 s after it and navigate.
    sim = simulate(make_scenario("static", duration_s=60.0), imu="gx2", seed=1)
    stamps = sim.stamps.copy()
    stamps[1500:] -= 900.0
    bag = write_bag(
        tmp_path / "bag", stamps, sim.gyro_rad_s, sim.accel_m_s2, sim.mag_t,
        recorded_s=sim.stamps,
    )  # fmt: skip
    code, out, err = _replay(
        capsys, str(bag), "-o", str(tmp_path / "out"), "--params", str(_params(tmp_path))
    )
    assert code == 0, err
    assert (
        f"started again 1 time where the stamps jumped back (the first at {stamps[1500]:.3f}" in out
    )
    doc = json.loads((tmp_path / "out" / "alignment.json").read_text())
    assert doc["status"] == "aligned"
    ((restart),) = doc["restarts"]
    assert restart["stamp_s"] == stamps[1500] and restart["newest_s"] == stamps[1499]
    # The stretch before was still aligning (15 s of a window up to 30 s): given up, as live.
    assert restart["before"]["status"] == "fine"
    assert doc["static_window"]["start"] >= stamps[1500]
    assert doc["static_window"]["end"] - doc["static_window"]["start"] >= 29.9
    assert doc["input"]["skipped_non_monotonic"] == 0
    # Navigation from that result to the end: every later sample, none before the jump.
    # (The stamps come back from the bag as whole nanoseconds: compared within a microsecond.)
    after = stamps[1500:][stamps[1500:] > doc["static_window"]["end"] + 1e-6]
    assert after.shape[0] > 1000
    assert doc["navigation"]["samples"] == doc["navigation"]["odometry_messages"] == len(after)
    np.testing.assert_allclose(_odometry_stamps(tmp_path / "out" / "bag"), after, rtol=0, atol=1e-6)


def test_a_bag_whose_stamps_are_all_equal_says_that_they_do_not_increase(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    sim = simulate(make_scenario("static", duration_s=60.0), imu="gx2", seed=1)
    stamps = np.full_like(sim.stamps, 1000.0)
    bag = write_bag(
        tmp_path / "bag", stamps, sim.gyro_rad_s, sim.accel_m_s2, sim.mag_t,
        recorded_s=sim.stamps,
    )  # fmt: skip
    code, _, err = _replay(capsys, str(bag), "-o", str(tmp_path / "out"))
    assert code == cli.EXIT_BAD_INPUT
    (line,) = err.strip().splitlines()
    assert line == (
        f"inalign replay: {bag}: 5999 of 6000 stamps do not increase (all equal 1000.000 s): "
        "such samples are dropped; no rest found in the data"
    )
    assert not (tmp_path / "out").exists()
