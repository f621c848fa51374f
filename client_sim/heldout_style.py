"""A second scene style for evaluation only: never used to train a segmenter.

The training data come from the ray-cast simulator's foods and materials (client_sim.scene,
render.shade) and from painted domain-randomised scenes (models.randomize). This style shares
neither's look, so a segmenter's figures on it say how it does on a renderer it has not seen:

- foods: plain geometric solids with closed-form volumes: spherical caps (domes), cylinders
  (slices, patties, cakes), cone frustums (heaps), boxes (bars, sandwiches), spheres (balls);
  flat saturated colours from their own palette, no texture;
- dishes: a flat plate with a low vertical edge (a disc on a short cylinder, no curved rim) or
  a square slab plate (a box), in colours the simulator's plates do not use;
- table: one flat colour;
- light: two directional lights and a flat ambient (no shadows, no highlights), an exposure
  of its own; gamma 2.2 (not sRGB), a mild blur, grain and JPEG;
- camera: fx 560-600 px at 640x480 (the simulator uses 475-525), 38-55 cm above the dish,
  tilt 5-40 degrees.

`heldout_capture(rng)` returns a client_sim SimCapture (depth from client_sim.depth, ARKit
format), whose rgb is this style's, plus whether its plate is square (whose declared diameter
means nothing, so the capture carries reference type "none").
Truth: `truth["items"]` (label "food", the solid's name in `shape` and its palette colour's in
`colour`, volume_ml = envelope, none has undercuts except the balls, whose envelope is given
separately) and the plate as the reference, as in the simulator.
"""

from __future__ import annotations

import cv2
import numpy as np

from client_sim import materials as M
from client_sim.generate import SimCapture, capture_from_scene
from client_sim.geometry import Box, Disc, Ellipsoid, Frustum, Primitive, Scene, rot_z
from client_sim.render import Pose, cast, look_pose
from client_sim.scene import SimScene, cap_primitive, spherical_cap_volume
from core.camera import Intrinsics

M3_PER_ML = 1e-6
PALETTE = np.array(
    [
        [0.10, 0.55, 0.20],  # green (a cucumber-green disc is the example)
        [0.85, 0.75, 0.10],  # yellow
        [0.60, 0.10, 0.55],  # purple
        [0.90, 0.40, 0.05],  # orange
        [0.15, 0.30, 0.75],  # blue
        [0.55, 0.35, 0.20],  # brown
        [0.80, 0.10, 0.15],  # red
        [0.95, 0.90, 0.80],  # cream
        [0.30, 0.20, 0.10],  # dark brown
        [0.45, 0.70, 0.65],  # teal
    ]
)
PALETTE_NAMES = ("green", "yellow", "purple", "orange", "blue", "brown", "red", "cream", "dark brown", "teal")
PLATE_COLOURS = np.array(
    [[0.20, 0.22, 0.25], [0.95, 0.60, 0.70], [0.70, 0.85, 0.60], [0.98, 0.98, 0.98], [0.25, 0.25, 0.55]]
)
TABLE_COLOURS = np.array(
    [[0.35, 0.35, 0.38], [0.75, 0.70, 0.60], [0.15, 0.25, 0.20], [0.55, 0.20, 0.15], [0.85, 0.85, 0.88]]
)


def _material(name: str, colour: np.ndarray) -> M.Material:
    c = tuple(float(v) for v in np.clip(colour, 0, 1))
    return M.Material(name, c, c, grain_amp=0.0, gloss=0.0)


