"""Segmenter latency at 640x480: the shipped FoodSeg ONNX vs a stock torchvision Mask R-CNN.

    .venv/bin/python -m bench.segmenter [--stock /work/cache/maskrcnn_r50.onnx] [--runs 50] [--stock-runs 0]

Both run with onnxruntime (CPU) in the same process, one after the other, on the same image
(a simulated capture when client_sim is available, else seeded noise). Timed are
`session.run` alone (the network and its in-graph post-processing) and the full
`OnnxSegmenter.segment` call (plus thresholds, grouping, references). The stock model comes
from bench.results_doc import records
from bench/export_maskrcnn.py (random weights: it returns up to 100 detections, whose count
is printed, as its mask head cost grows with them); `--stock-runs 0` times the shipped model only.

    .venv/bin/python -m bench.segmenter --compare other.onnx [--runs 40] [--stock-runs 0]

times the shipped model and another ONNX (e.g. a candidate) with their runs interleaved, one
call of each in turn, so that a shared machine's changing load falls on both alike.

    .venv/bin/python -m bench.segmenter --accuracy 100 [--plate-meals-only]

renders that many fresh held-out captures (typical profile, seed 99: not a seed of the training
or test caches; all foods, or plate meals only, which the geometry can measure without a bowl
module) and prints the shipped model's mask IoU and class accuracy, and the end-to-end volume
MAPE of measure_scene with the true masks vs with the segmenter's on the same items: the gap in
points, split into what the masks and what the class labels cause, overall and per food.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

from bench.machine import cpu_name, describe
from bench.results_doc import records
from server.pipeline.detections import Segmentation
from server.pipeline.segment import OnnxSegmenter

ROOT = Path(__file__).resolve().parents[1]


def test_image(h: int, w: int) -> tuple[np.ndarray, str]:
    try:
        from client_sim.generate import make_capture

        rgb = make_capture(np.random.default_rng(7), profile="typical").to_inputs().rgb
        if rgb.shape[:2] == (h, w):
            return rgb, "simulated capture (seed 7)"
    except Exception as exc:  # the simulator is optional here; noise is a fair input for timing
        print(f"(no simulated image: {exc!r}; using noise)")
    return np.random.default_rng(7).integers(0, 256, (h, w, 3), dtype=np.uint8), "seeded noise"


def time_interleaved(fns: list, runs: int, warmup: int) -> list[np.ndarray]:
    """Milliseconds of each of fns, called in turn runs times (after warmup rounds)."""
    for _ in range(warmup):
        for fn in fns:
            fn()
    out = [np.empty(runs) for _ in fns]
    for i in range(runs):
        for k, fn in enumerate(fns):
            t = time.perf_counter()
            fn()
            out[k][i] = time.perf_counter() - t
    return [x * 1e3 for x in out]


def time_calls(fn, runs: int, warmup: int) -> np.ndarray:
    for _ in range(warmup):
        fn()
    out = np.empty(runs)
    for i in range(runs):
        t = time.perf_counter()
        fn()
        out[i] = time.perf_counter() - t
    return out * 1e3


def draw_capture(rng: np.random.Generator, plate_meals_only: bool):
    """One fresh capture (typical profile, masks in the truth). plate_meals_only draws 1-3 plate
    foods as `foodvol sim run --plate-meals-only` does (a meal that does not fit at serving
    sizes loses its last food); otherwise the simulator's own random meal, bowls included."""
    from client_sim.generate import make_capture
    from client_sim.scene import PLATE_FOODS

    while True:
        meal = None
        if plate_meals_only:
            meal = [str(x) for x in rng.choice(PLATE_FOODS, size=int(rng.integers(1, 4)), replace=False)]
        while True:
            try:
                return make_capture(rng, profile="typical", foods=meal)
            except ValueError:  # the foods do not fit: drop one, or redraw a random meal
                if meal is None or len(meal) == 1:
                    break
                meal = meal[:-1]


