"""Intake accuracy on simulated meals, through the real HTTP API on the embedded default.

Each meal (client_sim.meals.make_meal) is a plate of 1-3 foods photographed, partly eaten
(per item: untouched 15 %, eaten whole 15 %, else 10-90 %; pieces come off whole, so their
shares are coarser), moved 3-12 cm and turned by any angle, and photographed again from a new
pose. Both captures are posted with client_sim.client.post_capture to a foodvol app served
in process (fastapi TestClient: the HTTP routes, ingest, pipeline, storage of `foodvol serve`
on SQLite), once with the true masks supplied and once without (the shipped ONNX segmenter);
the same rendered images serve both. GET /v1/meals/{meal_id} gives the consumed figures.

Per item, the served volume's MAPE (the before capture, as bench/volume_accuracy measures it)
beside the consumed volume's and energy's MAPE over the items of which something was eaten; an
untouched item has no percentage error (its truth is 0), so its mean absolute consumed volume
is given instead, in mL and as a share of what was served. Per meal, the MAPE of the meal's
consumed volume and energy. The truth is the simulator's: solid volumes (as
client_sim.evaluate compares them) and its own food physics for energy; the server prices
with the shipped nutrient table. Matching is scored against the truth's item identities.

    nice -n 10 .venv/bin/python -m bench.intake --meals 30 --seed 0
"""

from __future__ import annotations

import argparse
import copy
import sys
import tempfile
import time
import uuid
import warnings
from collections import defaultdict
from pathlib import Path

import numpy as np
from fastapi.testclient import TestClient
from tqdm import tqdm

from bench.machine import describe
from bench.results_doc import records
from client_sim.client import post_capture
from client_sim.evaluate import _iou
from client_sim.meals import make_meal
from client_sim.scene import PLATE_FOODS
from server.app import create_app
from server.auth import create_token
from server.settings import Settings

ROOT = Path(__file__).resolve().parents[1]
STUDY, PARTICIPANT, DEVICE = "bench-intake", "bench-participant", "bench-phone"


def meal_foods(rng: np.random.Generator, i: int) -> list[str]:
    """1-3 plate foods, the first cycling through every plate food with the meal index."""
    k = int(rng.integers(1, 4))
    first = PLATE_FOODS[i % len(PLATE_FOODS)]
    others = [f for f in PLATE_FOODS if f != first]
    return [first] + [str(x) for x in rng.choice(others, size=k - 1, replace=False)]


def make_meals(n: int, seed: int, profile: str) -> list:
    meals = []
    for i in tqdm(range(n), desc="render", file=sys.stderr, leave=False):
        rng = np.random.default_rng([seed, i])
        foods = meal_foods(rng, i)
        while True:
            try:
                meals.append(
                    make_meal(
                        rng,
                        foods,
                        with_masks=True,
                        profile=profile,
                        device_id=DEVICE,
                        study_id=STUDY,
                        participant_id=PARTICIPANT,
                    )
                )
                break
            except ValueError:  # the foods do not fit on one plate: one fewer
                if len(foods) == 1:
                    raise
                foods = foods[:-1]
    return meals


def without_masks(capture):
    """The same photo as the phone app sends it without masks (the segmenter's case)."""
    c = copy.copy(capture)
    c.files = {k: v for k, v in capture.files.items() if k != "masks"}
    c.metadata = capture.metadata.model_copy(update={"items": []})
    return c


def _app(data_dir: Path, model_path: Path):
    settings = Settings(data_dir=data_dir, model_path=model_path, max_body_bytes=64 * 1024 * 1024)
    app = create_app(settings)
    return app


def run_mode(meals: list, masks: bool, model_path: Path, data_dir: Path) -> dict:
    app = _app(data_dir, model_path)
    records, meal_records = [], []
    counts = defaultdict(int)
    t_post, t_meal = [], []
    with TestClient(app) as http:
        with app.state.session_factory() as session:
            token = create_token(session, "device", study_id=STUDY, device_id=DEVICE)
        for meal in tqdm(meals, desc="masks" if masks else "segmenter", file=sys.stderr, leave=False):
            before, after = (
                (meal.before, meal.after) if masks else (without_masks(meal.before), without_masks(meal.after))
            )
            t0 = time.perf_counter()
            answers = [post_capture(http, c, token) for c in (before, after)]
            t_post.append((time.perf_counter() - t0) / 2)
            if any(a.status_code != 201 or a.json()["status"] != "done" for a in answers):
                counts["captures_failed"] += 1
                continue
            before_items = answers[0].json()["result"]["items"]
            after_items = answers[1].json()["result"]["items"]
            t0 = time.perf_counter()
            r = http.get(f"/v1/meals/{meal.meal_id}", headers={"Authorization": f"Bearer {token}"})
            t_meal.append(time.perf_counter() - t0)
            if r.status_code != 200:
                counts["meal_errors"] += 1
                continue
            body = r.json()
            score_meal(meal, body, before_items, after_items, records, meal_records, counts, masks)
    return {"records": records, "meals": meal_records, "counts": dict(counts), "t_post": t_post, "t_meal": t_meal}


