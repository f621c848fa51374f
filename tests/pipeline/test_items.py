"""The segment stage: supplied masks, the segmenter's own items, and items the participant names
(their words and taps are authoritative; one the server cannot find is reported, not dropped)."""

from __future__ import annotations

import numpy as np

from core.camera import Intrinsics
from server.pipeline.detections import Detection, Segmentation
from server.pipeline.inputs import CaptureInputs, ItemHint
from server.pipeline.items import find_items

K = Intrinsics(fx=500.0, fy=500.0, cx=160.0, cy=120.0, width=320, height=240)


def _disc(cx, cy, r=20):
    yy, xx = np.mgrid[0:240, 0:320]
    return (xx - cx) ** 2 + (yy - cy) ** 2 < r * r


class TwoFoods:
    """A segmenter that finds a rice heap (it knows rice) and something it cannot name."""

    model_version = "two-1"
    labels = ("__background__", "rice", "egg", "plate", "food")

    def segment(self, rgb, hints):
        rice, other = _disc(80, 120), _disc(240, 120)
        return Segmentation(
            items=(
                Detection("rice", 0.9, (60.0, 100.0, 100.0, 140.0), rice),
                Detection("food", 0.8, (220.0, 100.0, 260.0, 140.0), other),
            ),
            model_version=self.model_version,
        )


def _inputs(items):
    return CaptureInputs(rgb=np.full((240, 320, 3), 128, np.uint8), rgb_intrinsics=K, items=tuple(items))


def test_without_names_the_segmenter_items_are_its_own():
    found = find_items(_inputs([]), TwoFoods())
    assert [(i.mask_index, i.label, i.named) for i in found.items] == [(1, "rice", False), (2, "food", False)]


def test_named_items_keep_the_participants_words_and_take_the_instance_they_point_at():
    found = find_items(
        _inputs([ItemHint(label="spaghetti carbonara", point=(240.0, 120.0)), ItemHint(label="rice")]), TwoFoods()
    )
    first, second = found.items
    # A tap on the unnamed instance: the participant's free text names it, never the model's "food".
    assert (first.mask_index, first.label, first.named) == (1, "spaghetti carbonara", True)
    assert first.mask[120, 240] and not first.mask[120, 80]
    # The class the model knows goes to the instance most probable for it.
    assert (second.mask_index, second.label) == (2, "rice") and second.mask[120, 80]
    assert len(found.items) == 2  # nothing left unnamed


def test_a_named_item_that_is_not_found_is_reported_with_how_to_recapture():
    found = find_items(_inputs([ItemHint(label="rice"), ItemHint(label="egg"), ItemHint(label="tea")]), TwoFoods())
    by_label = {i.label: i for i in found.items}
    assert set(by_label) >= {"rice", "egg", "tea"}
    missing = [i for i in found.items if not i.mask.any()]
    assert missing and all(i.named and i.warnings for i in missing)
    assert all("tap" in w or "point" in w or "recapture" in w or "retake" in w for i in missing for w in i.warnings)
    # The order of the participant's list is kept: item k is items[k-1].
    assert [i.mask_index for i in found.items[:3]] == [1, 2, 3]


class TwoUnnamed:
    """A segmenter that finds a red and a green food and can name neither."""

    model_version = "two-unnamed-1"
    labels = ("__background__", "rice", "plate", "food")

    def segment(self, rgb, hints):
        return Segmentation(
            items=tuple(Detection("food", 0.8, (x - 20.0, 100.0, x + 20.0, 140.0), _disc(x, 120)) for x in (80, 240)),
            model_version=self.model_version,
        )


def test_table_foods_named_without_a_tap_are_told_apart_by_their_colours():
    img = np.full((240, 320, 3), 200, np.uint8)
    img[_disc(80, 120)] = (205, 45, 40)
    img[_disc(240, 120)] = (95, 165, 70)
    table = {"11529": "Tomatoes, red, ripe, raw, year round average", "11304": "Peas, green, raw"}
    asked = []

    def describe(ndb_number, fdc_id):
        asked.append(ndb_number)
        return table.get(ndb_number)

    inputs = CaptureInputs(
        rgb=img, rgb_intrinsics=K, items=(ItemHint(ndb_number="11304"), ItemHint(ndb_number="11529"))
    )
    peas, tomato = find_items(inputs, TwoUnnamed(), describe).items
    assert peas.mask[120, 240] and tomato.mask[120, 80] and sorted(asked) == ["11304", "11529"]
    assert all(i.named and any("colour" in w and "point" in w for w in i.warnings) for i in (peas, tomato))
    # Without the table's descriptions the numbers say nothing of colour: both reported, not guessed.
    unnamed = find_items(inputs, TwoUnnamed()).items
    assert not unnamed[0].mask.any() and not unnamed[1].mask.any()
