"""Alignment of the depth image with the RGB image through both sets of intrinsics.

Phone depth (ARCore) comes from the same camera centre and orientation as the RGB image but
with its own intrinsics: a band of the view, in fewer, differently shaped pixels. A depth
pixel's ray therefore lands on the RGB image by an affine map in each axis,

    u_rgb = fx_rgb * (u_d - cx_d) / fx_d + cx_rgb,   v_rgb = fy_rgb * (v_d - cy_d) / fy_d + cy_rgb,

and the square footprint of a depth pixel, [u_d - 1/2, u_d + 1/2] x [v_d - 1/2, v_d + 1/2],
lands on an axis-aligned rectangle of RGB pixels. An item's share of a depth pixel is the
area fraction of that rectangle covered by the item's mask, computed exactly from a
summed-area table. This is never a resize of the mask: a resize assumes both images span
the same field of view, which is wrong whenever they differ in aspect ratio.
"""

from __future__ import annotations

import cv2
import numpy as np

from core.camera import Intrinsics
from core.errors import InvalidInput


def depth_to_rgb(depth: Intrinsics, rgb: Intrinsics, u_d: np.ndarray, v_d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Map depth-image pixel coordinates to the RGB pixel their ray passes through.

    u_d, v_d : (...) float, depth pixels. Returns (...) float64 RGB pixel coordinates.
    """
    x = (np.asarray(u_d, dtype=np.float64) - depth.cx) / depth.fx
    y = (np.asarray(v_d, dtype=np.float64) - depth.cy) / depth.fy
    return rgb.fx * x + rgb.cx, rgb.fy * y + rgb.cy


def rgb_to_depth(depth: Intrinsics, rgb: Intrinsics, u_r: np.ndarray, v_r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of depth_to_rgb: RGB pixel coordinates -> depth pixel coordinates (float64)."""
    x = (np.asarray(u_r, dtype=np.float64) - rgb.cx) / rgb.fx
    y = (np.asarray(v_r, dtype=np.float64) - rgb.cy) / rgb.fy
    return depth.fx * x + depth.cx, depth.fy * y + depth.cy


def _area_below(sat: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Mask area in [-1/2, x] x [-1/2, y] (RGB pixel units) from a summed-area table, for every
    pair of x : (n,) and y : (m,): (m, n) float64.

    sat : (H+1, W+1) with sat[j, i] = mask[:j, :i].sum(), i.e. the area below the pixel
    corner (i - 1/2, j - 1/2). Within one pixel the mask is constant, so the area is bilinear
    in (x, y) there and bilinear interpolation of the table is exact. The grid is separable, so
    the clipping and the weights are worked out once per column and once per row.
    """
    hp1, wp1 = sat.shape
    gx = np.clip(np.asarray(x) + 0.5, 0.0, wp1 - 1)
    gy = np.clip(np.asarray(y) + 0.5, 0.0, hp1 - 1)
    i0 = np.clip(np.floor(gx).astype(np.int64), 0, wp1 - 2)
    j0 = np.clip(np.floor(gy).astype(np.int64), 0, hp1 - 2)[:, None]
    tx = gx - i0
    ty = gy[:, None] - j0
    s00 = sat[j0, i0]
    s01 = sat[j0, i0 + 1]
    s10 = sat[j0 + 1, i0]
    s11 = sat[j0 + 1, i0 + 1]
    return (1 - ty) * ((1 - tx) * s00 + tx * s01) + ty * ((1 - tx) * s10 + tx * s11)


def area_fractions(mask: np.ndarray, depth: Intrinsics, rgb: Intrinsics) -> np.ndarray:
    """Share of every depth pixel's footprint that the RGB mask covers.

    mask : (H, W) bool or float in 0..1 at RGB resolution (H = rgb.height, W = rgb.width)
    returns (h, w) float64 in 0..1 at depth resolution. Parts of a footprint that fall
    outside the RGB image count as not covered. Only the depth pixels whose footprint meets
    the mask's bounding box are computed; the rest are 0.
    """
    m = np.asarray(mask)
    if m.shape != (rgb.height, rgb.width):
        raise InvalidInput(
            f"item mask has shape {m.shape} but the rgb image is {rgb.height}x{rgb.width}: "
            "masks must be at rgb resolution"
        )
    out = np.zeros((depth.height, depth.width))
    rows = np.flatnonzero(m.any(axis=1))
    if len(rows) == 0:
        return out
    cols = np.flatnonzero(m.any(axis=0))
    y0, y1, x0, x1 = int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1
    box = m[y0:y1, x0:x1]
    if box.dtype == bool and box.size < 2**31:  # a count: exact, and twice as fast, in 32-bit integers
        sat = cv2.integral(box.view(np.uint8), sdepth=cv2.CV_32S)
    else:
        sat = np.zeros((y1 - y0 + 1, x1 - x0 + 1))
        sat[1:, 1:] = np.cumsum(np.cumsum(box.astype(np.float64), axis=0), axis=1)
    # Depth pixels whose footprint can meet the box [x0 - 1/2, x1 - 1/2] x [y0 - 1/2, y1 - 1/2].
    ua, va = rgb_to_depth(depth, rgb, x0 - 0.5, y0 - 0.5)
    ub, vb = rgb_to_depth(depth, rgb, x1 - 0.5, y1 - 0.5)
    i0, i1 = max(int(np.floor(ua - 0.5)), 0), min(int(np.ceil(ub + 0.5)) + 1, depth.width)
    j0, j1 = max(int(np.floor(va - 0.5)), 0), min(int(np.ceil(vb + 0.5)) + 1, depth.height)
    if i0 >= i1 or j0 >= j1:
        return out
    ud = np.arange(i0, i1, dtype=np.float64)
    vd = np.arange(j0, j1, dtype=np.float64)
    u0, v0 = depth_to_rgb(depth, rgb, ud - 0.5, vd - 0.5)
    u1, v1 = depth_to_rgb(depth, rgb, ud + 0.5, vd + 0.5)
    U0, V0, U1, V1 = u0 - x0, v0 - y0, u1 - x0, v1 - y0
    area = _area_below(sat, U1, V1) - _area_below(sat, U0, V1) - _area_below(sat, U1, V0) + _area_below(sat, U0, V0)
    full = (U1 - U0) * (V1 - V0)[:, None]
    out[j0:j1, i0:i1] = np.clip(area / full, 0.0, 1.0)
    return out


def share_outside_depth(mask: np.ndarray, depth: Intrinsics, rgb: Intrinsics) -> float:
    """Fraction of the mask's RGB pixels whose ray falls outside the depth image."""
    m = np.asarray(mask, dtype=bool)
    n = np.count_nonzero(m)
    if n == 0:
        return 0.0
    # A pixel's column alone says whether its ray is beside the depth image, and its row whether
    # it is above or below; the columns (rows) inside form one run, as the map is affine.
    ud, vd = rgb_to_depth(depth, rgb, np.arange(m.shape[1], dtype=np.float64), np.arange(m.shape[0], dtype=np.float64))
    cols = np.flatnonzero((ud >= -0.5) & (ud <= depth.width - 0.5))
    rows = np.flatnonzero((vd >= -0.5) & (vd <= depth.height - 0.5))
    if len(cols) == 0 or len(rows) == 0:
        return 1.0
    inside = np.count_nonzero(m[rows[0] : rows[-1] + 1, cols[0] : cols[-1] + 1])
    return float(n - inside) / n
