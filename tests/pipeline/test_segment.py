"""OnnxSegmenter: the runtime path on real ONNX files made during the test.

Two kinds of model:
- a randomly initialised FoodSeg network exported with models.export (the shipped format),
  for the I/O contract, metadata, labels.json fallback and thread safety;
- small hand-built ONNX graphs whose outputs are known constants in torchvision's format,
  for the post-processing (thresholds, tiny items, references, duplicates, hints).
"""

from __future__ import annotations

import json
import shutil
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import onnx
import pytest
import torch
from onnx import TensorProto, helper, numpy_helper

from core.errors import InvalidInput, ModelError
from core.food_classes import LABELS
from models.export import export_onnx
from models.net import FoodSegConfig, FoodSegNet
from server.pipeline.inputs import ItemHint
from server.pipeline.segment import OnnxSegmenter

H, W = 120, 160


@pytest.fixture(scope="module", params=["features", "input"])
def random_model(request, tmp_path_factory):
    """A random FoodSeg export with its masks on the mask features' grid (the default) or
    upsampled to the input inside the graph (torchvision's contract): the server reads both."""
    torch.manual_seed(0)
    torch.set_num_threads(1)
    cfg = FoodSegConfig(input_h=96, input_w=128, max_detections=10)
    path = tmp_path_factory.mktemp("random") / "foodseg.onnx"
    full = request.param == "input"
    export_onnx(FoodSegNet(cfg).eval(), path, model_version="random-test", check_size=(H, W), full_size_masks=full)
    return path


def disc(cx: float, cy: float, r: float, h: int = H, w: int = W) -> np.ndarray:
    yy, xx = np.mgrid[0:h, 0:w]
    return ((xx - cx) ** 2 + (yy - cy) ** 2 <= r * r).astype(np.float32)


def constant_model(
    path, dets, *, labels=LABELS, names=("boxes", "labels", "scores", "masks"), fixed_hw=None, class_scores=None
):
    """Write an ONNX graph that ignores its image and returns `dets` in torchvision's format.

    dets : list of (class_id, score, mask (h, w) float32 probabilities)
    class_scores : optional (n, len(labels)) float32, written as the fifth output `class_scores`
    """
    h, w = fixed_hw or (H, W)
    n = len(dets)
    masks = (
        np.stack([m for _, _, m in dets]).reshape(n, 1, h, w).astype(np.float32)
        if n
        else np.zeros((0, 1, h, w), np.float32)
    )
    boxes = np.zeros((n, 4), np.float32)
    for i, (_, _, m) in enumerate(dets):
        ys, xs = np.nonzero(m >= 0.5)
        boxes[i] = (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1)
    values = {
        names[0]: boxes,
        names[1]: np.array([c for c, _, _ in dets], np.int64),
        names[2]: np.array([s for _, s, _ in dets], np.float32),
        names[3]: masks,
    }
    if class_scores is not None:
        values["class_scores"] = np.asarray(class_scores, np.float32)
    nodes = [helper.make_node("Constant", [], [k], value=numpy_helper.from_array(v, k)) for k, v in values.items()]
    dims = [3, h, w] if fixed_hw else [3, "height", "width"]
    graph = helper.make_graph(
        nodes,
        "constant",
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, dims)],
        [helper.make_tensor_value_info(k, numpy_helper.from_array(v).data_type, v.shape) for k, v in values.items()],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    if labels is not None:
        entry = model.metadata_props.add()
        entry.key, entry.value = "labels", json.dumps(list(labels))
    onnx.save(model, str(path))
    return path


def rgb_image(h: int = H, w: int = W) -> np.ndarray:
    return np.random.default_rng(0).integers(0, 256, (h, w, 3), dtype=np.uint8)


def cls(name: str) -> int:
    return LABELS.index(name)


