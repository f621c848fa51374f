"""Rendering against analytic ground truth: planes at known distance, a
spherical cap's closed-form volume, and the depth/RGB intrinsics agreeing."""

from __future__ import annotations

import numpy as np
import pytest

from client_sim import materials as M
from client_sim.generate import arcore_band_intrinsics, capture_from_scene, make_capture
from client_sim.geometry import ClippedLevel, Disc, Moved, Scene
from client_sim.render import cast, look_pose
from client_sim.scene import SimScene, cap_primitive, spherical_cap_volume
from core.camera import Intrinsics

K640 = Intrinsics(fx=500.0, fy=500.0, cx=319.5, cy=239.5, width=640, height=480)


def plate_scene(plate_z: float, radius: float = 0.5, extra=()) -> SimScene:
    """A table (z = 0) and a wide flat plate surface at height plate_z."""
    prims = [Disc(obj=0, material=0, z=0.0), Disc(obj=100, material=1, z=plate_z, r_out=radius), *extra]
    scene = Scene(prims, [M.TABLE_MATERIALS[2], M.PLATE_MATERIALS[3]])
    # the surface is wider than any plate; these tests read its depth, not its declared size,
    # which only has to pass the metadata's plausibility check
    refs = [{"label": "plate", "obj": 100, "type": "plate", "diameter_mm": min(2e3 * radius, 600.0)}]
    return SimScene(scene, [], refs, plate_z, np.array([0.0, 0.0, plate_z]), radius)


def test_flat_plate_top_down_renders_to_exact_depth():
    # camera 0.373 m above a plate surface at 12 mm: every depth pixel is 0.373 m,
    # a whole number of mm, so even the 1 mm quantised ideal depth is exact
    sim = plate_scene(0.012)
    pose = look_pose(np.array([0.01, -0.02, 0.012]), 0.373, 0.0, 0.3, 0.1)
    cap = capture_from_scene(np.random.default_rng(0), sim, K640, pose, profile="ideal", band_top=37)
    depth = cap.to_inputs().depth_m
    assert depth.shape == (90, 160)
    np.testing.assert_array_equal(depth, np.float32(0.373))
    # and the noiseless float depth is exact to rounding (1e-12 m)
    np.testing.assert_allclose(cap.depth_truth_m, 0.373, rtol=0, atol=1e-12)


@pytest.mark.parametrize("tilt_deg", [10.0, 30.0])
def test_tilted_plane_depth_matches_ray_plane_intersection(tilt_deg):
    # Z of a plane seen by a tilted camera: Z(u, v) = (h_c) / (-(R r(u,v))_z) for
    # the camera ray r with z = 1; checked on the full-resolution render
    sim = plate_scene(0.01)
    pose = look_pose(np.array([0.0, 0.0, 0.01]), 0.35, np.deg2rad(tilt_deg), 1.0, -0.2)
    r = cast(sim.scene, K640, pose)
    rays_w = K640.rays() @ pose.R_wc.T
    expected = (pose.C[2] - 0.01) / -rays_w[..., 2]
    on_plate = r.obj == 100
    assert on_plate.mean() > 0.99
    np.testing.assert_allclose(r.z_m[on_plate], expected[on_plate], rtol=1e-12)


@pytest.mark.parametrize("tilt_deg", [0.0, 25.0])
def test_noiseless_depth_of_spherical_cap_integrates_to_closed_form_volume(tilt_deg):
    # Each pixel's ray passes through the (convex) cap over one interval [Z_top, Z_base];
    # the solid between them inside the pixel's pyramid is (Z_base^3 - Z_top^3) / (3 fx fy).
    a, h, z0 = 0.045, 0.03, 0.01
    cap = cap_primitive(0.0, 0.0, z0, a, h, obj=1, mat=1)
    sim = plate_scene(z0, extra=(cap,))
    K = Intrinsics(fx=1800.0, fy=1800.0, cx=599.5, cy=599.5, width=1200, height=1200)
    pose = look_pose(np.array([0.0, 0.0, z0]), 0.40, np.deg2rad(tilt_deg), 0.7, 0.0)
    r = cast(sim.scene, K, pose)
    rays_w = K.rays() @ pose.R_wc.T
    z_base = (pose.C[2] - z0) / -rays_w[..., 2]
    on = r.obj == 1
    vol = np.sum(z_base[on] ** 3 - r.z_m[on] ** 3) / (3 * K.fx * K.fy)
    truth = spherical_cap_volume(a, h)
    # ~150 px across the cap's radius: the boundary pixels' all-or-nothing
    # classification costs well under 0.3 % of the volume
    assert vol == pytest.approx(truth, rel=3e-3)


