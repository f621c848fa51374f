"""make_capture(): one simulated phone capture with its exact ground truth.

The capture is what the phone app uploads (metadata + multipart files, in the
encodings of ../shared/API.md) plus the truth the server never sees. Scenes
come from ``client_sim.scene``, pixels from ``client_sim.render``, depth errors
from ``client_sim.depth``.
"""

from __future__ import annotations

import uuid
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta

import cv2
import numpy as np

from client_sim import depth as D
from client_sim.materials import NoiseTextures
from client_sim.render import Lighting, Pose, cast, sample_pose, shade
from client_sim.scene import SimScene, build_scene
from core.camera import Intrinsics
from core.metadata import CaptureMetadata
from server.pipeline.decode import Limits, decode_capture, decode_rgb
from server.pipeline.inputs import CaptureInputs

RGB_SIZE = (640, 480)  # phone camera image, 4:3
ARCORE_DEPTH_SIZE = (160, 90)  # ARCore depth image, 16:9, a band of the camera view
ARKIT_DEPTH_SIZE = (256, 192)  # ARKit sceneDepth, same 4:3 view as the camera
SENSORS = ("arcore", "arkit", "realsense")
ARCORE_ENCODINGS = ("png16_mm", "raw_u16le_mm", "raw_depth16")
GRAVITY_NOISE_MS2 = 0.03  # accelerometer noise of a phone at rest, per axis (m/s^2)
# A month that has passed: a server refuses a captured_at in its future (core.metadata.CLOCK_SKEW).
_EPOCH = datetime(2026, 11, 1, 12, 0, tzinfo=UTC)


@dataclass
class SimCapture:
    """One capture: what is uploaded (metadata, files) and what is true.

    rgb : (H, W, 3) uint8 as decoded from files["rgb"]
    instance_mask : (H, W) uint16, k = food item k (truth, always present)
    reference_mask : (H, W) uint16, k = reference object k (plate/bowl) of truth["references"]
    depth_truth_m : (h, w) float64 noiseless depth at the depth image's size (block mean), metres
    """

    metadata: CaptureMetadata
    files: dict[str, tuple[str, bytes, str]]
    truth: dict
    rgb: np.ndarray
    rgb_intrinsics: Intrinsics
    instance_mask: np.ndarray
    reference_mask: np.ndarray
    depth_intrinsics: Intrinsics | None = None
    depth_truth_m: np.ndarray | None = None
    pose: Pose | None = None
    scene: SimScene | None = field(default=None, repr=False)

    @property
    def capture_id(self) -> str:
        return str(self.metadata.capture_id)

    def metadata_json(self) -> str:
        return self.metadata.model_dump_json(exclude_none=True)

    def to_inputs(self, limits: Limits = Limits()) -> CaptureInputs:
        """The pipeline's input, decoded from the very bytes that would be uploaded, by the
        server's own decode stage."""
        parts = {name: data for name, (_, data, _) in self.files.items()}
        return decode_capture(self.metadata, parts, limits=limits)


# ----------------------------------------------------------------------------- encodings


