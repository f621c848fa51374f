"""Outline matching (stereo_edges): regions with nothing to start from, and the search's costs."""

from __future__ import annotations

import cv2
import numpy as np

from server.pipeline.stereo_edges import WINDOW_PX, _search, refine_at_outlines
from server.pipeline.stereo_subpixel import normalise

from .test_stereo import _dots, _shifted


def test_an_item_ringed_by_unmatched_pixels_is_left_as_matched():
    # A 160 x 120 pair whose disparities are matched only deep inside the item: a ring of
    # unmatched pixels (an occlusion, a specular band) wider than the search's reach around
    # its outline. Nothing near the band to start from: the matcher's result stands.
    H, W = 120, 160
    left = _dots((H, W), seed=11)
    right = _shifted(left, 12.0)
    regions = np.zeros((H, W), int)
    regions[20:100, 40:120] = 1
    disp = np.zeros((H, W))
    valid = np.zeros((H, W), bool)
    valid[42:78, 62:98] = True  # 22 px inside the outline: beyond the band and its reach
    disp[valid] = 12.0
    out, ok = refine_at_outlines(left, right, disp, valid, regions)
    assert np.array_equal(out, disp) and np.array_equal(ok, valid)


def _search_stacked(left, right_rows, x0, side, rim, d_lo, d_hi):
    """The search with every disparity's costs held at once, as a reference: each side-cut
    window's mean squared difference of the images normalised by the side's own statistics
    (the right one's at each disparity, the side moved by it)."""
    L = normalise(left, side)
    h, w = L.shape
    lo = np.where(rim, np.floor(d_lo) - 2, 0)
    hi = np.where(rim, np.ceil(d_hi) + 2, 0)
    d_min, d_max = int(lo[rim].min()), int(hi[rim].max())
    sidef = side.astype(np.float32)
    k = (WINDOW_PX, WINDOW_PX)
    count = cv2.boxFilter(sidef, -1, k, normalize=False, borderType=cv2.BORDER_CONSTANT)
    xs = np.arange(w)
    costs = np.full((d_max - d_min + 1, h, w), np.inf, np.float32)
    for j, d in enumerate(range(d_min, d_max + 1)):
        cols = xs + x0 - d
        ok = (cols >= 0) & (cols < right_rows.shape[1])
        shifted = np.zeros((h, w), np.float32)
        shifted[:, ok] = right_rows[:, cols[ok]]
        R = normalise(shifted, side)
        c = cv2.boxFilter((L - R) ** 2 * sidef, -1, k, normalize=False, borderType=cv2.BORDER_CONSTANT)
        with np.errstate(divide="ignore", invalid="ignore"):
            c = c / count
        costs[j] = np.where((d >= lo) & (d <= hi) & rim & np.isfinite(c), c, np.inf)
    best = np.argmin(costs, axis=0)
    jj = np.clip(best, 1, costs.shape[0] - 2)
    c0, c1, c2 = (np.take_along_axis(costs, i[None], 0)[0] for i in (jj - 1, jj, jj + 1))
    with np.errstate(divide="ignore", invalid="ignore"):
        den = c0 - 2 * c1 + c2
        frac = np.where(np.isfinite(den) & (den > 0) & (best == jj), 0.5 * (c0 - c2) / den, 0.0)
    return d_min + best + np.clip(frac, -0.5, 0.5)


