"""The overlay picture: item masks, labels and volumes drawn on the rgb image (OpenCV).

Pure: arrays in, an array out; the API encodes it as PNG.
"""

from __future__ import annotations

import cv2
import numpy as np

# Distinct colours (RGB) for up to 12 items, then they repeat.
_PALETTE = np.array(
    [
        (230, 25, 75),
        (60, 180, 75),
        (255, 225, 25),
        (0, 130, 200),
        (245, 130, 48),
        (145, 30, 180),
        (70, 240, 240),
        (240, 50, 230),
        (210, 245, 60),
        (250, 190, 190),
        (0, 128, 128),
        (170, 110, 40),
    ],
    dtype=np.uint8,
)


def item_caption(item: dict) -> str:
    """'rice 118 mL, 79 g' from a result item dict (fields of API.md)."""
    parts = [str(item.get("label") or "item")]
    if item.get("volume_ml") is not None:
        parts.append(f"{item['volume_ml']:.0f} mL")
    if item.get("mass_g") is not None:
        parts.append(f"{item['mass_g']:.0f} g")
    return " ".join(parts[:2]) + (f", {parts[2]}" if len(parts) > 2 else "")


def draw_overlay(
    rgb: np.ndarray,
    item_labels: np.ndarray,
    items: list[dict],
    alpha: float = 0.45,
    levels: tuple[tuple[float, np.ndarray], ...] = (),
    captions: bool = True,
) -> np.ndarray:
    """Blend each item's mask onto the image, outline it and write its caption; for a bowl,
    draw its volume levels (the bowl paper's Fig. 4c: what a participant's app would show).
    captions=False draws the masks and outlines only (a thumbnail, too small to read text).

    rgb : (H, W, 3) uint8, RGB
    item_labels : (H, W) integer at rgb resolution, 0 = background, k = the item whose
        mask_index is k (items[k-1] for supplied masks)
    items : result item dicts (label, volume_ml, mass_g, mask_index, ...)
    levels : (volume_ml, (n, 2) rgb pixels of the level's visible circle) per drawn level
    returns (H, W, 3) uint8 RGB; the inputs are not modified.
    """
    rgb = np.asarray(rgb)
    labels = np.asarray(item_labels)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"rgb must be (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
    if labels.shape != rgb.shape[:2]:
        raise ValueError(f"item_labels must be {rgb.shape[:2]} like rgb, got {labels.shape}")
    colours = [_PALETTE[k % len(_PALETTE)] for k in range(len(items))]
    # Each item's pixels carry its mask_index (its position + 1 when it has none).
    keys = [int(item.get("mask_index") or k) for k, item in enumerate(items, start=1)]
    # Blend every item's colour in one pass: a colour image through a lookup table of
    # label -> colour, blended with the photo where an item is.
    lut = np.zeros((max(keys, default=0) + 1, 3), np.uint8)
    for key, colour in zip(keys, colours):
        lut[key] = colour
    on = (labels > 0) & (labels < len(lut))
    on &= lut[np.where(on, labels, 0)].any(axis=-1)
    paint = lut[np.where(on, labels, 0)]
    out = rgb.copy()
    cv2.copyTo(cv2.addWeighted(rgb, 1.0 - alpha, paint, alpha, 0.0), on.astype(np.uint8), out)
    canvas = np.ascontiguousarray(out)
    scale = max(0.4, min(rgb.shape[:2]) / 800.0)
    thickness = max(1, int(round(scale * 2)))
    placed: list[tuple[int, int, int, int]] = []  # caption boxes drawn so far (x0, y0, x1, y1)
    for k, item, colour in zip(keys, items, colours):
        m = (labels == k).astype(np.uint8)
        rows, cols = np.flatnonzero(m.any(axis=1)), np.flatnonzero(m.any(axis=0))
        if not len(rows):
            continue
        contours, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(canvas, contours, -1, tuple(int(c) for c in colour), thickness)
        if not captions:
            continue
        x, y = int(cols[0]), max(int(rows[0]) - 6, 12)
        text = item_caption(item)
        (tw, th), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, thickness)
        x = min(x, max(0, canvas.shape[1] - tw - 2))
        # Captions of neighbouring items would cover each other: move this one down past any
        # caption it overlaps, so every label stays readable.
        line = th + 2 * base + 2
        while (
            any(
                x < bx1 and x + tw + 2 > bx0 and y - th - base < by1 and y + base > by0 for bx0, by0, bx1, by1 in placed
            )
            and y + line < canvas.shape[0]
        ):
            y += line
        placed.append((x, y - th - base, x + tw + 2, y + base))
        cv2.rectangle(canvas, (x, y - th - base), (x + tw + 2, y + base), (0, 0, 0), -1)
        cv2.putText(canvas, text, (x + 1, y), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), thickness, cv2.LINE_AA)
    for volume_ml, pts in levels:
        poly = np.round(np.asarray(pts)).astype(np.int32).reshape(-1, 1, 2)
        cv2.polylines(canvas, [poly], False, (255, 255, 255), 1, cv2.LINE_AA)
        x, y = (int(v) for v in poly[np.argmax(poly[:, 0, 0]), 0])
        cv2.putText(
            canvas,
            f"{volume_ml:.0f} mL",
            (x + 3, y),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.35 * scale / 0.4,
            (255, 255, 255),
            1,
            cv2.LINE_AA,
        )
    return canvas


def encode_png_rgb(rgb: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(np.asarray(rgb, dtype=np.uint8), cv2.COLOR_RGB2BGR))
    if not ok:
        raise ValueError("could not encode the overlay as PNG")
    return buf.tobytes()
