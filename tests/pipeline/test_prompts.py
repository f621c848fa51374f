"""Prompted masks and the assignment of segmenter items to the participant's named items."""

from __future__ import annotations

import numpy as np
import pytest

from core.food_classes import GENERIC_FOOD
from server.pipeline.detections import Detection
from server.pipeline.prompts import NamedItem, assign_named_items, mask_from_prompt


def disc(h, w, cx, cy, r):
    yy, xx = np.mgrid[0:h, 0:w]
    return (xx - cx) ** 2 + (yy - cy) ** 2 <= r * r


def scene(rng):
    """Grey table, a white plate, a red and a green food disc (truth masks returned)."""
    h, w = 240, 320
    img = np.clip(np.full((h, w, 3), 110.0) + rng.normal(0, 4, (h, w, 3)), 0, 255)
    img[disc(h, w, 160, 120, 110)] = (230, 230, 225)
    red, green = disc(h, w, 120, 110, 30), disc(h, w, 210, 130, 25)
    img[red] = (200, 40, 30)
    img[green] = (60, 160, 50)
    img = np.clip(img + rng.normal(0, 3, img.shape), 0, 255).astype(np.uint8)
    return img, red, green


def iou(a, b):
    return (a & b).sum() / (a | b).sum()


def det(label, score, mask):
    ys, xs = np.nonzero(mask)
    return Detection(label, score, (float(xs.min()), float(ys.min()), float(xs.max() + 1), float(ys.max() + 1)), mask)


def test_mask_from_prompt_cuts_a_food_from_a_tap_or_a_box():
    img, red, green = scene(np.random.default_rng(0))
    # GrabCut on a flat-coloured disc against a white plate: the edge is exact to a pixel or
    # two (the disc's 30 px radius has ~190 edge pixels of ~2800), so IoU >= 0.9.
    m = mask_from_prompt(img, point=(120, 110))
    assert m is not None and iou(m, red) >= 0.9
    m = mask_from_prompt(img, box=(180, 100, 240, 160))
    assert m is not None and iou(m, green) >= 0.9
    probs = np.stack([red.astype(np.float32) * 0.9, green.astype(np.float32) * 0.8])
    assert np.array_equal(mask_from_prompt(img, point=(210, 130), probabilities=probs), green)
    with pytest.raises(ValueError, match="point"):
        mask_from_prompt(img)
    with pytest.raises(ValueError, match="outside"):
        mask_from_prompt(img, point=(400, 10))


def test_named_items_by_class_point_and_elimination():
    img, red, green = scene(np.random.default_rng(1))
    items = [det("rice", 0.8, red), det(GENERIC_FOOD, 0.6, green)]
    scores = [{"rice": 0.7, "egg": 0.2, GENERIC_FOOD: 0.1}, {GENERIC_FOOD: 0.8, "broccoli": 0.15}]
    known = {"rice", "egg", "broccoli"}
    # The participant says egg and lentils: egg is the model's second choice on the red food
    # (0.2 >= 0.1); lentils, a food it cannot name, go to the instance it calls "food".
    named = [NamedItem(0, "egg", "egg"), NamedItem(1, None, "lentils")]
    a = assign_named_items(named, items, scores, img, known_labels=known)
    assert [(x.item.index, x.detection_index, x.source) for x in a.assigned] == [(0, 0, "class"), (1, 1, "class")]
    assert a.assigned[0].probability == pytest.approx(0.2)
    assert not a.unassigned and not a.unclaimed
    # A tap decides over class scores.
    a = assign_named_items([NamedItem(0, "rice", "rice", point=(210, 130))], items, scores, img, known_labels=known)
    assert a.assigned[0].detection_index == 1 and a.assigned[0].source == "point"
    assert a.unclaimed == (0,)
    # Brownie on neither instance (probability 0): one item and one instance left -> elimination, flagged.
    a = assign_named_items(
        [NamedItem(0, "brownie", "brownie")], items[:1], scores[:1], img, known_labels=known | {"brownie"}
    )
    assert a.assigned[0].source == "elimination" and a.warnings


