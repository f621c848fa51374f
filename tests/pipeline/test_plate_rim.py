"""The plate outline's shortcuts give exactly what the plain computation gives."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from core.robust import median, percentile
from server.pipeline.plate_rim import _gradient, _gradient_reach_px, _seen_box, _warp_lab


def _homography(rng) -> np.ndarray:
    """A rectified-pixel -> image-pixel map like the plate's: scale, rotation, some perspective."""
    a = rng.uniform(0, 2 * np.pi)
    s = rng.uniform(1.5, 2.5)
    return np.array(
        [
            [s * np.cos(a), -s * np.sin(a), rng.uniform(-200, 0)],
            [s * np.sin(a), s * np.cos(a), rng.uniform(-150, 0)],
            [rng.uniform(-4e-4, 4e-4), rng.uniform(-4e-4, 4e-4), 1.0],
        ]
    )


@pytest.mark.parametrize("seed", range(5))
def test_a_smaller_warp_is_the_top_left_of_the_whole(seed):
    rng = np.random.default_rng(seed)
    lab = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
    Hm = _homography(rng)
    whole = _warp_lab(lab, Hm, 353, 353)
    w, h = rng.integers(200, 353, 2)
    np.testing.assert_array_equal(_warp_lab(lab, Hm, w, h), whole[:h, :w])


def _blob(rng, n: int, touching_edge: bool) -> np.ndarray:
    """A seen region like the plate window's: the image's footprint less a hole for the food."""
    yy, xx = np.mgrid[:n, :n]
    cy, cx = (rng.uniform(0.3, 0.7, 2) * n).astype(int)
    reach = n if touching_edge else n // 3
    seen = (np.abs(yy - cy) < reach * rng.uniform(0.5, 1.0)) & (np.abs(xx - cx) < reach * rng.uniform(0.5, 1.0))
    return seen & ((yy - cy) ** 2 + (xx - cx) ** 2 > (n // 10) ** 2)


@pytest.mark.parametrize(
    "seed,touching_edge,sigma_px", [(0, False, 1.0), (1, True, 1.0), (2, False, 1.3), (3, True, 2.0)]
)
def test_the_gradient_in_the_seen_box_is_the_whole_windows(seed, touching_edge, sigma_px):
    rng = np.random.default_rng(seed)
    n = 301
    rect = rng.integers(0, 256, (n, n, 3)).astype(np.float32)
    seen = _blob(rng, n, touching_edge)
    whole = _gradient(rect, sigma_px)
    y0, y1, x0, x1 = _seen_box(seen, _gradient_reach_px(sigma_px))
    boxed = _gradient(rect[y0:y1, x0:x1], sigma_px)
    # What is read: the seen pixels and their 8 neighbours.
    read = cv2.dilate(seen.astype(np.uint8), np.ones((3, 3), np.uint8))[y0:y1, x0:x1] > 0
    assert read.sum() == cv2.dilate(seen.astype(np.uint8), np.ones((3, 3), np.uint8)).sum()
    for w, b in zip(whole, boxed):
        np.testing.assert_array_equal(b[read], w[y0:y1, x0:x1][read])


def test_nothing_seen_has_no_box():
    assert _seen_box(np.zeros((50, 50), bool), 5) is None


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_median_and_percentile_are_numpys(dtype):
    rng = np.random.default_rng(4)
    for n in [1, 2, 3, 10, 11, 250, 1001, 50_000]:
        for values in (rng.standard_normal(n), rng.integers(0, 5, n)):  # ties too
            values = np.asarray(values, dtype)
            assert float(median(values)) == float(np.median(values))
            for q in (0, 10, 50, 75, 90, 99.5, 100):
                assert percentile(values, q) == float(np.percentile(values, q))
