"""Support stage: the plane the food stands on, fitted robustly to the depth around the items.

A plane is n . X + d = 0 in the camera frame with |n| = 1, oriented so that the camera is on
its positive side (d > 0): height(X) = n . X + d is then the height above the plane towards
the camera, in metres.

RANSAC (MSAC scoring) finds the plane that most support points agree with; when gravity is
known, candidates whose normal is far from "up" (-gravity) are rejected before scoring, so a
wall or the food cannot win. A least-squares refinement on the inliers (centred and scaled
before the SVD) follows, iterated with a threshold from the inliers' own spread. `local_plane`
fits the same model to the ring of support pixels around one item with the normal held near
the global one: a plate is a few millimetres to centimetres above the table, and only the
surface the item stands on is its reference.

`fit_support` is the stage: the support pixels (valid depth outside a gap around every item),
the global plane (on the plate when a plate mask is known), and the plate's own pixels, those
within three robust sds of the plane, found by 3-sigma clipping. The correlated part of phone
depth error is larger than the pixel-to-pixel (white) part that sets the RANSAC threshold, so
that threshold alone would cut the plate off where that error field is high.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from core.camera import Intrinsics
from core.errors import DegenerateGeometry
from core.robust import MAD_TO_SIGMA, mad_sigma, median
from server.pipeline.depth import ConditionedDepth

MIN_SUPPORT_POINTS = 30
# RANSAC candidates are scored on at most this many points (a random subset).
SCORE_POINTS = 1500
# Distinct candidates scored on all points, and of those the best refined before the final choice.
SHORTLIST = 20
REFINED_CANDIDATES = 3


@dataclass(frozen=True)
class Plane:
    """normal : (3,) unit vector, camera frame; offset_m : d > 0; rmse_m : inlier RMS residual."""

    normal: np.ndarray
    offset_m: float
    rmse_m: float
    n_inliers: int
    inlier_fraction: float

    def height(self, points_m: np.ndarray) -> np.ndarray:
        """(..., 3) camera-frame points (metres) -> (...) heights above the plane (metres)."""
        return np.asarray(points_m, dtype=np.float64) @ self.normal + self.offset_m

    def basis(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Origin (the foot of the camera centre on the plane) and two in-plane unit axes."""
        n = self.normal
        origin = -self.offset_m * n
        helper = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        e1 = helper - (helper @ n) * n
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(n, e1)
        return origin, e1, e2

    def intersect_rays(self, rays: np.ndarray, height_m: float = 0.0) -> np.ndarray:
        """(..., 3) rays from the camera centre -> (..., 3) points where they meet the plane
        lifted by height_m (NaN where a ray is parallel or points away)."""
        r = np.asarray(rays, dtype=np.float64)
        denom = r @ self.normal
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (height_m - self.offset_m) / denom
        t = np.where(t > 0, t, np.nan)
        return r * t[..., None]


