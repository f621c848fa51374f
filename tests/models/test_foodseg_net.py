"""FoodSeg network, its in-graph post-processing, export, data readers and training loop."""

from __future__ import annotations

import json

import cv2
import numpy as np
import onnxruntime as ort
import pytest
import torch

from core.food_classes import LABELS
from models.data import InstanceSample, TargetDataset, coco_mask, collate, read_coco, rle_decode
from models.export import export_onnx, load_checkpoint
from models.net import FoodSegConfig, FoodSegExport, FoodSegNet, boxes_from_masks, mask_pooled_class, matrix_nms
from models.train import TrainConfig, class_loss, focal_loss, mask_loss, scene_weights, train

SMALL = FoodSegConfig(input_h=96, input_w=128, max_detections=8)


def disc_mask(h, w, cx, cy, r):
    yy, xx = np.mgrid[0:h, 0:w]
    return (xx - cx) ** 2 + (yy - cy) ** 2 <= r * r


def disc_scene(rng, h=96, w=128) -> InstanceSample:
    """One or two flat-coloured discs on a grey table; colour encodes the class."""
    rgb = np.full((h, w, 3), 128, np.uint8)
    masks, ids = [], []
    for _ in range(int(rng.integers(1, 3))):
        m = disc_mask(h, w, rng.uniform(25, w - 25), rng.uniform(25, h - 25), rng.uniform(10, 18))
        for prev in masks:
            m &= ~prev
        cid = int(rng.integers(1, 4))
        rgb[m] = ((cid * 80) % 256, (cid * 150) % 256, (cid * 40) % 256)
        masks.append(m)
        ids.append(cid)
    return InstanceSample(rgb, np.stack(masks), np.array(ids, np.int64))


def test_matrix_nms_decays_same_class_duplicates_only():
    a = torch.zeros(3, 10, 10, dtype=torch.bool)
    a[0, 2:8, 2:8] = True
    a[1] = a[0]  # an exact duplicate of 0 (IoU 1)
    a[2] = a[0]  # the same mask with another class
    scores = torch.tensor([0.9, 0.8, 0.7])
    out = matrix_nms(a, torch.tensor([1, 1, 2]), scores, sigma=2.0)
    # Gaussian Matrix NMS: a duplicate at IoU 1 of an unsuppressed mask decays by exp(-sigma).
    assert out[0].item() == pytest.approx(0.9)
    assert out[1].item() == pytest.approx(0.8 * np.exp(-2.0), rel=1e-5)
    assert out[2].item() == pytest.approx(0.7)


def test_mask_pooled_class_lets_the_whole_object_vote():
    heat = torch.zeros(3, 8, 8)
    heat[1, 2:6, 2:6] = 0.4  # class 1 covers the object's cells...
    heat[0, 3, 3] = 0.6  # ...but class 0 has the single highest cell, where the peak would be read
    heat[2, 6:, 6:] = 0.9  # class 2 is strong outside the object only
    mask = torch.zeros(2, 16, 16)
    mask[0, 4:12, 4:12] = 1.0  # stride-2 mask of the object (cells 2..5 at stride 4)
    mask[1, 12:, 12:] = 1.0  # a second detection on class 2's corner
    # Object 0: class 0 totals 0.6, class 1 totals 16 x 0.4 = 6.4.
    assert mask_pooled_class(heat, mask).tolist() == [1, 2]


def test_class_loss_is_zero_for_exclusive_heat_and_log_c_for_uniform():
    masks = torch.zeros(1, 48, 64)
    masks[0, 10:30, 10:30] = 1.0
    batch = {"classes": [torch.tensor([4])], "masks": [masks]}
    c = SMALL.num_classes
    exclusive = torch.full((1, c, 24, 32), -30.0)
    exclusive[0, 4] = 30.0
    assert class_loss({"heatmap": exclusive}, batch).item() == pytest.approx(0.0, abs=1e-6)
    uniform = torch.zeros(1, c, 24, 32)  # every class at p = 0.5: the true class has a 1/C share
    assert class_loss({"heatmap": uniform}, batch).item() == pytest.approx(np.log(c), rel=1e-5)


def test_scene_weights_favour_rare_classes():
    empty = np.zeros((0, 4, 4), bool)
    common = InstanceSample(np.zeros((4, 4, 3), np.uint8), empty, np.array([1, 13]))
    rare = InstanceSample(np.zeros((4, 4, 3), np.uint8), empty, np.array([10]))
    samples = [common, common, common, rare]  # class 1: 3 of 7 items, class 10: 1 of 7
    w = scene_weights(samples, 1.0)
    assert w.mean() == pytest.approx(1.0)
    # Fully balanced: each weight is 1 / frequency of the scene's rarest class (7/3 and 7/1).
    assert w[3] / w[0] == pytest.approx(3.0)
    assert np.allclose(scene_weights(samples, 0.0), 1.0)


