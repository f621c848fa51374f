"""Class-level shape priors for foods whose visible top hides an undercut.

Each prior turns what the camera sees (the height field's integral, the interior surface
points, the rays through the rgb outline) into a solid volume, from the shape of the food
class alone: no factor is fitted to a benchmark. `shape_prior` is the stage: the class's prior
(if it has one) replaces the height integral, and its relative sd joins the item's uncertainty.

A whole egg lying on its side is close to a prolate spheroid resting on the plate: semi-axes
a (along its length, horizontal) >= b = c, centre at height b. From above the camera sees the
upper half and, at a tilt, a little of one side; below the widest section (the equator) the
egg curves back in, and a height integral, which treats the space under the widest outline
as food, overstates the volume by a quarter (5/3 pi a b^2 instead of 4/3 pi a b^2). So the
spheroid is fitted to the visible surface points, in the plane frame, by least squares on
the normalised radial residual, and its closed-form volume is reported.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass

import cv2
import numpy as np
from scipy import ndimage
from scipy.optimize import least_squares

from core.camera import Intrinsics
from server.pipeline.align import area_fractions
from server.pipeline.depth import ConditionedDepth
from server.pipeline.footprint import Footprints
from server.pipeline.heights import HeightField
from server.pipeline.integral import Integral
from server.pipeline.masks import hull_points, outline_points
from server.pipeline.support import Plane, Support

MIN_POINTS = 12


@dataclass(frozen=True)
class ShapeEstimate:
    volume_m3: float
    relative_sd: float
    method: str
    params: tuple[float, ...] = ()


class RestingSpheroid:
    """Prolate spheroid lying on the plane (axis horizontal), fitted to its visible top.

    relative_sd: real eggs are not exact spheroids (one end is blunter); for the measured
    egg-shape index the spheroid's volume differs from the egg's by a few percent, and the
    fit to 1-2 mm noisy depth adds about as much, so 5 % is used.
    """

    method = "spheroid_prior"
    volume_kind = "solid"  # the pieces' own volume: the air under and between them is taken out
    relative_sd = 0.05
    solid_to_envelope = 4.0 / 5.0
    max_disagreement = 0.3
    # The envelope ratio carries the height integral's own error (smoothing, tilt): 10 %.
    fallback_relative_sd = 0.10

    def _fallback(self, height_integral_m3: float) -> ShapeEstimate | None:
        if height_integral_m3 <= 0:
            return None
        return ShapeEstimate(
            volume_m3=self.solid_to_envelope * height_integral_m3,
            relative_sd=self.fallback_relative_sd,
            method="spheroid_envelope_ratio",
        )

    def estimate(
        self, points_m: np.ndarray, plane: Plane, height_integral_m3: float, outline_rays: np.ndarray | None = None, **_
    ) -> ShapeEstimate | None:
        """points_m : (N, 3) camera-frame points of the item's interior (metres);
        outline_rays : (M, 3) camera-frame rays through the item's outline in the RGB image.

        The outline is the sharpest evidence there is (RGB pixels are 4x finer than depth
        pixels, and unaffected by the depth sensor's smoothing): every outline ray must graze
        the spheroid, i.e. pass at normalised distance 1 from its centre.
        """
        p = np.asarray(points_m, dtype=np.float64).reshape(-1, 3)
        if len(p) < MIN_POINTS:
            return self._fallback(height_integral_m3)
        origin, e1, e2 = plane.basis()
        q = p - origin
        x, y, z = q @ e1, q @ e2, q @ plane.normal
        keep = z > 0.002
        if keep.sum() < MIN_POINTS:
            return self._fallback(height_integral_m3)
        x, y, z = x[keep], y[keep], z[keep]
        zmax = float(np.percentile(z, 95))
        # Initial guess: centre and orientation from the height-weighted footprint.
        wts = z / z.sum()
        cx, cy = float(wts @ x), float(wts @ y)
        cov = np.cov(np.stack([x - cx, y - cy]), aweights=wts)
        evals, evecs = np.linalg.eigh(cov)
        phi0 = float(np.arctan2(evecs[1, 1], evecs[0, 1]))
        b0 = zmax / 2.0
        a0 = max(2.0 * np.sqrt(max(evals[1], 1e-8)), b0)

        cam = -origin  # camera centre relative to the plane origin
        cam_p = np.array([cam @ e1, cam @ e2, cam @ plane.normal])
        if outline_rays is not None and len(outline_rays):
            r = np.asarray(outline_rays, dtype=np.float64).reshape(-1, 3)
            dirs = np.stack([r @ e1, r @ e2, r @ plane.normal], axis=1)
        else:
            dirs = np.zeros((0, 3))

        def resid(prm):
            x0, y0, phi, a, b = prm
            c, s = np.cos(phi), np.sin(phi)
            xr = c * (x - x0) + s * (y - y0)
            yr = -s * (x - x0) + c * (y - y0)
            rho = np.sqrt((xr / a) ** 2 + (yr / b) ** 2 + ((z - b) / b) ** 2)
            out = [(rho - 1.0) * b]
            if len(dirs):
                # Rotate into the spheroid's axes and scale to the unit sphere.
                o = cam_p - np.array([x0, y0, b])
                rot = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
                inv = np.array([1.0 / a, 1.0 / b, 1.0 / b])
                q0 = (rot @ o) * inv
                dq = (dirs @ rot.T) * inv
                dist = np.linalg.norm(np.cross(q0, dq), axis=1) / np.linalg.norm(dq, axis=1)
                out.append((dist - 1.0) * b)
            return np.concatenate(out)

        x0 = np.array([cx, cy, phi0, a0, b0])
        lo = np.array([cx - 0.05, cy - 0.05, phi0 - np.pi, 0.003, 0.003])
        hi = np.array([cx + 0.05, cy + 0.05, phi0 + np.pi, 0.15, 0.1])
        try:
            sol = least_squares(resid, x0, bounds=(lo, hi), loss="soft_l1", f_scale=0.002)
        except (ValueError, np.linalg.LinAlgError):
            return self._fallback(height_integral_m3)
        if not sol.success:
            return self._fallback(height_integral_m3)
        if sol.x[3] < sol.x[4]:
            # An oblate fit means the long axis is vertical; that is not an egg on its side.
            return self._fallback(height_integral_m3)
        v = 4.0 / 3.0 * np.pi * sol.x[3] * sol.x[4] ** 2
        # Seen from above, a resting spheroid's envelope is 5/4 of its solid, whatever its
        # size: the envelope ratio is the fallback, and a fit far from it (few surface points
        # under many holes) is not trusted.
        ratio_v = self.solid_to_envelope * height_integral_m3
        if not np.isfinite(v) or v <= 0 or (ratio_v > 0 and abs(v / ratio_v - 1.0) > self.max_disagreement):
            return self._fallback(height_integral_m3)
        return ShapeEstimate(
            volume_m3=float(v), relative_sd=self.relative_sd, method=self.method, params=tuple(float(t) for t in sol.x)
        )


class RestingSpheres:
    """Small spheres on the plate (chickpeas, peas): one layer, or a heap of them.

    The pieces are too small for the depth sensor to resolve (a chickpea spans about three
    depth pixels), so the height field is their envelope. For one layer, seen from above,
    each sphere's column reaches down from its equator, pi r^2 * r + (2/3) pi r^3 =
    (5/3) pi r^3, where the solid is (4/3) pi r^3: the solid is 4/5 of the envelope. A heap
    several pieces deep is a random loose packing of spheres, whose solid fraction is 0.555
    (Onoda and Liniger, Phys. Rev. Lett. 64, 1990); poured heaps settle no denser than ~0.58.
    Between the two the fraction is blended linearly in the envelope's mean height (weighted
    by volume), from half a piece (one layer) to two pieces deep (a heap). The piece diameter
    is the class's: chickpeas are 8-11 mm, 9.5 mm is used.

    relative_sd: packings of poured spheres range 0.55-0.60 and the heap's surface adds
    undercuts: 8 %.
    """

    method = "spheres_prior"
    volume_kind = "solid"  # the pieces' own volume: the air under and between them is taken out
    relative_sd = 0.08
    single_layer = 4.0 / 5.0
    heap = 0.555
    piece_diameter_m = 0.0095

    def estimate(
        self, points_m, plane, height_integral_m3, outline_rays=None, *, footprint=None, **_
    ) -> ShapeEstimate | None:
        if height_integral_m3 <= 0:
            return None
        if footprint is None:
            return None
        # The envelope's mean height weighted by its volume, sum(h^2 a) / sum(h a): the blend
        # applies to the volume, and plate pixels inside a loose mask (h = 0) do not dilute it.
        h = np.clip(footprint["height_m"], 0.0, None)
        ha = float((h * footprint["area_m2"]).sum())
        if ha <= 0:
            return None
        mean_h = float((h * h * footprint["area_m2"]).sum()) / ha
        d = self.piece_diameter_m
        t = float(np.clip((mean_h - 0.5 * d) / (1.5 * d), 0.0, 1.0))
        frac = (1.0 - t) * self.single_layer + t * self.heap
        return ShapeEstimate(
            volume_m3=frac * height_integral_m3, relative_sd=self.relative_sd, method=self.method, params=(mean_h, frac)
        )


class FloretsOnStems:
    """Broccoli: dome-shaped crowns on short stems.

    From above the camera sees the crowns; under each crown, hidden, is its stem, so a height
    integral counts the whole column under the crown, pi Rc^2 hs, which is mostly air. Each
    crown is found in the footprint (traced from the sharp rgb outline onto the plane at rim
    height) as a maximum of the distance to the footprint's edge, which is its radius Rc. A
    crown is a dome on the stem's top, z = hs + Hc sqrt(1 - (r/Rc)^2); both the stem height
    hs and the crown height Hc are fitted to the crown's interior depth points (r < 0.7 Rc,
    where the sensor's smoothing across the crown's edge has not reached) by linear least
    squares, Hc held to a dome between a third of and once its radius (a flat cap to a
    hemisphere: the geometric range of a dome, not of any sample of florets); the crown's
    centre is refitted to its own points first, since at a tilt the footprint traced at one
    height sits off the dome's axis. The hidden
    column, pi Rc^2 hs per floret, is subtracted from the height integral.

    The stem inside that column cannot be seen and no published floret proportions are at
    hand, so it is counted as nothing: a lower bound of the food in the column, short by the
    stem's volume, (stem radius / Rc)^2 of the column (about 5-15 % of a floret for stems a
    quarter to a third of the crown's radius).

    relative_sd: the crown-height fit on 3 mm depth pixels and the uncounted stem: the RMS error
    of this prior on exact-depth simulator captures (bench.volume_accuracy --profiles ideal, on a
    seed the benchmark does not use), less the height integral's own error in quadrature.
    """

    method = "florets_prior"
    volume_kind = "solid"  # the pieces' own volume: the air under and between them is taken out
    relative_sd = 0.11
    crown_height_bounds = (1.0 / 3.0, 1.0)  # Hc / Rc: a flat cap to a hemisphere
    grid_m = 0.001

    def estimate(
        self, points_m, plane, height_integral_m3, outline_rays=None, *, heights_m=None, mask_rays=None, **_
    ) -> ShapeEstimate | None:
        """points_m : (N, 3) interior surface points, heights_m : (N,) their heights above the
        reference surface; mask_rays : (M, 3) rays through the item's rgb mask pixels."""
        if heights_m is None or mask_rays is None or len(points_m) < MIN_POINTS or height_integral_m3 <= 0:
            return None
        origin, e1, e2 = plane.basis()
        q = np.asarray(points_m, dtype=np.float64) - origin
        px, py = q @ e1, q @ e2
        hz = np.asarray(heights_m, dtype=np.float64)
        cam_xy = np.array([-origin @ e1, -origin @ e2])  # the camera's foot on the plane
        h_rim = 0.5 * float(np.percentile(hz, 90))
        lo, hi = self.crown_height_bounds
        fits = []
        for _ in range(2):  # the rim height places the footprint; refine it once
            florets = self._florets(mask_rays, plane, origin, e1, e2, h_rim)
            fits = []
            for cx, cy, rc in florets:
                cx, cy = self._recentre(px, py, hz, cx, cy, rc, cam_xy)
                r = np.hypot(px - cx, py - cy) / rc
                sel = r < 0.7
                if sel.sum() < 6:
                    continue
                g = np.sqrt(1.0 - r[sel] ** 2)
                z = hz[sel]
                # z = hs + Hc g: least squares, then Hc clipped to its bounds and hs refitted.
                A = np.column_stack([np.ones(len(g)), g])
                (hs, hc), *_ = np.linalg.lstsq(A, z, rcond=None)
                hc = float(np.clip(hc, lo * rc, hi * rc))
                hs = float(np.mean(z - hc * g))
                fits.append((rc, float(np.clip(hs, 0.0, hz.max())), hc))
            if not fits:
                return None
            h_rim = float(np.mean([f[1] for f in fits]))
        hidden = sum(np.pi * rc**2 * hs for rc, hs, _ in fits)
        v = height_integral_m3 - hidden
        if not np.isfinite(v) or v <= 0:
            return None
        return ShapeEstimate(
            volume_m3=float(v),
            relative_sd=self.relative_sd,
            method=self.method,
            params=tuple(x for f in fits for x in f),
        )

    def _recentre(self, px, py, hz, cx, cy, rc, cam_xy):
        """The crown's centre refitted to its own surface points. At a tilt the footprint
        traced at one height sits off the dome's axis along the line of sight (its near side
        is seen lower down), so the centre moves along that horizontal direction only, by at
        most 0.3 Rc, and keeps its place when the crown is under the camera."""
        u = np.array([cx, cy]) - cam_xy
        if np.hypot(*u) < 1e-6:
            return cx, cy
        u = u / np.hypot(*u)
        near = np.hypot(px - cx, py - cy) < 0.9 * rc
        if near.sum() < 8:
            return cx, cy
        x, y, z = px[near], py[near], hz[near]
        lo, hi = self.crown_height_bounds

        def resid(p):
            r2 = ((x - cx - p[0] * u[0]) ** 2 + (y - cy - p[0] * u[1]) ** 2) / rc**2
            return p[1] + p[2] * np.sqrt(np.clip(1.0 - r2, 0.0, None)) - z

        bounds = ([-0.3 * rc, 0.0, lo * rc], [0.3 * rc, float(z.max()) + 1e-4, hi * rc])
        p0 = np.clip([0.0, max(float(z.min()), 0.0), 0.5 * (lo + hi) * rc], bounds[0], bounds[1])
        try:
            sol = least_squares(resid, p0, bounds=bounds, loss="soft_l1", f_scale=0.002)
        except ValueError:
            return cx, cy
        if not sol.success:
            return cx, cy
        return float(cx + sol.x[0] * u[0]), float(cy + sol.x[0] * u[1])

    def _florets(self, mask_rays, plane, origin, e1, e2, h_rim):
        """(cx, cy, Rc) in plane metres of each crown in the footprint at height h_rim."""
        X = plane.intersect_rays(mask_rays, h_rim)
        X = X[np.all(np.isfinite(X), axis=1)] - origin
        if len(X) < 10:
            return []
        gx, gy = X @ e1, X @ e2
        x0, y0 = gx.min() - 0.005, gy.min() - 0.005
        nx = int((gx.max() - x0) / self.grid_m) + 6
        ny = int((gy.max() - y0) / self.grid_m) + 6
        grid = np.zeros((ny, nx), bool)
        grid[((gy - y0) / self.grid_m).astype(int), ((gx - x0) / self.grid_m).astype(int)] = True
        grid = ndimage.binary_closing(grid, iterations=2)
        grid = ndimage.binary_fill_holes(grid)
        dt = ndimage.distance_transform_edt(grid) * self.grid_m
        peaks = (dt == ndimage.maximum_filter(dt, size=5)) & (dt > 0.006)
        cand = sorted(zip(dt[peaks], *np.nonzero(peaks)), reverse=True)
        out = []
        for r, iy, ix in cand:
            cx, cy = x0 + (ix + 0.5) * self.grid_m, y0 + (iy + 0.5) * self.grid_m
            if all(np.hypot(cx - ox, cy - oy) > 0.8 * (r + orr) for ox, oy, orr in out):
                out.append((cx, cy, float(r)))
        return out


