"""Disparities at the outlines of segmented items, matched on one side of the depth step.

A matching window that straddles a depth step holds two disparities; where the far surface
fills most of it (the plate around a small piece of food) the matcher gives the pixel the far
surface's disparity, and beside a large near surface the reverse (foreground fattening). A
window shifted or cut so that it lies wholly on the pixel's own side of the step is the
classic remedy; the items' segmentation says which side each pixel is on, so near an outline
each pixel's disparity is matched again with a Gauss-Newton window (stereo_subpixel) cut to
the pixels of its own region, started from its own side's disparity. Cutting the window is not
enough where the images are normalised by their local mean and contrast over the whole image:
beside a bright plate a dark food's pixels all become "much darker than around", and so does
the dark wall the other camera sees below the food's edge, which then matches the food's rim
at the plate's disparity. Each side is therefore compared by its own statistics alone:

- the band is ``band_px`` either side of each outline;
- a pixel in the band searches the whole disparities between the least and the largest
  matched around it (both sides of the step), 2 beyond each, with a window cut to its own
  side (_search), the left image normalised by the mean and contrast of the region's own
  pixels and, at each disparity, the right image by those of the pixels the region falls on
  at that disparity;
- it is refined from the best with the window cut likewise, the right image normalised by the
  pixels the region's pixels fall on at their starting disparities (_own_side_right);
- it keeps the new disparity when the refinement converges; outside the items only pixels
  that were matched are matched again (a hole there beside a raised item is an occlusion,
  whose match the right view does not hold), and one that does not converge is left
  unmatched, for the hole filling to decide; an item's pixel that does not converge keeps its
  old state;
- a region with no matched disparity within the search's reach of its band (a ring of
  unmatched pixels around it) is left as the matcher gave it.

The regions must be the left rectified image's: the masks of the colour camera mapped into
it (a mask off by a pixel moves the step with it).
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy import ndimage

from server.pipeline.stereo_subpixel import normalise, refine_normalised

BAND_PX = 6  # a step's wrong band is as wide as the occlusion beside it: a few pixels
SEARCH_REACH_PX = 4  # the disparities searched are those found this far beyond the band
MARGIN_PX = 16  # the normalisation's and window's reach around the band, for the crops
ITERATIONS = 3  # as the matcher's own refinement: the search starts it within half a pixel
WINDOW_PX = 7  # the search window, cut to the pixel's side: a few of the pattern's dots


def refine_at_outlines(
    left: np.ndarray,
    right: np.ndarray,
    disp: np.ndarray,
    valid: np.ndarray,
    regions: np.ndarray,
    band_px: int = BAND_PX,
) -> tuple[np.ndarray, np.ndarray]:
    """Disparities near the outlines of `regions` matched with windows on their own side.

    left, right : (H, W) rectified images; disp : (H, W) float64 disparities (px), trusted
    where valid : (H, W) bool; regions : (H, W) int, 0 = no item, k = item k (left rectified
    frame). Returns (disp, valid), both new arrays."""
    disp = np.asarray(disp, dtype=np.float64)
    regions = np.asarray(regions)
    if regions.shape != disp.shape:
        raise ValueError(f"regions are {regions.shape}, disparities {disp.shape}")
    out_d, out_v = disp.copy(), valid.copy()
    items = regions > 0
    if not items.any() or items.all():
        return out_d, out_v
    edge = np.zeros(regions.shape, bool)
    edge[:, 1:] |= regions[:, 1:] != regions[:, :-1]
    edge[:, :-1] |= regions[:, 1:] != regions[:, :-1]
    edge[1:, :] |= regions[1:, :] != regions[:-1, :]
    edge[:-1, :] |= regions[1:, :] != regions[:-1, :]
    band = ndimage.binary_dilation(edge, iterations=band_px)
    H, W = disp.shape
    for k in np.unique(regions[band]):
        side = regions == k
        rim = band & side
        core = side & ~band & valid & np.isfinite(disp)
        if not core.any():
            continue
        ys, xs = np.nonzero(rim)
        y0, y1 = max(ys.min() - MARGIN_PX, 0), min(ys.max() + MARGIN_PX + 1, H)
        x0, x1 = max(xs.min() - MARGIN_PX, 0), min(xs.max() + MARGIN_PX + 1, W)
        crop = (slice(y0, y1), slice(x0, x1))
        c_core, c_rim, c_side = core[crop], rim[crop], side[crop]
        if not c_core.any():
            continue
        cur = disp[crop]
        ok = valid[crop] & np.isfinite(cur)
        # the disparities around: both sides of the step, as far as a band's width beyond it
        size = 2 * (band_px + SEARCH_REACH_PX) + 1
        lo = ndimage.grey_erosion(np.where(ok, cur, np.inf), size=size)
        hi = ndimage.grey_dilation(np.where(ok, cur, -np.inf), size=size)
        searched = c_rim & np.isfinite(lo) & np.isfinite(hi)
        if not searched.any():
            # no matched disparity near the band (an occlusion or a specular ring wider than
            # the reach): nothing to start from, so the matcher's result stands
            continue
        start = _search(left[crop], right[y0:y1], x0, c_side, searched, lo, hi)
        start = np.where(c_rim, start, np.where(valid[crop], np.nan_to_num(cur), 0.0))
        support = c_side & (c_rim | valid[crop])
        # the right image's columns a window of this side reaches (the whole width: disparities shift it)
        start_rows, support_rows = _pad_cols(start, x0, W), _pad_cols(support, x0, W)
        Ln = normalise(left[y0:y1], _pad_cols(c_side, x0, W))
        Rn = normalise(right[y0:y1], _own_side_right(start_rows, support_rows))
        d_new, _, ok = refine_normalised(Ln, Rn, start_rows, support_rows, iterations=ITERATIONS)
        d_new, ok = d_new[:, x0:x1], ok[:, x0:x1]
        take = c_rim & ok
        if k == 0:
            # outside the items a hole stays a hole: beside a raised item it is an occlusion,
            # whose match the right view does not hold
            take &= valid[crop]
        sub_d, sub_v = out_d[crop], out_v[crop]
        sub_d[take] = d_new[take]
        sub_v[take] = True
        if k == 0:
            sub_v[c_rim & ~ok] = False
    return out_d, out_v


def _search(
    left: np.ndarray,
    right_rows: np.ndarray,
    x0: int,
    side: np.ndarray,
    rim: np.ndarray,
    d_lo: np.ndarray,
    d_hi: np.ndarray,
) -> np.ndarray:
    """Whole-pixel disparities of the rim pixels by a window cut to their side.

    left : (h, w) crop of the left image at columns x0..; right_rows : (h, W) the right
    image's same rows, whole; side, rim : (h, w) bool, the region's pixels and its band pixels;
    d_lo, d_hi : (h, w) the least and largest matched disparities around each pixel. Each rim
    pixel searches every whole disparity from 2 below d_lo to 2 above d_hi, its cost the mean
    squared difference over the window's pixels of its own side (WINDOW_PX square) of the
    images normalised by their own side's statistics (stereo_subpixel.normalise with a mask:
    the left by the region's pixels, the right by the pixels the region falls on at that
    disparity), and the parabola through the best cost and its two neighbours gives the start
    of the sub-pixel refinement. The disparities are visited in turn, keeping only the best
    cost so far and its neighbours: memory does not grow with the span."""
    L = np.asarray(left, dtype=np.float32)
    R = np.asarray(right_rows, dtype=np.float32)
    h, w = L.shape
    W = R.shape[1]
    if not rim.any():
        return np.zeros((h, w))
    lo = np.where(rim, np.floor(d_lo) - 2, 0)
    hi = np.where(rim, np.ceil(d_hi) + 2, 0)
    d_min, d_max = int(lo[rim].min()), int(hi[rim].max())
    sidef = side.astype(np.float32)
    k = (WINDOW_PX, WINDOW_PX)

    def wsum(a: np.ndarray) -> np.ndarray:
        return cv2.boxFilter(a, -1, k, normalize=False, borderType=cv2.BORDER_CONSTANT)

    count = wsum(sidef)
    Ln = normalise(L, side)
    xs = np.arange(w)
    n = d_max - d_min + 1
    best = np.zeros((h, w), np.int64)  # index of the first least cost, as argmin gives it
    c1 = np.full((h, w), np.inf, np.float32)  # the least cost so far
    c0 = np.full((h, w), np.inf, np.float32)  # the cost one disparity below it
    c2 = np.full((h, w), np.inf, np.float32)  # the cost one above it
    prev = np.full((h, w), np.inf, np.float32)
    for j, d in enumerate(range(d_min, d_max + 1)):
        cols = xs + x0 - d
        ok = (cols >= 0) & (cols < W)
        shifted = np.zeros((h, w), np.float32)
        shifted[:, ok] = R[:, cols[ok]]
        # the right image's pixels this side's window falls on at d, normalised by their own statistics
        Rn = normalise(shifted, side)
        with np.errstate(divide="ignore", invalid="ignore"):
            c = wsum((Ln - Rn) ** 2 * sidef) / count
        inside = (d >= lo) & (d <= hi) & rim & np.isfinite(c)
        c = np.where(inside, c, np.float32(np.inf)).astype(np.float32)
        after = best == j - 1
        c2[after] = c[after]
        better = c < c1
        best[better] = j
        c1[better] = c[better]
        c0[better] = prev[better]
        c2[better] = np.inf
        prev = c
    # the parabola only where the best has both neighbours in the searched span
    interior = (best >= 1) & (best <= n - 2)
    with np.errstate(divide="ignore", invalid="ignore"):
        den = c0 - 2 * c1 + c2
        frac = np.where(np.isfinite(den) & (den > 0) & interior, 0.5 * (c0 - c2) / den, 0.0)
    return d_min + best + np.clip(frac, -0.5, 0.5)


def _own_side_right(disp: np.ndarray, side: np.ndarray) -> np.ndarray:
    """(H, W) bool: the right image's pixels that the left image's `side` pixels fall on at
    their disparities `disp` (H, W) px, each to the nearest column: where the right camera
    sees that side's surface (a wall the left camera does not see stays out)."""
    ys, xs = np.nonzero(side)
    cols = np.rint(xs - disp[ys, xs]).astype(np.int64)
    keep = (cols >= 0) & (cols < side.shape[1])
    out = np.zeros(side.shape, bool)
    out[ys[keep], cols[keep]] = True
    return out


def _pad_cols(a: np.ndarray, x0: int, width: int) -> np.ndarray:
    """A crop of columns x0.. placed back into rows of the full width (zeros / False elsewhere),
    so the refinement sees the right image's columns the disparities point to."""
    full = np.zeros((a.shape[0], width), dtype=a.dtype)
    full[:, x0 : x0 + a.shape[1]] = a
    return full
