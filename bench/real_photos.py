"""Segmenters on real photographs with masks (default: the two Nutrition5k captures).

    .venv/bin/python bench/real_photos.py [--model models/foodseg.onnx ...] [--overlays DIR] [--ellipses]
        [--coco instances.json --images DIR]

Without --coco: the two Nutrition5k captures (tests/data/nutrition5k, photos in
../shared/data/nutrition5k-samples) and scikit-image's coffee photo (tests/data/skimage_coffee),
scored together.

Each model runs through OnnxSegmenter as the server builds it (its own score threshold, the
server's mask threshold and minimum area). Printed, class-agnostic (any category the model
does not name counts as food): food items found (mask IoU >= 0.5, Hungarian pairing), their
mean IoU (a miss counts 0), the pixel IoU of all food against all true food, plates and bowls
found against their whole outlines (OnnxSegmenter adds the dish rims it finds as ellipses
where the model found no plate; --no-ellipses turns that off, to see the model alone). --overlays writes
one picture per photo and model: true outlines green, predicted food red, predicted
plates/bowls blue.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.machine import describe  # noqa: E402
from bench.results_doc import records  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def _edges(mask: np.ndarray) -> np.ndarray:
    m8 = mask.astype(np.uint8)
    return cv2.dilate(m8 - cv2.erode(m8, np.ones((3, 3), np.uint8)), np.ones((2, 2), np.uint8)) > 0


@records("real_photos")
def main(argv: list[str] | None = None) -> int:
    from bench.nutrition5k_masks import default_data
    from core.food_classes import GENERIC_FOOD, REFERENCE_CLASSES
    from models.data import read_coco
    from models.evaluate import score_image, summarise
    from server.pipeline.segment import OnnxSegmenter
    from server.settings import Settings

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, action="append", help="ONNX file(s); default models/foodseg.onnx")
    parser.add_argument("--coco", type=Path, help="a COCO set of your own (default: the sets above)")
    parser.add_argument("--images", type=Path, help="its image folder")
    parser.add_argument("--overlays", type=Path)
    parser.add_argument(
        "--no-ellipses", action="store_true", help="no rim ellipses: the model's plates and bowls alone"
    )
    args = parser.parse_args(argv)
    if args.coco:
        sets = [(args.coco, args.images)]
    else:
        import skimage

        sets = [
            (ROOT / "tests" / "data" / "nutrition5k" / "instances.json", default_data()),
            (ROOT / "tests" / "data" / "skimage_coffee" / "instances.json", Path(skimage.__file__).parent / "data"),
        ]
    defaults = Settings.model_fields
    print(f"machine: {describe()}")
    for model in args.model or [ROOT / "models" / "foodseg.onnx"]:
        seg = OnnxSegmenter(
            model,
            mask_threshold=defaults["mask_threshold"].default,
            min_area_px=defaults["min_area_px"].default,
            intra_op_threads=1,
            rim_ellipses=not args.no_ellipses,
        )
        labels = seg.labels if GENERIC_FOOD in seg.labels else seg.labels + (GENERIC_FOOD,)
        samples = []
        for coco, images in sets:
            more, labels = read_coco(coco, images, labels, GENERIC_FOOD)
            samples += more
        food_rec, ref_rec, inter, union = [], [], 0, 0
        for i, s in enumerate(samples):
            out = seg.segment(s.rgb)
            names = [labels[c] for c in s.class_ids]
            is_ref = [n in REFERENCE_CLASSES for n in names]
            gt_food = [m for m, r in zip(s.masks, is_ref) if not r]
            gt_ref = [m for m, r in zip(s.masks, is_ref) if r]
            refs = list(out.references)
            food_rec += score_image(
                gt_food, ["food"] * len(gt_food), [d.mask for d in out.items], ["food"] * len(out.items)
            )
            ref_rec += score_image(gt_ref, ["ref"] * len(gt_ref), [d.mask for d in refs], ["ref"] * len(refs))
            tf = np.logical_or.reduce(gt_food) if gt_food else np.zeros(s.rgb.shape[:2], bool)
            pf = np.logical_or.reduce([d.mask for d in out.items]) if out.items else np.zeros_like(tf)
            inter, union = inter + int((tf & pf).sum()), union + int((tf | pf).sum())
            print(
                f"  {model.name} image {i}: {len(out.items)} food items ({', '.join(d.label for d in out.items)}), "
                f"{len(refs)} plates/bowls ({', '.join(d.label for d in refs)}); pixel IoU {(tf & pf).sum() / max((tf | pf).sum(), 1):.3f}"
            )
            if args.overlays:
                args.overlays.mkdir(parents=True, exist_ok=True)
                img = s.rgb.copy()
                for d in out.items:
                    img[d.mask] = (0.55 * img[d.mask] + 0.45 * np.array([255, 0, 0])).astype(np.uint8)
                for d in refs:
                    img[_edges(d.mask)] = (0, 90, 255)
                for m in s.masks:
                    img[_edges(m)] = (0, 255, 0)
                name = f"{model.parent.name}-{model.stem}-{i}.png"
                cv2.imwrite(str(args.overlays / name), cv2.cvtColor(np.concatenate([s.rgb, img], 1), cv2.COLOR_RGB2BGR))
        f, r = summarise(food_rec, len(samples)), summarise(ref_rec, len(samples))
        print(
            f"{model} ({seg.model_version}, threshold {seg.score_threshold:g}) on {len(samples)} photos: "
            f"food items found {f['recall_50']:.3f} ({f['n_instances']}), mean IoU {f['mean_iou']:.3f}, "
            f"pixel IoU {inter / max(union, 1):.3f}, false positives/image {f['false_pos_per_image']:.2f}; "
            f"plates and bowls found {r['recall_50']:.3f} ({r['n_instances']}), mean IoU {r['mean_iou']:.3f}"
            + (" (model alone, no rim ellipses)" if args.no_ellipses else " (with rim ellipses)")
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
