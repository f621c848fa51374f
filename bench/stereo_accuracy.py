"""Volume accuracy of stereo captures on FOODCAM's protocol (Raju & Sazonov 2021, Table 4).

FOODCAM's five food models (client_sim.foodcam_models: chickpeas 100 mL, French fries 180 mL,
popcorn 130 mL, a brownie 135 mL, a banana 120 mL, each a solid of exactly that volume) on a
32 cm tray, each at --positions random places within 30 cm of the rig's axis, --trials
captures at each place (trials differ in sensor noise, projector flicker and room light
only), rendered by client_sim.ir_camera for the FOODCAM rig (152.4 mm baseline, 152.4 cm
above the table, f = 2414 px) and, with the same layout seen at the same angles, the phone
pair (50 mm, 40 cm). Depth from server.pipeline.stereo.depth_from_stereo, volumes from
server.pipeline.run.measure_scene with the true masks (by default without labels, as FOODCAM's voxel integration: the replicas are solid
mouldings, which the pipeline's priors for loose chickpeas and fries would undercount). Each
capture is measured twice: with our hole filling and with FOODCAM's Gaussian interpolation +
median filter in its place (the depth measure_scene gets is swapped in for the one
depth_from_stereo(pair, StereoParams(fill=...)) gave).

Prints per rig, fill and food: n, bias, MAPE, the sd over trials at one position and over
positions (as Table 4 reports), the share of truths within the reported volume_ml_sd and
within the stereo-term proposal (see --help of the columns below), the depth's coverage of the
food and the tray, the matcher's measured disparity sd and the depth resolution at the tray
(FOODCAM's eq. 1), then the time per capture, with the machine and settings. FOODCAM reported
5.6 % mean absolute error.

    nice -n 10 .venv/bin/python -m bench.stereo_accuracy --positions 3 --trials 4
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from collections import defaultdict

import numpy as np
from tqdm import tqdm

from bench.machine import describe
from client_sim import foodcam_models as F
from client_sim.ir_camera import FOODCAM, PHONE, StereoRig
from client_sim.stereo import make_stereo_capture
from server.pipeline.depth import depth_source
from server.pipeline.run import PipelineParams, measure_scene
from server.pipeline.stereo import StereoParams

DEVICE_PATTERN_SEED = 424242  # one projector per rig, as one device is one pattern


def trial_capture(rig: StereoRig, tr: F.Trial, yaw: float, models: dict):
    """The stereo capture of one Table-4 trial on `rig` (masks supplied); `models` caches the
    food models by (label, seed)."""
    key = (tr.label, tr.model_seed)
    if key not in models:
        models[key] = F.model(tr.label, tr.model_seed)
    scale = rig.height_m / FOODCAM.height_m  # the same viewing angles on every rig
    sim = F.tray_scene(models[key], np.random.default_rng(tr.scene_seed))
    return make_stereo_capture(
        np.random.default_rng(tr.noise_seed),
        sim=sim,
        with_masks=True,
        rig=rig,
        offset_m=(tr.offset_m[0] * scale, tr.offset_m[1] * scale),
        yaw_rad=yaw,
        pattern_seed=DEVICE_PATTERN_SEED,
        texture_seed=tr.scene_seed,
    )


def table_yaw(seed: int) -> float:
    """The tray's rotation about the vertical for a run seeded `seed` (the same for every trial)."""
    return float(np.random.default_rng(seed).uniform(0, 2 * np.pi))


def first_trials(seed: int, positions: int) -> tuple[list, float]:
    """The Table 4 layout's first trial at each of `positions` positions per model, and the yaw."""
    return [t for t in F.table4_layout(seed, positions, 1) if t.trial == 0], table_yaw(seed)


def with_true_depth(cap, inp):
    """The trial's inputs with the simulator's exact depth in place of the stereo pair (the
    matcher's error taken out), on the rectified left camera."""
    return dataclasses.replace(
        inp,
        stereo=None,
        depth_m=cap.depth_truth_m.astype(np.float32),
        depth_intrinsics=inp.stereo.intrinsics,
        depth_step_m=0.0,
    )