def test_depth_intrinsics_project_points_where_rgb_intrinsics_do():
    rng = np.random.default_rng(3)
    K = Intrinsics(fx=507.3, fy=506.9, cx=321.2, cy=236.4, width=640, height=480)
    for band_top in (0, 37, 120):
        Kd = arcore_band_intrinsics(K, band_top)
        P = np.column_stack([rng.uniform(-0.2, 0.2, 50), rng.uniform(-0.1, 0.1, 50), rng.uniform(0.25, 0.6, 50)])
        u, v = K.project(P)
        ud, vd = Kd.project(P)
        # depth pixel (ud, vd) covers rgb pixels 4ud..4ud+3 of the band, whose centre is 4ud + 1.5
        np.testing.assert_allclose(4 * ud + 1.5, u, atol=1e-9)
        np.testing.assert_allclose(4 * vd + 1.5 + band_top, v, atol=1e-9)


@pytest.mark.parametrize("sensor", ["arcore", "arkit", "realsense"])
def test_rendered_object_lands_on_the_same_place_in_rgb_and_depth(sensor):
    # a 4 cm tall box-like cap: its centroid in the noiseless depth (pixels nearer than
    # the plate) must map through the two intrinsics onto its centroid in the RGB mask
    z0 = 0.01
    cap = cap_primitive(0.03, -0.02, z0, 0.03, 0.04, obj=1, mat=1)
    sim = plate_scene(z0, extra=(cap,))
    pose = look_pose(np.array([0.0, 0.0, z0]), 0.35, np.deg2rad(12), 0.4, 0.05)
    c = capture_from_scene(np.random.default_rng(1), sim, K640, pose, profile="ideal", sensor=sensor, band_top=60)
    mask = c.instance_mask == 1
    vs, us = np.nonzero(mask)
    z = c.depth_truth_m
    Kd = c.depth_intrinsics
    rays_w = Kd.rays() @ pose.R_wc.T
    plane = (pose.C[2] - z0) / -rays_w[..., 2]
    obj = z < plane - 0.002
    vd, ud = np.nonzero(obj)
    # map depth-pixel centres to rgb pixels through the shared camera: unproject, project
    P = Kd.unproject(ud.astype(float), vd.astype(float), np.ones(ud.size))
    u_rgb, v_rgb = K640.project(P)
    # centroids agree to a fraction of a depth pixel (edge pixels are partly object)
    scale = K640.fx / Kd.fx
    assert abs(u_rgb.mean() - us.mean()) < 0.5 * scale
    assert abs(v_rgb.mean() - vs.mean()) < 0.5 * scale


def test_make_capture_is_deterministic_and_fast_enough_to_run():
    a = make_capture(np.random.default_rng(42), with_masks=True)
    b = make_capture(np.random.default_rng(42), with_masks=True)
    assert a.capture_id == b.capture_id
    for name in a.files:
        assert a.files[name][1] == b.files[name][1], name
    assert a.truth == b.truth


def test_moved_primitive_and_clipped_level():
    # a disc of radius 0.1 at z = 0, turned 90 degrees about x (its normal along -y) and moved to y = 1
    R = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    m = Moved(inner=Disc(obj=3, material=1, r_out=0.1), R=R, t=np.array([0.0, 1.0, 0.0]))
    o = np.zeros(3)
    d = np.array([[0.0, 1.0, 0.0], [0.0, 1.0, 0.2], [0.05, 2.0, 0.0]])  # the last at half speed: t halves
    np.testing.assert_allclose(m.intersect(o, d), [1.0, np.inf, 0.5])
    np.testing.assert_allclose(np.abs(m.normal(np.array([[0.0, 1.0, 0.0]]))), [[0.0, 1.0, 0.0]], atol=1e-12)
    assert m.obj == 3 and m.material == 1
    lo, hi = m.bounds()
    assert lo[1] == pytest.approx(1.0) and hi[2] == pytest.approx(0.1)
    # a level at z = -1 kept only where x > 0
    lev = ClippedLevel(z=-1.0, inside=lambda p: p[:, 0] > 0)
    t = lev.intersect(o, np.array([[0.5, 0.0, -1.0], [-0.5, 0.0, -1.0]]))
    np.testing.assert_allclose(t, [1.0, np.inf])
