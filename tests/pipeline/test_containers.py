"""Plate and bowl rims as ellipses, outline regularisation, references the segmenter missed."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from server.pipeline.containers import Ellipse, fill_missing_references, find_ellipses, regularise_outline
from server.pipeline.detections import Detection


def plate_image(rng, cx=330.0, cy=250.0, a=180.0, b=130.0, angle=20.0):
    """A white elliptical plate with a darker well edge, a red food disc, on a noisy wood-brown table."""
    img = np.full((480, 640, 3), (120, 80, 50), np.uint8)
    img = np.clip(img + rng.normal(0, 6, img.shape), 0, 255).astype(np.uint8)
    cv2.ellipse(img, (int(cx), int(cy)), (int(a), int(b)), angle, 0, 360, (235, 235, 230), -1, cv2.LINE_AA)
    cv2.ellipse(img, (int(cx), int(cy)), (int(a * 0.75), int(b * 0.75)), angle, 0, 360, (215, 215, 210), 2, cv2.LINE_AA)
    food = np.zeros((480, 640), np.uint8)
    cv2.circle(food, (int(cx) - 30, int(cy) + 10), 50, 1, -1)
    img[food > 0] = (200, 40, 30)
    return img, food.astype(bool)


def test_find_ellipses_recovers_a_plate_rim():
    rng = np.random.default_rng(0)
    img, _ = plate_image(rng)
    found = find_ellipses(img)
    assert found, "no ellipse found on a clean plate"
    e = found[0]
    # The outermost rim is kept (not the well's edge); Canny on a 2x-reduced, blurred image
    # places the edge within ~2 px, so centre and axes within 4 px (axes are full lengths).
    assert e.center_px == pytest.approx((330, 250), abs=4)
    assert e.axes_px == pytest.approx((360, 260), abs=6)
    assert e.angle_deg == pytest.approx(20, abs=3)
    assert 0.8 <= e.support <= 1.0


def test_find_ellipses_on_a_plain_table_finds_nothing():
    rng = np.random.default_rng(1)
    img = np.clip(np.full((480, 640, 3), 120.0) + rng.normal(0, 8, (480, 640, 3)), 0, 255).astype(np.uint8)
    assert find_ellipses(img) == []
    with pytest.raises(ValueError, match="uint8"):
        find_ellipses(img.astype(np.float32))


def test_regularise_outline_fills_the_food_and_keeps_squares_square():
    h, w = 200, 300
    ell = Ellipse((150, 100), (200, 140), 0.0, 1.0).mask((h, w))
    food = np.zeros((h, w), bool)
    food[80:120, 120:180] = True
    out = regularise_outline(ell & ~food)  # the visible plate: a ring around the food
    assert (out ^ ell).sum() <= 0.01 * ell.sum()  # the ellipse refit: 1 % of pixels at the edge
    square = np.zeros((h, w), bool)
    square[40:160, 90:210] = True
    out = regularise_outline(square & ~food)
    assert np.array_equal(out, square)  # a square's hull is the square (an ellipse explains it less well)


def test_regularise_outline_keeps_the_largest_part_the_first_of_equal_ones():
    mask = np.zeros((60, 80), bool)
    mask[10:40, 5:30] = True  # 750 pixels
    mask[10:40, 45:70] = True  # as many, later in raster order
    mask[50:58, 5:70] = True  # fewer
    out = regularise_outline(mask)
    assert out[10:40, 5:30].all() and not out[:, 40:].any() and not out[50:].any()


def test_fill_missing_references_adds_a_plate_only_around_food():
    shape = (480, 640)
    plate = Ellipse((320, 240), (300, 220), 0.0, 0.9)
    round_food = Ellipse((320, 240), (100, 100), 0.0, 0.8)  # a round food is an ellipse too
    food = round_food.mask(shape)
    out = fill_missing_references([], [plate, round_food], [food], shape)
    assert [d.label for d in out] == ["plate"] and out[0].mask.sum() == plate.mask(shape).sum()
    existing = Detection("plate", 0.9, (170, 130, 470, 350), plate.mask(shape))
    assert fill_missing_references([existing], [plate], [food], shape) == [existing]
    assert fill_missing_references([], [plate], [], shape) == []  # an empty dish is not reported
