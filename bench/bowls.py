"""Bowl registration and fill accuracy on simulated bowls: python -m bench.bowls [--reps 3] [--fills 3]

Registration: the nine bowls of the bowl paper's Table 1 (client_sim.bowls.table1_bowl: each a
smooth interior with exactly the table's diameter, depth and capacity), photographed with the
paper ruler by a hand-held phone up to 20 mm off the axis, tilted up to 5 degrees and rolled up
to 5 degrees, at 12 MP and at 1 MP, landmarks clicked with 1 px of noise: capacity, diameter and
depth errors of ``ruler_paper`` and ``ruler`` side by side, the share of true capacities within
one reported sd; then ``ruler_image`` on rendered photos of the same bowls, and ``depth`` on
empty-bowl RGB-D captures.

Fill: liquids (soup, tea) at levels drawn evenly over 20-90 % of each bowl's depth, phone captures
at 0-25 degrees of tilt with ARCore-like 160x90 depth (typical profile) and the true food mask:
the fill volume's error from depth, from clicked rim and level points (1.5 px noise), and from the
food area ratio; heaped solids (rice, oatmeal) from depth and from clicks (which cannot see the
heap). Then the same liquids in hand-held bowls: the bowl's axis 0-20 degrees from gravity (less
for a bowl that would spill), the liquid level, the table 20-40 cm below. Errors are relative to
the true fill volume; fullness errors are in percentage points of the capacity (the paper's
Table 2 measure).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from bench.machine import describe
from bench.results_doc import records
from client_sim.bowls import TABLE1, bowl_capture, max_hand_tilt_deg, ruler_photo, table1_bowl
from core.camera import Intrinsics
from core.errors import FoodvolError
from server.pipeline.bowl_depth import measure_empty_bowl
from server.pipeline.bowl_fill import FillInputs, fill_from_area_ratio, fill_from_clicks, fill_from_depth
from server.pipeline.bowl_ruler import reconstruct, reconstruct_paper, validate_observation
from server.pipeline.bowl_template import BowlTemplate
from server.pipeline.ruler_image import measure_ruler_image


def _camera(request: dict) -> Intrinsics:
    c = request["camera"]
    return Intrinsics(fx=c["fx"], fy=c["fy"], cx=c["cx"], cy=c["cy"], width=c["width"], height=c["height"])


def _observation(request: dict):
    L = request["landmarks"]
    fb = request.get("flat_bottom")
    return validate_observation(
        _camera(request),
        request["ruler"]["width_mm"],
        [x["s_mm"] for x in L],
        [x["top"] for x in L],
        [x["bottom"] for x in L],
        (fb["s_min_mm"], fb["s_max_mm"]) if fb else None,
    )


def _pct(a: float, b: float) -> float:
    return 100.0 * (a / b - 1.0)


def registration(rng: np.random.Generator, reps: int) -> None:
    print(
        "\n== registration from clicked landmarks (1 px noise; camera <= 20 mm off the axis, tilt <= 5 deg, roll <= 5 deg)"
    )
    for res in ("12MP", "1MP"):
        print(
            f"\n-- {res}, {reps} photo(s) per bowl: capacity / diameter / depth error %, mean over photos (max |capacity| error)"
        )
        print(
            f"{'bowl':8s} {'D mm':>5s} {'H mm':>5s} {'V mL':>5s} | {'ruler_paper':^28s} | {'ruler':^28s} {'sd %':>5s}"
        )
        within, n_all, worst = 0, 0, 0.0
        for i, (name, d, h, v, _) in enumerate(TABLE1, start=1):
            b = table1_bowl(i)
            errs = {"paper": [], "ruler": []}
            sds = []
            for _ in range(reps):
                p = ruler_photo(rng, b, res, noise_px=1.0, off_centre_m=0.02, tilt_deg=5.0, roll_deg=5.0)
                o = _observation(p.request)
                for key, fn in (("paper", reconstruct_paper), ("ruler", reconstruct)):
                    m = fn(o)
                    t = m.template
                    errs[key].append((_pct(t.capacity_ml, v), _pct(t.diameter_mm, d), _pct(t.depth_mm, h)))
                    if key == "ruler":
                        sds.append(100.0 * m.capacity_ml_sd / v)
                        within += abs(t.capacity_ml - v) <= m.capacity_ml_sd
                        n_all += 1
            cols = []
            for key in ("paper", "ruler"):
                e = np.array(errs[key])
                mx = np.max(np.abs(e[:, 0]))
                cols.append(f"{e[:, 0].mean():+6.2f} {e[:, 1].mean():+6.2f} {e[:, 2].mean():+6.2f} ({mx:5.2f})")
            worst = max(worst, float(np.max(np.abs(np.array(errs["ruler"])[:, 0]))))
            print(f"{name:8s} {d:5.0f} {h:5.0f} {v:5.0f} | {cols[0]} | {cols[1]} {np.mean(sds):5.2f}")
        share = 100 * within / n_all
        print(
            f"ruler at {res}: worst |capacity error| {worst:.2f} %; truth within one reported sd: {share:.0f} % of {n_all}"
        )


def registration_from_images(rng: np.random.Generator) -> None:
    print("\n== ruler_image: the ruler found in rendered photos (one photo per bowl and resolution)")
    print(f"{'bowl':8s} | {'12MP cap/D/H %':^24s} | {'1MP cap/D/H %':^24s}")
    rows = {res: [] for res in ("12MP", "1MP")}
    lines = {name: [] for name, *_ in TABLE1}
    for res in ("12MP", "1MP"):
        for i, (name, d, h, v, _) in enumerate(TABLE1, start=1):
            p = ruler_photo(rng, table1_bowl(i), res, noise_px=0.0, render=True)
            try:
                m = measure_ruler_image(p.image, _camera(p.request), 19.0, 12.7)
                e = (_pct(m.template.capacity_ml, v), _pct(m.template.diameter_mm, d), _pct(m.template.depth_mm, h))
                rows[res].append(abs(e[0]))
                lines[name].append(f"{e[0]:+7.2f} {e[1]:+7.2f} {e[2]:+7.2f}")
            except FoodvolError as exc:
                rows[res].append(np.inf)
                lines[name].append(f"{'refused: ' + exc.code:^24s}")
    for name, cols in lines.items():
        print(f"{name:8s} | {cols[0]:24s} | {cols[1]:24s}")
    for res, r in rows.items():
        r = np.array(r)
        ok = np.isfinite(r)
        print(
            f"ruler_image {res}: median |capacity error| {np.median(r[ok]):.2f} % over {ok.sum()} measured, "
            f"{np.sum(r[ok] > 5)} beyond 5 %, {np.sum(~ok)} refused"
        )


def registration_from_depth(rng: np.random.Generator) -> None:
    print("\n== depth: empty-bowl RGB-D captures (ARCore-like 160x90, typical profile, tilt 0-25 deg)")
    errs, within = [], 0
    for i, (name, d, h, v, _) in enumerate(TABLE1, start=1):
        bc = bowl_capture(rng, table1_bowl(i), None, 0.5, float(rng.uniform(0, 25)))
        cap = bc.capture
        ci = cap.to_inputs()
        try:
            m = measure_empty_bowl(
                cap.rgb,
                cap.rgb_intrinsics,
                ci.depth_m,
                cap.depth_intrinsics,
                tuple(cap.metadata.gravity),
                ci.confidence,
            )
        except FoodvolError as exc:
            print(f"{name:8s} refused: {exc.code}")
            continue
        t = m.template
        e = _pct(t.capacity_ml, v)
        errs.append(e)
        within += abs(t.capacity_ml - v) <= m.capacity_ml_sd
        de, he, sd = _pct(t.diameter_mm, d), _pct(t.depth_mm, h), 100 * m.capacity_ml_sd / v
        print(f"{name:8s} capacity {e:+6.1f} %  diameter {de:+5.1f} %  depth {he:+5.1f} %  (sd {sd:.1f} %)")
    if errs:
        print(
            f"depth: median |capacity error| {np.median(np.abs(errs)):.1f} %; truth within one sd {within} of {len(errs)}"
        )


def _inputs(bc, template: BowlTemplate, kind: str, with_depth: bool = True) -> FillInputs:
    cap = bc.capture
    ci = cap.to_inputs()
    return FillInputs(
        template,
        cap.rgb_intrinsics,
        rgb=cap.rgb,
        depth_m=ci.depth_m if with_depth else None,
        depth_intrinsics=cap.depth_intrinsics,
        confidence=ci.confidence,
        gravity=tuple(cap.metadata.gravity),
        food_mask=bc.food_mask,
        rim_points=bc.rim_points if len(bc.rim_points) >= 5 else None,
        level_points=bc.level_points if len(bc.level_points) >= 5 else None,
        kind=kind,
    )


def _summary(label: str, rel: list[float], pts: list[float], z: list[float] | None = None) -> None:
    a = np.abs(np.array(rel))
    ok = np.isfinite(a)
    if not ok.any():
        print(f"{label:34s} no measurement")
        return
    line = (
        f"{label:34s} n {ok.sum():3d}  median |err| {np.median(a[ok]):5.2f} %  p90 {np.percentile(a[ok], 90):6.2f} %  "
        f"max {a[ok].max():6.1f} %  beyond 5 %: {np.sum(a[ok] > 5)}  median |fullness err| {np.median(np.abs(np.array(pts)[ok])):4.2f} pts"
    )
    if z is not None and len(z):
        line += f"  within 1 sd {100 * np.mean(np.array(z) <= 1):.0f} %"
    if (~ok).any():
        line += f"  ({(~ok).sum()} refused)"
    print(line)


LIQUID_METHODS = (
    ("depth", fill_from_depth, True),
    ("clicked points", lambda x: fill_from_clicks(x, refine=False), False),
    ("clicked + image edges", fill_from_clicks, False),
    ("area_ratio", fill_from_area_ratio, False),
)


def _measure_liquid(bc, T: BowlTemplate, res: dict):
    """One liquid capture by every method, its errors appended to res[method] (relative %,
    points of capacity, |error| / sd); a refusal counts as an infinite error. Returns the
    clicked-points result (None if refused)."""
    truth = bc.truth["fill_volume_ml"]
    clicked = None
    for key, fn, depth in LIQUID_METHODS:
        rel, pts, z = res[key]
        try:
            r = fn(_inputs(bc, T, "liquid", depth))
        except FoodvolError:
            rel.append(np.inf)
            pts.append(np.inf)
            continue
        rel.append(_pct(r.fill_volume_ml, truth))
        pts.append(100.0 * (r.fill_volume_ml - truth) / T.capacity_ml)
        z.append(abs(r.fill_volume_ml - truth) / max(r.fill_volume_ml_sd, 1e-9))
        clicked = r if key == "clicked points" else clicked
    return clicked


def fill(rng: np.random.Generator, per_bowl: int) -> None:
    print(f"\n== fill: {per_bowl} liquid capture(s) per bowl at levels over 20-90 % of depth, tilt 0-25 deg")
    res = {k: ([], [], []) for k, _, _ in LIQUID_METHODS}
    t0 = time.perf_counter()
    for i in range(1, len(TABLE1) + 1):
        b = table1_bowl(i)
        T = BowlTemplate(b.profile[:, 0] * 1e3, b.profile[:, 1] * 1e3)
        shares = 0.2 + 0.7 * (np.arange(per_bowl) + rng.uniform(0, 1, per_bowl)) / per_bowl
        for share in shares:
            food = str(rng.choice(["soup", "tea"]))
            bc = bowl_capture(rng, b, food, float(share), float(rng.uniform(0, 25)))
            _measure_liquid(bc, T, res)
    print(f"({time.perf_counter() - t0:.0f} s)")
    for key, (rel, pts, z) in res.items():
        _summary(f"liquids, {key}", rel, pts, z)


def fill_held(rng: np.random.Generator, per_bowl: int) -> None:
    print(
        f"\n== fill, hand-held: {per_bowl} liquid capture(s) per bowl, axis 0-20 deg from gravity (at most 0.9 x "
        "the tilt that spills), level 20-90 % of depth on the axis, camera tilt 0-25 deg"
    )
    res = {k: ([], [], []) for k, _, _ in LIQUID_METHODS}
    held, n = 0, 0
    t0 = time.perf_counter()
    for i in range(1, len(TABLE1) + 1):
        b = table1_bowl(i)
        T = BowlTemplate(b.profile[:, 0] * 1e3, b.profile[:, 1] * 1e3)
        shares = 0.2 + 0.7 * (np.arange(per_bowl) + rng.uniform(0, 1, per_bowl)) / per_bowl
        for share in shares:
            food = str(rng.choice(["soup", "tea"]))
            hand = float(rng.uniform(0, min(20.0, 0.9 * max_hand_tilt_deg(b))))
            bc = bowl_capture(rng, b, food, float(share), float(rng.uniform(0, 25)), hand_tilt_deg=hand)
            clicked = _measure_liquid(bc, T, res)
            if clicked is not None:
                held += clicked.diagnostics.get("model") == "held"
                n += 1
    print(f"({time.perf_counter() - t0:.0f} s; clicked points took the held model on {held} of {n})")
    for key, (rel, pts, z) in res.items():
        _summary(f"held liquids, {key}", rel, pts, z)


def fill_solids(rng: np.random.Generator) -> None:
    print("\n== fill: heaped solids (rice, oatmeal), one per bowl, level where they meet the wall 20-60 % of depth")
    sol = {k: ([], [], []) for k in ("depth", "clicked + edges (no heap)")}
    for i in range(1, len(TABLE1) + 1):
        b = table1_bowl(i)
        T = BowlTemplate(b.profile[:, 0] * 1e3, b.profile[:, 1] * 1e3)
        food = "rice" if i % 2 else "oatmeal"
        bc = bowl_capture(rng, b, food, float(rng.uniform(0.2, 0.6)), float(rng.uniform(0, 25)))
        truth = bc.truth["fill_volume_ml"]
        for key, fn, depth in (
            ("depth", fill_from_depth, True),
            ("clicked + edges (no heap)", fill_from_clicks, False),
        ):
            rel, pts, z = sol[key]
            try:
                r = fn(_inputs(bc, T, "solid", depth))
                rel.append(_pct(r.fill_volume_ml, truth))
                pts.append(100.0 * (r.fill_volume_ml - truth) / T.capacity_ml)
                z.append(abs(r.fill_volume_ml - truth) / max(r.fill_volume_ml_sd, 1e-9))
            except FoodvolError:
                rel.append(np.inf)
                pts.append(np.inf)
    for key, (rel, pts, z) in sol.items():
        _summary(f"solids, {key}", rel, pts, z)


@records("bowls")
def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--reps", type=int, default=3, help="ruler photos per bowl and resolution (landmarks)")
    ap.add_argument("--fills", type=int, default=3, help="liquid captures per bowl")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--part",
        choices=("all", "landmarks", "images", "depth", "fill", "held"),
        default="all",
        help="run one part only",
    )
    args = ap.parse_args(argv)
    print(describe())
    print(
        f"settings: seed {args.seed}, {args.reps} landmark photo(s) per bowl and resolution, {args.fills} liquid fill(s) per bowl"
    )
    t0 = time.perf_counter()
    part = args.part
    if part in ("all", "landmarks"):
        registration(np.random.default_rng(args.seed), args.reps)
    if part in ("all", "images"):
        registration_from_images(np.random.default_rng([args.seed, 1]))
    if part in ("all", "depth"):
        registration_from_depth(np.random.default_rng([args.seed, 2]))
    if part in ("all", "fill"):
        rng = np.random.default_rng([args.seed, 3])
        fill(rng, args.fills)
        fill_solids(rng)  # the same stream as the liquids': the solids drawn after them
    if part in ("all", "fill", "held"):
        fill_held(np.random.default_rng([args.seed, 4]), args.fills)
    print(f"\ntotal {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
