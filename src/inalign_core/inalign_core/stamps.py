"""Restarted recordings: a stamp far before the newest one starts the stream again.

A sample stamped more than :data:`JUMP_BACK_S` before the newest sample so far is not a
late sample but the start of a recording played again (a looping bag, a restarted log):
the alignment node, the strapdown node and `inalign replay` all start again at it, by the
same :class:`Timeline`. A stamp that goes back by less belongs to a single sample out of
order; the Aligner and the Navigator drop and count those.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

# A stamp this much older than the newest one is a restarted recording, not a late sample, s.
JUMP_BACK_S = 1.0


class Timeline:
    """The newest stamp of the stream, and where the stream starts again.

    NaN stamps never start it again and never become the newest.

    Parameters
    ----------
    jump_back_s : how far before the newest stamp a stamp starts the stream again, s
    """

    def __init__(self, jump_back_s: float = JUMP_BACK_S) -> None:
        self.jump_back_s = jump_back_s
        self.newest_s = -math.inf

    def take(self, stamp_s: float) -> bool:
        """One sample's stamp: True when it starts the stream again, which the timeline then
        follows (the newest stamp is this one)."""
        if stamp_s < self.newest_s - self.jump_back_s:
            self.newest_s = stamp_s
            return True
        if stamp_s > self.newest_s:
            self.newest_s = stamp_s
        return False

    def split(self, stamps_s: npt.ArrayLike) -> int:
        """A block of stamps: how many of them belong to the stream as it is (all of them, or
        those before the first that starts it again).

        The timeline takes those in and nothing after them: the caller starts again
        (:meth:`restart`) and gives it the rest, from the sample that starts the stream again.
        """
        t = np.asarray(stamps_s, dtype=np.float64).reshape(-1)
        if t.shape[0] == 0:
            return 0
        # The newest stamp before each sample (fmax: NaN stamps leave it as it is).
        before = np.fmax.accumulate(np.concatenate(([self.newest_s], t[:-1])))
        jumps = np.flatnonzero(t < before - self.jump_back_s)
        n = int(jumps[0]) if jumps.shape[0] else t.shape[0]
        if n:
            self.newest_s = float(np.fmax(before[n - 1], t[n - 1]))
        return n

    def restart(self) -> None:
        """Forget the newest stamp: the next one starts the stream."""
        self.newest_s = -math.inf