def test_random_model_contract_and_metadata(random_model):
    seg = OnnxSegmenter(random_model, score_threshold=0.0, mask_threshold=0.5, min_area_px=0)
    assert seg.labels == LABELS
    assert seg.model_version == "random-test"
    assert json.loads(seg.metadata["input_size"]) == [96, 128]
    # The raw outputs follow torchvision's export at any input size; masks at the input's size
    # or on the mask features' grid (stride 2 of the internal 96x128).
    full = seg.metadata["mask_size"] == "input"
    for h, w in ((H, W), (90, 160)):
        image = np.random.default_rng(1).random((3, h, w), dtype=np.float32)
        boxes, labels, scores, masks = seg._session.run(None, {"image": image})
        assert boxes.shape == (10, 4) and labels.shape == (10,) and scores.shape == (10,)
        assert masks.shape == ((10, 1, h, w) if full else (10, 1, 48, 64))
        assert 0 <= boxes[:, [0, 2]].min() and boxes[:, [0, 2]].max() <= w and boxes[:, [1, 3]].max() <= h
        assert labels.dtype == np.int64 and labels.min() >= 1 and labels.max() < len(LABELS)
        assert 0.0 <= masks.min() and masks.max() <= 1.0
    result = seg.segment(rgb_image())
    for det in result.items + result.references:
        assert det.mask.shape == (H, W) and det.mask.dtype == bool
        x0, y0, x1, y1 = det.box
        assert 0 <= x0 <= x1 <= W and 0 <= y0 <= y1 <= H
        assert det.label in LABELS[1:]
    assert {d.label for d in result.references} <= {"plate", "bowl"}
    assert not {d.label for d in result.items} & {"plate", "bowl"}
    assert result.model_version == "random-test"


def test_random_model_is_thread_safe(random_model):
    seg = OnnxSegmenter(random_model, score_threshold=0.0, min_area_px=0)
    images = [np.random.default_rng(i).integers(0, 256, (H, W, 3), dtype=np.uint8) for i in range(4)]
    serial = [seg.segment(im) for im in images]
    with ThreadPoolExecutor(max_workers=4) as pool:
        parallel = list(pool.map(seg.segment, images * 2))
    for a, b in zip(serial * 2, parallel):
        assert [d.label for d in a.items] == [d.label for d in b.items]
        assert all(np.array_equal(x.mask, y.mask) for x, y in zip(a.items, b.items))


def test_labels_json_fallback_and_hash_version(random_model, tmp_path):
    model = onnx.load(str(random_model))
    del model.metadata_props[:]
    bare = tmp_path / "bare.onnx"
    onnx.save(model, str(bare))
    with pytest.raises(ModelError, match="labels.json"):
        OnnxSegmenter(bare)
    names = ["__background__"] + [f"class_{i}" for i in range(1, len(LABELS))]
    (tmp_path / "labels.json").write_text(json.dumps(names))
    seg = OnnxSegmenter(bare)
    assert seg.labels == tuple(names)
    assert seg.model_version.startswith("bare-sha256:")
    (tmp_path / "labels.json").write_text("{not json")
    with pytest.raises(ModelError, match="not valid JSON"):
        OnnxSegmenter(bare)


def test_missing_file_and_bad_input(random_model, tmp_path):
    with pytest.raises(ModelError, match="FOODVOL_MODEL_PATH"):
        OnnxSegmenter(tmp_path / "nope.onnx")
    seg = OnnxSegmenter(random_model)
    with pytest.raises(InvalidInput, match="uint8"):
        seg.segment(np.zeros((H, W, 3), np.float32))
    with pytest.raises(InvalidInput, match=r"\(H, W, 3\)"):
        seg.segment(np.zeros((H, W), np.uint8))


def test_thresholds_tiny_items_and_references(tmp_path):
    rice = disc(40, 60, 15)  # 709 px
    crumb = disc(120, 30, 4)  # 49 px: below min_area_px
    plate = disc(80, 60, 55) - rice  # the visible plate around the rice
    faint = disc(120, 90, 12)  # below score_threshold
    path = constant_model(
        tmp_path / "c.onnx",
        [
            (cls("rice"), 0.9, rice),
            (cls("plate"), 0.8, plate),
            (cls("egg"), 0.7, crumb),
            (cls("egg"), 0.3, faint),
        ],
    )
    seg = OnnxSegmenter(path, score_threshold=0.5, min_area_px=100)
    out = seg.segment(rgb_image())
    assert [d.label for d in out.items] == ["rice"]
    assert [d.label for d in out.references] == ["plate"]
    assert np.array_equal(out.items[0].mask, rice > 0.5)
    assert out.items[0].box == (25.0, 45.0, 56.0, 76.0)
    assert out.items[0].score == pytest.approx(0.9, abs=1e-6)
    # Lowering the thresholds brings the crumb and the faint item back.
    out = OnnxSegmenter(path, score_threshold=0.2, min_area_px=10).segment(rgb_image())
    assert sorted(d.label for d in out.items) == ["egg", "egg", "rice"]


