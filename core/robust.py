"""Robust statistics shared by the pipeline's stages."""

from __future__ import annotations

import numpy as np

# sd = MAD_TO_SIGMA * MAD for normally distributed values.
MAD_TO_SIGMA = 1.4826


def median(x: np.ndarray) -> np.floating:
    """np.median of (n,) values, found by a partition at one index (in the values' own float
    dtype; other dtypes as float64).

    np.median partitions at both middle indices and at the last one, which numpy does several
    times slower than at a single index. After a partition at n // 2 the lower middle value of
    an even count is the largest value below it, and the median is numpy's own mean of the
    middle value(s) in the same order, so the result is the same to the bit (NaN if any value is).
    """
    v = np.asarray(x)
    if v.dtype.kind != "f":
        v = v.astype(np.float64)
    n = v.size
    if v.ndim != 1 or n == 0:
        return np.median(v)
    k = n // 2
    part = np.partition(v, k)
    if np.isnan(part[k:]).any():  # NaNs sort last: none can be below the middle
        return v.dtype.type(np.nan)
    if n % 2:
        return part[k : k + 1].mean()
    return np.mean([part[:k].max(), part[k]])


def mad_sigma(x: np.ndarray) -> float:
    """Gaussian-equivalent sd of 1-D values from their median absolute deviation (0 if empty)."""
    v = np.asarray(x, dtype=np.float64).ravel()
    if v.size == 0:
        return 0.0
    return MAD_TO_SIGMA * float(median(np.abs(v - median(v))))


def percentile(values: np.ndarray, q: float) -> float:
    """np.percentile(values, q) of (n,) float values without NaN (numpy's linear method and its
    interpolation between the two order statistics), by one partition."""
    n = len(values)
    virtual = (n - 1) * (q / 100)
    k = int(np.floor(virtual))
    if k >= n - 1:
        return float(values.max())
    part = np.partition(values, k)
    below, above, t = part[k], part[k + 1 :].min(), virtual - k
    step = above - below
    return float(above - step * (1 - t) if t >= 0.5 else below + step * t)
