"""Robust plane fit against known planes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from core.errors import DegenerateGeometry
from server.pipeline.support import fit_plane


def _plane_points(rng, n, normal, d, noise_m):
    normal = np.asarray(normal, float) / np.linalg.norm(normal)
    a = np.cross(normal, [1.0, 0, 0]) if abs(normal[0]) < 0.9 else np.cross(normal, [0, 1.0, 0])
    a /= np.linalg.norm(a)
    b = np.cross(normal, a)
    s, t = rng.uniform(-0.15, 0.15, (2, n))
    p = -d * normal + s[:, None] * a + t[:, None] * b
    return p + noise_m * rng.standard_normal(n)[:, None] * normal


def test_plane_recovered_with_outliers():
    rng = np.random.default_rng(2)
    n_true = np.array([0.0, -0.5, -0.866])  # camera 30 degrees from straight down, plane below-ahead
    d_true = 0.4
    pts = _plane_points(rng, 3000, n_true, d_true, 0.001)
    out = rng.uniform([-0.2, -0.2, 0.2], [0.2, 0.2, 0.6], (1000, 3))  # 25 % clutter
    pl = fit_plane(np.vstack([pts, out]), threshold_m=0.004, rng=rng)
    # 3000 inliers with 1 mm noise over 0.3 m: the normal is known to ~1e-4 rad, the offset to
    # ~0.02 mm; 1e-3 and 0.2 mm leave room for the clutter that falls within the threshold.
    assert np.degrees(np.arccos(np.clip(pl.normal @ (n_true / np.linalg.norm(n_true)), -1, 1))) < 0.06
    assert pl.offset_m == pytest.approx(d_true, abs=2e-4)
    assert pl.rmse_m == pytest.approx(0.001, rel=0.2)  # inlier RMS ~ the noise sigma
    # Heights are positive towards the camera: the origin is 0.4 m above the plane.
    assert pl.height(np.zeros(3)) == pytest.approx(0.4, abs=2e-4)


def test_gravity_prior_rejects_a_bigger_wall():
    rng = np.random.default_rng(3)
    floor = _plane_points(rng, 800, [0, -1, 0], 0.3, 0.001)  # camera looks along the floor
    wall = _plane_points(rng, 2000, [0, 0, -1], 0.8, 0.001)  # a wall ahead, more points
    assert abs(fit_plane(np.vstack([floor, wall]), rng=rng).normal[2]) > 0.99  # no prior: the wall
    pl = fit_plane(np.vstack([floor, wall]), gravity=(0.0, 9.81, 0.0), rng=rng)
    assert pl.normal @ np.array([0, -1.0, 0]) > 0.999
    assert pl.offset_m == pytest.approx(0.3, abs=5e-4)


def test_too_few_or_collinear_points_raise():
    with pytest.raises(DegenerateGeometry, match="support"):
        fit_plane(np.zeros((5, 3)))
    line = np.column_stack([np.linspace(-0.1, 0.1, 100), np.zeros(100), np.full(100, 0.4)])
    with pytest.raises(DegenerateGeometry):
        fit_plane(line)


def test_circle_fit_on_a_partial_noisy_arc_with_outliers():
    from server.pipeline.plate_rim import fit_circle

    rng = np.random.default_rng(5)
    # A third of a 130 mm circle (as when the image edge cuts a plate), 0.3 mm radial noise,
    # and 10 % of the points 5-15 mm off (a shadow, a glaze border).
    th = rng.uniform(0.2, 0.2 + 2 * np.pi / 3, 400)
    rad = 0.130 + 0.0003 * rng.standard_normal(400)
    bad = rng.random(400) < 0.1
    rad[bad] += rng.uniform(0.005, 0.015, bad.sum())
    pts = np.column_stack([0.01 + rad * np.cos(th), -0.02 + rad * np.sin(th)])
    cen, r, inl = fit_circle(pts)
    # 360 good points at 0.3 mm over a 120-degree arc: the radius is known to ~0.05 mm; the
    # algebraic fit alone would be pulled outwards by the outliers by about a millimetre.
    assert r == pytest.approx(0.130, abs=2e-4)
    assert np.allclose(cen, [0.01, -0.02], atol=3e-4)
    assert inl[bad].mean() < 0.1  # the off-circle points are trimmed


@pytest.mark.parametrize("seed", range(4))
def test_the_table_beside_a_bowl_is_found_on_a_real_capture(seed):
    # Nutrition5k dish_1568056217 (CC BY 4.0): a steel bowl seen from 36 cm fills most of the
    # view; its sloped wall holds more depth pixels (19 %) than the table (15 %), but the table
    # is the flatter, lower-cost surface. Whatever the generator, the fit must find the table:
    # normal along the optical axis (the camera looks straight down) at the table's 409 mm.
    import cv2

    from core.camera import Intrinsics

    path = Path(__file__).resolve().parents[3] / "shared" / "data" / "nutrition5k-samples" / "dish_1568056217"
    depth = cv2.imread(str(path / "depth_raw.png"), cv2.IMREAD_UNCHANGED).astype(np.float64) * 1e-4
    K = Intrinsics(fx=615.0, fy=615.0, cx=320.0, cy=240.0, width=640, height=480)
    points = (K.rays() * depth[..., None])[depth > 0]
    plane = fit_plane(points, threshold_m=0.004, rng=np.random.default_rng(seed))
    assert abs(plane.normal[2]) > 0.999  # within 2.6 degrees of the optical axis
    assert plane.offset_m == pytest.approx(0.409, abs=0.003)


def test_distinct_candidates_are_the_first_of_each_cell():
    """_distinct's one-integer cells pick the same candidates as a row-wise unique would."""
    from server.pipeline.support import _distinct

    rng = np.random.default_rng(3)
    for _ in range(50):
        n = int(rng.integers(1, 400))
        normals = rng.normal(size=(n, 3))
        normals /= np.linalg.norm(normals, axis=1, keepdims=True)
        offsets = rng.uniform(0.0, 1.5, n)
        order = rng.permutation(n)
        thr = float(rng.choice([1e-6, 0.001, 0.004]))
        cells = np.column_stack([np.rint(normals[order, :2] / 0.05), np.rint(offsets[order] / thr)]).astype(np.int64)
        _, first = np.unique(cells, axis=0, return_index=True)
        np.testing.assert_array_equal(_distinct(normals, offsets, order, thr, 8), order[np.sort(first)[:8]])


