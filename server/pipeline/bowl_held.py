"""A bowl held in a hand (or tilted on a plate) in an RGB-D capture: its axis is not gravity's.

A bowl on a table stands along the table's normal (server.pipeline.bowl_depth). A held one is
tilted by the hand, while a liquid in it stays level: its surface is the plane normal to
gravity. Recognised in the depth map (``is_held``): what surrounds the bowl in the depth map
lies far below it.

``fill_held_with_depth``:

1. the bowl's depth points: the highest connected region along gravity's up, one bowl deep;
   its top ring's centre and gravity's up give a first pose;
2. the rim's inner edge in the rgb (bowl_rim), searched from that pose and again from the pose
   it yields: its ellipse has two circles of the template's radius, the one whose wall the
   depth points lie on is the bowl's (gravity cannot pick: the axis is free);
3. the level: its normal is gravity's up; its height first from the depth points on the
   liquid, then the curve where that plane meets the template's wall is found in the rgb
   (bowl_rim.level_curve_edge_points, the food mask's boundary when given) and rim and curve
   are fitted together (bowl_fill._fit_held). The rgb then gives the level, metric by the
   rim's known diameter and free of the depth map's scale error, which it measures;
4. the volume is the template's interior below the plane.

Depth: (h, w) float32 metres along the optical axis, 0 = missing; millimetres inside.
"""

from __future__ import annotations

import cv2
import numpy as np

from core.errors import DegenerateGeometry, InvalidInput
from server.pipeline.bowl_depth import _points_mm, _up
from server.pipeline.bowl_pose import BowlPose, circle_poses, conic_of_points, projected_conic, sampson_px

_HELD_BELOW_MM = 60.0  # what surrounds a held bowl lies this far below its bottom, at least
_BOWL_BELOW_TOP_MM = 30.0  # the bowl's region reaches this far below its rim, beyond its depth
_LEVEL_WINDOW_MM = 6.0  # the depth map's scale error (1-2 %) moves the level this much at 40 cm
_SCALE_PRIOR_SD = 0.01  # phone depth's scale error when nothing corrects it
_SCALE_MAX_DEV = 0.05  # beyond 5 % a depth scale is not a phone's: something else was measured
_EDGE_CORR_PTS = 10.0  # edge points along a curve that share one sub-pixel bias
_RIM_MARGIN_MM = 3.0  # points this close to the rim mix lip and interior


def is_held(depth_m: np.ndarray, K, gravity, template, confidence=None) -> bool:
    """True when the depth map shows the bowl held: the region within one bowl's depth of its
    highest points (along gravity's up) is surrounded by depth far below it (the table or the
    floor, more than the bowl's depth and _HELD_BELOW_MM lower). A bowl on a table has the
    table within its own height of the rim all round, and that region is then the whole table."""
    up = _up(gravity)
    if up is None:
        return False
    P, pix = _points_mm(depth_m, K, confidence)
    if len(P) < 50:
        return False
    region, top, hu = _top_region(P, pix, K, up, template)
    ring = cv2.dilate(region, np.ones((5, 5), np.uint8)) & ~region.astype(bool)
    around = ring[pix[:, 0], pix[:, 1]].astype(bool)
    if around.sum() < 20:
        return False
    return bool(top - np.median(hu[around]) > template.depth_mm + _HELD_BELOW_MM)


def _top_region(P, pix, K, up, template):
    """The largest connected region of depth pixels within one bowl's depth (and a margin) of
    the highest points along up: ((h, w) uint8 mask, the top's up . X, (N,) up . X)."""
    hu = P @ up
    top = float(np.percentile(hu, 99.5))
    sel = hu > top - (template.depth_mm + _BOWL_BELOW_TOP_MM)
    img = np.zeros((K.height, K.width), np.uint8)
    img[pix[sel, 0], pix[sel, 1]] = 1
    img = cv2.morphologyEx(img, cv2.MORPH_CLOSE, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5)))
    count, labels, stats, _ = cv2.connectedComponentsWithStats(img, connectivity=8)
    if count < 2:
        raise DegenerateGeometry("no bowl found in the depth map")
    k = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    return (labels == k).astype(np.uint8), top, hu


