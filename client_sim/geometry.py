"""Solid geometry and vectorised ray casting for the capture simulator.

World frame: the table is the plane z = 0, z points up, metres throughout.
Every primitive answers ``intersect(o, d) -> t`` for a batch of rays
``o + t d`` (t = inf where the ray misses) and ``normal(p, d)`` at hit points.
Primitives are surfaces seen from outside (rays come from a camera above the
table); a scene is a list of them, and the nearest hit wins.

Ray directions need not be unit length: primary rays use camera-frame
directions with z = 1, so the ray parameter t is the depth along the optical
axis directly.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

_EPS_T = 1e-7  # smallest accepted ray parameter (m for unit rays); keeps shadow rays off their own surface


def rot_z(yaw_rad: float) -> np.ndarray:
    """(3, 3) rotation about the world z axis."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass
class Primitive:
    """Base class. ``obj`` names the object the surface belongs to (for masks),
    ``material`` indexes the scene's material list."""

    obj: int = 0
    material: int = 0

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    def intersect(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def normal(self, p: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def pattern(self, p: np.ndarray) -> np.ndarray | None:
        """Optional (N,) 0..1 mix between a material's two colours at points p."""
        return None


def _smallest_positive_root(
    a: np.ndarray, b: np.ndarray, c: np.ndarray, valid: Callable[[np.ndarray], np.ndarray]
) -> np.ndarray:
    """Smallest t > eps with a t^2 + b t + c = 0 and valid(t) true, else inf."""
    disc = b * b - 4.0 * a * c
    ok = disc >= 0.0
    sq = np.sqrt(np.where(ok, disc, 0.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        # numerically stable pair of roots
        q = -0.5 * (b + np.copysign(sq, b))
        t1 = np.where(q != 0.0, q / np.where(a != 0.0, a, np.nan), np.nan)
        t2 = np.where(q != 0.0, c / q, np.nan)
        lin = np.abs(a) < 1e-14
        t_lin = np.where(b != 0.0, -c / b, np.nan)
    t1 = np.where(lin, t_lin, t1)
    t2 = np.where(lin, np.nan, t2)
    lo = np.fmin(t1, t2)
    hi = np.fmax(t1, t2)
    out = np.full(a.shape, np.inf)
    for t in (hi, lo):  # lo last so it wins when both are valid
        good = ok & np.isfinite(t) & (t > _EPS_T)
        good &= valid(np.where(good, t, 0.0))
        out = np.where(good, t, out)
    return out


@dataclass
class Disc(Primitive):
    """Horizontal annulus r_in <= r <= r_out at height z around (cx, cy)."""

    cx: float = 0.0
    cy: float = 0.0
    z: float = 0.0
    r_out: float = np.inf
    r_in: float = 0.0

    def bounds(self):
        r = self.r_out if np.isfinite(self.r_out) else 1e3
        return np.array([self.cx - r, self.cy - r, self.z]), np.array([self.cx + r, self.cy + r, self.z])

    def intersect(self, o, d):
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (self.z - o[..., 2]) / d[..., 2]
        x = o[..., 0] + t * d[..., 0] - self.cx
        y = o[..., 1] + t * d[..., 1] - self.cy
        r2 = x * x + y * y
        hit = np.isfinite(t) & (t > _EPS_T) & (r2 <= self.r_out**2) & (r2 >= self.r_in**2)
        return np.where(hit, t, np.inf)

    def normal(self, p):
        n = np.zeros_like(p)
        n[..., 2] = 1.0
        return n


@dataclass
class Frustum(Primitive):
    """Lateral surface of a vertical cone frustum (a cylinder when r0 == r1):
    radius r0 at height z0 to radius r1 at height z1 (z0 < z1), axis (cx, cy)."""

    cx: float = 0.0
    cy: float = 0.0
    r0: float = 0.01
    z0: float = 0.0
    r1: float = 0.01
    z1: float = 0.01

    def bounds(self):
        r = max(self.r0, self.r1)
        return np.array([self.cx - r, self.cy - r, self.z0]), np.array([self.cx + r, self.cy + r, self.z1])

    def intersect(self, o, d):
        d = np.asarray(d)
        o = np.broadcast_to(o, d.shape)
        out = np.full(d.shape[0], np.inf)
        # cull: a hit lies within the slab z0..z1, so within half the slab's
        # horizontal traverse of the ray's point on the mid plane (exact, conservative)
        dz = d[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            zm = 0.5 * (self.z0 + self.z1)
            tm = (zm - o[:, 2]) / dz
            dxy = np.hypot(d[:, 0], d[:, 1])
            reach = 0.5 * (self.z1 - self.z0) * dxy / np.abs(dz)
            rho = np.hypot(o[:, 0] + tm * d[:, 0] - self.cx, o[:, 1] + tm * d[:, 1] - self.cy)
        near = np.abs(rho - 0.5 * (self.r0 + self.r1)) <= 0.5 * abs(self.r1 - self.r0) + reach + 1e-6
        near |= ~np.isfinite(tm)
        sel = np.nonzero(near)[0]
        if sel.size == 0:
            return out
        o, d = o[sel], d[sel]
        k = (self.r1 - self.r0) / (self.z1 - self.z0)
        X0 = o[:, 0] - self.cx
        Y0 = o[:, 1] - self.cy
        w0 = self.r0 + k * (o[:, 2] - self.z0)
        dx, dy, dz = d[:, 0], d[:, 1], d[:, 2]
        a = dx * dx + dy * dy - (k * dz) ** 2
        b = 2.0 * (X0 * dx + Y0 * dy - w0 * k * dz)
        c = X0 * X0 + Y0 * Y0 - w0 * w0
        oz = o[:, 2]

        def valid(t):
            z = oz + t * dz
            return (z >= self.z0) & (z <= self.z1)

        out[sel] = _smallest_positive_root(a, b, c, valid)
        return out

    def normal(self, p):
        k = (self.r1 - self.r0) / (self.z1 - self.z0)
        x = p[..., 0] - self.cx
        y = p[..., 1] - self.cy
        w = self.r0 + k * (p[..., 2] - self.z0)
        n = np.stack([x, y, -w * k], axis=-1)
        return n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)

    def radial(self, p):
        return np.hypot(p[..., 0] - self.cx, p[..., 1] - self.cy)


@dataclass
class Ellipsoid(Primitive):
    """Ellipsoid with semi-axes (a, b, c) along the columns of rotation R,
    centred at ``center``. Optional ``z_min`` clips away everything below it
    (a spherical cap or a half ellipsoid standing on a surface)."""

    center: np.ndarray = field(default_factory=lambda: np.zeros(3))
    axes: np.ndarray = field(default_factory=lambda: np.ones(3) * 0.01)
    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    z_min: float = -np.inf

    def bounds(self):
        # half extent along world axis i: sqrt(sum_j (R_ij a_j)^2)
        ext = np.sqrt(((self.R * self.axes[None, :]) ** 2).sum(axis=1))
        lo = self.center - ext
        lo[2] = max(lo[2], self.z_min)
        return lo, self.center + ext

    def intersect(self, o, d):
        ol = ((o - self.center) @ self.R) / self.axes
        dl = (d @ self.R) / self.axes
        a = (dl * dl).sum(-1)
        b = 2.0 * (ol * dl).sum(-1)
        c = (ol * ol).sum(-1) - 1.0
        c = np.broadcast_to(c, a.shape)
        oz = np.broadcast_to(o[..., 2], a.shape)
        dz = d[..., 2]
        zmin = self.z_min
        disc = b * b - 4 * a * c
        ok = disc >= 0
        sq = np.sqrt(np.where(ok, disc, 0.0))
        t = (-b - sq) / (2 * a)  # entry point of a convex solid
        good = ok & (t > _EPS_T) & (oz + t * dz >= zmin)
        return np.where(good, t, np.inf)

    def normal(self, p):
        pl = (p - self.center) @ self.R / self.axes**2
        n = pl @ self.R.T
        return n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)


@dataclass
class Moved(Primitive):
    """Another primitive turned and moved: a point p of ``inner``'s frame is at R p + t in the
    world (R's columns are the inner frame's axes in world coordinates). Rays keep their
    parameter t under a rigid motion, so hits and depths are the inner primitive's."""

    inner: Primitive | None = None
    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    t: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        self.obj, self.material = self.inner.obj, self.inner.material

    def _local(self, p: np.ndarray) -> np.ndarray:
        return (p - self.t) @ self.R

    def bounds(self):
        lo, hi = self.inner.bounds()
        c = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        w = c @ self.R.T + self.t
        return w.min(axis=0), w.max(axis=0)

    def intersect(self, o, d):
        return self.inner.intersect(self._local(o), d @ self.R)

    def normal(self, p):
        return self.inner.normal(self._local(p)) @ self.R.T

    def pattern(self, p):
        return self.inner.pattern(self._local(p))


@dataclass
class ClippedLevel(Primitive):
    """The horizontal plane at height z where ``inside`` (world points (N, 3) -> (N,) bool)
    holds: a liquid's free surface in a container of any pose; ``lo``, ``hi`` bound it."""

    z: float = 0.0
    inside: Callable[[np.ndarray], np.ndarray] | None = None
    lo: np.ndarray = field(default_factory=lambda: -np.ones(3))
    hi: np.ndarray = field(default_factory=lambda: np.ones(3))

    def bounds(self):
        return np.array([self.lo[0], self.lo[1], self.z]), np.array([self.hi[0], self.hi[1], self.z])

    def intersect(self, o, d):
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (self.z - o[..., 2]) / d[..., 2]
        ok = np.isfinite(t) & (t > _EPS_T)
        p = o + np.where(ok, t, 0.0)[..., None] * d
        ok &= self.inside(p.reshape(-1, 3)).reshape(ok.shape)
        return np.where(ok, t, np.inf)

    def normal(self, p):
        n = np.zeros_like(p)
        n[..., 2] = 1.0
        return n


@dataclass
class Box(Primitive):
    """Box with half extents ``half`` along the columns of R, centred at ``center``."""

    center: np.ndarray = field(default_factory=lambda: np.zeros(3))
    half: np.ndarray = field(default_factory=lambda: np.ones(3) * 0.01)
    R: np.ndarray = field(default_factory=lambda: np.eye(3))

    def bounds(self):
        ext = (np.abs(self.R) * self.half[None, :]).sum(axis=1)
        return self.center - ext, self.center + ext

    def intersect(self, o, d):
        ol = (o - self.center) @ self.R
        dl = d @ self.R
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / dl
            t0 = (-self.half - ol) * inv
            t1 = (self.half - ol) * inv
        tn = np.nanmax(np.minimum(t0, t1), axis=-1)
        tf = np.nanmin(np.maximum(t0, t1), axis=-1)
        hit = (tn <= tf) & (tn > _EPS_T)
        return np.where(hit, tn, np.inf)

    def normal(self, p):
        pl = (p - self.center) @ self.R / self.half
        idx = np.argmax(np.abs(pl), axis=-1)
        nl = np.zeros_like(pl)
        np.put_along_axis(nl, idx[..., None], np.take_along_axis(np.sign(pl), idx[..., None], -1), -1)
        return nl @ self.R.T


class GridSurface:
    """A height function sampled on a node grid and interpolated bilinearly.

    The renderer draws exactly this interpolant, so the solid under it has an
    exact volume: the integral of a piecewise-bilinear function whose border
    nodes are zero is the sum of its node values times the cell area.
    fn maps local x, y (m) to heights (m), <= 0 outside the footprint; it is
    sampled once, on first use, at nodes -hx + i step, -hy + j step.
    """

    def __init__(
        self, fn: Callable[[np.ndarray, np.ndarray], np.ndarray], hx: float, hy: float, step: float = 2.5e-4
    ) -> None:
        self.fn, self.hx, self.hy, self.step = fn, hx, hy, step
        self.nx = int(np.ceil(2 * hx / step)) + 1
        self.ny = int(np.ceil(2 * hy / step)) + 1
        self._v: np.ndarray | None = None

    @property
    def values(self) -> np.ndarray:
        """(ny + 2, nx + 2) node heights >= 0 with a ring of zero nodes around."""
        if self._v is None:
            xs = -self.hx + self.step * np.arange(self.nx)
            ys = -self.hy + self.step * np.arange(self.ny)
            X, Y = np.meshgrid(xs, ys)
            v = np.maximum(self.fn(X.ravel(), Y.ravel()).reshape(X.shape), 0.0)
            self._v = np.pad(v, 1)
        return self._v

    def radius(self) -> float:
        """Radius (m, local frame) of a circle that contains every positive node."""
        v = self.values[1:-1, 1:-1]
        jj, ii = np.nonzero(v > 0)
        if ii.size == 0:
            return 0.0
        return float(np.hypot(-self.hx + self.step * ii, -self.hy + self.step * jj).max() + 2 * self.step)

    def volume(self) -> float:
        """Exact volume under the interpolated surface (m^3)."""
        return float(self.values.sum() * self.step * self.step)

    def __call__(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        v = self.values
        gx = (np.asarray(x) + self.hx) / self.step + 1.0
        gy = (np.asarray(y) + self.hy) / self.step + 1.0
        inside = (gx >= 0) & (gx < v.shape[1] - 1) & (gy >= 0) & (gy < v.shape[0] - 1)
        gx = np.where(inside, gx, 0.0)
        gy = np.where(inside, gy, 0.0)
        i = gx.astype(np.int64)
        j = gy.astype(np.int64)
        fx, fy = gx - i, gy - j
        h = (v[j, i] * (1 - fx) + v[j, i + 1] * fx) * (1 - fy) + (v[j + 1, i] * (1 - fx) + v[j + 1, i + 1] * fx) * fy
        return np.where(inside & (h > 1e-9), h, -1.0)


@dataclass
class HeightField(Primitive):
    """Surface z = z0 + h(x_l, y_l) over a footprint, in a frame rotated by
    ``yaw`` about (cx, cy). ``h`` maps local (N,) x, y in metres to heights
    (N,) in metres, <= 0 outside the footprint. It must stay within
    [0, h_max] and vanish beyond |x_l| < hx, |y_l| < hy.

    Intersection marches ``steps`` samples through the bounding box and then
    bisects the first crossing, so it resolves vertical walls as well.
    """

    cx: float = 0.0
    cy: float = 0.0
    z0: float = 0.0
    yaw: float = 0.0
    hx: float = 0.05
    hy: float = 0.05
    h_max: float = 0.05
    h: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None
    steps: int = 24
    bisections: int = 16

    def _R(self):
        return rot_z(self.yaw)

    def bounds(self):
        R = self._R()
        ext = np.abs(R[:2, :2]) @ np.array([self.hx, self.hy])
        return (
            np.array([self.cx - ext[0], self.cy - ext[1], self.z0]),
            np.array([self.cx + ext[0], self.cy + ext[1], self.z0 + self.h_max]),
        )

    def _g(self, ol, dl, t):
        p = ol + t[..., None] * dl
        return p[..., 2] - self.h(p[..., 0], p[..., 1])

    def intersect(self, o, d):
        R = self._R()
        centre = np.array([self.cx, self.cy, self.z0])
        ol = np.broadcast_to((o - centre) @ R, d.shape)
        dl = d @ R
        half = np.array([self.hx, self.hy, self.h_max * 0.5 + 1e-9])
        mid = np.array([0.0, 0.0, self.h_max * 0.5])
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / dl
            t0 = (mid - half - ol) * inv
            t1 = (mid + half - ol) * inv
        tn = np.maximum(np.nanmax(np.minimum(t0, t1), axis=-1), _EPS_T)
        tf = np.nanmin(np.maximum(t0, t1), axis=-1)
        out = np.full(d.shape[0], np.inf)
        keep = tn < tf
        if isinstance(self.h, GridSurface):
            # skip rays whose path through the box passes outside the footprint's circle
            with np.errstate(divide="ignore", invalid="ignore"):  # rays that miss the box may carry inf * 0
                p0 = ol[:, :2] + tn[:, None] * dl[:, :2]
                p1 = ol[:, :2] + np.where(np.isfinite(tf), tf, tn)[:, None] * dl[:, :2]
                seg = p1 - p0
                u = np.clip(-(p0 * seg).sum(1) / (seg * seg).sum(1), 0.0, 1.0)
            u = np.where(np.isfinite(u), u, 0.0)
            closest = p0 + u[:, None] * seg
            keep &= (closest * closest).sum(1) <= self.h.radius() ** 2
        sel = np.nonzero(keep)[0]
        if sel.size == 0:
            return out
        ol, dl, tn, tf = ol[sel], dl[sel], tn[sel], tf[sel]
        s = np.linspace(0.0, 1.0, self.steps)
        ts = tn[:, None] + (tf - tn)[:, None] * s[None, :]
        p = ol[:, None, :] + ts[..., None] * dl[:, None, :]
        g = p[..., 2] - self.h(p[..., 0].ravel(), p[..., 1].ravel()).reshape(p.shape[:2])
        below = g <= 0.0
        anyb = below.any(axis=1)
        k = np.argmax(below, axis=1)
        rows = np.nonzero(anyb)[0]
        k = k[rows]
        hi = ts[rows, k]
        lo = np.where(k > 0, ts[rows, np.maximum(k - 1, 0)], hi)
        olr, dlr = ol[rows], dl[rows]
        for _ in range(self.bisections):
            m = 0.5 * (lo + hi)
            gm = self._g(olr, dlr, m)
            under = gm <= 0.0
            hi = np.where(under, m, hi)
            lo = np.where(under, lo, m)
        out[sel[rows]] = hi
        return out

    def normal(self, p):
        R = self._R()
        pl = (p - np.array([self.cx, self.cy, self.z0])) @ R
        e = self.h.step / 2 if isinstance(self.h, GridSurface) else 2e-4
        x, y = pl[..., 0], pl[..., 1]
        dhx = (self.h(x + e, y) - self.h(x - e, y)) / (2 * e)
        dhy = (self.h(x, y + e) - self.h(x, y - e)) / (2 * e)
        nl = np.stack([-dhx, -dhy, np.ones_like(dhx)], axis=-1)
        n = nl @ R.T
        return n / np.linalg.norm(n, axis=-1, keepdims=True)


def groups(labels: np.ndarray):
    """Yield (value, indices) for each distinct value of a 1-D integer array."""
    order = np.argsort(labels, kind="stable")
    vals, starts = np.unique(labels[order], return_index=True)
    ends = np.append(starts[1:], labels.size)
    for v, a, b in zip(vals, starts, ends):
        yield int(v), order[a:b]


class Scene:
    """A list of primitives plus the materials they refer to."""

    def __init__(self, primitives: list[Primitive], materials: list) -> None:
        self.primitives = primitives
        self.materials = materials

    def cast_grid(
        self,
        origin: np.ndarray,
        dirs: np.ndarray,
        project: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]] | None = None,
        prim_filter: Callable[[Primitive], bool] | None = None,
    ):
        """Cast a grid of rays sharing one origin (a pinhole camera).

        origin : (3,) world metres; dirs : (H, W, 3) world directions.
        project : maps (M, 3) world points to (u, v, z_cam) so each primitive
        is only tested against rays inside its projected bounding box.
        Returns t (H, W) float64 (inf = miss) and prim (H, W) int32 (-1 = miss).
        """
        H, W, _ = dirs.shape
        tbuf = np.full((H, W), np.inf)
        pbuf = np.full((H, W), -1, dtype=np.int32)
        for i, prim in enumerate(self.primitives):
            if prim_filter is not None and not prim_filter(prim):
                continue
            v0, v1, u0, u1 = 0, H, 0, W
            if project is not None:
                lo, hi = prim.bounds()
                lo = np.maximum(lo, origin - 50.0)
                hi = np.minimum(hi, origin + 50.0)
                corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
                u, v, zc = project(corners)
                if np.all(zc > 1e-6):
                    u0 = int(max(0, np.floor(u.min()) - 1))
                    u1 = int(min(W, np.ceil(u.max()) + 2))
                    v0 = int(max(0, np.floor(v.min()) - 1))
                    v1 = int(min(H, np.ceil(v.max()) + 2))
                    if u0 >= u1 or v0 >= v1:
                        continue
            sub = dirs[v0:v1, u0:u1].reshape(-1, 3)
            t = prim.intersect(origin, sub).reshape(v1 - v0, u1 - u0)
            cur = tbuf[v0:v1, u0:u1]
            closer = t < cur
            cur[closer] = t[closer]
            pbuf[v0:v1, u0:u1][closer] = i
        return tbuf, pbuf

    def normals(self, points: np.ndarray, prim: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        """(N, 3) unit normals at hit points, turned to face the incoming rays."""
        n = np.zeros_like(points)
        for i, sel in groups(prim):
            if i >= 0:
                n[sel] = self.primitives[i].normal(points[sel])
        flip = (n * dirs).sum(-1) > 0
        n[flip] = -n[flip]
        return n

    def patterns(self, points: np.ndarray, prim: np.ndarray) -> np.ndarray:
        """(N,) pattern value per hit (NaN where the primitive has none)."""
        out = np.full(points.shape[0], np.nan)
        for i, sel in groups(prim):
            if i < 0:
                continue
            pat = self.primitives[i].pattern(points[sel])
            if pat is not None:
                out[sel] = pat
        return out
