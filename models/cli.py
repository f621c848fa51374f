"""`foodvol model ...`: make training data, train, export and evaluate the segmenter.

    foodvol model data   --out /work/cache/sim-train --n 3000 --seed 1
    foodvol model train  --sim /work/cache/sim-train --out /work/cache/foodseg.pt
    foodvol model export --checkpoint /work/cache/foodseg.pt --out models/foodseg.onnx
    foodvol model eval   --model models/foodseg.onnx --sim /work/cache/sim-test

Fine-tuning on real photos: train with `--coco instances.json [--images DIR]` (add
`--coco-classes` for a new class list, or `--as-food` to take every dish the model cannot name
as class-agnostic food) and `--init models/foodseg.pt`. A semantic-mask dataset (one PNG of
class ids per photo: FoodSeg103, UECFoodPix) becomes COCO instances with

    foodvol model convert-semantic --images DIR --masks DIR --classes FILE --out coco.json
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

log = logging.getLogger(__name__)


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add this package's subcommands; each sets `func(args) -> int`."""
    model = subparsers.add_parser("model", help="segmenter: make data, train, export, evaluate")
    sub = model.add_subparsers(dest="model_command", required=True)

    p = sub.add_parser("data", help="render simulated scenes with instance masks into a cache")
    p.add_argument("--out", required=True, type=Path, help="cache directory (outside the repository)")
    p.add_argument("--n", type=int, default=3000, help="number of scenes")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--profile", default="typical", help="simulator depth profile (ideal, typical, poor)")
    p.add_argument("--workers", type=int, default=1, help="rendering processes")
    p.set_defaults(func=cmd_data)

    p = sub.add_parser("train", help="train FoodSeg and write a self-describing checkpoint")
    _add_sources(p)
    p.add_argument("--out", required=True, type=Path, help="checkpoint path (.pt)")
    p.add_argument("--init", type=Path, help="start from this checkpoint (fine-tuning)")
    p.add_argument("--iterations", type=int, default=3000)
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--lr", type=float, default=3e-3)
    p.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    p.add_argument("--minutes", type=float, help="wall-clock budget; the learning-rate schedule ends with it")
    p.add_argument("--class-weight", type=float, default=0.0, help="weight of the mask-pooled class loss (0 = off)")
    p.add_argument(
        "--balance",
        type=float,
        default=0.0,
        help="class-balanced scene sampling exponent (0 = uniform, 0.5 = by inverse square-root frequency)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of initialisation, sampling and augmentation")
    p.add_argument("--input-size", type=int, nargs=2, metavar=("H", "W"), help="internal resolution (default 240 320)")
    p.add_argument(
        "--head",
        choices=("agnostic", "class"),
        default="agnostic",
        help="agnostic: detect food / plate / bowl and name foods with a classifier (v4); class: one heatmap per class (v1-v3)",
    )
    p.add_argument(
        "--paint-fraction",
        type=float,
        default=0.5,
        help="(agnostic) share of domain-randomised painted scenes (models.randomize) in each batch",
    )
    p.add_argument("--workers", type=int, default=1, help="(agnostic) loader processes painting scenes")
    p.add_argument("--resume", type=Path, help="continue an interrupted run from its checkpoint (same settings)")
    p.add_argument("--checkpoint-every", type=int, default=250, help="write the checkpoint every this many iterations")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("export", help="export a checkpoint to ONNX (metadata + labels.json, checked against torch)")
    p.add_argument("--checkpoint", required=True, type=Path)
    p.add_argument("--out", required=True, type=Path)
    p.add_argument("--version", help="model_version written into the metadata (default: from the checkpoint)")
    p.add_argument(
        "--full-size-masks",
        action="store_true",
        help="masks upsampled to the input's size inside the graph (torchvision's contract); by default they "
        "come on the mask features' grid and the server resizes the ones it keeps, which is several times faster",
    )
    p.add_argument(
        "--score-floor",
        type=float,
        default=0.1,
        help="the graph leaves out detections scoring below this (their masks are not computed; those above "
        "come out unchanged); 0 keeps all. Keep it below the server's lowest threshold (0.1 by default)",
    )
    p.add_argument(
        "--val-sim",
        type=Path,
        help="validation cache (not the test scenes): choose the score threshold on it and write it into the metadata",
    )
    p.add_argument("--val-limit", type=int, help="use at most this many validation scenes")
    p.add_argument(
        "--threshold-from",
        type=Path,
        help="instead of --val-sim: take the score threshold (and what it was chosen on) from an earlier "
        "export of the same checkpoint, e.g. when only the graph's output format changes",
    )
    p.add_argument(
        "--val-painted",
        type=int,
        default=0,
        help="(with --val-sim) also this many painted domain-randomised scenes (models.randomize, seed 12345, "
        "never trained on) in the threshold's validation set",
    )
    p.set_defaults(func=cmd_export)

    p = sub.add_parser("eval", help="held-out metrics through OnnxSegmenter")
    p.add_argument("--model", required=True, type=Path)
    _add_sources(p)
    p.add_argument("--json", type=Path, help="also write the metrics as JSON here")
    p.add_argument("--score-threshold", type=float, help="default: the model's own (metadata), else 0.5")
    p.add_argument(
        "--amodal-references",
        action="store_true",
        help="score plates and bowls against their whole outlines (the convex hull of the visible pixels), "
        "as the class-agnostic models predict them",
    )
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser(
        "convert-semantic",
        help="semantic masks (one PNG of class ids per image) to COCO instances (connected regions per class)",
    )
    p.add_argument("--images", required=True, type=Path, help="photo folder (searched recursively)")
    p.add_argument("--masks", required=True, type=Path, help="label PNGs, same file stem as their photo")
    p.add_argument("--classes", required=True, type=Path, help="class names, one per line in id order (or 'id name')")
    p.add_argument("--out", required=True, type=Path, help="COCO instances JSON to write")
    p.add_argument("--background", type=int, default=0, help="class id of background (not an instance)")
    p.add_argument("--ignore", type=int, nargs="*", default=[255], help="class ids to skip (unlabelled)")
    p.add_argument("--min-area", type=int, default=50, help="drop regions smaller than this (pixels)")
    p.set_defaults(func=cmd_convert_semantic)