def _plane_from_points(p: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares plane through (N, 3) points: the normal is the eigenvector of the smallest
    eigenvalue of their scatter matrix, computed after centring and scaling.

    The centring and scaling run column by column: numpy's reductions and broadcasts along the
    rows of an (N, 3) array loop over each row's three values, several times slower. They give
    the same bits: p.mean(axis=0) adds the rows in order, as a running sum does, and a row's sum
    of three squares is ((x + y) + z) (tests/pipeline/test_support.py checks both).
    """
    c = np.array([np.cumsum(p[:, j])[-1] for j in range(3)]) / len(p)
    q = np.empty_like(p)
    for j in range(3):
        np.subtract(p[:, j], c[j], out=q[:, j])
    sq = q * q
    scale = float(np.sqrt((sq[:, 0] + sq[:, 1] + sq[:, 2]).mean()))
    if not np.isfinite(scale) or scale <= 0:
        raise DegenerateGeometry(
            "the support points all coincide, so no plane can be fitted: "
            "make sure the plate or table is in view of the depth sensor"
        )
    q /= scale
    evals, evecs = np.linalg.eigh(q.T @ q)
    if evals[1] < 1e-6 * evals[2]:  # singular values s1 < 1e-3 s0
        raise DegenerateGeometry(
            "the support points lie on a line, so no plane can be fitted: "
            "capture more of the plate or table around the food"
        )
    n = evecs[:, 0]
    return n, float(-n @ c)


def _orient(n: np.ndarray, d: float) -> tuple[np.ndarray, float]:
    """Put the camera centre (origin) on the positive side."""
    return (n, d) if d > 0 else (-n, -d)


def _refine(
    p: np.ndarray, n: np.ndarray, d: float, threshold_m: float, rounds: dict | None = None
) -> tuple[np.ndarray, float, np.ndarray]:
    """Least squares on the inliers, iterated with a threshold from their own spread.

    rounds : the rounds done already on the same points p with the same threshold_m, by their
    inliers (a round's outcome depends on nothing else): the shortlisted candidates often settle
    on the same inliers, and the winner's final refinement retraces its own when p is the subset.
    """
    rounds = {} if rounds is None else rounds
    inl = np.abs(p @ n + d) < threshold_m
    for _ in range(4):
        if np.count_nonzero(inl) < MIN_SUPPORT_POINTS:
            break
        key = inl.tobytes()
        if key not in rounds:
            rounds[key] = _refine_round(p, inl, threshold_m)
        n, d, following = rounds[key]
        previous, inl = inl, following
        if np.array_equal(inl, previous):  # a fixed point: another round would fit the same plane
            break
    return n, float(d), inl


def _refine_round(p: np.ndarray, inl: np.ndarray, threshold_m: float) -> tuple[np.ndarray, float, np.ndarray]:
    """One round of _refine: the plane through the inliers and the points within three of their
    robust sds of it (the band clipped to 0.3 to 1 threshold_m)."""
    # np.compress selects the same rows as boolean indexing, several times faster.
    n, d = _orient(*_plane_from_points(np.compress(inl, p, axis=0)))
    dist = np.abs(p @ n + d)
    sigma = MAD_TO_SIGMA * median(np.compress(inl, dist))
    thr = float(min(max(3.0 * sigma, 0.3 * threshold_m), threshold_m))
    return n, d, dist < thr


def _candidates(
    p: np.ndarray, n: int, rng: np.random.Generator, up: np.ndarray | None, cos_max: float
) -> tuple[np.ndarray, np.ndarray]:
    """Planes through n random triples of points, oriented with the camera on the positive side,
    kept where their normal is within the allowed angle of `up`: (normals (k, 3), offsets (k,))."""
    idx = rng.integers(0, len(p), size=(n, 3))
    a, b, c = p.take(idx.T, axis=0)
    u, v = b - a, c - a
    # np.cross(u, v) and np.linalg.norm(axis=1) written out: the same products and sums (a row's
    # three squares add as ((x + y) + z)), without the overhead of their general cases.
    normals = np.empty_like(u)
    normals[:, 0] = u[:, 1] * v[:, 2] - u[:, 2] * v[:, 1]
    normals[:, 1] = u[:, 2] * v[:, 0] - u[:, 0] * v[:, 2]
    normals[:, 2] = u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0]
    sq = normals * normals
    norms = np.sqrt(sq[:, 0] + sq[:, 1] + sq[:, 2])
    ok = norms > 1e-12
    normals = normals[ok] / norms[ok, None]
    offsets = -np.einsum("ij,ij->i", normals, a[ok])
    flip = offsets < 0
    np.negative(normals, out=normals, where=flip[:, None])
    np.negative(offsets, out=offsets, where=flip)
    if up is not None:
        agree = normals @ up >= cos_max
        normals, offsets = normals[agree], offsets[agree]
    return normals, offsets


def _distinct(normals: np.ndarray, offsets: np.ndarray, order: np.ndarray, threshold_m: float, k: int) -> np.ndarray:
    """The first k candidates in `order` that are not near-copies of a better one (the same cell
    of normals about 3 degrees wide and offsets a threshold wide): the best few distinct surfaces."""
    cells = np.column_stack(
        [np.rint(normals[order, :2] / 0.05), np.rint(offsets[order] / max(threshold_m, 1e-6))]
    ).astype(np.int64)
    # One integer per cell (unit normals span at most 41 cells a component): a 1-D unique,
    # much cheaper than a row-wise one, with the same first occurrences.
    cells -= cells.min(axis=0)
    span = cells.max(axis=0) + 1
    key = (cells[:, 0] * span[1] + cells[:, 1]) * span[2] + cells[:, 2]
    _, first = np.unique(key, return_index=True)
    return order[np.sort(first)[:k]]


def _msac_costs(resid_m: np.ndarray, threshold_m: float, dtype: type | None = None) -> np.ndarray:
    """MSAC costs (summed over axis 0) of (N, ...) residuals, which are overwritten: the
    temporaries of a matrix of candidates' residuals cost more than the arithmetic."""
    np.abs(resid_m, out=resid_m)
    return np.minimum(resid_m, threshold_m, out=resid_m).sum(axis=0, dtype=dtype)


def fit_plane(
    points_m: np.ndarray,
    *,
    gravity: tuple[float, float, float] | np.ndarray | None = None,
    threshold_m: float = 0.004,
    rng: np.random.Generator | None = None,
    iterations: int = 300,
    max_iterations: int = 3000,
    rival_share: float = 0.75,
    max_angle_deg: float = 25.0,
    prior_normal: np.ndarray | None = None,
) -> Plane:
    """Robust plane through support points.

    points_m : (N, 3) float, camera frame, metres
    gravity : (3,) camera-frame gravity (any scale) or None; the plane normal must lie within
        max_angle_deg of -gravity (or of prior_normal, if given, which takes precedence)
    threshold_m : RANSAC inlier distance, metres (about 3 x the depth noise sigma)
    iterations, max_iterations : candidates drawn at first, and at most: more are drawn until any
        surface with rival_share of the best one's inliers (one that could still beat it: a
        table beside a bowl's wall) would have been drawn with 99 % confidence
    Raises DegenerateGeometry when there are too few points or no plane fits.
    """
    p = np.asarray(points_m, dtype=np.float64).reshape(-1, 3)
    finite = np.isfinite(p)  # by column: np.all(axis=1) would loop over each row's three values
    p = np.compress(finite[:, 0] & finite[:, 1] & finite[:, 2], p, axis=0)
    if len(p) < MIN_SUPPORT_POINTS:
        raise DegenerateGeometry(
            f"only {len(p)} depth pixels show the support surface (need {MIN_SUPPORT_POINTS}): "
            "keep more of the plate or table around the food in view"
        )
    rng = rng if rng is not None else np.random.default_rng(0)
    up = None
    if prior_normal is not None:
        up = np.asarray(prior_normal, dtype=np.float64)
    elif gravity is not None:
        g = np.asarray(gravity, dtype=np.float64)
        if np.linalg.norm(g) > 0:
            up = -g
    if up is not None:
        up = up / np.linalg.norm(up)
    cos_max = np.cos(np.radians(max_angle_deg))

    # MSAC: inliers pay their residual, outliers the threshold. Candidates are scored on a fixed
    # random subset of the points.
    sub = p if len(p) <= SCORE_POINTS else p.take(rng.choice(len(p), SCORE_POINTS, replace=False), axis=0)
    sub32, thr32 = sub.astype(np.float32), np.float32(threshold_m)
    normals, offsets = np.zeros((0, 3)), np.zeros(0)
    cost = np.zeros(0)
    drawn, wanted = 0, iterations
    while drawn < wanted:
        n_new, o_new = _candidates(p, wanted - drawn, rng, up, cos_max)
        drawn = wanted
        # Scored in single precision: residuals of millimetres at a metre are far above its error.
        r = sub32 @ n_new.T.astype(np.float32)
        r += o_new.astype(np.float32)
        normals, offsets = np.vstack([normals, n_new]), np.concatenate([offsets, o_new])
        cost = np.concatenate([cost, _msac_costs(r, thr32, dtype=np.float64)])
        if len(cost):
            best = int(np.argmin(cost))
            share = rival_share * float(np.mean(np.abs(sub @ normals[best] + offsets[best]) < threshold_m))
            # Draws for a 99 % chance of one all-inlier triple at that share.
            need = np.log(0.01) / np.log(max(1.0 - share**3, 1e-12))
            wanted = int(min(max(wanted, np.ceil(need)), max_iterations))
    if len(normals) == 0:
        if up is None:
            raise DegenerateGeometry(
                "the support points do not span a plane (they lie on a line): "
                "keep more of the plate or table around the food in view"
            )
        raise DegenerateGeometry(
            "no support plane agrees with gravity: hold the phone so that the plate or table is below "
            "the camera and in view"
        )
    # The subset cannot tell two surfaces of nearly equal support apart (a table beside a bowl's
    # wall): the best distinct candidates on it are scored again on all points.
    shortlist = _distinct(normals, offsets, np.argsort(cost), threshold_m, SHORTLIST)
    r = p @ normals[shortlist].T
    r += offsets[shortlist]
    full = _msac_costs(r, threshold_m)
    # Locally optimised RANSAC: the best few are each refined by least squares on their inliers
    # (one candidate's refinement may settle on either of two nearby surfaces), the refined plane
    # of lowest cost wins, and it is refined once more on all points.
    best_cost, best_plane, sub_rounds = np.inf, None, {}
    for j in shortlist[np.argsort(full)[:REFINED_CANDIDATES]]:
        n, d, _ = _refine(sub, normals[j], float(offsets[j]), threshold_m, sub_rounds)
        refined_cost = float(_msac_costs(p @ n + d, threshold_m))
        if refined_cost < best_cost:
            best_cost, best_plane = refined_cost, (n, d)
    n, d, inl = _refine(p, *best_plane, threshold_m, sub_rounds if sub is p else None)
    n_inliers = np.count_nonzero(inl)
    if n_inliers < MIN_SUPPORT_POINTS:
        raise DegenerateGeometry(
            f"only {n_inliers} support pixels agree on one plane: the surface around the food must be flat and in view"
        )
    r = np.compress(inl, p, axis=0) @ n + d
    return Plane(
        normal=n,
        offset_m=float(d),
        rmse_m=float(np.sqrt(np.mean(r**2))),
        n_inliers=n_inliers,
        inlier_fraction=float(inl.mean()),
    )


def local_plane(
    points_m: np.ndarray,
    global_plane: Plane,
    *,
    threshold_m: float,
    max_angle_deg: float = 8.0,
    rng: np.random.Generator | None = None,
) -> Plane | None:
    """Plane of the support ring around one item, normal near the global plane's.

    points_m : (N, 3) camera-frame support points near the item, metres.
    Returns None when the ring is too small to say anything (use the global plane).
    """
    p = np.asarray(points_m, dtype=np.float64).reshape(-1, 3)
    if len(p) < MIN_SUPPORT_POINTS:
        return None
    try:
        return fit_plane(
            p,
            threshold_m=threshold_m,
            rng=rng,
            iterations=300,
            max_angle_deg=max_angle_deg,
            prior_normal=global_plane.normal,
        )
    except DegenerateGeometry:
        return None


def plane_coords(plane: Plane, X: np.ndarray) -> np.ndarray:
    """(..., 3) camera-frame points -> (..., 2) coordinates along the plane's in-plane axes."""
    origin, e1, e2 = plane.basis()
    q = np.asarray(X, dtype=np.float64) - origin
    return np.stack([q @ e1, q @ e2], axis=-1)


@dataclass(frozen=True)
class SupportParams:
    """gap_px : support starts this many depth pixels outside the items' footprints (beyond the
        ring their smoothed edges reach);
    inlier_sigmas : RANSAC inlier distance in white-noise sds, floored at
        step_floor x the depth's quantisation step (and min_threshold_m for continuous depth);
    max_tilt_deg : the plane's normal within this angle of -gravity;
    ransac_iterations : candidate planes tried;
    min_plate_pixels : a plate mask is used for the fit when it holds this many support pixels;
    seed : the RANSAC generator's seed (the fit is deterministic per capture)."""

    gap_px: int = 2
    inlier_sigmas: float = 3.0
    step_floor: float = 2.0
    min_threshold_m: float = 0.001
    max_tilt_deg: float = 25.0
    ransac_iterations: int = 300
    min_plate_pixels: int = 200
    seed: int = 0


@dataclass(frozen=True)
class Support:
    """The support surface of one capture.

    plane : the global support plane
    rays : (h, w, 3) camera rays (z = 1) of the depth pixels
    points_m, points_smooth_m : (h, w, 3) camera-frame points of the conditioned and of the
        smoothed depth (metres; z = 0 where missing)
    mask : (h, w) bool, valid support pixels (outside every item's gap)
    threshold_m : the RANSAC inlier distance
    plate_band_m : the plate's pixels lie within this of the plane (3 robust sds)
    plate : (h, w) bool, support pixels within plate_band_m of the plane
    plate_resid_m : (h, w) heights of the plate pixels above the plane, 0 elsewhere
    """

    plane: Plane
    rays: np.ndarray
    points_m: np.ndarray
    points_smooth_m: np.ndarray
    mask: np.ndarray
    threshold_m: float
    plate_band_m: float
    plate: np.ndarray
    plate_resid_m: np.ndarray


def clipped_sd(resid_m: np.ndarray, start_m: float, rounds: int = 6) -> float:
    """Robust sd (metres) of the plate's residuals about its plane, by 3-sigma clipping.

    resid_m : (n,) residuals of the support pixels, which hold the table and the plate's rim
    as well as its floor; start_m : the first band. Each round takes the MAD-based sd of the
    residuals inside the band and widens (or narrows) the band to three of them, so the
    estimate converges on the floor's spread however far the table lies from it.
    """
    r = np.asarray(resid_m, dtype=np.float64)
    band, sd = start_m, 0.0
    for _ in range(rounds):
        inside = r[np.abs(r) < band]
        if len(inside) < 50:
            break
        sd = mad_sigma(inside)
        band, previous = max(3.0 * sd, start_m), band
        if band == previous:  # a fixed point: every further round would repeat this one
            break
    return sd


def _points(rays: np.ndarray, depth_m: np.ndarray) -> np.ndarray:
    """rays * depth_m[..., None] ((h, w, 3) rays, (h, w) metres), one coordinate at a time: the
    broadcast product loops over each pixel's three values."""
    points = np.empty_like(rays, dtype=np.result_type(rays, depth_m))
    for j in range(3):
        np.multiply(rays[..., j], depth_m, out=points[..., j])
    return points


def dilate_px(mask: np.ndarray, px: int) -> np.ndarray:
    """(h, w) bool mask grown by px 4-connected steps (the outside counting as False); the
    mask itself for px <= 0. The pixels of ndimage.binary_dilation(mask, iterations=px) for
    px >= 1, by OpenCV, which is many times faster; SciPy would read px = 0 as "until nothing
    changes", which for a gap of 0 would leave no support at all."""
    if px <= 0:
        return mask.copy()
    cross = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))
    return cv2.dilate(mask.astype(np.uint8), cross, iterations=px).astype(bool)


