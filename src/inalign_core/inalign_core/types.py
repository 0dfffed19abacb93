"""Array type aliases shared by the core's modules."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]


def stack_last(*parts: npt.ArrayLike) -> FloatArray:
    """``np.stack(parts, axis=-1)`` (parts broadcast together) without its dispatch layers.

    The rotation and Earth helpers run on one sample at a time in the strapdown node, where
    np.stack's Python-level checks cost more than the arithmetic.
    """
    shape = np.broadcast_shapes(*(np.shape(p) for p in parts))
    out = np.empty((*shape, len(parts)))
    for i, part in enumerate(parts):
        out[..., i] = part
    return out
