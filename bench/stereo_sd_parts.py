"""The two stereo-specific parts of volume_ml_sd, measured on simulated Table-4 captures.

For the first trial at each position of bench.stereo_accuracy's protocol (pass a seed that
bench does not use, so that what is set from these figures stays held out from it), each
capture is measured with the true masks and no labels, once on its stereo depth and once on
the simulator's exact depth, and this prints per capture:

- ratio: the item's mean disparity error (estimate minus f B / z_true, over the item's pixels
  with depth) over the capture's measured disparity sd, and 1 / N_eff, the independent part's
  share of it (N_eff = footprint / the matcher's window, as uncertainty.py counts it);
- dh: that mean disparity error as a mean height error (mm, times z^2 / (f B) at the item's
  median depth), and ind: the independent part's sd in mm (dz / sqrt(N_eff), as
  uncertainty.py counts it); the common part c of UncertaintyParams.stereo_common_height_m
  satisfies E[dh^2] = E[ind^2] + c^2;
- the share of the occluded gap behind the item's edges counted as food, read from the stereo
  depth and from the exact depth, and the gap in % of the true volume.

Then the summary over all captures: the median |ratio|, the RMS ratio and the RMS height error
with the independent part taken out, and the RMS of the stereo share's error against the
exact one.

    nice -n 10 .venv/bin/python -m bench.stereo_sd_parts --seed 7 --rig foodcam
"""

from __future__ import annotations

import argparse
import sys
from contextlib import contextmanager

import numpy as np
from tqdm import tqdm

import server.pipeline.run as run_mod
from bench.machine import describe
from bench.stereo_accuracy import first_trials, trial_capture, with_true_depth
from client_sim.ir_camera import FOODCAM, PHONE
from server.pipeline.run import measure_scene
from server.pipeline.uncertainty import UncertaintyParams


@contextmanager
def recording(seen: list):
    """Record each item's (field, integral, depth) as the pipeline measures it."""
    inner = run_mod.item_volume

    def wrapped(field, integral, shaped, cond, depth, *a, **k):
        seen.append((field, integral, depth))
        return inner(field, integral, shaped, cond, depth, *a, **k)

    run_mod.item_volume = wrapped
    try:
        yield
    finally:
        run_mod.item_volume = inner


def measure(rig, tr, yaw: float, models: dict, window_px: float) -> dict:
    cap = trial_capture(rig, tr, yaw, models)
    inp = cap.to_inputs()
    item = cap.truth["items"][0]
    truth_ml = item["volume_ml"]
    mask = inp.masks == item["mask_index"]
    exact = with_true_depth(cap, inp)
    seen: list = []
    with recording(seen):
        v_st = measure_scene(inp, [mask], [None]).items[0].volume_ml
        v_ex = measure_scene(exact, [mask], [None]).items[0].volume_ml
    (field, integral, depth), (_, integral_ex, _) = seen
    st = depth.stereo
    zt = cap.depth_truth_m
    own = field.own > 0
    d_true = np.where(zt > 0, st.intrinsics.fx * st.baseline_m / np.where(zt > 0, zt, 1.0), np.nan)
    e = (st.disparity_px - d_true)[own]
    e = e[np.isfinite(e)]
    z_item = float(np.median(depth.depth_m[own & (depth.depth_m > 0)]))
    n_eff = max(own.sum() / window_px, 1.0)
    mm_per_px = z_item**2 / (st.intrinsics.fx * st.baseline_m) * 1e3
    return {
        "dh_mm": float(np.mean(e)) * mm_per_px,
        "ind_mm": st.depth_resolution_mm_at(z_item) / np.sqrt(n_eff),
        "label": tr.label,
        "position": tr.position,
        "err_st": v_st / truth_ml * 100 - 100,
        "err_ex": v_ex / truth_ml * 100 - 100,
        "ratio": float(np.mean(e)) / st.disparity_sd_px,
        "inv_neff": 1.0 / n_eff,
        "share_st": integral.gap_share_mean,
        "share_ex": integral_ex.gap_share_mean,
        "gap_pct": integral.gap_m3 * 1e6 / truth_ml * 100,
        "gap_ex_pct": integral_ex.gap_m3 * 1e6 / truth_ml * 100,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--positions", type=int, default=3)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--rig", choices=("foodcam", "phone"), default="foodcam")
    args = ap.parse_args(argv)
    rig = {"foodcam": FOODCAM, "phone": PHONE}[args.rig]
    window_px = UncertaintyParams().stereo_window_px
    print(f"machine: {describe()}")
    print(
        f"settings: seed={args.seed}, rig {rig.name}, trial 0 of each of {args.positions} positions per model, "
        "masks supplied, no labels; volume errors and gaps in % of the true volume"
    )
    layout, yaw = first_trials(args.seed, args.positions)
    models: dict = {}
    rows = []
    print(
        f"{'food':<13} {'pos':>3} {'err_st':>7} {'err_ex':>7} {'ratio':>7} {'1/Neff':>7} {'dh_mm':>6} {'ind_mm':>6} "
        f"{'shareSt':>7} {'shareEx':>7} {'gap%':>6} {'gapEx%':>6}"
    )
    for tr in tqdm(layout, file=sys.stderr, leave=False):
        r = measure(rig, tr, yaw, models, window_px)
        rows.append(r)
        tqdm.write(
            f"{r['label']:<13} {r['position']:>3} {r['err_st']:>+7.2f} {r['err_ex']:>+7.2f} {r['ratio']:>+7.3f} "
            f"{r['inv_neff']:>7.4f} {r['dh_mm']:>+6.3f} {r['ind_mm']:>6.3f} {r['share_st']:>7.3f} {r['share_ex']:>7.3f} {r['gap_pct']:>6.2f} "
            f"{r['gap_ex_pct']:>6.2f}"
        )
        sys.stdout.flush()
    ratio = np.array([r["ratio"] for r in rows])
    inv = np.array([r["inv_neff"] for r in rows])
    ds = np.array([r["share_st"] - r["share_ex"] for r in rows])
    r2 = max(float(np.mean(ratio**2) - np.mean(inv)), 0.0)
    dh = np.array([r["dh_mm"] for r in rows])
    c2 = max(float(np.mean(dh**2) - np.mean([r["ind_mm"] ** 2 for r in rows])), 0.0)
    print(
        f"n={len(rows)}: ratio mean {ratio.mean():+.3f}, median |ratio| {np.median(np.abs(ratio)):.3f}, "
        f"RMS {np.sqrt(np.mean(ratio**2)):.3f}, mean 1/N_eff {inv.mean():.4f}, common part "
        f"sqrt(E[ratio^2] - E[1/N_eff]) {np.sqrt(r2):.3f}; mean height error: RMS {np.sqrt(np.mean(dh**2)):.3f} mm, "
        f"common part sqrt(E[dh^2] - E[ind^2]) {np.sqrt(c2):.3f} mm; share read on stereo minus exact: mean {ds.mean():+.3f}, "
        f"RMS {np.sqrt(np.mean(ds**2)):.3f}, range {ds.min():+.3f}..{ds.max():+.3f}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
