"""Pictures for the page: list thumbnails and the depth map as colours.

jpeg(rgb) -> bytes                      a list thumbnail (server.overlays draws it) as JPEG
depth_picture(png16_mm) -> bytes        16-bit depth (mm, 0 = none) as a colour PNG with
                                        a scale bar in millimetres
"""

from __future__ import annotations

import cv2
import numpy as np

from core.errors import DecodeError

THUMB_WIDTH = 160
# Depth maps are small (ARCore: 160x90); scaled up with nearest neighbours so each depth pixel
# stays a visible square.
DEPTH_MIN_WIDTH = 640
BAR_H = 36


def _decode(png: bytes, flags: int) -> np.ndarray:
    image = cv2.imdecode(np.frombuffer(png, dtype=np.uint8), flags)
    if image is None:
        raise DecodeError("a stored picture could not be decoded")
    return image


def jpeg(rgb: np.ndarray) -> bytes:
    """(H, W, 3) uint8 RGB -> JPEG bytes (a list thumbnail)."""
    return cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 80])[1].tobytes()


def depth_picture(png16_mm: bytes) -> bytes:
    """Near = red, far = blue (the turbo map reversed), between the 2nd and 98th percentile of
    the valid depths so one stray pixel does not wash the picture out; no depth = black."""
    depth_mm = _decode(png16_mm, cv2.IMREAD_UNCHANGED).astype(np.float64)
    if depth_mm.ndim != 2:
        raise DecodeError("the depth picture is not a single-channel image")
    valid = depth_mm > 0
    near, far = np.percentile(depth_mm[valid], [2, 98]) if valid.any() else (0.0, 1.0)
    far = max(far, near + 1.0)
    scaled = np.clip((far - depth_mm) / (far - near), 0.0, 1.0)
    colours = cv2.applyColorMap((scaled * 255).astype(np.uint8), cv2.COLORMAP_TURBO)
    colours[~valid] = 0
    factor = max(1, int(np.ceil(DEPTH_MIN_WIDTH / depth_mm.shape[1])))
    big = cv2.resize(colours, None, fx=factor, fy=factor, interpolation=cv2.INTER_NEAREST)
    width = big.shape[1]
    bar = np.full((BAR_H, width, 3), 255, dtype=np.uint8)
    ramp = cv2.applyColorMap(np.linspace(255, 0, width - 160).astype(np.uint8)[None, :], cv2.COLORMAP_TURBO)
    bar[6:18, 80 : width - 80] = ramp[0]
    font = cv2.FONT_HERSHEY_SIMPLEX
    cv2.putText(bar, f"{near:.0f} mm", (4, 17), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(bar, f"{far:.0f} mm", (width - 76, 17), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(bar, "near", (80, 31), font, 0.35, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(bar, "far", (width - 100, 31), font, 0.35, (0, 0, 0), 1, cv2.LINE_AA)
    label = "depth along the camera axis"
    (w, _), _ = cv2.getTextSize(label, font, 0.35, 1)
    cv2.putText(bar, label, ((width - w) // 2, 31), font, 0.35, (0, 0, 0), 1, cv2.LINE_AA)
    return cv2.imencode(".png", np.vstack([big, bar]))[1].tobytes()