def test_an_item_the_segmenter_missed_is_cut_from_its_tap_or_reported():
    img, red, green = scene(np.random.default_rng(2))
    items = [det("rice", 0.8, red)]
    a = assign_named_items(
        [NamedItem(0, None, "peas", point=(210, 130)), NamedItem(1, "rice", "rice")],
        items,
        None,
        img,
        known_labels={"rice"},
    )
    cut = a.assigned[0]
    assert cut.source == "prompt" and cut.detection_index is None and iou(cut.detection.mask, green) >= 0.9
    assert cut.detection.label == GENERIC_FOOD and not (cut.detection.mask & red).any()
    assert a.assigned[1].detection_index == 0
    # Without the image no cut is possible: the item is reported with a way to recapture.
    a = assign_named_items([NamedItem(0, None, "peas", point=(210, 130))], items, None, None, known_labels={"rice"})
    assert not a.assigned and "point" in a.unassigned[0].warning and a.unclaimed == (0,)
    # Two unnamed candidates for one free-text item whose name says no colour: nothing is guessed.
    two = [det("rice", 0.8, red), det("rice", 0.7, green)]
    a = assign_named_items([NamedItem(0, None, "tempeh")], two, None, img, known_labels={"rice"})
    assert not a.assigned and len(a.unassigned) == 1


def test_two_unnamed_foods_are_not_guessed_apart():
    img, red, green = scene(np.random.default_rng(3))
    items = [det(GENERIC_FOOD, 0.8, red), det(GENERIC_FOOD, 0.7, green)]
    named = [NamedItem(0, None, "tempeh"), NamedItem(1, None, "seitan")]
    a = assign_named_items(named, items, None, img, known_labels={"rice"})
    # names that say no colour: nothing tells them apart, both are reported (tap to assign), both
    # instances stay the segmenter's
    assert not a.assigned and len(a.unassigned) == 2 and a.unclaimed == (0, 1)
    a = assign_named_items(
        [named[0], NamedItem(1, None, "seitan", point=(210, 130))], items, None, img, known_labels={"rice"}
    )
    assert [(x.item.index, x.detection_index, x.source) for x in a.assigned] == [(0, 0, "class"), (1, 1, "point")]


def test_one_instance_holding_two_taps_is_split_between_them():
    """The segmenter merged two touching foods into one instance; each tapped item gets its own."""
    rng = np.random.default_rng(3)
    h, w = 240, 320
    img = np.clip(np.full((h, w, 3), 110.0) + rng.normal(0, 4, (h, w, 3)), 0, 255)
    img[disc(h, w, 160, 120, 110)] = (230, 230, 225)
    left, right = disc(h, w, 135, 120, 30), disc(h, w, 190, 120, 30) & ~disc(h, w, 135, 120, 30)
    img[left], img[right] = (200, 40, 30), (60, 160, 50)
    img = np.clip(img + rng.normal(0, 3, img.shape), 0, 255).astype(np.uint8)
    merged = det(GENERIC_FOOD, 0.9, left | right)
    named = [NamedItem(0, None, "tomato", point=(125, 118)), NamedItem(1, None, "kiwi", point=(200, 122))]
    a = assign_named_items(named, [merged], None, img)
    got = {x.item.index: x for x in a.assigned}
    assert set(got) == {0, 1} and not a.unassigned
    assert iou(got[0].detection.mask, left) > 0.9
    assert iou(got[1].detection.mask, right) > 0.9
    assert not (got[0].detection.mask & got[1].detection.mask).any()


def test_a_tap_picks_the_instance_under_the_pixel_holding_it():
    # two instances meeting between columns 159 and 160: a tap at x = 159.6 is in pixel 160
    # (its centre is nearest), so on the right one, whether by mask or by probability map
    img, _, _ = scene(np.random.default_rng(4))
    h, w = img.shape[:2]
    cols = np.mgrid[0:h, 0:w][1]
    block = disc(h, w, 160, 120, 40)
    left, right = block & (cols < 160), block & (cols >= 160)
    a = assign_named_items(
        [NamedItem(0, None, "pear", point=(159.6, 120.0))],
        [det(GENERIC_FOOD, 0.8, left), det(GENERIC_FOOD, 0.8, right)],
    )
    assert a.assigned[0].detection_index == 1
    probs = np.stack([left.astype(np.float32), right.astype(np.float32)])
    assert np.array_equal(mask_from_prompt(img, point=(159.6, 120.0), probabilities=probs), right)
    assert np.array_equal(mask_from_prompt(img, point=(159.4, 120.0), probabilities=probs), left)


