"""Block I/O of bags agrees with rosbags (its deserialiser, iterator, writer); bad bags fail."""

from __future__ import annotations

import shutil
import sqlite3
from pathlib import Path

import numpy as np
import pytest
import yaml
from rosbags.highlevel import AnyReader, AnyReaderError
from support import shared_data

from inalign_nodes import bagio, cdr
from inalign_nodes.bagio import (
    IMU_TYPE,
    MAG_TYPE,
    BagError,
    BagWriter,
    ImuBagReader,
    ImuBlock,
    typestore,
)

ODOM = "nav_msgs/msg/Odometry"


def _imu(stamp: float, gyro: np.ndarray, accel: np.ndarray, frame_id: str = "imu_link") -> object:
    types = typestore().types
    sec = int(np.floor(stamp))
    header = types["std_msgs/msg/Header"](
        stamp=types["builtin_interfaces/msg/Time"](sec=sec, nanosec=round((stamp - sec) * 1e9)),
        frame_id=frame_id,
    )
    vector = types["geometry_msgs/msg/Vector3"]
    cov = np.zeros(9)
    marker = cov.copy()
    marker[0] = -1.0
    return types[IMU_TYPE](
        header=header,
        orientation=types["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
        orientation_covariance=marker,
        angular_velocity=vector(x=gyro[0], y=gyro[1], z=gyro[2]),
        angular_velocity_covariance=cov,
        linear_acceleration=vector(x=accel[0], y=accel[1], z=accel[2]),
        linear_acceleration_covariance=cov,
    )


def _mag(stamp: float, field: np.ndarray) -> object:
    types = typestore().types
    sec = int(np.floor(stamp))
    header = types["std_msgs/msg/Header"](
        stamp=types["builtin_interfaces/msg/Time"](sec=sec, nanosec=round((stamp - sec) * 1e9)),
        frame_id="imu_link",
    )
    vector = types["geometry_msgs/msg/Vector3"]
    return types[MAG_TYPE](
        header=header,
        magnetic_field=vector(x=field[0], y=field[1], z=field[2]),
        magnetic_field_covariance=np.zeros(9),
    )


def _write_bag(path: Path, n: int, storage: str, mag_every: int = 1) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(1)
    stamps = 1000.0 + np.arange(n) / 100.0
    gyro = rng.normal(size=(n, 3))
    accel = rng.normal(size=(n, 3)) + np.array([0.0, 0.0, 9.8])
    mag = rng.normal(size=(n, 3)) * 1e-5
    with BagWriter(path, storage=storage) as writer:
        writer.add_topic("/imu/data_raw", IMU_TYPE)
        writer.add_topic("/imu/mag", MAG_TYPE)
        for i in range(n):
            # a frame id change half-way forces the block decoder off its fast path
            frame_id = "imu_link" if i < n // 2 else "imu_link_2"
            writer.write("/imu/data_raw", stamps[i], _imu(stamps[i], gyro[i], accel[i], frame_id))
            if i % mag_every == 0:
                writer.write("/imu/mag", stamps[i], _mag(stamps[i], mag[i]))
    return {"stamps": stamps, "gyro": gyro, "accel": accel, "mag": mag}


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_blocks_return_every_sample_with_its_magnetometer_reading(
    tmp_path: Path, storage: str
) -> None:
    truth = _write_bag(tmp_path / "bag", 1000, storage, mag_every=3)
    with ImuBagReader(tmp_path / "bag", block_size=256) as reader:
        blocks = list(reader.blocks())
        assert reader.counts.frame_ids == {"imu_link", "imu_link_2"}
    stamps = np.concatenate([b.stamps for b in blocks])
    np.testing.assert_allclose(stamps, truth["stamps"], atol=1e-9, rtol=0)
    np.testing.assert_array_equal(np.concatenate([b.gyro_rad_s for b in blocks]), truth["gyro"])
    np.testing.assert_array_equal(np.concatenate([b.accel_m_s2 for b in blocks]), truth["accel"])
    mag = np.concatenate([b.mag_t for b in blocks])
    # each magnetometer sample rides on the IMU sample recorded after it
    for i in range(0, 999, 3):
        np.testing.assert_array_equal(mag[i + 1], truth["mag"][i])
    assert np.isnan(mag[0]).all()
    assert np.isnan(mag[2]).all()


def test_block_decoder_agrees_with_rosbags_on_a_real_recording() -> None:
    bag = shared_data("real", "broad", "09_undisturbed_fast_rotation_with_breaks_B")
    with ImuBagReader(bag, block_size=4096) as reader:
        block = next(reader.blocks())
    with AnyReader([bag], default_typestore=typestore()) as reader:
        connection = next(c for c in reader.connections if c.topic == "/imu/data_raw")
        for i, (_, _, raw) in enumerate(reader.messages(connections=[connection])):
            if i >= 500:
                break
            msg = reader.deserialize(raw, IMU_TYPE)
            w, a = msg.angular_velocity, msg.linear_acceleration
            assert block.stamps[i] == pytest.approx(
                msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9, abs=1e-9
            )
            np.testing.assert_array_equal(block.gyro_rad_s[i], [w.x, w.y, w.z])
            np.testing.assert_array_equal(block.accel_m_s2[i], [a.x, a.y, a.z])


def test_missing_bag_is_one_clear_error(tmp_path: Path) -> None:
    with pytest.raises(BagError, match="no such bag"):
        ImuBagReader(tmp_path / "nothing")


def test_a_directory_that_is_no_bag_is_one_clear_error(tmp_path: Path) -> None:
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "metadata.yaml").write_text("not: [a bag")
    with pytest.raises(BagError, match="not a readable rosbag2"):
        ImuBagReader(tmp_path / "junk")