def _add_sources(p: argparse.ArgumentParser) -> None:
    p.add_argument("--sim", type=Path, action="append", default=[], help="simulated cache from `foodvol model data`")
    p.add_argument("--coco", type=Path, help="COCO instances JSON (e.g. annotated real photos)")
    p.add_argument("--images", type=Path, help="COCO image folder (default: beside the JSON)")
    p.add_argument("--coco-classes", action="store_true", help="use the COCO categories as the class list")
    p.add_argument(
        "--as-food",
        action="store_true",
        help="COCO categories the model does not name count as generic food (class-agnostic training and metrics)",
    )
    p.add_argument("--limit", type=int, help="use at most this many samples per source")


def _load_sources(args, labels, allow_empty: bool = False):
    from models.data import read_coco, read_sim_cache

    if not args.sim and not args.coco and not allow_empty:
        raise SystemExit("give --sim DIR (from `foodvol model data`) and/or --coco instances.json")
    samples = []
    for d in args.sim:
        samples += read_sim_cache(d, args.limit)
    if args.coco:
        from core.food_classes import GENERIC_FOOD

        fallback = None
        if getattr(args, "as_food", False):
            if GENERIC_FOOD not in labels:  # a model without the generic label: score against it anyway
                labels = tuple(labels) + (GENERIC_FOOD,)
            fallback = GENERIC_FOOD
        coco, labels = read_coco(args.coco, args.images, None if args.coco_classes else labels, fallback)
        samples += coco[: args.limit] if args.limit else coco
    return samples, labels


def cmd_data(args) -> int:
    from core.food_classes import LABELS
    from models.data import generate_sim_cache

    generate_sim_cache(args.out, args.n, seed=args.seed, profile=args.profile, labels=LABELS, workers=args.workers)
    print(f"wrote {args.n} scenes to {args.out}")
    return 0


def cmd_train(args) -> int:
    from core.food_classes import AGNOSTIC_LABELS, GENERIC_FOOD, LABELS
    from models.net import FoodSegConfig
    from models.train import TrainConfig, train

    agnostic = args.head == "agnostic"
    samples, labels = _load_sources(args, AGNOSTIC_LABELS if agnostic else LABELS, allow_empty=agnostic)
    if agnostic:
        labels = tuple(labels) + ((GENERIC_FOOD,) if GENERIC_FOOD not in labels else ())
        missing = [x for x in ("plate", "bowl") if x not in labels]
        if missing:
            raise SystemExit(f"the agnostic head needs the classes plate and bowl; {missing} not in {labels[1:]}")
        cfg = FoodSegConfig(labels=labels, head="agnostic", detect_labels=(GENERIC_FOOD, "plate", "bowl"))
    else:
        cfg = FoodSegConfig(labels=tuple(labels))
    if args.input_size:
        cfg.input_h, cfg.input_w = args.input_size
    tc = TrainConfig(
        iterations=args.iterations,
        batch_size=args.batch_size,
        lr=args.lr,
        threads=args.threads,
        max_minutes=args.minutes,
        class_weight=args.class_weight,
        balance=args.balance,
        seed=args.seed,
        sources=[str(s) for s in args.sim] + ([str(args.coco)] if args.coco else []),
        paint_fraction=args.paint_fraction if agnostic else 0.0,
        workers=args.workers,
        checkpoint_every=args.checkpoint_every,
    )
    print(
        f"training on {len(samples)} samples"
        + (f" and painted scenes ({tc.paint_fraction:.0%})" if agnostic else "")
        + f", {cfg.num_classes} classes, {tc.iterations} iterations",
        file=sys.stderr,
    )
    train(samples, cfg, tc, args.out, init=args.init, resume=args.resume)
    print(f"checkpoint {args.out}")
    return 0