def _food(rng: np.random.Generator, cx: float, cy: float, z0: float, r: float, obj: int, mat: int):
    """One solid of footprint radius ~r at (cx, cy) on the plane z0: (primitives, volume m^3,
    envelope m^3, shape name)."""
    kind = ("dome", "cylinder", "heap", "box", "balls")[int(rng.integers(5))]
    if kind == "dome":
        h = r * rng.uniform(0.35, 0.7)
        v = spherical_cap_volume(r, h)
        return [cap_primitive(cx, cy, z0, r, h, obj, mat)], v, v, kind
    if kind == "cylinder":
        h = rng.uniform(0.008, 0.03)
        prims = [Frustum(obj=obj, material=mat, cx=cx, cy=cy, r0=r, z0=z0, r1=r, z1=z0 + h)]
        prims.append(Disc(obj=obj, material=mat, cx=cx, cy=cy, z=z0 + h, r_out=r))
        v = np.pi * r * r * h
        return prims, v, v, kind
    if kind == "heap":
        h = r * rng.uniform(0.5, 0.9)
        r1 = r * rng.uniform(0.15, 0.4)
        prims = [Frustum(obj=obj, material=mat, cx=cx, cy=cy, r0=r, z0=z0, r1=r1, z1=z0 + h)]
        prims.append(Disc(obj=obj, material=mat, cx=cx, cy=cy, z=z0 + h, r_out=r1))
        v = np.pi * h * (r * r + r * r1 + r1 * r1) / 3
        return prims, v, v, kind
    if kind == "box":
        a, b = r * rng.uniform(1.0, 1.35), r * rng.uniform(0.55, 0.9)
        h = rng.uniform(0.012, 0.035)
        box = Box(
            obj=obj,
            material=mat,
            center=np.array([cx, cy, z0 + h / 2]),
            half=np.array([a, b, h / 2]) * 0.999,
            R=rot_z(rng.uniform(0, np.pi)),
        )
        v = 8 * a * b * h / 2 * 0.999**3
        return [box], v, v, kind
    n = int(rng.integers(3, 7))
    rb = r * 0.38
    angles = np.linspace(0, 2 * np.pi, n, endpoint=False) + rng.uniform(0, 1)
    ring = r - rb
    prims = [
        Ellipsoid(
            obj=obj,
            material=mat,
            center=np.array([cx + ring * np.cos(t), cy + ring * np.sin(t), z0 + rb]),
            axes=np.full(3, rb),
        )
        for t in angles[: max(1, int(2 * np.pi * ring / (2.1 * rb)))]
    ]
    v = len(prims) * 4 / 3 * np.pi * rb**3
    env = len(prims) * (np.pi * rb * rb * rb + 2 / 3 * np.pi * rb**3)  # column under each ball's top half
    return prims, v, env, kind


def build_heldout_scene(rng: np.random.Generator) -> tuple[SimScene, bool]:
    """A plate with 1-4 solids; returns the scene and whether the plate is square."""
    materials: list[M.Material] = []

    def add(m: M.Material) -> int:
        materials.append(m)
        return len(materials) - 1

    prims: list[Primitive] = [
        Disc(
            obj=0, material=add(_material("table", TABLE_COLOURS[int(rng.integers(5))] * rng.uniform(0.8, 1.1))), z=0.0
        )
    ]
    square = rng.random() < 0.3
    half = rng.uniform(0.10, 0.13)
    thick = rng.uniform(0.006, 0.012)
    pmat = add(_material("plate", PLATE_COLOURS[int(rng.integers(5))]))
    if square:
        prims.append(
            Box(
                obj=100,
                material=pmat,
                center=np.array([0.0, 0.0, thick / 2]),
                half=np.array([half, half, thick / 2]),
                R=rot_z(rng.uniform(0, np.pi / 2)),
            )
        )
    else:
        prims.append(Disc(obj=100, material=pmat, z=thick, r_out=half))
        prims.append(Frustum(obj=100, material=pmat, r0=half, z0=0.0, r1=half, z1=thick))
    n = int(rng.choice([1, 2, 2, 3, 3, 4]))
    items, placed = [], []
    for k in range(1, n + 1):
        r = rng.uniform(0.022, 0.045) / np.sqrt(max(1.0, n / 2))
        for _ in range(60):
            rho = rng.uniform(0, half * 0.8 - r)
            th = rng.uniform(0, 2 * np.pi)
            cx, cy = rho * np.cos(th), rho * np.sin(th)
            if all(np.hypot(cx - x, cy - y) > r + rr + 0.006 for x, y, rr in placed):
                break
        else:
            continue
        placed.append((cx, cy, r))
        colour = int(rng.integers(len(PALETTE)))
        mat = add(_material("food", PALETTE[colour] * rng.uniform(0.85, 1.1)))
        fp, v, env, kind = _food(rng, cx, cy, thick, r, k, mat)
        prims += fp
        items.append(
            {
                "label": "food",
                "ndb_number": None,
                "volume_ml": env / M3_PER_ML,
                "solid_volume_ml": v / M3_PER_ML,
                "envelope_volume_ml": env / M3_PER_ML,
                "mask_index": len(items) + 1,
                "pieces": 1,
                "shape": kind,
                "colour": PALETTE_NAMES[colour],
            }
        )
        for p in fp:
            p.obj = len(items)
    diameter = 2 * half * 1e3
    refs = [{"label": "plate", "obj": 100, "type": "plate", "diameter_mm": diameter, "square": square}]
    sim = SimScene(Scene(prims, materials), items, refs, thick, np.array([0.0, 0.0, thick]), half)
    return sim, square


