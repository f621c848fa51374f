"""run_pipeline wiring: supplied masks vs the segmenter, hints reaching the nutrient lookup,
nutrients from the resolved row, stage timings, and the error without a segmenter."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from core.errors import ModelError
from core.foods import FoodRecord
from core.metadata import CaptureMetadata
from server.pipeline.decode import decode_capture
from server.pipeline.detections import Detection, Segmentation
from server.pipeline.masks import mask_box
from server.pipeline.nutrition import nutrients_for
from server.pipeline.run import run_pipeline
from tests.server.synthetic import BOX_VOLUME_ML, make_box_capture

BROWNIE = FoodRecord(
    ndb_number="18151",
    fdc_id=None,
    description="Brownie",
    energy_kcal_per_100g=405.0,
    protein_g_per_100g=4.8,
    fat_g_per_100g=16.3,
    carbohydrate_g_per_100g=63.9,
    density_g_per_ml=0.50,
    density_sd_g_per_ml=0.05,
    density_source="test row",
)


class RecordingFoods:
    def __init__(self):
        self.calls = []

    def resolve(self, label, ndb_number, fdc_id):
        self.calls.append((label, ndb_number, fdc_id))
        return BROWNIE if label == "brownie" else None

    def version(self):
        return "test-db 1"


class FixedSegmenter:
    """Returns the true box mask as one 'brownie' and the rest of the image as a 'plate'."""

    model_version = "fixed-1"

    def __init__(self, mask: np.ndarray):
        self.mask = mask

    def segment(self, rgb, hints):
        ys, xs = np.nonzero(self.mask)
        box = (float(xs.min()), float(ys.min()), float(xs.max() + 1), float(ys.max() + 1))
        plate = Detection(
            label="plate", score=0.99, box=(0.0, 0.0, float(rgb.shape[1]), float(rgb.shape[0])), mask=~self.mask
        )
        return Segmentation(
            items=(Detection(label="brownie", score=0.91, box=box, mask=self.mask),),
            references=(plate,),
            model_version=self.model_version,
        )


def _inputs(with_masks: bool, items=None):
    cap = make_box_capture(0, with_masks=with_masks)
    if items is not None:
        cap.metadata["items"] = items
    parts = {k: v[1] for k, v in cap.files.items()}
    return cap, decode_capture(CaptureMetadata.model_validate(cap.metadata), parts)


def test_supplied_masks_are_measured_and_priced():
    cap, inputs = _inputs(True, items=[{"label": "brownie", "ndb_number": "18151"}])
    foods = RecordingFoods()
    out = run_pipeline(inputs, foods=foods)
    (item,) = out.items
    assert foods.calls == [("brownie", "18151", None)]
    assert item.mask_index == 1 and item.score is None and item.label == "brownie"
    # Exact box seen through 160x90 depth: a few percent from edge pixels (see test_captures).
    assert item.volume_ml == pytest.approx(BOX_VOLUME_ML, rel=0.10)
    expected = nutrients_for(item.volume_ml, item.volume_ml_sd, BROWNIE)
    assert (item.mass_g, item.energy_kcal, item.protein_g) == (
        expected.mass_g,
        expected.energy_kcal,
        expected.protein_g,
    )
    assert out.nutrient_db_version == "test-db 1" and out.model_version is None
    assert set(out.timings_ms) == {
        "segment",
        "depth",
        "footprint",
        "condition",
        "support",
        "scale",
        "refine",
        "items",
        "layout",
        "nutrition",
        "artefacts",
    }
    assert out.totals()["volume_ml"] == item.volume_ml
    # The box is centred on the optical axis of a camera looking straight down, so its footprint
    # centroid is the foot of the camera on the plane (the frame's origin). 2 mm is well under a
    # depth pixel on the plate (2.7 mm at 0.40 m), which the box's edge pixels could shift it by.
    assert abs(item.plane_x_mm) < 2.0 and abs(item.plane_y_mm) < 2.0
    assert np.array_equal(out.artefacts.item_labels == 1, cap.masks.astype(bool))


def test_segmenter_items_carry_score_box_and_hint():
    cap, inputs = _inputs(False, items=[{"label": "brownie", "ndb_number": "18151"}])
    foods = RecordingFoods()
    out = run_pipeline(inputs, segmenter=FixedSegmenter(cap.masks.astype(bool)), foods=foods)
    (item,) = out.items
    # Segmenter items are numbered too (masks.png holds them by this index).
    assert item.mask_index == 1 and item.score == pytest.approx(0.91) and item.label == "brownie"
    assert item.box == (128.0, 96.0, 192.0, 144.0)  # the 80 x 60 mm box at 0.37 m, 300 px focal length
    assert foods.calls == [("brownie", "18151", None)]  # the client's hint picked the row
    assert out.model_version == "fixed-1"
    assert item.volume_ml == pytest.approx(BOX_VOLUME_ML, rel=0.10)


def test_unpriced_item_says_why():
    _, inputs = _inputs(True, items=[{"label": "unknown_food"}])
    (item,) = run_pipeline(inputs, foods=RecordingFoods()).items
    assert item.volume_ml is not None and item.mass_g is None and item.energy_kcal is None
    assert any("no nutrient row" in w for w in item.warnings)


def test_no_masks_and_no_segmenter_is_a_model_error():
    _, inputs = _inputs(False)
    with pytest.raises(ModelError, match="FOODVOL_MODEL_PATH"):
        run_pipeline(inputs)


def test_the_segmenters_path_measures_what_its_masks_measure():
    # The support plane and the plate's scale are found from where food can lie while the
    # segmenter's edge re-cuts run; the items then measure what they measure on the same masks
    # given directly (the plane moves by far less than a depth step).
    import dataclasses
    from pathlib import Path

    from client_sim.generate import make_capture
    from server.pipeline.run import measure_scene
    from server.pipeline.segment import OnnxSegmenter

    seg = OnnxSegmenter(Path(__file__).resolve().parents[2] / "models" / "foodseg.onnx")
    rng = np.random.default_rng(3)
    measured = 0
    for _ in range(3):
        cap = make_capture(rng, profile="typical", foods=["rice", "chicken_breast"])
        inputs = dataclasses.replace(cap.to_inputs(), masks=None, items=())
        out = run_pipeline(inputs, segmenter=seg)
        assert "refine" in out.timings_ms
        found = seg.segment(inputs.rgb)
        direct = measure_scene(
            inputs, [d.mask for d in found.items], [d.label for d in found.items], [d.mask for d in found.references]
        )
        for a, b in zip(out.items, direct.items):
            if a.volume_ml is not None and b.volume_ml:
                assert a.volume_ml == pytest.approx(b.volume_ml, rel=0.01)
                measured += 1
    assert measured >= 4


def test_a_capture_that_fails_before_its_items_drops_their_pending_re_cuts():
    import dataclasses

    from core.errors import DegenerateGeometry
    from server.pipeline.detections import PendingSegmentation, ScoredSegmentation

    cap, inputs = _inputs(False, items=[])  # no named items: the segmenter's own, started early
    fixed = FixedSegmenter(cap.masks.astype(bool))
    calls = []

    class Started(FixedSegmenter):
        def segment_started(self, rgb, hints):
            seg = fixed.segment(rgb, hints)
            return PendingSegmentation(
                references=seg.references,
                reach=seg.items[0].mask,
                finish=lambda: calls.append("finish") or ScoredSegmentation(seg, ({},)),
                cancel=lambda: calls.append("cancel"),
            )

    out = run_pipeline(inputs, segmenter=Started(fixed.mask))
    assert calls == ["finish"] and out.items[0].volume_ml == pytest.approx(BOX_VOLUME_ML, rel=0.10)
    calls.clear()
    no_depth = dataclasses.replace(inputs, depth_m=np.zeros_like(inputs.depth_m))
    with pytest.raises(DegenerateGeometry, match="no valid pixel"):
        run_pipeline(no_depth, segmenter=Started(fixed.mask))
    assert calls == ["cancel"]


def test_food_in_a_bowl_the_capture_does_not_declare_is_warned_about():
    cap, inputs = _inputs(False, items=[])

    class InBowl(FixedSegmenter):
        def segment(self, rgb, hints):
            seg = super().segment(rgb, hints)
            bowl = Detection(label="bowl", score=0.9, box=seg.items[0].box, mask=self.mask.copy())
            return Segmentation(items=seg.items, references=(bowl,), model_version=seg.model_version)

    warned = [w for w in run_pipeline(inputs, segmenter=InBowl(cap.masks.astype(bool))).quality.warnings if "bowl" in w]
    assert len(warned) == 1 and "POST /v1/bowls" in warned[0]
    plain = run_pipeline(inputs, segmenter=FixedSegmenter(cap.masks.astype(bool)))  # a plate: no such warning
    assert not [w for w in plain.quality.warnings if "bowl" in w]


def test_table_foods_named_without_a_tap_reach_their_instances_by_colour():
    cap, inputs = _inputs(False, items=[{"ndb_number": "11304"}, {"ndb_number": "11529"}])
    box = cap.masks.astype(bool)
    left, right = box.copy(), box.copy()
    xs = np.nonzero(box.any(axis=0))[0]
    middle = (xs.min() + xs.max()) // 2
    left[:, middle:], right[:, :middle] = False, False
    rgb = inputs.rgb.copy()
    rgb[left], rgb[right] = (205, 45, 40), (95, 165, 70)
    inputs = dataclasses.replace(inputs, rgb=rgb)

    class TwoUnnamed:
        model_version = "two-unnamed-1"
        labels = ("__background__", "rice", "plate", "food")

        def segment(self, rgb, hints):
            plate = Detection("plate", 0.99, (0.0, 0.0, float(rgb.shape[1]), float(rgb.shape[0])), ~box)
            foods = tuple(Detection("food", 0.8, mask_box(m), m) for m in (left, right))
            return Segmentation(items=foods, references=(plate,), model_version=self.model_version)

    peas = dataclasses.replace(BROWNIE, ndb_number="11304", description="Peas, green, raw")
    tomato = dataclasses.replace(BROWNIE, ndb_number="11529", description="Tomatoes, red, ripe, raw")

    class Table:
        def resolve(self, label, ndb_number, fdc_id):
            return {"11304": peas, "11529": tomato}.get(ndb_number)

        def version(self):
            return "test-db 1"

    out = run_pipeline(inputs, segmenter=TwoUnnamed(), foods=Table())
    first, second = out.items
    assert (first.food_description, second.food_description) == ("Peas, green, raw", "Tomatoes, red, ripe, raw")
    labels = out.artefacts.item_labels
    assert np.array_equal(labels == 1, right) and np.array_equal(labels == 2, left)  # each on its own colour
    assert all(any("colour" in w for w in item.warnings) for item in out.items)