def encode_png(a: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", a)
    if not ok:
        raise RuntimeError("OpenCV could not encode a PNG")
    return buf.tobytes()


def encode_depth(depth_m: np.ndarray, encoding: str, scale_m: float = 0.001) -> bytes:
    """depth_m : (h, w) float32 metres, 0 = missing -> bytes in an API.md encoding."""
    if encoding == "raw_f32le_m":
        return np.ascontiguousarray(depth_m, dtype="<f4").tobytes()
    units = np.rint(np.asarray(depth_m, dtype=np.float64) / scale_m)
    if encoding == "raw_depth16":
        units = np.where(units > 0x1FFF, 0, units)  # DEPTH16 holds 13 bits of mm; farther is "no depth"
    u16 = np.clip(units, 0, 65535).astype(np.uint16)
    if encoding == "png16_mm":
        return encode_png(u16)
    if encoding in ("raw_u16le_mm", "raw_depth16"):
        return u16.astype("<u2").tobytes()
    raise ValueError(
        f"unknown depth encoding {encoding!r}; use one of png16_mm, raw_u16le_mm, raw_depth16, raw_f32le_m"
    )


# ----------------------------------------------------------------------------- the capture


def _box(mask: np.ndarray) -> list[float] | None:
    """[x0, y0, x1, y1] pixel bounds of a mask (x1, y1 exclusive), None if empty."""
    ys, xs = np.nonzero(mask)
    if xs.size == 0:
        return None
    return [float(xs.min()), float(ys.min()), float(xs.max() + 1), float(ys.max() + 1)]


def sample_intrinsics(rng: np.random.Generator) -> Intrinsics:
    """A phone's main camera at 640x480: 62-68 degree horizontal field of view,
    principal point a few pixels off centre."""
    f = rng.uniform(475.0, 525.0)
    return Intrinsics(
        fx=f,
        fy=f * rng.uniform(0.998, 1.002),
        cx=319.5 + rng.normal(0, 3),
        cy=239.5 + rng.normal(0, 3),
        width=RGB_SIZE[0],
        height=RGB_SIZE[1],
    )


def arcore_band_intrinsics(K: Intrinsics, band_top: int, factor: int = 4) -> Intrinsics:
    """Intrinsics of a depth image that is rows band_top .. band_top + h*factor of
    the RGB image, block-reduced by ``factor``. Depth pixel (i, j) covers RGB
    pixels factor*i .. factor*i+factor-1 (+ band_top rows), whose centre is at
    factor*i + (factor-1)/2, hence the (factor-1)/2 shift."""
    w, h = ARCORE_DEPTH_SIZE
    s = (factor - 1) / 2.0
    return Intrinsics(
        fx=K.fx / factor, fy=K.fy / factor, cx=(K.cx - s) / factor, cy=(K.cy - band_top - s) / factor, width=w, height=h
    )


def make_capture(
    rng: np.random.Generator,
    profile: str = "typical",
    foods: list[str] | None = None,
    with_masks: bool = False,
    sensor: str = "arcore",
    tilt_deg: float | None = None,
    depth_encoding: str = "png16_mm",
    device_id: str = "sim-phone-1",
    study_id: str = "sim",
    participant_id: str | None = None,
) -> SimCapture:
    """Render one capture of a random (or the given) meal with exact truth.

    rng : the only source of randomness (same seed -> same bytes)
    profile : depth error profile, one of client_sim.depth.PROFILES (ideal, typical, poor)
    foods : food labels (client_sim.scene.PLATE_FOODS, or one of BOWL_FOODS); None = random
    with_masks : upload the true instance masks and item labels (the server then skips its segmenter)
    sensor : "arcore" (160x90 band), "arkit" (256x192 float32, confidence 0/1/2), "realsense" (z16, 0.1 mm units)
    tilt_deg : camera tilt from straight down; None = uniform 0-30 degrees
    depth_encoding : ARCore encoding: png16_mm, raw_u16le_mm or raw_depth16
    """
    if profile not in D.PROFILES:
        raise ValueError(f"unknown depth profile {profile!r}; use one of {sorted(D.PROFILES)}")
    if sensor not in SENSORS:
        raise ValueError(f"unknown sensor {sensor!r}; use one of {SENSORS}")
    if depth_encoding not in ARCORE_ENCODINGS:
        raise ValueError(f"ARCore depth encoding must be one of {ARCORE_ENCODINGS}, got {depth_encoding!r}")
    if tilt_deg is not None and not 0.0 <= tilt_deg < 80.0:
        raise ValueError(f"tilt_deg must be in [0, 80) degrees from straight down, got {tilt_deg}")
    sim = build_scene(rng, foods)
    K = sample_intrinsics(rng)
    pose = sample_pose(rng, sim.centre, tilt_deg)
    return capture_from_scene(
        rng,
        sim,
        K,
        pose,
        profile=profile,
        with_masks=with_masks,
        sensor=sensor,
        depth_encoding=depth_encoding,
        device_id=device_id,
        study_id=study_id,
        participant_id=participant_id,
    )


def capture_from_scene(
    rng: np.random.Generator,
    sim: SimScene,
    K: Intrinsics,
    pose: Pose,
    profile: str = "typical",
    with_masks: bool = False,
    sensor: str = "arcore",
    depth_encoding: str = "png16_mm",
    device_id: str = "sim-phone-1",
    study_id: str = "sim",
    participant_id: str | None = None,
    band_top: int | None = None,
) -> SimCapture:
    """Render a given scene from a given camera into a capture (make_capture's second half).

    band_top : first RGB row of the ARCore depth band (None = random)."""
    if profile not in D.PROFILES:
        raise ValueError(f"unknown depth profile {profile!r}; use one of {sorted(D.PROFILES)}")
    if sensor not in SENSORS:
        raise ValueError(f"unknown sensor {sensor!r}; use one of {SENSORS}")
    params = D.PROFILES[profile]
    r = cast(sim.scene, K, pose)
    light = Lighting.sample(rng)
    rgb, spec = shade(sim.scene, r, light, rng, NoiseTextures(int(rng.integers(1 << 31))))
    specular = np.clip(
        (spec - 0.2) / 0.6, 0.0, 1.0
    )  # highlight radiance above 0.2 (diffuse white ~ 1) counts as a highlight
    mats = sim.scene.materials
    mat_of_prim = np.array([p.material for p in sim.scene.primitives])
    textureless = np.array([m.textureless for m in mats])[mat_of_prim[np.maximum(r.prim, 0)]]

    instance = np.where((r.obj > 0) & (r.obj < 100), r.obj, 0).astype(np.uint16)
    reference = np.where(r.obj >= 100, r.obj - 99, 0).astype(np.uint16)
    z = np.where(np.isfinite(r.z_m), r.z_m, 0.0)

    files: dict[str, tuple[str, bytes, str]] = {}
    ok, jpg = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 92])
    if not ok:
        raise RuntimeError("OpenCV could not encode the RGB image as JPEG")
    files["rgb"] = ("rgb.jpg", jpg.tobytes(), "image/jpeg")
    scene_truth: dict = {"tilt_deg": None, "camera_height_mm": None}
    depth_meta: dict
    conf_meta = None
    # one global scale error per capture: VIO scale for ARCore, smaller for LiDAR and a calibrated stereo module
    scale = 1.0 + {"arcore": 1.0, "arkit": 0.5, "realsense": 0.3}[sensor] * params.scale_sd * rng.standard_normal()
    if sensor == "arcore":
        w, h = ARCORE_DEPTH_SIZE
        if band_top is None:
            band_top = int(rng.integers(0, K.height - 4 * h + 1))
        if K.width != 4 * w or not 0 <= band_top <= K.height - 4 * h:
            raise ValueError(
                f"an ARCore capture needs a {4 * w}-pixel-wide RGB image and a band top in 0..{K.height - 4 * h}, "
                f"got width {K.width}, band top {band_top}"
            )
        Kd = arcore_band_intrinsics(K, band_top)
        rows = slice(band_top, band_top + 4 * h)
        depth_m, conf = D.arcore_depth(z[rows], specular[rows], textureless[rows], 4, params, rng, scale)
        depth_truth = D.block_reduce(z[rows], 4, "mean")
        files["depth"] = (
            "depth.png" if depth_encoding == "png16_mm" else "depth.bin",
            encode_depth(depth_m, depth_encoding),
            "image/png" if depth_encoding == "png16_mm" else "application/octet-stream",
        )
        files["confidence"] = ("confidence.png", encode_png(conf), "image/png")
        depth_meta = {"width": w, "height": h, "encoding": depth_encoding, "scale_m": 0.001}
        conf_meta = {"encoding": "u8"}
        scene_truth["depth_band_top_px"] = band_top
    elif sensor == "arkit":
        w, h = ARKIT_DEPTH_SIZE
        sx, sy = w / K.width, h / K.height
        Kd = Intrinsics(
            fx=K.fx * sx, fy=K.fy * sy, cx=(K.cx + 0.5) * sx - 0.5, cy=(K.cy + 0.5) * sy - 0.5, width=w, height=h
        )
        depth_m, conf = D.arkit_depth(z, specular, (w, h), params, rng, scale)
        depth_truth = cv2.resize(z, (w, h), interpolation=cv2.INTER_AREA)
        files["depth"] = ("depth.bin", encode_depth(depth_m, "raw_f32le_m"), "application/octet-stream")
        files["confidence"] = ("confidence.png", encode_png(conf), "image/png")
        depth_meta = {"width": w, "height": h, "encoding": "raw_f32le_m", "scale_m": 1.0}
        conf_meta = {"encoding": "arkit"}
    else:
        Kd = K
        depth_m = D.realsense_depth(z, specular, textureless, params, rng, K.fx, scale=scale)
        depth_truth = z
        files["depth"] = ("depth.png", encode_depth(depth_m, "png16_mm", 1e-4), "image/png")
        depth_meta = {"width": K.width, "height": K.height, "encoding": "png16_mm", "scale_m": 1e-4}
    depth_meta["intrinsics"] = {"fx": Kd.fx, "fy": Kd.fy, "cx": Kd.cx, "cy": Kd.cy}

    items = sim.items
    if with_masks:
        files["masks"] = ("masks.png", encode_png(instance), "image/png")
    g = pose.gravity_cam() + rng.normal(0.0, GRAVITY_NOISE_MS2, 3)
    ref_truth = sim.references[0]
    reference_meta = (
        {"type": "plate", "diameter_mm": round(ref_truth["diameter_mm"], 1)}
        if ref_truth["label"] == "plate"
        else {"type": "none"}
    )
    capture_id = str(uuid.UUID(bytes=rng.bytes(16), version=4))
    md = CaptureMetadata.model_validate(
        {
            "capture_id": capture_id,
            "device_id": device_id,
            "study_id": study_id,
            "participant_id": participant_id,
            "captured_at": (_EPOCH + timedelta(seconds=int(rng.integers(0, 86400 * 30)))).isoformat(),
            "rgb": {
                "width": K.width,
                "height": K.height,
                "intrinsics": {"fx": K.fx, "fy": K.fy, "cx": K.cx, "cy": K.cy},
            },
            "depth": depth_meta,
            "confidence": conf_meta,
            "gravity": [float(x) for x in g],
            "reference": reference_meta,
            "items": [{"label": it["label"], "ndb_number": it["ndb_number"]} for it in items] if with_masks else [],
        }
    )
    f = pose.R_wc[:, 2]
    scene_truth.update(
        {
            "tilt_deg": float(np.degrees(np.arccos(np.clip(-f[2], -1, 1)))),
            "camera_height_mm": float((pose.C[2] - sim.support_z) * 1e3),
            "gravity_true": [float(x) for x in pose.gravity_cam()],
            "depth_scale_factor": float(scale),
            "valid_depth_fraction": float(np.mean(depth_m > 0)),
            "light_elevation_deg": float(np.degrees(np.arcsin(light.direction[2]))),
        }
    )
    truth = {
        "capture_id": capture_id,
        "profile": profile,
        "sensor": sensor,
        "with_masks": with_masks,
        "items": [
            {**it, "mask_area_px": int((instance == it["mask_index"]).sum()), "box": _box(instance == it["mask_index"])}
            for it in items
        ],
        "references": [
            {k: v for k, v in ref.items() if k != "obj"}
            | {"mask_index": i + 1, "mask_area_px": int((reference == i + 1).sum())}
            for i, ref in enumerate(sim.references)
        ],
        "scene": scene_truth,
    }
    return SimCapture(md, files, truth, decode_rgb(files["rgb"][1]), K, instance, reference, Kd, depth_truth, pose, sim)