def item_records(cap, seg: OnnxSegmenter) -> tuple[list[dict], Segmentation]:
    """Mask IoU, class and end-to-end volume error of each true food item of one capture.

    The volumes come from measure_scene three times on the same capture: with the true masks and
    labels, with the segmenter's masks and labels, and with the segmenter's masks carrying the
    labels of the true items they pair with, which splits the segmenter's extra error into the
    part its masks cause and the part its class labels cause (through the shape priors).
    Keys: label, pred (None = missed), iou, area_ratio (found / true mask pixels), err_true,
    err_seg, err_seg_true_label (relative errors; NaN where the geometry could not measure).
    Returns the records and the segmentation. Raises PipelineError when no support plane is found.
    """
    from scipy.optimize import linear_sum_assignment

    from core.errors import PipelineError
    from models.evaluate import mask_iou_matrix
    from server.pipeline.run import measure_scene, run_pipeline

    inputs = cap.to_inputs()
    items = cap.truth["items"]
    gt = [cap.instance_mask == it["mask_index"] for it in items]
    gt_labels = [it["label"] for it in items]
    truth_ml = np.array([it["volume_ml"] for it in items])
    refs = [cap.reference_mask == r["mask_index"] for r in cap.truth["references"]]
    out = seg.segment(inputs.rgb, ())
    masks = [d.mask for d in out.items]
    iou = mask_iou_matrix(gt, masks)
    paired = {g: p for g, p in zip(*linear_sum_assignment(-iou)) if iou[g, p] >= 0.5} if iou.size else {}
    relabelled = [d.label for d in out.items]
    for g, p in paired.items():
        relabelled[p] = gt_labels[g]
    seg_refs = [d.mask for d in out.references]
    true_ml = np.array([v.volume_ml for v in measure_scene(inputs, gt, gt_labels, refs).items])
    seg_ml = np.array([v.volume_ml for v in measure_scene(inputs, masks, [d.label for d in out.items], seg_refs).items])
    relabelled_ml = np.array([v.volume_ml for v in measure_scene(inputs, masks, relabelled, seg_refs).items])
    # The server's own path: the segmenter inside run_pipeline, where the stages that keep off
    # the food start from its reach while the edge re-cuts run (its items are out.items, in order).
    try:
        served = run_pipeline(dataclasses.replace(inputs, masks=None, items=()), segmenter=seg).items
    except PipelineError:
        served = ()
    # paired by position only if it is the same segmentation (the same items, in order)
    same = len(served) == len(out.items) and all(np.array_equal(a.box, b.box) for a, b in zip(served, out.items))
    served_ml = np.array([v.volume_ml for v in served] if same else [np.nan] * len(out.items), dtype=float)
    records = []
    for g, label in enumerate(gt_labels):
        p = paired.get(g)

        def rel(ml: float | None, truth: float = truth_ml[g]) -> float:
            return float("nan") if ml is None else abs(ml - truth) / truth  # None: not measured (e.g. out of view)

        records.append(
            {
                "label": label,
                "pred": out.items[p].label if p is not None else None,
                "iou": float(iou[g, p]) if p is not None else 0.0,
                "area_ratio": float(masks[p].sum() / gt[g].sum()) if p is not None else 0.0,
                "err_true": rel(true_ml[g]),
                "err_seg": rel(seg_ml[p]) if p is not None else float("nan"),
                "err_seg_true_label": rel(relabelled_ml[p]) if p is not None else float("nan"),
                "err_served": rel(served_ml[p]) if p is not None and p < len(served_ml) else float("nan"),
            }
        )
    return records, out


def volume_gap(records: list[dict]) -> dict:
    """MAPEs (%) over the items measured with the true masks AND found by the segmenter, so the
    gap (segmenter minus true masks, in points) compares the same items; misses are counted apart."""
    measurable = [r for r in records if np.isfinite(r["err_true"])]
    both = [r for r in measurable if np.isfinite(r["err_seg"])]
    mape = lambda key, rs: 100 * float(np.mean([r[key] for r in rs])) if rs else float("nan")  # noqa: E731
    true, seg, relabel = mape("err_true", both), mape("err_seg", both), mape("err_seg_true_label", both)
    return {
        "served": mape("err_served", [r for r in both if np.isfinite(r.get("err_served", np.nan))]),
        "n": len(both),
        "n_missed": len(measurable) - len(both),
        "true": true,
        "seg": seg,
        "gap": seg - true,
        "mask_part": relabel - true,
        "label_part": seg - relabel,
        "seg_misses_100": 100 * float(np.mean([r["err_seg"] if np.isfinite(r["err_seg"]) else 1.0 for r in measurable]))
        if measurable
        else float("nan"),
    }