def test_missing_topic_names_the_topics_there_are(tmp_path: Path) -> None:
    _write_bag(tmp_path / "bag", 10, "mcap")
    with pytest.raises(BagError, match=r"no topic /imu/other \(topics: /imu/data_raw, /imu/mag\)"):
        ImuBagReader(tmp_path / "bag", imu_topic="/imu/other")


def test_topic_of_the_wrong_type_is_refused(tmp_path: Path) -> None:
    _write_bag(tmp_path / "bag", 10, "mcap")
    with pytest.raises(BagError, match="is sensor_msgs/msg/MagneticField, expected"):
        ImuBagReader(tmp_path / "bag", imu_topic="/imu/mag")


def test_truncated_storage_file_is_reported_as_corrupt(tmp_path: Path) -> None:
    _write_bag(tmp_path / "bag", 3000, "mcap")
    storage = next((tmp_path / "bag").glob("*.mcap"))
    data = storage.read_bytes()
    storage.write_bytes(data[: len(data) // 2])
    with (
        pytest.raises(BagError, match=r"corrupt|not a readable"),
        ImuBagReader(tmp_path / "bag") as reader,
    ):
        for _ in reader.blocks():
            pass


def test_writer_refuses_to_overwrite_a_recording(tmp_path: Path) -> None:
    _write_bag(tmp_path / "bag", 3, "mcap")
    with pytest.raises(BagError, match="exists already"):
        BagWriter(tmp_path / "bag")


def _generic_blocks(path: Path, block_size: int) -> tuple[list[ImuBlock], dict[str, object]]:
    """The blocks as rosbags' own message iterator yields them (the fast path switched off)."""
    reader = ImuBagReader(path, block_size=block_size)
    reader._mcap_storages = lambda: None  # type: ignore[method-assign]
    with reader:
        blocks = list(reader.blocks())
    return blocks, vars(reader.counts)


@pytest.mark.parametrize("compression", [None, "zstd"])
def test_mcap_chunks_read_directly_give_what_rosbags_yields(
    tmp_path: Path, compression: str | None
) -> None:
    path = tmp_path / "bag"
    if compression is None:
        truth = _write_bag(path, 3000, "mcap", mag_every=3)
    else:
        # Chunk compression through rosbags' own writer, with a third topic in between.
        from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer

        rng = np.random.default_rng(4)
        truth = {"gyro": rng.normal(size=(3000, 3))}
        writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
        writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        with writer:
            store = typestore()
            imu = writer.add_connection("/imu/data_raw", IMU_TYPE, typestore=store)
            mag = writer.add_connection("/imu/mag", MAG_TYPE, typestore=store)
            other = writer.add_connection("/other", MAG_TYPE, typestore=store)
            for i in range(3000):
                stamp = 1000.0 + i / 100.0
                ns = round(stamp * 1e9)
                field = np.full(3, float(i))
                msg = _imu(stamp, truth["gyro"][i], np.array([0.0, 0.0, 9.8]))
                writer.write(imu, ns, store.serialize_cdr(msg, IMU_TYPE))
                writer.write(other, ns, store.serialize_cdr(_mag(stamp, -field), MAG_TYPE))
                if i % 2:
                    writer.write(mag, ns, store.serialize_cdr(_mag(stamp, field), MAG_TYPE))
    reader = ImuBagReader(path, block_size=700)
    assert reader._mcap_storages() is not None, "the direct path applies to this file"
    with reader:
        fast = list(reader.blocks())
        counts = vars(reader.counts)
    generic, generic_counts = _generic_blocks(path, 700)
    assert counts == generic_counts
    assert [len(b) for b in fast] == [len(b) for b in generic]
    for a, b in zip(fast, generic, strict=True):
        for name in ("stamps", "gyro_rad_s", "accel_m_s2", "mag_t"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    np.testing.assert_array_equal(np.concatenate([b.gyro_rad_s for b in fast]), truth["gyro"])


def _blocks_growing(reader: ImuBagReader) -> list[ImuBlock]:
    """The blocks, the block size raised after the first (as the replay does)."""
    blocks = []
    with reader:
        for block in reader.blocks():
            blocks.append(block)
            reader.block_size = 300
    return blocks


@pytest.mark.parametrize("first_block", [250, 100])
def test_chunked_blocks_follow_block_size_changes_and_drop_what_rosbags_drops(
    tmp_path: Path, first_block: int
) -> None:
    # 1000 samples, each magnetometer message after its IMU message: with blocks of 100, 300,
    # 300, 300 the last block is full and the last magnetometer message belongs to no block.
    path = tmp_path / "bag"
    _write_bag(path, 1000, "mcap", mag_every=1)
    fast_reader = ImuBagReader(path, block_size=first_block)
    assert fast_reader._mcap_storages() is not None
    generic_reader = ImuBagReader(path, block_size=first_block)
    generic_reader._mcap_storages = lambda: None  # type: ignore[method-assign]
    fast = _blocks_growing(fast_reader)
    generic = _blocks_growing(generic_reader)
    assert vars(fast_reader.counts) == vars(generic_reader.counts)
    assert [len(b) for b in fast] == [len(b) for b in generic]
    assert len(fast[0]) == first_block and len(fast[1]) == 300
    for a, b in zip(fast, generic, strict=True):
        for name in ("stamps", "gyro_rad_s", "accel_m_s2", "mag_t"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    # The last one comes after the last IMU message: in a block only if that one is not full.
    assert fast_reader.counts.mag == (999 if first_block == 100 else 1000)


def test_a_message_index_that_does_not_match_its_chunk_is_a_corrupt_recording(
    tmp_path: Path,
) -> None:
    _write_bag(tmp_path / "bag", 3000, "mcap")
    storage = next((tmp_path / "bag").glob("*.mcap"))
    data = bytearray(storage.read_bytes())
    # The first message record of the first chunk: its opcode (0x05) right after the
    # schema and channel records. Overwrite the opcode of the first IMU message.
    with ImuBagReader(tmp_path / "bag") as reader:
        files = reader._mcap_storages()
        assert files is not None
        chunk = files[0].chunks[0]
        offset = next(iter(chunk.message_index_offsets.values()))
    # In-chunk offset of that channel's first message, from its index (uncompressed chunk).
    index_first = int.from_bytes(data[offset + 15 + 8 : offset + 15 + 16], "little")
    data[chunk.chunk_start_offset + 9 + 40 + index_first] = 0x06
    storage.write_bytes(bytes(data))
    with (
        pytest.raises(BagError, match="corrupt"),
        ImuBagReader(tmp_path / "bag") as reader,
    ):
        for _ in reader.blocks():
            pass


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_block_writes_store_the_same_bytes_as_message_by_message_writes(
    tmp_path: Path, storage: str
) -> None:
    # 12 000 samples of two topics cross rosbags' chunk size limit several times.
    n = 12_000
    rng = np.random.default_rng(5)
    stamps = 1000.0 + np.arange(n) / 100.0 + rng.normal(0.0, 1e-4, n)
    odom = cdr.encode(cdr.layout(ODOM, "odom", "base_link"), stamps, rng.normal(size=(n, 85)))
    imu = cdr.encode(cdr.layout(IMU_TYPE, "imu_link"), stamps, rng.normal(size=(n, 37)))
    digests = []
    for blocks in (False, True):
        path = tmp_path / "bag"
        with BagWriter(path, storage=storage) as writer:
            writer.add_topic("/latched", IMU_TYPE, latched=True)
            writer.add_topic("/odometry/ins", ODOM)
            writer.add_topic("/imu/data", IMU_TYPE)
            writer.write_raw("/latched", float(stamps[0]), imu[0].tobytes())
            if blocks:
                for a in range(0, n, 4096):
                    part = slice(a, a + 4096)
                    writer.write_block(
                        stamps[part], [("/odometry/ins", odom[part]), ("/imu/data", imu[part])]
                    )
            else:
                for k in range(n):
                    writer.write_raw("/odometry/ins", float(stamps[k]), odom[k].tobytes())
                    writer.write_raw("/imu/data", float(stamps[k]), imu[k].tobytes())
        digests.append({f.name: f.read_bytes() for f in sorted(path.iterdir())})
        shutil.rmtree(path)
    assert digests[0].keys() == digests[1].keys()
    for name in digests[0]:
        assert digests[0][name] == digests[1][name], name


@pytest.mark.parametrize("msgtype", sorted(bagio.WRITTEN_DEFINITIONS))
def test_the_written_types_are_the_jazzy_types(msgtype: str) -> None:
    written, jazzy = bagio.written_typestore(), typestore()
    assert written.fielddefs[msgtype] == jazzy.fielddefs[msgtype]
    assert written.hash_rihs01(msgtype) == jazzy.hash_rihs01(msgtype)
    assert written.generate_msgdef(msgtype) == jazzy.generate_msgdef(msgtype)


def test_a_bag_without_message_definitions_is_read_with_the_jazzy_types(tmp_path: Path) -> None:
    # rosbag2 before Iron stored no definitions: the reader falls back on the Jazzy store.
    path = tmp_path / "bag"
    truth = _write_bag(path, 300, "sqlite3")
    metadata = path / "metadata.yaml"
    info = yaml.safe_load(metadata.read_text())
    for topic in info["rosbag2_bagfile_information"]["topics_with_message_count"]:
        topic["topic_metadata"].pop("type_description_hash", None)
    # The sqlite3 storage keeps the definitions in a table of its own: empty it.
    db = next(path.glob("*.db3"))
    with sqlite3.connect(db) as connection:
        connection.execute("DELETE FROM message_definitions")
    with pytest.raises(AnyReaderError, match="no type definitions"):
        AnyReader([path]).open()
    with ImuBagReader(path) as reader:
        blocks = list(reader.blocks())
    np.testing.assert_array_equal(np.concatenate([b.stamps for b in blocks]), truth["stamps"])
    np.testing.assert_array_equal(np.concatenate([b.gyro_rad_s for b in blocks]), truth["gyro"])


# A writer killed (SIGKILL) after `flushed` messages and a flush, with `after` more written
# since: an MCAP chunk still in memory, an sqlite3 transaction large enough to have reached
# the file (and its journal) before its commit.
_KILLED_WRITER = """
import os, signal, sys
from pathlib import Path
import numpy as np
from inalign_nodes import cdr
from inalign_nodes.bagio import IMU_TYPE, BagWriter
path, storage, flushed, after = Path(sys.argv[1]), sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
n = flushed + after
stamps = 1000.0 + np.arange(n) / 100.0
rows = np.zeros((n, 37))
rows[:, 4] = -1.0
rows[:, 13] = np.arange(n)
rows[:, 27] = 9.8
block = cdr.encode(cdr.layout(IMU_TYPE, "imu_link"), stamps, rows)
writer = BagWriter(path, storage=storage)
writer.add_topic("/imu/data_raw", IMU_TYPE)
for i in range(n):
    writer.write_raw("/imu/data_raw", stamps[i], block[i].tobytes())
    if i % 100 == 99 or i == flushed - 1:
        if i < flushed:
            writer.flush()
os.kill(os.getpid(), signal.SIGKILL)
"""


def _killed_recording(path: Path, storage: str, flushed: int, after: int) -> None:
    import subprocess
    import sys

    done = subprocess.run(
        [sys.executable, "-c", _KILLED_WRITER, str(path), storage, str(flushed), str(after)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == -9, done.stderr


def _recovered(path: Path) -> np.ndarray:
    with ImuBagReader(path, mag_topic=None) as reader:
        blocks = list(reader.blocks())
    gyro_x = np.concatenate([b.gyro_rad_s[:, 0] for b in blocks])
    stamps = np.concatenate([b.stamps for b in blocks])
    np.testing.assert_allclose(stamps, 1000.0 + gyro_x / 100.0, atol=1e-6)
    return gyro_x


@pytest.mark.parametrize(("storage", "after"), [("mcap", 700), ("sqlite3", 30000)])
def test_a_killed_writer_s_recording_is_recovered_up_to_its_last_flush(
    tmp_path: Path, storage: str, after: int
) -> None:
    bag = tmp_path / "bag"
    _killed_recording(bag, storage, flushed=1234, after=after)
    assert not (bag / "metadata.yaml").exists()
    with pytest.raises(BagError, match=f"inalign reindex {bag}"):
        ImuBagReader(bag)
    result = bagio.reindex(bag)
    assert (result.storage, result.messages, result.topics) == (storage, 1234, 1)
    np.testing.assert_array_equal(_recovered(bag), np.arange(1234))
    with pytest.raises(BagError, match="complete"):
        bagio.reindex(bag)


def test_a_recording_cut_short_keeps_its_whole_chunks_and_its_custom_data(tmp_path: Path) -> None:
    bag = tmp_path / "bag"
    _killed_recording(bag, "mcap", flushed=3000, after=0)
    bagio.reindex(bag)
    metadata = yaml.safe_load((bag / "metadata.yaml").read_text())
    metadata["rosbag2_bagfile_information"]["custom_data"] = {"inalign.truth": "{}"}
    (bag / "metadata.yaml").write_text(yaml.safe_dump(metadata))
    storage = next(bag.glob("*.mcap"))
    whole = storage.read_bytes()
    storage.write_bytes(whole[: len(whole) * 2 // 3])  # a copy cut short, mid-chunk
    result = bagio.reindex(bag)
    assert 0 < result.dropped_bytes < len(whole) // 3
    recovered = _recovered(bag)
    assert 1000 < recovered.size < 3000 and recovered.size % 100 == 0  # whole chunks
    np.testing.assert_array_equal(recovered, np.arange(recovered.size))
    with ImuBagReader(bag, mag_topic=None) as reader:
        assert reader.custom_data() == {"inalign.truth": "{}"}


def test_reindex_refuses_what_is_no_recording(tmp_path: Path) -> None:
    with pytest.raises(BagError, match="not a bag directory"):
        bagio.reindex(tmp_path / "nothing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(BagError, match=r"expected one \.mcap or \.db3 storage file, found none"):
        bagio.reindex(tmp_path / "empty")
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "junk.mcap").write_bytes(b"not an mcap file at all")
    with pytest.raises(BagError, match=r"cannot recover junk\.mcap"):
        bagio.reindex(tmp_path / "junk")
