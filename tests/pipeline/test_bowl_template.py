"""BowlTemplate against closed forms: a spherical cap, a frustum with a flat bottom, a cylinder."""

from __future__ import annotations

import math

import numpy as np
import pytest

from core.errors import InvalidInput
from server.pipeline.bowl_template import BowlTemplate


def cap_template(sphere_r: float, depth: float, n: int = 4000) -> BowlTemplate:
    th = np.linspace(0.0, math.acos((sphere_r - depth) / sphere_r), n)
    return BowlTemplate(sphere_r * np.sin(th), sphere_r - sphere_r * np.cos(th))


def cap_volume_ml(sphere_r: float, h: float) -> float:
    return math.pi * h * h * (3 * sphere_r - h) / 3 / 1000.0


def test_spherical_cap_volumes_and_levels():
    Rs, H = 80.0, 40.0
    t = cap_template(Rs, H)
    # a 4000-vertex polyline inside the sphere: the frustum sum falls short by O(1/n^2), ~1e-6
    assert t.capacity_ml == pytest.approx(cap_volume_ml(Rs, H), rel=1e-5)
    a = math.sqrt(H * (2 * Rs - H))
    assert t.diameter_mm == pytest.approx(2 * a, rel=1e-9) and t.depth_mm == pytest.approx(H)
    hs = np.array([1.0, 5.0, 17.3, 39.9])
    np.testing.assert_allclose(t.volume_ml(hs), [cap_volume_ml(Rs, h) for h in hs], rtol=1e-5)
    np.testing.assert_allclose(t.height_mm_for(t.volume_ml(hs)), hs, atol=1e-9)  # exact inverse per frustum
    np.testing.assert_allclose(t.radius_mm_at(hs), np.sqrt(hs * (2 * Rs - hs)), rtol=1e-5)
    assert t.flat_radius_mm == 0.0


def test_frustum_with_flat_bottom_is_exact():
    t = BowlTemplate([0.0, 30.0, 60.0], [0.0, 0.0, 50.0])
    assert t.capacity_ml == pytest.approx(math.pi * 50 * (30**2 + 30 * 60 + 60**2) / 3 / 1000, rel=1e-12)
    assert t.flat_radius_mm == 30.0
    h = np.array([0.0, 10.0, 25.0, 50.0])
    r = 30.0 + 30.0 * h / 50.0
    np.testing.assert_allclose(t.volume_ml(h), math.pi * h * (900 + 30 * r + r * r) / 3 / 1000, rtol=1e-12)
    np.testing.assert_allclose(t.height_mm_for(t.volume_ml(h)), h, atol=1e-9)
    np.testing.assert_allclose(t.wall_height_mm([0.0, 29.0, 45.0, 60.0, 61.0]), [0.0, 0.0, 25.0, 50.0, np.nan])
    # out-of-range volumes and heights are clipped to the bowl
    assert t.height_mm_for(-1.0) == 0.0 and t.height_mm_for(1e9) == pytest.approx(50.0)
    assert t.volume_ml(80.0) == pytest.approx(t.capacity_ml)


