"""The footprint stage: items at depth resolution, with the ring of depth pixels around them."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from core.camera import Intrinsics
from server.pipeline.footprint import FootprintParams, item_footprints

RGB = Intrinsics(fx=200.0, fy=200.0, cx=40.0, cy=30.0, width=80, height=60)
# coarser than the rgb image, so that sparse masks leave many depth pixels equally near two items
DEPTH = Intrinsics(fx=100.0, fy=100.0, cx=20.0, cy=15.0, width=40, height=30)


def _ring_on_the_whole_image(fractions, ring_px):
    """The ring's weights written plainly: the distance transform of the whole depth image."""
    covered = fractions.sum(0) > 0
    dist, (iy, ix) = ndimage.distance_transform_edt(~covered, return_indices=True)
    ring = ~covered & (dist <= ring_px)
    nearest = np.argmax(fractions, axis=0)[iy, ix]
    return ring, [ring & (nearest == k) for k in range(len(fractions))]


def test_the_ring_found_on_the_items_box_is_the_whole_images():
    rng = np.random.default_rng(0)
    for _ in range(200):
        masks = []
        for _ in range(rng.integers(1, 4)):
            mask = np.zeros((RGB.height, RGB.width), bool)
            y, x = rng.integers(0, RGB.height), rng.integers(0, RGB.width)
            mask[y : y + rng.integers(1, 30), x : x + rng.integers(1, 40)] = True
            mask &= rng.random(mask.shape) < rng.choice([0.05, 1.0])
            mask[y, x] = True
            masks.append(mask)
        ring_px = int(rng.integers(1, 4))
        fp = item_footprints(masks, DEPTH, RGB, FootprintParams(ring_px=ring_px))
        ring, nearest = _ring_on_the_whole_image(fp.fractions, ring_px)
        assert np.array_equal(fp.relief, fp.covered | ring)
        for k, near in enumerate(nearest):
            assert np.array_equal(fp.weights[k][ring], near[ring].astype(float))
            share = fp.fractions[k][fp.covered] / fp.fractions.sum(0)[fp.covered]
            assert np.array_equal(fp.weights[k][fp.covered], share)


def test_a_ring_narrower_than_a_pixel_is_refused():
    with pytest.raises(ValueError, match="ring_px must be >= 1"):
        FootprintParams(ring_px=0)