def test_named_foods_are_told_apart_by_their_colours():
    img, red, green = scene(np.random.default_rng(4))
    items = [det(GENERIC_FOOD, 0.8, red), det(GENERIC_FOOD, 0.7, green)]
    for names in (["peas", "Tomatoes, red, ripe, raw"], ["Tomatoes, red, ripe, raw", "peas"]):
        named = [NamedItem(i, None, n) for i, n in enumerate(names)]
        a = assign_named_items(named, items, None, img, known_labels={"rice"})
        got = {x.item.name: x.detection_index for x in a.assigned}
        assert got == {"peas": 1, "Tomatoes, red, ripe, raw": 0}
        assert {x.source for x in a.assigned} == {"appearance"} and not a.unassigned
    # One named food, two instances: the one of its colour; and a colour neither shows pairs with none.
    a = assign_named_items([NamedItem(0, None, "broccoli")], items, None, img, known_labels={"rice"})
    assert [(x.detection_index, x.source) for x in a.assigned] == [(1, "appearance")] and a.unclaimed == (0,)
    a = assign_named_items([NamedItem(0, None, "blueberries")], items, None, img, known_labels={"rice"})
    assert not a.assigned and len(a.unassigned) == 1


def test_two_foods_of_one_colour_are_not_told_apart_by_it():
    img, red, green = scene(np.random.default_rng(5))
    img[red] = img[green].mean(axis=0).astype(np.uint8)  # both discs green now
    items = [det(GENERIC_FOOD, 0.8, red), det(GENERIC_FOOD, 0.7, green)]
    named = [NamedItem(0, None, "peas"), NamedItem(1, None, "green beans")]
    a = assign_named_items(named, items, None, img, known_labels={"rice"})
    assert not a.assigned and len(a.unassigned) == 2
    # with a tap on one, the other is the one left
    named[0] = NamedItem(0, None, "peas", point=(210, 130))
    a = assign_named_items(named, items, None, img, known_labels={"rice"})
    assert [(x.item.index, x.detection_index) for x in a.assigned] == [(0, 1), (1, 0)]
    # A green food between peas and broccoli beside a blue one neither name is near: the blue
    # food is about 15 units nearer broccoli, which says nothing about which of them is green.
    img[red], img[green] = (60, 60, 110), (90, 145, 55)
    a = assign_named_items([NamedItem(0, None, "peas"), NamedItem(1, None, "broccoli")], items, None, img)
    assert not a.assigned and len(a.unassigned) == 2


def test_a_named_food_the_segmenter_missed_is_cut_where_its_colour_is_on_the_plate():
    img, red, green = scene(np.random.default_rng(6))
    plate = disc(240, 320, 160, 120, 110)
    items = [det(GENERIC_FOOD, 0.8, red)]  # the green food was missed
    named = [NamedItem(0, None, "tomato"), NamedItem(1, None, "Peas, green, frozen, cooked")]
    a = assign_named_items(named, items, None, img, known_labels={"rice"}, references=[plate])
    got = {x.item.index: x for x in a.assigned}
    assert got[0].detection_index == 0 and got[0].source == "appearance"
    assert got[1].detection_index is None and got[1].source == "appearance" and iou(got[1].detection.mask, green) > 0.9
    assert not (got[1].detection.mask & red).any() and not a.unassigned
    # Not looked for off the dishes, nor for a colour the plate itself shows (white rice on a white plate).
    a = assign_named_items(named, items, None, img, known_labels={"rice"})
    assert [x.item.index for x in a.assigned] == [0] and len(a.unassigned) == 1
    a = assign_named_items([NamedItem(0, None, "rice")], [], None, img, known_labels=set(), references=[plate])
    assert not a.assigned and len(a.unassigned) == 1
    # Two missed foods named of one colour and one region of it: which is it? Neither is cut,
    # whichever is named first; the dishes' masks may come in any dtype.
    for greens in (["lettuce", "peas"], ["peas", "lettuce"]):
        two = [named[0]] + [NamedItem(i + 1, None, n) for i, n in enumerate(greens)]
        a = assign_named_items(two, items, None, img, references=(plate.astype(np.uint8),))
        assert [x.item.index for x in a.assigned] == [0] and len(a.unassigned) == 2
    # Two regions of the colour: which one is the food? None is cut.
    two_green = img.copy()
    two_green[disc(240, 320, 120, 110, 30)] = img[green].mean(axis=0).astype(np.uint8)
    a = assign_named_items(named[1:], [], None, two_green, known_labels=set(), references=[plate])
    assert not a.assigned


