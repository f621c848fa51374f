"""Latency of two checkouts side by side: the same captures through both, interleaved.

    python -m bench.ingest_pair /path/to/other/checkout [--n 80] [--seed 0] [--record]

On a shared machine two bench.ingest runs minutes apart differ by more than most changes do.
Here each checkout runs its own `foodvol serve` (embedded default, segmenter on, a fresh data
dir each), both start before the first capture, and each capture goes to both, in alternating
order, one at a time. The paired differences (this checkout minus the other, per capture) see
the same captures at nearly the same moment; their median comes with a bootstrap 95 % interval.
Prints both p50s, the paired median and the per-stage p50s, with the machine and the settings.
The other checkout needs the same Python environment (its code is put first on PYTHONPATH).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np

from bench.ingest import device_token, free_port, percentile, start_server
from bench.machine import describe
from bench.results_doc import records

HERE = Path(__file__).resolve().parents[1]


@records("ingest_pair")
def main(argv: list[str] | None = None) -> int:
    from client_sim.client import post_capture
    from client_sim.generate import make_capture

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("other", type=Path, help="the checkout to compare with (e.g. a git worktree of main)")
    p.add_argument("--n", type=int, default=80)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    checkouts = {"other": args.other.resolve(), "this": HERE}
    for path in checkouts.values():
        if not (path / "server").is_dir():
            raise SystemExit(f"{path} is not a foodvol checkout (no server/ in it)")

    def capture(rng):
        return make_capture(rng, profile="typical", with_masks=False, device_id="bench-phone", study_id="bench")

    rng = np.random.default_rng(args.seed)
    captures = [capture(rng) for _ in range(args.n)]
    warmup = capture(np.random.default_rng(10_000 + args.seed))
    servers, procs = {}, []
    try:
        for name, path in checkouts.items():
            env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(path)}
            env["FOODVOL_DATA_DIR"] = tempfile.mkdtemp(prefix=f"foodvol-bench-pair-{name}-")
            env.pop("FOODVOL_DATABASE_URL", None)
            env.pop("FOODVOL_MODEL_PATH", None)
            token = device_token(env, cwd=path)
            port = free_port()
            procs.append(start_server(Path(env["FOODVOL_DATA_DIR"]), port, env, cwd=path))
            http = httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=600)
            post_capture(http, warmup, token)
            servers[name] = (http, token)
        latencies = {name: [] for name in servers}
        stages = {name: {} for name in servers}
        for i, c in enumerate(captures):
            for name in list(servers)[:: 1 if i % 2 == 0 else -1]:
                http, token = servers[name]
                start = time.perf_counter()
                r = post_capture(http, c, token)
                latencies[name].append((time.perf_counter() - start) * 1000.0)
                if r.status_code != 201:
                    raise SystemExit(f"{name}: capture {i} answered {r.status_code}: {r.text[:300]}")
                for stage, ms in (r.json().get("result") or {}).get("timings_ms", {}).items():
                    stages[name].setdefault(stage, []).append(ms)
    finally:
        for proc in procs:
            proc.terminate()
            proc.wait(timeout=30)

    diff = np.array(latencies["this"]) - np.array(latencies["other"])
    boot = np.random.default_rng(0).choice(diff, (2000, len(diff))).astype(float)
    lo, hi = np.percentile(np.median(boot, axis=1), [2.5, 97.5])
    print("bench/ingest_pair: the same captures through two checkouts' servers, interleaved")
    print(f"machine:   {describe()}")
    print(
        f"settings:  n={args.n} seed={args.seed} profile=typical masks=segmenter concurrency=1, "
        "foodvol serve (uvicorn, 1 worker, SQLite WAL, in-process processing) OMP_NUM_THREADS=1"
    )
    print(f"this:      {HERE}  p50 {percentile(latencies['this'], 50):.1f} ms")
    print(f"other:     {checkouts['other']}  p50 {percentile(latencies['other'], 50):.1f} ms")
    print(f"paired:    this - other, median {np.median(diff):+.1f} ms (bootstrap 95 % {lo:+.1f} .. {hi:+.1f})")
    print(f"  {'stage':<10} {'other':>8} {'this':>8}   (p50 ms)")
    for stage in stages["this"]:
        if stage in stages["other"]:
            a, b = statistics.median(stages["other"][stage]), statistics.median(stages["this"][stage])
            print(f"  {stage:<10} {a:8.1f} {b:8.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
