"""The rectangle of an image that one item's measurement needs.

An item covers a small part of the depth image, and every per-item stage reads only a
neighbourhood of it (its support ring, the reach of its reference, the triangles at its
edge), so the stages compute in a window around the item instead of the whole image: the
numbers in it are the same as the whole image's as long as the window holds every
neighbourhood an operation reads, or reaches the image's own edge where it is cut.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Window:
    """Rows y0:y1 and columns x0:x1 of an image of `shape` (h, w) pixels."""

    y0: int
    y1: int
    x0: int
    x1: int
    shape: tuple[int, int]

    @classmethod
    def around(cls, mask: np.ndarray, margin_px: int) -> Window:
        """The bounding box of a (h, w) bool mask grown by margin_px on every side, cut at the
        image's edge; the whole image for an empty mask."""
        h, w = mask.shape
        rows = np.flatnonzero(mask.any(axis=1))
        if len(rows) == 0:
            return cls(0, h, 0, w, (h, w))
        cols = np.flatnonzero(mask.any(axis=0))
        return cls(
            max(int(rows[0]) - margin_px, 0),
            min(int(rows[-1]) + 1 + margin_px, h),
            max(int(cols[0]) - margin_px, 0),
            min(int(cols[-1]) + 1 + margin_px, w),
            (h, w),
        )

    def crop(self, image: np.ndarray) -> np.ndarray:
        """The window of an (h, w, ...) array (a view)."""
        return image[self.y0 : self.y1, self.x0 : self.x1]

    def paste(self, part: np.ndarray, fill: float | bool) -> np.ndarray:
        """An (h, w, ...) array holding `part` in the window and `fill` elsewhere."""
        out = np.full(self.shape + part.shape[2:], fill, dtype=part.dtype)
        out[self.y0 : self.y1, self.x0 : self.x1] = part
        return out