def test_boxes_from_masks_exact():
    m = torch.zeros(2, 20, 30, dtype=torch.bool)
    m[0, 3:9, 5:17] = True  # rows 3..8, columns 5..16
    boxes = boxes_from_masks(m)
    assert boxes[0].tolist() == [5.0, 3.0, 17.0, 9.0]
    assert boxes[1].tolist() == [0.0, 0.0, 0.0, 0.0]  # empty mask


@pytest.mark.parametrize("full_size_masks", [False, True])
def test_export_matches_torch_at_another_size(tmp_path, full_size_masks):
    torch.manual_seed(3)
    net = FoodSegNet(SMALL).eval()
    path = export_onnx(
        net, tmp_path / "m.onnx", model_version="v-test", check_size=(60, 80), full_size_masks=full_size_masks
    )
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    meta = sess.get_modelmeta().custom_metadata_map
    assert json.loads(meta["labels"]) == list(LABELS)
    assert meta["model_version"] == "v-test" and meta["input_name"] == "image"
    assert FoodSegConfig.from_dict(json.loads(meta["config"])) == SMALL
    assert json.loads((tmp_path / "labels.json").read_text()) == list(LABELS)
    image = torch.rand(3, 77, 101, generator=torch.Generator().manual_seed(4))
    with torch.no_grad():
        ref = [t.numpy() for t in FoodSegExport(net, full_size_masks=full_size_masks)(image)]
    got = sess.run(["boxes", "labels", "scores", "masks"], {"image": image.numpy()})
    # Masks at the input's size, or on the mask features' grid (stride 2 of the internal 96x128).
    assert got[3].shape == ((8, 1, 77, 101) if full_size_masks else (8, 1, 48, 64))
    assert meta["mask_size"] == ("input" if full_size_masks else "features")
    np.testing.assert_allclose(got[0], ref[0], atol=1e-3)  # boxes in input pixels either way
    assert np.array_equal(ref[1], got[1])
    # float32 graph vs float32 torch: differences are rounding, far below 1e-4.
    np.testing.assert_allclose(got[2], ref[2], atol=1e-4)
    np.testing.assert_allclose(got[3], ref[3], atol=1e-4)


