"""Height-field stage: one item's heights above the surface it stands on.

1. The item's local plane, fitted to the ring of support around it (support.local_plane),
   widened where holes leave too little of the ring, else the global plane.
2. Holes are filled from the neighbours on the same side of the item's edge (harmonic
   interpolation), so a hole inside an item takes the item's height and a hole on the plate
   the plate's; on the edge itself the mix the sensor would have measured.
3. The reference surface under the item is the plate's own heights interpolated harmonically
   from the plate pixels around it: it follows the plate where the plane does not (a sagging
   plate, the sensor's spatially correlated error) and is exactly the plane where the plate is
   flat. The item's height is the surface above it.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import scipy.sparse.linalg  # noqa: F401 - registers sparse.linalg
from scipy import linalg, ndimage, sparse

from core.camera import Intrinsics
from server.pipeline.depth import ConditionedDepth
from server.pipeline.footprint import Footprints
from server.pipeline.support import Plane, Support, local_plane
from server.pipeline.window import Window


@dataclass(frozen=True)
class HeightParams:
    """local_ring_m : outer radius of the ring that defines an item's local plane: close enough
        to stay on the floor the item rests on when it nearly fills a plate (not the rising rim);
    min_ring_px : the ring is never narrower than this;
    widen : where holes leave too little of the ring, it is widened by these factors before the
        global plane (which may be the table rather than the plate) is used;
    reference_margin_px : how far beyond the ring the reference surface is interpolated from;
    local_max_tilt_deg : the local plane's normal stays within this of the global one's;
    filled_warning : warn when more than this share of the item's depth pixels were filled."""

    local_ring_m: float = 0.02
    min_ring_px: float = 3.0
    widen: tuple[float, ...] = (1.0, 2.0, 3.0)
    reference_margin_px: int = 4
    local_max_tilt_deg: float = 8.0
    filled_warning: float = 0.3


@dataclass(frozen=True)
class HeightField:
    """One item's heights, at depth resolution.

    plane : the item's local support plane
    item_px : (h, w) bool, the depth pixels mostly covered by the item
    own : (h, w) float64, the share of each pixel's height that is the item's
    surface_m : (h, w) heights of the seen surface above `plane` (holes filled; NaN = unknown)
    height_m : (h, w) heights above the reference surface (NaN = unknown)
    reach_px : the reference is interpolated from up to this far from the item
    window : where the heights are computed (they read nothing beyond it); NaN outside
    """

    plane: Plane
    item_px: np.ndarray
    own: np.ndarray
    surface_m: np.ndarray
    height_m: np.ndarray
    reach_px: float
    window: Window
    warnings: tuple[str, ...] = ()


