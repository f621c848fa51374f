"""The plate outline's shortcuts give exactly what the plain computation gives."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from server.pipeline.plate_rim import _gradient, _gradient_of_seen_rows, _warp_lab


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


@pytest.mark.parametrize("seed", range(4))
def test_the_gradient_of_the_seen_rows_is_the_whole_windows(seed):
    # Windows of many widths and seen regions of many sizes: a box cut narrower than the
    # window moves the last bits of OpenCV's blur in a few columns of most of these.
    rng = np.random.default_rng(seed)
    lab = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
    for _ in range(10):
        Hm = _homography(rng)
        n = int(rng.integers(60, 240))
        sigma_px = float(rng.uniform(0.7, 2.0))
        seen = _blob(rng, n, touching_edge=bool(rng.integers(2)))
        whole = _gradient(_warp_lab(lab, Hm, n, n), sigma_px)
        y0, band = _gradient_of_seen_rows(lab, Hm, seen, sigma_px)
        # What is read: the seen pixels and their 8 neighbours, all inside the band.
        read = cv2.dilate(seen.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        rows = slice(y0, y0 + len(band[0]))
        assert read[rows].sum() == read.sum()
        for w, b in zip(whole, band):
            np.testing.assert_array_equal(b[read[rows]], w[rows][read[rows]])
