"""Reference-scale stage: the depth scale checked against a plate of known diameter.

`rim_scale` is M-PCAM's S = plateReal / platePixel done in 3-D: the rim's outline, traced
through the rays onto the support plane at the lip's height (`rim_height`, from the depth just
inside it), must measure the known diameter. The outline comes from the rgb image
(`find_plate_outline`: the image rectified onto the plane, where the plate is a circle; its lip
is the circle of edges across which the depth steps down to the table, refined on the rgb edge
nearest that step) or from a plate mask's contour (masks.outline_points); both go through the
same measurement. `plate_scale` is the stage: it returns the factor every length is corrected
by (volumes by its cube) and its uncertainty.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from core.camera import Intrinsics
from core.robust import MAD_TO_SIGMA, median, percentile
from server.pipeline.align import rgb_to_depth
from server.pipeline.depth import ConditionedDepth
from server.pipeline.masks import outline_points
from server.pipeline.support import Plane, Support, plane_coords
from server.pipeline.window import Window


def fit_circle(ab: np.ndarray, *, trim: float = 3.0) -> tuple[np.ndarray, float, np.ndarray] | None:
    """Robust geometric circle fit to (N, 2) points: an algebraic (Kasa) start, then
    Gauss-Newton on the orthogonal distances, re-weighted so that points further than `trim`
    robust sigmas from the circle do not count. A partial arc is fine (the geometric fit has
    no bias towards small radii, unlike the algebraic one). Returns (centre, radius, inlier
    mask) or None when the points do not define a circle."""
    ab = np.asarray(ab, dtype=np.float64)
    if len(ab) < 10:
        return None
    c0 = ab.mean(0)
    s = ab.std() or 1.0
    q = (ab - c0) / s
    A = np.column_stack([q[:, 0], q[:, 1], np.ones(len(q))])
    sol, *_ = np.linalg.lstsq(A, -(q**2).sum(1), rcond=None)
    cen = np.array([-sol[0] / 2, -sol[1] / 2])
    r2 = cen @ cen - sol[2]
    if not np.isfinite(r2) or r2 <= 0:
        return None
    cen, r = cen * s + c0, float(np.sqrt(r2) * s)
    inl = np.ones(len(ab), bool)
    for _ in range(8):
        d = ab - cen
        dist = np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-12)
        res = dist - r
        sig = MAD_TO_SIGMA * float(median(np.abs(res[inl]))) + 1e-9
        inl = np.abs(res) < trim * sig
        n_in = np.count_nonzero(inl)
        if n_in < 10:
            return None
        J = np.empty((n_in, 3))  # d (x, y, r) of the residuals: -(unit vectors), -1
        np.divide(d[inl], -dist[inl, None], out=J[:, :2])
        J[:, 2] = -1.0
        step, *_ = np.linalg.lstsq(J, -res[inl], rcond=None)
        cen, r = cen + step[:2], r + float(step[2])
        if np.abs(step).max() < 1e-7 * max(r, 1e-9):
            break
    if not np.isfinite(r) or r <= 0:
        return None
    return cen, r, inl


@dataclass(frozen=True)
class RimCheck:
    """Measured plate diameter and the depth-scale factor that corrects it."""

    measured_diameter_m: float
    scale: float  # multiply lengths by this (volumes by scale**3)
    scale_sd: float
    rim_height_m: float
    source: str = "mask"  # where the outline came from: "mask" (a plate mask) or "rgb" (edges)
    arc_fraction: float = 1.0  # share of the circle's circumference the outline covers


def rim_scale(
    outline_px: np.ndarray,
    plane: Plane,
    rgb: Intrinsics,
    diameter_mm: float,
    rim_height_m: float = 0.0,
    source: str = "mask",
) -> RimCheck | None:
    """Compare the plate's outline with its known diameter (M-PCAM's S = plateReal / platePixel).

    outline_px : (N, 2) rgb pixel points on the plate's outer edge (from a mask's contour,
        outline_points, or from the rgb edges, find_plate_outline); a partial arc is enough.
    rim_height_m : height of the outer rim (the lip) above `plane`.
    The outline's rays meet the plane lifted to the lip's height; there the plate is a circle
    whose metric diameter, divided into the known one, is the depth-scale factor (lengths
    scale with depth, so a depth map that reads 1 % long makes the plate 1 % too big).
    Returns None when there are too few points or they cover less than a quarter of the circle.
    """
    pts = np.asarray(outline_px, dtype=np.float64).reshape(-1, 2)
    if len(pts) < 20:
        return None
    X = plane.intersect_rays(rgb.rays_through(pts[:, 0], pts[:, 1]), rim_height_m)
    X = X[np.all(np.isfinite(X), axis=1)]
    if len(X) < 20:
        return None
    ab = plane_coords(plane, X)
    fit = fit_circle(ab)
    if fit is None:
        return None
    cen, radius, inl = fit
    ang = np.arctan2(ab[inl, 1] - cen[1], ab[inl, 0] - cen[0])
    arc = float(np.mean(np.histogram(ang, bins=72, range=(-np.pi, np.pi))[0] > 0))
    if arc < 0.25:
        return None
    resid = np.hypot(ab[inl, 0] - cen[0], ab[inl, 1] - cen[1]) - radius
    diameter = 2.0 * radius
    scale = diameter_mm / 1000.0 / diameter
    # Standard error of the radius from the residual scatter, neighbouring outline points
    # counted as correlated over ~10 points; a partial arc constrains the radius less (the
    # centre and radius trade off), by about 1 / arc share.
    n_eff = max(inl.sum() / 10.0, 1.0)
    scale_sd = float(scale * np.std(resid) / radius / np.sqrt(n_eff) / max(arc, 0.25))
    return RimCheck(
        measured_diameter_m=float(diameter),
        scale=float(scale),
        scale_sd=scale_sd,
        rim_height_m=float(rim_height_m),
        source=source,
        arc_fraction=arc,
    )


def rim_height(
    plane: Plane,
    points_m: np.ndarray,
    valid: np.ndarray,
    depth: Intrinsics,
    rgb: Intrinsics,
    outline_px: np.ndarray,
    band_m: float = 0.008,
) -> float | None:
    """Height (m) of the plate's lip above `plane`, from the depth pixels just inside its outline.

    The outline seen from above is the lip, the highest part of the plate's outer band (the
    rim rises towards it): the 90th percentile of the heights of the depth pixels within
    band_m inside the outline (traced on the plane itself), which the sensor's smoothing
    across the drop to the table does not pull down. None when fewer than 10 pixels see it.
    """
    X = plane.intersect_rays(rgb.rays_through(outline_px[:, 0], outline_px[:, 1]), 0.0)
    X = X[np.all(np.isfinite(X), axis=1)]
    fit = fit_circle(plane_coords(plane, X)) if len(X) >= 20 else None
    if fit is None:
        return None
    cen, r, _ = fit
    rays_d = depth.rays()
    ab0 = plane_coords(plane, plane.intersect_rays(rays_d, 0.0))
    rr = np.hypot(ab0[..., 0] - cen[0], ab0[..., 1] - cen[1])
    band = valid & (rr <= r) & (rr >= r - band_m)
    if band.sum() < 10:
        return None
    return max(percentile(plane.height(points_m[band]), 90), 0.0)


# Plate outline from the rgb image. The search window for the plate's radius: the known
# diameter with a depth scale error up to 15 % (beyond that the declared diameter is doubted:
# ScaleParams.max_correction), and up to 10 % more for rectifying on the floor rather than at the lip
# (a lip 20 mm above the floor seen from 25 cm).
_RADIUS_WINDOW = (0.80, 1.30)
# The lip must stand clearly above what lies just outside it (the table): a plate's lip is a
# centimetre or more above the table, and the floor/rim boundary or a glaze border inside the
# plate has no such drop. 3 mm is three times the sensor's 1 mm quantisation.
_MIN_LIP_DROP_M = 0.003


def _sample_depth(
    hts: np.ndarray, wts: np.ndarray, xr: np.ndarray, yr: np.ndarray, Hm: np.ndarray, rgb: Intrinsics, depth: Intrinsics
) -> np.ndarray:
    """Heights at rectified-image points: through the homography to rgb pixels, then along
    the shared rays to depth pixels, bilinear over the valid depth pixels only (NaN where
    none is near)."""
    n = len(xr)
    if n == 0:
        return np.zeros(0)
    p = np.column_stack([xr, yr, np.ones(n)]) @ Hm.T
    u, v = p[:, 0] / p[:, 2], p[:, 1] / p[:, 2]
    # remap takes 2-D maps of bounded size: lay the points out in rows of 1024.
    m = -(-n // 1024) * 1024
    ud = np.full(m, -10.0, np.float32)
    vd = np.full(m, -10.0, np.float32)
    ud[:n], vd[:n] = rgb_to_depth(depth, rgb, u, v)
    ud, vd = ud.reshape(-1, 1024), vd.reshape(-1, 1024)
    num = cv2.remap(hts * wts, ud, vd, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0.0).ravel()[:n]
    den = cv2.remap(wts, ud, vd, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0.0).ravel()[:n]
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(den > 0.5, num / den, np.nan)


def _depth_step(hts, wts, cen, r, Hm, rgb, depth, res_m, n_angles: int = 180) -> tuple[np.ndarray, float] | None:
    """Circle through the lip's step in the depth: along each radius (within 1 cm of the
    coarse circle), the first point outward of the highest one where the height falls below
    halfway between that top and the table outside; a robust circle fit to those points."""
    th = np.linspace(0.0, 2 * np.pi, n_angles, endpoint=False)
    rs = r + np.arange(-0.010, 0.010 + 1e-9, 0.0005) / res_m
    X = cen[0] + np.cos(th)[:, None] * rs[None, :]
    Y = cen[1] + np.sin(th)[:, None] * rs[None, :]
    h = _sample_depth(hts, wts, X.ravel(), Y.ravel(), Hm, rgb, depth).reshape(X.shape)
    seen = np.all(np.isfinite(h), axis=1)
    p, th = h[seen], th[seen]
    n, rows = len(rs), np.arange(len(p))
    top_k = np.argmax(p[:, : n // 2 + 4], axis=1)
    top = p[rows, top_k]
    table = np.median(p[:, -n // 4 :], axis=1)
    half = 0.5 * (top + table)
    below = (p < half[:, None]) & (np.arange(n)[None, :] >= top_k[:, None])
    use = (top - table >= _MIN_LIP_DROP_M) & below.any(axis=1)
    k = np.maximum(np.argmax(below, axis=1), 1)  # the first sample below half, after the top
    before, after = p[rows, k - 1], p[rows, k]
    t = (before - half) / np.maximum(before - after, 1e-12)  # linear between samples k-1, k
    rr = rs[k - 1] + t * (rs[k] - rs[k - 1])
    pts = np.column_stack([cen[0] + np.cos(th) * rr, cen[1] + np.sin(th) * rr])[use]
    if len(pts) < 20:
        return None
    fit = fit_circle(pts)
    return None if fit is None else (fit[0], fit[1])


def _refine_rim(
    rect: np.ndarray, ok: np.ndarray, cen: np.ndarray, r: float, half_px: float = 5.0, n_angles: int = 720
) -> np.ndarray | None:
    """Sub-pixel rim points near a coarse circle: along each of n_angles radii, the position
    (within half_px of the circle) of the strongest change of colour, parabola-refined; kept
    where it lies inside the window, is at least half the median strength over all radii,
    and the whole profile is in view and off the food. Returns the inliers of a robust circle fit, (N, 2) rectified px."""
    th = np.linspace(0.0, 2 * np.pi, n_angles, endpoint=False)
    rs = r + np.arange(-half_px, half_px + 1e-9, 0.25)
    X = (cen[0] + np.cos(th)[:, None] * rs[None, :]).astype(np.float32)
    Y = (cen[1] + np.sin(th)[:, None] * rs[None, :]).astype(np.float32)
    prof = cv2.remap(rect, X, Y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    seen = cv2.remap(ok.astype(np.uint8), X, Y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0).all(
        axis=1
    )
    der = np.linalg.norm(np.diff(prof, axis=1), axis=2)  # (n_angles, n - 1)
    k_raw = np.argmax(der, axis=1)
    interior = (k_raw > 0) & (k_raw < der.shape[1] - 1)  # a maximum at the window's end is not the edge
    k = np.clip(k_raw, 1, der.shape[1] - 2)
    i = np.arange(n_angles)
    d0, d1, d2 = der[i, k - 1], der[i, k], der[i, k + 1]
    den = d0 - 2 * d1 + d2
    with np.errstate(divide="ignore", invalid="ignore"):
        frac = np.where(den < 0, 0.5 * (d0 - d2) / den, 0.0)
    rk = rs[0] + 0.25 * (k + 0.5 + np.clip(frac, -0.5, 0.5))  # der[k] sits between samples k, k+1
    if not seen.any():
        return None
    strong = d1 > 0.5 * float(median(d1[seen]))  # weak spots (the table matching the plate) drop out
    use = seen & strong & interior
    if use.sum() < 30:
        return None
    pts = np.column_stack([cen[0] + np.cos(th[use]) * rk[use], cen[1] + np.sin(th[use]) * rk[use]])
    fit = fit_circle(pts, trim=2.5)
    if fit is None:
        return None
    return pts[fit[2]]


def _homography(plane: Plane, rgb: Intrinsics, a0: float, b0: float, res_m: float) -> np.ndarray:
    """(3, 3) rectified pixel -> rgb pixel, for the grid from plane coordinates (a0, b0) at res_m per pixel."""
    origin, e1, e2 = plane.basis()
    return rgb.matrix @ np.column_stack([e1 * res_m, e2 * res_m, origin + a0 * e1 + b0 * e2])


def _seen(exclude: np.ndarray, Hm: np.ndarray, res_m: float, n_px: int) -> np.ndarray:
    """(n_px, n_px) bool: the rectified pixels inside the image and 2 mm from its edge, away
    from the food (exclude, (H, W) bool at rgb resolution) by 5 mm."""
    # One nearest-neighbour warp tells both where the food is and where the image ends (the
    # border value, 2, is neither food nor not).
    warped = cv2.warpPerspective(
        np.asarray(exclude, np.uint8), Hm, (n_px, n_px), flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP, borderValue=2
    )
    inside, food = (warped != 2).astype(np.uint8), (warped == 1).astype(np.uint8)
    edge_px = 2 * int(np.ceil(0.002 / res_m)) + 1
    food_px = 2 * int(np.ceil(0.005 / res_m)) + 1
    seen = cv2.erode(inside, np.ones((edge_px, edge_px), np.uint8)) > 0
    seen &= cv2.dilate(food, np.ones((food_px, food_px), np.uint8)) == 0
    return seen


def _warp_lab(lab: np.ndarray, Hm: np.ndarray, width: int, height: int) -> np.ndarray:
    """(height, width, 3) float32: the top-left corner of the rectified Lab image (a smaller
    output of the same warp has the same pixels, which a shifted homography need not)."""
    size = (int(width), int(height))
    return cv2.warpPerspective(lab, Hm, size, flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP).astype(np.float32)


def _rectified(
    lab: np.ndarray, exclude: np.ndarray, plane: Plane, rgb: Intrinsics, a0: float, b0: float, res_m: float, n_px: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The rgb image (Lab) resampled on the plane: an n_px square from plane coordinates (a0, b0)
    at res_m per pixel. Returns (rect (n, n, 3) float32, seen (n, n) bool: inside the image
    and 2 mm from its edge, away from the food by 5 mm, Hm: rect pixel -> rgb pixel)."""
    Hm = _homography(plane, rgb, a0, b0, res_m)
    return _warp_lab(lab, Hm, n_px, n_px), _seen(exclude, Hm, res_m, n_px), Hm


