"""Fill level and volume against an analytic bowl (a frustum: closed-form volume at any level):
the rim's pose from its ellipse, clicked points, the food area ratio, and RGB-D captures."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from client_sim.bowls import bowl_capture
from client_sim.scene import Bowl
from core.camera import Intrinsics
from core.errors import InvalidInput
from server.pipeline.bowl_fill import (
    FillInputs,
    fill_from_area_ratio,
    fill_from_clicks,
    measure_fill,
    pose_from_rim_points,
)
from server.pipeline.bowl_pose import BowlPose, circle_polygon, circle_poses, conic_of_points
from server.pipeline.bowl_template import BowlTemplate

K = Intrinsics(fx=500.0, fy=500.0, cx=320.0, cy=240.0, width=640, height=480)
# flat bottom r = 30 mm, wall to r = 65 mm at 50 mm
T = BowlTemplate([0.0, 30.0, 65.0], [0.0, 0.0, 50.0])


def frustum_ml(h: float) -> float:
    r = 30.0 + 35.0 * h / 50.0
    return math.pi * h * (30.0**2 + 30.0 * r + r * r) / 3 / 1000


def camera_pose(tilt_deg: float):
    """A bowl 350 mm in front of the camera, its axis tilted towards the camera's -y."""
    t = math.radians(tilt_deg)
    axis = np.array([0.0, -math.sin(t), -math.cos(t)])  # up the bowl, towards the camera
    bottom = np.array([10.0, -5.0, 0.0]) + 400.0 * np.array([0.0, 0.0, 1.0])
    return bottom, axis


def test_both_circles_of_an_ellipse_and_the_one_gravity_picks():
    bottom, axis = camera_pose(20.0)
    rim_c = bottom + T.depth_mm * axis
    poly = circle_polygon(K, rim_c, axis, T.rim_radius_mm, 16)
    sols = circle_poses(conic_of_points(poly), K, T.rim_radius_mm)
    # one of the two is the true circle (OpenCV fits the ellipse in float32: 1e-3 mm at 400 mm)
    err = min(np.linalg.norm(c - rim_c) + np.linalg.norm(n - axis) for c, n in sols)
    assert err < 1e-3
    gravity = -9.81 * axis  # the bowl stands upright
    pose, rms = pose_from_rim_points(T, K, poly, gravity)
    np.testing.assert_allclose(pose.bottom_mm, bottom, atol=1e-3)
    np.testing.assert_allclose(pose.axis, axis, atol=1e-6)
    assert rms < 1e-3


@pytest.mark.parametrize("tilt, level", [(0.0, 12.0), (15.0, 30.0), (25.0, 45.0)])
def test_clicked_points_give_the_level_of_an_analytic_bowl(tilt, level):
    bottom, axis = camera_pose(tilt)
    rim = circle_polygon(K, bottom + T.depth_mm * axis, axis, T.rim_radius_mm, 8)
    r_h = 30.0 + 35.0 * level / 50.0
    lev = circle_polygon(K, bottom + level * axis, axis, r_h, 8)
    res = fill_from_clicks(FillInputs(T, K, rim_points=rim, level_points=lev, gravity=-9.81 * axis, kind="liquid"))
    # exact clicks: the least squares lands on the truth up to its tolerances
    assert res.level_mm == pytest.approx(level, abs=0.01)
    assert res.fill_volume_ml == pytest.approx(frustum_ml(level), rel=1e-3)
    assert res.fullness == pytest.approx(frustum_ml(level) / T.capacity_ml, rel=1e-3)
    assert res.method == "clicked" and res.heap_ml == 0.0