def test_clipped_sd_stops_at_its_fixed_point_with_the_same_answer():
    from core.robust import mad_sigma
    from server.pipeline.support import clipped_sd

    rng = np.random.default_rng(5)
    r = np.concatenate([rng.normal(0, 0.0007, 3000), rng.normal(0.012, 0.001, 800)])
    band, sd = 0.003, 0.0
    for _ in range(6):  # every round, as before the early stop
        inside = r[np.abs(r) < band]
        sd = mad_sigma(inside)
        band = max(3.0 * sd, 0.003)
    assert clipped_sd(r, 0.003) == sd


def test_plane_from_points_column_by_column_is_the_plain_fit_to_the_bit():
    """_plane_from_points centres and scales column by column; the row-wise numpy it replaces
    (p.mean(axis=0), p - c, (q * q).sum(axis=1)) must give the same normal and offset bits."""
    from server.pipeline.support import _plane_from_points

    def plain(p):
        c = p.mean(axis=0)
        q = p - c
        q = q / float(np.sqrt((q * q).sum(axis=1).mean()))
        n = np.linalg.eigh(q.T @ q)[1][:, 0]
        return n, float(-n @ c)

    rng = np.random.default_rng(11)
    for i in range(200):
        m = int(rng.integers(30, 20000)) if i % 4 == 0 else int(rng.integers(30, 2000))
        normal = rng.normal(size=3)
        p = _plane_points(rng, m, normal, float(rng.uniform(0.2, 1.0)), float(rng.choice([1e-4, 1e-3, 1e-2])))
        if i % 3 == 0:
            p = np.vstack([p, rng.uniform(-0.3, 0.3, (m // 4, 3))])  # clutter off the plane
        n, d = _plane_from_points(p)
        n_plain, d_plain = plain(p)
        np.testing.assert_array_equal(n, n_plain)
        assert d == d_plain


def test_refine_with_shared_rounds_is_the_plain_refinement_to_the_bit():
    """_refine reuses the rounds of earlier candidates on the same points: each candidate's
    answer must be the one the plain loop gives it alone."""
    from server.pipeline.support import _orient, _plane_from_points, _refine

    def plain(p, n, d, threshold_m):
        thr = threshold_m
        inl = np.abs(p @ n + d) < thr
        for _ in range(4):
            if inl.sum() < 30:
                break
            n, d = _orient(*_plane_from_points(p[inl]))
            r = p @ n + d
            thr = float(np.clip(3.0 * 1.4826 * np.median(np.abs(r[inl])), 0.3 * threshold_m, threshold_m))
            previous, inl = inl, np.abs(r) < thr
            if np.array_equal(inl, previous):
                break
        return n, float(d), inl

    rng = np.random.default_rng(13)
    for _ in range(30):
        m = int(rng.integers(100, 1500))
        plate = _plane_points(rng, m, [0.0, -0.5, -0.866], 0.4, 0.001)
        table = _plane_points(rng, m // 2, [0.0, -0.5, -0.866], 0.415, 0.001)  # 15 mm below
        p = np.vstack([plate, table, rng.uniform(-0.2, 0.4, (m // 5, 3))])
        rounds = {}
        for _ in range(4):  # nearby candidates, which often settle on the same inliers
            n = np.array([0.0, -0.5, -0.866]) + rng.normal(0, 0.01, 3)
            n /= np.linalg.norm(n)
            d = float(rng.choice([0.4, 0.415]) + rng.normal(0, 0.002))
            thr = float(rng.choice([0.002, 0.004]))
            got = _refine(p, n, d, 0.004, rounds)
            expected = plain(p, n, d, 0.004)
            np.testing.assert_array_equal(got[0], expected[0])
            assert got[1] == expected[1]
            np.testing.assert_array_equal(got[2], expected[2])
            np.testing.assert_array_equal(_refine(p, n, d, thr)[2], plain(p, n, d, thr)[2])


def test_dilate_and_points_are_scipys_and_numpys():
    """fit_support's OpenCV dilation and per-coordinate product give the same pixels and bits;
    a gap of 0 pixels is no gap (SciPy's iterations=0 would dilate until nothing changes)."""
    from scipy import ndimage

    from server.pipeline.support import _points, dilate_px

    rng = np.random.default_rng(17)
    for i in range(40):
        h, w = (int(v) for v in rng.integers(1, 40, 2))
        mask = rng.random((h, w)) < rng.choice([0.01, 0.1, 0.5])  # blobs reaching the image's edges
        for px in (1, 2, 3):
            np.testing.assert_array_equal(dilate_px(mask, px), ndimage.binary_dilation(mask, iterations=px))
        np.testing.assert_array_equal(dilate_px(mask, 0), mask)
        assert not dilate_px(np.zeros((h, w), bool), 2).any()
        rays = np.stack([rng.normal(size=(h, w)), rng.normal(size=(h, w)), np.ones((h, w))], axis=-1)
        depth = rng.uniform(0.0, 1.0, (h, w)).astype(np.float32 if i % 2 else np.float64)
        points = _points(rays, depth)
        np.testing.assert_array_equal(points, rays * depth[..., None])
        assert points.dtype == np.float64


def test_candidates_are_the_plain_cross_products_to_the_bit():
    """_candidates writes np.cross and np.linalg.norm out by coordinate: the same planes."""
    from server.pipeline.support import _candidates

    def plain(p, n, rng, up, cos_max):
        idx = rng.integers(0, len(p), size=(n, 3))
        a, b, c = p[idx[:, 0]], p[idx[:, 1]], p[idx[:, 2]]
        normals = np.cross(b - a, c - a)
        norms = np.linalg.norm(normals, axis=1)
        ok = norms > 1e-12
        normals = normals[ok] / norms[ok, None]
        offsets = -np.einsum("ij,ij->i", normals, a[ok])
        flip = offsets < 0
        normals[flip], offsets[flip] = -normals[flip], -offsets[flip]
        agree = normals @ up >= cos_max
        return normals[agree], offsets[agree]

    rng = np.random.default_rng(19)
    up = np.array([0.0, -0.5, -0.866])
    for seed in range(30):
        m = int(rng.integers(3, 3000))
        p = np.vstack([_plane_points(rng, m, up, 0.4, 0.002), rng.uniform(-0.3, 0.5, (m // 3, 3))])
        p[: m // 10] = p[0]  # repeated points: degenerate triples are dropped
        got = _candidates(p, 300, np.random.default_rng(seed), up, np.cos(np.radians(25.0)))
        expected = plain(p, 300, np.random.default_rng(seed), up, np.cos(np.radians(25.0)))
        np.testing.assert_array_equal(got[0], expected[0])
        np.testing.assert_array_equal(got[1], expected[1])
