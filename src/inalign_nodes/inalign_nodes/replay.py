"""`inalign replay BAG -o OUT`: the live graph's Aligner and navigation over a recording.

The bag is streamed block by block (never loaded whole) through the same core objects the
alignment and strapdown nodes run, configured from the same parameter file; what the live
graph would publish goes to `OUT/bag/`, the result to `OUT/alignment.json`, the filter's
estimates over the static window to `OUT/filter.npz` (:class:`FilterTrace`). Where the stamps
jump back (a looping recording, :class:`inalign_core.stamps.Timeline`) the replay starts
again as the nodes do: a new alignment on the samples after the jump, navigation from its
result (:class:`Stretches`); alignment.json is then the last stretch's, and lists the
restarts. Exit status: 0 aligned, 2 alignment failed (alignment.json says why), 1 bad input.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections import deque
from collections.abc import Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from inalign_core import error_model as em
from inalign_core.alignment import (
    ALLAN_ADVICE,
    MODEL_MAY_NOT_FIT,
    Aligner,
    AlignmentResult,
    SampleCounts,
)
from inalign_core.imu import Calibration
from inalign_core.navigation import Navigator, NavOutput
from inalign_core.pipeline import NavigationSession
from inalign_core.stamps import Timeline
from inalign_core.types import FloatArray
from inalign_nodes import cdr, params
from inalign_nodes.bagio import BagWriter, ImuBagReader, ImuBlock
from inalign_nodes.cdr import IMU_TYPE, ODOMETRY_TYPE
from inalign_nodes.cli import EXIT_ALIGNMENT_FAILED, CliError, output_path
from inalign_nodes.conversions import (
    alignment_row,
    initial_pose_row,
    mounting_quaternion,
    navigation_imu_rows,
    odometry_rows,
)

RESULT_TOPIC = "/alignment/result"
POSE_TOPIC = "/alignment/initial_pose"
ODOMETRY_TOPIC = "/odometry/ins"
IMU_DATA_TOPIC = "/imu/data"
POSE_COV_TYPE = "geometry_msgs/msg/PoseWithCovarianceStamped"
# Blocks this short while aligning give OUT/filter.npz one sample of the filter per block.
ALIGNMENT_BLOCK = 100
NAVIGATION_BLOCK = 4096
# Blocks read ahead of the Navigator, and outputs waiting to be written, at most.
BLOCKS_AHEAD = 2
# After a jump back, OUT/bag's recording times go on this far after the newest one, s.
RECORDED_STEP_S = 1e-3


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "replay",
        help="align and navigate over a rosbag2 recording",
        description="Run the alignment and strapdown navigation of the live graph over a "
        "rosbag2 recording (sqlite3 or mcap, compressed or not). Writes OUT/alignment.json and "
        "OUT/bag/. Exit status 0 aligned, 2 alignment failed, 1 bad input.",
    )
    p.add_argument("bag", type=Path, metavar="BAG")
    p.add_argument("-o", "--output", required=True, type=Path, metavar="OUT")
    p.add_argument("--params", type=Path, metavar="FILE", help="the nodes' parameter file")
    p.add_argument("--calibration", type=Path, metavar="FILE", help="calibration YAML")
    p.add_argument("--mode", choices=["coarse", "paper", "full"], help="override the mode")
    p.add_argument("--imu-topic", default="/imu/data_raw", metavar="T")
    p.add_argument("--mag-topic", default="/imu/mag", metavar="T")
    p.add_argument("--storage", default="mcap", choices=["mcap", "sqlite3"], help="OUT/bag")
    p.add_argument("--overwrite", action="store_true", help="replace an existing OUT")
    p.set_defaults(run=run)


def refuse_existing_output(path: Path, overwrite: bool) -> None:
    """Stop before any work when OUT exists and ``--overwrite`` was not given, saying so."""
    if path.exists() and not overwrite:
        raise CliError(
            f"{path} exists already: choose another output, or add --overwrite to replace it"
        )


class Progress:
    """A one-line progress bar on a terminal (nothing when stderr is not one).

    The fraction is that of the stamps read, from the first one. ``finish`` draws 100 % (the
    whole bag is read) and ends the line; ``close`` only ends it (before an error message).
    """

    def __init__(self, stream: TextIO | None = None) -> None:
        self.total_s = 0.0
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = self.stream.isatty()
        self._shown = -1.0
        self._start: float | None = None

    def jumped_back(self, by_s: float) -> None:
        """The stamps jumped back by ``by_s`` seconds: the bar goes on from where it is."""
        if self._start is not None:
            self._start -= by_s

    def update(self, stamps: FloatArray) -> None:
        """The stamps of the block just read."""
        if not self.enabled or stamps.size == 0:
            return
        if self._start is None:
            self._start = float(stamps[0])
        fraction = (float(stamps[-1]) - self._start) / max(self.total_s, 1e-9)
        fraction = min(1.0, max(0.0, fraction))
        if fraction - self._shown >= 0.01 or (fraction == 1.0 and self._shown < 1.0):
            self._draw(fraction)

    def finish(self) -> None:
        if self.enabled and self._shown < 1.0:
            self._draw(1.0)
        self.close()

    def close(self) -> None:
        if self.enabled and self._shown >= 0.0:
            self.stream.write("\n")
            self.stream.flush()
            self._shown = -1.0

    def _draw(self, fraction: float) -> None:
        self._shown = fraction
        filled = int(fraction * 30)
        # Rounded down: 100 % only when it is done.
        percent = math.floor(fraction * 1000.0) / 10.0
        self.stream.write(f"\r[{'#' * filled}{'.' * (30 - filled)}] {percent:5.1f} %")
        self.stream.flush()


@dataclass(frozen=True)
class JumpBack:
    """Where the stamps jumped back: the newest stamp before, the one that starts again, s."""

    newest_s: float
    stamp_s: float


class Stretches:
    """The bag's blocks cut where the stamps jump back, as the nodes cut the stream.

    Iterating gives the blocks of the current stretch (a block that holds a jump is cut
    there); :meth:`next_stretch` moves on to the next one. The first sample after a jump
    gets no magnetometer sample: the one recorded before it belongs to the stream that
    ended, and the nodes, pairing by stamps, leave it out too.
    """

    def __init__(self, blocks: Iterator[ImuBlock]) -> None:
        self._blocks = blocks
        self._pending: ImuBlock | None = None
        self._ended = False
        self.timeline = Timeline()
        self.jumps: list[JumpBack] = []

    def __iter__(self) -> Stretches:
        return self

    def __next__(self) -> ImuBlock:
        if self._ended:
            raise StopIteration
        block = self._pending if self._pending is not None else next(self._blocks, None)
        self._pending = None
        if block is None:
            self._ended = True
            raise StopIteration
        n = self.timeline.split(block.stamps)
        if n == len(block):
            return block
        self._ended = True
        self.jumps.append(JumpBack(self.timeline.newest_s, float(block.stamps[n])))
        head, tail = _cut(block, n)
        tail.mag_t[0] = np.nan
        self._pending = tail
        if n == 0:
            raise StopIteration
        return head

    @property
    def jumped(self) -> bool:
        """The current stretch ended where the stamps jumped back (not at the end of the bag)."""
        return self._pending is not None

    def next_stretch(self) -> bool:
        """Move on to the stretch after a jump back; False at the end of the bag."""
        if self._pending is None:
            return False
        self._ended = False
        self.timeline.restart()
        return True


def _cut(block: ImuBlock, n: int) -> tuple[ImuBlock, ImuBlock]:
    """The first ``n`` samples of a block, and the others (their magnetometer rows copied)."""
    head = ImuBlock(block.stamps[:n], block.gyro_rad_s[:n], block.accel_m_s2[:n], block.mag_t[:n])
    tail = ImuBlock(
        block.stamps[n:], block.gyro_rad_s[n:], block.accel_m_s2[n:], block.mag_t[n:].copy()
    )
    return head, tail


class Replay:
    """One replay: configuration, the core objects, the output bag."""

    def __init__(self, args: argparse.Namespace) -> None:
        nodes = params.load_parameter_file(args.params) if args.params else {}
        where = str(args.params) if args.params else "defaults"
        align = params.node_values(nodes, params.ALIGNMENT_NODE, params.ALIGNMENT_PARAMS, where)
        nav = params.node_values(nodes, params.STRAPDOWN_NODE, params.STRAPDOWN_PARAMS, where)
        if args.mode:
            align["mode"] = nav["mode"] = args.mode
        # alignment.json records them: the report draws the result against its priors.
        self.alignment_parameters = align
        self.mode: str = align["mode"]
        self.noise_align = params.noise_model(align)
        self.noise_nav = params.noise_model(nav)
        self.calibration: Calibration = params.calibration(align, args.calibration)
        self.nav_calibration: Calibration = (
            self.calibration if args.calibration else params.calibration(nav)
        )
        self.aligner_config = params.aligner_config(align)
        self.aligner = Aligner(self.aligner_config, self.noise_align, self.calibration)
        # The counts of the Aligners of earlier stretches.
        self.earlier_counts = SampleCounts()
        # Added to the stamps for OUT/bag's recording times: they keep increasing across a
        # jump back, in the order the nodes publish.
        self.recorded_offset_s = 0.0
        self.restarts: list[dict[str, object]] = []
        self.nav_config = params.nav_session_config(nav)
        self.q_base_imu = mounting_quaternion(nav["mounting_rpy_deg"])
        self.odom_frame: str = nav["odom_frame_id"]
        self.base_frame: str = nav["base_frame_id"]
        self.session: NavigationSession | None = None
        self.frame_id = "imu_link"
        self.odometry_messages = 0

    def imu_frame(self, reader: ImuBagReader) -> str:
        """The IMU frame of what the reader has read so far (the first in order if there
        are several), or the one so far if none."""
        ids = reader.counts.frame_ids
        return sorted(ids)[0] if ids else self.frame_id

    def align(
        self,
        reader: ImuBagReader,
        stretch: Stretches,
        progress: Progress,
        trace: FilterTrace,
    ) -> AlignmentResult | None:
        """The Aligner over the stretch's blocks until its result, or to the end of the bag
        (then the result the data leaves). None when the stretch ends where the stamps jump
        back with no result yet: the nodes then start again without one."""
        reader.block_size = ALIGNMENT_BLOCK
        for block in stretch:
            self.frame_id = self.imu_frame(reader)
            progress.update(block.stamps)
            result = self.aligner.add(block.stamps, block.gyro_rad_s, block.accel_m_s2, block.mag_t)
            trace.sample(self.aligner)
            if result is not None:
                reader.block_size = NAVIGATION_BLOCK
                return result
        if stretch.jumped:
            return None
        result = self.aligner.finish()
        trace.sample(self.aligner)
        return result

    def restart(self, jump: JumpBack, result: AlignmentResult | None) -> None:
        """Start again where the stamps jumped back, as the nodes do: a new Aligner, no
        navigation until its result; the stretch that ended is listed in ``restarts``."""
        aligner = self.aligner
        self.restarts.append(
            {
                "stamp_s": jump.stamp_s,
                "newest_s": jump.newest_s,
                "before": {
                    "status": aligner.state.value if result is None else result.status,
                    "reason": "" if result is None else result.reason,
                    "failed_attempts": aligner.failed_attempts,
                },
            }
        )
        for name in ("received", "non_finite", "out_of_range", "non_monotonic", "gaps"):
            total = getattr(self.earlier_counts, name) + getattr(aligner.counts, name)
            setattr(self.earlier_counts, name, total)
        self.aligner = Aligner(self.aligner_config, self.noise_align, self.calibration)
        self.session = None
        self.recorded_offset_s += jump.newest_s - jump.stamp_s + RECORDED_STEP_S

    def input_count(self, name: str) -> int:
        """A count of the Aligners' input (:class:`SampleCounts`) over every stretch."""
        return int(getattr(self.earlier_counts, name) + getattr(self.aligner.counts, name))

    def open_writer(self, path: Path, storage: str) -> BagWriter:
        writer = BagWriter(path, storage=storage)
        writer.add_topic(RESULT_TOPIC, IMU_TYPE, latched=True)
        writer.add_topic(POSE_TOPIC, POSE_COV_TYPE, latched=True)
        writer.add_topic(ODOMETRY_TOPIC, ODOMETRY_TYPE)
        writer.add_topic(IMU_DATA_TOPIC, IMU_TYPE)
        return writer

    def start_navigation(self, result: AlignmentResult, writer: BagWriter) -> None:
        assert result.window_end_s is not None
        stamp = result.window_end_s
        result_row = alignment_row(result)[None, :]
        writer.write_raw(
            RESULT_TOPIC,
            stamp + self.recorded_offset_s,
            cdr.encode(cdr.layout(IMU_TYPE, self.frame_id), [stamp], result_row)[0].tobytes(),
        )
        pose = initial_pose_row(result)[None, :]
        writer.write_raw(
            POSE_TOPIC,
            stamp + self.recorded_offset_s,
            cdr.encode(cdr.layout(POSE_COV_TYPE, self.odom_frame), [stamp], pose)[0].tobytes(),
        )
        self.session = NavigationSession(
            result,
            self.noise_nav,
            self.nav_calibration,
            self.nav_config,
        )

    def navigate(
        self,
        writer: BagWriter,
        t: FloatArray,
        w: FloatArray,
        f: FloatArray,
        m: FloatArray,
    ) -> None:
        """Navigate over samples and write what the strapdown node would publish."""
        job = self.process(t, w, f, m)
        if job is not None:
            self.write(writer, job)

    def process(
        self, t: FloatArray, w: FloatArray, f: FloatArray, m: FloatArray
    ) -> _Outputs | None:
        """The session's outputs over samples, with the samples and the IMU frame (None if
        there are none)."""
        session = self.session
        assert session is not None
        if t.shape[0] == 0:
            return None
        out = session.process(t, w, f, m)
        if len(out) == 0:
            return None
        return _Outputs(out, t, f, self.frame_id)

    def write(self, writer: BagWriter, job: _Outputs) -> None:
        """Encode and write one block of outputs (they need nothing the session changes)."""
        session = self.session
        assert session is not None
        out = job.out
        odom = odometry_rows(out, self.q_base_imu)
        imu = navigation_imu_rows(out, session, job.t, job.f_raw, self.aligner.rate_hz)
        odom_block = cdr.encode(
            cdr.layout(ODOMETRY_TYPE, self.odom_frame, self.base_frame), out.stamp_s, odom
        )
        imu_block = cdr.encode(cdr.layout(IMU_TYPE, job.frame_id), out.stamp_s, imu)
        blocks = [(ODOMETRY_TOPIC, odom_block), (IMU_DATA_TOPIC, imu_block)]
        try:
            writer.write_block(out.stamp_s + self.recorded_offset_s, blocks)
        except OSError as error:  # a full disk, a removed directory
            raise CliError(f"cannot write the output bag ({error.strerror or error})") from None
        self.odometry_messages += len(out)

    def navigate_blocks(
        self,
        writer: BagWriter,
        reader: ImuBagReader,
        blocks: Iterator[ImuBlock],
        progress: Progress,
    ) -> None:
        """Navigate over the rest of the bag's blocks, reading, navigating and writing in
        three threads (the compiled Navigator runs without the interpreter lock), in order.

        At most :data:`BLOCKS_AHEAD` blocks are read ahead of the Navigator and as many
        outputs wait to be written, so memory does not grow with the bag.
        """

        def read() -> tuple[ImuBlock, str] | None:
            block = next(blocks, None)
            if block is None:
                return None
            return block, self.imu_frame(reader)

        with (
            ThreadPoolExecutor(1, "inalign-read") as reading,
            ThreadPoolExecutor(1, "inalign-write") as writing,
        ):
            ahead = deque([reading.submit(read) for _ in range(BLOCKS_AHEAD)])
            written: deque[Future[None]] = deque()
            while (item := ahead.popleft().result()) is not None:
                ahead.append(reading.submit(read))
                block, self.frame_id = item
                progress.update(block.stamps)
                job = self.process(block.stamps, block.gyro_rad_s, block.accel_m_s2, block.mag_t)
                if job is not None:
                    written.append(writing.submit(self.write, writer, job))
                while written and (len(written) > BLOCKS_AHEAD or written[0].done()):
                    written.popleft().result()
            for pending in written:
                pending.result()
            for block_ahead in ahead:
                block_ahead.result()