def test_score_floor_leaves_out_low_peaks_and_changes_nothing_above_it(tmp_path):
    torch.manual_seed(5)
    net = FoodSegNet(SMALL).eval()
    full = export_onnx(net, tmp_path / "full.onnx", model_version="v", check_size=(60, 80))
    image = torch.rand(3, 96, 128, generator=torch.Generator().manual_seed(6)).numpy()
    names = ["boxes", "labels", "scores", "masks"]
    ref = ort.InferenceSession(str(full), providers=["CPUExecutionProvider"]).run(names, {"image": image})
    floor = float(np.sort(ref[2])[len(ref[2]) // 2])  # about half the rows fall below it
    floored = export_onnx(net, tmp_path / "floor.onnx", model_version="v", check_size=(60, 80), score_floor=floor)
    sess = ort.InferenceSession(str(floored), providers=["CPUExecutionProvider"])
    assert float(sess.get_modelmeta().custom_metadata_map["score_floor"]) == floor
    got = sess.run(names, {"image": image})
    # The floored graph's rows are the unfloored graph's first ones (both in peak order), to
    # float32 rounding; every row it leaves out scores below the floor there too.
    n = len(got[2])
    assert 0 < n < len(ref[2])
    for a, b in zip(ref, got):
        np.testing.assert_allclose(b, a[:n], atol=1e-5)
    assert (ref[2][n:] < floor).all()


def test_rle_decoding_uncompressed_and_compressed():
    # Column-major runs 0,1 alternating: 3 zeros, 2 ones, 1 zero -> a 3x2 image.
    m = rle_decode([3, 2, 1], 3, 2)
    assert m.T.reshape(-1).tolist() == [False, False, False, True, True, False]
    # The COCO string form of [3, 2, 1] is "321"; "321O" adds a 4th count coded as the
    # delta -1 from the 2nd (2 - 1 = 1), as the COCO API writes it.
    assert np.array_equal(rle_decode("321", 3, 2), m)
    assert rle_decode("321O", 7, 1).reshape(-1).tolist() == [0, 0, 0, 1, 1, 0, 1]
    with pytest.raises(ValueError, match="covers"):
        rle_decode([3, 2], 3, 2)


def test_coco_reader(tmp_path):
    rgb = np.zeros((40, 60, 3), np.uint8)
    cv2.imwrite(str(tmp_path / "a.png"), rgb)
    ann = {
        "images": [{"id": 7, "file_name": "a.png", "height": 40, "width": 60}],
        "categories": [{"id": 3, "name": "rice"}, {"id": 9, "name": "plate"}],
        "annotations": [
            {
                "id": 1,
                "image_id": 7,
                "category_id": 3,
                "iscrowd": 0,
                "segmentation": [[10, 10, 30, 10, 30, 20, 10, 20]],
            },
            {
                "id": 2,
                "image_id": 7,
                "category_id": 9,
                "iscrowd": 0,
                "segmentation": {"size": [40, 60], "counts": [40 * 5, 40 * 2, 40 * 53]},
            },
            {"id": 3, "image_id": 7, "category_id": 3, "iscrowd": 1, "segmentation": [[0, 0, 5, 0, 5, 5]]},
        ],
    }
    path = tmp_path / "instances.json"
    path.write_text(json.dumps(ann))
    samples, labels = read_coco(path, labels=LABELS)
    assert labels == LABELS and len(samples) == 1
    s = samples[0]
    assert s.class_ids.tolist() == [LABELS.index("rice"), LABELS.index("plate")]  # the crowd box is skipped
    # Polygon pixel centres inside [10, 30] x [10, 20]: 21 x 11 pixels (edges included).
    assert s.masks[0].sum() == 21 * 11
    assert s.masks[1].sum() == 80 and s.masks[1][:, 5:7].all()
    own, own_labels = read_coco(path)
    assert own_labels == ("__background__", "rice", "plate") and own[0].class_ids.tolist() == [1, 2]
    ann["categories"][0]["name"] = "risotto"
    path.write_text(json.dumps(ann))
    with pytest.raises(ValueError, match="risotto"):
        read_coco(path, labels=LABELS)
    with pytest.raises(ValueError, match="unsupported"):
        coco_mask(42, 4, 4)


def test_targets_put_the_peak_on_the_object():
    h, w = 96, 128
    plate = disc_mask(h, w, 64, 48, 40)
    food = disc_mask(h, w, 64, 48, 20)
    ring = plate & ~food  # a plate ring around the food: its box centre lies on the food
    sample = InstanceSample(
        np.zeros((h, w, 3), np.uint8), np.stack([food, ring]), np.array([LABELS.index("rice"), LABELS.index("plate")])
    )
    item = TargetDataset([sample], SMALL, augment=False)[0]
    centers = item["centers"].numpy()
    heat = item["heatmap"].numpy()
    for k, mask in enumerate((food, ring)):
        cx, cy = centers[k]
        assert heat[item["classes"][k], cy, cx] == 1.0
        # The centre cell (4 input pixels) lies on the object's own pixels.
        assert mask[cy * 4 : cy * 4 + 4, cx * 4 : cx * 4 + 4].any()
    # Soft masks at stride 2 keep the area: the disc has pi r^2 pixels, 1/4 of that in cells
    # (2 % for the pixelisation of a 20-pixel radius).
    assert item["masks"][0].sum().item() == pytest.approx(food.sum() / 4, rel=0.02)


def test_losses_are_finite_and_training_lowers_them(tmp_path):
    rng = np.random.default_rng(0)
    samples = [disc_scene(rng) for _ in range(16)]
    torch.manual_seed(0)
    net = FoodSegNet(SMALL).eval()
    batch = collate([TargetDataset(samples, SMALL, augment=False)[i] for i in range(8)])
    with torch.no_grad():
        out = net(batch["image"])
        before = focal_loss(out["heatmap"], batch["heatmap"]).item() + mask_loss(out, batch, SMALL).item()
    tc = TrainConfig(iterations=40, batch_size=8, threads=1, log_every=10, class_weight=0.5, balance=0.5)
    ckpt = train(samples, SMALL, tc, tmp_path / "c.pt", progress=False)
    net2, meta = load_checkpoint(ckpt)
    assert tuple(meta["config"]["labels"]) == LABELS and len(meta["history"]) == 4
    assert meta["train"]["class_weight"] == 0.5 and np.isfinite(meta["history"][-1]["class"])
    assert meta["data"]["n_samples"] == 16
    with torch.no_grad():
        out = net2(batch["image"])
        after = focal_loss(out["heatmap"], batch["heatmap"]).item() + mask_loss(out, batch, SMALL).item()
    assert np.isfinite(before) and np.isfinite(after)
    # 40 steps on 16 easy images must cut the loss substantially (it starts near 10).
    assert after < 0.6 * before


def test_controller_at_the_peaks_equals_the_dense_conv():
    """The export evaluates the controller's 3x3 conv at the peaks alone; border cells use the
    conv's zero padding."""
    torch.manual_seed(5)
    net = FoodSegNet(SMALL).eval()
    with torch.no_grad():
        h = torch.randn(SMALL.fpn_channels, 24, 32)
        dense = net.controller(h.unsqueeze(0))[0]
        py = torch.tensor([0, 5, 23, 12, 23])
        px = torch.tensor([0, 7, 31, 0, 4])
        got = net.controller_at(h, py, px)
    np.testing.assert_allclose(got.numpy(), dense[:, py, px].T.numpy(), atol=1e-5)
