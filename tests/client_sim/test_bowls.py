"""client_sim.bowls against its geometry: Table 1's figures, the tape's marker geodesics, ruler
photos and filled-bowl captures."""

from __future__ import annotations

import numpy as np
import pytest

from client_sim.bowls import TABLE1, Meridian, bowl_capture, marker_positions, ruler_photo, table1_bowl, tape_points
from client_sim.scene import M3_PER_ML, Bowl
from server.pipeline.bowl_template import BowlTemplate


@pytest.mark.parametrize("index", range(1, 10))
def test_table1_bowls_have_exactly_the_papers_figures(index):
    name, d_mm, h_mm, cap_ml, _ = TABLE1[index - 1]
    b = table1_bowl(index)
    assert 2e3 * b.rim_radius == pytest.approx(d_mm, abs=1e-9)
    assert 1e3 * b.depth == pytest.approx(h_mm, abs=1e-9)
    assert b.capacity_m3 / M3_PER_ML == pytest.approx(cap_ml, rel=1e-9)
    # a smooth wall: it leaves the flat bottom level and its slope never jumps by more than a few degrees
    wall = b.profile[1:]
    ang = np.degrees(np.arctan2(np.diff(wall[:, 1]), np.diff(wall[:, 0])))
    assert ang[0] < 20.0 and np.max(np.abs(np.diff(ang))) < 12.0


def test_tape_edges_on_a_flat_bottom_and_on_a_cylinder():
    # flat bottom r = 40 mm, then a vertical wall to 30 mm
    b = Bowl(np.array([[0.0, 0.0], [0.040, 0.0], [0.040, 0.030]]), 0.008, 0.005)
    d = 0.0095
    c, plus, minus = tape_points(b, np.array([-0.010, 0.0, 0.020]), d)
    # on the plane the marker line is straight across the tape: (x, +-d)
    np.testing.assert_allclose(plus[:, :2], np.column_stack([c[:, 0], np.full(3, d)]), atol=1e-12)
    np.testing.assert_allclose(minus[:, 1], -d, atol=1e-12)
    # on the vertical wall it runs round the cylinder at the same height: azimuth d / R
    s = 0.040 + 0.015
    c, plus, _ = tape_points(b, np.array([s]), d)
    assert plus[0, 2] == pytest.approx(c[0, 2], abs=1e-12)
    assert np.arctan2(plus[0, 1], plus[0, 0]) == pytest.approx(d / 0.040, rel=1e-9)
    assert np.hypot(plus[0, 0], plus[0, 1]) == pytest.approx(0.040, rel=1e-12)


def test_markers_are_at_the_ruler_readings_and_the_rim():
    b = table1_bowl(3)
    L = Meridian.of(b).length
    s = marker_positions(b, 0.0127, zero_offset_m=L + 0.004)
    assert s[0] == pytest.approx(-L) and s[-1] == pytest.approx(L)
    readings = (s[1:-1] + L + 0.004) / 0.0127
    np.testing.assert_allclose(readings, np.round(readings), atol=1e-9)


def test_ruler_photo_noise_pose_and_request():
    b = table1_bowl(5)
    clean = ruler_photo(np.random.default_rng(3), b, "12MP", noise_px=0.0)
    noisy = ruler_photo(np.random.default_rng(3), b, "12MP", noise_px=2.0)
    d = np.array(
        [
            [n[k][i] - c[k][i] for k in ("top", "bottom") for i in (0, 1)]
            for n, c in zip(noisy.request["landmarks"], clean.request["landmarks"])
        ]
    ).ravel()
    # ~60 draws: the sd estimate's relative sd is ~9 %; allow 30 %
    assert d.std() == pytest.approx(2.0, rel=0.3)
    assert clean.truth["tilt_deg"] <= 5.0 + 1e-9 and clean.truth["off_centre_mm"] <= 20.0 + 1e-9
    s = [x["s_mm"] for x in clean.request["landmarks"]]
    assert s == sorted(s) and s[0] > 0  # the ruler's zero lies before the left rim
    fb = clean.request["flat_bottom"]
    assert fb["s_max_mm"] - fb["s_min_mm"] == pytest.approx(2e3 * b.profile[1, 0], abs=1e-3)


@pytest.mark.parametrize("food, share", [("soup", 0.4), ("oatmeal", 0.5), (None, 0.5)])
def test_bowl_capture_truth_and_clicks(food, share):
    b = table1_bowl(6)
    bc = bowl_capture(np.random.default_rng(4), b, food, share, 12.0, click_noise_px=0.0)
    t = bc.truth
    if food is None:
        assert t["fill_volume_ml"] == 0.0 and len(bc.level_points) == 0
    else:
        assert t["level_mm"] == pytest.approx(share * 70.0)
        heap = t["heap_ml"] if food == "oatmeal" else 0.0
        assert t["fill_volume_ml"] == pytest.approx(b.volume_to(share * b.depth) / M3_PER_ML + heap, rel=1e-9)
        assert (heap > 0) == (food == "oatmeal")
    assert t["tilt_deg"] == pytest.approx(12.0, abs=1e-6)
    # noiseless clicks lie on the rim's projection
    K, pose = bc.capture.rgb_intrinsics, bc.capture.pose
    a = np.linspace(0, 2 * np.pi, 2000)
    rim = np.column_stack([b.rim_radius * np.cos(a), b.rim_radius * np.sin(a), np.full_like(a, b.floor_z + b.depth)])
    u, v = K.project(pose.world_to_cam(rim))
    ring = np.column_stack([u, v])
    dist = np.min(np.linalg.norm(bc.rim_points[:, None, :] - ring[None], axis=2), axis=1)
    assert len(bc.rim_points) >= 5 and np.max(dist) < 0.1  # 2000 samples round the rim: 0.1 px apart


def test_held_bowl_capture_truth_and_clicks():
    b = table1_bowl(6)
    bc = bowl_capture(np.random.default_rng(7), b, "tea", 0.5, 10.0, click_noise_px=0.0, hand_tilt_deg=15.0)
    t = bc.truth
    axis, up = np.array(t["bowl_axis_cam"]), np.array(t["level_normal_cam"])
    assert np.degrees(np.arccos(axis @ up)) == pytest.approx(15.0, abs=1e-6)
    # the accelerometer reads gravity normal to the level, to its 0.03 m/s^2 noise
    g = np.array(bc.capture.metadata.gravity)
    assert np.degrees(np.arccos(-g @ up / np.linalg.norm(g))) < 1.0
    # the truth's grid sum against the template's closed-form-in-azimuth integral (the volume
    # depends on the tilt's size only): two integrations of the same solid agree to 1e-4
    a = np.radians(15.0)
    T = BowlTemplate(b.profile[:, 0] * 1e3, b.profile[:, 1] * 1e3)
    v = T.volume_below_plane_ml([np.sin(a), 0.0, np.cos(a)], t["level_mm"] * np.cos(a))
    assert t["fill_volume_ml"] == pytest.approx(v, rel=1e-4)
    assert t["fill_volume_ml"] != pytest.approx(b.volume_to(t["level_mm"] / 1e3) / M3_PER_ML, rel=0.01)
    # noiseless level clicks are the level curve's images, seen where the rim does not hide them
    assert len(bc.level_points) >= 5 and len(bc.rim_points) >= 5
    with pytest.raises(ValueError, match="liquid"):
        bowl_capture(np.random.default_rng(7), b, "rice", 0.5, 10.0, hand_tilt_deg=10.0)
