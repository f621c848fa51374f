"""Where a stereo volume's error comes from, per FOODCAM food model.

The first trial at each position of bench.stereo_accuracy's protocol (the same layout, seed,
rig and projector), each capture measured four ways with the true masks and no labels:

- stereo: depth from server.pipeline.stereo.depth_from_stereo, as served (plate check included);
- stereo, no plate: the same depth with the reference left out (no plate scale check);
- exact depth: the simulator's noiseless depth (its ray-cast z at each pixel centre) in place of
  the stereo depth, plate check included: the volume method's own error (edges, the occluded
  gap behind them, what the camera cannot see under the food);
- exact depth, no plate.

stereo minus exact depth (both without plate) is the matcher's share of the error. Then the
disparity error (estimate minus f B / z_true) of the matched pixels: on the tray (its bias and
sd), and on the food by distance from the mask's edge (<= 3 px: the rim, > 3 px: the inside),
with the share of food pixels whose depth is filled rather than matched and their error; and
the pixel-locking check, the tray's mean error in four bins of the true disparity's fraction.

    nice -n 10 .venv/bin/python -m bench.stereo_error_budget
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from collections import defaultdict

import numpy as np
from scipy import ndimage
from tqdm import tqdm

from bench.machine import describe
from bench.stereo_accuracy import first_trials, trial_capture, with_true_depth
from client_sim.ir_camera import FOODCAM, PHONE
from server.pipeline.depth import depth_source
from server.pipeline.inputs import Reference
from server.pipeline.run import measure_scene

RIM_PX = 3


def measure(rig, tr, yaw: float, models: dict) -> dict:
    cap = trial_capture(rig, tr, yaw, models)
    inp = cap.to_inputs()
    item = cap.truth["items"][0]
    truth = item["volume_ml"]
    mask = inp.masks == item["mask_index"]
    exact = with_true_depth(cap, inp)

    def err(x, plate=True):
        x = x if plate else dataclasses.replace(x, reference=Reference())
        return measure_scene(x, [mask], [None]).items[0].volume_ml / truth * 100 - 100

    st = depth_source(inp, masks=[mask]).stereo  # matched as measure_scene matches it
    zt = cap.depth_truth_m
    dt = np.where(zt > 0, st.intrinsics.fx * st.baseline_m / np.where(zt > 0, zt, 1.0), np.nan)
    e = st.disparity_px - dt
    ok = np.isfinite(e)
    matched = (st.source == 1) & ok
    inside = ndimage.distance_transform_edt(mask)
    tray = (cap.reference_mask > 0) & ~ndimage.binary_dilation(mask, iterations=8) & matched
    frac = dt[tray] % 1.0
    return {
        "label": tr.label,
        "stereo": err(inp),
        "stereo_noplate": err(inp, False),
        "exact": err(exact),
        "exact_noplate": err(exact, False),
        "tray_bias": float(np.mean(e[tray])),
        "tray_sd": float(np.std(e[tray])),
        "rim": float(np.mean(e[mask & matched & (inside <= RIM_PX)])),
        "inner": float(np.mean(e[mask & matched & (inside > RIM_PX)])),
        "filled_share": float(np.mean(st.source[mask] >= 2)),
        "filled_err": float(np.mean(e[mask & (st.source >= 2) & ok])) if (mask & (st.source >= 2) & ok).any() else 0.0,
        "lock": [float(np.mean(e[tray][(frac >= a) & (frac < a + 0.25)])) for a in (0.0, 0.25, 0.5, 0.75)],
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--positions", type=int, default=3)
    ap.add_argument("--seed", type=int, default=2027)
    ap.add_argument("--rig", choices=("foodcam", "phone"), default="foodcam")
    args = ap.parse_args(argv)
    rig = {"foodcam": FOODCAM, "phone": PHONE}[args.rig]
    print(f"machine: {describe()}")
    print(
        f"settings: seed={args.seed}, rig {rig.name}, trial 0 of each of {args.positions} positions per model, "
        "masks supplied, no labels; errors in % of the true volume; disparity errors in px (estimate - f B / z_true)"
    )
    layout, yaw = first_trials(args.seed, args.positions)
    models: dict = {}
    rows = defaultdict(list)
    for tr in tqdm(layout, file=sys.stderr, leave=False):
        r = measure(rig, tr, yaw, models)
        rows[r["label"]].append(r)
    print(
        f"{'food':<13} {'n':>2} {'stereo':>7} {'st-nopl':>7} {'exact':>7} {'ex-nopl':>7} {'matcher':>7} | "
        f"{'trayB':>6} {'traySd':>6} {'rimB':>6} {'innerB':>6} {'filled':>6} {'fillB':>6} | pixel-locking (tray, by frac)"
    )
    for label, rs in rows.items():
        m = {k: np.mean([r[k] for r in rs]) for k in rs[0] if k not in ("label", "lock")}
        lock = np.mean([r["lock"] for r in rs], axis=0)
        print(
            f"{label:<13} {len(rs):>2} {m['stereo']:>+7.2f} {m['stereo_noplate']:>+7.2f} {m['exact']:>+7.2f} "
            f"{m['exact_noplate']:>+7.2f} {m['stereo_noplate'] - m['exact_noplate']:>+7.2f} | {m['tray_bias']:>+6.3f} "
            f"{m['tray_sd']:>6.3f} {m['rim']:>+6.3f} {m['inner']:>+6.3f} {m['filled_share']:>6.3f} "
            f"{m['filled_err']:>+6.2f} | " + " ".join(f"{x:+.3f}" for x in lock)
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
