"""Ingest benchmark: N simulated captures through real HTTP to a `foodvol serve` on loopback.

    python -m bench.ingest [--n 40] [--concurrency 2] [--profile typical] [--masks auto|yes|no]
    python -m bench.ingest --n 40 --concurrency 1 --masks no --stock /work/cache/maskrcnn_r50.onnx

The server runs as its own process (uvicorn, embedded default: SQLite + blobs in a fresh
temporary data dir), so client and server do not share a GIL. Captures are generated first
(not timed); then each POST is timed from the first byte sent to the last byte received.
Prints p50/p99 latency, captures/s and the per-stage timings the server returns
(result.timings_ms), with the machine and the settings. With --stock, the first --stock-n
captures also go through a second server whose segmenter is that ONNX (the stock torchvision
Mask R-CNN R50-FPN export), and the two p50s are compared on the same captures.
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


def start_server(data_dir: Path, port: int, env: dict, cwd: Path | None = None) -> subprocess.Popen:
    exe = Path(sys.executable).with_name("foodvol")
    proc = subprocess.Popen([str(exe), "serve", "--port", str(port), "--log-level", "warning"], env=env, cwd=cwd)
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


def device_token(env: dict, cwd: Path | None = None) -> str:
    """A device token of the bench's phone, made in the data dir `env` names."""
    exe = Path(sys.executable).with_name("foodvol")
    return subprocess.run(
        [str(exe), "token", "create", "--role", "device", "--device", "bench-phone", "--study", "bench"],
        env=env,
        check=True,
        capture_output=True,
        text=True,
        cwd=cwd,
    ).stdout.strip()


def run_server(captures: list, warmup, env: dict, concurrency: int) -> dict:
    """POST `captures` to a fresh `foodvol serve` (after one warm-up capture): latencies in ms,
    the server's stage timings, the response statuses, the wall time and the measured items."""
    from client_sim.client import post_capture

    data_dir = Path(tempfile.mkdtemp(prefix="foodvol-bench-ingest-"))
    env = {**env, "FOODVOL_DATA_DIR": str(data_dir)}
    device = device_token(env)
    port = free_port()
    proc = start_server(data_dir, port, env)
    out = {"latencies": [], "stages": {}, "statuses": {}, "items": [], "outside": []}
    try:
        out["health"] = httpx.get(f"http://127.0.0.1:{port}/v1/health").json()

        def send(http: httpx.Client, capture):
            start = time.perf_counter()
            r = post_capture(http, capture, device)
            return time.perf_counter() - start, r

        with httpx.Client(
            base_url=f"http://127.0.0.1:{port}", timeout=600, limits=httpx.Limits(max_connections=concurrency)
        ) as http:
            send(http, warmup)
            wall0 = time.perf_counter()
            with ThreadPoolExecutor(max_workers=concurrency) as pool:
                for seconds, r in pool.map(lambda c: send(http, c), captures):
                    ms = seconds * 1000.0
                    out["latencies"].append(ms)
                    body = r.json()
                    key = f"{r.status_code} {body.get('status') or (body.get('error') or {}).get('code')}"
                    out["statuses"][key] = out["statuses"].get(key, 0) + 1
                    result = body.get("result") or {}
                    timings = result.get("timings_ms") or {}
                    for stage, v in timings.items():
                        out["stages"].setdefault(stage, []).append(v)
                    if timings:
                        out["outside"].append(ms - sum(timings.values()))
                    out["items"].append(sum(i.get("volume_ml") is not None for i in result.get("items") or []))
            out["wall"] = time.perf_counter() - wall0
    finally:
        proc.terminate()
        proc.wait(timeout=30)
    return out


@records("ingest")
def main(argv: list[str] | None = None) -> int:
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
    p.add_argument(
        "--stock",
        type=Path,
        help="also send the first --stock-n captures to a server running this ONNX (the stock torchvision "
        "Mask R-CNN export of bench/export_maskrcnn.py), segmenter on, and print the ratio",
    )
    p.add_argument("--stock-n", type=int, default=5)
    args = p.parse_args(argv)
    if args.stock is not None and not args.stock.is_file():
        raise SystemExit(f"{args.stock} not found; make it with bench/export_maskrcnn.py (see its docstring)")

    env = {**os.environ, "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")}
    env.pop("FOODVOL_DATABASE_URL", None)
    env.pop("FOODVOL_MODEL_PATH", None)
    model_loaded = Path("models/foodseg.onnx").is_file()
    with_masks = {"yes": True, "no": False, "auto": not model_loaded}[args.masks]
    if args.stock is not None:
        with_masks = False

    def capture(rng):
        return make_capture(rng, profile=args.profile, with_masks=with_masks, device_id="bench-phone", study_id="bench")

    rng = np.random.default_rng(args.seed)
    t0 = time.perf_counter()
    captures = [capture(rng) for _ in range(args.n)]
    gen_s = time.perf_counter() - t0
    warmup = capture(np.random.default_rng(10_000 + args.seed))
    mean_kb = statistics.mean(sum(len(f[1]) for f in c.files.values()) for c in captures) / 1024
    shipped = run_server(captures, warmup, env, args.concurrency)
    stock = None
    if args.stock is not None:
        stock = run_server(
            captures[: args.stock_n], warmup, {**env, "FOODVOL_MODEL_PATH": str(args.stock)}, args.concurrency
        )

    print("bench/ingest: simulated captures -> POST /v1/captures over loopback HTTP")
    print(f"machine:   {describe()}")
    print(
        f"settings:  n={args.n} concurrency={args.concurrency} profile={args.profile} "
        f"masks={'supplied' if with_masks else 'segmenter'} server=foodvol serve (uvicorn, 1 worker, SQLite WAL, "
        f"in-process processing) OMP_NUM_THREADS={env['OMP_NUM_THREADS']}"
    )
    print(f"payload:   mean {mean_kb:.0f} kB per capture; generation {gen_s:.1f} s (not timed)")
    report(shipped, args.n)
    if stock is not None:
        print(f"\nthe first {args.stock_n} captures through the stock model ({args.stock.name}):")
        report(stock, args.stock_n)
        ratio = percentile(stock["latencies"], 50) / percentile(shipped["latencies"][: args.stock_n], 50)
        print(
            f"stock / shipped on the same {args.stock_n} captures, p50: {ratio:.1f}x "
            f"(items measured per capture: stock {statistics.mean(stock['items']):.1f}, "
            f"shipped {statistics.mean(shipped['items'][: args.stock_n]):.1f})"
        )
    return 0


def report(run: dict, n: int) -> None:
    lat = run["latencies"]
    print(f"responses: {run['statuses']}")
    print(f"latency:   p50 {percentile(lat, 50):.0f} ms, p99 {percentile(lat, 99):.0f} ms, max {max(lat):.0f} ms")
    print(f"throughput: {n / run['wall']:.2f} captures/s ({run['wall']:.1f} s wall)")
    if run["outside"]:
        print(f"outside the stages (HTTP, parsing, ingest, commits): p50 {percentile(run['outside'], 50):.1f} ms")
    print("server stage timings (ms, from result.timings_ms):")
    print(f"  {'stage':<10} {'p50':>8} {'p99':>8} {'mean':>8}")
    for stage, values in run["stages"].items():
        print(
            f"  {stage:<10} {percentile(values, 50):8.1f} {percentile(values, 99):8.1f} {statistics.mean(values):8.1f}"
        )


if __name__ == "__main__":
    sys.exit(main())
