"""Bowls for the bowl benchmarks: the paper's nine, ruler photos, empty-bowl and filled-bowl captures.

The nine bowls of the bowl paper's Table 1 (Jia et al.; measured diameter, depth and capacity)
get a smooth interior with exactly those three figures: a flat bottom of radius ``rb`` and a
wall ``r(z) = rb + (R - rb) (z / H)^p`` meeting it tangentially (p < 1), written as a dense
polyline (``scene.Bowl``), with ``p`` solved so that the polyline's exact frustum capacity is
the table's. The polyline is what is rendered and what the truth is computed from.

The paper ruler is a paper strip of width w along a meridian, from rim to rim through the
bottom centre. Paper does not stretch, so each printed marker line, straight and square to
the strip on the paper, lies on the bowl as a geodesic leaving the centre line at a right
angle. Its end points (the landmarks) are computed on the tangent cone of the surface at the
marker (exact on the flat bottom and on conical walls): with the meridian's radial slope
c = dr/ds and radius r there, the cone's slant radius is rho = r / c; the geodesic of length
w/2 ends at slant radius sqrt(rho^2 + (w/2)^2), i.e. ds = sqrt(rho^2 + w^2/4) - rho further up
the meridian, at azimuth atan(w c / (2 r)) / c from the centre line.

Coordinates: world frame of ``client_sim.scene`` (table z = 0, z up, metres); the bowl stands
at the origin, the tape along world x. Camera poses are ``render.Pose``.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import numpy as np
from scipy.optimize import brentq

from client_sim.render import Pose
from client_sim.scene import M3_PER_ML, NDB_NUMBERS, Bowl
from core.camera import Intrinsics

RULER_WIDTH_M = 0.019
MARKER_STEP_M = 0.0127  # half an inch, as in the paper's Fig. 1
RESOLUTIONS = {"12MP": (4032, 3024), "1MP": (1152, 864), "VGA": (640, 480)}

# Table 1 of the bowl paper: actual diameter (mm), depth (mm), capacity (mL). The flat-bottom
# share of the radius is this module's choice, the paper does not give it (#2 is "nearly a
# half-dome", #1 and #9 have steep walls); p then follows from the capacity.
TABLE1: tuple[tuple[str, float, float, float, float], ...] = (
    ("bowl #1", 101.0, 45.0, 288.0, 0.60),
    ("bowl #2", 110.0, 42.0, 291.0, 0.50),
    ("bowl #3", 121.0, 52.0, 371.0, 0.40),
    ("bowl #4", 157.0, 44.0, 500.0, 0.40),
    ("bowl #5", 153.0, 43.0, 500.0, 0.40),
    ("bowl #6", 135.0, 70.0, 642.0, 0.40),
    ("bowl #7", 151.0, 59.0, 773.0, 0.50),
    ("bowl #8", 152.0, 61.0, 787.0, 0.50),
    ("bowl #9", 143.0, 65.0, 810.0, 0.60),
)


def power_wall_bowl(
    diameter_m: float, depth_m: float, flat_share: float, p: float, n_segments: int = 64, name: str = "bowl"
) -> Bowl:
    """A bowl with a flat bottom of radius flat_share * R and a wall r(z) = rb + (R - rb)(z/H)^p,
    as a polyline of ``n_segments`` wall segments evenly spaced in arc length."""
    R, H = diameter_m / 2, depth_m
    rb = flat_share * R
    u = np.linspace(0.0, 1.0, 4001)
    r = rb + (R - rb) * u
    z = H * u ** (1.0 / p)  # the same curve, parametrised by the radius (smooth for p < 1)
    s = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(r), np.diff(z)))])
    si = np.linspace(0.0, s[-1], n_segments + 1)
    wall = np.column_stack([np.interp(si, s, r), np.interp(si, s, z)])
    return Bowl(np.vstack([[0.0, 0.0], wall]), floor_z=0.008, wall=0.005, name=name)


def table1_bowl(index: int, n_segments: int = 64) -> Bowl:
    """Bowl #index (1..9) of the paper's Table 1 with exactly its diameter, depth and capacity."""
    if not 1 <= index <= len(TABLE1):
        raise ValueError(f"Table 1 has bowls 1..{len(TABLE1)}, got {index}")
    name, d_mm, h_mm, cap_ml, share = TABLE1[index - 1]

    def excess(p: float) -> float:
        return power_wall_bowl(d_mm / 1e3, h_mm / 1e3, share, p, n_segments).capacity_m3 / M3_PER_ML - cap_ml

    p = brentq(excess, 0.05, 0.999, xtol=1e-12)
    return power_wall_bowl(d_mm / 1e3, h_mm / 1e3, share, p, n_segments, name=name)