def test_click_noise_shows_in_the_sd():
    rng = np.random.default_rng(0)
    bottom, axis = camera_pose(15.0)
    level = 25.0
    errs, sds = [], []
    for _ in range(30):
        rim = circle_polygon(K, bottom + T.depth_mm * axis, axis, T.rim_radius_mm, 8) + rng.normal(0, 1.5, (8, 2))
        lev = circle_polygon(K, bottom + level * axis, axis, 30.0 + 35.0 * level / 50.0, 8) + rng.normal(0, 1.5, (8, 2))
        res = fill_from_clicks(FillInputs(T, K, rim_points=rim, level_points=lev, gravity=-9.81 * axis))
        errs.append(res.fill_volume_ml - frustum_ml(level))
        sds.append(res.fill_volume_ml_sd)
    z = np.abs(np.array(errs)) / np.array(sds)
    # 30 draws: if the sd is right, ~68 % lie within one sd; 40-95 % allows for the sampling
    # error of the share and the sd's own scatter (it is estimated from 16 points)
    assert 0.40 <= np.mean(z < 1.0) <= 0.95


def test_food_area_ratio_reads_a_liquid_from_its_mask():
    bottom, axis = camera_pose(10.0)
    level = 30.0
    rim = circle_polygon(K, bottom + T.depth_mm * axis, axis, T.rim_radius_mm, 12)
    # the liquid's visible disc: its circle's image within the rim's image
    disc = np.zeros((K.height, K.width), np.uint8)
    poly = circle_polygon(K, bottom + level * axis, axis, 30.0 + 35.0 * level / 50.0, 360)
    cv2.fillPoly(disc, [np.rint(poly).astype(np.int32)], 1)
    res = fill_from_area_ratio(FillInputs(T, K, rim_points=rim, food_mask=disc.astype(bool), gravity=-9.81 * axis))
    # the paper's straight line through a curve: a few per cent off is its own approximation
    assert res.fill_volume_ml == pytest.approx(frustum_ml(level), rel=0.10)
    assert res.method == "area_ratio" and 0.0 < res.diagnostics["food_area_ratio"] < 1.0


def test_nothing_to_measure_is_refused():
    with pytest.raises(InvalidInput, match="rim_points"):
        measure_fill(FillInputs(T, K))
    with pytest.raises(InvalidInput, match="at least 5"):
        fill_from_clicks(FillInputs(T, K, rim_points=np.zeros((3, 2)), level_points=np.zeros((6, 2))))


def _frustum_bowl() -> Bowl:
    return Bowl(np.array([[0.0, 0.0], [0.030, 0.0], [0.065, 0.050]]), 0.008, 0.005)


def _rgbd_inputs(bc, kind: str = "liquid") -> FillInputs:
    """A simulated capture of the frustum bowl T with its depth, as the server gives it."""
    cap = bc.capture
    ci = cap.to_inputs()
    return FillInputs(
        T,
        cap.rgb_intrinsics,
        rgb=cap.rgb,
        depth_m=ci.depth_m,
        depth_intrinsics=cap.depth_intrinsics,
        confidence=ci.confidence,
        gravity=tuple(cap.metadata.gravity),
        food_mask=bc.food_mask,
        kind=kind,
    )


@pytest.mark.parametrize("seed, food, share, tilt", [(1, "soup", 0.5, 10.0), (5, "tea", 0.3, 22.0)])
def test_rgbd_capture_of_a_liquid(seed, food, share, tilt):
    """Typical captures; how often a rim with little contrast misleads the fit is bench.bowls'."""
    bc = bowl_capture(np.random.default_rng(seed), _frustum_bowl(), food, share, tilt)
    res = measure_fill(_rgbd_inputs(bc))
    truth = frustum_ml(share * 50.0)
    assert bc.truth["fill_volume_ml"] == pytest.approx(truth, rel=1e-9)
    # the target (3 %) on one capture; the bench measures the median over many
    assert res.method == "depth" and res.fill_volume_ml == pytest.approx(truth, rel=0.03)
    assert res.depth_scale == pytest.approx(bc.capture.truth["scene"]["depth_scale_factor"], abs=0.01)


def test_rgbd_capture_of_a_heap_counts_its_dome():
    bc = bowl_capture(np.random.default_rng(3), _frustum_bowl(), "oatmeal", 0.35, 12.0)
    res = measure_fill(_rgbd_inputs(bc, "solid"))
    level_only = frustum_ml(0.35 * 50.0)
    assert bc.truth["heap_ml"] > 0.2 * level_only  # a real dome
    # the dome is integrated from 160x90 depth: 8 % covers its noise and the hidden back side,
    # and a method that left the dome out would miss by over 20 %
    assert res.fill_volume_ml == pytest.approx(bc.truth["fill_volume_ml"], rel=0.08)
    assert res.heap_ml > 0.5 * bc.truth["heap_ml"]