def test_levels_for_the_api_and_the_overlay():
    t = BowlTemplate([0.0, 30.0, 60.0], [0.0, 0.0, 50.0])
    lv = t.levels(step_mm=5.0)
    assert lv[0] == {"height_mm": 0.0, "volume_ml": 0.0} and lv[-1]["height_mm"] == 50.0
    assert lv[-1]["volume_ml"] == pytest.approx(t.capacity_ml, abs=1e-3)
    ml = t.volume_levels(50.0)
    assert [x["volume_ml"] for x in ml] == [50.0 * k for k in range(1, int(t.capacity_ml // 50) + 1)]
    for x in ml:
        assert t.volume_ml(x["height_mm"]) == pytest.approx(x["volume_ml"], rel=1e-9)
    prof = t.profile_json()
    assert prof[0] == {"radius_mm": 0.0, "height_mm": 0.0} and prof[-1] == {"radius_mm": 60.0, "height_mm": 50.0}
    assert BowlTemplate.from_profile_json(prof).capacity_ml == pytest.approx(t.capacity_ml)


def test_rays_meet_a_cylinder_and_a_sphere_where_closed_forms_say():
    cyl = BowlTemplate([0.0, 40.0, 40.0], [0.0, 0.0, 30.0])
    # from 50 mm above the bottom on the axis, down at 45 degrees: meets the wall r = 40 at z = 10
    t = cyl.intersect_rays(np.array([[0.0, 0.0, 50.0]]), np.array([[1.0, 0.0, -1.0]]))
    assert t[0] == pytest.approx(40.0, abs=1e-6)
    # straight down inside the rim: the floor; outside the rim: no interior hit
    t = cyl.intersect_rays(np.array([[10.0, 5.0, 50.0], [45.0, 0.0, 50.0]]), np.array([[0.0, 0.0, -1.0]] * 2))
    assert t[0] == pytest.approx(50.0, abs=1e-6) and np.isnan(t[1])
    Rs, H = 80.0, 40.0
    cap = cap_template(Rs, H)
    rng = np.random.default_rng(0)
    o = np.column_stack([rng.uniform(-20, 20, 50), rng.uniform(-20, 20, 50), np.full(50, 300.0)])
    d = np.column_stack([rng.uniform(-0.15, 0.15, 50), rng.uniform(-0.15, 0.15, 50), -np.ones(50)])
    t = cap.intersect_rays(o, d)
    # the sphere's centre is at height Rs above the bottom: the far root of |o + t d - c| = Rs
    c = np.array([0.0, 0.0, Rs])
    A, B, C = np.sum(d * d, 1), 2 * np.sum(d * (o - c), 1), np.sum((o - c) ** 2, 1) - Rs * Rs
    t_true = (-B + np.sqrt(B * B - 4 * A * C)) / (2 * A)
    ok = np.isfinite(t)
    assert ok.sum() > 40
    # the 4000-vertex polyline sits within ~1e-4 mm of the sphere
    np.testing.assert_allclose(t[ok], t_true[ok], atol=1e-3)


@pytest.mark.parametrize(
    "r, z, what",
    [
        ([5.0, 30.0], [0.0, 10.0], "bottom centre"),
        ([0.0, 30.0, 20.0], [0.0, 10.0, 20.0], "radius decreases"),
        ([0.0, 30.0, 40.0], [0.0, 20.0, 10.0], "height decreases"),
        ([0.0, np.nan], [0.0, 10.0], "finite"),
        ([0.0], [0.0], "at least two"),
        ([0.0, 0.0], [0.0, 10.0], "positive rim radius"),
    ],
)
def test_bad_profiles_are_refused(r, z, what):
    with pytest.raises(InvalidInput, match=what):
        BowlTemplate(r, z)


@pytest.mark.parametrize("tilt_deg, level", [(0.0, 20.0), (12.0, 20.0), (20.0, 12.0)])
def test_volume_under_a_tilted_level_in_a_spherical_cap(tilt_deg, level):
    """A sphere cut by any plane is a spherical cap: the liquid in a tilted hemispherical-ish bowl
    (while the plane stays below the rim) has a closed form whatever the tilt."""
    Rs, H = 80.0, 40.0
    t = cap_template(Rs, H)
    a = math.radians(tilt_deg)
    n = np.array([math.sin(a) * math.cos(0.7), math.sin(a) * math.sin(0.7), math.cos(a)])
    c = float(n @ np.array([0.0, 0.0, level]))  # through the axis at height `level`
    d = abs(float(n @ np.array([0.0, 0.0, Rs])) - c)  # the sphere's centre from the plane
    # the plane stays below the rim: its highest point over the rim's disc
    assert level + t.rim_radius_mm * math.tan(a) < H
    # polyline inside the sphere (1e-6) and 2000 radii (trapezoid, ~1e-6): 1e-5
    assert t.volume_below_plane_ml(n, c) == pytest.approx(cap_volume_ml(Rs, Rs - d), rel=1e-5)


def test_volume_under_a_tilted_level_in_a_frustum_against_a_fine_grid():
    t = BowlTemplate([0.0, 30.0, 65.0], [0.0, 0.0, 50.0])
    a = math.radians(15.0)
    n = np.array([0.0, math.sin(a), math.cos(a)])
    c = 22.0 * n[2]
    # reference: the same columns summed on a 0.1 mm Cartesian grid (midpoint rule)
    g = np.arange(-65.0 + 0.05, 65.0, 0.1)
    X, Y = np.meshgrid(g, g)
    r = np.hypot(X, Y)
    w = np.where(r <= 30.0, 0.0, (r - 30.0) * 50.0 / 35.0)
    top = np.minimum((c - n[1] * Y) / n[2], 50.0)
    ref = float(np.sum(np.where(r <= 65.0, np.clip(top - w, 0.0, None), 0.0)) * 0.01 / 1000.0)
    # the grid's ragged edge at the rim holds no liquid (the plane is below it there): ~1e-4
    assert t.volume_below_plane_ml(n, c) == pytest.approx(ref, rel=2e-4)
    # upright, it is the exact frustum sum
    assert t.volume_below_plane_ml([0, 0, 1], 22.0) == pytest.approx(float(t.volume_ml(22.0)), rel=1e-5)
    # past the rim the liquid spills: never more than the capacity
    assert t.volume_below_plane_ml(n, 80.0) == pytest.approx(t.capacity_ml, rel=1e-5)


def test_level_curve_lies_on_the_plane_and_the_wall():
    t = BowlTemplate([0.0, 30.0, 65.0], [0.0, 0.0, 50.0])
    a = math.radians(18.0)
    n = np.array([math.sin(a), 0.0, math.cos(a)])
    c = 25.0 * n[2]
    p = t.level_curve_mm(n, c, 90)
    np.testing.assert_allclose(p @ n, c, atol=1e-9)
    np.testing.assert_allclose(np.hypot(p[:, 0], p[:, 1]), t.radius_mm_at(p[:, 2]), atol=1e-9)
    flat = t.level_curve_mm([0, 0, 1], 25.0, 36)  # upright: the level's circle
    np.testing.assert_allclose(flat[:, 2], 25.0, atol=1e-9)
    np.testing.assert_allclose(np.hypot(flat[:, 0], flat[:, 1]), t.radius_mm_at(25.0), atol=1e-9)


def test_the_tilted_level_that_holds_a_volume():
    t = BowlTemplate([0.0, 30.0, 65.0], [0.0, 0.0, 50.0])
    a = math.radians(15.0)
    n = np.array([math.sin(a), 0.0, math.cos(a)])
    c = t.plane_offset_for_volume(n, 150.0)
    # bisection to 1e-12 of the bracket; the volume inside it is summed on 500 radii (1e-5)
    assert t.volume_below_plane_ml(n, c) == pytest.approx(150.0, rel=1e-4)
    # brimful at this tilt the plane touches the rim's low side: more than that spills
    assert t.plane_offset_for_volume(n, 0.99 * t.capacity_ml) is None
