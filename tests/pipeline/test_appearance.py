"""A food's expected colours from its name, and an instance's colour."""

from __future__ import annotations

import cv2
import numpy as np

from server.pipeline.appearance import colour_distance, colour_region, expected_colours, instance_colour


def lab(rgb):
    px = np.array(rgb, np.float32).reshape(1, 1, 3) / 255.0
    return cv2.cvtColor(px, cv2.COLOR_RGB2LAB).reshape(3)


def test_names_as_participants_type_them_and_as_the_nutrient_table_writes_them():
    white, green, red = (235, 230, 215), (90, 140, 60), (210, 40, 35)
    for name, colour in [
        ("rice", white),
        ("Rice, white, long-grain, regular, enriched, cooked", white),
        ("green beans", green),
        ("Beans, snap, green, cooked, boiled, drained", green),  # every word present, any order
        ("Peppers, sweet, red, raw", red),  # the colour the name says, not every pepper's
        ("orange pepper", None),  # the pepper is the food, not the orange
    ]:
        expected = expected_colours(name)
        assert expected is not None, name
        if colour is not None:
            assert len(expected) == 1 and colour_distance(expected, lab(colour)) < 3, name
    assert len(expected_colours("orange pepper")) == 3  # red, green and yellow peppers: all of them
    assert expected_colours("tomatoes") is not None and expected_colours("strawberries") is not None  # plurals
    # the longer phrase wins: mashed potato is paler than a boiled one
    assert colour_distance(expected_colours("Potatoes, mashed"), lab((238, 222, 180))) < 3
    assert colour_distance(expected_colours("potatoes"), lab((225, 205, 150))) < 3
    for unknown in ("food 3", "", None, "tempeh", "soup"):
        assert expected_colours(unknown) is None, unknown


def test_a_name_holding_several_foods_expects_each_ones_colours():
    # Word order does not say which food a name is: the table puts a category first ("Fish,
    # salmon") and a participant the food last ("egg noodles"); each food's colours are expected.
    salmon, fish = lab((235, 135, 95)), lab((235, 225, 205))
    for name in ("Fish, salmon, Atlantic, farmed, cooked, dry heat", "salmon and cod"):
        expected = expected_colours(name)
        assert colour_distance(expected, salmon) < 3 and colour_distance(expected, fish) < 3, name
    pasta, carrot, cake = lab((232, 200, 140)), lab((235, 120, 35)), lab((190, 140, 90))
    assert colour_distance(expected_colours("egg noodles"), pasta) < 3
    expected = expected_colours("carrot cake")
    assert colour_distance(expected, cake) < 3 and colour_distance(expected, carrot) < 3
    # a colour that names a food is a colour beside another food
    assert colour_distance(expected_colours("orange chicken"), lab((240, 140, 30))) > 20
    # plurals of foods ending in -ie
    assert colour_distance(expected_colours("Cookies, chocolate chip"), lab((195, 145, 85))) < 3
    assert colour_distance(expected_colours("brownies"), lab((80, 50, 35))) < 3
    # a dish whose look the foods in its name do not give
    for dish in ("Soup, chicken noodle, canned", "apple pie", "Muffins, blueberry", "pasta with tomato sauce"):
        assert expected_colours(dish) is None, dish


def test_an_instance_colour_is_its_inner_pixels_median():
    rgb = np.zeros((60, 60, 3), np.uint8)
    mask = np.zeros((60, 60), bool)
    mask[10:50, 10:50] = True
    rgb[mask] = (60, 160, 50)
    rgb[10, 10:50] = (255, 255, 255)  # a bright edge row, blended with the plate
    seen = instance_colour(rgb, mask)
    assert np.allclose(seen, lab((60, 160, 50)), atol=0.5)
    assert instance_colour(rgb, np.zeros((60, 60), bool)) is None
    tiny = np.zeros((60, 60), bool)
    tiny[30, 30] = True  # too small to erode: all its pixels
    assert np.allclose(instance_colour(rgb, tiny), lab((60, 160, 50)), atol=0.5)


def test_distance_is_to_the_nearest_expected_colour_with_lightness_counted_half():
    expected = np.array([[50.0, 0.0, 0.0], [80.0, 20.0, 0.0]])
    assert colour_distance(expected, np.array([60.0, 0.0, 0.0])) == 5.0
    assert colour_distance(expected, np.array([80.0, 23.0, 4.0])) == 5.0


def test_the_one_region_of_a_colour_is_found_at_its_middle():
    rgb = np.full((60, 80, 3), 230, np.uint8)
    rgb[20:60, 0:30] = (110, 170, 70)  # on the image's edge, as where a plate runs off the frame
    within, peas = np.ones((60, 80), bool), expected_colours("peas")
    x, y = colour_region(rgb, peas, within, max_distance=25, min_area_px=200)
    # the deepest pixel of the 30 x 40 block is 15 px from its edges (within a pixel)
    assert 13.5 <= x <= 15.5 and 33.5 <= y <= 45.5
    assert colour_region(rgb, peas, within, max_distance=25, min_area_px=2000) is None  # too small
    # over a fifth of the dish has the colour: the dish's own
    assert colour_region(rgb, peas, within, max_distance=25, min_area_px=200, max_share=0.2) is None
    rgb[0:20, 50:80] = (110, 170, 70)  # a second region, over half the first's size: which is the food?
    assert colour_region(rgb, peas, within, max_distance=25, min_area_px=200) is None
    assert colour_region(rgb, peas, np.zeros((60, 80), bool), max_distance=25, min_area_px=1) is None
