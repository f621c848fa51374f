"""`foodvol` subcommands of client_sim/: sim run, sim generate, eval."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from client_sim.depth import PROFILES
from client_sim.generate import SENSORS

log = logging.getLogger(__name__)


def _sim_run(args) -> int:
    from client_sim.run import run

    out = Path(args.out)
    counts = run(
        args.server,
        args.token,
        args.n,
        out,
        profile=args.profile,
        concurrency=args.concurrency,
        with_masks=args.masks,
        seed=args.seed,
        sensor=args.sensor,
        tilt_deg=args.tilt,
        device_id=args.device,
        study_id=args.study,
        progress=not args.quiet,
        researcher_token=args.researcher_token,
        foods=args.foods.split(",") if args.foods else None,
    )
    print(f"sim run: {counts['ok']} of {counts['sent']} captures accepted, {counts['failed']} failed; wrote {out}")
    print(f"evaluate with: foodvol eval {out}")
    return 0 if counts["failed"] == 0 else 1


def _sim_generate(args) -> int:
    from client_sim.dataset import generate

    path = generate(
        Path(args.out),
        args.n,
        seed=args.seed,
        profile=args.profile,
        sensor=args.sensor,
        foods=args.foods.split(",") if args.foods else None,
        tilt_deg=args.tilt,
        progress=not args.quiet,
    )
    print(f"sim generate: {args.n} captures in {Path(args.out) / 'captures'}, COCO annotations {path}")
    return 0


def _eval(args) -> int:
    from client_sim.evaluate import collect, format_report, load_runs, plot

    paths = [Path(p) for p in args.runs]
    for p in paths:
        if not p.is_file():
            print(
                f"foodvol eval: {p} does not exist; pass the JSONL written by `foodvol sim run --out`", file=sys.stderr
            )
            return 2
    try:
        records, counts = collect(load_runs(paths))
    except ValueError as exc:
        print(f"foodvol eval: {exc}", file=sys.stderr)
        return 2
    print(format_report(records, counts))
    plots = plot(
        records, Path(args.plots) if args.plots else paths[0].with_suffix("").with_name(paths[0].stem + "_plots")
    )
    for p in plots:
        print(f"plot: {p}")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add this package's subcommands; each sets `func(args) -> int`."""
    sim = subparsers.add_parser("sim", help="client simulator: drive a server, or write captures to disk")
    simsub = sim.add_subparsers(dest="sim_command", required=True)

    def common(p):
        p.add_argument("--n", type=int, default=200, help="number of captures (default 200)")
        p.add_argument(
            "--profile", choices=sorted(PROFILES), default="typical", help="depth error profile (default typical)"
        )
        p.add_argument(
            "--sensor",
            choices=SENSORS + (("foodcam",) if p.prog.endswith("run") else ()),
            default="arcore",
            help="depth sensor model (default arcore; sim run also takes foodcam: a stereo IR pair)",
        )
        p.add_argument("--seed", type=int, default=0, help="capture i uses the generator seeded with (seed, i)")
        p.add_argument("--tilt", type=float, default=None, help="fixed camera tilt in degrees (default uniform 0-30)")
        p.add_argument("--quiet", action="store_true", help="no progress bar")

    r = simsub.add_parser("run", help="post simulated captures to a server and record truth + responses as JSONL")
    r.add_argument("--server", required=True, help="base URL, e.g. http://127.0.0.1:8000")
    r.add_argument(
        "--token", required=True, help="a device token (foodvol token create --role device --device ID --study ID)"
    )
    r.add_argument("--concurrency", type=int, default=4, help="phones posting in parallel (default 4)")
    r.add_argument(
        "--masks", action="store_true", help="upload the true masks and labels (skips the server's segmenter)"
    )
    r.add_argument("--device", default="sim-phone-1", help="device id in the metadata; must match the token's device")
    r.add_argument("--study", default=None, help="study id in the metadata")
    r.add_argument(
        "--researcher-token",
        default=None,
        help="register each bowl from a simulated ruler photo first (POST /v1/bowls) and reference it",
    )
    r.add_argument("--out", default="sim_run.jsonl", help="JSONL output (default sim_run.jsonl)")
    r.add_argument(
        "--foods", default=None, help="comma-separated food labels for every capture (default: random meals)"
    )
    common(r)
    r.set_defaults(func=_sim_run)

    g = simsub.add_parser(
        "generate", help="write simulated captures (PNG/JPEG + JSON) and COCO annotations to a directory"
    )
    g.add_argument("--out", required=True, help="output directory")
    g.add_argument("--foods", default=None, help="comma-separated food labels (default: random meals)")
    common(g)
    g.set_defaults(func=_sim_generate)

    e = subparsers.add_parser("eval", help="accuracy tables and plots from `foodvol sim run` JSONL")
    e.add_argument("runs", nargs="+", help="one or more JSONL files")
    e.add_argument(
        "--plots", default=None, help="directory for the PNG plots (default RUN_plots/ beside the first file)"
    )
    e.set_defaults(func=_eval)