def held_pose(tilt_deg: float, hand_deg: float):
    """A bowl 400 mm in front of the camera, its axis ``tilt_deg`` from the line of sight, and
    gravity's up ``hand_deg`` from the axis, towards the camera's x (the bowl held tilted)."""
    bottom, axis = camera_pose(tilt_deg)
    e = np.array([1.0, 0.0, 0.0]) - axis[0] * axis
    e /= np.linalg.norm(e)
    h = math.radians(hand_deg)
    return bottom, axis, math.cos(h) * axis + math.sin(h) * e


@pytest.mark.parametrize("tilt, hand, level", [(10.0, 12.0, 25.0), (20.0, 18.0, 30.0)])
def test_clicked_points_on_a_held_bowl(tilt, hand, level):
    """Exact clicks on a frustum held tilted: the rim's circle, and the curve where the level
    (normal to gravity) meets the wall. The table's model cannot fit them; the held one does."""
    bottom, axis, up = held_pose(tilt, hand)
    pose = BowlPose(bottom, axis)
    n_b = pose.basis().T @ up
    c = level * n_b[2]
    rim = circle_polygon(K, bottom + T.depth_mm * axis, axis, T.rim_radius_mm, 10)
    curve = pose.to_camera(T.level_curve_mm(n_b, c, 10))
    u, v = K.project(curve)
    lev = np.column_stack([u, v])
    res = fill_from_clicks(FillInputs(T, K, rim_points=rim, level_points=lev, gravity=-9.81 * up, kind="liquid"))
    truth = T.volume_below_plane_ml(n_b, c)
    assert res.diagnostics["model"] == "held"
    # exact clicks, but the level curve is a 180-point polyline: its chords are 0.1 px off
    assert res.fill_volume_ml == pytest.approx(truth, rel=5e-3)
    assert res.level_mm == pytest.approx(level, abs=0.3)
    assert np.degrees(np.arccos(np.clip(res.pose.axis @ axis, -1.0, 1.0))) < 0.2


def test_a_simulated_held_capture_end_to_end():
    """client_sim's hand-held bowl (axis 15 degrees from gravity, level liquid, accelerometer
    noise) through measure_fill without depth, clicks without noise."""
    bc = bowl_capture(
        np.random.default_rng(2), _frustum_bowl(), "soup", 0.45, 12.0, click_noise_px=0.0, hand_tilt_deg=15.0
    )
    cap = bc.capture
    res = measure_fill(
        FillInputs(
            T,
            cap.rgb_intrinsics,
            rgb=cap.rgb,
            gravity=tuple(cap.metadata.gravity),
            rim_points=bc.rim_points,
            level_points=bc.level_points,
            kind="liquid",
        )
    )
    assert res.diagnostics["model"] == "held"
    # noiseless clicks: left are gravity's noise (0.2 degrees tilts the level ~0.2 mm across the
    # bowl) and the rim edges' sub-pixel bias: 2 %
    assert res.fill_volume_ml == pytest.approx(bc.truth["fill_volume_ml"], rel=0.02)


@pytest.mark.parametrize("seed, hand", [(2, 15.0), (4, 8.0)])
def test_a_simulated_held_rgbd_capture(seed, hand):
    """A held bowl with ARCore-like depth: recognised as held (the table lies far below it),
    placed by its rim in the rgb, the level normal to gravity from its curve against the wall."""
    bc = bowl_capture(np.random.default_rng(seed), _frustum_bowl(), "soup", 0.45, 12.0, hand_tilt_deg=hand)
    res = measure_fill(_rgbd_inputs(bc))
    assert res.method == "depth" and res.diagnostics["model"] == "held"
    # the target (3 %) on one capture; how often the rim or the curve is missed is the bench's
    assert res.fill_volume_ml == pytest.approx(bc.truth["fill_volume_ml"], rel=0.03)
    assert res.diagnostics["axis_from_gravity_deg"] == pytest.approx(hand, abs=1.0)