class SticksInLayers:
    """French fries: sticks of square section s lying flat, in layers that cross each other.

    A stick of an upper layer rests on sticks of the layer below and bridges the gaps between
    them; the camera sees its top and counts the whole column under it. If every layer below
    covers a share phi of the area, a column whose top is at height h holds h / s - 1 lower
    layers and (1 - phi)(h - s) of air. Every column of the food's area A holds the bottom
    stick at least, so the air is (1 - phi)(V - s A), with V the height integral and A the
    food's area from the rgb footprint; it is subtracted from V. The form is linear in the
    heights, so the sensor's smoothing, which keeps their integral, does not bias it.

    s is the class's stick section, not a measurement (on depth pixels of 3 mm a stick is
    three pixels wide and its measured height is smoothed): 9.5 mm, the 3/8-inch regular
    straight cut (fries are sold 1/4-3/8 inch square; the Codex standard for quick-frozen
    french fried potatoes, CXS 114-1981, classes 5-8 mm as shoestring and 8-15 mm as medium
    cut). phi is measured where the lowest layer is visible (heights below 1.5 s): its
    area over its area plus the plate seen between sticks inside the pile's outline.

    relative_sd: phi under the upper layers is assumed equal to phi where it is visible, and
    the section varies by +-20 %: 10 %.
    """

    method = "layered_sticks_prior"
    volume_kind = "solid"  # the pieces' own volume: the air under and between them is taken out
    relative_sd = 0.10
    section_m = 0.0095

    def estimate(
        self, points_m, plane, height_integral_m3, outline_rays=None, *, footprint=None, **_
    ) -> ShapeEstimate | None:
        """footprint : dict with 'height_m' (n,), 'area_m2' (n,), 'frac' (n,) for the depth
        pixels the item owns, and 'plate_in_hull_m2', the plate seen inside its convex outline."""
        if footprint is None or height_integral_m3 <= 0:
            return None
        h, a, f = footprint["height_m"], footprint["area_m2"], np.clip(footprint["frac"], 0.0, 1.0)
        s_m = self.section_m
        low = h < 1.5 * s_m
        a_low = float((a * f)[low].sum())
        plate = float(footprint["plate_in_hull_m2"])
        phi = a_low / max(a_low + plate, 1e-12)
        # Heights above the bottom stick: the envelope less one section over the food's area.
        # Clipping each smoothed height instead, max(h - s, 0), misses the tops that the
        # sensor's smoothing spreads below s.
        above = max(float((h * a).sum()) - s_m * float((a * f).sum()), 0.0)
        v = height_integral_m3 - (1.0 - phi) * above
        if not np.isfinite(v) or v <= 0:
            return None
        return ShapeEstimate(
            volume_m3=float(v), relative_sd=self.relative_sd, method=self.method, params=(s_m, above, phi)
        )