@dataclass(frozen=True)
class _Outputs:
    """One block of navigation outputs on its way to the bag, with the raw samples' stamps
    and specific force (for `imu/data`) and the IMU frame."""

    out: NavOutput
    t: FloatArray
    f_raw: FloatArray
    frame_id: str


class FilterTrace:
    """The fine-alignment filter's estimates over the static window, for `OUT/filter.npz`.

    Sampled after each block the Aligner takes: stamp (s), attitude ``q_enu_flu`` (4,), gyro
    bias (rad/s) and accelerometer bias (m/s²) with their standard deviations, and the
    attitude (phi, E N U) standard deviation in rad. Empty in mode coarse (no filter). After
    failed attempts, the trace is that of the last attempt's filter.
    """

    FIELDS = (
        "stamp_s",
        "q_enu_flu",
        "gyro_bias_rad_s",
        "gyro_bias_stddev_rad_s",
        "accel_bias_m_s2",
        "accel_bias_stddev_m_s2",
        "attitude_stddev_rad",
    )

    def __init__(self) -> None:
        self.rows: list[FloatArray] = []
        self._navigator: Navigator | None = None

    def sample(self, aligner: Aligner) -> None:
        nav = aligner._navigator
        if nav is None:
            return
        if nav is not self._navigator:  # a new attempt
            self._navigator = nav
            self.rows = []
        if self.rows and self.rows[-1][0] == nav.stamp_s:
            return
        sd = np.sqrt(np.diag(nav.covariance))
        self.rows.append(
            np.concatenate(
                [
                    [nav.stamp_s],
                    nav.q_enu_flu,
                    nav.gyro_bias_rad_s,
                    sd[em.GYRO_BIAS],
                    nav.accel_bias_m_s2,
                    sd[em.ACCEL_BIAS],
                    sd[em.ATT],
                ]
            )
        )

    def save(self, path: Path) -> None:
        table = np.array(self.rows).reshape(-1, 20)
        widths = (1, 4, 3, 3, 3, 3, 3)
        edges = np.cumsum((0, *widths))
        columns: dict[str, Any] = {
            name: table[:, a] if w == 1 else table[:, a:b]
            for name, w, a, b in zip(self.FIELDS, widths, edges[:-1], edges[1:], strict=True)
        }
        np.savez(path, **columns)