def test_a_name_that_says_no_colour_could_be_any_instance():
    img, red, green = scene(np.random.default_rng(7))
    one = [det(GENERIC_FOOD, 0.8, red)]
    # tomato and tempeh, one red instance: it may well be the tempeh, so neither is given it
    named = [NamedItem(0, None, "tomato"), NamedItem(1, None, "tempeh")]
    a = assign_named_items(named, one, None, img, known_labels={"rice"})
    assert not a.assigned and len(a.unassigned) == 2
    # with a second, green instance the tempeh can take that one: the red is the tomato's, and
    # the tempeh gets the green one left by elimination (flagged)
    both = one + [det(GENERIC_FOOD, 0.7, green)]
    a = assign_named_items(named, both, None, img, known_labels={"rice"})
    got = [(x.item.index, x.detection_index, x.source) for x in a.assigned]
    assert got == [(0, 0, "appearance"), (1, 1, "elimination")] and a.warnings


def test_a_food_scored_below_the_threshold_is_claimed_by_its_colour_only():
    img, red, green = scene(np.random.default_rng(8))
    found, reserve = [det(GENERIC_FOOD, 0.8, red)], [det(GENERIC_FOOD, 0.2, green)]
    named = [NamedItem(0, None, "tomato"), NamedItem(1, None, "peas")]
    a = assign_named_items(named, found, None, img, known_labels={"rice"}, reserve=reserve)
    got = {x.item.index: x for x in a.assigned}
    assert got[0].detection_index == 0 and got[1].detection_index is None and got[1].source == "appearance"
    assert np.array_equal(got[1].detection.mask, green) and a.unclaimed == ()  # the reserve is never unclaimed
    # A name that says no colour does not take the reserve, not even by elimination.
    a = assign_named_items(
        [named[0], NamedItem(1, None, "tempeh")], found, None, img, known_labels={"rice"}, reserve=reserve
    )
    assert [x.item.index for x in a.assigned] == [0] and len(a.unassigned) == 1


def test_two_items_of_one_food_share_its_instances():
    img, red, green = scene(np.random.default_rng(9))
    other = disc(240, 320, 140, 170, 15)
    img[other] = img[red].mean(axis=0).astype(np.uint8)  # a second red food
    items = [det(GENERIC_FOOD, 0.8, red), det(GENERIC_FOOD, 0.7, green), det(GENERIC_FOOD, 0.6, other)]
    named = [NamedItem(0, None, "cherry tomatoes"), NamedItem(1, None, "peas"), NamedItem(2, None, "Cherry  Tomatoes")]
    a = assign_named_items(named, items, None, img, known_labels={"rice"})
    got = {x.item.index: x.detection_index for x in a.assigned}
    assert got[1] == 1 and {got[0], got[2]} == {0, 2} and not a.unassigned
    # two different foods of one colour are still not told apart
    named[2] = NamedItem(2, None, "strawberries")
    a = assign_named_items(named, items, None, img, known_labels={"rice"})
    assert [x.item.index for x in a.assigned if x.source == "appearance"] == [1]


def test_a_claim_by_colour_never_takes_a_tapped_items_regrown_pixels():
    img, red, green = scene(np.random.default_rng(10))
    left = red & (np.arange(red.shape[1])[None, :] < 120)
    found = [det(GENERIC_FOOD, 0.8, left), det(GENERIC_FOOD, 0.7, green)]
    reserve = [det(GENERIC_FOOD, 0.2, red & ~left)]  # the tapped food's other half, scored low
    named = [
        NamedItem(0, None, "tomato", point=(105, 110)),
        NamedItem(1, None, "peas"),
        NamedItem(2, None, "strawberries"),
    ]
    a = assign_named_items(named, found, None, img, known_labels={"rice"}, reserve=reserve)
    got = {x.item.index: x for x in a.assigned}
    assert iou(got[0].detection.mask, red) > 0.9  # the tap's re-cut grew over the reserve's half
    masks = [x.detection.mask for x in a.assigned]
    assert not any((m & o).any() for i, m in enumerate(masks) for o in masks[i + 1 :])