def fill_heights(z_m: np.ndarray, known: np.ndarray, region: np.ndarray, where: np.ndarray | None = None) -> np.ndarray:
    """Fill unknown heights from known neighbours of the same region.

    z_m : (h, w) float64 heights (metres), known : (h, w) bool, region : (h, w) int labels;
    where : (h, w) bool, the unknown pixels to fill (default: all unknown pixels).
    The filled values are the discrete harmonic (Laplace) interpolant: every filled pixel is
    the mean of its same-region 4-neighbours, solved exactly as one linear system (symmetric
    positive definite and banded when numbered along the window's longer side, so a banded
    Cholesky solves it).
    A connected group of pixels with no known pixel of its region around it stays NaN.
    """
    h, w = z_m.shape
    out = np.where(known, z_m, np.nan).astype(np.float64)
    todo = ~known if where is None else (where & ~known)
    if not todo.any():
        return out
    # Work in the window around the unknown pixels (and their neighbours).
    rows, cols = np.flatnonzero(todo.any(axis=1)), np.flatnonzero(todo.any(axis=0))
    y0, y1 = max(int(rows[0]) - 1, 0), min(int(rows[-1]) + 2, h)
    x0, x1 = max(int(cols[0]) - 1, 0), min(int(cols[-1]) + 2, w)
    if y1 - y0 < x1 - x0:
        # Numbered column by column, the system's band is the window's height instead of its width.
        return np.ascontiguousarray(fill_heights(z_m.T, known.T, region.T, todo.T).T)
    win = (slice(y0, y1), slice(x0, x1))
    T, K, R, Z = todo[win], known[win], region[win], z_m[win]
    hh, ww = T.shape
    ys, xs = np.nonzero(T)
    n = len(ys)
    # Flat indices into the window framed by a border of one pixel that is nobody's neighbour,
    # so that the four neighbours of every unknown exist.
    stride = ww + 2
    at = (ys + 1) * stride + xs + 1
    in_win = _framed(np.ones((hh, ww), bool), False)
    known_f, region_f, z_f = _framed(K, False), _framed(R, 0), _framed(Z, 0)
    idx = _framed(np.full((hh, ww), -1, np.int64), -1)
    idx[at] = np.arange(n)
    own_region = region_f[at]
    diag = np.zeros(n)
    rhs = np.zeros(n)
    touches = np.zeros(n, bool)
    pairs = []  # (i, j): j is the unknown right or lower neighbour of unknown i
    for step in (-stride, stride, -1, 1):  # up, down, left, right
        nb = at + step
        same = in_win[nb] & (region_f[nb] == own_region)
        kn = same & known_f[nb]
        un = same & (idx[nb] >= 0)
        diag += kn | un
        rhs[kn] += z_f[nb[kn]]
        touches |= kn
        if step > 0:
            pairs.append((np.nonzero(un)[0], idx[nb[un]]))
    # Components (same-region 4-connected unknowns) without any known neighbour stay NaN.
    comp = np.zeros((hh, ww), np.int64)
    n_comp = 0
    for r in np.unique(own_region):
        k, lab = cv2.connectedComponents((T & (R == r)).view(np.uint8), connectivity=4, ltype=cv2.CV_32S)
        comp[lab > 0] = lab[lab > 0] + n_comp
        n_comp += k - 1  # less the background
    comp_of = comp[ys, xs]
    has_src = np.bincount(comp_of, weights=touches.astype(np.float64), minlength=n_comp + 1) > 0
    solvable = has_src[comp_of]
    sol = np.full(n, np.nan)
    if solvable.any():
        new = np.cumsum(solvable) - 1  # index among the solvable unknowns, row-major
        m = int(solvable.sum())
        i = np.concatenate([p[0] for p in pairs])
        j = np.concatenate([p[1] for p in pairs])
        keep = solvable[i]  # a pair lies within one component: both ends solvable or neither
        i, j = new[i[keep]], new[j[keep]]
        band = int((j - i).max()) if len(i) else 0
        b = rhs[solvable]
        if m * (band + 1) ** 2 <= 1e8:  # beyond that SuperLU's fill-reducing order wins
            ab = np.zeros((band + 1, m))
            ab[band] = diag[solvable]
            ab[band + i - j, j] = -1.0
            sol[solvable] = linalg.solveh_banded(ab, b, lower=False, check_finite=False)
        else:
            A = sparse.coo_matrix(
                (
                    np.concatenate([diag[solvable], -np.ones(2 * len(i))]),
                    (np.concatenate([np.arange(m), i, j]), np.concatenate([np.arange(m), j, i])),
                ),
                shape=(m, m),
            ).tocsc()
            sol[solvable] = sparse.linalg.spsolve(A, b)
    out[y0 + ys, x0 + xs] = sol
    return out


def _framed(a: np.ndarray, fill: float | bool) -> np.ndarray:
    """(h, w) array -> its (h + 2) * (w + 2) values framed by a border of `fill`, flattened."""
    out = np.full((a.shape[0] + 2, a.shape[1] + 2), fill, dtype=a.dtype)
    out[1:-1, 1:-1] = a
    return out.ravel()