def shade_plain(scene: Scene, K: Intrinsics, pose: Pose, rng: np.random.Generator) -> np.ndarray:
    """(H, W, 3) uint8: flat colours, two directional lights and ambient, gamma 2.2, mild blur,
    grain and JPEG at quality 80-95."""
    r = cast(scene, K, pose)
    H, W = r.z_m.shape
    mats = np.array([p.material for p in scene.primitives])
    prim = r.prim.ravel()
    colours = np.array([m.color for m in scene.materials], np.float32)
    alb = np.where((prim >= 0)[:, None], colours[mats[np.maximum(prim, 0)]], 0.0)
    n = r.normals.reshape(-1, 3).astype(np.float32)
    light = np.zeros_like(alb)
    for _ in range(2):
        el, az = np.radians(rng.uniform(35, 80)), rng.uniform(0, 2 * np.pi)
        d = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], np.float32)
        light += rng.uniform(0.35, 0.6) * np.clip(n @ d, 0, None)[:, None]
    col = alb * (light + rng.uniform(0.2, 0.35)) * rng.uniform(0.8, 1.1)
    img = (np.clip(col, 0, 1) ** (1 / 2.2)).reshape(H, W, 3) * 255
    img = cv2.GaussianBlur(img.astype(np.float32), (0, 0), 0.7) + rng.normal(0, 2.0, (H, W, 3)).astype(np.float32)
    img = np.clip(img + 0.5, 0, 255).astype(np.uint8)
    ok, buf = cv2.imencode(".jpg", img[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(80, 96))])
    return cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1].copy()


def heldout_capture(rng: np.random.Generator, profile: str = "typical") -> tuple[SimCapture, bool]:
    """One capture of this style (see the module docstring) and whether its plate is square."""
    sim, square = build_heldout_scene(rng)
    f = rng.uniform(560, 600)
    K = Intrinsics(fx=f, fy=f, cx=319.5 + rng.normal(0, 2), cy=239.5 + rng.normal(0, 2), width=640, height=480)
    target = sim.centre + np.array([*rng.normal(0, 0.015, 2), 0.0])
    pose = look_pose(
        target,
        rng.uniform(0.38, 0.55),
        np.radians(rng.uniform(5, 40)),
        rng.uniform(0, 2 * np.pi),
        np.radians(rng.uniform(-10, 10)),
    )
    cap = capture_from_scene(rng, sim, K, pose, profile=profile, sensor="arkit")
    rgb = shade_plain(sim.scene, K, pose, rng)
    ok, jpg = cv2.imencode(".jpg", rgb[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 95])
    cap.files["rgb"] = ("rgb.jpg", jpg.tobytes(), "image/jpeg")
    cap.rgb = cv2.imdecode(jpg, cv2.IMREAD_COLOR)[..., ::-1].copy()
    return cap, square