_PRIORS = {
    "egg": RestingSpheroid(),
    "chickpeas": RestingSpheres(),
    "broccoli": FloretsOnStems(),
    "french_fries": SticksInLayers(),
}


def prior_for(label: str | None):
    """The shape prior for a class name, or None (plain height integral)."""
    return _PRIORS.get(label) if label else None


@dataclass(frozen=True)
class Shaped:
    """The shape stage's volume: volume_m3 (before the depth-scale correction), the prior's
    relative sd (0 for the plain height integral), the method, what the volume is (a prior's
    volume_kind; None for the food as it lies, volume_kind.py) and why a prior was not used."""

    volume_m3: float
    relative_sd: float
    method: str
    volume_kind: str | None = None
    warnings: tuple[str, ...] = ()


class _Footprint(Mapping):
    """The item's depth pixels as the priors read them (height_m, area_m2, frac per owned pixel,
    plate_in_hull_m2), each computed on first use: only the fries prior needs the hull."""

    def __init__(self, field: HeightField, integral: Integral, frac: np.ndarray, mask, depth, rgb) -> None:
        self._own = (field.own > 0) & np.isfinite(field.height_m)
        self._field, self._integral, self._frac = field, integral, frac
        self._mask, self._depth, self._rgb = mask, depth, rgb
        self._cache: dict[str, object] = {}

    def _compute(self, key: str):
        own = self._own
        if key == "height_m":
            return self._field.height_m[own]
        if key == "area_m2":
            return self._integral.area_px_m2[own]
        if key == "frac":
            return self._frac[own]
        if key == "plate_in_hull_m2":
            return plate_in_hull_m2(self._mask, self._frac, self._integral.area_px_m2, self._depth, self._rgb)
        raise KeyError(key)

    def __getitem__(self, key: str):
        if key not in self._cache:
            self._cache[key] = self._compute(key)
        return self._cache[key]

    def __iter__(self) -> Iterator[str]:
        return iter(("height_m", "area_m2", "frac", "plate_in_hull_m2"))

    def __len__(self) -> int:
        return 4


