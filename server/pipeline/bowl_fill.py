"""How much food is in a registered bowl: fill level and volume of one capture against the
bowl's template (server.pipeline.bowl_template).

Three ways, by what the capture carries (``measure_fill`` picks the best one available):

- ``fill_from_depth``: RGB-D. The bowl is found in the depth map and the template posed on it
  (server.pipeline.bowl_depth: the rim circle of the template's diameter and the exposed wall,
  with the depth map's own scale error), then the food's top surface is read off the depth.
  A liquid takes a flat level, fitted together with the wall it meets (the surface is
  max(level, wall)), and its volume is the template's up to that level. A heaped solid's
  volume is the integral, over the disc inside the circle where it meets the wall, of its
  observed top surface above the template's interior: the level volume plus the dome, food
  heaped above the rim included.
- ``fill_from_clicks``: RGB only, with points clicked on the rim's inner edge and on the line
  where the food meets the wall (API.md ``bowl_observation``). The rim is a circle of the
  template's diameter: its ellipse gives the bowl's pose (server.pipeline.bowl_pose), the
  level is the coaxial circle of the template's radius at that height that the level points
  lie on, both refined together by least squares on the points' distances to the projected
  circles; then, with the rgb image, the same circles are found in the image's edges near
  where the clicks put them and the fit is repeated on those. Without depth a heap's dome is
  not seen: its volume is the level's, with a warning.
- ``fill_from_area_ratio``: the paper's Food Area Ratio (Jia et al., section 2.3) when only
  a food mask and the rim are known: the share of the rim's image the food covers, read
  against the same ratio computed for virtual liquids at equal volume steps in the posed
  template, through the paper's regression line.

Inputs and outputs are frozen dataclasses; nothing here does I/O.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import cv2
import numpy as np
from scipy.optimize import least_squares

from core.camera import Intrinsics
from core.errors import DegenerateGeometry, InvalidInput
from server.pipeline.bowl_pose import (
    BowlPose,
    circle_polygon,
    circle_poses,
    conic_of_points,
    projected_conic,
    sampson_px,
)
from server.pipeline.bowl_template import BowlTemplate

FoodKind = Literal["liquid", "solid"]
MIN_CLICKS = 5
# A bowl on a table stands along the table's normal: a table a person eats from is level to
# about half a degree (a larger slope shows as a liquid running off), and a phone's
# accelerometer at rest gives gravity to about 0.2 degrees (0.03 m/s^2 of 9.81): the prior on
# the axis of a bowl on a table.
_GRAVITY_SD_RAD = np.radians(float(np.hypot(0.5, 0.2)))
# A held bowl's axis is free; the clicks choose it over the table's when the better fit its
# two extra degrees of freedom buy is beyond chance: chi-square, 2 dof, p = 0.001.
_HELD_CHI2 = 13.8
_CURVE_AZIMUTHS = 180  # samples of the level curve of a tilted bowl (2 degrees apart)
_EDGE_CORR_PTS = 10.0  # edge points along an ellipse that share one sub-pixel bias


@dataclass(frozen=True)
class FillInputs:
    """One capture of a registered bowl, as the pipeline has it.

    template : the bowl's interior (BowlTemplate of its registry profile)
    rgb_intrinsics : intrinsics of the rgb image, rgb pixels
    rgb : (H, W, 3) uint8 RGB, or None
    depth_m : (h, w) float32 metres along the optical axis, 0 = missing, or None
    depth_intrinsics : intrinsics of the depth image, depth pixels (required with depth_m)
    confidence : (h, w) float32 0..1 depth confidence, or None
    gravity : (3,) gravity in the camera frame (x right, y down, z forward), m/s^2, or None
    food_mask : (H, W) bool rgb pixels of the food, or None
    rim_points, level_points : (n, 2) float64 rgb pixels clicked on the rim's inner edge and
        on the food's edge against the wall (bowl_observation), or None
    kind : "liquid" (flat level), "solid" (may heap), or None = decided from the depth
    capacity_ml_sd : the template's capacity sd (registry), carried into the fill's sd
    """

    template: BowlTemplate
    rgb_intrinsics: Intrinsics
    rgb: np.ndarray | None = None
    depth_m: np.ndarray | None = None
    depth_intrinsics: Intrinsics | None = None
    confidence: np.ndarray | None = None
    gravity: tuple[float, float, float] | None = None
    food_mask: np.ndarray | None = None
    rim_points: np.ndarray | None = None
    level_points: np.ndarray | None = None
    kind: FoodKind | None = None
    capacity_ml_sd: float | None = None


@dataclass(frozen=True)
class FillResult:
    """The food in the bowl.

    fill_volume_ml, fill_volume_ml_sd : the food's volume and its 1-sd uncertainty
    fullness : fill volume / the template's capacity
    level_mm : liquid level, or where a solid meets the wall, above the bowl's bottom
    heap_ml : volume above that level (a solid's dome; 0 for liquids and without depth)
    pose : where the bowl was found; depth_scale : factor the depth map read long (depth only)
    """

    method: Literal["depth", "clicked", "area_ratio"]
    fill_volume_ml: float
    fill_volume_ml_sd: float
    fullness: float
    level_mm: float
    kind: FoodKind | None
    heap_ml: float
    pose: BowlPose
    depth_scale: float | None = None
    diagnostics: dict = field(default_factory=dict)
    warnings: tuple[str, ...] = ()


def measure_fill(inputs: FillInputs) -> FillResult:
    """The best measurement the capture allows: depth, else clicked points, else the food
    area ratio (food mask + rim points). InvalidInput when none is possible."""
    if inputs.depth_m is not None:
        return fill_from_depth(inputs)
    if inputs.rim_points is not None and inputs.level_points is not None:
        return fill_from_clicks(inputs)
    if inputs.food_mask is not None and inputs.rim_points is not None:
        return fill_from_area_ratio(inputs)
    raise InvalidInput(
        "a bowl capture without depth needs bowl_observation.rim_points and level_points (five or more "
        "each), or rim_points and a food mask: click the rim and the food's edge against the wall"
    )


# ----------------------------------------------------------------------------- helpers


def _points(p, name: str) -> np.ndarray:
    a = np.asarray(p, dtype=np.float64).reshape(-1, 2)
    if not np.all(np.isfinite(a)):
        raise InvalidInput(f"bowl_observation.{name} must be finite pixel coordinates")
    if len(a) < MIN_CLICKS:
        raise InvalidInput(
            f"bowl_observation.{name} has {len(a)} points; at least {MIN_CLICKS} are needed, spread along the "
            f"{'rim' if name == 'rim_points' else 'edge of the food against the wall'}",
            code="too_few_points",
        )
    return a


def _up(gravity) -> np.ndarray | None:
    if gravity is None:
        return None
    g = np.asarray(gravity, dtype=np.float64)
    if not np.all(np.isfinite(g)) or np.linalg.norm(g) < 1.0:
        return None
    return -g / np.linalg.norm(g)


def _fill_sd(template: BowlTemplate, volume_ml: float, fit_sd_ml: float, capacity_sd: float | None) -> float:
    """The fit's sd and, in quadrature, the template's own capacity uncertainty scaled to the fill."""
    rel = (capacity_sd or 0.0) / template.capacity_ml
    return float(np.hypot(fit_sd_ml, volume_ml * rel))


def _rotate_axis(axis0: np.ndarray, w: np.ndarray) -> np.ndarray:
    """axis0 turned by the small rotation w (2,) about two axes perpendicular to it."""
    ref = np.array([1.0, 0.0, 0.0]) if abs(axis0[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(ref, axis0)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis0, e1)
    v = axis0 + w[0] * e1 + w[1] * e2
    return v / np.linalg.norm(v)


# ----------------------------------------------------------------------------- rim from clicks


def pose_from_rim_points(
    template: BowlTemplate, K: Intrinsics, rim_points_px: np.ndarray, gravity=None
) -> tuple[BowlPose, float]:
    """The bowl's pose from points on its rim's inner edge (a circle of the template's diameter).

    Of the two circles that project to the rim's ellipse, the one whose axis is nearer to
    gravity's up (when known) or to the line of sight (else) is taken. Returns the pose and
    the points' RMS distance to the projected rim (pixels).
    """
    pts = _points(rim_points_px, "rim_points")
    C = conic_of_points(pts)
    sols = circle_poses(C, K, template.rim_radius_mm)
    up = _up(gravity)
    ref = up if up is not None else np.array([0.0, 0.0, -1.0])
    centre, normal = max(sols, key=lambda s: float(s[1] @ ref))
    pose = BowlPose(centre - template.depth_mm * normal, normal)
    rms = float(np.sqrt(np.mean(sampson_px(projected_conic(K, centre, normal, template.rim_radius_mm), pts) ** 2)))
    return pose, rms


def _fit_circles(
    t: BowlTemplate, K: Intrinsics, rim: np.ndarray, lev: np.ndarray, pose0: BowlPose, up, h0: float, corr: float = 1.0
):
    """Rim centre, axis and level fitted to points on the rim's and the level's images (Sampson
    distances), with the axis held near gravity's up when known. corr: points that share one
    error (edge points along an ellipse), for the sd. Returns (pose, level, rms_px, level_sd,
    (sum of squared pixel residuals, sum of squared prior residuals))."""
    a0 = pose0.axis
    rim_c0 = pose0.circle_centre(t.depth_mm)

    def unpack(x):
        return _rotate_axis(a0, x[3:5]), rim_c0 + x[:3], float(np.clip(x[5], 0.0, t.depth_mm))

    def residuals(x, sigma):
        axis, rim_c, h = unpack(x)
        c_rim = projected_conic(K, rim_c, axis, t.rim_radius_mm)
        r_h = max(float(t.radius_mm_at(h)), 1e-3)
        c_lev = projected_conic(K, rim_c - (t.depth_mm - h) * axis, axis, r_h)
        e = np.concatenate([sampson_px(c_rim, rim), sampson_px(c_lev, lev)]) / sigma
        if up is not None:
            e = np.concatenate([e, np.cross(axis, up) / _GRAVITY_SD_RAD])
        return e

    n_pts = len(rim) + len(lev)
    sigma, fit = 1.0, None
    x0 = np.array([0.0, 0.0, 0.0, 0.0, 0.0, h0])
    for _ in range(2):
        fit = least_squares(residuals, x0 if fit is None else fit.x, args=(sigma,), method="lm", x_scale="jac")
        e_px = residuals(fit.x, 1.0)[:n_pts]
        sigma = max(float(np.sqrt(np.sum(e_px**2) / max(n_pts - 6, 1))), 0.2)
    axis, rim_c, h = unpack(fit.x)
    try:
        W = np.ones(fit.jac.shape[0])
        W[:n_pts] = 1.0 / corr
        cov = np.linalg.inv((fit.jac * W[:, None]).T @ fit.jac)
        sd_h = float(np.sqrt(max(cov[5, 5], 0.0)))
    except np.linalg.LinAlgError:
        sd_h = t.depth_mm
    e = residuals(fit.x, 1.0)
    return (
        BowlPose(rim_c - t.depth_mm * axis, axis),
        h,
        sigma,
        sd_h,
        (float(e[:n_pts] @ e[:n_pts]), float(e[n_pts:] @ e[n_pts:])),
    )


def _polyline_px(points_px: np.ndarray, poly_px: np.ndarray) -> np.ndarray:
    """(N,) signed distances (pixels) of points to the closed polyline (M, 2): to its nearest
    segment, positive on the segments' left."""
    a = poly_px
    b = np.roll(poly_px, -1, axis=0)
    ab = b - a
    ap = points_px[:, None, :] - a[None]
    f = np.clip(np.einsum("nmk,mk->nm", ap, ab) / np.maximum(np.einsum("mk,mk->m", ab, ab), 1e-12), 0.0, 1.0)
    d = ap - f[..., None] * ab[None]
    dist = np.hypot(d[..., 0], d[..., 1])
    j = np.argmin(dist, axis=1)
    rows = np.arange(len(points_px))
    side = np.sign(ab[j, 0] * ap[rows, j, 1] - ab[j, 1] * ap[rows, j, 0])
    return dist[rows, j] * np.where(side == 0, 1.0, side)


@dataclass(frozen=True)
class _Held:
    """A held bowl's fit: its pose, the level's height on its axis and its plane in the bowl frame."""

    pose: BowlPose
    level_mm: float
    normal_b: np.ndarray
    offset_mm: float
    sigma_px: float
    chi2_px: float
    volume_ml: float
    volume_sd_ml: float


def _fit_held(
    t: BowlTemplate,
    K: Intrinsics,
    rim: np.ndarray,
    lev: np.ndarray,
    pose0: BowlPose,
    up: np.ndarray,
    z0: float,
    corr: float = 1.0,
) -> _Held:
    """A bowl whose axis is free (held in a hand, tilted on a plate) holding a liquid whose
    surface is level: the plane normal to gravity's ``up``. Rim centre, axis and the plane's
    height on the axis fitted to the rim points (Sampson distances to the rim's conic) and the
    level points (distances to the image of the curve where that plane meets the template's
    surface). The volume is the template's interior below the plane; its sd is propagated
    from the fit's covariance (``corr`` as in _fit_circles)."""
    a0 = pose0.axis
    rim_c0 = pose0.circle_centre(t.depth_mm)
    H, R = t.depth_mm, t.rim_radius_mm

    def unpack(x):
        axis = _rotate_axis(a0, x[3:5])
        pose = BowlPose(rim_c0 + x[:3] - H * axis, axis)
        n_b = pose.basis().T @ up
        return pose, n_b, float(x[5]) * n_b[2]

    def residuals(x, sigma):
        pose, n_b, c = unpack(x)
        e_rim = sampson_px(projected_conic(K, pose.circle_centre(H), pose.axis, R), rim)
        u, v = K.project(pose.to_camera(t.level_curve_mm(n_b, c, _CURVE_AZIMUTHS)))
        e_lev = _polyline_px(lev, np.column_stack([u, v]))
        return np.concatenate([e_rim, e_lev]) / sigma

    n_pts = len(rim) + len(lev)
    sigma, fit = 1.0, None
    x0 = np.array([0.0, 0.0, 0.0, 0.0, 0.0, z0])
    for _ in range(2):
        fit = least_squares(residuals, x0 if fit is None else fit.x, args=(sigma,), method="lm", x_scale="jac")
        e_px = residuals(fit.x, 1.0)
        sigma = max(float(np.sqrt(np.sum(e_px**2) / max(n_pts - 6, 1))), 0.2)
    pose, n_b, c = unpack(fit.x)
    e_px = residuals(fit.x, 1.0)

    def volume(x):
        _, nb, cc = unpack(x)
        return t.volume_below_plane_ml(nb, cc)

    V = volume(fit.x)
    try:
        cov = np.linalg.inv(fit.jac.T @ fit.jac / corr)
        g = np.zeros(6)
        for i in range(6):
            dx = np.zeros(6)
            dx[i] = 1e-4 * max(abs(fit.x[i]), 1.0)
            g[i] = (volume(fit.x + dx) - volume(fit.x - dx)) / (2 * dx[i])
        sd_v = float(np.sqrt(max(g @ cov @ g, 0.0)))
    except np.linalg.LinAlgError:
        sd_v = V
    return _Held(pose, float(fit.x[5]), n_b, c, sigma, float(e_px @ e_px), V, sd_v)


def _held_fit(t, K, rim, lev, table_pose, up, h0) -> _Held:
    """The held model from the best of three starts: the table model's pose and both circles
    the rim's ellipse allows (the bowl's axis may be far from gravity)."""
    starts = [table_pose] + [
        BowlPose(c - t.depth_mm * n, n) for c, n in circle_poses(conic_of_points(rim), K, t.rim_radius_mm)
    ]
    fits = []
    for p0 in starts:
        try:
            fits.append(_fit_held(t, K, rim, lev, p0, up, h0))
        except (np.linalg.LinAlgError, ValueError, DegenerateGeometry):
            continue
    if not fits:
        raise DegenerateGeometry("the rim and level points fit no pose of the bowl")
    return min(fits, key=lambda f: f.chi2_px)


def fill_from_clicks(inputs: FillInputs, refine: bool = True) -> FillResult:
    """Fill level and volume from rim and level points (no depth); see the module docstring.

    Two models of the bowl's pose: on a table (its axis along gravity's up, to the table's
    levelness) with the level a coaxial circle, and held (the axis free) with the level where
    the plane normal to gravity meets the template's surface. The held one is taken when its
    fit is better beyond chance (_HELD_CHI2); it needs gravity.

    refine : with the rgb image, the clicked curves are then found in the image itself (the
        rim's inner edge and, for a bowl on a table, the food's edge against the wall, bowl_rim;
        the food mask's boundary when given) and the fit repeated on those hundreds of edge
        points; kept only when the clicks agree with it (within three times their own scatter).
    """
    t, K = inputs.template, inputs.rgb_intrinsics
    rim = _points(inputs.rim_points, "rim_points")
    lev = _points(inputs.level_points, "level_points")
    pose0, _ = pose_from_rim_points(t, K, rim, inputs.gravity)
    up = _up(inputs.gravity)
    # the level's initial height: the template circle that best fits the level points alone
    hs = np.linspace(0.0, t.depth_mm, 61)
    costs = [
        np.sum(
            sampson_px(projected_conic(K, pose0.circle_centre(h), pose0.axis, max(float(t.radius_mm_at(h)), 1e-3)), lev)
            ** 2
        )
        for h in hs
    ]
    pose, h, sigma, sd_h, (chi_px, chi_prior) = _fit_circles(
        t, K, rim, lev, pose0, up, float(hs[int(np.argmin(costs))])
    )
    diagnostics = {"click_rms_px": sigma, "edges": False, "model": "table"}
    held = cand = refined = None
    if up is not None:
        try:
            cand = _held_fit(t, K, rim, lev, pose, up, h)
        except (DegenerateGeometry, InvalidInput) as exc:  # the table model stands on its own
            diagnostics["held_fit"] = f"not fitted: {exc}"
    if cand is not None:
        s2 = cand.sigma_px**2
        gain = (chi_px / s2 + chi_prior) - cand.chi2_px / s2
        diagnostics["held_chi2_gain"] = float(gain)
        if gain > _HELD_CHI2:
            held = cand
            diagnostics.update(model="held", click_rms_px=cand.sigma_px)
    if refine and inputs.rgb is not None and cand is not None:
        refined = _refine_held(inputs, cand, rim, lev, up)
        if refined is not None and held is None:
            # with the image's edges the two models meet hundreds of points: decide again, on the
            # same points, counting each run of correlated edge points once
            h2, rim_all, lev_all = refined
            _, _, _, _, (c_px, c_prior) = _fit_circles(t, K, rim_all, lev_all, pose, up, h, corr=_EDGE_CORR_PTS)
            s2 = h2.sigma_px**2
            gain = ((c_px / s2 + c_prior) - h2.chi2_px / s2) / _EDGE_CORR_PTS
            diagnostics["held_chi2_gain_edges"] = float(gain)
            if gain > _HELD_CHI2:
                held = cand
                diagnostics.update(model="held", click_rms_px=cand.sigma_px)
    if held is not None:
        if refined is not None:
            held = refined[0]
            diagnostics.update(
                edges=True, rim_edge_points=len(refined[1]) - len(rim), level_edge_points=len(refined[2]) - len(lev)
            )
        return _held_result(inputs, held, diagnostics)
    if refine and inputs.rgb is not None:
        found = _edges_near(inputs, pose, h)
        if found is not None:
            rim_e, lev_e = found
            p2, h2, s2, sd2, _ = _fit_circles(
                t, K, np.vstack([rim, rim_e]), np.vstack([lev, lev_e]), pose, up, h, corr=_EDGE_CORR_PTS
            )
            c_rim = projected_conic(K, p2.circle_centre(t.depth_mm), p2.axis, t.rim_radius_mm)
            c_lev = projected_conic(K, p2.circle_centre(h2), p2.axis, max(float(t.radius_mm_at(h2)), 1e-3))
            clicks_rms = float(np.sqrt(np.mean(np.concatenate([sampson_px(c_rim, rim), sampson_px(c_lev, lev)]) ** 2)))
            if clicks_rms < 3.0 * max(sigma, 1.0):
                pose, h, sd_h = p2, h2, sd2
                diagnostics.update(edges=True, edge_rms_px=s2, rim_edge_points=len(rim_e), level_edge_points=len(lev_e))
    V = float(t.volume_ml(h))
    dVdh = np.pi * float(t.radius_mm_at(h)) ** 2 / 1000.0
    diagnostics.update(level_mm_sd=sd_h, camera_tilt_deg=pose.tilt_deg)
    return FillResult(
        method="clicked",
        fill_volume_ml=V,
        fill_volume_ml_sd=_fill_sd(t, V, dVdh * sd_h, inputs.capacity_ml_sd),
        fullness=V / t.capacity_ml,
        level_mm=h,
        kind=inputs.kind,
        heap_ml=0.0,
        pose=pose,
        diagnostics=diagnostics,
        warnings=_click_warnings(inputs, sigma),
    )


def _refine_held(inputs: FillInputs, held: _Held, rim: np.ndarray, lev: np.ndarray, up: np.ndarray):
    """The held fit repeated with the rim's and the level curve's edges found in the rgb near
    where the clicks put them; (fit, rim points, level points) or None when the rim's edge is
    not found or the clicks disagree with the result (beyond three times their own scatter)."""
    from server.pipeline.bowl_rim import level_curve_edge_points

    t, K = inputs.template, inputs.rgb_intrinsics
    rim_e = _rim_edges_near(inputs, held.pose)
    if rim_e is None:
        return None
    c_rim = projected_conic(K, held.pose.circle_centre(t.depth_mm), held.pose.axis, t.rim_radius_mm)
    found = level_curve_edge_points(
        inputs.rgb, K, held.pose, t, held.normal_b, held.offset_mm, 3.0, c_rim, inputs.food_mask
    )
    lev_all = np.vstack([lev, found[0]]) if found is not None else lev
    rim_all = np.vstack([rim, rim_e])
    try:
        h2 = _fit_held(t, K, rim_all, lev_all, held.pose, up, held.level_mm, corr=_EDGE_CORR_PTS)
    except (np.linalg.LinAlgError, ValueError, DegenerateGeometry):
        return None
    c_rim = projected_conic(K, h2.pose.circle_centre(t.depth_mm), h2.pose.axis, t.rim_radius_mm)
    if float(np.sqrt(np.mean(sampson_px(c_rim, rim) ** 2))) >= 3.0 * max(held.sigma_px, 1.0):
        return None
    return h2, rim_all, lev_all


def _click_warnings(inputs: FillInputs, sigma: float) -> tuple[str, ...]:
    warnings = []
    if inputs.kind == "solid":
        warnings.append(
            "a solid's heap above the level where it meets the wall is not seen without depth: the volume "
            "is that of the level (send depth to include the heap)"
        )
    if sigma > 4.0:
        warnings.append(
            f"the clicked points lie {sigma:.1f} px from the bowl's rim and level curves on average: "
            "check that they are on the rim's inner edge and on the food's edge against the wall"
        )
    return tuple(warnings)


def _held_result(inputs: FillInputs, held: _Held, diagnostics: dict) -> FillResult:
    t = inputs.template
    up_b = held.normal_b / np.linalg.norm(held.normal_b)
    tilt = float(np.degrees(np.arccos(np.clip(up_b[2], -1.0, 1.0))))
    diagnostics.update(axis_from_gravity_deg=tilt, camera_tilt_deg=held.pose.tilt_deg)
    warnings = list(_click_warnings(inputs, held.sigma_px))
    warnings.append(
        f"the bowl's axis is {tilt:.0f} degrees from gravity's up (held, or tilted): the level is the plane "
        "normal to gravity; level_mm is its height on the bowl's axis"
    )
    V = held.volume_ml
    return FillResult(
        method="clicked",
        fill_volume_ml=V,
        fill_volume_ml_sd=_fill_sd(t, V, held.volume_sd_ml, inputs.capacity_ml_sd),
        fullness=V / t.capacity_ml,
        level_mm=held.level_mm,
        kind=inputs.kind,
        heap_ml=0.0,
        pose=held.pose,
        diagnostics=diagnostics,
        warnings=tuple(warnings),
    )


def _rim_edges_near(inputs: FillInputs, pose: BowlPose) -> np.ndarray | None:
    """The rim's inner edge points in the rgb near the rim's image at ``pose`` (bowl_rim), or None
    when they are not found along most of it."""
    from server.pipeline.bowl_rim import rim_edge_points

    t, K = inputs.template, inputs.rgb_intrinsics
    rim = rim_edge_points(inputs.rgb, K, pose, t.rim_radius_mm, t.depth_mm)
    if rim is None:
        return None
    c_rim = projected_conic(K, pose.circle_centre(t.depth_mm), pose.axis, t.rim_radius_mm)
    on = np.abs(sampson_px(c_rim, rim.inner_px)) < 2.0
    if on.sum() < 0.6 * 360:
        return None
    return rim.inner_px[on]


def _edges_near(inputs: FillInputs, pose: BowlPose, level_mm: float) -> tuple[np.ndarray, np.ndarray] | None:
    """Rim and level edge points in the rgb near the circles the clicks gave (bowl_rim), or None
    when the rim's edge is not found along most of its circle."""
    from server.pipeline.bowl_rim import level_edge_points

    rim = _rim_edges_near(inputs, pose)
    if rim is None:
        return None
    t, K = inputs.template, inputs.rgb_intrinsics
    c_rim = projected_conic(K, pose.circle_centre(t.depth_mm), pose.axis, t.rim_radius_mm)
    lev = level_edge_points(inputs.rgb, K, pose, t, level_mm, 3.0, c_rim, inputs.food_mask)
    if lev is None:
        return None
    return rim, lev[0]


# ----------------------------------------------------------------------------- food area ratio


def _fill_polygon(shape: tuple[int, int], poly: np.ndarray) -> np.ndarray:
    m = np.zeros(shape, np.uint8)
    cv2.fillPoly(m, [np.rint(poly * 16).astype(np.int32)], 1, lineType=cv2.LINE_8, shift=4)
    return m.astype(bool)


def fill_from_area_ratio(inputs: FillInputs, n_levels: int = 19) -> FillResult:
    """The paper's Food Area Ratio method (section 2.3) with the rim from rim_points.

    FAR = food pixels inside the rim's ellipse / pixels inside it; the same ratio for virtual
    liquids at volumes capacity/(n_levels+1) ... n_levels/(n_levels+1) in the posed template
    (the level disc's image within the rim's: what of it the near wall does not hide);
    a least-squares line FAR = a + b V through those, solved for the observed FAR.
    """
    t, K = inputs.template, inputs.rgb_intrinsics
    if inputs.food_mask is None:
        raise InvalidInput("the food area ratio needs the food's mask")
    mask = np.asarray(inputs.food_mask, dtype=bool)
    if mask.shape != (K.height, K.width):
        raise InvalidInput(f"the food mask is {mask.shape[1]}x{mask.shape[0]}, the rgb image {K.width}x{K.height}")
    pose, rim_rms = pose_from_rim_points(t, K, inputs.rim_points, inputs.gravity)
    shape = (K.height, K.width)
    rim_mask = _fill_polygon(shape, circle_polygon(K, pose.circle_centre(t.depth_mm), pose.axis, t.rim_radius_mm))
    n_rim = int(rim_mask.sum())
    if n_rim < 50:
        raise InvalidInput("the rim covers too few pixels to compare areas: the bowl must fill more of the photo")
    far_obs = float((mask & rim_mask).sum()) / n_rim
    vols = t.capacity_ml * np.arange(1, n_levels + 1) / (n_levels + 1)
    fars = []
    for h in t.height_mm_for(vols):
        disc = _fill_polygon(
            shape, circle_polygon(K, pose.circle_centre(float(h)), pose.axis, float(t.radius_mm_at(h)))
        )
        fars.append(float((disc & rim_mask).sum()) / n_rim)
    fars = np.array(fars)
    b, a = np.polyfit(vols, fars, 1)
    if b <= 0:
        raise DegenerateGeometry("the simulated food area ratio does not grow with volume for this view")
    V = float(np.clip((far_obs - a) / b, 0.0, t.capacity_ml))
    resid_sd = float(np.std(fars - (a + b * vols), ddof=2))
    h = float(t.height_mm_for(V))
    return FillResult(
        method="area_ratio",
        fill_volume_ml=V,
        fill_volume_ml_sd=_fill_sd(t, V, resid_sd / b, inputs.capacity_ml_sd),
        fullness=V / t.capacity_ml,
        level_mm=h,
        kind=inputs.kind,
        heap_ml=0.0,
        pose=pose,
        diagnostics={
            "food_area_ratio": far_obs,
            "regression": {"intercept": float(a), "slope_per_ml": float(b)},
            "rim_rms_px": rim_rms,
        },
        warnings=("volume from the food area ratio (no depth, no level points): the paper's approximation",),
    )


def fill_from_depth(inputs: FillInputs) -> FillResult:
    """RGB-D: see the module docstring, server.pipeline.bowl_depth (a bowl on a table) and
    server.pipeline.bowl_held (a bowl held above it, or with no table in view)."""
    from server.pipeline.bowl_depth import fill_with_depth
    from server.pipeline.bowl_held import fill_held_with_depth, is_held

    if (
        inputs.depth_intrinsics is not None
        and inputs.rgb is not None
        and is_held(inputs.depth_m, inputs.depth_intrinsics, inputs.gravity, inputs.template, inputs.confidence)
    ):
        return fill_held_with_depth(inputs)
    return fill_with_depth(inputs)