def test_duplicates_and_hints(tmp_path):
    blob = disc(60, 60, 20)
    near_same = disc(61, 60, 20)  # IoU about 0.97 with blob: the same object
    path = constant_model(
        tmp_path / "d.onnx",
        [
            (cls("mashed_potatoes"), 0.8, blob),
            (cls("oatmeal"), 0.4, near_same),
            (cls("tea"), 0.05, near_same),
        ],
    )
    seg = OnnxSegmenter(path, score_threshold=0.5, alternative_threshold=0.1)
    plain = seg.segment(rgb_image())
    assert [d.label for d in plain.items] == ["mashed_potatoes"]  # one object, not three
    hinted = seg.segment(rgb_image(), (ItemHint(label="oatmeal"),))
    assert [d.label for d in hinted.items] == ["oatmeal"]
    assert hinted.items[0].score == pytest.approx(0.4, abs=1e-6)
    # An alternative below alternative_threshold cannot be chosen, and a hint that names
    # the best class already changes nothing.
    assert [d.label for d in seg.segment(rgb_image(), (ItemHint(label="tea"),)).items] == ["mashed_potatoes"]
    assert [d.label for d in seg.segment(rgb_image(), (ItemHint(label="mashed_potatoes"),)).items] == [
        "mashed_potatoes"
    ]


def test_empty_output_positional_names_and_fixed_size(tmp_path):
    empty = constant_model(tmp_path / "e.onnx", [])
    assert OnnxSegmenter(empty).segment(rgb_image()).items == ()
    # Outputs named otherwise are taken in torchvision's order.
    odd = constant_model(tmp_path / "o.onnx", [(cls("egg"), 0.9, disc(80, 60, 20))], names=("a", "b", "c", "d"))
    assert [d.label for d in OnnxSegmenter(odd).segment(rgb_image()).items] == ["egg"]
    # A fixed-size model at half resolution: masks and boxes come back at rgb resolution.
    fixed = constant_model(tmp_path / "f.onnx", [(cls("egg"), 0.9, disc(40, 30, 10, 60, 80))], fixed_hw=(60, 80))
    # (Edge refinement off: on a noise image it would re-cut the resized mask's edges.)
    det = OnnxSegmenter(fixed, min_area_px=0, refine_iterations=0).segment(rgb_image()).items[0]
    assert det.mask.shape == (H, W)
    # Area scales by 4; bilinear resizing moves the edge by under a pixel (tolerance 8 %).
    assert det.mask.sum() == pytest.approx(4 * disc(40, 30, 10, 60, 80).sum(), rel=0.08)
    assert det.box == pytest.approx((60.0, 40.0, 102.0, 82.0), abs=1e-6)
    wrong = constant_model(tmp_path / "w.onnx", [(len(LABELS) + 3, 0.9, disc(80, 60, 20))])
    with pytest.raises(ModelError, match="label names"):
        OnnxSegmenter(wrong).segment(rgb_image())


def test_copy_keeps_metadata(random_model, tmp_path):
    # The metadata travels with the file: a copy elsewhere needs no labels.json.
    copy = tmp_path / "moved.onnx"
    shutil.copy(random_model, copy)
    assert OnnxSegmenter(copy).labels == LABELS


# ---------------------------------------------------------------------------- the model's own threshold


def test_score_threshold_comes_from_the_model_unless_given(tmp_path):
    from models.export import set_metadata

    strong, medium, weak = disc(30, 40, 12), disc(80, 60, 12), disc(130, 80, 12)  # disjoint
    path = constant_model(
        tmp_path / "t.onnx", [(cls("rice"), 0.9, strong), (cls("egg"), 0.4, medium), (cls("brownie"), 0.25, weak)]
    )
    # No metadata: the default 0.5 keeps only the strong item.
    seg = OnnxSegmenter(path)
    assert (seg.score_threshold, seg.score_threshold_source) == (0.5, "default")
    assert [d.label for d in seg.segment(rgb_image()).items] == ["rice"]
    # The file recommends 0.3: the medium item is found, the weak one is not.
    set_metadata(path, {"score_threshold": "0.3"})
    seg = OnnxSegmenter(path)
    assert (seg.score_threshold, seg.score_threshold_source) == (0.3, "model metadata")
    assert [d.label for d in seg.segment(rgb_image()).items] == ["rice", "egg"]
    assert seg.labels == LABELS  # set_metadata kept the other entries
    # The caller (the server's FOODVOL_SCORE_THRESHOLD) overrides the file.
    seg = OnnxSegmenter(path, score_threshold=0.2)
    assert seg.score_threshold_source == "caller"
    assert [d.label for d in seg.segment(rgb_image()).items] == ["rice", "egg", "brownie"]
    for bad in ("1.5", "high", "nan"):
        set_metadata(path, {"score_threshold": bad})
        with pytest.raises(ModelError, match="score_threshold.*0..1"):
            OnnxSegmenter(path)
    with pytest.raises(ValueError, match="score_threshold must be in 0..1"):
        OnnxSegmenter(path, score_threshold=-0.1)