def cmd_export(args) -> int:
    from models.export import export_onnx, load_checkpoint

    net, ckpt = load_checkpoint(args.checkpoint)
    version = (
        args.version
        or f"foodseg-{ckpt['data']['fingerprint']}-{ckpt.get('iterations_done', ckpt['train']['iterations'])}it"
    )
    extra = {"training": json.dumps({"data": ckpt["data"], "train": ckpt["train"], "seconds": ckpt["seconds"]})}
    export_onnx(
        net,
        args.out,
        model_version=version,
        extra_metadata=extra,
        full_size_masks=args.full_size_masks,
        score_floor=args.score_floor,
    )
    print(f"exported {args.out} ({args.out.stat().st_size / 1e6:.2f} MB), version {version}, onnxruntime matches torch")
    if args.val_sim:
        from models.data import read_sim_cache
        from models.evaluate import choose_score_threshold
        from models.export import set_metadata
        from server.pipeline.segment import OnnxSegmenter

        seg = OnnxSegmenter(args.out)
        samples = read_sim_cache(args.val_sim, args.val_limit)
        source = f"{len(samples)} validation scenes of {args.val_sim.name}"
        if args.val_painted:
            samples += painted_validation(args.val_painted, seg.labels)
            source += f" and {args.val_painted} painted scenes (seed 12345)"
        threshold, rows = choose_score_threshold(seg, samples, seg.labels)
        print(f"score threshold on {source}:")
        for r in rows:
            print(
                f"  {r['threshold']:.2f}: matched IoU {r['matched_iou']:.3f}, mean IoU {r['mean_iou']:.3f}, "
                f"recall@0.5 {r['recall_50']:.3f}, class acc {r['class_accuracy']:.3f}, FP/image {r['false_pos_per_image']:.2f}"
            )
        set_metadata(
            args.out,
            {
                "score_threshold": f"{threshold:g}",
                "score_threshold_source": f"best matched IoU on {source}",
            },
        )
        print(f"wrote score_threshold {threshold:g} into {args.out}")
    elif args.threshold_from:
        import onnx

        from models.export import set_metadata

        earlier = {p.key: p.value for p in onnx.load(str(args.threshold_from), load_external_data=False).metadata_props}
        if "score_threshold" not in earlier:
            raise SystemExit(f"{args.threshold_from} has no score_threshold in its metadata")
        kept = {k: earlier[k] for k in ("score_threshold", "score_threshold_source") if k in earlier}
        set_metadata(args.out, kept)
        print(f"wrote score_threshold {kept['score_threshold']} (from {args.threshold_from}) into {args.out}")
    return 0


def painted_validation(n: int, labels: tuple[str, ...], seed: int = 12345):
    """n painted scenes at 640x480 as samples in `labels` ids (which must hold food, plate, bowl)."""
    import numpy as np

    from models.data import InstanceSample
    from models.randomize import LABELS_PAINTED, paint_scene

    ids = np.array([0] + [labels.index(x) for x in LABELS_PAINTED[1:]])
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        s = paint_scene(rng, 480, 640)
        out.append(InstanceSample(s.rgb, s.masks, ids[s.class_ids]))
    return out


def cmd_eval(args) -> int:
    from models.data import amodal_references
    from models.evaluate import evaluate, format_report
    from server.pipeline.segment import OnnxSegmenter

    seg = OnnxSegmenter(args.model, score_threshold=args.score_threshold)
    samples, labels = _load_sources(args, seg.labels)
    if args.amodal_references:
        ref_ids = {i for i, x in enumerate(labels) if x in seg.reference_classes}
        samples = [amodal_references(s, ref_ids) for s in samples]
    metrics = evaluate(seg, samples, labels)
    print(
        f"model {args.model} version {seg.model_version}, score threshold {seg.score_threshold:g} ({seg.score_threshold_source})"
    )
    print(format_report(metrics))
    if args.json:
        args.json.write_text(json.dumps(metrics, indent=1))
    return 0


def cmd_convert_semantic(args) -> int:
    from models.convert import convert_semantic

    counts = convert_semantic(
        args.images,
        args.masks,
        args.classes,
        args.out,
        background=args.background,
        ignore=tuple(args.ignore),
        min_area_px=args.min_area,
    )
    print(
        f"wrote {args.out}: {counts['images']} images, {counts['instances']} instances of {counts['classes_used']} classes"
        + (f"; {len(counts['skipped'])} images without a mask skipped" if counts["skipped"] else "")
    )
    return 0


def main(argv: list[str] | None = None) -> int:
    """Run the `model` subcommands on their own (`python -m models.cli model train ...`)."""
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    parser = argparse.ArgumentParser(prog="foodvol")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