def _truth_boxes(capture, truth_key: str, meal) -> list[dict]:
    """The truth items of one capture with their boxes, keyed by the meal truth's index."""
    items = {it["mask_index"]: it for it in capture.truth["items"]}
    out = []
    for k, t in enumerate(meal.truth):
        index = t[truth_key]
        if index is not None:
            out.append({"k": k, "mask_index": index, "box": items[index]["box"]})
    return out


def match_boxes(truth: list[dict], answered: list[dict], masks: bool) -> list[tuple[dict, dict | None]]:
    """(truth item, answered item or None): by mask index when the masks were supplied, else by
    the best box overlap (IoU >= 0.3; segmenter items number their masks too, so their
    mask_index says nothing about the truth's)."""
    if masks:
        by_mask = {a.get("mask_index"): a for a in answered}
        return [(t, by_mask.get(t["mask_index"])) for t in truth]
    pairs = sorted(
        ((_iou(t["box"], a.get("box")), i, j) for i, t in enumerate(truth) for j, a in enumerate(answered)),
        reverse=True,
    )
    used_t, used_a, out = set(), set(), {}
    for iou, i, j in pairs:
        if iou < 0.3:
            break
        if i not in used_t and j not in used_a:
            used_t.add(i)
            used_a.add(j)
            out[i] = answered[j]
    return [(t, out.get(i)) for i, t in enumerate(truth)]


def score_meal(meal, body, before_items, after_items, records, meal_records, counts, masks: bool) -> None:
    # the truth item behind each before item (mask index when supplied, else box overlap)
    by_item = {}
    for t, a in match_boxes(_truth_boxes(meal.before, "before_mask_index", meal), before_items, masks):
        if a is not None:
            by_item[a["item_id"]] = t["k"]
    after_truth = {}
    for t, a in match_boxes(_truth_boxes(meal.after, "after_mask_index", meal), after_items, masks):
        if a is not None:
            after_truth[a["item_id"]] = t["k"]
    found = {}
    for item in body["items"]:
        k = by_item.get(item["before_item_id"])
        if k is None:
            counts["false_served_items"] += 1
            continue
        found[k] = item
    est_ml = est_kcal = true_ml = true_kcal = 0.0
    complete = True
    for k, t in enumerate(meal.truth):
        counts["truth_items"] += 1
        item = found.get(k)
        if item is None:
            counts["missed_served_items"] += 1
            complete = False
            continue
        left_ids = (item.get("after_item_ids") or "").split()
        right = [after_truth.get(i) for i in left_ids]
        if t["after_mask_index"] is None:
            counts["match_ok"] += int(item["match"] == "eaten_whole")
        else:
            counts["match_ok"] += int(right == [k])
        kind = "untouched" if t["eaten_fraction"] == 0 else "whole" if t["eaten_fraction"] == 1 else "part"
        records.append(
            {
                "label": t["label"],
                "kind": kind,
                "true_served_ml": t["served_ml"],
                "served_ml": item["served_ml"],
                "true_consumed_ml": t["consumed_ml"],
                "consumed_ml": item["consumed_ml"],
                "consumed_ml_sd": item["consumed_ml_sd"],
                "true_consumed_kcal": t["consumed_kcal"],
                "energy_kcal": item["energy_kcal"],
            }
        )
        if item["consumed_ml"] is None or item["energy_kcal"] is None:
            complete = False
            continue
        est_ml += item["consumed_ml"]
        est_kcal += item["energy_kcal"]
        true_ml += t["consumed_ml"]
        true_kcal += t["consumed_kcal"]
    if complete:
        meal_records.append({"true_ml": true_ml, "ml": est_ml, "true_kcal": true_kcal, "kcal": est_kcal})


def _ape(est, true):
    e = np.asarray(est, dtype=float)
    t = np.asarray(true, dtype=float)
    return 100.0 * np.abs(e - t) / t, 100.0 * (e - t) / t


