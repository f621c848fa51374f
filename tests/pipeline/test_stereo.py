"""Stereo depth: planes at known distances, triangulation, holes, and every bad pair's 4xx."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from core.camera import Intrinsics
from core.errors import InvalidInput
from server.pipeline.inputs import CaptureInputs, StereoPair
from server.pipeline.plate_rim import DepthScale, with_known_scale
from server.pipeline.run import measure_scene
from server.pipeline.stereo import (
    MATCHED,
    OCCLUSION,
    StereoDepth,
    StereoParams,
    depth_from_stereo,
    depth_resolution_m,
)
from server.pipeline.stereo_fill import fill_foodcam, fill_holes, occluded
from server.pipeline.stereo_subpixel import refine_disparity
from tests.client_sim.test_ir_camera import plane_pair

from .analytic import Box, Pose

K = Intrinsics(fx=300.0, fy=300.0, cx=159.5, cy=119.5, width=320, height=240)
BASELINE = 0.06


def _texture(rng):
    grid = rng.uniform(0, 255, (600, 600))

    def tex(p):
        # A 3 mm random pattern fixed to the world (as a projector's dots are to the scene).
        gx = np.clip(((p[:, 0] + 0.7 * p[:, 2]) / 0.003 + 300).astype(int), 0, 599)
        gy = np.clip(((p[:, 1] + 1.3 * p[:, 2]) / 0.003 + 300).astype(int), 0, 599)
        return grid[gy, gx]

    return tex


def _view(solids, pose, tex):
    C, R = pose.frame()
    u, v = K.pixel_grid()
    dc = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones_like(u)], -1).reshape(-1, 3)
    dw = dc @ R.T
    t = -C[2] / dw[:, 2]
    idx = np.full(len(dw), -1)
    for i, s in enumerate(solids):
        ts = s.hit(C, dw)
        idx = np.where(ts < t, i, idx)
        t = np.minimum(t, ts)
    img = tex(C + t[:, None] * dw).reshape(u.shape).astype(np.uint8)
    return img, t.reshape(u.shape), idx.reshape(u.shape)


def _pair(solids, tilt=10.0, dist=0.45):
    tex = _texture(np.random.default_rng(5))
    left_pose = Pose(tilt_deg=tilt, distance_m=dist)
    # The right camera sits BASELINE further along the camera x axis (world x in Pose).
    right_pose = Pose(tilt_deg=tilt, distance_m=dist, target=(BASELINE, 0.0))
    left, z, idx = _view(solids, left_pose, tex)
    right, _, _ = _view(solids, right_pose, tex)
    return left, right, z, idx, left_pose


def _dots(shape, seed=5, density=0.1, sigma=1.0):
    """(H, W) uint8 blurred random dots: band-limited, so shifts by resampling are exact."""
    rng = np.random.default_rng(seed)
    d = cv2.GaussianBlur((rng.uniform(size=shape) < density).astype(np.float32), (0, 0), sigma)
    return np.clip(d / d.max() * 230 + 10, 0, 255).astype(np.uint8)


def _shifted(img, shift_px):
    """img moved shift_px to the left (right[x] = left-scene[x + shift]), bicubic."""
    M = np.float64([[1, 0, -shift_px], [0, 1, 0]])
    return cv2.warpAffine(img, M, img.shape[::-1], flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)


def test_tilted_plane_depth_from_disparity():
    left, right, z_true, _, _ = _pair([])
    sd = depth_from_stereo(StereoPair(left=left, right=right, intrinsics=K, baseline_m=BASELINE))
    assert isinstance(sd, StereoDepth) and sd.intrinsics == K
    ok = sd.source == MATCHED
    # Borders without a match (the left image's first ~40 columns) are holes; most is matched.
    assert ok.mean() > 0.6
    # One disparity pixel at d = 40 px is 11 mm of depth at 0.45 m; this texture is blocky
    # (nearest-neighbour world texels, no sub-pixel information), so a third of a pixel
    # (4 mm) bounds the median error.
    assert np.median(np.abs(sd.depth_m[ok] - z_true[ok])) < 0.004


@pytest.mark.parametrize("rig_name", ["foodcam", "phone"])
def test_simulated_plane_at_the_rigs_height(rig_name):
    from client_sim.ir_camera import RIGS

    L, R, Kw, rig = plane_pair(RIGS[rig_name], (448, 112), seed=11)
    d_true = Kw.fx * rig.baseline_m / rig.height_m
    sd = depth_from_stereo(StereoPair(left=L, right=R, intrinsics=Kw, baseline_m=rig.baseline_m))
    seen = np.zeros(L.shape, bool)
    seen[:, int(np.ceil(d_true)) + 8 : -8] = True  # columns whose match is inside the right image
    m = (sd.source == MATCHED) & seen
    assert m.sum() / seen.sum() > 0.9
    err = sd.disparity_px[m] - d_true
    # the camera-like render keeps sub-pixel information: the median error is about a tenth
    # of a pixel (the dots are faint at 1.5 m), under the fifth FOODCAM assumed, and the mean
    # (what a volume integrates) a few hundredths
    assert np.median(np.abs(err)) < 0.12
    assert abs(err.mean()) < 0.03
    # the matcher's own measure of its error agrees with the truth's scatter within 35 %
    robust_sd = 1.4826 * np.median(np.abs(err - np.median(err)))
    assert sd.disparity_sd_px == pytest.approx(robust_sd, rel=0.35)
    assert np.median(sd.depth_m[m]) == pytest.approx(rig.height_m, rel=1e-3)
    assert sd.depth_resolution_mm == pytest.approx(
        depth_resolution_m(sd.plate_distance_m, Kw.fx, rig.baseline_m, sd.disparity_sd_px) * 1e3
    )


def test_triangulation_matches_the_closed_form():
    # A fronto-parallel plane at disparity 20.35 px: Z = f B / d exactly.
    left = _dots((200, 320))
    right = _shifted(left, 20.35)
    Kp = Intrinsics(fx=500.0, fy=500.0, cx=159.5, cy=99.5, width=320, height=200)
    sd = depth_from_stereo(StereoPair(left=left, right=right, intrinsics=Kp, baseline_m=0.05))
    m = sd.source == MATCHED
    assert m.mean() > 0.8
    assert np.median(sd.depth_m[m]) == pytest.approx(500.0 * 0.05 / 20.35, rel=2e-3)  # 0.04 px of 20
    # FOODCAM's eq. 1 at the paper's numbers
    assert depth_resolution_m(1.524, 3.38e-3 / 1.4e-6, 0.1524, 0.2) == pytest.approx(1.263e-3, rel=1e-3)


def test_subpixel_refinement_recovers_a_fractional_disparity():
    left = _dots((160, 320), seed=7)
    right = _shifted(left, 12.4)
    valid = np.zeros(left.shape, bool)
    valid[20:-20, 40:-40] = True
    whole = np.where(valid, 12.0, 0.0)  # what a matcher locked to whole pixels returns
    refined, se, ok = refine_disparity(left, right, whole, valid)
    # Gauss-Newton on the window has no pixel locking: locked, the error would be 0.4 px
    assert np.median(refined[valid & ok]) == pytest.approx(12.4, abs=0.02)
    assert np.all(np.isinf(se[~valid]))


def test_occlusions_take_the_background_and_foodcam_blends_them():
    # Background at d = 10, a box at d = 20 over columns 100-159. The right view shows the box
    # 20 px left of where it hides background 10 px left, so left columns 90-99 are occluded.
    H, W = 40, 220
    d = np.full((H, W), 10.0)
    d[:, 100:160] = 20.0
    valid = np.ones((H, W), bool)
    valid[:, 90:100] = False  # the occlusion, as a left-right check leaves it
    valid[5:9, 30:36] = False  # a mismatch hole inside the background
    occ, _ = occluded(d, valid)
    assert occ[:, 90:100].all() and not occ[5:9, 30:36].any()
    out, src = fill_holes(d, valid)
    assert np.all(src[:, 90:100] == OCCLUSION)
    np.testing.assert_allclose(out[:, 90:100], 10.0)  # the background's disparity, no foreground
    np.testing.assert_allclose(out[5:9, 30:36], 10.0, atol=1e-3)
    # FOODCAM's Gaussian interpolation invents disparities between the two surfaces there
    fc = fill_foodcam(np.where(valid, d, 0.0), valid)
    assert np.any((fc[:, 90:100] > 11.0) & (fc[:, 90:100] < 19.0))


def _box_stereo_capture():
    """A 60 x 50 x 30 mm (90 mL) box on the table seen by the pair: (inputs, instance image)."""
    box = Box(lo=(-0.03, -0.025, 0.0), hi=(0.03, 0.025, 0.03))
    left, right, _, idx, pose = _pair([box])
    inputs = CaptureInputs(
        rgb=np.zeros((240, 320, 3), np.uint8),
        rgb_intrinsics=K,
        gravity=pose.gravity_camera(),
        stereo=StereoPair(left=left, right=right, intrinsics=K, baseline_m=BASELINE),
    )
    return inputs, idx


def test_stereo_capture_goes_through_measure_scene():
    inputs, idx = _box_stereo_capture()
    out = measure_scene(inputs, [idx == 0], ["brownie"])
    item = out.items[0]
    # a calibrated pair's depth is metric: its scale sd is the calibration's, not depth from motion's
    assert out.scale_relative_sd == pytest.approx(StereoParams().scale_relative_sd)
    # Block matching smooths the box's edges over its window (1.5 mm at this distance) and
    # the texture is blocky; 6 % bounds the result for this 90 mL box.
    assert item.volume_ml == pytest.approx(90.0, rel=0.06)


def _expect_422(pair, match, params=StereoParams()):  # noqa: B008
    with pytest.raises(InvalidInput, match=match) as exc:
        depth_from_stereo(pair, params)
    assert exc.value.http_status == 422


def test_bad_pairs_are_clear_errors():
    a = _dots((240, 320))
    _expect_422(StereoPair(left=a, right=a[:, :300], intrinsics=K, baseline_m=BASELINE), "differ in size")
    _expect_422(StereoPair(left=a[:200], right=a[:200], intrinsics=K, baseline_m=BASELINE), "intrinsics say")
    _expect_422(StereoPair(left=a, right=a, intrinsics=K, baseline_m=0.0), "baseline")
    _expect_422(StereoPair(left=a, right=a, intrinsics=K, baseline_m=float("nan")), "baseline")
    # no texture: a lens cap, or the projector off over a blank surface (sensor noise only)
    rng = np.random.default_rng(0)
    flat = np.clip(128 + rng.normal(0, 1.0, (240, 320)), 0, 255).astype(np.uint8)
    _expect_422(StereoPair(left=flat, right=flat, intrinsics=K, baseline_m=BASELINE), "no texture")
    # two textured images of different scenes: nothing matches consistently
    _expect_422(StereoPair(left=a, right=_dots((240, 320), seed=9), intrinsics=K, baseline_m=BASELINE), "matched")
    # an unrectified pair: rows 12 px apart
    right = np.roll(_shifted(a, 15.0), 12, axis=0)
    _expect_422(StereoPair(left=a, right=right, intrinsics=K, baseline_m=BASELINE), "matched")
    with pytest.raises(InvalidInput, match="depth range"):
        depth_from_stereo(
            StereoPair(left=a, right=_shifted(a, 15.0), intrinsics=K, baseline_m=BASELINE),
            StereoParams(min_depth_m=2.0, max_depth_m=1.0),
        )


def test_a_known_scale_weighs_the_plate_check_by_inverse_variance():
    check = DepthScale(factor=1.012, relative_sd=0.006, reference={"scale_correction": 1.012, "plate_outline": "rgb"})
    got = with_known_scale(check, 0.003)
    # weight 0.003^2 / (0.003^2 + 0.006^2) = 0.2; combined sd 1 / sqrt(1/0.003^2 + 1/0.006^2)
    assert got.factor == pytest.approx(1.0024)
    assert got.relative_sd == pytest.approx(0.003 * 0.006 / np.hypot(0.003, 0.006))
    assert got.reference["scale_correction"] == pytest.approx(1.0024) and got.reference["plate_scale_weight"] == 0.2
    # no plate rim found: the prior alone, the check's warning kept
    none = with_known_scale(DepthScale(relative_sd=0.01, warnings=("plate rim not found",)), 0.003)
    assert none.factor == 1.0 and none.relative_sd == 0.003 and none.warnings == ("plate rim not found",)
    assert with_known_scale(check, float("inf")) is check  # no prior: the check alone


def test_disparities_at_an_outline_are_matched_on_their_own_side():
    # A box at d = 20 px over columns 100-159 on a background at d = 10, both textured with
    # blurred dots. Its right rim (columns 154-159) carries the background's disparity, as a
    # window the background fills gives it (and a plate pixel beside it the box's): matched
    # again with windows cut to each pixel's side of the mask, both take their own.
    from server.pipeline.stereo_edges import refine_at_outlines

    H, W = 80, 240
    fg, bg = _dots((H, W), seed=3), _dots((H, W), seed=4)
    x = np.arange(W)
    box_cols = (x >= 100) & (x < 160)
    left = np.where(box_cols[None, :], fg, bg)
    fg_r, bg_r = _shifted(fg, 20.0), _shifted(bg, 10.0)
    right = np.where(((x + 20 >= 100) & (x + 20 < 160))[None, :], fg_r, bg_r)
    d_true = np.where(box_cols[None, :], 20.0, 10.0) * np.ones((H, 1))
    regions = np.broadcast_to(box_cols[None, :], (H, W)).astype(int)
    disp = d_true.copy()
    disp[:, 154:160] = 10.0  # the box's rim read as background
    disp[:, 160:163] = 20.0  # the background beside it read as the box
    valid = np.ones((H, W), bool)
    valid[:, 90:100] = False  # occluded in the right view
    out, ok = refine_at_outlines(left, right, disp, valid, regions)
    rows = slice(10, H - 10)
    assert ok[rows, 150:165].all()
    # 10 px wrong before; after, a few tenths at most: the images' local normalisation (over
    # 5 px) still straddles the step, and the right view holds other pixels beside it
    err = np.abs(out - d_true)[rows, 150:165]
    assert err.mean(axis=0).max() < 0.3
    assert np.median(err) < 0.1
    # the occluded columns are not given the box's disparity
    assert not np.any(ok[rows, 90:100] & (np.abs(out[rows, 90:100] - 20.0) < 1.0))


def test_item_regions_are_the_items_largest_share_of_each_stereo_pixel():
    # Overlapping masks at rgb resolution, mapped to a smaller stereo frame: the running
    # maximum over the items gives what the stack of their shares gives (first item on a tie).
    from server.pipeline.align import area_fractions
    from server.pipeline.depth import item_regions

    rgb = Intrinsics(fx=600.0, fy=600.0, cx=319.5, cy=239.5, width=640, height=480)
    rng = np.random.default_rng(4)
    masks = []
    for _ in range(5):
        m = np.zeros((480, 640), bool)
        y, x = rng.integers(0, 400), rng.integers(0, 560)
        m[y : y + rng.integers(20, 120), x : x + rng.integers(20, 120)] = True
        masks.append(m)
    masks.append(masks[0].copy())  # a tie with the first
    masks.append(np.zeros((480, 640), bool))
    fr = np.stack([area_fractions(m, K, rgb) for m in masks])
    want = np.where(fr.max(0) >= 0.5, np.argmax(fr, axis=0) + 1, 0)
    got = item_regions(masks, K, rgb)
    assert got.shape == (K.height, K.width) and np.array_equal(got, want)
    assert (got > 0).any() and not (got == 6).any()


def test_a_label_free_stereo_item_sd_covers_its_error():
    # Without a label the box's gap share is read from the stereo depth; the sd carries that
    # share's measured error and the item-wide height error, and covers the volume's error.
    inputs, idx = _box_stereo_capture()
    item = measure_scene(inputs, [idx == 0], [None]).items[0]
    assert abs(item.volume_ml - 90.0) < 2.0 * item.volume_ml_sd