def _bowl_points(depth_m, K, confidence, up, template) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) mm camera-frame depth points of the held bowl (``_top_region``) and its region's
    outline, (M, 2) depth pixels (x, y)."""
    P, pix = _points_mm(depth_m, K, confidence)
    if len(P) < 50:
        raise DegenerateGeometry("too few depth pixels to find the bowl: is it in view of the depth sensor?")
    region, top, hu = _top_region(P, pix, K, up, template)
    keep = region[pix[:, 0], pix[:, 1]].astype(bool) & (hu > top - (template.depth_mm + _BOWL_BELOW_TOP_MM))
    contours, _ = cv2.findContours(region, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    outline = max(contours, key=len)[:, 0, :].astype(np.float64)
    inside = (outline[:, 0] > 1) & (outline[:, 1] > 1) & (outline[:, 0] < K.width - 2) & (outline[:, 1] < K.height - 2)
    return P[keep], outline[inside]


def _priors(template, K_rgb, K_depth, outline_px: np.ndarray, P: np.ndarray, up: np.ndarray) -> list[BowlPose]:
    """Where to look for the rim: the two circles of the bowl's outside radius whose image is the
    depth region's outline (seen from above, mostly the lip's outer edge), and the axis along
    gravity's up through the region's middle."""
    out = []
    rays = np.column_stack([(outline_px[:, 0] - K_depth.cx) / K_depth.fx, (outline_px[:, 1] - K_depth.cy) / K_depth.fy])
    rgb_px = np.column_stack([K_rgb.fx * rays[:, 0] + K_rgb.cx, K_rgb.fy * rays[:, 1] + K_rgb.cy])
    R_out = template.rim_radius_mm + 4.0  # a bowl's wall: a few millimetres
    if len(rgb_px) >= 12:
        try:
            for c, n in circle_poses(conic_of_points(rgb_px), K_rgb, R_out):
                out.append(BowlPose(c - template.depth_mm * n, n))
        except (InvalidInput, DegenerateGeometry):
            pass
    hu = P @ up
    mid = P.mean(axis=0)
    ray = mid / np.linalg.norm(mid)
    rim_c = ray * (np.percentile(hu, 90) / (ray @ up))
    out.append(BowlPose(rim_c - template.depth_mm * up, up))
    return out


def _wall_misfit(template, pose: BowlPose, P: np.ndarray) -> float:
    """Median distance (mm) of the depth points near the rim (exposed wall) to the template's wall."""
    Q = pose.to_bowl(P)
    r = np.hypot(Q[:, 0], Q[:, 1])
    near = (r > 0.75 * template.rim_radius_mm) & (r < template.rim_radius_mm - _RIM_MARGIN_MM)
    if near.sum() < 10:
        return np.inf
    return float(np.median(np.abs(Q[near, 2] - template.wall_height_mm(r[near]))))


def _rim_from_rgb(inputs, prior: BowlPose, P: np.ndarray):
    """(pose, rim inner edge points, share of the rim found) from the rgb near ``prior``."""
    from server.pipeline.bowl_rim import rim_edge_points

    t, K = inputs.template, inputs.rgb_intrinsics
    best, out = -1, None
    for _ in range(3):
        cand = rim_edge_points(inputs.rgb, K, prior, t.rim_radius_mm, t.depth_mm)
        if cand is None or len(cand.inner_px) < 30:
            break
        try:
            C = conic_of_points(cand.inner_px)
            sols = circle_poses(C, K, t.rim_radius_mm)
        except (InvalidInput, DegenerateGeometry):
            break
        poses = [BowlPose(c - t.depth_mm * n, n) for c, n in sols]
        pose = min(poses, key=lambda p: _wall_misfit(t, p, P))
        conic = projected_conic(K, pose.circle_centre(t.depth_mm), pose.axis, t.rim_radius_mm)
        on = np.abs(sampson_px(conic, cand.inner_px)) < 1.0
        if on.sum() <= best:
            break
        best, out, prior = int(on.sum()), (pose, cand.inner_px[on]), pose
    if out is None:
        return None
    return out[0], out[1], best / 360.0


