"""Timeline: where a stream of stamps starts again, one sample or a block at a time."""

from __future__ import annotations

import math

import numpy as np

from inalign_core.stamps import JUMP_BACK_S, Timeline


def _starts_by_take(stamps: np.ndarray) -> list[int]:
    timeline = Timeline()
    return [k for k, stamp in enumerate(stamps.tolist()) if timeline.take(stamp)]


def _starts_by_split(stamps: np.ndarray, block: int) -> list[int]:
    timeline = Timeline()
    starts: list[int] = []
    for first in range(0, stamps.shape[0], block):
        part = stamps[first : first + block]
        done = 0
        while done < part.shape[0]:
            n = timeline.split(part[done:])
            done += n
            if done < part.shape[0]:
                starts.append(first + done)
                timeline.restart()
    return starts


def test_a_stamp_more_than_a_second_back_starts_the_stream_again_and_a_late_one_does_not() -> None:
    stamps = 1000.0 + np.arange(600) * 0.01
    stamps[100] -= 0.5  # a late sample
    stamps[200] = math.nan
    stamps[300:] -= 900.0  # the recording played again
    stamps[400:] -= 0.99 * JUMP_BACK_S  # back by less than a second: late samples
    stamps[450:] -= 1.02 * JUMP_BACK_S  # back by more
    stamps[500:] = 2000.0  # forward: no restart
    starts = _starts_by_take(stamps)
    assert starts == [300, 450]
    for block in (1, 7, 100, 600):
        assert _starts_by_split(stamps, block) == starts


def test_split_takes_in_only_the_samples_before_the_jump() -> None:
    timeline = Timeline()
    assert timeline.split([10.0, 11.0, 5.0, 12.0]) == 2
    assert timeline.newest_s == 11.0
    timeline.restart()
    assert timeline.split([5.0, 12.0]) == 2 and timeline.newest_s == 12.0
    assert timeline.split([]) == 0 and timeline.split([math.nan]) == 1
    assert timeline.newest_s == 12.0
