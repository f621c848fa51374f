"""core.robust: numpy's median and percentile by one partition each."""

from __future__ import annotations

import numpy as np
import pytest

from core.robust import median, percentile


def test_median_is_numpys_to_the_bit():
    """median (one partition) returns np.median's value and type, signed zeros and NaN included."""
    rng = np.random.default_rng(7)
    for i in range(2000):
        n = int(rng.integers(1, 40)) if i % 2 else int(rng.integers(1, 3000))
        x = [
            rng.normal(size=n),
            rng.integers(-2, 3, n) * rng.choice([0.0, -0.0, 1e-3], n),  # ties and zeros of both signs
            np.where(rng.random(n) < 0.02, np.nan, rng.normal(size=n)),
            rng.choice([-0.0, 0.0, 5e-324, -5e-324, np.inf, -np.inf, 1e308], n),  # extremes
        ][i % 4]
        with np.errstate(all="ignore"):
            expected, got = np.median(x), median(x)
        assert type(got) is type(expected)
        assert np.array_equal(got, expected, equal_nan=True) and np.signbit(got) == np.signbit(expected)


def test_median_keeps_a_float_arrays_dtype_nan_included():
    for dtype in (np.float16, np.float32, np.float64):
        for x in (np.array([3, 1, 2, 2]), np.array([1, np.nan, 2])):
            got = median(x.astype(dtype))
            assert type(got) is type(np.median(x.astype(dtype))) is dtype


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_median_and_percentile_are_numpys_on_ties(dtype):
    rng = np.random.default_rng(4)
    for n in [1, 2, 3, 10, 11, 250, 1001, 50_000]:
        for values in (rng.standard_normal(n), rng.integers(0, 5, n)):  # ties too
            values = np.asarray(values, dtype)
            assert float(median(values)) == float(np.median(values))
            for q in (0, 10, 50, 75, 90, 99.5, 100):
                assert percentile(values, q) == float(np.percentile(values, q))