def fill_held_with_depth(inputs):
    """The liquid in a held bowl from an RGB-D capture (bowl_fill.FillInputs -> FillResult)."""
    from server.pipeline.bowl_fill import FillResult, _fill_sd

    t, K = inputs.template, inputs.rgb_intrinsics
    up = _up(inputs.gravity)
    if up is None:
        raise InvalidInput("a held bowl's level is normal to gravity: the capture needs metadata.gravity")
    if inputs.depth_intrinsics is None:
        raise InvalidInput("depth needs its intrinsics (depth pixels)")
    if inputs.rgb is None:
        raise InvalidInput("a held bowl is placed by its rim in the rgb image: the capture needs it")
    if inputs.kind == "solid":
        raise InvalidInput("a solid in a held bowl is not measured: put the bowl on the table", code="held_solid")
    P, outline = _bowl_points(inputs.depth_m, inputs.depth_intrinsics, inputs.confidence, up, t)
    hu = P @ up
    found = None
    for prior in _priors(t, K, inputs.depth_intrinsics, outline, P, up):
        cand = _rim_from_rgb(inputs, prior, P)
        if cand is not None and (found is None or cand[2] > found[2]):
            found = cand
    if found is None:
        raise DegenerateGeometry("the rim of the held bowl was not found in the rgb image: keep the whole rim in view")
    pose, rim_px, share = found
    # the rim's ellipse has two circles; the depth's wall cannot always tell them apart at
    # phone resolution, the level's curve can: each is carried through, the better fit kept
    cands = [pose]
    try:
        cands += [BowlPose(c - t.depth_mm * n, n) for c, n in circle_poses(conic_of_points(rim_px), K, t.rim_radius_mm)]
    except (InvalidInput, DegenerateGeometry):
        pass
    stages = [st for st in (_level_stage(inputs, p, rim_px, P, hu, up) for p in cands) if st is not None]
    if not stages:
        raise DegenerateGeometry("too few depth points on the liquid in the held bowl")
    with_edges = [st for st in stages if st["edges"]]
    st = min(with_edges, key=lambda x: x["sigma_px"]) if with_edges else stages[0]
    pose = st["pose"]
    warnings = [
        f"the bowl is held (its axis {np.degrees(np.arccos(np.clip(pose.axis @ up, -1, 1))):.0f} degrees from "
        "gravity's up): the level is the plane normal to gravity; level_mm is its height on the bowl's axis"
    ]
    if share < 0.6:
        warnings.append(f"the rim's inner edge was found on only {100 * share:.0f} % of its circle")
    if not st["edges"]:
        warnings.append(
            "the liquid's edge against the wall was not found in the image: the level rests on depth with its "
            "scale uncorrected (about 1 %, a few millimetres of level)"
        )
    n_b = st["normal_b"]
    diagnostics = {
        "model": "held",
        "rim_edge_points": len(rim_px),
        "level_edge_points": st["level_points"],
        "edge_rms_px": st["sigma_px"] if st["edges"] else None,
        "camera_tilt_deg": pose.tilt_deg,
        "axis_from_gravity_deg": float(np.degrees(np.arccos(np.clip(n_b[2] / np.linalg.norm(n_b), -1, 1)))),
    }
    V = st["volume_ml"]
    return FillResult(
        method="depth",
        fill_volume_ml=V,
        fill_volume_ml_sd=_fill_sd(t, V, st["sd_ml"], inputs.capacity_ml_sd),
        fullness=V / t.capacity_ml,
        level_mm=float(st["level_mm"]),
        kind="liquid",
        heap_ml=0.0,
        pose=pose,
        depth_scale=float(st["scale"]),
        diagnostics=diagnostics,
        warnings=tuple(warnings),
    )


def _level_stage(inputs, pose: BowlPose, rim_px: np.ndarray, P: np.ndarray, hu: np.ndarray, up: np.ndarray):
    """The level for one pose of the rim: from the depth points on the liquid (scale 1), then
    from its curve against the wall in the rgb fitted with the rim (scale-free). None when no
    depth point is on the liquid."""
    from server.pipeline.bowl_fill import _fit_held
    from server.pipeline.bowl_rim import level_curve_edge_points

    t, K = inputs.template, inputs.rgb_intrinsics
    Q = pose.to_bowl(P)
    r = np.hypot(Q[:, 0], Q[:, 1])
    liquid = (r < 0.5 * t.rim_radius_mm) & (Q[:, 2] < t.depth_mm)
    if liquid.sum() < 10:
        return None
    d_meas = float(np.median(hu[liquid]))  # up . X on the liquid's plane, as the depth map has it
    n_b = pose.basis().T @ up
    c0 = d_meas - float(up @ pose.bottom_mm)
    rim_conic = projected_conic(K, pose.circle_centre(t.depth_mm), pose.axis, t.rim_radius_mm)
    lev = level_curve_edge_points(inputs.rgb, K, pose, t, n_b, c0, _LEVEL_WINDOW_MM, rim_conic, inputs.food_mask)
    if lev is not None:
        lev_px, c_edge = lev
        try:
            held = _fit_held(t, K, rim_px, lev_px, pose, up, c_edge / n_b[2], corr=_EDGE_CORR_PTS)
        except (np.linalg.LinAlgError, ValueError, DegenerateGeometry):
            held = None
        if held is not None:
            k = d_meas / float(held.offset_mm + up @ held.pose.bottom_mm)
            if abs(k - 1.0) < _SCALE_MAX_DEV:  # else the edge found is not the liquid's
                return {
                    "edges": True,
                    "pose": held.pose,
                    "normal_b": held.normal_b,
                    "level_mm": held.level_mm,
                    "volume_ml": held.volume_ml,
                    "sd_ml": held.volume_sd_ml,
                    "scale": k,
                    "sigma_px": held.sigma_px,
                    "level_points": len(lev_px),
                }
    V = t.volume_below_plane_ml(n_b, c0)
    dV = t.volume_below_plane_ml(n_b, c0 + 0.5) - t.volume_below_plane_ml(n_b, c0 - 0.5)
    return {
        "edges": False,
        "pose": pose,
        "normal_b": n_b,
        "level_mm": c0 / n_b[2],
        "volume_ml": V,
        "sd_ml": abs(dV) * _SCALE_PRIOR_SD * abs(d_meas),
        "scale": 1.0,
        "sigma_px": np.inf,
        "level_points": 0,
    }
