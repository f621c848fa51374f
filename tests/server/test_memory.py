"""Memory is bounded by design: the worst capture the default limits accept (a 12 MP rgb and
its masks, the most items, the largest depth map) is measured at the working resolution, in a
subprocess whose peak RSS the kernel reports; four at once stay under four times one.

The bound of one run is the server's run_memory_mb default, from which it sizes how many runs
it allows at once (server.capacity): this test is what keeps that figure true.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from server.pipeline.decode import Limits
from server.settings import Settings
from tests.server.worst import make_worst_capture

ROOT = Path(__file__).resolve().parents[2]


def _store(tmp_path: Path, name: str, depth_size: tuple[int, int]) -> str:
    limits = Limits()
    metadata, parts = make_worst_capture(4032, 3024, limits.max_items, depth_size, seed=1)
    assert 4032 * 3024 <= limits.max_image_pixels and depth_size[0] * depth_size[1] <= limits.max_depth_pixels
    directory = tmp_path / name
    directory.mkdir()
    (directory / "metadata.json").write_text(json.dumps(metadata))
    for part, data in parts.items():
        (directory / f"{part}.part").write_bytes(data)
    return str(directory)


def test_the_worst_accepted_capture_has_bounded_memory_and_four_fit_four_bounds(tmp_path):
    worst = _store(tmp_path, "worst", (848, 480))
    # ARKit's 256x192 depth keeps four runs quick on two cores; the rgb and masks, which the
    # attack of issue 18 inflated, are the 12 MP maximum, as are the items.
    lidar = _store(tmp_path, "lidar", (256, 192))
    out = subprocess.run(
        [sys.executable, "-m", "tests.server.memory_probe", f"{worst}:1", f"{lidar}:4"],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=ROOT,
        env=os.environ.copy(),
    )
    assert out.returncode == 0, out.stderr[-3000:]
    one, four = (json.loads(line) for line in out.stdout.strip().splitlines()[-2:])
    print(f"one worst capture: {one}\nfour at once: {four}")
    bound_mb = Settings().run_memory_mb  # the figure the server sizes its concurrent runs with
    assert one["measured_items"] == [Limits().max_items]  # every item measured, none lost
    assert four["measured_items"] == [Limits().max_items] * 4
    assert one["run_mb"] < bound_mb, one
    assert four["run_mb"] < 4 * bound_mb, four