def plate_in_hull_m2(
    mask: np.ndarray, frac: np.ndarray, area_px: np.ndarray, depth: Intrinsics, rgb: Intrinsics
) -> float:
    """Area (m^2) of the plate seen inside an item's convex outline, between its pieces.

    mask : (H, W) bool rgb mask; frac : (h, w) the item's area fraction per depth pixel;
    area_px : (h, w) plane-frame area of each depth pixel (m^2)."""
    m = np.asarray(mask, dtype=np.uint8)
    pts = hull_points(m)
    if pts is None:
        return 0.0
    hull = np.zeros_like(m)
    cv2.fillConvexPoly(hull, pts, 1)
    hull_frac = area_fractions(hull.astype(bool), depth, rgb)
    return float(np.sum(np.clip(hull_frac - frac, 0.0, 1.0) * area_px))


def outline_rays(mask: np.ndarray, rgb: Intrinsics, max_points: int = 200) -> np.ndarray:
    """(M, 3) camera rays (z = 1) through the outer outline of an rgb mask (keeping points up to
    the image's last pixel), at most about max_points of them."""
    p = outline_points(mask, edge_margin_px=0)
    p = p[:: max(1, len(p) // max_points)]
    return rgb.rays_through(p[:, 0], p[:, 1])


def shape_prior(
    k: int,
    label: str | None,
    mask: np.ndarray,
    field: HeightField,
    integral: Integral,
    footprints: Footprints,
    cond: ConditionedDepth,
    support: Support,
    depth: Intrinsics,
    rgb: Intrinsics,
) -> Shaped:
    """The shape stage for item k: its class's prior, else the plain height integral.

    mask : (H, W) bool, the item's rgb mask."""
    prior = prior_for(label)
    if prior is None:
        return Shaped(integral.volume_m3, 0.0, "height_integral")
    frac = footprints.fractions[k]
    # Interior points only: the sensor smooths heights within ~2 pixels of the edge.
    win = field.window  # holds the item with room around it: the distances in it are the image's
    inner = win.paste(ndimage.distance_transform_edt(win.crop(field.item_px)) >= 2.5, False)
    sel = inner & cond.valid
    if sel.sum() < MIN_POINTS:
        sel = (frac >= 0.999) & cond.valid
    vm, um = np.nonzero(np.asarray(mask, dtype=bool)[::2, ::2])  # every other rgb pixel is plenty
    est = prior.estimate(
        support.points_m[sel],
        field.plane,
        integral.volume_m3,
        outline_rays=outline_rays(mask, rgb),
        heights_m=field.height_m[sel],
        mask_rays=rgb.rays_through(2 * um, 2 * vm),
        footprint=_Footprint(field, integral, frac, mask, depth, rgb),
    )
    if est is None:
        warning = f"the {label} shape prior did not fit the visible surface: plain height integral used"
        return Shaped(integral.volume_m3, 0.0, "height_integral", None, (warning,))
    return Shaped(est.volume_m3, est.relative_sd, est.method, prior.volume_kind)