def test_the_search_keeps_the_best_cost_and_its_parabola_one_disparity_at_a_time():
    # A pair shifted by 12.3 px, searched over 8-17 px (from 10-15 around, 2 beyond each) on a
    # band of a region, a crop starting at column 30: the parabola through the least cost and
    # its neighbours puts each start within a few tenths of 12.3, off the whole pixel, and the
    # running search gives exactly what holding every disparity's costs gives.
    H, W = 60, 200
    left = _dots((H, W), seed=7)
    right = _shifted(left, 12.3)
    x0, x1 = 30, 170
    rng = np.random.default_rng(2)
    side = np.zeros((H, x1 - x0), bool)
    side[5:55, 10:130] = True
    rim = side & (rng.uniform(size=side.shape) < 0.3)
    d_lo = np.where(rim, 10.0 + rng.uniform(0, 0.9, side.shape), np.inf)
    d_hi = np.where(rim, 15.0 - rng.uniform(0, 0.9, side.shape), -np.inf)
    # some pixels whose span has the truth at its end, so that the best is the span's last
    # disparity and takes no parabola
    d_hi[::7] = np.where(rim[::7], 10.0, -np.inf)
    got = _search(left[:, x0:x1], right, x0, side, rim, d_lo, d_hi)
    want = _search_stacked(left[:, x0:x1], right, x0, side, rim, d_lo, d_hi)
    assert np.array_equal(got, want)
    inner = rim.copy()
    inner[::7] = False
    inner[:, :8] = inner[:, -8:] = False
    inner[:8] = inner[-8:] = False
    err = got[inner] - 12.3
    assert np.median(np.abs(err)) < 0.15
    assert np.mean(np.abs(got[inner] - np.round(got[inner])) > 0.1) > 0.5  # sub-pixel, not whole
    capped = np.zeros_like(rim)
    capped[::7] = rim[::7]
    assert np.all(got[capped] <= 12.0) and np.mean(got[capped] == 12.0) > 0.9


def test_the_search_of_an_empty_rim_is_empty():
    left = _dots((20, 30), seed=1)
    none = np.zeros((20, 30), bool)
    got = _search(left, left, 0, none, none, np.full((20, 30), np.inf), np.full((20, 30), -np.inf))
    assert got.shape == (20, 30) and not got.any()


def test_a_dark_item_beside_a_bright_plate_keeps_its_own_disparity_at_the_wall_side():
    # A dark, faintly dotted item (disparity 20) on a bright, strongly dotted plate
    # (disparity 12). The right camera sees the item's right wall, a flat dark band of 8 px
    # between the item's top and the plate. Normalised by the whole image's local statistics,
    # the item's rim and that band are both "much darker than around" and the rim matches the
    # plate's disparity; compared by each side's own statistics it keeps its own.
    H, W = 80, 200
    d_item, d_plate = 20.0, 12.0
    plate = _dots((H, W + 40), seed=3).astype(np.float64)
    item = 60.0 + 0.12 * (_dots((H, W + 40), seed=4).astype(np.float64) - 10.0)
    x_a, x_b = 70, 130  # the item's columns in the left image
    regions = np.zeros((H, W), int)
    regions[10:70, x_a:x_b] = 1
    left = plate[:, :W].copy()
    left[regions == 1] = item[:, :W][regions == 1]
    # right image: the plate moved by its disparity, the item by its own, the wall between
    right = np.asarray(_shifted(plate.astype(np.float32), d_plate), np.float64)[:, :W]
    item_r = np.asarray(_shifted(item.astype(np.float32), d_item), np.float64)[:, :W]
    rr = slice(10, 70)
    right[rr, x_a - int(d_item) : x_b - int(d_item)] = item_r[rr, x_a - int(d_item) : x_b - int(d_item)]
    right[rr, x_b - int(d_item) : x_b - int(d_plate)] = 30.0  # the wall, seen by the right camera only
    rng = np.random.default_rng(0)
    left = np.clip(left + rng.normal(0, 1.0, left.shape), 0, 255).astype(np.uint8)
    right = np.clip(right + rng.normal(0, 1.0, right.shape), 0, 255).astype(np.uint8)
    # the matcher's state: the plate disparity has spread over the item's last 6 columns
    disp = np.where(regions == 1, d_item, d_plate)
    disp[10:70, x_b - 6 : x_b] = d_plate
    disp[:, : int(d_item) + 4] = 0.0
    valid = disp > 0
    out, ok = refine_at_outlines(left, right, disp, valid, regions)
    rim = np.zeros((H, W), bool)
    rim[14:66, x_b - 4 : x_b] = True
    assert ok[rim].all()
    assert np.median(np.abs(out[rim] - d_item)) < 0.2
    assert np.mean(np.abs(out[rim] - d_item) > 1.0) < 0.05
