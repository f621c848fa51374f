"""Ingest benchmark: N simulated captures through real HTTP to a `foodvol serve` on loopback.

    python -m bench.ingest [--n 40] [--concurrency 2] [--profile typical] [--masks auto|yes|no]

The server runs as its own process (uvicorn, embedded default: SQLite + blobs in a fresh
temporary data dir), so client and server do not share a GIL. Captures are generated first
(not timed); then each POST is timed from the first byte sent to the last byte received.
Prints p50/p99 latency, the part of it outside the stages the server times, captures/s and the
per-stage timings the server returns (result.timings_ms), with the machine and the settings.
"""

from __future__ import annotations

import argparse
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import numpy as np

from bench.machine import describe
from bench.results_doc import records


def percentile(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values, dtype=np.float64), q)) if values else float("nan")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_server(data_dir: Path, port: int, env: dict) -> subprocess.Popen:
    exe = Path(sys.executable).with_name("foodvol")
    proc = subprocess.Popen([str(exe), "serve", "--port", str(port), "--log-level", "warning"], env=env)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise SystemExit(f"foodvol serve exited with {proc.returncode}")
        try:
            if httpx.get(f"http://127.0.0.1:{port}/v1/health", timeout=1).status_code == 200:
                return proc
        except httpx.TransportError:
            time.sleep(0.2)
    proc.terminate()
    raise SystemExit("foodvol serve did not answer /v1/health within 120 s")


@records("ingest")
def main(argv: list[str] | None = None) -> int:
    from client_sim.client import post_capture
    from client_sim.generate import make_capture

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--n", type=int, default=40)
    p.add_argument("--concurrency", type=int, default=2)
    p.add_argument("--profile", default="typical")
    p.add_argument(
        "--masks",
        choices=("auto", "yes", "no"),
        default="auto",
        help="supply true masks (yes), use the server's segmenter (no), or segmenter if one exists",
    )
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)

    data_dir = Path(tempfile.mkdtemp(prefix="foodvol-bench-ingest-"))
    env = {**os.environ, "FOODVOL_DATA_DIR": str(data_dir), "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")}
    env.pop("FOODVOL_DATABASE_URL", None)
    exe = Path(sys.executable).with_name("foodvol")
    device = subprocess.run(
        [str(exe), "token", "create", "--role", "device", "--device", "bench-phone", "--study", "bench"],
        env=env,
        check=True,
        capture_output=True,
        text=True,
    ).stdout.strip()
    port = free_port()
    proc = start_server(data_dir, port, env)
    try:
        health = httpx.get(f"http://127.0.0.1:{port}/v1/health").json()
        with_masks = {"yes": True, "no": False, "auto": not health["model"]["loaded"]}[args.masks]
        rng = np.random.default_rng(args.seed)
        t0 = time.perf_counter()
        captures = [
            make_capture(rng, profile=args.profile, with_masks=with_masks, device_id="bench-phone", study_id="bench")
            for _ in range(args.n)
        ]
        gen_s = time.perf_counter() - t0
        mean_kb = statistics.mean(sum(len(f[1]) for f in c.files.values()) for c in captures) / 1024

        latencies, outside, stages, statuses = [], [], {}, {}

        def send(http: httpx.Client, capture):
            start = time.perf_counter()
            r = post_capture(http, capture, device)
            return time.perf_counter() - start, r

        with httpx.Client(
            base_url=f"http://127.0.0.1:{port}", timeout=120, limits=httpx.Limits(max_connections=args.concurrency)
        ) as http:
            send(
                http,
                make_capture(
                    np.random.default_rng(10_000 + args.seed),
                    profile=args.profile,
                    with_masks=with_masks,
                    device_id="bench-phone",
                    study_id="bench",
                ),
            )  # warm-up
            wall0 = time.perf_counter()
            with ThreadPoolExecutor(max_workers=args.concurrency) as pool:
                for seconds, r in pool.map(lambda c: send(http, c), captures):
                    latencies.append(seconds * 1000.0)
                    body = r.json()
                    key = f"{r.status_code} {body.get('status') or (body.get('error') or {}).get('code')}"
                    statuses[key] = statuses.get(key, 0) + 1
                    timings = (body.get("result") or {}).get("timings_ms") or {}
                    for stage, ms in timings.items():
                        stages.setdefault(stage, []).append(ms)
                    if timings:
                        outside.append(seconds * 1000.0 - sum(timings.values()))
            wall = time.perf_counter() - wall0
    finally:
        proc.terminate()
        proc.wait(timeout=30)

    print("bench/ingest: simulated captures -> POST /v1/captures over loopback HTTP")
    print(f"machine:   {describe()}")
    print(
        f"settings:  n={args.n} concurrency={args.concurrency} profile={args.profile} "
        f"masks={'supplied' if with_masks else 'segmenter'} server=foodvol serve (uvicorn, 1 worker, SQLite WAL, "
        f"in-process processing) OMP_NUM_THREADS={env['OMP_NUM_THREADS']}"
    )
    print(f"payload:   mean {mean_kb:.0f} kB per capture; generation {gen_s:.1f} s (not timed)")
    print(f"responses: {statuses}")
    print(
        f"latency:   p50 {percentile(latencies, 50):.0f} ms, p99 {percentile(latencies, 99):.0f} ms, "
        f"max {max(latencies):.0f} ms"
    )
    print(
        f"outside the stages: p50 {percentile(outside, 50):.1f} ms, p99 {percentile(outside, 99):.1f} ms "
        "(latency minus the sum of result.timings_ms: HTTP, commits, the answer)"
    )
    print(f"throughput: {args.n / wall:.2f} captures/s ({wall:.1f} s wall)")
    print("server stage timings (ms, from result.timings_ms):")
    print(f"  {'stage':<10} {'p50':>8} {'p99':>8} {'mean':>8}")
    for stage, values in stages.items():
        print(
            f"  {stage:<10} {percentile(values, 50):8.1f} {percentile(values, 99):8.1f} {statistics.mean(values):8.1f}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
