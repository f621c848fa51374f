"""The bowl's rim in the rgb image, near where a rough pose predicts it.

Seen from above, a bowl's lip is a band between two concentric circles in the rim's plane:
its inner edge (the template's rim, radius R) and its outer edge (R + the wall's thickness,
which the template does not know). Both are image edges: lip against the interior wall, lip
against the table or the bowl's outside. Along normals of the predicted rim ellipse, the
colour gradient is sampled; the pair of circles (inner radius R, outer R + w) whose projected
ellipses collect most gradient is found by a search over a radial offset and w, then each
normal's gradient peaks nearest to the two ellipses become the edge points, to which the
caller fits the pose.

    rim_edge_points(rgb, K, pose, R) -> RimEdges (inner and outer edge points, lip width w)
    level_edge_points(...)            the food's edge against the wall: a level circle
    level_curve_edge_points(...)      the same for a tilted bowl: where a level plane meets the wall
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from core.camera import Intrinsics
from server.pipeline.bowl_pose import BowlPose, conic_of_points, sampson_px

_SEARCH_PX = 14.0  # how far inside the predicted inner rim (along its normals) edges are looked for
_LIP_MM = (2.0, 12.0)  # the lip's width: a bowl's wall is a few millimetres thick
_STEP_PX = 0.25
_HINT_TOL_MM = 3.5  # how far the lip's outer edge may be from the outline's hint


@dataclass(frozen=True)
class RimEdges:
    """inner_px, outer_px : (n, 2) rgb pixels on the lip's inner and outer edge;
    lip_mm : the lip's width found; contrast : mean gradient on the inner edge / the image's median."""

    inner_px: np.ndarray
    outer_px: np.ndarray
    lip_mm: float
    contrast: float


def _mask_edges(mask: np.ndarray) -> np.ndarray:
    """(H, W) float32 edge strength of a mask's boundary, peaking on it (between its pixels)."""
    m = np.asarray(mask, dtype=np.float32)
    f = cv2.GaussianBlur(m, (0, 0), 1.0)
    gx = cv2.Sobel(f, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(f, cv2.CV_32F, 0, 1, ksize=3)
    return np.sqrt(gx * gx + gy * gy)


def _gradient(rgb: np.ndarray) -> np.ndarray:
    """(H, W) float32 colour gradient magnitude of a lightly smoothed image."""
    f = cv2.GaussianBlur(rgb.astype(np.float32), (0, 0), 0.8)
    gx = cv2.Sobel(f, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(f, cv2.CV_32F, 0, 1, ksize=3)
    return np.sqrt(np.sum(gx * gx + gy * gy, axis=2))


def _circle_px(K: Intrinsics, centre: np.ndarray, axis: np.ndarray, radius: np.ndarray, angles: np.ndarray):
    """Pixels of the circle points at the given azimuths, for each radius: (len(radius), n, 2)."""
    z = axis / np.linalg.norm(axis)
    ref = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(ref, z)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(z, e1)
    d = np.cos(angles)[:, None] * e1 + np.sin(angles)[:, None] * e2
    P = centre[None, None, :] + np.asarray(radius)[:, None, None] * d[None]
    u, v = K.project(P)
    return np.stack([u, v], axis=-1)


def rim_edge_points(
    rgb: np.ndarray,
    K: Intrinsics,
    pose: BowlPose,
    rim_radius_mm: float,
    depth_mm: float,
    outer_radius_mm: float | None = None,
    n_normals: int = 360,
) -> RimEdges | None:
    """Edge points of the lip's inner and outer edges near the rim predicted by ``pose``.

    rgb : (H, W, 3) uint8; K : its intrinsics; pose : the bowl's rough pose (camera frame, mm)
    outer_radius_mm : the bowl's outside radius at the rim if known roughly (the depth map's
        outline, within a few mm): the outer edge is then looked for only near it, so that the
        edge of a high liquid and the rim's inner edge are not taken for the lip
    Returns None when the rim is not in the image or shows no edges.
    """
    H_img, W_img = rgb.shape[:2]
    grad = _gradient(rgb)
    centre = pose.circle_centre(depth_mm)
    ang = np.linspace(0, 2 * np.pi, n_normals, endpoint=False)
    # image normals of the predicted inner rim: from the projections of two slightly different radii
    p0 = _circle_px(K, centre, pose.axis, np.array([rim_radius_mm]), ang)[0]
    p1 = _circle_px(K, centre, pose.axis, np.array([rim_radius_mm + 1.0]), ang)[0]
    px_per_mm = np.linalg.norm(p1 - p0, axis=1)
    normal = (p1 - p0) / np.maximum(px_per_mm[:, None], 1e-9)
    offs = np.arange(-_SEARCH_PX, _SEARCH_PX + _LIP_MM[1] * float(np.max(px_per_mm)) + 1e-9, _STEP_PX)
    samples = p0[:, None, :] + offs[None, :, None] * normal[:, None, :]
    inside = (
        (samples[..., 0] >= 1)
        & (samples[..., 0] <= W_img - 2)
        & (samples[..., 1] >= 1)
        & (samples[..., 1] <= H_img - 2)
    ).all(axis=1)
    if inside.sum() < n_normals // 4:
        return None
    samples, normal, px_per_mm, p0 = samples[inside], normal[inside], px_per_mm[inside], p0[inside]
    prof = cv2.remap(
        grad, samples[..., 0].astype(np.float32), samples[..., 1].astype(np.float32), cv2.INTER_LINEAR
    )  # (n, len(offs)) gradient along each normal
    # the pair of edges (inner at offset d, outer at d + w * px_per_mm) that collects most gradient
    best, best_dw = -np.inf, (0.0, 5.0)
    hint_px = 0.0 if outer_radius_mm is None else float(np.median((outer_radius_mm - rim_radius_mm) * px_per_mm))
    idx = np.arange(len(prof))
    for w in np.arange(_LIP_MM[0], _LIP_MM[1] + 1e-9, 0.5):
        for d in np.arange(-10.0, 10.01, 0.5):
            i_in = np.clip(np.rint((d - offs[0]) / _STEP_PX).astype(int), 0, len(offs) - 1)
            o_px = d + w * px_per_mm
            if outer_radius_mm is not None and abs(np.median(o_px) - hint_px) > _HINT_TOL_MM * np.median(px_per_mm):
                continue
            i_out = np.clip(np.rint((o_px - offs[0]) / _STEP_PX).astype(int), 0, len(offs) - 1)
            score = np.median(prof[idx, i_in]) + np.median(prof[idx, i_out])
            if score > best:
                best, best_dw = score, (d, w)
    d, w = best_dw
    inner = _peaks(prof, offs, p0, normal, np.full(len(prof), d), 2.0)
    outer = _peaks(prof, offs, p0, normal, d + w * px_per_mm, 2.0)
    # the predicted ellipse is only roughly the rim's: fit the inner edge's own ellipse to
    # its points (rejecting strays), then look again along that ellipse's normals, closer
    for window in (1.5, 1.0):
        C = _robust_conic(inner)
        if C is None:
            return None
        inner = _peaks_on_conic(grad, C, window, n_normals)
    C = _robust_conic(inner)
    if C is None:
        return None
    keep = np.abs(sampson_px(C, inner)) < 1.5
    inner = inner[keep]
    med = float(np.median(grad)) + 1e-6
    i_in = np.clip(np.rint((d - offs[0]) / _STEP_PX).astype(int), 0, len(offs) - 1)
    contrast = float(np.mean(prof[:, i_in]) / med)
    return RimEdges(inner.reshape(-1, 2), outer.reshape(-1, 2), float(w), contrast)


def _subpixel(row: np.ndarray, offs: np.ndarray, sel: np.ndarray) -> float | None:
    """Offset of the strongest local maximum of ``row`` within ``sel``, refined by a parabola."""
    if sel.sum() < 3:
        return None
    j = np.nonzero(sel)[0][np.argmax(row[sel])]
    if j == 0 or j == len(offs) - 1 or not (row[j] >= row[j - 1] and row[j] >= row[j + 1]):
        return None
    a, b, c = row[j - 1], row[j], row[j + 1]
    den = a - 2 * b + c
    frac = 0.5 * (a - c) / den if abs(den) > 1e-9 else 0.0
    return float(offs[j] + np.clip(frac, -0.5, 0.5) * (offs[1] - offs[0]))


def _peaks(prof, offs, p0, normal, target, window) -> np.ndarray:
    """For each normal i, the gradient peak within ``window`` px of target[i] (as image points)."""
    out = []
    for i in range(len(prof)):
        o = _subpixel(prof[i], offs, np.abs(offs - target[i]) <= window)
        if o is not None:
            out.append(p0[i] + o * normal[i])
    return np.array(out).reshape(-1, 2)


def _robust_conic(points: np.ndarray) -> np.ndarray | None:
    """Ellipse through points, refitted three times without those beyond 3 robust sd."""
    pts = points
    for _ in range(3):
        if len(pts) < 20:
            return None
        try:
            C = conic_of_points(pts)
        except Exception:
            return None
        e = sampson_px(C, pts)
        tol = max(3.0 * 1.4826 * np.median(np.abs(e - np.median(e))), 0.75)
        pts = pts[np.abs(e) < tol]
    return C


def _peaks_on_conic(grad: np.ndarray, C: np.ndarray, window: float, n: int) -> np.ndarray:
    """Gradient peaks within ``window`` px of the ellipse C, along its normals."""
    A = C[:2, :2]
    ctr = -np.linalg.solve(A, C[:2, 2])
    k = ctr @ A @ ctr + 2 * C[:2, 2] @ ctr + C[2, 2]
    lam, V = np.linalg.eigh(A / -k)
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    pts = ctr + (np.cos(t)[:, None] / np.sqrt(lam[0])) * V[:, 0] + (np.sin(t)[:, None] / np.sqrt(lam[1])) * V[:, 1]
    g = pts @ A + C[:2, 2]
    nrm = g / np.linalg.norm(g, axis=1, keepdims=True)
    offs = np.arange(-window - 1.0, window + 1.0 + 1e-9, _STEP_PX)
    S = pts[:, None, :] + offs[None, :, None] * nrm[:, None, :]
    H, W = grad.shape
    ok = ((S[..., 0] >= 1) & (S[..., 0] <= W - 2) & (S[..., 1] >= 1) & (S[..., 1] <= H - 2)).all(axis=1)
    prof = cv2.remap(grad, S[ok][..., 0].astype(np.float32), S[ok][..., 1].astype(np.float32), cv2.INTER_LINEAR)
    return _peaks(prof, offs, pts[ok], nrm[ok], np.zeros(int(ok.sum())), window)


def visible_circle_points(K: Intrinsics, pose: BowlPose, template, height_mm: float, n: int = 360):
    """Azimuths, pixels and image normals of the level circle at ``height_mm`` where the camera
    sees it: its points whose line of sight meets no wall of the template first."""
    r = float(template.radius_mm_at(height_mm))
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
    centre = pose.circle_centre(height_mm)
    p0 = _circle_px(K, centre, pose.axis, np.array([r]), ang)[0]
    p1 = _circle_px(K, centre, pose.axis, np.array([r + 0.5]), ang)[0]
    nrm = p1 - p0
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-9)
    cam_b = pose.to_bowl(np.zeros((1, 3)))[0]  # the camera centre in the bowl frame
    pts_b = np.column_stack([r * np.cos(ang), r * np.sin(ang), np.full(n, height_mm)])
    # rays from the camera towards each point, with the point slightly inside (towards the axis)
    target = pts_b * np.array([0.98, 0.98, 1.0])
    d = target - cam_b
    t = template.intersect_rays(np.broadcast_to(cam_b, d.shape), d, n_steps=48)
    hit_z = cam_b[2] + t * d[:, 2]
    seen = np.isfinite(t) & (hit_z <= height_mm + 0.3)  # the ray reaches the level before any wall
    return ang[seen], p0[seen], nrm[seen]


def level_edge_points(
    rgb: np.ndarray,
    K: Intrinsics,
    pose: BowlPose,
    template,
    level_mm: float,
    window_mm: float = 4.0,
    rim_conic: np.ndarray | None = None,
    food_mask: np.ndarray | None = None,
) -> tuple[np.ndarray, float] | None:
    """Points on the edge where the food meets the wall, near the level ``level_mm`` (+- window).

    The level's circle (the template's radius at that height, on the bowl's axis) is projected
    for heights across the window; the one along which the image's gradient is strongest, on the
    part of the circle the camera sees, is taken, and its gradient peaks become the points.
    Points within 1.5 px of the rim's ellipse (where the rim hides the level) are dropped.
    food_mask : (H, W) bool, the food's pixels: when given, its boundary is the edge looked for
        (the food's own texture and a heap's outline inside the bowl then compete no more)
    Returns (points (n, 2), the level of the best circle) or None.
    """
    grad = _gradient(rgb) if food_mask is None else _mask_edges(food_mask)
    H_img, W_img = grad.shape
    best, best_h = -np.inf, None
    lo, hi = max(level_mm - window_mm, 0.5), min(level_mm + window_mm, template.depth_mm - 0.5)
    coarse = np.arange(lo, hi + 1e-9, 0.5)
    for h in coarse:
        _, p, _ = visible_circle_points(K, pose, template, float(h), 120)
        ok = (p[:, 0] >= 1) & (p[:, 0] <= W_img - 2) & (p[:, 1] >= 1) & (p[:, 1] <= H_img - 2)
        if rim_conic is not None and ok.any():
            ok &= np.abs(sampson_px(rim_conic, p)) > 1.5
        if ok.sum() < 30:
            continue
        g = cv2.remap(grad, p[ok, 0:1].astype(np.float32), p[ok, 1:2].astype(np.float32), cv2.INTER_LINEAR).ravel()
        score = float(np.median(g))
        if score > best:
            best, best_h = score, float(h)
    if best_h is None:
        return None
    for h in np.arange(best_h - 0.4, best_h + 0.41, 0.1):  # finer around the best
        _, p, _ = visible_circle_points(K, pose, template, float(h), 240)
        ok = (p[:, 0] >= 1) & (p[:, 0] <= W_img - 2) & (p[:, 1] >= 1) & (p[:, 1] <= H_img - 2)
        if rim_conic is not None and ok.any():
            ok &= np.abs(sampson_px(rim_conic, p)) > 1.5
        if ok.sum() < 30:
            continue
        g = cv2.remap(grad, p[ok, 0:1].astype(np.float32), p[ok, 1:2].astype(np.float32), cv2.INTER_LINEAR).ravel()
        if float(np.median(g)) > best:
            best, best_h = float(np.median(g)), float(h)
    _, p, nrm = visible_circle_points(K, pose, template, best_h, 360)
    offs = np.arange(-3.0, 3.0 + 1e-9, _STEP_PX)
    S = p[:, None, :] + offs[None, :, None] * nrm[:, None, :]
    ok = ((S[..., 0] >= 1) & (S[..., 0] <= W_img - 2) & (S[..., 1] >= 1) & (S[..., 1] <= H_img - 2)).all(axis=1)
    if ok.sum() < 30:
        return None
    prof = cv2.remap(grad, S[ok][..., 0].astype(np.float32), S[ok][..., 1].astype(np.float32), cv2.INTER_LINEAR)
    pts = _peaks(prof, offs, p[ok], nrm[ok], np.zeros(int(ok.sum())), 1.5)
    if rim_conic is not None and len(pts):
        pts = pts[np.abs(sampson_px(rim_conic, pts)) > 1.5]
    if len(pts) < 20:
        return None
    return pts, best_h


def visible_curve_points(K: Intrinsics, pose: BowlPose, template, pts_b: np.ndarray):
    """Pixels and image normals of the points ``pts_b`` ((n, 3) bowl frame, mm, on the interior
    surface) the camera sees: those whose line of sight meets no wall of the template first.
    The normals are the images of the points' outward radial direction."""
    rad = pts_b[:, :2] / np.maximum(np.linalg.norm(pts_b[:, :2], axis=1, keepdims=True), 1e-9)
    out = pts_b + 0.5 * np.column_stack([rad, np.zeros(len(pts_b))])
    u0, v0 = K.project(pose.to_camera(pts_b))
    u1, v1 = K.project(pose.to_camera(out))
    p0 = np.column_stack([u0, v0])
    nrm = np.column_stack([u1, v1]) - p0
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-9)
    cam_b = pose.to_bowl(np.zeros((1, 3)))[0]
    target = pts_b * np.array([0.98, 0.98, 1.0])  # slightly inside, towards the axis
    d = target - cam_b
    t = template.intersect_rays(np.broadcast_to(cam_b, d.shape), d, n_steps=48)
    hit_z = cam_b[2] + t * d[:, 2]
    seen = np.isfinite(t) & (hit_z <= pts_b[:, 2] + 0.3)
    return p0[seen], nrm[seen]