def accuracy(
    model: Path,
    n: int,
    threads: int,
    score_threshold: float | None,
    seed: int = 99,
    plate_meals_only: bool = False,
    mask_threshold: float | None = None,
    refine_iterations: int | None = None,
) -> None:
    from core.errors import PipelineError
    from models.evaluate import score_image, summarise
    from server.settings import Settings

    # The server's post-processing (server.app builds its segmenter from these settings).
    defaults = Settings.model_fields
    if mask_threshold is None:
        mask_threshold = defaults["mask_threshold"].default
    refine = {} if refine_iterations is None else {"refine_iterations": refine_iterations}
    seg = OnnxSegmenter(
        model,
        score_threshold=score_threshold,
        mask_threshold=mask_threshold,
        min_area_px=defaults["min_area_px"].default,
        intra_op_threads=threads,
        **refine,
    )
    rng = np.random.default_rng(seed)
    scored, records, failed, t0 = [], [], 0, time.time()
    for _ in range(n):
        cap = draw_capture(rng, plate_meals_only)
        try:
            rows, out = item_records(cap, seg)
        except PipelineError:
            failed += 1
            continue
        records += rows
        gt_masks = [cap.instance_mask == it["mask_index"] for it in cap.truth["items"]]
        scored += score_image(
            gt_masks, [r["label"] for r in rows], [d.mask for d in out.items], [d.label for d in out.items]
        )
    m = summarise(scored, n - failed)
    meals = "plate meals only (1-3 plate foods)" if plate_meals_only else "all foods (bowls included)"
    print(
        f"held-out accuracy: {n} fresh captures (typical profile, {meals}, seed {seed}), {m['n_instances']} food items, "
        f"score threshold {seg.score_threshold:g} ({seg.score_threshold_source}), mask threshold {seg.mask_threshold:g}, "
        f"min area {seg.min_area_px} px, edge refinement {seg.refine_iterations} GrabCut iterations, {time.time() - t0:.0f} s; "
        f"{failed} captures without a support plane skipped"
    )
    print(
        f"  mean mask IoU {m['mean_iou']:.3f}, class accuracy {m['class_accuracy']:.3f}, recall@0.5 {m['recall_50']:.3f}, "
        f"false positives/image {m['false_pos_per_image']:.2f}"
    )
    v = volume_gap(records)
    print(
        f"  volume MAPE on the same {v['n']} items: true masks {v['true']:.1f} %, segmenter {v['seg']:.1f} %: "
        f"gap {v['gap']:+.1f} points (masks {v['mask_part']:+.1f}, class labels {v['label_part']:+.1f}); "
        f"{v['n_missed']} measurable items missed; segmenter counting misses as 100 %: {v['seg_misses_100']:.1f} %"
    )
    print(f"  the same items through the server's path (run_pipeline with the segmenter): MAPE {v['served']:.1f} %")
    print(
        f"  {'food':<16} {'n':>3} {'IoU':>5} {'area':>5} {'acc':>5} {'MAPE true':>9} {'MAPE seg':>8} {'gap':>6} "
        f"{'masks':>6} {'labels':>6}  confused with"
    )
    for label in sorted({r["label"] for r in records}):
        rs = [r for r in records if r["label"] == label]
        found = [r for r in rs if r["pred"] is not None]
        g = volume_gap(rs)
        acc = np.mean([r["pred"] == label for r in found]) if found else float("nan")
        ratio = np.median([r["area_ratio"] for r in found]) if found else float("nan")
        wrong = sorted({r["pred"] for r in found if r["pred"] != label})
        print(
            f"  {label:<16} {len(rs):>3} {np.mean([r['iou'] for r in rs]):>5.2f} {ratio:>5.2f} {acc:>5.2f} "
            f"{g['true']:>8.1f}% {g['seg']:>7.1f}% {g['gap']:>+6.1f} {g['mask_part']:>+6.1f} {g['label_part']:>+6.1f}  "
            f"{', '.join(wrong)}"
        )


