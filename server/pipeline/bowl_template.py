"""A bowl's interior as a surface of revolution: capacity, levels, and the surface itself.

Bowl frame: origin at the bottom centre of the interior, z up along the bowl's axis, millimetres.
The interior is the profile (radius, height) revolved about z; the profile runs from the bottom
centre (0, 0) to the rim (R, H), and both radius and height never decrease along it (no
undercuts: every wall point is seen from above the rim, and a fill level is one circle). A
flat bottom is the part with height 0.

Between vertices the profile is straight, so each segment revolves into a cone frustum and
every volume here is an exact sum of frustums; a smooth profile is passed as a dense polyline
(`from_curve`), which converges on the smooth volume as the square of the spacing.

    BowlTemplate(radius_mm, height_mm)       validated, immutable
      .diameter_mm .depth_mm .capacity_ml
      .volume_ml(height_mm)                  fill volume up to a level (vectorised)
      .height_mm_for(volume_ml)              its inverse (vectorised, exact per frustum)
      .volume_below_plane_ml(normal, offset)  fill volume under a tilted level (a hand-held bowl)
      .level_curve_mm(normal, offset)        where that level meets the interior surface
      .plane_offset_for_volume(normal, v)    the tilted level that holds a volume (its inverse)
      .radius_mm_at(height_mm)               the level's circle
      .wall_height_mm(radius_mm)             interior surface height over a radius
      .levels(step_mm) / .volume_levels(step_ml)
      .surface_points(n_azimuth, n_profile)  the revolved interior, (n_profile, n_azimuth, 3)
      .intersect_rays(origins, dirs)         first hit of rays with the interior
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from core.errors import InvalidInput

MM3_PER_ML = 1000.0
# Decreases of radius or height along a measured profile up to this size are measurement
# noise and are flattened; larger ones are an undercut or an outward-curled rim.
_MONOTONE_TOL_MM = 0.5


@dataclass(frozen=True)
class BowlTemplate:
    """The interior profile of one bowl.

    radius_mm, height_mm : (K,) float64, K >= 2, from the bottom centre (0, 0) to the rim,
        both non-decreasing, millimetres in the bowl frame.
    """

    radius_mm: np.ndarray
    height_mm: np.ndarray
    _cum_ml: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        r = np.asarray(self.radius_mm, dtype=np.float64).reshape(-1)
        z = np.asarray(self.height_mm, dtype=np.float64).reshape(-1)
        if r.shape != z.shape or r.size < 2:
            raise InvalidInput(
                f"a bowl profile needs at least two (radius, height) points of equal count, got {r.size} and {z.size}"
            )
        if not (np.all(np.isfinite(r)) and np.all(np.isfinite(z))):
            raise InvalidInput("a bowl profile must be finite numbers (got NaN or infinity)")
        if abs(r[0]) > 1e-6 or abs(z[0]) > 1e-6:
            raise InvalidInput(
                f"a bowl profile starts at the bottom centre (0, 0), got ({r[0]:.3g}, {z[0]:.3g}) mm: "
                "give heights above the bottom and radii from the axis"
            )
        for name, v in (("radius", r), ("height", z)):
            drop = np.maximum.accumulate(v) - v
            if drop.max() > _MONOTONE_TOL_MM:
                raise InvalidInput(
                    f"the bowl profile's {name} decreases by {drop.max():.1f} mm along it: bowls whose wall "
                    "leans inwards or whose rim curls outwards and down are not supported"
                )
        r, z = np.maximum.accumulate(r), np.maximum.accumulate(z)
        if r[-1] <= 0 or z[-1] <= 0:
            raise InvalidInput(f"a bowl needs a positive rim radius and depth, got {r[-1]:.3g} and {z[-1]:.3g} mm")
        r.flags.writeable = False
        z.flags.writeable = False
        object.__setattr__(self, "radius_mm", r)
        object.__setattr__(self, "height_mm", z)
        dz = np.diff(z)
        seg = np.pi * dz * (r[:-1] ** 2 + r[:-1] * r[1:] + r[1:] ** 2) / 3.0 / MM3_PER_ML
        cum = np.concatenate([[0.0], np.cumsum(seg)])
        cum.flags.writeable = False
        object.__setattr__(self, "_cum_ml", cum)

    # ------------------------------------------------------------------ construction

    @classmethod
    def from_curve(cls, radius_mm: np.ndarray, height_mm: np.ndarray, spacing_mm: float = 0.5) -> BowlTemplate:
        """A template from a smooth curve given by samples (from the bottom centre to the rim),
        resampled to a polyline every ``spacing_mm`` of arc length (vertices kept at both ends)."""
        r = np.asarray(radius_mm, dtype=np.float64).reshape(-1)
        z = np.asarray(height_mm, dtype=np.float64).reshape(-1)
        if r.size < 2 or r.shape != z.shape:
            raise InvalidInput("a bowl curve needs at least two (radius, height) samples of equal count")
        s = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(r), np.diff(z)))])
        n = max(int(np.ceil(s[-1] / spacing_mm)), 1)
        si = np.linspace(0.0, s[-1], n + 1)
        return cls(np.interp(si, s, r), np.interp(si, s, z))

    @classmethod
    def from_profile_json(cls, profile: list[dict]) -> BowlTemplate:
        """From API.md's ``profile`` list of {"radius_mm", "height_mm"}."""
        pts = np.array([[p["radius_mm"], p["height_mm"]] for p in profile], dtype=np.float64).reshape(-1, 2)
        return cls(pts[:, 0], pts[:, 1])

    # ------------------------------------------------------------------ figures

    @property
    def diameter_mm(self) -> float:
        return float(2.0 * self.radius_mm[-1])

    @property
    def rim_radius_mm(self) -> float:
        return float(self.radius_mm[-1])

    @property
    def depth_mm(self) -> float:
        return float(self.height_mm[-1])

    @property
    def capacity_ml(self) -> float:
        return float(self._cum_ml[-1])

    @property
    def flat_radius_mm(self) -> float:
        """Radius of the flat bottom (0 for a round bottom)."""
        return float(self.radius_mm[self.height_mm <= 1e-9].max())

    def radius_mm_at(self, height_mm: np.ndarray | float) -> np.ndarray:
        """Radius of the level circle at each height (clipped to [0, depth]); at height 0 the
        flat bottom's radius."""
        h = np.clip(np.asarray(height_mm, dtype=np.float64), 0.0, self.depth_mm)
        z, r = self.height_mm, self.radius_mm
        i = np.clip(np.searchsorted(z, h, side="right") - 1, 0, len(z) - 2)
        dz = z[i + 1] - z[i]
        t = np.where(dz > 0, (h - z[i]) / np.where(dz > 0, dz, 1.0), 1.0)
        return r[i] + t * (r[i + 1] - r[i])

    def wall_height_mm(self, radius_mm: np.ndarray | float) -> np.ndarray:
        """Height of the interior surface above the bottom at each radius; NaN beyond the rim."""
        q = np.asarray(radius_mm, dtype=np.float64)
        r, z = self.radius_mm, self.height_mm
        # where the radius is constant (a vertical wall) the surface height is the highest
        # point at that radius, which np.interp over a non-decreasing r would not pick
        i = np.clip(np.searchsorted(r, q, side="left"), 1, len(r) - 1)
        dr = r[i] - r[i - 1]
        t = np.where(dr > 0, (q - r[i - 1]) / np.where(dr > 0, dr, 1.0), 1.0)
        out = z[i - 1] + t * (z[i] - z[i - 1])
        out = np.where(q <= r[0], 0.0, out)
        return np.where(q > r[-1] + 1e-9, np.nan, out)

    def volume_ml(self, height_mm: np.ndarray | float) -> np.ndarray:
        """Interior volume (mL) below a level at ``height_mm`` above the bottom (clipped to
        [0, depth]): the frustums below it plus the part of the one it cuts."""
        h = np.clip(np.asarray(height_mm, dtype=np.float64), 0.0, self.depth_mm)
        z, r = self.height_mm, self.radius_mm
        i = np.clip(np.searchsorted(z, h, side="right") - 1, 0, len(z) - 2)
        r_h = self.radius_mm_at(h)
        part = np.pi * (h - z[i]) * (r[i] ** 2 + r[i] * r_h + r_h**2) / 3.0 / MM3_PER_ML
        return self._cum_ml[i] + part

    def height_mm_for(self, volume_ml: np.ndarray | float) -> np.ndarray:
        """The level (mm above the bottom) that holds ``volume_ml``; volumes are clipped to
        [0, capacity]. Exact: within a frustum the volume is a cubic in the radius."""
        v = np.clip(np.asarray(volume_ml, dtype=np.float64), 0.0, self.capacity_ml)
        z, r, cum = self.height_mm, self.radius_mm, self._cum_ml
        # segments with dz = 0 hold no volume: search over the strictly rising ones
        i = np.clip(np.searchsorted(cum, v, side="right") - 1, 0, len(z) - 2)
        while True:  # step past flat segments (equal cumulative volume)
            flat = (z[i + 1] - z[i] <= 0) & (i < len(z) - 2)
            if not np.any(flat):
                break
            i = np.where(flat, i + 1, i)
        dz = z[i + 1] - z[i]
        k = np.where(dz > 0, (r[i + 1] - r[i]) / np.where(dz > 0, dz, 1.0), 0.0)  # dr/dz
        rem = (v - cum[i]) * MM3_PER_ML  # mm^3 inside segment i
        r0 = r[i]
        with np.errstate(divide="ignore", invalid="ignore"):
            # pi * ((r0 + k t)^3 - r0^3) / (3 k) = rem
            t_cone = (np.cbrt(r0**3 + 3.0 * k * rem / np.pi) - r0) / k
            t_cyl = rem / (np.pi * r0**2)
        t = np.where(np.abs(k) > 1e-12, t_cone, t_cyl)
        t = np.where(np.isfinite(t), t, 0.0)
        return np.clip(z[i] + np.clip(t, 0.0, np.maximum(dz, 0.0)), 0.0, self.depth_mm)

    def volume_below_plane_ml(self, normal: np.ndarray, offset_mm: float, n_radii: int = 2000) -> float:
        """Interior volume (mL) below the plane ``normal . p = offset_mm`` (bowl frame, mm;
        ``normal`` pointing up, normal[2] > 0), up to the rim: a liquid in a tilted bowl.

        In columns over the rim's disc: a column at (r, theta) holds the liquid from the wall's
        height w(r) up to the plane or the rim, whichever is lower. Its integral over theta has
        a closed form (the plane's height is linear in cos theta), the one over r is a
        trapezoid sum on ``n_radii`` radii; an upright plane gives ``volume_ml`` to 1e-5.
        """
        n = np.asarray(normal, dtype=np.float64).reshape(3)
        n = n / np.linalg.norm(n)
        if n[2] <= 0.05:
            raise InvalidInput("a liquid's level must face up in the bowl (its normal within 87 degrees of the axis)")
        R, H = self.rim_radius_mm, self.depth_mm
        r = np.linspace(0.0, R, n_radii)
        w = np.minimum(self.wall_height_mm(r), H)
        b = np.hypot(n[0], n[1]) * r / n[2]  # the plane's rise across the column's circle
        z0 = offset_mm / n[2]  # the plane's height on the axis
        ring = _above_cosine(z0 - w, b) - _above_cosine(np.full_like(r, z0 - H), b)
        return float(np.trapezoid(r * ring, r) / MM3_PER_ML)

    def plane_offset_for_volume(self, normal: np.ndarray, volume_ml: float) -> float | None:
        """The offset c of the plane ``normal . p = c`` (bowl frame) below which the interior holds
        ``volume_ml``; None when the bowl tilted so cannot hold it (the plane would pass above the
        rim's lowest point). Bisection: the volume grows with c."""
        n = np.asarray(normal, dtype=np.float64).reshape(3)
        n = n / np.linalg.norm(n)
        s = float(np.hypot(n[0], n[1]))
        lo, hi = -s * self.rim_radius_mm, n[2] * self.depth_mm - s * self.rim_radius_mm  # empty .. brimful
        if volume_ml > self.volume_below_plane_ml(n, hi) or volume_ml < 0:
            return None
        for _ in range(40):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if self.volume_below_plane_ml(n, mid, 500) < volume_ml else (lo, mid)
        return 0.5 * (lo + hi)

    def level_curve_mm(self, normal: np.ndarray, offset_mm: float, n_azimuth: int = 180) -> np.ndarray:
        """(n_azimuth, 3) points (bowl frame, mm) where the plane ``normal . p = offset_mm`` meets
        the interior surface, one per azimuth: the first crossing along each meridian from the
        bottom centre (the rim's point where the plane passes above it, the centre where the
        plane is below it). An upright plane gives the level's circle."""
        n = np.asarray(normal, dtype=np.float64).reshape(3)
        n = n / np.linalg.norm(n)
        a = np.linspace(0.0, 2 * np.pi, n_azimuth, endpoint=False)
        r, z = self.radius_mm, self.height_mm
        g = (n[0] * np.cos(a)[:, None] + n[1] * np.sin(a)[:, None]) * r[None, :] + n[2] * z[None, :] - offset_mm
        above = g >= 0
        k = np.where(above.any(axis=1), np.argmax(above, axis=1), len(r) - 1)
        k = np.maximum(k, 1)
        rows = np.arange(n_azimuth)
        g0, g1 = g[rows, k - 1], g[rows, k]
        f = np.clip(np.where(g1 != g0, -g0 / np.where(g1 != g0, g1 - g0, 1.0), 1.0), 0.0, 1.0)
        f = np.where(g0 >= 0, 0.0, f)  # the centre is above the plane: a dry bottom
        rr = r[k - 1] + f * (r[k] - r[k - 1])
        zz = z[k - 1] + f * (z[k] - z[k - 1])
        return np.column_stack([rr * np.cos(a), rr * np.sin(a), zz])

    # ------------------------------------------------------------------ levels for the API

    def levels(self, step_mm: float = 2.0) -> list[dict]:
        """[{"height_mm", "volume_ml"}] every ``step_mm`` from the bottom, and the rim."""
        hs = np.arange(0.0, self.depth_mm, step_mm)
        hs = np.append(hs, self.depth_mm)
        return [
            {"height_mm": round(float(h), 3), "volume_ml": round(float(v), 3)} for h, v in zip(hs, self.volume_ml(hs))
        ]

    def volume_levels(self, step_ml: float = 50.0) -> list[dict]:
        """[{"volume_ml", "height_mm", "radius_mm"}] every ``step_ml`` up to the capacity: the
        paper's Fig. 4c levels, to draw on a capture."""
        vs = np.arange(step_ml, self.capacity_ml + 1e-9, step_ml)
        hs = self.height_mm_for(vs)
        return [
            {"volume_ml": float(v), "height_mm": float(h), "radius_mm": float(r)}
            for v, h, r in zip(vs, hs, self.radius_mm_at(hs))
        ]

    def profile_json(self, max_points: int = 200) -> list[dict]:
        """API.md's ``profile``: at most ``max_points`` vertices, the rim always included."""
        n = len(self.radius_mm)
        idx = np.unique(np.round(np.linspace(0, n - 1, min(n, max_points))).astype(int))
        return [
            {"radius_mm": round(float(self.radius_mm[i]), 3), "height_mm": round(float(self.height_mm[i]), 3)}
            for i in idx
        ]

    # ------------------------------------------------------------------ the surface

    def surface_points(self, n_azimuth: int = 72, n_profile: int | None = None) -> np.ndarray:
        """(n_profile, n_azimuth, 3) float64 points of the revolved interior, bowl frame, mm.
        n_profile None = every vertex of the profile."""
        if n_profile is None:
            r, z = self.radius_mm, self.height_mm
        else:
            s = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(self.radius_mm), np.diff(self.height_mm)))])
            si = np.linspace(0.0, s[-1], n_profile)
            r, z = np.interp(si, s, self.radius_mm), np.interp(si, s, self.height_mm)
        a = np.linspace(0.0, 2 * np.pi, n_azimuth, endpoint=False)
        return np.stack(
            [
                r[:, None] * np.cos(a)[None, :],
                r[:, None] * np.sin(a)[None, :],
                np.broadcast_to(z[:, None], (len(r), n_azimuth)),
            ],
            axis=-1,
        )

    def intersect_rays(self, origins_mm: np.ndarray, dirs: np.ndarray, n_steps: int = 256) -> np.ndarray:
        """Ray parameter t of the first hit with the interior surface from above (NaN for a miss).

        origins_mm : (N, 3) or (3,) ray origins in the bowl frame, mm, above the rim plane
        dirs : (N, 3) directions in the bowl frame (any length; t is in units of |dir|)
        A ray hits when it passes from the air inside the bowl (above the surface, within the
        rim) into the wall; rays that leave the rim circle before that miss. Marching in
        ``n_steps`` across the bowl's bounding slab, then bisection to 1e-6 of the slab.
        """
        o = np.atleast_2d(np.asarray(origins_mm, dtype=np.float64))
        d = np.atleast_2d(np.asarray(dirs, dtype=np.float64))
        o, d = np.broadcast_arrays(o, d)
        n = len(d)
        out = np.full(n, np.nan)
        down = d[:, 2] < -1e-12
        if not np.any(down):
            return out
        H, R = self.depth_mm, self.rim_radius_mm
        with np.errstate(divide="ignore", invalid="ignore"):
            t0 = np.where(down, (H - o[:, 2]) / d[:, 2], np.nan)  # enters the rim plane
            t1 = np.where(down, (0.0 - o[:, 2]) / d[:, 2], np.nan)  # reaches the bottom plane
        t0 = np.maximum(t0, 0.0)
        sel = np.nonzero(down & np.isfinite(t1) & (t1 > t0))[0]
        if sel.size == 0:
            return out
        oo, dd = o[sel], d[sel]
        a, b = t0[sel], t1[sel]

        def air(t: np.ndarray, oo: np.ndarray, dd: np.ndarray) -> np.ndarray:
            # above the interior surface and within the rim; below the rim plane a point
            # beyond the rim radius is inside the wall, as radii never decrease upwards
            p = oo + t[..., None] * dd
            rr = np.hypot(p[..., 0], p[..., 1])
            return (rr <= R) & (p[..., 2] > self.wall_height_mm(np.minimum(rr, R)))

        ts = a[:, None] + (b - a)[:, None] * np.linspace(0.0, 1.0, n_steps + 1)[None, :]
        inair = air(ts, oo[:, None, :], dd[:, None, :])
        ok = inair[:, 0] & (~inair).any(axis=1)  # enters within the rim, then meets the surface
        k = np.maximum(np.argmax(~inair, axis=1), 1)
        rows = np.arange(len(sel))
        lo, hi = ts[rows, k - 1][ok], ts[rows, k][ok]
        o_ok, d_ok = oo[ok], dd[ok]
        for _ in range(40):
            mid = 0.5 * (lo + hi)
            above = air(mid, o_ok, d_ok)
            lo = np.where(above, mid, lo)
            hi = np.where(above, hi, mid)
        out[sel[ok]] = 0.5 * (lo + hi)
        return out


def _above_cosine(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """integral over theta in [0, 2 pi) of max(0, a - b cos theta), b >= 0 (elementwise)."""
    a, b = np.broadcast_arrays(np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64))
    with np.errstate(divide="ignore", invalid="ignore"):
        t0 = np.arccos(np.clip(np.where(b > 0, a / b, 0.0), -1.0, 1.0))
    cut = 2.0 * ((np.pi - t0) * a + b * np.sin(t0))
    return np.where(a >= b, 2.0 * np.pi * a, np.where(a <= -b, 0.0, cut))