def level_curve_edge_points(
    rgb: np.ndarray,
    K: Intrinsics,
    pose: BowlPose,
    template,
    normal_b: np.ndarray,
    offset_mm: float,
    window_mm: float = 4.0,
    rim_conic: np.ndarray | None = None,
    food_mask: np.ndarray | None = None,
) -> tuple[np.ndarray, float] | None:
    """Points on the edge where a liquid meets the wall of a tilted bowl: the curve where the
    level plane ``normal_b . p = offset`` (bowl frame) meets the template's surface, for offsets
    across +- window_mm; the one along which the gradient (or the food mask's boundary) is
    strongest on its visible part is taken, and its gradient peaks become the points, as in
    level_edge_points. Returns (points (n, 2), the best offset) or None."""
    grad = _gradient(rgb) if food_mask is None else _mask_edges(food_mask)
    H_img, W_img = grad.shape

    def visible(c: float, n: int):
        p, nrm = visible_curve_points(K, pose, template, template.level_curve_mm(normal_b, c, n))
        ok = (p[:, 0] >= 4) & (p[:, 0] <= W_img - 5) & (p[:, 1] >= 4) & (p[:, 1] <= H_img - 5)
        if rim_conic is not None and ok.any():
            ok &= np.abs(sampson_px(rim_conic, p)) > 1.5
        return p[ok], nrm[ok]

    def score(c: float) -> float:
        p, _ = visible(c, 120)
        if len(p) < 30:
            return -np.inf
        g = cv2.remap(grad, p[:, 0:1].astype(np.float32), p[:, 1:2].astype(np.float32), cv2.INTER_LINEAR)
        return float(np.median(g))

    top = template.depth_mm * normal_b[2] / np.linalg.norm(normal_b)
    coarse = np.arange(max(offset_mm - window_mm, 0.5), min(offset_mm + window_mm, top) + 1e-9, 0.5)
    if len(coarse) == 0:
        return None
    scores = [score(float(c)) for c in coarse]
    best_c = float(coarse[int(np.argmax(scores))])
    if not np.isfinite(max(scores)):
        return None
    fine = np.arange(best_c - 0.4, best_c + 0.41, 0.1)
    best_c = float(fine[int(np.argmax([score(float(c)) for c in fine]))])
    p, nrm = visible(best_c, 360)
    if len(p) < 30:
        return None
    offs = np.arange(-3.0, 3.0 + 1e-9, _STEP_PX)
    S = p[:, None, :] + offs[None, :, None] * nrm[:, None, :]
    prof = cv2.remap(grad, S[..., 0].astype(np.float32), S[..., 1].astype(np.float32), cv2.INTER_LINEAR)
    pts = _peaks(prof, offs, p, nrm, np.zeros(len(p)), 1.5)
    if rim_conic is not None and len(pts):
        pts = pts[np.abs(sampson_px(rim_conic, pts)) > 1.5]
    if len(pts) < 20:
        return None
    return pts, best_c
