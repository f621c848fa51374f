"""Plates and bowls from the image alone: a round dish seen by a camera is an ellipse.

The segmenter's plate and bowl masks are the first source; this module adds what geometry
knows, with OpenCV only:

- `find_ellipses(rgb)`: dish rims as ellipses. Canny edges -> contours -> cv2.fitEllipse on
  every long contour -> each candidate scored by its edge support (the share of points along
  its perimeter with an edge pixel within 2 px) -> large, well-supported ellipses kept, and of
  concentric rims (a plate's outer edge and its well, a bowl's rim and its fill line) only
  the outermost. Square plates are not ellipses: they come from the segmenter alone.
- `regularise_outline(mask)`: a reference mask from the segmenter made a clean dish outline:
  its largest connected part (stray pixels on the table would stretch the hull), then the
  fitted ellipse when it explains that part (IoU >= 0.9: a round plate or bowl), else the
  convex hull (a square or oval dish seen from above is convex); food on the dish is inside.
- `fill_missing_references(references, ellipses, food_masks)`: the ellipses that no segmenter
  reference overlaps and that hold food become "plate" detections, so a plate the model missed
  is still the capture's scale reference. A dish holds its food with room to spare: an
  ellipse must contain most of some food mask, be at least 1.2 times the food inside it, and
  show its own rim: at most half of the band just inside its outline may be food (a round
  food, a strawberry heap, is an ellipse too); a dish with no food is not reported.

All masks are (H, W) bool at rgb resolution.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from server.pipeline.detections import Detection
from server.pipeline.masks import hull_points


@dataclass(frozen=True)
class Ellipse:
    """A dish rim in the image.

    center_px : (x, y) rgb pixels; axes_px : (major, minor) full lengths in pixels
    angle_deg : rotation of the major axis (OpenCV's convention); support : 0..1 share of the
    perimeter on image edges
    """

    center_px: tuple[float, float]
    axes_px: tuple[float, float]
    angle_deg: float
    support: float

    def mask(self, shape: tuple[int, int]) -> np.ndarray:
        """(H, W) bool: the filled ellipse, clipped to the image."""
        out = np.zeros(shape, np.uint8)
        cv2.ellipse(
            out,
            (int(round(self.center_px[0])), int(round(self.center_px[1]))),
            (max(1, int(round(self.axes_px[0] / 2))), max(1, int(round(self.axes_px[1] / 2)))),
            self.angle_deg,
            0,
            360,
            1,
            -1,
        )
        return out.astype(bool)

    def perimeter_points(self, n: int = 180) -> np.ndarray:
        """(n, 2) float64 x, y points along the ellipse."""
        t = np.linspace(0, 2 * np.pi, n, endpoint=False)
        a, b = self.axes_px[0] / 2, self.axes_px[1] / 2
        th = np.radians(self.angle_deg)
        x, y = a * np.cos(t), b * np.sin(t)
        return np.column_stack(
            [self.center_px[0] + x * np.cos(th) - y * np.sin(th), self.center_px[1] + x * np.sin(th) + y * np.cos(th)]
        )


def _check_rgb(rgb: np.ndarray) -> np.ndarray:
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"rgb must be an (H, W, 3) uint8 image, got {rgb.shape} {rgb.dtype}")
    return rgb


def find_ellipses(
    rgb: np.ndarray,
    *,
    min_axis_frac: float = 0.2,
    min_support: float = 0.45,
    max_count: int = 4,
    work_width_px: int = 320,
) -> list[Ellipse]:
    """Dish rims in an (H, W, 3) uint8 RGB image, best supported first.

    min_axis_frac : smallest minor axis as a share of the image's shorter side
    min_support : smallest share of the perimeter on edges (the visible part of the rim:
        a rim half hidden by food or cut by the frame scores about 0.5)
    work_width_px : the image is searched at this width (edges of a dish rim are coarse)
    """
    rgb = _check_rgb(rgb)
    h, w = rgb.shape[:2]
    scale = min(1.0, work_width_px / w)
    small = cv2.resize(rgb, (int(round(w * scale)), int(round(h * scale))), interpolation=cv2.INTER_AREA)
    grey = cv2.GaussianBlur(cv2.cvtColor(small, cv2.COLOR_RGB2GRAY), (0, 0), 1.2)
    med = float(np.median(grey))
    edges = cv2.Canny(grey, max(10.0, 0.5 * med), max(30.0, 1.2 * med))
    sh, sw = edges.shape
    near = cv2.dilate(edges, np.ones((5, 5), np.uint8)) > 0  # within 2 px of an edge
    contours, _ = cv2.findContours(edges, cv2.RETR_LIST, cv2.CHAIN_APPROX_NONE)
    min_axis = min_axis_frac * min(sh, sw)
    found: list[Ellipse] = []
    for c in contours:
        if len(c) < max(20, 0.25 * np.pi * min_axis):
            continue
        (cx, cy), (d1, d2), angle = cv2.fitEllipse(c)
        major, minor = max(d1, d2), min(d1, d2)
        if minor < min_axis or major > 3 * max(sh, sw) or minor < 0.35 * major:
            continue
        if major != d1:
            angle += 90.0
        e = Ellipse((cx, cy), (major, minor), angle % 180.0, 0.0)
        pts = e.perimeter_points()
        inside = (pts[:, 0] >= 0) & (pts[:, 0] < sw) & (pts[:, 1] >= 0) & (pts[:, 1] < sh)
        if inside.mean() < 0.4:
            continue
        p = np.clip(np.round(pts[inside]).astype(int), 0, [sw - 1, sh - 1])
        support = float(near[p[:, 1], p[:, 0]].mean()) * float(inside.mean()) ** 0.5
        if support >= min_support:
            found.append(Ellipse((cx, cy), (major, minor), e.angle_deg, support))
    found = _outermost(found, (sh, sw))
    found.sort(key=lambda e: -e.support)
    return [
        Ellipse(
            (e.center_px[0] / scale, e.center_px[1] / scale),
            (e.axes_px[0] / scale, e.axes_px[1] / scale),
            e.angle_deg,
            e.support,
        )
        for e in found[:max_count]
    ]


def _outermost(ellipses: list[Ellipse], shape: tuple[int, int]) -> list[Ellipse]:
    """Drop duplicates and any ellipse lying inside a larger, concentric-ish one."""
    order = sorted(ellipses, key=lambda e: -e.axes_px[0] * e.axes_px[1])
    kept: list[tuple[Ellipse, np.ndarray]] = []
    for e in order:
        m = e.mask(shape)
        area = max(int(np.count_nonzero(m)), 1)
        if any(np.count_nonzero(m & k) / area > 0.8 for _, k in kept):
            continue
        kept.append((e, m))
    return [e for e, _ in kept]


def regularise_outline(mask: np.ndarray, min_ellipse_iou: float = 0.9) -> np.ndarray:
    """A plate or bowl mask (H, W) bool as a clean outline: its fitted ellipse if that matches
    the mask's convex hull to IoU >= min_ellipse_iou, else the convex hull. Empty in, empty out."""
    mask = np.asarray(mask, dtype=bool)
    if np.count_nonzero(mask) < 5:
        return mask.copy()
    # The opening and the components on the mask's box with room for the 5x5 kernel: the same
    # pixels as on the whole image (a box edge inside the image borders on zeros), at a fraction of the cost
    ys, xs = np.nonzero(mask.any(axis=1))[0], np.nonzero(mask.any(axis=0))[0]
    y0, y1 = max(0, ys[0] - 3), min(mask.shape[0], ys[-1] + 4)
    x0, x1 = max(0, xs[0] - 3), min(mask.shape[1], xs[-1] + 4)
    box = mask[y0:y1, x0:x1].astype(np.uint8)
    opened = cv2.morphologyEx(box, cv2.MORPH_OPEN, np.ones((5, 5), np.uint8))
    # The labels alone (with statistics the labelling takes twice as long); one part is the largest.
    n, lab = cv2.connectedComponents(opened if opened.any() else box)
    if n > 1:
        largest = 1 if n == 2 else 1 + int(np.argmax(np.bincount(lab.ravel(), minlength=n)[1:]))
        mask = np.zeros_like(mask)
        mask[y0:y1, x0:x1] = lab == largest
    # the box holds the mask with a margin of zeros (or the image's edge): the same outline
    hull_pts = hull_points(mask[y0:y1, x0:x1]) + np.array([x0, y0], np.int32)
    hull = np.zeros(mask.shape, np.uint8)
    cv2.fillConvexPoly(hull, hull_pts, 1)
    hull = hull.astype(bool)
    if len(hull_pts) >= 5:
        (cx, cy), (d1, d2), angle = cv2.fitEllipse(hull_pts)
        ell = Ellipse((cx, cy), (d1, d2), angle, 1.0).mask(mask.shape)
        inter = np.count_nonzero(ell & hull)
        if inter / max(np.count_nonzero(ell | hull), 1) >= min_ellipse_iou:
            return ell | mask
    return hull | mask


def fill_missing_references(
    references: Sequence[Detection],
    ellipses: Sequence[Ellipse],
    food_masks: Sequence[np.ndarray],
    shape: tuple[int, int],
    *,
    min_room: float = 1.2,
) -> list[Detection]:
    """The segmenter's references plus a "plate" for each rim ellipse that overlaps none of
    them (IoU < 0.3), holds >= 70 % of some food mask, and whose area is >= min_room times the
    food inside it. Detections from an ellipse carry its support as score."""
    out = list(references)
    foods = [np.asarray(m, bool) for m in food_masks]
    for e in ellipses:
        m = e.mask(shape)
        area = int(np.count_nonzero(m))
        if area == 0:
            continue
        overlaps = [np.count_nonzero(m & r.mask) / max(np.count_nonzero(m | r.mask), 1) for r in out]
        if overlaps and max(overlaps) >= 0.3:
            continue
        held = [f for f in foods if f.any() and np.count_nonzero(f & m) >= 0.7 * np.count_nonzero(f)]
        if not held or area < min_room * np.count_nonzero(np.logical_or.reduce(held) & m):
            continue
        k = max(3, int(0.08 * e.axes_px[1] / 2))  # the rim band: 8 % of the minor radius
        band = m & ~cv2.erode(m.astype(np.uint8), np.ones((2 * k + 1, 2 * k + 1), np.uint8)).astype(bool)
        if foods and np.count_nonzero(band & np.logical_or.reduce(foods)) > 0.5 * np.count_nonzero(band):
            continue
        ys, xs = np.nonzero(m)
        box = (float(xs.min()), float(ys.min()), float(xs.max() + 1), float(ys.max() + 1))
        out.append(Detection(label="plate", score=float(e.support), box=box, mask=m))
    return out