def fit_support(
    cond: ConditionedDepth,
    depth: Intrinsics,
    covered: np.ndarray,
    *,
    gravity: tuple[float, float, float] | None,
    step_m: float,
    plate_fractions: np.ndarray | None = None,
    params: SupportParams = SupportParams(),
    fitted: Support | None = None,
) -> Support:
    """The support stage.

    cond : the conditioned depth; depth : its intrinsics; covered : (h, w) bool, the depth
    pixels food may touch (the support starts gap_px beyond them); plate_fractions : (h, w) area fractions of the plate (or bowl) masks found, or
    None; fitted : the support fitted already on the same depth (on support that kept further
    off the food): its plane and points are kept, and only the masks and residuals are computed
    for `covered`.
    Raises DegenerateGeometry when no plane fits.
    """
    if fitted is None:
        rays = depth.rays()
        points, points_s = _points(rays, cond.depth_m), _points(rays, cond.smooth_m)
    else:
        rays, points, points_s = fitted.rays, fitted.points_m, fitted.points_smooth_m
    gap = dilate_px(covered, params.gap_px)
    support = cond.valid & ~gap
    fit_on = support
    if plate_fractions is not None:
        on_plate = support & (plate_fractions > 0.5)
        if on_plate.sum() >= params.min_plate_pixels:
            fit_on = on_plate
    floor = max(params.step_floor * step_m, params.min_threshold_m)
    thr = max(params.inlier_sigmas * cond.noise_sigma_m, floor)
    if fitted is not None:
        plane = fitted.plane
    else:
        plane = fit_plane(
            np.compress(fit_on.ravel(), points_s.reshape(-1, 3), axis=0),  # points_s[fit_on], faster
            gravity=gravity,
            threshold_m=thr,
            rng=np.random.default_rng(params.seed),
            iterations=params.ransac_iterations,
            max_angle_deg=params.max_tilt_deg,
        )
    resid = plane.height(points)
    fin = support & np.isfinite(resid)
    # The plate's spread is learned where the plane was fitted (the plate, when its mask is
    # known): the table beside a raised plate is a second surface the clipping could swallow.
    band = max(thr, 3.0 * clipped_sd(resid[fin & fit_on], thr))
    plate = fin & (np.abs(resid) < band)
    return Support(
        plane=plane,
        rays=rays,
        points_m=points,
        points_smooth_m=points_s,
        mask=support,
        threshold_m=thr,
        plate_band_m=band,
        plate=plate,
        plate_resid_m=np.where(plate, resid, 0.0),
    )
