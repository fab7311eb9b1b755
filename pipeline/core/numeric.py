"""Numeric helpers the stages share: statistics called per box, where generic machinery costs."""

from __future__ import annotations

import numpy as np


def median(values: np.ndarray) -> float:
    """np.median of a non-empty 1-D array, without its ~15 us of generic machinery (called per box)."""
    k = values.size // 2
    if values.size % 2:
        return float(np.partition(values, k)[k])
    part = np.partition(values, (k - 1, k))
    return float((part[k - 1] + part[k]) / 2)


def mean(values: np.ndarray) -> np.floating:
    """`values.mean()` of a float array, to the bit (its sum, in its dtype, over the count), without the
    Python layers of `ndarray.mean`, which cost 7 µs a call against 2 (twice per refinement step)."""
    return np.add.reduce(values) / values.size
