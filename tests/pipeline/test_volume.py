"""measure_scene against solids rendered by exact ray casting (tests/pipeline/analytic.py)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from core.errors import DegenerateGeometry, InvalidInput
from server.pipeline.inputs import Reference
from server.pipeline.run import measure_scene

from .analytic import Box, Cylinder, Dome, Pose, RestingSpheroid, SphericalCap, render

CAP = SphericalCap(r_m=0.04, h_m=0.025)  # 71.0 mL
BOX = Box(lo=(-0.03, -0.025, 0.0), hi=(0.03, 0.025, 0.03))  # 90 mL, vertical walls
CYL = Cylinder(r_m=0.03, h_m=0.04)  # 113.1 mL


def _rel_err(solid, label, pose, **kw):
    inputs, masks = render([solid], pose, **kw)
    item = measure_scene(inputs, masks, [label]).items[0]
    return item.volume_ml / (solid.volume_m3 * 1e6) - 1.0, item


@pytest.mark.parametrize("tilt", [0.0, 30.0])
def test_spherical_cap(tilt):
    # Noiseless depth at 3.2 mm pixels: the piecewise-linear surface and the random position
    # of the edge within a pixel leave ~0.5 %. This cap meets the plate at 64 degrees, steeper
    # than the line of sight at 30 degrees tilt, so the back of its base is hidden; the gap
    # is filled to 2/3 (the circular-profile share), which leaves about -2 %: bound 2.5 %.
    err, item = _rel_err(CAP, "rice", Pose(tilt_deg=tilt, distance_m=0.4))
    assert abs(err) < (0.01 if tilt == 0 else 0.025)
    assert item.method == "height_integral"
    assert item.max_height_mm == pytest.approx(25.0, abs=1.0)


@pytest.mark.parametrize("tilt", [15.0, 30.0])
def test_a_visible_slope_away_from_the_camera_is_counted_whole(tilt):
    # A low cap (it meets the plate at 33 degrees) is seen whole at 30 degrees tilt: its far
    # slope spans more plane area than its rays' footprint at the top, yet nothing is hidden.
    # Only triangles across the outline can hide a gap; crediting the far slope at 2/3 as
    # well lost 0.6 % here and 1.6 % more on the steep cap above.
    low = SphericalCap(r_m=0.04, h_m=0.012)
    err, _ = _rel_err(low, "rice", Pose(tilt_deg=tilt, distance_m=0.4), depth_ss=4)
    assert abs(err) < 0.005


@pytest.mark.parametrize("deg", [10.0, 20.0, 30.0])
def test_sphere_gap_fill_is_the_envelope_share_of_the_gap(deg):
    # The section of a unit sphere on the plate, sampled on a fine grid: of the plate-side
    # region hidden under the grazing line of sight, the share inside the envelope (|x| <= 1,
    # under the upper half circle) is what sphere_gap_fill states in closed form.
    from server.pipeline.integral import sphere_gap_fill

    t = np.radians(deg)
    top = 1.0 + np.sin(t)  # the grazing point is (cos t, top)
    x, y = np.meshgrid(np.linspace(np.cos(t), np.cos(t) + top * np.tan(t), 1500), np.linspace(0.0, top, 1500))
    hidden = y <= top - (x - np.cos(t)) / np.tan(t)  # under the line of sight from the grazing point
    envelope = (np.abs(x) <= 1.0) & (y <= 1.0 + np.sqrt(np.clip(1.0 - x**2, 0.0, None)))
    assert sphere_gap_fill(t) == pytest.approx((hidden & envelope).sum() / hidden.sum(), abs=0.01)
    assert sphere_gap_fill(1e-3) < 0.01  # from straight above, nothing behind the outline


@pytest.mark.parametrize("tilt,dist", [(0.0, 0.35), (20.0, 0.45), (30.0, 0.4)])
def test_box_vertical_walls_at_tilt(tilt, dist):
    # Depth block-averaged over 4x4 sub-rays per pixel, as ARCore's is. With the walled-edge
    # cap the plane-frame integral stays within 5 % (the rest is the blurred edge strip of 3 mm
    # pixels).
    err, _ = _rel_err(BOX, "brownie", Pose(tilt_deg=tilt, distance_m=dist), depth_ss=4)
    assert abs(err) < 0.05
    # Without a label the profile is read from the depth; a pixel that mixes the top and the
    # plate makes the wall look rounded, so some of the gap is counted: one-sided, above.
    plain, _ = _rel_err(BOX, None, Pose(tilt_deg=tilt, distance_m=dist), depth_ss=4)
    assert plain > err - 0.01


@pytest.mark.parametrize("tilt", [0.0, 15.0, 30.0])
@pytest.mark.parametrize("solid", [BOX, CYL], ids=["box", "cylinder"])
def test_without_a_label_a_wall_is_read_from_the_depth(solid, tilt):
    # Exact depth at 3.2 mm pixels, no label: the top stays flat up to the edge, so the gap
    # behind the wall is not food. Counting two thirds of it, the rounded share, reads +5 to
    # +24 % here; what is left is the edge strip's sampling of 3 mm pixels: 4 %.
    err, _ = _rel_err(solid, None, Pose(tilt_deg=tilt, distance_m=0.4))
    assert abs(err) < 0.04


@pytest.mark.parametrize("tilt", [0.0, 15.0, 30.0])
def test_without_a_label_a_rounded_edge_is_read_from_the_depth(tilt):
    # The steep cap (it meets the plate at 64 degrees) without a label: its profile curves
    # down to the plate, so the gap behind it is mostly food, more than the rounded class's
    # 2/3 at 30 degrees (-2 % there, see test_spherical_cap): within 1.5 %.
    err, _ = _rel_err(CAP, None, Pose(tilt_deg=tilt, distance_m=0.4))
    assert abs(err) < 0.015


@pytest.mark.parametrize("deg", [5.0, 15.0, 30.0])
def test_rounded_gap_share_is_the_arc_share_of_the_gap(deg):
    # A section of the profile model (arc of radius r tangent to the line of sight at the
    # contour, then a vertical wall or the plate) sampled on a fine grid: the share of the
    # region under the line of sight that lies under the profile is the closed form's.
    from server.pipeline.integral import rounded_gap_share

    t = np.radians(deg)
    for x in (0.2, 1.0, 3.0):
        h, r = 1.0, x / np.sin(t)  # contour height 1; the arc's centre at (0, h - r sin t - 0)
        c = h - r * np.sin(t)
        u_p = r * np.cos(t)  # the contour's run from the arc's centre
        u, z = np.meshgrid(np.linspace(u_p, u_p + h * np.tan(t), 2000), np.linspace(0.0, h, 2000))
        under_los = z <= h - (u - u_p) / np.tan(t)
        arc = np.where(u <= r, c + np.sqrt(np.clip(r**2 - u**2, 0.0, None)), -np.inf)
        food = under_los & (z <= arc)
        assert rounded_gap_share(t, x) == pytest.approx(food.sum() / under_los.sum(), abs=0.01)
    assert rounded_gap_share(t, 0.0) == pytest.approx(0.0, abs=1e-9)  # a sharp wall: none


def test_cylinder_at_known_tilt_and_distance_with_block_averaged_depth():
    # 4x4 sub-rays averaged per depth pixel (as ARCore's block average): the ring around the
    # item keeps the height smoothed across its edge. Same 5 % bound as the box.
    err, _ = _rel_err(CYL, "cucumber", Pose(tilt_deg=20.0, distance_m=0.4, target=(0.02, -0.01)), depth_ss=4)
    assert abs(err) < 0.05


def test_egg_spheroid_prior_removes_the_undercut():
    egg = RestingSpheroid(a_m=0.029, b_m=0.021)
    inputs, masks = render([egg], Pose(tilt_deg=25.0, distance_m=0.38))
    plain = measure_scene(inputs, masks, [None]).items[0]
    prior = measure_scene(inputs, masks, ["egg"]).items[0]
    truth = egg.volume_m3 * 1e6
    # The height integral counts the hidden space under the widest section: one-sided bias,
    # about +25 % seen from above (5/3 vs 4/3 pi a b^2).
    assert plain.volume_ml > 1.12 * truth
    # The fitted spheroid is exact for noiseless depth up to the fit of 3.2 mm samples: 2 %.
    assert prior.method == "spheroid_prior"
    assert prior.volume_ml == pytest.approx(truth, rel=0.02)


def test_spheres_prior_gives_the_solid_not_the_envelope():
    # Nine 1 cm spheres resting on the plate, like chickpeas: depth sees only their envelope.
    balls = [
        RestingSpheroid(a_m=0.005, b_m=0.005, centre_xy=(dx, dy))
        for dx in (-0.012, 0.0, 0.012)
        for dy in (-0.012, 0.0, 0.012)
    ]
    inputs, masks = render(balls, Pose(tilt_deg=0.0, distance_m=0.4), depth_ss=4)
    union = np.any(masks, axis=0)
    truth = sum(b.volume_m3 for b in balls) * 1e6
    plain = measure_scene(inputs, [union], [None]).items[0].volume_ml
    prior = measure_scene(inputs, [union], ["chickpeas"]).items[0]
    # The envelope is 5/4 of the solid (one-sided: the plain integral is well above the truth).
    assert plain > 1.15 * truth
    # 4/5 of the measured envelope; the spheres span 3 depth pixels, so the envelope itself is
    # measured to ~5 %: bound 8 %.
    assert prior.method == "spheres_prior"
    assert prior.volume_ml == pytest.approx(truth, rel=0.08)


def test_florets_prior_removes_the_column_under_each_crown():
    # Two broccoli florets: a dome crown (radius 18 mm, 13.5 mm high = 0.75 r) on a stem
    # (radius 6 mm = r / 3, 12 mm high). From above the stem is hidden under the crown.
    solids = []
    for cx in (-0.022, 0.022):
        solids += [
            Cylinder(r_m=0.006, h_m=0.012, centre_xy=(cx, 0.0)),
            Dome(r_m=0.018, h_m=0.0135, base_z=0.012, centre_xy=(cx, 0.0)),
        ]
    inputs, masks = render(solids, Pose(tilt_deg=0.0, distance_m=0.38), depth_ss=4)
    union = np.any(masks, axis=0)
    truth = sum(s.volume_m3 for s in solids) * 1e6  # 2 x (9.16 + 1.36) = 21 mL
    plain = measure_scene(inputs, [union], [None]).items[0].volume_ml
    prior = measure_scene(inputs, [union], ["broccoli"]).items[0]
    assert plain > 1.8 * truth  # the column under each crown: the envelope is about twice the food
    # The stem height and the crown's height are both fitted to the crowns' depth points; the
    # stem itself is unseen and counted as nothing (the prior is a lower bound by its volume,
    # 2 x 1.36 mL). What is left is the 3 mm depth pixels' sampling of 18 mm domes: within 6 %
    # of the food less the stems.
    stems = sum(s.volume_m3 for s in solids if isinstance(s, Cylinder)) * 1e6
    assert prior.method == "florets_prior"
    assert prior.volume_ml == pytest.approx(truth - stems, rel=0.06)
    assert prior.volume_ml < truth  # a lower bound


def test_layered_sticks_prior_removes_the_air_under_a_crossing_stick():
    # Three 1 cm sticks along x, 8 mm apart, and one 60 mm stick across them on top: half of
    # the top stick's length bridges air (30 x 10 x 10 mm^3 = 3 mL; the solid is 27 mL).
    s = 0.01
    low = [Box(lo=(-0.035, y - s / 2, 0.0), hi=(0.035, y + s / 2, s)) for y in (-0.018, 0.0, 0.018)]
    top = Box(lo=(-s / 2, -0.03, s), hi=(s / 2, 0.03, 2 * s))
    inputs, masks = render(low + [top], Pose(tilt_deg=0.0, distance_m=0.38), depth_ss=4)
    union = np.any(masks, axis=0)
    truth = sum(b.volume_m3 for b in low + [top]) * 1e6
    plain = measure_scene(inputs, [union], ["brownie"]).items[0].volume_ml  # walled, no layers
    prior = measure_scene(inputs, [union], ["french_fries"]).items[0]
    assert prior.method == "layered_sticks_prior"
    # The envelope holds the 3 mL of air; the prior removes most of it.
    assert plain - prior.volume_ml > 1.5
    # Sticks 3 depth pixels wide: the envelope itself is good to ~5 %.
    assert prior.volume_ml == pytest.approx(truth, rel=0.06)


def test_two_items_share_the_scene_and_keep_their_index():
    a = SphericalCap(r_m=0.03, h_m=0.02, centre_xy=(-0.05, 0.0))
    b = Box(lo=(0.02, -0.02, 0.0), hi=(0.06, 0.02, 0.025))
    inputs, masks = render([a, b], Pose(tilt_deg=10.0, distance_m=0.4))
    sv = measure_scene(inputs, masks, ["rice", "brownie"])
    assert [it.mask_index for it in sv.items] == [1, 2]
    # Same bounds as the single-item tests.
    assert sv.items[0].volume_ml == pytest.approx(a.volume_m3 * 1e6, rel=0.02)
    assert sv.items[1].volume_ml == pytest.approx(b.volume_m3 * 1e6, rel=0.05)
    assert sv.reference["plane_rmse_mm"] < 0.1  # noiseless plane
    # Noiseless depth: only the box's corner pixels, which disagree with most of their
    # neighbours, fall to the outlier fence (and are filled from their own side of the edge).
    assert 0.99 < sv.quality.valid_depth_fraction <= 1.0


def test_hole_inside_item_is_filled_from_its_neighbours():
    inputs, masks = render([CAP], Pose(tilt_deg=0.0, distance_m=0.4))
    full = measure_scene(inputs, masks, ["rice"]).items[0].volume_ml
    z = inputs.depth_m.copy()
    z[40:46, 75:83] = 0.0  # a 6x8 pixel hole on the cap's top (about 10 % of its footprint)
    holed = measure_scene(dataclasses.replace(inputs, depth_m=z), masks, ["rice"]).items[0].volume_ml
    # Harmonic filling of a smooth dome from its rim of neighbours: within 1 %.
    assert holed == pytest.approx(full, rel=0.01)
    # Without filling the hole would lose the cap's top: 48 px x ~1 cm^2 x ~2.3 cm (~15 %).


def test_depth_noise_sd_covers_the_error():
    rng = np.random.default_rng(7)
    inputs, masks = render([CAP], Pose(tilt_deg=15.0, distance_m=0.4))
    errs, sds = [], []
    for _ in range(20):
        z = inputs.depth_m + rng.normal(0.0, 0.0015, inputs.depth_m.shape).astype(np.float32)
        it = measure_scene(dataclasses.replace(inputs, depth_m=z), masks, ["rice"]).items[0]
        errs.append(it.volume_ml - CAP.volume_m3 * 1e6)
        sds.append(it.volume_ml_sd)
    errs, sds = np.array(errs), np.array(sds)
    # White noise of 1.5 mm averages out over ~500 pixels: the errors are well within the sd,
    # which also carries the 1.5 % scale prior; the mean error stays near zero (unbiased).
    assert np.all(np.abs(errs) < 3 * sds)
    assert abs(errs.mean()) < 0.02 * CAP.volume_m3 * 1e6


def test_plate_rim_corrects_a_depth_scale_error():
    # A 240 mm plate, 12 mm thick, on the table; a cap on the plate. The depth sensor reads 3 %
    # long (a global scale error), which alone would make the volume 9 % too large.
    plate = Cylinder(r_m=0.12, h_m=0.012)
    cap = SphericalCap(r_m=0.035, h_m=0.022, base_z=0.012)
    inputs, masks = render([cap, plate], Pose(tilt_deg=0.0, distance_m=0.45, target=(0.01, 0.0)), depth_ss=2)
    inputs = dataclasses.replace(
        inputs, depth_m=(inputs.depth_m * 1.03).astype(np.float32), reference=Reference(type="plate", diameter_mm=240.0)
    )
    truth = cap.volume_m3 * 1e6
    raw = measure_scene(inputs, masks[:1], ["rice"]).items[0].volume_ml
    assert raw == pytest.approx(1.03**3 * truth, rel=0.02)  # the scale error shows
    sv = measure_scene(inputs, masks[:1], ["rice"], [masks[1]])
    # The outline of the plate in the rgb image (1 px = 0.9 mm here) gives its diameter to
    # ~0.1 %, so the corrected volume is back within the 2 % of the noiseless cap tests.
    assert sv.reference["scale_correction"] == pytest.approx(1 / 1.03, rel=0.003)
    assert sv.items[0].volume_ml == pytest.approx(truth, rel=0.02)


def test_no_depth_gives_no_volume_and_says_why():
    inputs, masks = render([CAP], Pose())
    inputs = dataclasses.replace(
        inputs, depth_m=None, depth_intrinsics=None, reference=Reference(type="plate", diameter_mm=260.0)
    )
    plate = np.zeros_like(masks[0])
    yy, xx = np.mgrid[0:480, 0:640]
    plate[(xx - 320) ** 2 + (yy - 240) ** 2 < 200**2] = True  # 400 px across = 260 mm
    sv = measure_scene(inputs, masks, ["rice"], [plate])
    item = sv.items[0]
    assert item.volume_ml is None and item.method == "area_only"
    assert sv.reference["scale_mm_per_px"] == pytest.approx(0.65, rel=0.01)
    assert any("no depth" in w for w in sv.quality.warnings)


def test_missing_depth_intrinsics_and_bad_masks_are_clear_errors():
    inputs, masks = render([CAP], Pose())
    with pytest.raises(InvalidInput, match="intrinsics"):
        measure_scene(dataclasses.replace(inputs, depth_intrinsics=None), masks, ["rice"])
    with pytest.raises(InvalidInput, match="labels"):
        measure_scene(inputs, masks, [])
    with pytest.raises(InvalidInput, match="rgb resolution"):
        measure_scene(inputs, [np.zeros((90, 160), bool)], ["rice"])


def test_no_support_plane_raises_degenerate_geometry():
    inputs, masks = render([CAP], Pose())
    everything = np.ones_like(masks[0])  # the "item" covers the whole view: no plate left
    with pytest.raises(DegenerateGeometry):
        measure_scene(inputs, [everything], ["rice"])
    empty = dataclasses.replace(inputs, depth_m=np.zeros_like(inputs.depth_m))
    with pytest.raises(DegenerateGeometry, match="no valid pixel"):
        measure_scene(empty, masks, ["rice"])


def _painted(inputs, masks, colours):
    """Give the analytic render an rgb image: each solid's mask in its own colour on a darker
    table, with a little seeded sensor noise so that edges are not perfectly clean."""
    rgb = np.full(inputs.rgb.shape, 70, np.uint8)
    for m, c in zip(masks, colours):
        rgb[m] = c
    noise = np.random.default_rng(11).normal(0.0, 2.0, rgb.shape)
    return dataclasses.replace(inputs, rgb=np.clip(rgb + noise, 0, 255).astype(np.uint8))


@pytest.mark.parametrize("tilt", [0.0, 20.0])
def test_plate_found_in_the_rgb_corrects_a_depth_scale_error_without_a_plate_mask(tilt):
    # A 240 mm plate disk 12 mm thick, on the table, a cap on it; depth reads 3 % long. No
    # plate mask is given: the plate's edge must be found in the rgb image alone.
    plate = Cylinder(r_m=0.12, h_m=0.012)
    cap = SphericalCap(r_m=0.035, h_m=0.022, base_z=0.012)
    inputs, masks = render([cap, plate], Pose(tilt_deg=tilt, distance_m=0.45, target=(0.01, 0.0)), depth_ss=2)
    inputs = _painted(inputs, masks, [(200, 170, 90), (235, 235, 230)])
    inputs = dataclasses.replace(
        inputs, depth_m=(inputs.depth_m * 1.03).astype(np.float32), reference=Reference(type="plate", diameter_mm=240.0)
    )
    sv = measure_scene(inputs, masks[:1], ["rice"])
    assert sv.reference.get("plate_outline") == "rgb"
    # The rgb edge of a 1 px = 0.9 mm image, refined sub-pixel around the depth's step,
    # gives the 240 mm diameter to ~0.2 %: 0.4 % leaves room for the painted noise.
    assert sv.reference["scale_correction"] == pytest.approx(1 / 1.03, rel=0.004)
    assert sv.items[0].volume_ml == pytest.approx(cap.volume_m3 * 1e6, rel=0.025)  # 2 % noiseless + 3 x 0.4 % scale


def test_a_painted_circle_without_a_step_is_not_taken_for_the_plate():
    # The same scene, but the plate is only painted on the table (no depth step at its edge):
    # the lip must be where the depth drops, so no scale is claimed from the painted circle.
    plate = Cylinder(r_m=0.12, h_m=0.012)
    cap = SphericalCap(r_m=0.035, h_m=0.022, base_z=0.012)
    inputs, masks = render([cap, plate], Pose(distance_m=0.45), depth_ss=2)
    flat_inputs, _ = render([SphericalCap(r_m=0.035, h_m=0.022)], Pose(distance_m=0.45), depth_ss=2)
    inputs = _painted(
        dataclasses.replace(inputs, depth_m=flat_inputs.depth_m), masks, [(200, 170, 90), (235, 235, 230)]
    )
    inputs = dataclasses.replace(inputs, reference=Reference(type="plate", diameter_mm=240.0))
    sv = measure_scene(inputs, masks[:1], ["rice"])
    assert "scale_correction" not in sv.reference
    assert any("plate rim not found" in w for w in sv.quality.warnings)


def test_an_item_mostly_outside_the_depth_image_is_not_measured():
    # The depth band covers rgb rows 60-420; the cap's centre sits at rgb row ~52, so about
    # half of it is outside: no volume, and a warning that says how to recapture.
    inputs, masks = render([CAP], Pose(distance_m=0.4, target=(0.0, -0.15)))
    sv = measure_scene(inputs, masks[:1], ["rice"])
    it = sv.items[0]
    assert it.volume_ml is None and it.volume_ml_sd is None
    assert any("not measured" in w and "retake" in w for w in it.warnings)
    # Fully inside, the same cap is measured (the threshold is not met by every item).
    inside, masks_in = render([CAP], Pose(distance_m=0.4, target=(0.0, -0.05)))
    assert measure_scene(inside, masks_in[:1], ["rice"]).items[0].volume_ml == pytest.approx(
        CAP.volume_m3 * 1e6, rel=0.03
    )


@pytest.mark.parametrize("tilt", [0.0, 25.0])
def test_florets_prior_finds_the_crowns_axis_at_a_tilt(tilt):
    # Three florets seen straight down and at 25 degrees: at a tilt the footprint traced at one
    # height sits off each dome's axis, and the crown is refitted along the line of sight.
    solids = []
    for cx, cy in ((-0.022, -0.012), (0.022, -0.012), (0.0, 0.025)):
        solids += [
            Cylinder(r_m=0.006, h_m=0.012, centre_xy=(cx, cy)),
            Dome(r_m=0.018, h_m=0.0135, base_z=0.012, centre_xy=(cx, cy)),
        ]
    inputs, masks = render(solids, Pose(tilt_deg=tilt, distance_m=0.38), depth_ss=4)
    prior = measure_scene(inputs, [np.any(masks, axis=0)], ["broccoli"]).items[0]
    food = sum(s.volume_m3 for s in solids if isinstance(s, Dome)) * 1e6
    # The crowns (the stems are the prior's stated shortfall) within the 3 mm pixels'
    # sampling of 18 mm domes, at either tilt: 8 %.
    assert prior.method == "florets_prior"
    assert prior.volume_ml == pytest.approx(food, rel=0.08)


def test_layered_sticks_air_is_not_biased_by_sensor_smoothing():
    # The air term is linear in the heights, so a smoothing that keeps their integral (the
    # sensor's) leaves the estimate where it was.
    from scipy import ndimage

    from server.pipeline.shapes import SticksInLayers

    s = SticksInLayers.section_m
    h = np.zeros((40, 40))
    h[8:32, 10:14] = h[8:32, 18:22] = h[8:32, 26:30] = s  # three sticks on the plate
    h[18:22, 8:32] = 2 * s  # one across them, bridging the gaps
    frac = (h > 0).astype(float)
    area = np.full(h.shape, 1e-5)  # 3.2 mm pixels

    def estimate(heights):
        own = ndimage.binary_dilation(frac > 0, iterations=2)
        fp = {
            "height_m": heights[own],
            "area_m2": area[own],
            "frac": frac[own],
            "plate_in_hull_m2": float(
                area[(frac == 0) & (ndimage.binary_fill_holes(ndimage.binary_closing(frac > 0, iterations=3)))].sum()
            ),
        }
        return SticksInLayers().estimate(None, None, float((heights[own] * area[own]).sum()), footprint=fp).volume_m3

    sharp = estimate(h)
    smooth = estimate(ndimage.gaussian_filter(h, 0.8, mode="constant"))
    # Seen 0.14 % (the visible-layer share phi moves a little); clipping each smoothed height
    # at s instead, max(h - s, 0), moves it 1.9 %.
    assert smooth == pytest.approx(sharp, rel=0.005)


def test_correlated_depth_error_is_cancelled_by_the_plate_and_covered_by_the_sd():
    # Phone depth error is spatially correlated: a smooth field of 1.5 mm sd over ~8 depth
    # pixels plus 0.6 mm white noise. The reference interpolated from the plate around the
    # item removes part of it; the sd, measured by laying the footprint on bare plate, covers
    # what is left.
    from scipy import ndimage

    rng = np.random.default_rng(11)
    inputs, masks = render([CAP], Pose(tilt_deg=10.0, distance_m=0.4))
    plate, _ = render([], Pose(tilt_deg=10.0, distance_m=0.4))
    on_item = inputs.depth_m < plate.depth_m - 1e-4  # the cap's depth pixels
    truth = CAP.volume_m3 * 1e6
    z_err, rel, uncancelled = [], [], []
    for _ in range(16):
        field = ndimage.gaussian_filter(rng.standard_normal(inputs.depth_m.shape), 6.0, mode="reflect")
        field *= 0.0015 / field.std()
        z = inputs.depth_m + (field + rng.normal(0.0, 0.0006, field.shape)).astype(np.float32)
        it = measure_scene(dataclasses.replace(inputs, depth_m=z), masks, ["rice"]).items[0]
        z_err.append((it.volume_ml - truth) / it.volume_ml_sd)
        rel.append(it.volume_ml / truth - 1.0)
        # Without a reference from the plate, the field's mean over the cap would be the error.
        uncancelled.append(field[on_item].mean() * 1e3 * it.footprint_cm2 * 0.1 / truth)  # mm x cm^2 x 0.1 = mL
    z_err, rel, uncancelled = np.array(z_err), np.array(rel), np.array(uncancelled)
    # The plate's reference removes a good part of the error (its curvature under the cap,
    # 2-3 correlation lengths wide, cannot be seen from the plate around it): seen 3.9 % RMS
    # against 6.6 % uncancelled.
    assert np.sqrt(np.mean(rel**2)) < 0.75 * np.sqrt(np.mean(uncancelled**2))
    # Standardised errors: none beyond 3 sd, and their RMS below 1 but not far below (seen
    # 0.62: the sd also carries the 2 % method and 3 % scale terms, which this test lacks).
    assert np.all(np.abs(z_err) < 3.0)
    assert 0.3 < np.sqrt(np.mean(z_err**2)) < 1.2


def test_clipped_sd_ignores_the_table_beside_the_plate():
    from server.pipeline.support import clipped_sd

    rng = np.random.default_rng(3)
    floor = rng.normal(0.0, 0.0018, 7000)  # the plate floor: correlated + white error, 1.8 mm
    table = rng.normal(-0.018, 0.0018, 3000)  # the table, 18 mm below
    # Starting from a band of 2.4 mm (three white-noise sds), the clipping widens to the
    # floor's own spread and never reaches the table.
    assert clipped_sd(np.concatenate([floor, table]), 0.0024) == pytest.approx(0.0018, rel=0.1)


def test_without_a_label_the_sd_carries_the_unresolved_gap_share():
    # The box at 30 degrees, block-averaged depth: without a label the share of the gap
    # behind its far wall is read from three pixels the sensor has smoothed (they look
    # rounded: most of the gap is counted, +14 %), so the sd holds that share's error about a
    # share uniform on [0, 1] and covers the error within 2 sd; a walled class knows its share
    # and claims less.
    plain, item = _rel_err(BOX, None, Pose(tilt_deg=30.0, distance_m=0.4), depth_ss=4)
    _, walled = _rel_err(BOX, "brownie", Pose(tilt_deg=30.0, distance_m=0.4), depth_ss=4)
    assert item.volume_ml_sd > 1.5 * walled.volume_ml_sd
    assert abs(plain) * BOX.volume_m3 * 1e6 < 2.0 * item.volume_ml_sd