def test_a_models_score_floor_is_read_and_a_lower_threshold_warned(tmp_path, caplog):
    from models.export import set_metadata

    path = constant_model(tmp_path / "f.onnx", [(cls("rice"), 0.9, disc(30, 40, 12))])
    set_metadata(path, {"score_floor": "0.1"})
    with caplog.at_level("WARNING", logger="server.pipeline.segment"):
        assert OnnxSegmenter(path, score_threshold=0.3).score_floor == 0.1
    assert not caplog.records
    with caplog.at_level("WARNING", logger="server.pipeline.segment"):
        OnnxSegmenter(path, score_threshold=0.3, alternative_threshold=0.05)
    assert "below 0.1" in caplog.text and "--score-floor" in caplog.text
    for bad in ("low", "nan", "2"):
        set_metadata(path, {"score_floor": bad})
        with pytest.raises(ModelError, match="score_floor.*0..1"):
            OnnxSegmenter(path)


def test_settings_score_threshold_defaults_to_the_models(monkeypatch):
    from server.settings import Settings

    monkeypatch.delenv("FOODVOL_SCORE_THRESHOLD", raising=False)
    assert Settings().score_threshold is None
    monkeypatch.setenv("FOODVOL_SCORE_THRESHOLD", "0.35")
    assert Settings().score_threshold == 0.35
    monkeypatch.setenv("FOODVOL_SCORE_THRESHOLD", "2")
    with pytest.raises(ValueError, match="less than or equal to 1"):
        Settings()


def test_choose_score_threshold_on_known_outputs(tmp_path):
    from models.data import InstanceSample
    from models.evaluate import choose_score_threshold

    rice = disc(40, 60, 15)
    spurious = disc(120, 60, 15)  # no food there
    path = constant_model(tmp_path / "v.onnx", [(cls("rice"), 0.4, rice), (cls("egg"), 0.2, spurious)])
    sample = InstanceSample(rgb_image(), (rice > 0.5)[None], np.array([cls("rice")], np.int64))
    seg = OnnxSegmenter(path, min_area_px=0)
    best, rows = choose_score_threshold(seg, [sample], LABELS, candidates=(0.1, 0.2, 0.3, 0.4, 0.5))
    by_t = {r["threshold"]: r["matched_iou"] for r in rows}
    # Matched IoU = paired IoU / (ground truth + false positives): with the spurious egg 1/2,
    # the rice alone 1/1, nothing found 0/1. Ties (0.3, 0.4) go to the higher threshold.
    assert by_t == pytest.approx({0.1: 0.5, 0.2: 0.5, 0.3: 1.0, 0.4: 1.0, 0.5: 0.0})
    assert best == 0.4
    assert seg.score_threshold == 0.5  # the sweep leaves the segmenter as it was
    with pytest.raises(ValueError, match="validation samples"):
        choose_score_threshold(seg, [], LABELS)


# ---------------------------------------------------------------------------- edge refinement