def run(rig: StereoRig, layout: list[F.Trial], yaw: float, fills: tuple[str, ...], with_labels: bool) -> dict:
    rows: dict[str, list[dict]] = defaultdict(list)
    models: dict[tuple[str, int], F.FoodModel] = {}
    for tr in tqdm(layout, desc=rig.name, file=sys.stderr, leave=False):
        cap = trial_capture(rig, tr, yaw, models)
        inputs = cap.to_inputs()
        item = cap.truth["items"][0]
        mask = inputs.masks == item["mask_index"]
        tray = (cap.reference_mask > 0) & ~mask
        depths = {}  # one matching per hole filling: ours-platescale shares ours'
        for fill in fills:
            if fill == "ours-platescale":
                params = StereoParams(fill="ours", scale_relative_sd=float("inf"))
            else:
                params = StereoParams(fill=fill)
            t0 = time.perf_counter()
            try:
                if params.fill not in depths:  # for its coverage figures, as measure_scene matches it
                    depths[params.fill] = depth_source(inputs, params, [mask]).stereo
                depth = depths[params.fill]
                sv = measure_scene(
                    inputs, [mask], [item["label"] if with_labels else None], params=PipelineParams(stereo=params)
                )
            except Exception as exc:  # a failed capture is counted and shown, never hidden
                rows[fill + "_failed"].append({"trial": tr, "error": f"{type(exc).__name__}: {exc}"})
                tqdm.write(f"{rig.name} {fill} {tr.label} position {tr.position} trial {tr.trial} failed: {exc}")
                continue
            dt = time.perf_counter() - t0
            est = sv.items[0]
            rows[fill].append(
                {
                    "label": tr.label,
                    "position": tr.position,
                    "truth": item["volume_ml"],
                    "envelope": item["envelope_volume_ml"],
                    "est": est.volume_ml,
                    "sd": est.volume_ml_sd,
                    "cov_food": float((depth.depth_m[mask] > 0).mean()),
                    "cov_tray": float((depth.depth_m[tray] > 0).mean()),
                    "matched_food": float((depth.source[mask] == 1).mean()),
                    "disp_sd": depth.disparity_sd_px,
                    "dz_mm": depth.depth_resolution_mm,
                    "t": dt,
                }
            )
    return rows


