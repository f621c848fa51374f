"""Tapped foods re-cut from the image: partial instances grown, pieces joined, edges by coverage."""

from __future__ import annotations

import cv2
import numpy as np

from server.pipeline.detections import Detection
from server.pipeline.masks import mask_box
from server.pipeline.prompts import NamedItem, assign_named_items
from server.pipeline.tap_cut import cut_at_tap, half_covered, like_colour, pixel_at, rim_band, share_contested


def disc(h, w, cx, cy, r):
    yy, xx = np.mgrid[0:h, 0:w]
    return (xx - cx) ** 2 + (yy - cy) ** 2 <= r * r


def render(h, w, layers, rng, blur=0.7):
    """Grey table, a pale plate, then each (mask, colour) painted in order; blurred like a lens
    and with sensor noise."""
    img = np.full((h, w, 3), 110.0)
    img[disc(h, w, w // 2, h // 2, min(h, w) // 2 - 10)] = (225, 222, 215)
    for m, colour in layers:
        img[m] = colour
    img = cv2.GaussianBlur(img, (0, 0), blur) + rng.normal(0, 2.0, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


def iou(a, b):
    return (a & b).sum() / (a | b).sum()


def test_a_partial_instance_grows_to_the_food_edges():
    rng = np.random.default_rng(0)
    h, w = 240, 320
    food = disc(h, w, 150, 120, 32)
    img = render(h, w, [(food, (200, 60, 40))], rng)
    partial = food & disc(h, w, 140, 112, 20)  # the segmenter saw a third of it
    m = cut_at_tap(img, (140, 112), partial)
    # a flat disc on a plate of another colour: the cut's edge is within a pixel of the
    # truth (the disc's ~200 edge pixels of ~3200), so IoU >= 0.93
    assert m is not None and m[112, 140] and iou(m, food) >= 0.93


def test_the_separate_pieces_of_a_portion_join_the_tapped_one():
    rng = np.random.default_rng(1)
    h, w = 240, 320
    balls = [disc(h, w, 150 + dx, 120 + dy, 9) for dx, dy in ((0, 0), (24, 4), (8, 24), (-18, 16))]
    portion = np.logical_or.reduce(balls)
    other = disc(h, w, 230, 150, 20)  # another food, of another colour
    img = render(h, w, [(portion, (60, 150, 60)), (other, (40, 60, 190))], rng)
    m = cut_at_tap(img, (150, 120), balls[0])
    assert m is not None and iou(m, portion) >= 0.85
    assert not (m & other).any()


def test_a_neighbour_tap_stops_a_cut_into_a_food_of_the_same_colour():
    rng = np.random.default_rng(2)
    h, w = 240, 320
    left, right = disc(h, w, 130, 120, 26), disc(h, w, 186, 120, 26)  # 4 px apart, same colour
    img = render(h, w, [(left, (180, 120, 50)), (right, (180, 120, 50))], rng)
    taps = [(130, 120), (186, 120)]
    items = [Detection("food", 0.5, mask_box(left & ~disc(h, w, 110, 120, 16)), left & ~disc(h, w, 110, 120, 16))]
    named = [NamedItem(0, None, "a", point=taps[0]), NamedItem(1, None, "b", point=taps[1])]
    a = assign_named_items(named, items, None, img)
    got = {x.item.index: x.detection.mask for x in a.assigned}
    assert set(got) == {0, 1} and not (got[0] & got[1]).any()
    assert iou(got[0], left) >= 0.85 and iou(got[1], right) >= 0.85


def test_an_untapped_fragment_of_a_tapped_food_is_taken_with_it():
    rng = np.random.default_rng(3)
    h, w = 240, 320
    food = disc(h, w, 160, 120, 34)
    img = render(h, w, [(food, (90, 60, 170))], rng)
    half = food & (np.mgrid[0:h, 0:w][1] < 160)
    items = [Detection("food", 0.6, mask_box(half), half), Detection("food", 0.4, mask_box(food & ~half), food & ~half)]
    a = assign_named_items([NamedItem(0, None, "plum", point=(145, 120))], items, None, img)
    assert len(a.assigned) == 1 and iou(a.assigned[0].detection.mask, food) >= 0.93
    assert a.unclaimed == ()  # the other half was the same food, not a food nobody named


def test_edge_pixels_belong_to_the_food_when_it_covers_half_of_them():
    # A disc drawn at 8x and averaged down: each edge pixel's colour is its covered share.
    h, w, s = 80, 80, 8
    big = disc(h * s, w * s, 40 * s, 40 * s, 20.3 * s)
    cover = big.reshape(h, s, w, s).mean(axis=(1, 3))
    f, b = np.array([200.0, 50.0, 40.0]), np.array([220.0, 220.0, 215.0])
    img = np.clip(cover[..., None] * f + (1 - cover[..., None]) * b, 0, 255).astype(np.uint8)
    truth = cover >= 0.5
    grown = cv2.dilate(truth.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    shrunk = cv2.erode(truth.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    # one pixel too far out or in, either way: back to the half-covered edge (a pixel at
    # exactly 0.5 may round either way: at most a handful differ)
    assert (half_covered(img, grown) ^ truth).sum() <= 4
    assert (half_covered(img, shrunk) ^ truth).sum() <= 4


def test_contested_pixels_split_along_the_colour_edge():
    rng = np.random.default_rng(4)
    h, w = 120, 160
    left = np.zeros((h, w), bool)
    left[30:90, 30:80] = True
    right = np.zeros((h, w), bool)
    right[30:90, 80:130] = True
    img = render(h, w, [(left, (200, 50, 40)), (right, (50, 160, 60))], rng)
    a = left | (right & (np.mgrid[0:h, 0:w][1] < 95))  # each claims a strip of the other
    b = right | (left & (np.mgrid[0:h, 0:w][1] >= 65))
    sa, sb = share_contested(img, [a, b])
    assert not (sa & sb).any()
    assert iou(sa, left) >= 0.95 and iou(sb, right) >= 0.95


def test_rim_band_is_a_thin_ring_inside_the_plate():
    plate = disc(200, 200, 100, 100, 80)
    band = rim_band(plate, share=0.05)
    assert band.any() and not (band & ~plate).any() and not band[100, 100]
    assert band.sum() < 0.15 * plate.sum()  # 4 px of an 80 px radius: ~10 % of the area


def test_the_same_capture_cuts_the_same_each_time():
    rng = np.random.default_rng(5)
    h, w = 240, 320
    food = disc(h, w, 150, 120, 30)
    img = render(h, w, [(food, (170, 140, 60))], rng)
    guess = food & disc(h, w, 145, 115, 18)
    first = cut_at_tap(img, (145, 115), guess)
    cv2.kmeans(rng.random((50, 3)).astype(np.float32), 3, None, (cv2.TERM_CRITERIA_MAX_ITER, 5, 0), 1, 2)
    # OpenCV's generator has moved on (k-means with random centres); GrabCut's start must not
    assert first is not None and np.array_equal(first, cut_at_tap(img, (145, 115), guess))


def test_a_stray_blob_of_a_neighbours_mask_under_the_tap_does_not_take_the_tap():
    rng = np.random.default_rng(6)
    h, w = 240, 320
    a, b = disc(h, w, 130, 120, 28), disc(h, w, 200, 120, 28)
    img = render(h, w, [(a, (120, 80, 50)), (b, (220, 150, 40))], rng)
    blob = disc(h, w, 130, 120, 3)  # the neighbour's mask spilled a blob into a, right where a is tapped
    items = [
        Detection("food", 0.6, mask_box(a & ~blob), a & ~blob),
        Detection("food", 0.7, mask_box(b | blob), b | blob),
    ]
    named = [NamedItem(0, None, "dates", point=(130, 120)), NamedItem(1, None, "mango", point=(200, 120))]
    got = {x.item.index: x for x in assign_named_items(named, items, None, img).assigned}
    assert got[0].detection_index == 0 and iou(got[0].detection.mask, a) >= 0.93
    assert iou(got[1].detection.mask, b) >= 0.93


def test_a_cut_does_not_take_a_neighbour_named_by_its_box():
    # the scene of the neighbour-tap test, the right disc named by its box instead of a tap:
    # its instance is that item's, so the tapped item's re-cut must stop at it (no pixel, and
    # so no volume or nutrient, counted for both)
    rng = np.random.default_rng(2)
    h, w = 240, 320
    left, right = disc(h, w, 130, 120, 26), disc(h, w, 186, 120, 26)
    img = render(h, w, [(left, (180, 120, 50)), (right, (180, 120, 50))], rng)
    partial = left & ~disc(h, w, 110, 120, 16)
    items = [Detection("food", 0.5, mask_box(partial), partial), Detection("food", 0.6, mask_box(right), right)]
    named = [NamedItem(0, None, "a", point=(130, 120)), NamedItem(1, None, "b", box=mask_box(right))]
    got = {x.item.index: x for x in assign_named_items(named, items, None, img).assigned}
    assert got[0].source == "point" and got[1].source == "box"
    assert not (got[0].detection.mask & got[1].detection.mask).any()
    assert iou(got[0].detection.mask, left) >= 0.9 and np.array_equal(got[1].detection.mask, right)


def test_a_tap_is_in_the_pixel_whose_centre_is_nearest():
    # pixel centres at integers (core.camera): pixel u covers [u - 0.5, u + 0.5)
    assert pixel_at((10.6, 5.2), (20, 30)) == (11, 5)
    assert pixel_at((10.4, 5.5), (20, 30)) == (10, 6)
    assert pixel_at((-0.3, 19.7), (20, 30)) == (0, 19)  # the image's outer half pixels: its edge pixels


def shaded(h, w, cx, cy, r, colour):
    """A sphere's or dome's footprint lit from above-left: its colour scaled by the cosine of
    the light on its surface (Lambert, plus ambient), so its edge is darker than its top.
    Returns the (H, W) bool footprint and (H, W, 3) float colours."""
    yy, xx = np.mgrid[0:h, 0:w]
    u, v = (xx - cx) / r, (yy - cy) / r
    inside = u * u + v * v <= 1.0
    nz = np.sqrt(np.clip(1.0 - u * u - v * v, 0.0, 1.0))
    light = np.array([-0.3, -0.3, 0.9]) / np.linalg.norm([-0.3, -0.3, 0.9])
    lam = np.clip(u * light[0] + v * light[1] + nz * light[2], 0.0, 1.0)
    return inside, (0.35 + 0.65 * lam)[..., None] * np.asarray(colour, float)


def render_shaded(h, w, foods, rng):
    """render()'s scene with shaded foods: foods is a list of (cx, cy, r, colour)."""
    img = np.full((h, w, 3), 110.0)
    img[disc(h, w, w // 2, h // 2, min(h, w) // 2 - 10)] = (225, 222, 215)
    masks = []
    for cx, cy, r, colour in foods:
        m, c = shaded(h, w, cx, cy, r, colour)
        img[m] = c[m]
        masks.append(m)
    img = cv2.GaussianBlur(img, (0, 0), 0.7) + rng.normal(0, 2.0, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8), masks


def test_a_shaded_food_seen_in_part_grows_to_its_darker_edge():
    # the instance covers the lit middle of a dome; the rest, most of the food, is its own
    # colour in shade, which must not become the background's colour
    rng = np.random.default_rng(7)
    h, w = 240, 320
    img, (dome,) = render_shaded(h, w, [(160, 120, 36, (70, 100, 200))], rng)
    partial = dome & disc(h, w, 156, 116, 22)
    m = cut_at_tap(img, (156, 116), partial)
    # the shaded rim blurs into the plate over a pixel or two of ~230 edge pixels: IoU >= 0.9
    assert m is not None and iou(m, dome) >= 0.9


def test_the_shaded_pieces_of_a_portion_join_the_tapped_one():
    rng = np.random.default_rng(8)
    h, w = 240, 320
    centres = ((150, 120), (172, 126), (156, 142))
    img, balls = render_shaded(h, w, [(x, y, 8, (90, 200, 190)) for x, y in centres], rng)
    m = cut_at_tap(img, (150, 120), balls[0])
    assert m is not None and iou(m, np.logical_or.reduce(balls)) >= 0.85


def test_a_shaded_food_is_like_its_own_colour_and_unlike_the_plate():
    # a sample from the lit top of a dome: the plate is not like it; of its shaded flanks, the
    # same colour in less light, those as lit as the sample's darker pixels are (a part of
    # them: enough to seed GrabCut, which decides the rest)
    rng = np.random.default_rng(10)
    h, w = 240, 320
    img, (dome,) = render_shaded(h, w, [(160, 120, 30, (200, 60, 40))], rng)
    lab = cv2.cvtColor(img, cv2.COLOR_RGB2LAB)
    top = dome & disc(h, w, 154, 114, 12)
    plate = disc(h, w, w // 2, h // 2, min(h, w) // 2 - 10) & ~disc(h, w, 160, 120, 33)
    alike = like_colour(lab, top, np.ones((h, w), bool))
    assert alike[top].mean() >= 0.95  # the sample's own pixels: the 99 % bound, less noise
    assert not alike[plate].any()
    near = dome & ~disc(h, w, 160, 120, 20) & disc(h, w, 160, 120, 27)  # the flanks, off the blurred rim
    assert alike[near].mean() >= 0.1
    assert not like_colour(lab, top & disc(h, w, 154, 114, 0), np.ones((h, w), bool)).any()  # 1 pixel


def test_a_region_of_the_foods_colour_running_out_of_the_searched_crop_is_not_seeded_as_food(monkeypatch):
    # a small food on a plate of nearly its colour that fills the view: the like-coloured plate
    # reaches where the search stops (pieces_reach radii beyond the guess) on every side, so it
    # is the plate, not the rest of the food, whatever the crop's size
    import server.pipeline.tap_cut as tap_cut

    seen = {}
    real = tap_cut.grabcut

    def spy(rgb, seeds, iterations, **kw):
        seen["seeds"] = seeds.copy()
        return real(rgb, seeds, iterations, **kw)

    monkeypatch.setattr(tap_cut, "grabcut", spy)
    rng = np.random.default_rng(0)
    for r in (8, 30):
        h, w = 400, 400
        food = disc(h, w, 200, 200, r)
        img = np.full((h, w, 3), 200.0)
        img[food] = (205, 200, 198)
        img = np.clip(img + rng.normal(0, 2.0, img.shape), 0, 255).astype(np.uint8)
        assert cut_at_tap(img, (200, 200), food) is not None
        seeds = seen["seeds"]
        ys, xs = np.nonzero(food)
        far = int(4.0 * np.sqrt(food.sum() / np.pi))
        g = food[max(0, ys.min() - far - 2) :, max(0, xs.min() - far - 2) :][: seeds.shape[0], : seeds.shape[1]]
        assert not ((seeds == cv2.GC_PR_FGD) & ~g).any(), r