@records("segmenter")
def main(argv: list[str] | None = None) -> int:
    import onnxruntime as ort

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, default=ROOT / "models" / "foodseg.onnx")
    parser.add_argument("--stock", type=Path, default=Path("/work/cache/maskrcnn_r50.onnx"))
    parser.add_argument("--runs", type=int, default=50, help="timed runs of the shipped model")
    parser.add_argument("--stock-runs", type=int, default=15, help="timed runs of the stock model (slow)")
    parser.add_argument("--threads", type=int, default=2, help="onnxruntime intra-op threads")
    parser.add_argument("--compare", type=Path, help="time this ONNX against --model, runs interleaved")
    parser.add_argument(
        "--accuracy", type=int, metavar="N", help="instead: accuracy and volume MAPE on N fresh captures"
    )
    parser.add_argument(
        "--score-threshold",
        type=float,
        help="OnnxSegmenter score threshold (--accuracy); default: the model's own (metadata), else 0.5",
    )
    parser.add_argument("--seed", type=int, default=99, help="simulator seed of the fresh captures (--accuracy)")
    parser.add_argument(
        "--mask-threshold",
        type=float,
        help="OnnxSegmenter mask threshold (--accuracy); default: the server's (FOODVOL_MASK_THRESHOLD's default)",
    )
    parser.add_argument(
        "--refine-iterations",
        type=int,
        help="(--accuracy) OnnxSegmenter edge refinement (GrabCut iterations, 0 = off); default: OnnxSegmenter's",
    )
    parser.add_argument(
        "--plate-meals-only",
        action="store_true",
        help="(--accuracy) meals of 1-3 plate foods, no bowl scenes (the geometry has no bowl module)",
    )
    args = parser.parse_args(argv)
    if args.accuracy:
        accuracy(
            args.model,
            args.accuracy,
            args.threads,
            args.score_threshold,
            args.seed,
            args.plate_meals_only,
            args.mask_threshold,
            args.refine_iterations,
        )
        return 0
    with_stock = args.stock_runs > 0 and not args.compare
    if with_stock and not args.stock.is_file():
        raise SystemExit(
            f"{args.stock} not found; make it with bench/export_maskrcnn.py (see its docstring), "
            "or time the shipped model alone with --stock-runs 0"
        )

    h, w = 480, 640
    rgb, source = test_image(h, w)
    tensor = np.ascontiguousarray(rgb.transpose(2, 0, 1), dtype=np.float32) / 255.0
    if args.compare:
        segs = [OnnxSegmenter(p, intra_op_threads=args.threads) for p in (args.model, args.compare)]
        print(f"machine: {describe()}, onnxruntime {ort.__version__}")
        print(f"settings: {w}x{h} {source}, intra-op threads {args.threads}, runs interleaved, warm-up 3 rounds")
        raws = time_interleaved([lambda s=s: s._session.run(None, {s._input_name: tensor}) for s in segs], args.runs, 3)
        fulls = time_interleaved([lambda s=s: s.segment(rgb) for s in segs], max(5, args.runs // 3), 1)
        for s, raw, full in zip(segs, raws, fulls):
            print(
                f"{s.path} ({s.model_version}, {s.path.stat().st_size / 1e6:.1f} MB): session.run p50 "
                f"{np.percentile(raw, 50):.1f} ms p99 {np.percentile(raw, 99):.1f} ms (n={len(raw)}); "
                f"segment() p50 {np.percentile(full, 50):.1f} ms (n={len(full)})"
            )
        return 0
    print(
        f"machine: {cpu_name()}, {os.cpu_count()} logical CPUs, load average {os.getloadavg()[0]:.2f} "
        f"(shared), {platform.python_implementation()} {platform.python_version()}, onnxruntime {ort.__version__}"
    )
    print(f"settings: {w}x{h} {source}, intra-op threads {args.threads}, warm-up 3 runs\n")
    rows = {}
    models = [("shipped", args.model, args.runs)] + ([("stock", args.stock, args.stock_runs)] if with_stock else [])
    for name, path, runs in models:
        seg = OnnxSegmenter(path, score_threshold=0.5, intra_op_threads=args.threads)
        n_out = len(seg._session.run(None, {seg._input_name: tensor})[2])
        raw = time_calls(lambda s=seg: s._session.run(None, {s._input_name: tensor}), runs, 3)
        full = time_calls(lambda s=seg: s.segment(rgb), max(5, runs // 3), 1)
        rows[name] = (raw, full)
        print(
            f"{name:8s} {path.name} ({path.stat().st_size / 1e6:.1f} MB, {n_out} raw detections): "
            f"session.run p50 {np.percentile(raw, 50):7.1f} ms  p99 {np.percentile(raw, 99):7.1f} ms (n={runs}); "
            f"segment() p50 {np.percentile(full, 50):7.1f} ms (n={len(full)})"
        )
    if not with_stock:
        print("\n(stock model not timed: --stock-runs 0; target: shipped p50 <= 100 ms)")
        return 0
    ratio50 = np.percentile(rows["stock"][0], 50) / np.percentile(rows["shipped"][0], 50)
    ratio99 = np.percentile(rows["stock"][0], 99) / np.percentile(rows["shipped"][0], 99)
    full50 = np.percentile(rows["stock"][1], 50) / np.percentile(rows["shipped"][1], 50)
    print(
        f"\nstock / shipped, session.run: {ratio50:.1f}x at p50, {ratio99:.1f}x at p99; segment(): {full50:.1f}x at p50"
    )
    print("(issue 17's target: >= 50x; a whole capture through HTTP is timed by bench.ingest)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