def report(rig: StereoRig, fill: str, rows: list[dict], failed: list[dict]) -> None:
    print(f"\n{rig.name} rig, fill={fill}: {len(rows)} captures measured, {len(failed)} failed")
    print(
        f"{'food':<13} {'n':>3} {'truth':>6} {'env':>6} {'bias%':>6} {'MAPE%':>6} {'sdTrial%':>8} {'sdPos%':>7} "
        f"{'in1sd':>6} {'in2sd':>6} {'covF':>5} {'covT':>5} {'matchF':>6}"
    )
    by = defaultdict(list)
    for r in rows:
        by[r["label"]].append(r)
    all_e = []
    for label in F.FOODCAM_VOLUMES_ML:
        rs = by.get(label, [])
        if not rs:
            continue
        e = np.array([r["est"] / r["truth"] - 1 for r in rs]) * 100
        all_e += list(e)
        pos = defaultdict(list)
        for r, ei in zip(rs, e):
            pos[r["position"]].append(ei)
        sd_trial = np.mean([np.std(v, ddof=1) for v in pos.values() if len(v) > 1]) if len(rs) > 1 else np.nan
        sd_pos = np.std([np.mean(v) for v in pos.values()], ddof=1) if len(pos) > 1 else np.nan
        in1 = np.mean([abs(r["est"] - r["truth"]) <= r["sd"] for r in rs]) * 100
        in2 = np.mean([abs(r["est"] - r["truth"]) <= 2 * r["sd"] for r in rs]) * 100
        print(
            f"{label:<13} {len(rs):>3} {rs[0]['truth']:>6.1f} {np.mean([r['envelope'] for r in rs]):>6.1f} "
            f"{e.mean():>+6.2f} {np.abs(e).mean():>6.2f} {sd_trial:>8.2f} {sd_pos:>7.2f} {in1:>6.0f} {in2:>6.0f} "
            f"{np.mean([r['cov_food'] for r in rs]):>5.3f} {np.mean([r['cov_tray'] for r in rs]):>5.3f} "
            f"{np.mean([r['matched_food'] for r in rs]):>6.3f}"
        )
    if all_e:
        a = np.abs(all_e)
        in1 = np.mean([abs(r["est"] - r["truth"]) <= r["sd"] for r in rows]) * 100
        in2 = np.mean([abs(r["est"] - r["truth"]) <= 2 * r["sd"] for r in rows]) * 100
        print(
            f"{'ALL':<13} {len(rows):>3} {'':>6} {'':>6} {np.mean(all_e):>+6.2f} {a.mean():>6.2f} {'':>8} {'':>7} "
            f"{in1:>6.0f} {in2:>6.0f} {np.mean([r['cov_food'] for r in rows]):>5.3f} "
            f"{np.mean([r['cov_tray'] for r in rows]):>5.3f} {np.mean([r['matched_food'] for r in rows]):>6.3f}"
        )
    if rows:
        z_err = np.array([(r["est"] - r["truth"]) / r["sd"] for r in rows])
        print(f"RMS(error / reported sd): {np.sqrt(np.mean(z_err**2)):.2f} (a calibrated sd gives 1)")
    d = np.array([r["disp_sd"] for r in rows])
    z = np.array([r["dz_mm"] for r in rows])
    t = np.array([r["t"] for r in rows]) * 1000
    print(
        f"matcher disparity sd (measured on each capture): median {np.median(d):.3f} px; depth resolution at the "
        f"tray (eq. 1 with it): median {np.median(z):.2f} mm; stereo + geometry per capture: median {np.median(t):.0f} ms"
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--positions", type=int, default=3, help="tray positions per food model")
    ap.add_argument("--trials", type=int, default=4, help="captures per position")
    ap.add_argument("--seed", type=int, default=2027)
    ap.add_argument("--rigs", default="foodcam,phone")
    ap.add_argument(
        "--fills",
        default="ours,foodcam",
        help="ours, foodcam (FOODCAM's Gaussian interpolation + median), none, or ours-platescale (ours with the "
        "plate check alone setting the depth scale, as before the stereo scale prior)",
    )
    ap.add_argument("--foods", default="", help="comma-separated subset of the five models")
    ap.add_argument(
        "--first-trials",
        type=int,
        default=0,
        help="measure only the first N trials at each position of the --trials layout (the same captures as "
        "the full run's first N; 0 = all)",
    )
    ap.add_argument(
        "--labels",
        choices=("none", "true"),
        default="none",
        help="labels given to measure_scene: none (default: FOODCAM's label-free voxel integration; the replicas "
        "are solid mouldings, which the pipeline's per-class priors for loose chickpeas and fries do not model) "
        "or the true class names",
    )
    args = ap.parse_args(argv)
    print(f"machine: {describe()}")
    print(
        f"settings: seed={args.seed}, labels={args.labels}, {args.positions} positions x {args.trials} trials "
        f"per model{f' (the first {args.first_trials} measured)' if args.first_trials else ''}, models "
        f"{args.foods or ','.join(F.FOODCAM_VOLUMES_ML)}, rigs {args.rigs}, fills {args.fills}, masks supplied; "
        "columns: sdTrial = mean sd of the error over trials at one position, sdPos = sd over positions of their "
        "mean; in1sd / in2sd = share of truths within 1 / 2 reported volume_ml_sd (a calibrated sd covers 68 / 95 %); "
        "covF/covT = share of food / tray pixels with depth; matchF = share of "
        "food pixels matched (not filled)"
    )
    labels = tuple(x for x in args.foods.split(",") if x)
    layout = F.table4_layout(args.seed, args.positions, args.trials, labels=labels)
    if args.first_trials:
        layout = [t for t in layout if t.trial < args.first_trials]
    yaw = table_yaw(args.seed)
    rigs = {"foodcam": FOODCAM, "phone": PHONE}
    fills = tuple(args.fills.split(","))
    for name in args.rigs.split(","):
        rig = rigs[name]
        rows = run(rig, layout, yaw, fills, args.labels == "true")
        for fill in fills:
            report(rig, fill, rows[fill], rows[fill + "_failed"])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