def report(name: str, res: dict) -> list[str]:
    recs = [r for r in res["records"] if r["served_ml"] is not None]
    lines = [f"\n== {name} =="]
    c = res["counts"]
    n_items = c.get("truth_items", 0)
    lines.append(
        f"meals scored {len(res['meals'])}; captures failed {c.get('captures_failed', 0)}, meal errors "
        f"{c.get('meal_errors', 0)}; truth items {n_items}, served items missed {c.get('missed_served_items', 0)}, "
        f"false served items {c.get('false_served_items', 0)}, matched right "
        f"{100.0 * c.get('match_ok', 0) / max(1, n_items - c.get('missed_served_items', 0)):.1f} %"
    )
    lines.append(f"{'per item':<34} {'n':>4} {'MAPE %':>7} {'bias %':>7} {'median APE %':>12}")

    def row(title, est, true):
        if not est:
            return
        ape, pe = _ape(est, true)
        lines.append(f"{title:<34} {len(ape):>4} {ape.mean():>7.1f} {pe.mean():>+7.1f} {np.median(ape):>12.1f}")

    def pairs(rows, e, t):
        kept = [(r[e], r[t]) for r in rows if r[e] is not None and r[t]]
        return [k[0] for k in kept], [k[1] for k in kept]

    row("served volume (all items)", *pairs(recs, "served_ml", "true_served_ml"))
    eaten = [r for r in recs if r["kind"] != "untouched"]
    row("consumed volume (some eaten)", *pairs(eaten, "consumed_ml", "true_consumed_ml"))
    row("  eaten whole", *pairs([r for r in eaten if r["kind"] == "whole"], "consumed_ml", "true_consumed_ml"))
    row("  partly eaten", *pairs([r for r in eaten if r["kind"] == "part"], "consumed_ml", "true_consumed_ml"))
    row("consumed energy (some eaten)", *pairs(eaten, "energy_kcal", "true_consumed_kcal"))
    untouched = [r for r in recs if r["kind"] == "untouched" and r["consumed_ml"] is not None]
    if untouched:
        abs_ml = np.array([r["consumed_ml"] for r in untouched])
        share = np.array([r["consumed_ml"] / r["true_served_ml"] for r in untouched]) * 100.0
        lines.append(
            f"{'untouched: consumed estimate':<34} {len(untouched):>4}   mean {abs_ml.mean():.1f} mL "
            f"({share.mean():.1f} % of served), max {abs_ml.max():.1f} mL"
        )
    with_sd = [r for r in eaten if r["consumed_ml"] is not None and r["consumed_ml_sd"]]
    if with_sd:
        inside = np.mean([abs(r["consumed_ml"] - r["true_consumed_ml"]) <= r["consumed_ml_sd"] for r in with_sd])
        lines.append(f"consumed truth within one reported sd: {100 * inside:.0f} % of {len(with_sd)} items")
    meals = [m for m in res["meals"] if m["true_ml"] > 0]
    if meals:
        ape_ml, pe_ml = _ape([m["ml"] for m in meals], [m["true_ml"] for m in meals])
        ape_k, pe_k = _ape([m["kcal"] for m in meals], [m["true_kcal"] for m in meals])
        lines.append(
            f"{'per meal: consumed volume':<34} {len(meals):>4} {ape_ml.mean():>7.1f} {pe_ml.mean():>+7.1f} {np.median(ape_ml):>12.1f}"
        )
        lines.append(
            f"{'per meal: consumed energy':<34} {len(meals):>4} {ape_k.mean():>7.1f} {pe_k.mean():>+7.1f} {np.median(ape_k):>12.1f}"
        )
    if res["t_post"]:
        lines.append(
            f"time: POST /v1/captures {1000 * np.median(res['t_post']):.0f} ms median per capture, "
            f"GET /v1/meals {1000 * np.median(res['t_meal']):.0f} ms median"
        )
    return lines


@records("intake")
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--meals", type=int, default=30)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--profile", default="typical", help="depth error profile (client_sim.depth.PROFILES)")
    ap.add_argument("--model", type=Path, default=ROOT / "models" / "foodseg.onnx")
    ap.add_argument("--modes", default="masks,segmenter", help="masks, segmenter or both")
    args = ap.parse_args(argv)
    # client_sim.client passes a timeout, which the in-process TestClient ignores (and says so).
    warnings.filterwarnings("ignore", message="You should not use the 'timeout' argument")
    print(describe())
    print(
        f"settings: {args.meals} meals, seed {args.seed}, depth profile {args.profile}, ARCore 160x90 depth, "
        f"model {args.model.name}, modes {args.modes}, embedded default (SQLite) through TestClient"
    )
    t0 = time.perf_counter()
    meals = make_meals(args.meals, args.seed, args.profile)
    kinds = defaultdict(int)
    for m in meals:
        for t in m.truth:
            kinds["untouched" if t["eaten_fraction"] == 0 else "whole" if t["eaten_fraction"] == 1 else "part"] += 1
    turns = [abs((m.plate_turn_deg + 180) % 360 - 180) for m in meals]
    print(
        f"rendered {len(meals)} meals ({2 * len(meals)} photos) in {time.perf_counter() - t0:.0f} s: items "
        f"untouched {kinds['untouched']}, eaten whole {kinds['whole']}, partly eaten {kinds['part']}; plate turned "
        f"{min(turns):.0f}-{max(turns):.0f} degrees, moved {min(np.hypot(*m.plate_shift_mm) for m in meals):.0f}-"
        f"{max(np.hypot(*m.plate_shift_mm) for m in meals):.0f} mm"
    )
    with tempfile.TemporaryDirectory(prefix="foodvol-bench-intake-") as tmp:
        for mode in args.modes.split(","):
            res = run_mode(meals, mode == "masks", args.model, Path(tmp) / f"{mode}-{uuid.uuid4().hex[:6]}")
            title = "supplied masks" if mode == "masks" else f"segmenter ({args.model.name})"
            print("\n".join(report(title, res)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
