"""Footprint stage: which depth pixels belong to which item.

Each item's share of every depth pixel is the area fraction of the pixel's footprint in the
rgb image that its mask covers (align.py). Depth pixels in a ring of `ring_px` around the
items, claimed by no item, belong to the nearest item: the sensor smooths heights across an
edge, and the height spilled into the ring is the item's volume (on the plate the ring's mean
height is zero, so including it adds noise, not bias).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from core.camera import Intrinsics
from server.pipeline.align import area_fractions, share_outside_depth
from server.pipeline.window import Window


@dataclass(frozen=True)
class FootprintParams:
    """ring_px : depth pixels around an item whose height is the item's (the sensor's edge
    smoothing reaches about two pixels)."""

    ring_px: int = 2

    def __post_init__(self) -> None:
        # Later stages dilate by ring_px, and scipy dilates without end for 0 iterations.
        if self.ring_px < 1:
            raise ValueError(
                f"ring_px must be >= 1 (the sensor's smoothing reaches at least a pixel), got {self.ring_px}"
            )


@dataclass(frozen=True)
class Footprints:
    """The items at depth resolution.

    fractions : (K, h, w) float64, item k's area fraction of each depth pixel
    labels : (h, w) int, k + 1 where item k covers at least half of the pixel, else 0
    weights : (K, h, w) float64, the share of each pixel's height that is item k's (ring
        pixels wholly the nearest item's)
    covered : (h, w) bool, touched by some item
    relief : (h, w) bool, covered or in the ring: where relief at the pixel scale is real
    outside : (K,) share of each item's rgb mask whose rays miss the depth image
    ring_px : the ring's width (later stages use the same reach of the sensor's smoothing)
    """

    fractions: np.ndarray
    labels: np.ndarray
    weights: np.ndarray
    covered: np.ndarray
    relief: np.ndarray
    outside: np.ndarray
    ring_px: int


def item_footprints(
    masks: list[np.ndarray], depth: Intrinsics, rgb: Intrinsics, params: FootprintParams = FootprintParams()
) -> Footprints:
    """masks : (H, W) bool at rgb resolution, one per item, in order."""
    h, w = depth.height, depth.width
    K = len(masks)
    if K == 0:
        empty = np.zeros((h, w), bool)
        return Footprints(
            np.zeros((0, h, w)), np.zeros((h, w), int), np.zeros((0, h, w)), empty, empty, np.zeros(0), params.ring_px
        )
    fractions = np.stack([area_fractions(m, depth, rgb) for m in masks])
    total = fractions.sum(0)
    covered = total > 0
    weights = np.zeros_like(fractions)
    np.divide(fractions, total, out=weights, where=covered)
    best = np.argmax(fractions, axis=0)
    labels = np.where(fractions.max(0) >= 0.5, best + 1, 0)
    relief = covered
    if covered.any():
        # The ring lies within ring_px of the covered pixels: found in a window grown by it.
        win = Window.around(covered, int(np.ceil(params.ring_px)))
        dist, (iy, ix) = ndimage.distance_transform_edt(~win.crop(covered), return_indices=True)
        ring_w = ~win.crop(covered) & (dist <= params.ring_px)
        nearest = win.crop(best)[iy, ix]
        for k in range(K):
            win.crop(weights[k])[ring_w & (nearest == k)] = 1.0
        relief = covered | win.paste(ring_w, False)
    outside = np.array([share_outside_depth(m, depth, rgb) for m in masks])
    return Footprints(fractions, labels, weights, covered, relief, outside, params.ring_px)