def _json_default(value: Any) -> Any:
    if isinstance(value, np.ndarray | np.generic):
        return value.tolist()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def run(args: argparse.Namespace) -> int:
    progress = Progress()
    try:
        return _run(args, progress)
    finally:
        progress.close()


def _run(args: argparse.Namespace, progress: Progress) -> int:
    refuse_existing_output(args.output, args.overwrite)
    replay = Replay(args)
    started = time.perf_counter()
    trace = FilterTrace()
    with ImuBagReader(
        args.bag, imu_topic=args.imu_topic, mag_topic=args.mag_topic, block_size=ALIGNMENT_BLOCK
    ) as reader:
        progress.total_s = reader.duration_s
        with output_path(args.output, overwrite=args.overwrite) as out_dir:
            out_dir.mkdir()
            with replay.open_writer(out_dir / "bag", args.storage) as writer:
                stretches = Stretches(reader.blocks())
                while True:
                    result = replay.align(reader, stretches, progress, trace)
                    if result is not None and result.aligned:
                        replay.start_navigation(result, writer)
                        replay.navigate(writer, *replay.aligner.leftover())
                        replay.navigate_blocks(writer, reader, stretches, progress)
                    else:
                        for block in stretches:  # read for its counts (alignment.json)
                            progress.update(block.stamps)
                    if not stretches.next_stretch():
                        break
                    jump = stretches.jumps[-1]
                    replay.restart(jump, result)
                    progress.jumped_back(jump.newest_s - jump.stamp_s)
                progress.finish()
                if reader.counts.imu == 0:
                    raise CliError(f"{args.bag}: topic {args.imu_topic} has no messages")
            # The last stretch ends at the end of the bag: the Aligner had its say.
            assert result is not None
            if result.bad_input:
                raise CliError(f"{args.bag}: {result.reason}")
            document = result.to_dict()
            document["input"] = {
                "bag": str(args.bag),
                "imu_topic": args.imu_topic,
                "mag_topic": args.mag_topic,
                "imu_messages": reader.counts.imu,
                "mag_messages": reader.counts.mag,
                "skipped_non_finite": replay.input_count("non_finite"),
                "skipped_out_of_range": replay.input_count("out_of_range"),
                "skipped_non_monotonic": replay.input_count("non_monotonic"),
                "gaps": replay.input_count("gaps"),
            }
            document["restarts"] = replay.restarts
            if replay.session is not None:
                stats = replay.session.navigator.stats
                document["navigation"] = {
                    "samples": stats.samples,
                    "skipped_non_finite": stats.non_finite,
                    "skipped_non_monotonic": stats.non_monotonic,
                    "gaps": stats.gaps,
                    "static_samples": replay.session.static_samples,
                    "rest_refused_epochs": stats.rest_refused,
                    "rest_recoveries": stats.recoveries,
                    "odometry_messages": replay.odometry_messages,
                }
            document["parameters"] = replay.alignment_parameters
            text = json.dumps(document, indent=2, default=_json_default, allow_nan=False)
            (out_dir / "alignment.json").write_text(text + "\n")
            trace.save(out_dir / "filter.npz")
    elapsed = time.perf_counter() - started
    rate = reader.counts.imu / elapsed if elapsed > 0 else math.inf
    earlier = result.failed_attempts if result.aligned else 0
    attempts = f"; {earlier} earlier attempt{'s' if earlier > 1 else ''} failed" if earlier else ""
    doubted = sum(MODEL_MAY_NOT_FIT in f.reason for f in result.failures) if earlier else 0
    if doubted:
        attempts += (
            f" ({doubted} on samples noisier than the noise model: {MODEL_MAY_NOT_FIT}; "
            f"{ALLAN_ADVICE})"
        )
    if stretches.jumps:
        first, n = stretches.jumps[0], len(stretches.jumps)
        attempts += (
            f"; started again {n} time{'s' if n > 1 else ''} where the stamps jumped back (the "
            f"first at {first.stamp_s:.3f} s, {first.newest_s - first.stamp_s:.1f} s back)"
        )
    print(
        f"{result.status}: {result.reason}{attempts}; {reader.counts.imu} samples in "
        f"{elapsed:.1f} s ({rate:,.0f} samples/s); wrote {args.output}/alignment.json and "
        f"{args.output}/bag"
    )
    return 0 if result.aligned else EXIT_ALIGNMENT_FAILED
