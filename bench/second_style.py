"""The segmenter on a scene style it was never trained on (client_sim.heldout_style).

    .venv/bin/python bench/second_style.py [--model models/foodseg.onnx] [--n 60] [--seed 77]

Plain geometric foods in flat colours on flat or square plates, under two lights, seen by a
camera of another field of view (the style's docstring). Printed, class-agnostic:

- food items: recall (pairs at mask IoU >= 0.5, Hungarian), mean IoU over true items (a miss
  counts 0), false positives per image;
- plates: the same against each plate's whole outline (the convex hull of its visible pixels);
- volume MAPE end to end through server.pipeline.run.measure_scene, true masks vs the
  segmenter's masks and plates, over the items both measure, and counting the segmenter's
  misses as 100 % errors;
- with the items named (each a free-text food the model cannot name, as a participant types
  it), named by a real food of the item's colour (COLOUR_NAMES: what a participant would call a
  food that looks so; the style's teal has no such food and keeps a name that says no colour),
  and with a tap on each (its mask's innermost point): recall after
  server.pipeline.prompts.assign_named_items, given the segmenter's reserve of foods scored
  below its threshold as the server asks for it when more items are named than found (a named
  item is found when its mask matches its own food, or one of the same name, at IoU >= 0.5);
  the named items whose mask matches another food; the volume MAPE of the items found, beside
  the true masks' MAPE on the same items. The colour-named run checks the pairing by colour
  (server.pipeline.appearance) under this style's light, shading and segmentation; whether the
  table's colours are those of real foods only real photos can tell.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.machine import describe  # noqa: E402
from bench.results_doc import records  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
# A food a participant could name for each of the style's palette colours (client_sim.heldout_style).
COLOUR_NAMES = {
    "green": "peas",
    "yellow": "sweet corn",
    "purple": "red cabbage",
    "orange": "carrots",
    "blue": "blueberries",
    "brown": "bread",
    "red": "tomatoes",
    "cream": "rice",
    "dark brown": "brownie",
    "teal": "mystery dish",
}


def hull(mask: np.ndarray) -> np.ndarray:
    out = np.zeros(mask.shape, np.uint8)
    if mask.any():
        cv2.fillConvexPoly(out, cv2.convexHull(cv2.findNonZero(mask.astype(np.uint8))), 1)
    return out.astype(bool)


def inner_point(mask: np.ndarray) -> tuple[float, float]:
    d = cv2.distanceTransform(np.pad(mask, 1).astype(np.uint8), cv2.DIST_L2, 5)[1:-1, 1:-1]
    y, x = np.unravel_index(int(np.argmax(d)), d.shape)
    return float(x), float(y)


def volumes(inputs, masks, labels, refs) -> np.ndarray:
    from core.errors import FoodvolError
    from server.pipeline.run import measure_scene

    if not masks:
        return np.zeros(0)
    try:
        return np.array([v.volume_ml for v in measure_scene(inputs, masks, labels, refs).items])
    except FoodvolError:
        return np.full(len(masks), np.nan)


def run(model: Path, n: int, seed: int, threads: int) -> None:
    from client_sim.heldout_style import heldout_capture
    from core.food_classes import GENERIC_FOOD
    from models.evaluate import mask_iou_matrix, score_image, summarise
    from server.pipeline.inputs import ItemHint, Reference
    from server.pipeline.prompts import NamedItem, assign_named_items
    from server.pipeline.segment import OnnxSegmenter
    from server.settings import Settings

    defaults = Settings.model_fields
    seg = OnnxSegmenter(
        model,
        mask_threshold=defaults["mask_threshold"].default,
        min_area_px=defaults["min_area_px"].default,
        intra_op_threads=threads,
    )
    known = {x for x in seg.labels[1:] if x not in seg.reference_classes and x != GENERIC_FOOD}
    rng = np.random.default_rng(seed)
    food_rec, ref_rec = [], []
    modes = ("named", "coloured", "tapped")
    err = {"true": [], "seg": [], "seg_miss100": [], **{m: [] for m in modes}, **{f"{m}_true": [] for m in modes}}
    named_hits, wrong = dict.fromkeys(modes, 0), dict.fromkeys(modes, 0)
    n_items, t0, seg_ms = 0, time.time(), []
    for _ in range(n):
        cap, square = heldout_capture(rng)
        inputs = cap.to_inputs()
        if square:
            inputs = dataclasses.replace(inputs, reference=Reference(type="none"))
        items = cap.truth["items"]
        gt = [cap.instance_mask == it["mask_index"] for it in items]
        truth_ml = np.array([it["volume_ml"] for it in items])
        plate_visible = [cap.reference_mask == r["mask_index"] for r in cap.truth["references"]]
        plate_outline = [hull(m) for m in plate_visible]
        t = time.perf_counter()
        scored = seg.segment_scored(inputs.rgb)
        seg_ms.append(1e3 * (time.perf_counter() - t))
        out = scored.segmentation
        pm = [d.mask for d in out.items]
        food_rec += score_image(gt, ["food"] * len(gt), pm, ["food"] * len(pm))
        ref_rec += score_image(
            plate_outline,
            ["plate"] * len(plate_outline),
            [d.mask for d in out.references],
            ["plate"] * len(out.references),
        )
        n_items += len(gt)
        true_ml = volumes(inputs, gt, [None] * len(gt), plate_visible)
        seg_ml = volumes(inputs, pm, [d.label for d in out.items], [d.mask for d in out.references])
        iou = mask_iou_matrix(gt, pm)
        from scipy.optimize import linear_sum_assignment

        pairs = {g: p for g, p in zip(*linear_sum_assignment(-iou)) if iou[g, p] >= 0.5} if iou.size else {}
        for g in range(len(gt)):
            e_true = abs(true_ml[g] - truth_ml[g]) / truth_ml[g]
            p = pairs.get(g)
            e_seg = abs(seg_ml[p] - truth_ml[g]) / truth_ml[g] if p is not None else np.nan
            if np.isfinite(e_true) and np.isfinite(e_seg):
                err["true"].append(e_true)
                err["seg"].append(e_seg)
            if np.isfinite(e_true):
                err["seg_miss100"].append(e_seg if np.isfinite(e_seg) else 1.0)
        # Named items ask the segmenter for a reserve when it found fewer foods than were named
        # (ScoredSegmentation.reserve); the same segmentation otherwise.
        reserve = seg.segment_scored(inputs.rgb, tuple(ItemHint() for _ in gt)).reserve
        for mode in modes:
            named = [
                NamedItem(
                    k,
                    None,
                    COLOUR_NAMES[it["colour"]] if mode == "coloured" else f"food {k}",
                    point=inner_point(m) if mode == "tapped" else None,
                )
                for k, (m, it) in enumerate(zip(gt, items))
            ]
            a = assign_named_items(
                named,
                out.items,
                scored.item_class_scores,
                inputs.rgb,
                known_labels=known,
                references=[d.mask for d in out.references],
                reserve=reserve,
            )
            masks = {x.item.index: x.detection.mask for x in a.assigned}
            order = sorted(masks)
            ml = volumes(inputs, [masks[k] for k in order], [None] * len(order), [d.mask for d in out.references])
            names = {x.item.index: x.item.name for x in a.assigned}
            for j, k in enumerate(order):
                ious = [(masks[k] & g).sum() / max((masks[k] | g).sum(), 1) for g in gt]
                # found: the item's own food, or one of the same name (two "rice" are one answer)
                same = [g for g in range(len(gt)) if named[g].name == names[k] and ious[g] >= 0.5]
                if not same:
                    if max(ious) >= 0.5:
                        wrong[mode] += 1  # another food, named as this one
                    continue
                g = k if k in same else same[0]
                named_hits[mode] += 1
                e = abs(ml[j] - truth_ml[g]) / truth_ml[g]
                e_true = abs(true_ml[g] - truth_ml[g]) / truth_ml[g]
                if np.isfinite(e):
                    err[mode].append(e)
                    if np.isfinite(e_true):
                        err[f"{mode}_true"].append(e_true)
    food, ref = summarise(food_rec, n), summarise(ref_rec, n)
    print(f"machine: {describe()}")
    print(
        f"second style (client_sim.heldout_style): {n} captures (seed {seed}), {n_items} food items, model {model.name} "
        f"({seg.model_version}), score threshold {seg.score_threshold:g} ({seg.score_threshold_source}), "
        f"segment() p50 {np.percentile(seg_ms, 50):.0f} ms, {time.time() - t0:.0f} s in all"
    )
    print(
        f"  food, class-agnostic: recall@0.5 {food['recall_50']:.3f}, mean IoU {food['mean_iou']:.3f}, "
        f"false positives/image {food['false_pos_per_image']:.2f}"
    )
    print(
        f"  plates (whole outline): recall@0.5 {ref['recall_50']:.3f}, mean IoU {ref['mean_iou']:.3f}, "
        f"false positives/image {ref['false_pos_per_image']:.2f}"
    )
    mape = lambda xs: 100 * float(np.mean(xs)) if xs else float("nan")  # noqa: E731
    print(
        f"  volume MAPE on the {len(err['seg'])} items both measure: true masks {mape(err['true']):.1f} %, "
        f"segmenter {mape(err['seg']):.1f} % (gap {mape(err['seg']) - mape(err['true']):+.1f} points); "
        f"segmenter counting misses as 100 %: {mape(err['seg_miss100']):.1f} % over {len(err['seg_miss100'])}"
    )
    for mode, what in (
        ("named", "named (free text, no tap)"),
        ("coloured", "named by a food of their colour (no tap)"),
        ("tapped", "named with a tap on each"),
    ):
        print(
            f"  items {what}: recall@0.5 {named_hits[mode] / max(n_items, 1):.3f}, on another item's food "
            f"{wrong[mode]}, volume MAPE {mape(err[mode]):.1f} % "
            f"over {len(err[mode])} measured (true masks on the same items: {mape(err[f'{mode}_true']):.1f} %)"
        )


@records("second_style")
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, default=ROOT / "models" / "foodseg.onnx")
    parser.add_argument("--n", type=int, default=60)
    parser.add_argument("--seed", type=int, default=77)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    run(args.model, args.n, args.seed, args.threads)
    return 0


if __name__ == "__main__":
    sys.exit(main())
