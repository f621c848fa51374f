"""Geometry of rgb masks: bounding boxes and outlines, in rgb pixels."""

from __future__ import annotations

import cv2
import numpy as np


def mask_box(mask: np.ndarray) -> tuple[float, float, float, float]:
    """(x0, y0, x1, y1) rgb pixels enclosing a (H, W) bool mask; pixel edges, not centres."""
    rows = np.flatnonzero(np.asarray(mask).any(axis=1))
    if len(rows) == 0:
        return (0.0, 0.0, 0.0, 0.0)
    cols = np.flatnonzero(np.asarray(mask).any(axis=0))
    return (float(cols[0]), float(rows[0]), float(cols[-1] + 1), float(rows[-1] + 1))


def hull_points(mask: np.ndarray) -> np.ndarray | None:
    """The convex hull of a (H, W) mask's pixels as OpenCV points (K, 1, 2) int32, or None for an
    empty mask. Hulled from the outer contours: the same hull as of every pixel, far fewer points."""
    contours, _ = cv2.findContours(np.asarray(mask, dtype=np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    if not contours:
        return None
    return cv2.convexHull(np.concatenate(contours))


def outline_points(mask: np.ndarray, edge_margin_px: int = 1) -> np.ndarray:
    """(N, 2) rgb pixel points (u, v) on the outer outline of a mask, cut where the image edge
    cuts it (contour points within edge_margin_px of the border are dropped). OpenCV traces the
    centres of the outermost mask pixels; the outline proper is half a pixel further out, along
    the contour's outward normal."""
    m = np.asarray(mask, dtype=np.uint8)
    contours, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        return np.zeros((0, 2))
    c = max(contours, key=cv2.contourArea)[:, 0, :].astype(np.float64)
    if len(c) < 8:
        return np.zeros((0, 2))
    tangent = np.roll(c, -2, axis=0) - np.roll(c, 2, axis=0)
    normal = np.stack([tangent[:, 1], -tangent[:, 0]], axis=1)
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-9)
    if ((c - c.mean(0)) * normal).sum() < 0:
        normal = -normal
    h, w = m.shape
    e = edge_margin_px
    keep = (c[:, 0] > e) & (c[:, 0] < w - 1 - e) & (c[:, 1] > e) & (c[:, 1] < h - 1 - e)
    return c[keep] + 0.5 * normal[keep]
