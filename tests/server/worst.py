"""The worst capture a server accepts, for the memory test and bench/chaos: the largest rgb
(and masks) the pixel limit allows, the most items, the largest depth map; a camera looking
straight down at a plane 0.40 m away with `n_items` boxes 30 x 30 x 20 mm on a grid, each
with its own mask value and a tap (`point`) on its centre. Depth is ray-cast exactly.
"""

from __future__ import annotations

import json
import uuid

import cv2
import numpy as np

from core.camera import Intrinsics

PLANE_Z_M, BOX_M, BOX_H_M = 0.40, 0.03, 0.02


def _camera(width: int, height: int) -> Intrinsics:
    f = 0.9 * width  # a 58 degree horizontal field of view, a phone's main camera
    return Intrinsics(fx=f, fy=f, cx=(width - 1) / 2, cy=(height - 1) / 2, width=width, height=height)


def _boxes(n: int) -> list[tuple[float, float]]:
    """Box centres (x, y) in metres on the plane, a grid that fits a 0.20 x 0.15 m view."""
    cols = int(np.ceil(np.sqrt(n * 4 / 3)))
    rows = int(np.ceil(n / cols))
    xs = (np.arange(cols) - (cols - 1) / 2) * 0.04
    ys = (np.arange(rows) - (rows - 1) / 2) * 0.04
    return [(float(xs[k % cols]), float(ys[k // cols])) for k in range(n)]


def _labels(intr: Intrinsics, centres) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) uint16 item labels of the box tops and (H, W) float32 depth along Z."""
    top = PLANE_Z_M - BOX_H_M
    u = (np.arange(intr.width) - intr.cx) / intr.fx * top
    v = (np.arange(intr.height) - intr.cy) / intr.fy * top
    labels = np.zeros((intr.height, intr.width), dtype=np.uint16)
    for k, (x, y) in enumerate(centres, start=1):
        cols = np.flatnonzero(np.abs(u - x) <= BOX_M / 2)
        rows = np.flatnonzero(np.abs(v - y) <= BOX_M / 2)
        if cols.size and rows.size:
            labels[rows[0] : rows[-1] + 1, cols[0] : cols[-1] + 1] = k
    depth = np.where(labels > 0, np.float32(top), np.float32(PLANE_Z_M)).astype(np.float32)
    return labels, depth


def make_worst_capture(
    width: int = 4032,
    height: int = 3024,
    n_items: int = 32,
    depth_size: tuple[int, int] = (640, 480),
    *,
    device_id: str = "dev-worst",
    study_id: str = "s-worst",
    seed: int = 0,
) -> tuple[dict, dict[str, bytes]]:
    """(metadata, parts) of the capture; noisy rgb so the PNG is as large as it gets."""
    rng = np.random.default_rng(seed)
    rgb_i = _camera(width, height)
    depth_i = _camera(*depth_size)
    centres = _boxes(n_items)
    labels, _ = _labels(rgb_i, centres)
    _, depth_m = _labels(depth_i, centres)
    noise = rng.integers(0, 24, (height, width, 3), dtype=np.uint8)
    rgb = np.where(labels[..., None] > 0, np.uint8(60), np.uint8(200)) + noise
    items = []
    for x, y in centres:
        top = PLANE_Z_M - BOX_H_M
        items.append({"label": "brownie", "point": [rgb_i.cx + x / top * rgb_i.fx, rgb_i.cy + y / top * rgb_i.fy]})

    def intr(i: Intrinsics) -> dict:
        return {"fx": i.fx, "fy": i.fy, "cx": i.cx, "cy": i.cy}

    metadata = {
        "capture_id": str(uuid.UUID(int=int(rng.integers(0, 2**63)))),
        "device_id": device_id,
        "study_id": study_id,
        "participant_id": "p-worst",
        "captured_at": "2026-12-13T12:00:00Z",
        "rgb": {"width": width, "height": height, "intrinsics": intr(rgb_i)},
        "depth": {
            "width": depth_size[0],
            "height": depth_size[1],
            "encoding": "raw_f32le_m",
            "intrinsics": intr(depth_i),
        },
        "gravity": [0.0, 0.0, 9.81],
        "reference": {"type": "plate", "diameter_mm": 260.0},
        "items": items,
    }
    parts = {
        "rgb": cv2.imencode(".png", rgb[..., ::-1], [cv2.IMWRITE_PNG_COMPRESSION, 1])[1].tobytes(),
        "depth": depth_m.astype("<f4").tobytes(),
        "masks": cv2.imencode(".png", labels)[1].tobytes(),
    }
    return metadata, parts


def multipart(metadata: dict, parts: dict[str, bytes]) -> dict:
    """httpx `files=` for POST /v1/captures."""
    return {"metadata": (None, json.dumps(metadata), "application/json")} | {
        k: (k + (".bin" if k == "depth" else ".png"), v, "application/octet-stream") for k, v in parts.items()
    }
