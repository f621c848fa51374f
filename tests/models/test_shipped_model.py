"""The shipped segmenter (models/foodseg.onnx) on fixed simulated scenes and on real photos.

The scenes are rendered by client_sim with seeds that the training and held-out caches do not
use. The real photos are the two Nutrition5k captures (masks made by bench/nutrition5k_masks.py,
photos in ../shared/data) and scikit-image's coffee photo (bench/coffee_masks.py). The full
held-out figures are in models/MODEL_CARD.md and come from `foodvol model eval` and the
benches; this test guards the shipped file against regressions on a handful.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from core.food_classes import AGNOSTIC_LABELS, GENERIC_FOOD
from models.data import read_coco, render_sample
from models.evaluate import evaluate
from server.pipeline.segment import OnnxSegmenter

ROOT = Path(__file__).resolve().parents[2]
MODEL = ROOT / "models" / "foodseg.onnx"


@pytest.fixture(scope="module")
def segmenter():
    # The model's own threshold (its metadata, chosen on a validation split), as the server uses it.
    return OnnxSegmenter(MODEL, intra_op_threads=1)


@pytest.fixture(scope="module")
def scenes():
    rng = np.random.default_rng([2026, 12, 13])
    return [render_sample(rng, "typical", AGNOSTIC_LABELS) for _ in range(10)]


def test_shipped_file_is_small_and_self_describing(segmenter):
    assert MODEL.stat().st_size <= 20e6
    # v4 and later are class-agnostic: the v3 labels plus the generic "food" (ids 0-14 unchanged)
    assert segmenter.labels == AGNOSTIC_LABELS
    assert json.loads((MODEL.parent / "labels.json").read_text()) == list(AGNOSTIC_LABELS)
    assert segmenter.model_version.startswith("foodseg-")
    assert segmenter.score_threshold_source == "model metadata"
    assert 0.05 <= segmenter.score_threshold <= 0.95


def test_shipped_model_on_fixed_scenes(segmenter, scenes):
    metrics = evaluate(segmenter, scenes, AGNOSTIC_LABELS)["food"]
    assert metrics["n_instances"] >= 10
    # Held-out (200 fresh scenes, seed 5), as served: v5 mean IoU 0.94, class accuracy 0.95
    # (it says "food" when unsure), 0.01 false positives per image; v4 0.92 / 0.85, v3 0.95 /
    # 0.97 (MODEL_CARD.md). These 10 scenes hold 14 instances: v4 measured IoU 0.92 and 13 of 14
    # named right, v3 0.95 and 14 of 14. One missed item moves the mean IoU by ~0.07 and one
    # confusion the accuracy by ~0.07, so the bounds allow one of either (and two false
    # positives in all), and fail a broken, swapped or untrained file.
    assert metrics["mean_iou"] >= 0.86
    assert metrics["class_accuracy"] >= 0.85
    assert metrics["false_pos_per_image"] <= 0.2


def _nutrition5k_photos() -> Path:
    for base in (ROOT.parent, ROOT.parent.parent):
        if (base / "shared" / "data" / "nutrition5k-samples").is_dir():
            return base / "shared" / "data" / "nutrition5k-samples"
    raise FileNotFoundError("../shared/data/nutrition5k-samples not found beside the checkout")


def test_shipped_model_on_real_photos(segmenter):
    import skimage

    labels = AGNOSTIC_LABELS
    n5k, _ = read_coco(ROOT / "tests/data/nutrition5k/instances.json", _nutrition5k_photos(), labels, GENERIC_FOOD)
    coffee, _ = read_coco(
        ROOT / "tests/data/skimage_coffee/instances.json", Path(skimage.__file__).parent / "data", labels, GENERIC_FOOD
    )
    m = evaluate(segmenter, n5k + coffee, labels)
    # Class-agnostic, 5 foods and 5 dishes in 3 photos: v5 finds 5 of the foods (v4.2: 4, v3: 1),
    # food pixel IoU 0.74 (v4.2: 0.48, v3: 0.23), and 3 of the dishes with the rim ellipses (v4.2: 4).
    # Each item is 20 % of its figure, so the food bounds allow one item less and fail v3; the
    # dishes' bound is the real-photo bar (60 %), which v5 meets with none to spare.
    assert m["food"]["recall_50"] >= 0.6
    assert m["food"]["pixel_iou"] >= 0.4
    assert m["reference"]["recall_50"] >= 0.6