def test_edge_refinement_snaps_a_blocky_mask_to_the_object():
    import cv2

    from server.pipeline.segment import refine_edges

    food = disc(80, 60, 22) > 0.5
    rgb = np.full((H, W, 3), (235, 235, 230), np.uint8)  # a white plate
    rgb[food] = (200, 120, 40)  # an orange food
    rgb = np.clip(rgb + np.random.default_rng(1).normal(0, 4, rgb.shape), 0, 255).astype(np.uint8)
    # The model's view: 4-pixel cells, shifted by 3 pixels, upsampled bilinearly (blocky, soft edges).
    cells = cv2.resize(np.roll(food, 3, axis=1).astype(np.float32), (W // 4, H // 4), interpolation=cv2.INTER_AREA)
    prob = cv2.resize(cells, (W, H), interpolation=cv2.INTER_LINEAR)

    def iou(a, b):
        return (a & b).sum() / (a | b).sum()

    before = iou(prob >= 0.5, food)
    after = iou(refine_edges(rgb, prob, 1), food)
    # Two colours 100+ levels apart with 4-level noise: the cut follows the colour edge, to
    # within the pixels the sure-food / sure-background seeds pin down (the 3-pixel shift puts
    # some plate in the sure-food core, so not exactly 1).
    assert before < 0.9 and after >= 0.95
    assert refine_edges(rgb, np.full((H, W), 0.6, np.float32), 1) is None  # no sure food, no sure background
    # The same capture cuts the same each time, on any thread.
    with ThreadPoolExecutor(max_workers=3) as pool:
        again = list(pool.map(lambda _: refine_edges(rgb, prob, 1), range(3)))
    assert all(np.array_equal(a, refine_edges(rgb, prob, 1)) for a in again)


def test_segment_refines_food_but_not_references_and_can_be_turned_off(tmp_path):
    import cv2

    food = disc(60, 60, 18) > 0.5
    plate = (disc(80, 60, 55) > 0.5) & ~food
    rgb = np.full((H, W, 3), 90, np.uint8)  # a dark table
    rgb[plate] = (235, 235, 230)
    rgb[food] = (60, 150, 60)

    def blur(m):
        """The model's view: 3 pixels too wide, with soft edges."""
        wide = cv2.dilate(m.astype(np.uint8), np.ones((7, 7), np.uint8))
        return cv2.GaussianBlur(wide.astype(np.float32), (0, 0), 2)

    path = constant_model(tmp_path / "r.onnx", [(cls("broccoli"), 0.9, blur(food)), (cls("plate"), 0.8, blur(plate))])
    on = OnnxSegmenter(path, score_threshold=0.5, min_area_px=0).segment(rgb)
    off = OnnxSegmenter(path, score_threshold=0.5, min_area_px=0, refine_iterations=0).segment(rgb)
    assert np.array_equal(off.items[0].mask, blur(food) >= 0.5)
    assert (on.items[0].mask & food).sum() / (on.items[0].mask | food).sum() > (off.items[0].mask & food).sum() / (
        off.items[0].mask | food
    ).sum()
    assert np.array_equal(on.references[0].mask, off.references[0].mask)  # plates and bowls are left alone
    ys, xs = np.nonzero(on.items[0].mask)
    assert on.items[0].box == (xs.min(), ys.min(), xs.max() + 1.0, ys.max() + 1.0)  # the box follows the new mask
    with pytest.raises(ValueError, match="refine_iterations"):
        OnnxSegmenter(path, refine_iterations=-1)


def test_segment_started_gives_the_references_and_a_reach_that_holds_every_final_mask(tmp_path):
    import cv2

    food = [disc(45, 60, 14) > 0.5, disc(100, 55, 16) > 0.5]
    plate = (disc(75, 60, 58) > 0.5) & ~(food[0] | food[1])
    rgb = np.full((H, W, 3), 90, np.uint8)
    rgb[plate] = (235, 235, 230)
    rgb[food[0]], rgb[food[1]] = (60, 150, 60), (180, 120, 40)

    def blur(m):
        wide = cv2.dilate(m.astype(np.uint8), np.ones((7, 7), np.uint8))
        return cv2.GaussianBlur(wide.astype(np.float32), (0, 0), 2)

    dets = [
        (cls("broccoli"), 0.9, blur(food[0])),
        (cls("brownie"), 0.85, blur(food[1])),
        (cls("plate"), 0.8, blur(plate)),
    ]
    seg = OnnxSegmenter(constant_model(tmp_path / "s.onnx", dets), score_threshold=0.5, min_area_px=0)
    pending = seg.segment_started(rgb)
    whole = seg.segment_scored(rgb)
    assert [d.mask.sum() for d in pending.references] == [d.mask.sum() for d in whole.segmentation.references]
    done = pending.result()
    assert pending.result() is done  # the re-cuts are waited for once
    assert len(done.segmentation.items) == 2
    for a, b in zip(done.segmentation.items, whole.segmentation.items):
        assert np.array_equal(a.mask, b.mask)
        assert not (a.mask & ~pending.reach).any()  # the re-cut stayed inside the reach
    assert pending.reach.sum() > sum(d.mask.sum() for d in done.segmentation.items)  # and the reach is wider


def test_settings_refine_iterations_reach_the_servers_segmenter(monkeypatch):
    from server.app import _load_segmenter
    from server.settings import Settings

    monkeypatch.setenv("FOODVOL_REFINE_ITERATIONS", "0")
    segmenter, why = _load_segmenter(Settings())
    assert why is None and segmenter.refine_iterations == 0
    monkeypatch.setenv("FOODVOL_REFINE_ITERATIONS", "-1")
    with pytest.raises(ValueError, match="greater than or equal to 0"):
        Settings()


def test_class_scores_name_a_generic_food_from_a_hint_and_reach_segment_scored(tmp_path):
    from core.food_classes import AGNOSTIC_LABELS, GENERIC_FOOD

    food = AGNOSTIC_LABELS.index(GENERIC_FOOD)
    scores = np.zeros((2, len(AGNOSTIC_LABELS)), np.float32)
    scores[0, food], scores[0, AGNOSTIC_LABELS.index("egg")], scores[0, AGNOSTIC_LABELS.index("rice")] = 0.6, 0.3, 0.1
    scores[1, food], scores[1, AGNOSTIC_LABELS.index("broccoli")] = 0.95, 0.05
    path = constant_model(
        tmp_path / "agn.onnx",
        [(food, 0.9, disc(40, 60, 20)), (food, 0.8, disc(110, 60, 20))],
        labels=AGNOSTIC_LABELS,
        class_scores=scores,
    )
    seg = OnnxSegmenter(path, score_threshold=0.5, min_area_px=0, refine_iterations=0)
    out = seg.segment_scored(rgb_image())
    assert [d.label for d in out.segmentation.items] == [GENERIC_FOOD, GENERIC_FOOD]
    assert out.item_class_scores[0]["egg"] == pytest.approx(0.3) and out.item_class_scores[1][
        GENERIC_FOOD
    ] == pytest.approx(0.95)
    # The client names egg: the model's 0.3 for egg (>= alternative_threshold 0.1) makes the
    # first item an egg; broccoli at 0.05 is below it, so the second stays generic food.
    hinted = seg.segment(rgb_image(), (ItemHint(label="egg"), ItemHint(label="broccoli")))
    assert [d.label for d in hinted.items] == ["egg", GENERIC_FOOD]


def test_reference_masks_become_whole_outlines(tmp_path):
    plate = disc(80, 60, 50)
    food = disc(80, 60, 25)
    path = constant_model(tmp_path / "ring.onnx", [(cls("plate"), 0.9, plate * (1 - food)), (cls("rice"), 0.8, food)])
    out = OnnxSegmenter(path, score_threshold=0.5, min_area_px=0, refine_iterations=0).segment(rgb_image())
    ref = out.references[0].mask
    # the ring's outline is the plate's disc, the food on it included (pixel disc vs fitted
    # ellipse: a 1-pixel edge, under 2 % of the 7,850 pixels)
    assert abs(int(ref.sum()) - int(plate.sum())) <= 0.02 * plate.sum() and ref[60, 80]
    raw = OnnxSegmenter(path, score_threshold=0.5, min_area_px=0, refine_iterations=0, reference_outline=False)
    assert not raw.segment(rgb_image()).references[0].mask[60, 80]


def test_masks_from_a_coarser_grid_are_upsampled_as_logits():
    """A model that leaves the masks' resize to the caller gets what a graph that upsamples its
    logits before the sigmoid gives (torchvision's, FoodSeg v4), not softer edges."""
    import torch
    import torch.nn.functional as F

    from server.pipeline.segment import upsample_probabilities

    logits = torch.from_numpy(np.random.default_rng(2).normal(0.0, 4.0, (1, 1, 24, 32)).astype(np.float32))
    graph = torch.sigmoid(F.interpolate(logits, size=(96, 128), mode="bilinear", align_corners=False))[0, 0].numpy()
    got = upsample_probabilities(torch.sigmoid(logits)[0, 0].numpy(), (96, 128))
    assert got.shape == (96, 128) and got.dtype == np.float32
    np.testing.assert_allclose(got, graph, atol=1e-3)  # float32 probabilities near 0 and 1 hold their logits coarsely


@pytest.mark.parametrize("centre", [(14.0, 10.0), (1.0, 1.0), (30.0, 22.0)])
def test_upsampling_near_the_object_only_is_exact_where_it_matters(centre):
    """With a floor, only the cells around the object are resized: the same float32 values
    wherever the full resize reaches the floor, below it everywhere else (also for an object
    on the grid's edge), and the full resize on a grid that does not divide the image."""
    from server.pipeline.segment import upsample_probabilities

    yy, xx = np.mgrid[0:24, 0:32]
    logit = 6.0 - 1.2 * np.hypot(xx - centre[0], yy - centre[1])
    prob = (1.0 / (1.0 + np.exp(-logit))).astype(np.float32)
    full = upsample_probabilities(prob, (96, 128))
    near = upsample_probabilities(prob, (96, 128), floor=0.1)
    kept = full >= 0.1
    assert kept.any() and np.array_equal(near[kept], full[kept])
    assert (near[~kept] < 0.1).all()
    assert not upsample_probabilities(np.zeros_like(prob), (96, 128), floor=0.1).any()
    assert np.array_equal(upsample_probabilities(prob, (97, 128), floor=0.1), upsample_probabilities(prob, (97, 128)))


def test_the_reach_holds_a_mask_kept_unrefined_below_the_seed_floor(tmp_path, monkeypatch):
    """With mask_threshold under SEED_FLOOR, a food whose re-cut is dropped keeps a mask wider
    than the seed floor: the reach still holds it."""
    import cv2

    import server.pipeline.segment as segment

    rgb = np.full((H, W, 3), 90, np.uint8)
    soft = cv2.GaussianBlur(disc(60, 60, 20), (0, 0), 4)
    seg = OnnxSegmenter(
        constant_model(tmp_path / "s.onnx", [(cls("rice"), 0.9, soft)]),
        score_threshold=0.5,
        mask_threshold=0.02,
        min_area_px=0,
    )
    monkeypatch.setattr(segment, "refine_edges", lambda *a, **k: None)
    pending = seg.segment_started(rgb)
    (item,) = pending.result().segmentation.items
    assert (item.mask & (soft < segment.SEED_FLOOR)).any()  # the case: wider than the floor
    assert not (item.mask & ~pending.reach).any()


def test_named_items_beyond_the_foods_found_get_a_reserve_of_lower_scored_ones(tmp_path):
    plate = disc(80, 60, 55) > 0.5
    rgb = np.full((H, W, 3), 90, np.uint8)
    rgb[plate] = (235, 235, 230)
    foods = [disc(50, 60, 14), disc(110, 60, 14), disc(80, 30, 10), disc(80, 90, 10)]
    for f, c in zip(foods, [(60, 150, 60), (200, 50, 40), (240, 200, 60), (60, 60, 110)]):
        rgb[f > 0.5] = c
    dets = [
        (cls("rice"), 0.9, foods[0]),
        (cls("rice"), 0.3, foods[1]),  # below the threshold
        (cls("rice"), 0.28, foods[1] * 0.9),  # its duplicate: not a second reserve
        (cls("rice"), 0.2, foods[2]),
        (cls("rice"), 0.05, foods[3]),  # below the alternative threshold: never
        (cls("plate"), 0.8, plate.astype(np.float32)),
    ]
    seg = OnnxSegmenter(constant_model(tmp_path / "r.onnx", dets), score_threshold=0.5, min_area_px=0)
    assert seg.segment_scored(rgb).reserve == ()  # nothing named: no reserve
    assert seg.segment_scored(rgb, (ItemHint(label="peas"),)).reserve == ()  # as many named as found
    four = tuple(ItemHint(label=n) for n in ("peas", "tomato", "corn", "blueberries"))
    out = seg.segment_scored(rgb, four)
    assert len(out.segmentation.items) == 1
    assert [round(d.score, 2) for d in out.reserve] == [0.3, 0.2]  # best first, one per object
    for d, f in zip(out.reserve, foods[1:3]):
        assert (d.mask & (f > 0.5)).sum() >= 0.8 * (f > 0.5).sum() and not (
            d.mask & out.segmentation.items[0].mask
        ).any()
    assert len(seg.segment_scored(rgb, four[:2]).reserve) == 1  # only as many as are missing
