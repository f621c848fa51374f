"""Integral stage: one item's volume from its height field, in the plane frame.

Every pair of triangles between four neighbouring depth pixels is projected orthogonally onto
the item's plane and contributes (projected area) x (mean height). A wall seen at a tilt
projects to almost nothing, so parallax does not inflate the volume.

Where a triangle at the item's edge spans more than the footprint of its rays on a plane at its
highest vertex, the excess is the occluded gap behind the edge, and how much of it is food
depends on the item's edge profile:
- walled (a brownie, fries, cucumber slices): behind a wall the gap is empty, so the excess is
  dropped; what remains (one footprint at a mean height) is the unbiased value for a random
  edge position within the pixel. The edge band is as wide as the sensor's smoothing reaches,
  which spreads a wall's gap, and takes in plate seen inside the outline (between slices or
  sticks that one mask joins): the walls that face it occlude plate, not food;
- rounded (every other class): the gap behind the occluding contour is mostly food (for a
  circular edge profile two thirds of the gap under the line of sight), so that share is kept;
- unknown (no label): how much of the gap is food depends on how the surface continues below
  the occluding contour, which the depth shows from above it. The seen profile just inside
  the contour is continued as the circle through it, tangent to the line of sight at the
  contour, turning vertical at some height c with a vertical wall
  below, or meeting the plate first (rounded_gap_share): a rounded edge (an arc down to the
  plate) holds about two thirds of the gap, a cap's steeper edge more, a wall (a flat top
  up to its edge, or a rounded corner at its top) almost none; per contour pixel
  (edge_gap_share).
For rounded and unknown edges only triangles at the item's outline get a share: a triangle wholly inside
  is seen surface (a slope falling away from the camera spans more than its rays' footprint at
  its top, yet hides nothing). The outline is where the heights meet the plate's, not the
  mask's edge, which a segmenter places to a pixel or two;
- spheres (a heap of chickpeas): the envelope ends at the pieces' outline and the share is
  geometric, sphere_gap_fill.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from core.food_classes import GENERIC_FOOD
from server.pipeline.footprint import Footprints
from server.pipeline.heights import HeightField
from server.pipeline.support import Plane, Support
from server.pipeline.window import Window

# How far beyond an item's pixels `integrate` reads, at least: the gaussian of edge_gap_share
# (sigma 1.5, truncated at 4 sigma) and one pixel more.
EDGE_READ_PX = 7


@dataclass(frozen=True)
class IntegralParams:
    """walled, spheres : the classes with those edge profiles (every other class is rounded;
        an item without a label, or the generic "food", has its profile read from its depth,
        edge_gap_share);
    rounded_gap_fill : share of the occluded gap behind a rounded edge that is food: for a
        circular edge profile seen at angle t from the vertical, the gap under the line of sight
        is (1/2) R^2 sin^3 t / cos t and the food in it tends to 2/3 of that as t -> 0."""

    walled: frozenset[str] = frozenset({"brownie", "french_fries", "cucumber"})
    spheres: frozenset[str] = frozenset({"chickpeas"})
    rounded_gap_fill: float = 2.0 / 3.0


@dataclass(frozen=True)
class Integral:
    """volume_px_m3, area_px_m2 : (h, w) each pixel's share of the triangles' volume and
    plane-frame area (0 beyond EDGE_READ_PX of the item); volume_m3 : the item's (weighted
    by its ownership of each pixel); footprint_m2 : its plane-frame area; edge : (h, w) bool,
    the pixels of its edge band; gap_m3 : the whole occluded gap behind its edges, of which gap_share_mean is counted as
    food (volume-weighted mean share); profile_read : the share was read from the depth (no
    label), not given by the class."""

    volume_px_m3: np.ndarray
    area_px_m2: np.ndarray
    volume_m3: float
    footprint_m2: float
    edge: np.ndarray
    gap_m3: float = 0.0
    gap_share_mean: float = 0.0
    profile_read: bool = False


def sphere_gap_fill(view_rad: float) -> float:
    """Share of the occluded gap behind a sphere resting on the plate that lies inside its
    envelope (the column under it down from the equator), seen at view_rad from the plane's
    normal. In a section through the sphere (r = 1) the line of sight grazes it at
    (cos t, 1 + sin t) and meets the plate (1 + sin t) tan t further on; the gap under it is
    (1 + sin t)^2 tan t / 2, and the envelope beyond the grazing point is
    (1 - cos t) + (t - sin t cos t) / 2. 0 seen from straight above, 0.28 at 30 degrees."""
    t = float(np.clip(view_rad, 1e-6, 1.5))
    gap = 0.5 * (1.0 + np.sin(t)) ** 2 * np.tan(t)
    return float(((1.0 - np.cos(t)) + 0.5 * (t - np.sin(t) * np.cos(t))) / gap)


def rounded_gap_share(view_rad: np.ndarray | float, arc_share: np.ndarray | float) -> np.ndarray:
    """Share of the occluded gap behind an edge that is food, for an edge profile that is a
    circular arc of radius r tangent to the line of sight at the contour (at height h above the
    plate); t is the line of sight's angle from the plane's normal, arc_share = r sin t / h >= 0.

    In the section through the edge the gap is the triangle under the line of sight,
    h^2 tan t / 2. Below the contour the arc turns vertical at height c = h - r sin t and a
    vertical wall goes on down to the plate (arc_share <= 1), or the arc meets the plate first,
    at phi0 with sin phi0 = -c / r (arc_share > 1, an edge steeper than a quarter circle: a
    cap's); the food in the gap is the column under the arc beyond the contour,
    c r (cos phi0 - cos t) + r^2 ((t - phi0) / 2 - (sin 2t - sin 2 phi0) / 4). A wall with a
    corner of radius r gives about arc_share, an arc down to the plate (arc_share 1) 2/3 as
    t -> 0, and a straight edge along the line of sight (arc_share -> inf) 1."""
    t = np.clip(np.asarray(view_rad, dtype=np.float64), 1e-4, 1.4)
    x = np.clip(np.asarray(arc_share, dtype=np.float64), 0.0, 1e6)
    st = np.sin(t)
    # per unit contour height: r = x / sin t, c = 1 - x
    r = x / st
    c = 1.0 - x
    with np.errstate(divide="ignore", invalid="ignore"):
        phi0 = np.arcsin(np.clip(np.where(r > 0, -c / np.where(r > 0, r, 1.0), 0.0), 0.0, 1.0))
    food = c * r * (np.cos(phi0) - np.cos(t)) + r**2 * ((t - phi0) / 2.0 - (np.sin(2.0 * t) - np.sin(2.0 * phi0)) / 4.0)
    return np.clip(food / (0.5 * np.tan(t)), 0.0, 1.0)


def edge_gap_share(
    z_m: np.ndarray, points_ab: np.ndarray, rays: np.ndarray, plane: Plane, inside: np.ndarray
) -> np.ndarray:
    """(h, w) share of the occluded gap that is food behind the nearest contour pixel of
    `inside`, read from the depth (rounded_gap_share).

    z_m : (h, w) heights above the reference, metres (NaN = unknown); points_ab : (h, w, 2) the
    surface points in the plane's frame (metres); rays : (h, w, 3) camera rays; inside : (h, w)
    bool, the item's pixels above the plate. At each contour pixel p (inside, with a neighbour
    outside) the seen profile is p and the two pixels inward of it along the outline's normal,
    in the section through them (horizontal run outward, height). A profile that curves down
    toward the edge is the circle through the three; it meets the line of sight (angle t from
    the normal) tangentially at height h = z_c + r sin t, and continues as in
    rounded_gap_share (arc_share r sin t / h; h <= 0: the arc reaches the plate in sight, so
    what the triangles hide there is food). A profile that is straight, curves up toward the
    edge, or whose circle would still be in sight of the next pixel outward ends at a corner:
    a wall below it (share 0). Pixels whose profile cannot be read (no two inward neighbours
    with heights, an edge facing the camera) keep 2/3, the share of an arc down to the plate."""
    h, w = inside.shape
    share = np.full((h, w), 2.0 / 3.0)
    if not inside.any() or inside.all():
        return share
    contour = inside & ~ndimage.binary_erosion(inside, structure=np.ones((3, 3), bool), border_value=1)
    sm = ndimage.gaussian_filter(inside.astype(np.float64), 1.5)
    gy, gx = np.gradient(sm)
    ys, xs = np.nonzero(contour)
    norm = np.hypot(gy[ys, xs], gx[ys, xs])
    good = norm > 1e-9
    # the 8-neighbour step nearest the inward normal
    sy = np.rint(np.where(good, gy[ys, xs] / np.where(good, norm, 1.0), 0.0)).astype(int)
    sx = np.rint(np.where(good, gx[ys, xs] / np.where(good, norm, 1.0), 0.0)).astype(int)
    good &= (sy != 0) | (sx != 0)
    pts = []
    for k in range(3):
        qy, qx = np.clip(ys + k * sy, 0, h - 1), np.clip(xs + k * sx, 0, w - 1)
        good &= inside[qy, qx] & np.isfinite(z_m[qy, qx])
        pts.append((points_ab[qy, qx], z_m[qy, qx]))
    run = pts[0][0] - pts[2][0]
    dist = np.hypot(run[:, 0], run[:, 1])
    good &= np.isfinite(dist) & (dist > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        u = run / dist[:, None]
        s = [np.sum((ab - pts[0][0]) * u, axis=1) for ab, _ in pts]  # outward run from p (<= 0)
        z = [zz for _, zz in pts]
        _, e1, e2 = plane.basis()
        r_ = rays[ys, xs]
        tan_t = ((r_ @ e1) * u[:, 0] + (r_ @ e2) * u[:, 1]) / -(r_ @ plane.normal)
    good &= np.isfinite(tan_t) & (tan_t > 1e-3)
    # convex toward the edge: the middle point lies above the chord of the outer two
    with np.errstate(divide="ignore", invalid="ignore"):
        chord = z[0] + (z[2] - z[0]) * (s[1] - s[0]) / (s[2] - s[0])
        bend = z[1] - chord
        # the circle through the three points (s_i, z_i): its centre solves two linear equations
        a11, a12 = 2 * (s[1] - s[0]), 2 * (z[1] - z[0])
        a21, a22 = 2 * (s[2] - s[0]), 2 * (z[2] - z[0])
        b1 = s[1] ** 2 - s[0] ** 2 + z[1] ** 2 - z[0] ** 2
        b2 = s[2] ** 2 - s[0] ** 2 + z[2] ** 2 - z[0] ** 2
        det = a11 * a22 - a12 * a21
        sc = (b1 * a22 - a12 * b2) / det
        zc = (a11 * b2 - a21 * b1) / det
        r = np.hypot(s[0] - sc, z[0] - zc)
        t = np.arctan(np.where(good, tan_t, 1e-3))
        h_c = zc + r * np.sin(t)
        x = r * np.sin(t) / h_c
        # where the arc leaves sight: tangent to the line of sight at h_c, or at the plate
        h_end = np.maximum(h_c, 0.0)
        s_end = np.where(h_c > 0, sc + r * np.cos(t), sc + np.sqrt(np.maximum(r**2 - zc**2, 0.0)))
        # the outer neighbour's ray at that height: the arc must end inward of it, or that
        # pixel would see the arc, not what lies beyond
        oy, ox = np.clip(ys - sy, 0, h - 1), np.clip(xs - sx, 0, w - 1)
        z_o = np.nan_to_num(z_m[oy, ox], nan=0.0)
        s_o = np.sum((points_ab[oy, ox] - pts[0][0]) * u, axis=1) - (h_end - z_o) * tan_t
    # an arc that would stay in sight past the outer neighbour's ray is not the edge's: the
    # profile breaks at a corner first
    convex = good & (bend > 0) & np.isfinite(x) & (s_end <= s_o)
    val = np.where(convex, np.where(h_c > 0, rounded_gap_share(t, np.where(convex, x, 1.0)), 1.0), 0.0)
    share_c = np.where(good, val, 2.0 / 3.0)
    grid = np.zeros((h, w))
    grid[ys, xs] = share_c
    _, (iy, ix) = ndimage.distance_transform_edt(~contour, return_indices=True)
    return grid[iy, ix]


def plane_points(z_pos_m: np.ndarray, rays: np.ndarray, plane: Plane) -> np.ndarray:
    """(h, w, 2) in-plane coordinates (metres) of the points at heights z_pos_m (h, w) above
    `plane` on the camera rays (h, w, 3)."""
    origin, e1, e2 = plane.basis()
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (z_pos_m - plane.offset_m) / (rays @ plane.normal)
    X = rays * t[..., None] - origin
    return np.stack([X @ e1, X @ e2], axis=-1)


def _tri_area(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Signed area of 2-D triangles; a, b, c : (..., 2)."""
    return 0.5 * ((b[..., 0] - a[..., 0]) * (c[..., 1] - a[..., 1]) - (b[..., 1] - a[..., 1]) * (c[..., 0] - a[..., 0]))


