"""Ray mapping between the depth and rgb intrinsics, and area fractions of masks."""

from __future__ import annotations

import numpy as np
import pytest

from core.camera import Intrinsics
from core.errors import InvalidInput
from server.pipeline.align import area_fractions, depth_to_rgb, rgb_to_depth, share_outside_depth

from .analytic import DEPTH, RGB


def test_depth_pixel_ray_lands_where_rgb_projects_the_same_point():
    rng = np.random.default_rng(1)
    pts = np.column_stack([rng.uniform(-0.2, 0.2, 500), rng.uniform(-0.1, 0.1, 500), rng.uniform(0.2, 0.8, 500)])
    ud, vd = DEPTH.project(pts)
    ur, vr = RGB.project(pts)
    mu, mv = depth_to_rgb(DEPTH, RGB, ud, vd)
    # Both are the same affine map of x/z, y/z: equal to rounding error.
    np.testing.assert_allclose(mu, ur, atol=1e-9)
    np.testing.assert_allclose(mv, vr, atol=1e-9)
    bu, bv = rgb_to_depth(DEPTH, RGB, mu, mv)
    np.testing.assert_allclose(bu, ud, atol=1e-9)
    np.testing.assert_allclose(bv, vd, atol=1e-9)


def test_area_fraction_of_a_rectangle_is_exact():
    # In analytic.DEPTH, depth pixel (u, v) covers rgb columns [4u - 0.5, 4u + 3.5] and rows
    # [4v + 59.5, 4v + 63.5]. A mask of rgb columns 100..109 (edges 99.5 .. 109.5) covers
    # depth column 25 ([99.5, 103.5]) fully, 26 fully and 27 ([107.5, 111.5]) by 2/4.
    mask = np.zeros((RGB.height, RGB.width), bool)
    mask[200:202, 100:110] = True  # rows 199.5..201.5: 2 of depth row 35's 4 rows ([199.5, 203.5])
    f = area_fractions(mask, DEPTH, RGB)
    assert f[35, 25] == pytest.approx(0.5)
    assert f[35, 26] == pytest.approx(0.5)
    assert f[35, 27] == pytest.approx(0.25)
    assert f[35, 24] == 0.0 and f[34, 25] == 0.0
    # Total covered area is conserved: 20 rgb pixels = 20/16 depth pixels.
    assert f.sum() == pytest.approx(20 / 16)


def test_area_fraction_differs_from_a_naive_resize_when_aspect_ratios_differ():
    # A disc in the middle of the rgb image. The 16:9 depth band sees rows 60..420 only, so a
    # resize of the 4:3 mask to 160x90 squeezes it vertically and misplaces it.
    v, u = np.mgrid[0 : RGB.height, 0 : RGB.width]
    mask = (u - 320) ** 2 + (v - 300) ** 2 < 60**2
    f = area_fractions(mask, DEPTH, RGB)
    assert f.sum() * 16 == pytest.approx(mask.sum(), rel=1e-9)
    import cv2

    naive = cv2.resize(mask.astype(np.float32), (DEPTH.width, DEPTH.height), interpolation=cv2.INTER_AREA)
    # The resized mask's centroid row is off by several depth pixels.
    rows = np.arange(DEPTH.height)
    c_true = (f.sum(1) * rows).sum() / f.sum()
    c_naive = (naive.sum(1) * rows).sum() / naive.sum()
    assert abs(c_true - (300 - 61.5) / 4) < 0.05  # rgb row 300 = depth row (300 - 61.5) / 4
    assert abs(c_naive - c_true) > 3


def test_mask_outside_the_depth_band_is_reported():
    mask = np.zeros((RGB.height, RGB.width), bool)
    mask[0:40, 300:340] = True  # above rgb row 59.5: no depth pixel sees it
    assert share_outside_depth(mask, DEPTH, RGB) == 1.0
    assert area_fractions(mask, DEPTH, RGB).sum() == 0.0


def test_wrong_mask_shape_is_a_clear_error():
    with pytest.raises(InvalidInput, match="rgb resolution"):
        area_fractions(np.zeros((90, 160), bool), DEPTH, RGB)


def test_share_outside_depth_matches_mapping_every_pixel():
    rng = np.random.default_rng(0)
    for trial in range(200):
        width, height = int(rng.integers(20, 400)), int(rng.integers(20, 300))
        rgb = Intrinsics(
            fx=rng.uniform(100, 900),
            fy=rng.uniform(100, 900),
            cx=rng.uniform(0, width),
            cy=rng.uniform(0, height),
            width=width,
            height=height,
        )
        if trial % 2:  # half the rgb's scale: pixel edges meet the depth image's edges exactly
            depth = Intrinsics(
                fx=rgb.fx / 2,
                fy=rgb.fy / 2,
                cx=(rgb.cx - 0.5) / 2,
                cy=(rgb.cy - 0.5) / 2 - 7,
                width=width // 2,
                height=height // 3,
            )
        else:
            depth = Intrinsics(fx=200.0, fy=200.0, cx=rng.uniform(0, 160), cy=rng.uniform(0, 90), width=160, height=90)
        mask = rng.random((height, width)) < rng.uniform(0.05, 1.0)
        v, u = np.nonzero(mask)
        ud, vd = rgb_to_depth(depth, rgb, u.astype(np.float64), v.astype(np.float64))
        beside = (ud < -0.5) | (ud > depth.width - 0.5) | (vd < -0.5) | (vd > depth.height - 0.5)
        assert share_outside_depth(mask, depth, rgb) == beside.sum() / len(u)


def test_a_boolean_mask_gives_the_same_fractions_as_its_float_copy():
    # bool masks are summed in integers, float masks in float64: both are exact counts
    rng = np.random.default_rng(1)
    for _ in range(50):
        mask = np.zeros((RGB.height, RGB.width), bool)
        y, x = int(rng.integers(0, RGB.height)), int(rng.integers(0, RGB.width))
        mask[y : y + int(rng.integers(1, RGB.height)), x : x + int(rng.integers(1, RGB.width))] = True
        mask &= rng.random(mask.shape) < rng.uniform(0.3, 1.0)
        assert np.array_equal(area_fractions(mask, DEPTH, RGB), area_fractions(mask.astype(np.float64), DEPTH, RGB))
