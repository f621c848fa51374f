"""Run in a subprocess by test_memory.py: decode and measure the capture stored in DIR (as the
server does, with its default limits), `copies` of it at once, and print as JSON the resident
memory before (libraries loaded, parts read) and its peak while they run, sampled every
millisecond from /proc/self/statm (a decode or pipeline stage lasts far longer), and the
kernel's high-water mark of the whole process (ru_maxrss).

    python -m tests.server.memory_probe DIR:COPIES [DIR:COPIES ...]   (one JSON line each)
"""

from __future__ import annotations

import gc
import json
import os
import resource
import sys
import threading
import time
from pathlib import Path

from core.metadata import CaptureMetadata
from server.pipeline.decode import Limits, decode_capture
from server.pipeline.run import run_pipeline
from tests.server.synthetic import make_box_capture

_PAGE_MB = os.sysconf("SC_PAGE_SIZE") / (1024.0 * 1024.0)


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * _PAGE_MB


def _peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def warm_up(limits: Limits) -> None:
    """Load the libraries on a small capture, so the base memory holds them."""
    small = make_box_capture(0)
    run_pipeline(
        decode_capture(
            CaptureMetadata.model_validate(small.metadata), {k: v[1] for k, v in small.files.items()}, limits=limits
        )
    )


def measure(directory: str, copies: int, limits: Limits) -> dict:
    root = Path(directory)
    metadata = CaptureMetadata.model_validate(json.loads((root / "metadata.json").read_text()))
    parts = {p.stem: p.read_bytes() for p in root.iterdir() if p.suffix == ".part"}
    gc.collect()
    base = _rss_mb()
    peak = base
    done = threading.Event()

    def sample() -> None:
        nonlocal peak
        while not done.wait(0.001):
            peak = max(peak, _rss_mb())

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    items: list[int] = []

    def one() -> None:
        output = run_pipeline(decode_capture(metadata, parts, limits=limits))
        items.append(sum(i.volume_ml is not None for i in output.items))

    t0 = time.perf_counter()
    threads = [threading.Thread(target=one) for _ in range(copies)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    done.set()
    sampler.join()
    report = {
        "base_mb": round(base, 1),
        "peak_mb": round(peak, 1),
        "run_mb": round(peak - base, 1),
        "process_high_water_mb": round(_peak_mb(), 1),
        "measured_items": items,
        "seconds": round(time.perf_counter() - t0, 1),
    }
    return report


def main(phases: list[str]) -> None:
    limits = Limits()
    warm_up(limits)
    for phase in phases:
        directory, copies = phase.rsplit(":", 1)
        print(json.dumps(measure(directory, int(copies), limits)), flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