def _gradient(rect: np.ndarray, sigma_px: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """gx, gy and magnitude, (h, w) float32, of a rectified Lab image (h, w, 3) float32:
    lightness and chroma together (a plate may differ from the table in colour only), after
    a Gaussian smoothing of sigma_px."""
    blur = cv2.GaussianBlur(rect, (0, 0), sigma_px)
    gx = sum(cv2.Sobel(blur[..., c], cv2.CV_32F, 1, 0, ksize=3) for c in range(3))
    gy = sum(cv2.Sobel(blur[..., c], cv2.CV_32F, 0, 1, ksize=3) for c in range(3))
    return gx, gy, np.hypot(gx, gy)


def _gradient_reach_px(sigma_px: float) -> int:
    """How far from a pixel the image values that _gradient's result there, and at its 8
    neighbours, depend on: the smoothing kernel's half-width (OpenCV takes round(8 sigma + 1)
    taps for a float image, at most ceil(4 sigma) + 1 each side), Sobel's 1 and the neighbour's 1."""
    return int(np.ceil(4.0 * sigma_px)) + 3


def _gradient_of_seen_rows(
    lab: np.ndarray, Hm: np.ndarray, seen: np.ndarray, sigma_px: float
) -> tuple[int, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """_gradient of the rectified window (seen : (n, n) bool, its seen pixels) in the band of
    rows around the seen pixels, which is all that is read of it (the seen pixels and their
    neighbours): (the band's first row, its gx, gy and magnitude).

    The band's values equal the whole window's: its edges are the window's or beyond the
    smoothing's reach. It spans every column because OpenCV's filters split a row into
    vectorised and scalar parts by its width, which round differently: a narrower box would
    move the gradient's last bits.
    """
    rows = Window.around(seen, _gradient_reach_px(sigma_px))
    return rows.y0, _gradient(_warp_lab(lab, Hm, seen.shape[1], rows.y1)[rows.y0 :], sigma_px)


def find_plate_outline(
    rgb_img: np.ndarray,
    rgb: Intrinsics,
    plane: Plane,
    diameter_mm: float,
    exclude: np.ndarray,
    points_m: np.ndarray,
    valid: np.ndarray,
    depth: Intrinsics,
    coarse_res_m: float = 0.002,
    fine_res_m: float = 0.001,
) -> np.ndarray | None:
    """The plate's outer edge in the rgb image, found geometrically; (N, 2) rgb pixels or None.

    rgb_img : (H, W, 3) uint8; plane : the support plane (plate floor or table; parallel
    planes serve equally); exclude : (H, W) bool, food pixels (their edges are not the plate's);
    points_m, valid : (h, w, 3) depth points and their validity, to tell the lip (a drop to the
    table outside it) from circles inside the plate.

    1. The rgb image is rectified onto the plane by the homography of the plane and the rgb
       intrinsics (coarse_res_m per pixel): there the plate's rim is a circle (central
       projection maps circles on planes parallel to the rectifying one to circles).
    2. Edges across which the depth drops to the table vote for centres along their gradient
       at the radii the known diameter allows; the edges that point back at the peak give the
       coarse circle, which the depth's step to the table then places to a millimetre or so.
    3. Around that circle the image is rectified again at fine_res_m, the lip's edge is found
       to a sub-pixel along every radius and its points, refined by a robust circle fit, are
       mapped back to rgb pixels.
    """
    img = np.asarray(rgb_img)
    if img.ndim != 3 or img.shape[:2] != (rgb.height, rgb.width):
        return None
    R0 = diameter_mm / 2000.0
    # Centre the rectified window where the optical axis meets the plane (the plate is in view).
    c_ax = plane.intersect_rays(np.array([0.0, 0.0, 1.0]), 0.0)
    if not np.all(np.isfinite(c_ax)):
        return None
    ac, bc = plane_coords(plane, c_ax)
    half = _RADIUS_WINDOW[1] * R0 * 2.0
    res = coarse_res_m
    n_px = int(np.ceil(2 * half / res))
    a0, b0 = ac - half, bc - half
    lab = cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2LAB)
    Hm = _homography(plane, rgb, a0, b0, res)
    ok = _seen(exclude, Hm, res, n_px)
    if np.count_nonzero(ok) < 250:
        return None
    y0, (gx, gy, mag) = _gradient_of_seen_rows(lab, Hm, ok, 0.002 / res)
    ok_band = ok[y0 : y0 + len(mag)]
    # Edge pixels: maxima of the gradient along its direction, among the strongest 10 %.
    thr = max(percentile(mag[ok_band], 90), 1e-3)
    ys, xs = np.nonzero(ok_band & (mag > thr))
    gxn, gyn = gx[ys, xs] / mag[ys, xs], gy[ys, xs] / mag[ys, xs]
    sx, sy = np.rint(gxn).astype(np.int64), np.rint(gyn).astype(np.int64)
    h_band, w_band = mag.shape
    fwd = mag[np.clip(ys + sy, 0, h_band - 1), np.clip(xs + sx, 0, w_band - 1)]
    back = mag[np.clip(ys - sy, 0, h_band - 1), np.clip(xs - sx, 0, w_band - 1)]
    keep = (mag[ys, xs] >= fwd) & (mag[ys, xs] >= back)
    ys, xs, gxn, gyn = ys[keep] + y0, xs[keep], gxn[keep], gyn[keep]
    # The lip is where the plate drops to the table: keep the edges across which the depth
    # falls by more than _MIN_LIP_DROP_M between 4 mm either side (a shadow on the table, a
    # glaze border or the floor's edge has no such drop), and orient them towards the high
    # side, where the plate's centre is.
    hts = np.where(valid, plane.height(points_m), 0.0).astype(np.float32)
    wts = valid.astype(np.float32)
    off = 0.004 / res
    h_plus = _sample_depth(hts, wts, xs + off * gxn, ys + off * gyn, Hm, rgb, depth)
    h_minus = _sample_depth(hts, wts, xs - off * gxn, ys - off * gyn, Hm, rgb, depth)
    drop = h_minus - h_plus  # > 0 when the gradient points to the low side
    lip = np.isfinite(drop) & (np.abs(drop) > _MIN_LIP_DROP_M)
    sgn = np.where(drop > 0, -1.0, 1.0)  # direction to the high side, along the gradient
    ys, xs, ux, uy = ys[lip], xs[lip], (sgn * gxn)[lip], (sgn * gyn)[lip]
    if len(ys) < 25:
        return None
    # Centre votes towards the high side at every radius the known diameter allows.
    radii = np.arange(_RADIUS_WINDOW[0] * R0, _RADIUS_WINDOW[1] * R0, res) / res
    cx = (xs[:, None] + ux[:, None] * radii[None, :]).round().astype(np.int64).ravel()
    cy = (ys[:, None] + uy[:, None] * radii[None, :]).round().astype(np.int64).ravel()
    inb = (cx >= 0) & (cx < n_px) & (cy >= 0) & (cy < n_px)
    acc = np.bincount(cy[inb] * n_px + cx[inb], minlength=n_px * n_px).astype(np.float32).reshape(n_px, n_px)
    acc = cv2.GaussianBlur(acc, (0, 0), 0.002 / res)
    cy0, cx0 = np.unravel_index(int(np.argmax(acc)), acc.shape)
    dx, dy = xs - cx0, ys - cy0
    dist = np.hypot(dx, dy)
    # Edges that point back at the centre (within 25 degrees) at an allowed radius.
    toward = -(dx * ux + dy * uy) > 0.9 * np.maximum(dist, 1e-9)
    near = toward & (dist >= radii[0]) & (dist <= radii[-1])
    if near.sum() < 25:
        return None
    fit = fit_circle(np.column_stack([xs[near], ys[near]]).astype(np.float64))
    if fit is None:
        return None
    cen, r, _ = fit
    # The step down to the table in the depth, traced along every radius, places the lip to
    # a millimetre or so (the edges inside the plate, such as the lip's inner border, and a
    # shadow just outside it are then out of the window); the rgb edge nearest it is exact.
    step = _depth_step(hts, wts, cen, r, Hm, rgb, depth, res)
    if step is not None:
        cen, r = step
    # The fine window: the circle and 8 mm around it.
    ca, cb, r_m = a0 + cen[0] * res, b0 + cen[1] * res, r * res
    margin = r_m + 0.008
    n_f = int(np.ceil(2 * margin / fine_res_m))
    rect_f, ok_f, Hm_f = _rectified(lab, exclude, plane, rgb, ca - margin, cb - margin, fine_res_m, n_f)
    cen_f = np.array([margin, margin]) / fine_res_m
    blur_f = cv2.GaussianBlur(rect_f, (0, 0), 0.001 / fine_res_m)
    pts = _refine_rim(blur_f, ok_f, cen_f, r_m / fine_res_m, half_px=0.0025 / fine_res_m)
    if pts is None:
        return None
    px = np.column_stack([pts, np.ones(len(pts))]) @ Hm_f.T
    return px[:, :2] / px[:, 2:3]


@dataclass(frozen=True)
class ScaleParams:
    """default_relative_sd : the depth scale's relative sd when no plate rim checks it: depth
        from motion carries one global scale error per capture of about 1 % (the figure of
        client_sim's typical ARCore profile);
    max_correction : a plate that measures further than this from its declared diameter is
        taken as a wrong declaration, not a scale error (no correction);
    relative_sd_floor : the lip's height above the plate floor is known to ~3 mm, which moves
        the traced outline by ~1 mm at the rim (rays 15-20 degrees off vertical): 0.6 %."""

    default_relative_sd: float = 0.01
    max_correction: float = 0.15
    relative_sd_floor: float = 0.006


@dataclass(frozen=True)
class DepthScale:
    """factor : multiply every length by it (volumes by its cube); relative_sd : its relative
    uncertainty; reference : what the check adds to the result's `reference` block."""

    factor: float = 1.0
    relative_sd: float = ScaleParams.default_relative_sd
    reference: dict | None = None
    warnings: tuple[str, ...] = ()


def plate_scale(
    rgb_img: np.ndarray,
    rgb: Intrinsics,
    depth: Intrinsics,
    cond: ConditionedDepth,
    support: Support,
    diameter_mm: float | None,
    food_mask: np.ndarray,
    plate_mask: np.ndarray | None,
    params: ScaleParams = ScaleParams(),
) -> DepthScale:
    """The stage: the plate's outer edge (the rgb edges first: they are sub-pixel and placed by
    the depth's step to the table, where a mask's contour is whole pixels; else the plate mask's
    contour) must measure `diameter_mm` on the plane at the lip's height.

    food_mask, plate_mask : (H, W) bool at rgb resolution (plate_mask may be None).
    """
    none = DepthScale(relative_sd=params.default_relative_sd)
    if not diameter_mm:
        return none
    plane, points = support.plane, support.points_m
    outline, source = find_plate_outline(rgb_img, rgb, plane, diameter_mm, food_mask, points, cond.valid, depth), "rgb"
    if (outline is None or len(outline) < 20) and plate_mask is not None:
        outline, source = outline_points(plate_mask), "mask"
    check = None
    if outline is not None and len(outline) >= 20:
        lip = rim_height(plane, points, cond.valid, depth, rgb, outline)
        check = rim_scale(outline, plane, rgb, diameter_mm, rim_height_m=lip if lip is not None else 0.0, source=source)
    if check is None:
        warning = (
            "plate rim not found (not enough of its outer edge in view): depth scale not checked against the "
            "plate diameter; keep the whole plate in the picture"
        )
        return DepthScale(relative_sd=params.default_relative_sd, warnings=(warning,))
    if abs(check.scale - 1.0) > params.max_correction:
        warning = (
            f"plate measures {check.measured_diameter_m * 1000:.0f} mm, not {diameter_mm:.0f} mm: "
            "scale not corrected (check the declared diameter)"
        )
        return DepthScale(relative_sd=params.default_relative_sd, warnings=(warning,))
    # The lip's height comes from the depth just inside the outline: an error dh there moves the
    # traced outline radially by dh / (camera height) of its radius, and the depth's own error
    # at the rim is about the plane's RMS residual.
    lip_sd = plane.rmse_m / plane.offset_m
    relative_sd = max(float(np.hypot(check.scale_sd, lip_sd)), params.relative_sd_floor)
    reference = {
        "scale_correction": round(check.scale, 4),
        "plate_measured_mm": round(check.measured_diameter_m * 1000.0, 1),
        "plate_outline": check.source,
    }
    return DepthScale(factor=check.scale, relative_sd=relative_sd, reference=reference)


def with_known_scale(check: DepthScale, prior_relative_sd: float) -> DepthScale:
    """A depth whose scale is known independently (a calibrated stereo pair: Z = f B / d, with f
    and B from the rig's calibration) combined with the plate check by inverse variance: the
    check moves the scale only as far as its own sd allows against the prior's. Without a check
    (no plate, or its rim not found) the scale is the prior's, with the prior's sd."""
    if not np.isfinite(prior_relative_sd):  # no prior: the check alone, as for depth from motion
        return check
    p2 = float(prior_relative_sd) ** 2
    if check.reference is None or "scale_correction" not in check.reference:
        return DepthScale(relative_sd=float(prior_relative_sd), reference=check.reference, warnings=check.warnings)
    c2 = float(check.relative_sd) ** 2
    w = p2 / (p2 + c2)
    factor = 1.0 + w * (check.factor - 1.0)
    reference = dict(check.reference, scale_correction=round(factor, 4), plate_scale_weight=round(w, 3))
    return DepthScale(
        factor=factor, relative_sd=float(np.sqrt(p2 * c2 / (p2 + c2))), reference=reference, warnings=check.warnings
    )