def _fill_holes(
    z: np.ndarray, valid: np.ndarray, labels_px: np.ndarray, food_frac: np.ndarray, near: np.ndarray
) -> np.ndarray:
    """Heights with holes filled: from the food's neighbours inside items, from the plate's
    outside, and on an item's edge the mix the sensor would have measured, f * food + (1 - f)
    * plate, with f the pixel's food area fraction (filling an edge hole with the food's full
    height would add a strip of volume along every edge with holes).

    z : (h, w) heights (NaN where missing), valid : (h, w) bool, labels_px : (h, w) int,
    food_frac : (h, w) summed item area fractions, near : (h, w) bool, the pixels to fill.
    """
    holes = near & ~valid
    if not holes.any():
        return np.where(valid, z, np.nan)
    food = labels_px > 0
    z_food = fill_heights(z, valid & food, np.zeros_like(labels_px), where=holes)
    z_plate = fill_heights(z, valid & ~food, np.zeros_like(labels_px), where=holes)
    f = np.clip(food_frac, 0.0, 1.0)
    mixed = np.where(
        np.isfinite(z_food) & np.isfinite(z_plate), f * z_food + (1 - f) * z_plate, np.where(f >= 0.5, z_food, z_plate)
    )
    # Holes deep inside a food (f = 1) or on the plate (f = 0) take that side only.
    by_region = fill_heights(z, valid, labels_px, where=near)
    edge = holes & (f > 1e-3) & (f < 1 - 1e-3)
    out = np.where(edge, mixed, by_region)
    return np.where(valid, z, out)


def height_field(
    k: int,
    footprints: Footprints,
    cond: ConditionedDepth,
    support: Support,
    depth: Intrinsics,
    rng: np.random.Generator,
    params: HeightParams = HeightParams(),
) -> HeightField:
    """Heights of item k (its index in the footprints) above the surface it stands on."""
    warns: list[str] = []
    item_px = footprints.labels == k + 1
    if not item_px.any():
        item_px = footprints.fractions[k] > 0
    own = footprints.weights[k]
    z_med = float(np.median(cond.depth_m[cond.valid]))
    ring_px = max(params.min_ring_px, params.local_ring_m * depth.fx / z_med)
    lp = _local_plane(item_px, footprints.labels, support, ring_px, rng, params)
    plane = lp if lp is not None else support.plane
    if lp is None:
        warns.append("too little plate around the item: the global support plane is used")

    # Everything below reads at most `reach` beyond the item, and the fills one pixel more.
    reach = ring_px + params.reference_margin_px
    win = Window.around(item_px | (own > 0), int(np.ceil(reach)) + 2)
    item_w, labels_px, valid = win.crop(item_px), win.crop(footprints.labels), win.crop(cond.valid)
    z = np.where(valid, plane.height(win.crop(support.points_m)), np.nan)
    near = ndimage.distance_transform_edt(~item_w) <= reach
    surface = _fill_holes(z, valid, labels_px, win.crop(footprints.fractions.sum(0)), near)
    plate_ok = win.crop(support.mask) & valid & (np.abs(np.nan_to_num(z, nan=np.inf)) < support.plate_band_m)
    ref_h = fill_heights(np.where(plate_ok, z, 0.0), plate_ok, np.zeros_like(labels_px), where=near)
    ref_h = np.where(np.isfinite(ref_h), ref_h, 0.0)
    filled_share = float((~cond.valid & (own > 0)).sum() / max((own > 0).sum(), 1))
    if filled_share > params.filled_warning:
        warns.append(f"{filled_share:.0%} of the item's depth pixels were missing and filled from neighbours")
    return HeightField(
        plane=plane,
        item_px=item_px,
        own=own,
        surface_m=win.paste(surface, np.nan),
        height_m=win.paste(surface - ref_h, np.nan),
        reach_px=reach,
        window=win,
        warnings=tuple(warns),
    )


def _local_plane(
    item_px: np.ndarray,
    labels: np.ndarray,
    support: Support,
    ring_px: float,
    rng: np.random.Generator,
    params: HeightParams,
) -> Plane | None:
    """The plane of the support ring around the item (item_px : (h, w) bool), widened by
    params.widen until one fits; None if none does. labels : (h, w) int, the items' labels
    (the other items' pixels are not support)."""
    win = Window.around(item_px, int(np.ceil(max(params.widen) * ring_px)))
    item_w, points_w = win.crop(item_px), win.crop(support.points_smooth_m)
    dist = ndimage.distance_transform_edt(~item_w)
    off = win.crop(support.mask) & ~((win.crop(labels) > 0) & ~item_w)
    for widen in params.widen:
        lp = local_plane(
            points_w[off & (dist <= widen * ring_px)],
            support.plane,
            threshold_m=support.threshold_m,
            max_angle_deg=params.local_max_tilt_deg,
            rng=rng,
        )
        if lp is not None:
            return lp
    return None