def table1_bowls(n_segments: int = 64) -> list[Bowl]:
    return [table1_bowl(i, n_segments) for i in range(1, len(TABLE1) + 1)]


# ----------------------------------------------------------------------------- the tape


@dataclass(frozen=True)
class Meridian:
    """A bowl's interior profile by arc length: s (m, 0 at the bottom centre), r(s), z(s)
    above the inner floor, and the radial slope dr/ds of each segment."""

    s: np.ndarray
    r: np.ndarray
    z: np.ndarray

    @classmethod
    def of(cls, bowl: Bowl) -> Meridian:
        r, z = bowl.profile[:, 0], bowl.profile[:, 1]
        s = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(r), np.diff(z)))])
        return cls(s, r, z)

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def at(self, a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        a = np.clip(a, 0.0, self.length)
        return np.interp(a, self.s, self.r), np.interp(a, self.s, self.z)

    def slope(self, a: np.ndarray) -> np.ndarray:
        """dr/ds of the segment holding each arc length."""
        i = np.clip(np.searchsorted(self.s, a, side="right") - 1, 0, len(self.s) - 2)
        return np.diff(self.r)[i] / np.diff(self.s)[i]


def tape_points(bowl: Bowl, s_signed_m: np.ndarray, half_width_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where a tape along the bowl's x meridian puts its centre line and its two edges.

    s_signed_m : (N,) arc length along the tape from the bottom centre (negative: the -x side)
    returns centre, edge_plus_y, edge_minus_y : (N, 3) world points (bowl at the origin), each
    edge the end of the marker's geodesic (module docstring), clipped to the rim.
    """
    m = Meridian.of(bowl)
    s = np.asarray(s_signed_m, dtype=np.float64)
    side = np.where(s < 0, -1.0, 1.0)
    a = np.abs(s)
    r, z = m.at(a)
    c = m.slope(np.minimum(a, m.length - 1e-12))
    d = half_width_m
    ds = d * d * c / (np.sqrt(r * r + d * d * c * c) + r)
    with np.errstate(divide="ignore", invalid="ignore"):
        phi = np.where(c > 1e-9, np.arctan2(d * c, r) / np.maximum(c, 1e-9), d / np.maximum(r, 1e-12))
    re, ze = m.at(np.minimum(a + ds, m.length))
    f = bowl.floor_z
    centre = np.column_stack([side * r, np.zeros_like(r), f + z])
    plus = np.column_stack([side * re * np.cos(phi), re * np.sin(phi), f + ze])
    minus = plus * np.array([1.0, -1.0, 1.0])
    return centre, plus, minus


def marker_positions(bowl: Bowl, step_m: float = MARKER_STEP_M, zero_offset_m: float = 0.0) -> np.ndarray:
    """(N,) signed arc lengths (from the bottom centre) of the landmarks: both rim ends and every
    marker between, the markers where the ruler reading s + zero_offset_m is a multiple of step."""
    L = Meridian.of(bowl).length
    k = np.arange(np.ceil((-L + zero_offset_m) / step_m + 1e-9), np.floor((L + zero_offset_m) / step_m - 1e-9) + 1)
    inner = k * step_m - zero_offset_m
    return np.concatenate([[-L], inner, [L]])


# ----------------------------------------------------------------------------- camera


def nadir_pose(C: np.ndarray, tilt_rad: float = 0.0, tilt_azimuth_rad: float = 0.0, roll_rad: float = 0.0) -> Pose:
    """A camera at world point C looking straight down with image x along world x (image y
    along world -y), then tilted by ``tilt_rad`` about the horizontal axis at azimuth
    ``tilt_azimuth_rad``, then rolled by ``roll_rad`` about its optical axis."""
    R0 = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])  # columns: camera x, y, z in world
    axis = np.array([np.cos(tilt_azimuth_rad), np.sin(tilt_azimuth_rad), 0.0])
    Rt = _axis_angle(axis, tilt_rad)
    Rr = _axis_angle(np.array([0.0, 0.0, 1.0]), roll_rad)  # about the camera's own z
    return Pose(Rt @ R0 @ Rr, np.asarray(C, dtype=np.float64))


def _axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    k = axis / np.linalg.norm(axis)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def phone_intrinsics(rng: np.random.Generator, width: int, height: int) -> Intrinsics:
    """A phone main camera: 65-70 degrees horizontal field of view, principal point near the centre."""
    f = width * rng.uniform(0.72, 0.80)
    return Intrinsics(
        fx=f,
        fy=f,
        cx=(width - 1) / 2 + rng.normal(0, 0.003 * width),
        cy=(height - 1) / 2 + rng.normal(0, 0.003 * width),
        width=width,
        height=height,
    )


# ----------------------------------------------------------------------------- ruler photos


@dataclass
class RulerPhoto:
    """One top-down photo of a bowl with the paper ruler, and its POST /v1/bowls request.

    request : JSON body (method "ruler"; landmarks with ``noise_px`` of click noise)
    image : (H, W, 3) uint8 rendered photo, or None when not rendered
    truth : diameter_mm, depth_mm, capacity_ml, profile, the pose's tilt, roll and offset
    """

    request: dict
    truth: dict
    camera: Intrinsics
    pose: Pose
    bowl: Bowl
    image: np.ndarray | None = None


def ruler_photo(
    rng: np.random.Generator,
    bowl: Bowl,
    resolution: str | tuple[int, int] = "12MP",
    noise_px: float = 1.0,
    off_centre_m: float = 0.02,
    tilt_deg: float = 5.0,
    roll_deg: float = 5.0,
    ruler_width_m: float = RULER_WIDTH_M,
    step_m: float = MARKER_STEP_M,
    render: bool = False,
    name: str | None = None,
) -> RulerPhoto:
    """A hand-held top-down ruler photo of ``bowl``: the camera up to ``off_centre_m`` off the
    bowl's axis (uniform over the disc), its optical axis up to ``tilt_deg`` from vertical in a
    random direction, rolled up to +-``roll_deg`` (the ruler then is not parallel to image x),
    high enough that the bowl spans about 65 % of the short side. The ruler's zero is anywhere
    before the left rim. ``noise_px``: sd of each clicked landmark coordinate, pixels."""
    W, H = RESOLUTIONS[resolution] if isinstance(resolution, str) else resolution
    K = phone_intrinsics(rng, W, H)
    outer = bowl.rim_radius + bowl.wall
    rim_z = bowl.floor_z + bowl.depth
    above_rim = 2 * outer / (0.65 * H / K.fx)
    half = ruler_width_m / 2
    L = Meridian.of(bowl).length
    zero = L + rng.uniform(0.003, 0.030)  # ruler reading at the bottom centre
    s = marker_positions(bowl, step_m, zero)
    centre, plus, minus = tape_points(bowl, s, half)
    for _ in range(100):
        rho, th = off_centre_m * np.sqrt(rng.uniform()), rng.uniform(0, 2 * np.pi)
        C = np.array([rho * np.cos(th), rho * np.sin(th), rim_z + above_rim])
        tilt = np.deg2rad(rng.uniform(0.0, tilt_deg))
        pose = nadir_pose(C, tilt, rng.uniform(0, 2 * np.pi), np.deg2rad(rng.uniform(-roll_deg, roll_deg)))
        uv = [np.column_stack(K.project(pose.world_to_cam(p))) for p in (plus, minus)]
        if all(((q > 2) & (q < np.array([W - 3, H - 3]))).all() for q in uv):
            break
    else:
        raise ValueError("could not place the camera so that the whole ruler is in the image: lower off_centre/tilt")
    landmarks = []
    for i in range(len(s)):
        a = uv[0][i] + rng.normal(0, noise_px, 2)
        b = uv[1][i] + rng.normal(0, noise_px, 2)
        top, bottom = (a, b) if a[1] < b[1] else (b, a)
        landmarks.append(
            {
                "s_mm": round(float((s[i] + zero) * 1e3), 4),
                "top": [float(top[0]), float(top[1])],
                "bottom": [float(bottom[0]), float(bottom[1])],
            }
        )
    rb = float(bowl.profile[1, 0])
    request = {
        "name": name or bowl.name,
        "method": "ruler",
        "camera": {"width": W, "height": H, "fx": K.fx, "fy": K.fy, "cx": K.cx, "cy": K.cy},
        "ruler": {"width_mm": ruler_width_m * 1e3, "marker_spacing_mm": step_m * 1e3},
        "landmarks": landmarks,
        "flat_bottom": {"s_min_mm": round((zero - rb) * 1e3, 4), "s_max_mm": round((zero + rb) * 1e3, 4)},
    }
    axis_cam = pose.R_wc[:, 2]
    truth = {
        **bowl.truth(),
        "diameter_mm": 2e3 * bowl.rim_radius,
        "noise_px": noise_px,
        "tilt_deg": float(np.degrees(np.arccos(np.clip(-axis_cam[2], -1, 1)))),
        "off_centre_mm": float(np.hypot(C[0], C[1]) * 1e3),
        "camera_above_rim_mm": float(above_rim * 1e3),
        "ruler_zero_mm": float(zero * 1e3),
    }
    photo = RulerPhoto(request, truth, K, pose, bowl)
    if render:
        from client_sim.bowl_render import render_ruler_photo

        photo.image = render_ruler_photo(rng, photo, ruler_width_m, s)
    return photo


# ----------------------------------------------------------------------------- bowl captures

LIQUIDS = ("soup", "tea")
HEAPED = ("oatmeal", "rice")


@dataclass
class BowlCapture:
    """A phone RGB-D capture of a bowl (empty, or with one food) and what is true about it.

    capture : the SimCapture as uploaded (rgb 640x480, ARCore-like 160x90 depth by default)
    rim_points, level_points : (n, 2) float64 rgb pixels clicked on the rim's inner edge and on
        the food's edge against the wall, with click noise (only where visible); level_points
        is empty for an empty bowl
    food_mask : (H, W) bool rgb pixels of the food (truth)
    truth : fill_volume_ml, level_mm (liquid level, or where a heap meets the wall; above the
        inner floor), fullness, heap_ml (volume above the level), capacity_ml, tilt_deg, kind
    """

    capture: object
    bowl: Bowl
    rim_points: np.ndarray
    level_points: np.ndarray
    food_mask: np.ndarray
    truth: dict


def _visible(scene, C: np.ndarray, pts: np.ndarray, tol_m: float = 5e-4) -> np.ndarray:
    """(N,) bool: the first surface hit on the way from the camera C to each world point is the point."""
    d = pts - C
    dist = np.linalg.norm(d, axis=1)
    d = d / dist[:, None]
    o = np.broadcast_to(C, d.shape)
    t = np.full(len(pts), np.inf)
    for p in scene.primitives:
        t = np.minimum(t, np.where(np.isfinite(th := p.intersect(o, d)) & (th > 1e-6), th, np.inf))
    return t >= dist - tol_m


def _ring(r: float, z: float) -> np.ndarray:
    """(720, 3) points of the horizontal circle of radius r at height z about the world z axis."""
    a = np.linspace(0, 2 * np.pi, 720, endpoint=False)
    return np.column_stack([r * np.cos(a), r * np.sin(a), np.full_like(a, z)])


def _clicks(rng, scene, pose: Pose, K: Intrinsics, pts: np.ndarray, n: int, noise_px: float) -> np.ndarray:
    """n visible points of the closed curve ``pts`` ((M, 3) world, in order) spread along it,
    projected and perturbed by click noise; as many as are visible if fewer."""
    u, v = K.project(pose.world_to_cam(pts))
    ok = _visible(scene, pose.C, pts) & (u >= 0) & (u <= K.width - 1) & (v >= 0) & (v <= K.height - 1)
    idx = np.nonzero(ok)[0]
    if idx.size == 0:
        return np.zeros((0, 2))
    pick = idx[np.unique(np.round(np.linspace(0, idx.size - 1, min(n, idx.size))).astype(int))]
    return np.column_stack([u[pick], v[pick]]) + rng.normal(0.0, noise_px, (len(pick), 2))


def _fill_item(food: str, vol_m3: float, level_m: float, bowl: Bowl) -> dict:
    """The truth item of a bowl's food: vol_m3 of it, its level level_m above the bowl's floor."""
    return {
        "label": food,
        "ndb_number": NDB_NUMBERS[food],
        "volume_ml": vol_m3 / M3_PER_ML,
        "envelope_volume_ml": vol_m3 / M3_PER_ML,
        "mask_index": 1,
        "pieces": 1,
        "shape": "bowl_fill",
        "fill_height_mm": level_m * 1e3,
        "fullness": vol_m3 / bowl.capacity_m3,
    }


def bowl_capture(
    rng: np.random.Generator,
    bowl: Bowl,
    food: str | None = "soup",
    level_share: float = 0.5,
    tilt_deg: float = 10.0,
    profile: str = "typical",
    sensor: str = "arcore",
    click_noise_px: float = 1.5,
    n_clicks: int = 8,
    height_range_m: tuple[float, float] = (0.30, 0.45),
    hand_tilt_deg: float | None = None,
) -> BowlCapture:
    """A hand-held capture of ``bowl`` holding ``food`` (None: empty) at ``level_share`` of its depth.

    Liquids (soup, tea) have a flat level there; heaped solids (oatmeal, rice) meet the wall there
    and rise in a lumpy dome (``scene.bowl_food``), which may stand above the rim. The camera is
    30-45 cm above the bowl, ``tilt_deg`` from straight down, any yaw, roll up to 12 degrees,
    aimed up to 3 cm off the bowl's centre (``render.sample_pose``).

    hand_tilt_deg : None = the bowl stands on the table; else it is held in a hand, 20-40 cm
        above the table, its axis ``hand_tilt_deg`` from gravity's up towards a random azimuth
        (``held_bowl_capture``; liquids or empty only).
    """
    if hand_tilt_deg is not None:
        return held_bowl_capture(
            rng,
            bowl,
            food,
            level_share,
            tilt_deg,
            hand_tilt_deg,
            profile,
            sensor,
            click_noise_px,
            n_clicks,
            height_range_m,
        )
    from client_sim import materials as Mt
    from client_sim.generate import capture_from_scene, sample_intrinsics
    from client_sim.geometry import Disc, Scene
    from client_sim.render import sample_pose
    from client_sim.scene import SimScene, bowl_food

    if food is not None and food not in LIQUIDS + HEAPED:
        raise ValueError(f"food must be one of {LIQUIDS + HEAPED} or None, got {food!r}")
    if not 0.0 < level_share < 1.0:
        raise ValueError(f"level_share must be in (0, 1), got {level_share}")
    materials: list = []

    def add(m) -> int:
        materials.append(m)
        return len(materials) - 1

    prims = [Disc(obj=0, material=add(Mt.pick(rng, Mt.TABLE_MATERIALS)), z=0.0)]
    bmat = add(Mt.pick(rng, Mt.BOWL_MATERIALS))
    items: list[dict] = []
    level = heap = vol = 0.0
    if food is None:
        prims += bowl.primitives(0.0, 0.0, 100, bmat)
    else:
        level = level_share * bowl.depth
        fprims, vol, level = bowl_food(rng, food, bowl, 0.0, 0.0, 1, add, level=level)
        heap = vol - bowl.volume_to(level)
        prims += fprims + bowl.primitives(0.0, 0.0, 100, bmat, level=level)
        items.append(_fill_item(food, vol, level, bowl))
    sim = SimScene(
        Scene(prims, materials),
        items,
        [{"label": "bowl", "obj": 100, **bowl.truth()}],
        0.0,
        np.array([0.0, 0.0, bowl.floor_z]),
        bowl.rim_radius + bowl.wall,
        bowl,
    )
    K = sample_intrinsics(rng)
    pose = sample_pose(rng, sim.centre, tilt_deg, height_range_m=height_range_m)
    cap = capture_from_scene(rng, sim, K, pose, profile=profile, with_masks=food is not None, sensor=sensor)
    rim = _clicks(rng, sim.scene, pose, K, _ring(bowl.rim_radius, bowl.floor_z + bowl.depth), n_clicks, click_noise_px)
    lev = (
        _clicks(
            rng,
            sim.scene,
            pose,
            K,
            _ring(bowl.radius_at(level) * 0.999, bowl.floor_z + level),
            n_clicks,
            click_noise_px,
        )
        if food is not None
        else np.zeros((0, 2))
    )
    truth = {
        "kind": None if food is None else ("liquid" if food in LIQUIDS else "solid"),
        "food": food,
        "fill_volume_ml": vol / M3_PER_ML,
        "level_mm": level * 1e3,
        "fullness": vol / bowl.capacity_m3,
        "heap_ml": heap / M3_PER_ML,
        "capacity_ml": bowl.capacity_m3 / M3_PER_ML,
        "tilt_deg": cap.truth["scene"]["tilt_deg"],
        "camera_height_mm": cap.truth["scene"]["camera_height_mm"],
        "bowl_centre_cam_mm": (pose.world_to_cam(np.array([[0.0, 0.0, bowl.floor_z]]))[0] * 1e3).tolist(),
        "bowl_axis_cam": (pose.R_wc.T @ np.array([0.0, 0.0, 1.0])).tolist(),
    }
    return BowlCapture(cap, bowl, rim, lev, cap.instance_mask == 1, truth)


# ----------------------------------------------------------------------------- hand-held bowls
#
# The bowl frame B of a held bowl: origin at its inner floor's centre, z up its axis, metres.
# The world keeps gravity along -z (so the capture's gravity is the pose's); the bowl is turned
# by R_hand and its foot moved to foot_w: a point p of B is at R_hand (p + floor_z e_z) + foot_w.


def _wall_height(bowl: Bowl, r: np.ndarray) -> np.ndarray:
    """Height of the interior surface above the inner floor at radius r (m): 0 on the flat bottom."""
    wall = bowl.profile[1:]
    return np.where(r <= wall[0, 0], 0.0, np.interp(r, wall[:, 0], wall[:, 1]))


def tilted_fill_m3(bowl: Bowl, n_b: np.ndarray, c_b: float, cell_m: float = 2.5e-4) -> float:
    """Volume (m^3) of the interior below the plane n_b . p = c_b (bowl frame B, n_b up) and the
    rim: columns on a ``cell_m`` grid over the rim's disc (midpoint rule; the integrand is
    continuous, so the error is far below a millilitre's thousandth)."""
    R, H = bowl.rim_radius, bowl.depth
    x = np.arange(-R + cell_m / 2, R, cell_m)
    X, Y = np.meshgrid(x, x)
    r = np.hypot(X, Y)
    top = np.minimum((c_b - n_b[0] * X - n_b[1] * Y) / n_b[2], H)
    col = np.where(r <= R, np.clip(top - _wall_height(bowl, np.minimum(r, R)), 0.0, None), 0.0)
    return float(col.sum() * cell_m**2)


def level_curve(bowl: Bowl, n_b: np.ndarray, c_b: float, n: int = 720) -> np.ndarray:
    """(n, 3) points (bowl frame B, m) where the plane n_b . p = c_b meets the interior surface,
    one per azimuth: the first crossing along each meridian from the submerged bottom centre."""
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    r, z = bowl.profile[:, 0], bowl.profile[:, 1]
    g = (n_b[0] * np.cos(a)[:, None] + n_b[1] * np.sin(a)[:, None]) * r[None, :] + n_b[2] * z[None, :] - c_b
    k = np.argmax(g >= 0, axis=1)  # first vertex at or above the plane (k >= 1: the centre is submerged)
    rows = np.arange(n)
    f = -g[rows, k - 1] / (g[rows, k] - g[rows, k - 1])
    rr = r[k - 1] + f * (r[k] - r[k - 1])
    zz = z[k - 1] + f * (z[k] - z[k - 1])
    return np.column_stack([rr * np.cos(a), rr * np.sin(a), zz])


def _in_interior(bowl: Bowl, R_hand: np.ndarray, foot_w: np.ndarray, p: np.ndarray) -> np.ndarray:
    """(N,) bool: world points (N, 3) inside the held bowl's interior (below its rim)."""
    q = (p - foot_w) @ R_hand - np.array([0.0, 0.0, bowl.floor_z])
    r_wall = np.interp(q[:, 2], bowl.profile[1:, 1], bowl.profile[1:, 0])
    return (q[:, 2] >= 0.0) & (q[:, 2] <= bowl.depth) & (np.hypot(q[:, 0], q[:, 1]) <= r_wall)


def max_hand_tilt_deg(bowl: Bowl) -> float:
    """The largest tilt at which the held bowl holds a level liquid that covers its floor 2 mm
    deep and stays 3 mm below the rim (``held_bowl_capture``'s limits)."""
    return float(np.degrees(np.arctan((bowl.depth - 0.005) / (bowl.rim_radius + float(bowl.profile[1, 0])))))


def _hand_rotation(rng: np.random.Generator, tilt_deg: float) -> np.ndarray:
    """A rotation by tilt_deg about a horizontal axis at a random azimuth."""
    az = rng.uniform(0, 2 * np.pi)
    return _axis_angle(np.array([np.cos(az), np.sin(az), 0.0]), np.radians(tilt_deg))


def held_bowl_capture(
    rng: np.random.Generator,
    bowl: Bowl,
    food: str | None,
    level_share: float,
    tilt_deg: float,
    hand_tilt_deg: float,
    profile: str = "typical",
    sensor: str = "arcore",
    click_noise_px: float = 1.5,
    n_clicks: int = 8,
    height_range_m: tuple[float, float] = (0.30, 0.45),
) -> BowlCapture:
    """A capture of ``bowl`` held in a hand, its axis ``hand_tilt_deg`` from gravity's up, with a
    liquid (soup, tea) or empty: the liquid's surface is level (normal to gravity), at
    ``level_share`` of the depth on the bowl's axis, lowered if it would spill (3 mm below the
    rim's lowest point) and raised if part of the floor would be dry (2 mm over its highest
    point). The table is 20-40 cm below the bowl's foot (level, in depth range); no hand is drawn.
    Truth: the fill volume under the tilted plane (``tilted_fill_m3``), level_mm = the plane's
    height on the axis above the inner floor, the bowl's axis and the liquid's normal in the
    camera frame.
    """
    from client_sim import materials as Mt
    from client_sim.generate import capture_from_scene, sample_intrinsics
    from client_sim.geometry import ClippedLevel, Disc, Moved, Scene
    from client_sim.render import sample_pose
    from client_sim.scene import SimScene

    if food is not None and food not in LIQUIDS:
        raise ValueError(f"a hand-held bowl holds a liquid {LIQUIDS} or nothing, got {food!r}")
    if not 0.0 <= hand_tilt_deg < 40.0:
        raise ValueError(f"hand_tilt_deg must be in [0, 40), got {hand_tilt_deg}")
    materials: list = []

    def add(m) -> int:
        materials.append(m)
        return len(materials) - 1

    R_hand = _hand_rotation(rng, hand_tilt_deg)
    foot_w = np.array([0.0, 0.0, rng.uniform(0.20, 0.40)])
    f = bowl.floor_z
    to_world = lambda p: (p + np.array([0.0, 0.0, f])) @ R_hand.T + foot_w  # noqa: E731

    prims = [Disc(obj=0, material=add(Mt.pick(rng, Mt.TABLE_MATERIALS)), z=0.0)]
    bmat = add(Mt.pick(rng, Mt.BOWL_MATERIALS))
    prims += [Moved(inner=p, R=R_hand, t=foot_w) for p in bowl.primitives(0.0, 0.0, 100, bmat)]
    n_b = R_hand.T @ np.array([0.0, 0.0, 1.0])  # the level's normal (gravity's up) in the bowl frame
    R, H = bowl.rim_radius, bowl.depth
    tan_a = np.hypot(n_b[0], n_b[1]) / n_b[2]
    items: list[dict] = []
    vol = z0 = 0.0
    lev = np.zeros((0, 2))
    if food is not None:
        z_hi = H - R * tan_a - 0.003
        z_lo = float(bowl.profile[1, 0]) * tan_a + 0.002
        if z_lo >= z_hi:
            raise ValueError(f"a bowl tilted {hand_tilt_deg} degrees cannot hold a level liquid without spilling")
        z0 = float(np.clip(level_share * H, z_lo, z_hi))
        c_b = z0 * n_b[2]
        vol = tilted_fill_m3(bowl, n_b, c_b)

        inside = partial(_in_interior, bowl, R_hand, foot_w)
        centre_w = to_world(np.array([[0.0, 0.0, z0]]))[0]
        ext = R + bowl.wall
        prims.append(
            ClippedLevel(
                obj=1,
                material=add(Mt.pick(rng, Mt.FOOD_MATERIALS[food], 0.08)),
                z=float(centre_w[2]),
                inside=inside,
                lo=centre_w - ext,
                hi=centre_w + ext,
            )
        )
        items.append(_fill_item(food, vol, z0, bowl))
    centre = to_world(np.zeros((1, 3)))[0]
    sim = SimScene(
        Scene(prims, materials),
        items,
        [{"label": "bowl", "obj": 100, **bowl.truth()}],
        0.0,
        centre,
        R + bowl.wall,
        bowl,
    )
    K = sample_intrinsics(rng)
    pose = sample_pose(rng, centre, tilt_deg, height_range_m=height_range_m)
    cap = capture_from_scene(rng, sim, K, pose, profile=profile, with_masks=food is not None, sensor=sensor)
    rim_w = to_world(
        np.column_stack(
            [R * np.cos(a := np.linspace(0, 2 * np.pi, 720, endpoint=False)), R * np.sin(a), np.full_like(a, H)]
        )
    )
    rim = _clicks(rng, sim.scene, pose, K, rim_w, n_clicks, click_noise_px)
    if food is not None:
        curve = level_curve(bowl, n_b, c_b)
        curve[:, :2] *= 0.999  # just inside the wall, so the wall does not hide it
        lev = _clicks(rng, sim.scene, pose, K, to_world(curve), n_clicks, click_noise_px)
    up_cam = pose.R_wc.T @ np.array([0.0, 0.0, 1.0])
    truth = {
        "kind": None if food is None else "liquid",
        "food": food,
        "fill_volume_ml": vol / M3_PER_ML,
        "level_mm": z0 * 1e3,
        "fullness": vol / bowl.capacity_m3,
        "heap_ml": 0.0,
        "capacity_ml": bowl.capacity_m3 / M3_PER_ML,
        "tilt_deg": cap.truth["scene"]["tilt_deg"],
        "hand_tilt_deg": float(hand_tilt_deg),
        "camera_height_mm": float((pose.C[2] - centre[2]) * 1e3),
        "bowl_centre_cam_mm": (pose.world_to_cam(centre[None])[0] * 1e3).tolist(),
        "bowl_axis_cam": (pose.R_wc.T @ (R_hand @ np.array([0.0, 0.0, 1.0]))).tolist(),
        "level_normal_cam": up_cam.tolist(),
    }
    return BowlCapture(cap, bowl, rim, lev, cap.instance_mask == 1, truth)