def pixel_volumes(
    z_m: np.ndarray,
    rays: np.ndarray,
    plane: Plane,
    boundary: np.ndarray,
    z_pos_m: np.ndarray | None = None,
    gap_fill: float = 0.0,
    inside: np.ndarray | None = None,
    reach_px: int = 2,
    gap_share: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Volume under the height field, shared out to the depth pixels (vertices).

    z_m : (h, w) heights to integrate, metres (NaN = unknown; triangles touching one are
        dropped); z_pos_m : (h, w) heights above `plane` that place each pixel's surface point
        on its ray (default z_m; differs when heights are taken above a reference surface
        other than the plane itself); rays : (h, w, 3) camera rays (z = 1);
    boundary : (h, w) bool, edge pixels of an item (triangles touching one that span more than
        their rays' footprint on the plane get the excess, the occluded gap, scaled by gap_fill;
        see the module notes);
    inside : (h, w) bool or None, the item's own pixels: when given, the edge triangles are
        instead those not wholly inside it and within reach_px of it (rounded items);
    gap_share : (h, w) or None, per pixel the share of the gap that is food (edge_gap_share),
        in place of gap_fill: a triangle takes its highest vertex's.
    Returns (vol_m3 (h, w), footprint_m2 (h, w), gap_m3 (h, w)): each triangle's volume,
    projected area and whole occluded gap's volume (the part counted and the part not),
    split equally among its three vertices.
    """
    d = plane.offset_m
    origin, e1, e2 = plane.basis()
    zp = z_m if z_pos_m is None else z_pos_m
    ab = plane_points(zp, rays, plane)
    X0 = plane.intersect_rays(rays, 0.0) - origin
    ab0 = np.stack([X0 @ e1, X0 @ e2], axis=-1)

    h, w = z_m.shape
    if inside is not None:
        # The sensor's smoothing spreads the gap behind an edge over the pixels within its
        # reach of the item: triangles there are edge triangles too.
        near_in = ndimage.binary_dilation(inside, iterations=reach_px) if inside.any() else inside
    vol = np.zeros((h, w))
    area = np.zeros((h, w))
    gap = np.zeros((h, w))
    corners = {
        "00": (slice(0, h - 1), slice(0, w - 1)),
        "01": (slice(0, h - 1), slice(1, w)),
        "10": (slice(1, h), slice(0, w - 1)),
        "11": (slice(1, h), slice(1, w)),
    }
    for tri in (("00", "01", "10"), ("11", "10", "01")):
        sl = [corners[k] for k in tri]
        A0 = _tri_area(ab0[sl[0]], ab0[sl[1]], ab0[sl[2]])
        sign = np.sign(A0)
        A = sign * _tri_area(ab[sl[0]], ab[sl[1]], ab[sl[2]])
        A0 = np.abs(A0)
        if inside is None:
            edge = boundary[sl[0]] | boundary[sl[1]] | boundary[sl[2]]
        else:
            n_in = inside[sl[0]].astype(int) + inside[sl[1]] + inside[sl[2]]
            edge = (near_in[sl[0]] | near_in[sl[1]] | near_in[sl[2]]) & (n_in < 3)
        # The rays' footprint on a plane at the triangle's highest vertex: central
        # projection onto parallel planes scales areas by the square of their distance.
        zs = np.stack([zp[s] for s in sl])
        zt = np.max(zs, axis=0)
        A0 = A0 * np.clip((d - zt) / d, 0.0, 1.0) ** 2
        fill = gap_fill
        if gap_share is not None:
            top = np.argmax(np.nan_to_num(zs, nan=-np.inf), axis=0)
            fill = np.choose(top, [gap_share[s] for s in sl])
        hidden = edge & (A > A0)
        zm = (z_m[sl[0]] + z_m[sl[1]] + z_m[sl[2]]) / 3.0
        g = np.where(hidden, (A - A0) * zm, 0.0)
        A = np.where(hidden, A0 + fill * (A - A0), A)
        v = A * zm
        ok = np.isfinite(v)
        v = np.where(ok, v, 0.0)
        a = np.where(ok, A, 0.0)
        g = np.where(ok, g, 0.0)
        v, a, g = v / 3.0, a / 3.0, g / 3.0
        for s in sl:
            vol[s] += v
            area[s] += a
            gap[s] += g
    return vol, area, gap


def integrate(
    k: int,
    label: str | None,
    field: HeightField,
    footprints: Footprints,
    support: Support,
    params: IntegralParams = IntegralParams(),
) -> Integral:
    """The integral stage for item k."""
    reach = footprints.ring_px
    # In a window around the item: its triangles, its edge band and the smoothing that
    # edge_gap_share reads the outline's direction from lie within it.
    win = Window.around(field.item_px | (field.own > 0), max(EDGE_READ_PX, reach + 1))
    item_px, height, rays = win.crop(field.item_px), win.crop(field.height_m), win.crop(support.rays)
    frac = win.crop(footprints.fractions[k])
    boundary = (frac > 1e-3) & (frac < 1 - 1e-3)
    boundary |= (item_px ^ ndimage.binary_erosion(item_px)) | (item_px ^ ndimage.binary_dilation(item_px))
    walled = label in params.walled
    gap_fill = 0.0 if walled else params.rounded_gap_fill
    if label in params.spheres:
        ray_c = rays[item_px].mean(axis=0)
        cos_view = abs(ray_c @ field.plane.normal) / np.linalg.norm(ray_c)
        gap_fill = sphere_gap_fill(float(np.arccos(cos_view)))
    band = support.plate_band_m
    above = None
    if walled:
        boundary |= (item_px ^ ndimage.binary_erosion(item_px, iterations=reach)) | (
            item_px ^ ndimage.binary_dilation(item_px, iterations=reach)
        )
        bare = item_px & np.isfinite(height) & (np.abs(height) < band)
        if bare.any():
            boundary |= ndimage.binary_dilation(bare, iterations=reach) & ndimage.binary_dilation(
                item_px, iterations=reach
            )
    else:
        above = item_px & np.isfinite(height) & (height >= band)
    share = None
    if label is None or label == GENERIC_FOOD:  # "food": detected, not named, so no class shape either
        ab = plane_points(win.crop(field.surface_m), rays, field.plane)
        share = edge_gap_share(height, ab, rays, field.plane, above)
    vol_px, area_px, gap_px = (
        win.paste(a, 0.0)
        for a in pixel_volumes(
            height,
            rays,
            field.plane,
            boundary,
            z_pos_m=win.crop(field.surface_m),
            gap_fill=gap_fill,
            inside=above,
            reach_px=reach,
            gap_share=share,
        )
    )
    # The sums run over the whole image, in the order they always did.
    gap = float((field.own * gap_px).sum())
    counted = gap_fill * gap if share is None else float((field.own * gap_px * win.paste(share, 0.0)).sum())
    return Integral(
        volume_px_m3=vol_px,
        area_px_m2=area_px,
        volume_m3=float((field.own * vol_px).sum()),
        footprint_m2=float((np.clip(footprints.fractions[k], 0, 1) * area_px).sum()),
        edge=win.paste(boundary, False),
        gap_m3=gap,
        gap_share_mean=counted / gap if gap > 0 else 0.0,
        profile_read=share is not None,
    )
