"""Bytes -> arrays: every image, mask, depth and confidence encoding of API.md, with the size
checks done before any pixel is decoded.

Pure: bytes and the parsed metadata in, `CaptureInputs` out; no I/O. Every failure is a
named client error whose message says what is wrong and how to fix it:

    UnsupportedMediaType (415)  not PNG/JPEG where an image is required
    PayloadTooLarge (413)       more pixels than allowed (read from the header)
    InvalidInput (422)          sizes inconsistent with the metadata, byte lengths, missing parts
    DecodeError (422)           bytes that do not decode as declared
"""

from __future__ import annotations

import io
import warnings
from dataclasses import dataclass

import cv2
import numpy as np
from PIL import Image

from core.camera import Intrinsics
from core.errors import DecodeError, InvalidInput, PayloadTooLarge, UnsupportedMediaType
from core.metadata import CaptureMetadata, IntrinsicsIn
from server.pipeline.inputs import CaptureInputs, ItemHint, Reference, StereoPair
from server.pipeline.stereo_calibration import StereoCalibration, rectify_pair
from server.pipeline.working import DEFAULT_WORKING_PIXELS, to_working

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
JPEG_MAGIC = b"\xff\xd8\xff"
DEPTH_BYTES_PER_PIXEL = {"raw_u16le_mm": 2, "raw_depth16": 2, "raw_f32le_m": 4}
# A phone's main camera: 12 MP (4032 x 3024). The pipeline works at a bounded working
# resolution whatever the upload (server.pipeline.working), so more pixels would only cost
# decoding memory.
DEFAULT_MAX_IMAGE_PIXELS = 4032 * 3024
# A RealSense in its common 848 x 480 mode (phones send at most 640 x 480); the per-item stages
# scale with it.
DEFAULT_MAX_DEPTH_PIXELS = 848 * 480

# The multipart parts of POST /v1/captures besides `metadata` (API.md), and what each holds.
PARTS: dict[str, str] = {
    "rgb": "PNG or JPEG colour image",
    "depth": "depth map in metadata.depth.encoding",
    "confidence": "per-depth-pixel confidence, PNG or raw bytes",
    "stereo_left": "left image (rectified, or raw when metadata.stereo names a calibration)",
    "stereo_right": "right image (rectified, or raw when metadata.stereo names a calibration)",
    "masks": "8/16-bit grey PNG, k = metadata.items[k-1]",
}


@dataclass(frozen=True)
class Limits:
    """What one capture may hold (the server's settings set them: FOODVOL_MAX_*), and the
    working resolution it is measured at (FOODVOL_WORKING_PIXELS)."""

    max_image_pixels: int = DEFAULT_MAX_IMAGE_PIXELS
    max_depth_pixels: int = DEFAULT_MAX_DEPTH_PIXELS
    max_items: int = 32
    working_pixels: int = DEFAULT_WORKING_PIXELS


def image_format(data: bytes) -> str | None:
    """'png', 'jpeg' or None, from the magic bytes."""
    if data[:8] == PNG_MAGIC:
        return "png"
    if data[:3] == JPEG_MAGIC:
        return "jpeg"
    return None


def content_type_of(data: bytes) -> str:
    fmt = image_format(data)
    return {"png": "image/png", "jpeg": "image/jpeg"}.get(fmt, "application/octet-stream")


def image_size(data: bytes, part: str) -> tuple[int, int]:
    """(width, height) of a PNG or JPEG, read from its header only."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", Image.DecompressionBombWarning)
        try:
            with Image.open(io.BytesIO(data)) as im:
                return int(im.width), int(im.height)
        except Image.DecompressionBombError:
            raise PayloadTooLarge(
                f"'{part}' declares too many pixels to decode safely: send a smaller image", code="too_many_pixels"
            ) from None
        except Exception as exc:
            raise DecodeError(f"'{part}' is not a readable PNG/JPEG header ({exc}): re-encode it") from None


def _check_image(
    data: bytes,
    part: str,
    *,
    formats: tuple[str, ...],
    max_pixels: int,
    expect: tuple[int, int] | None,
    expect_what: str = "",
) -> str:
    """Check the format and the header size before decoding; return the format."""
    if not data:
        raise InvalidInput(f"'{part}' is empty: send the file's bytes", code="empty_part")
    fmt = image_format(data)
    if fmt is None or fmt not in formats:
        found = fmt or "neither PNG nor JPEG"
        raise UnsupportedMediaType(f"'{part}' must be {' or '.join(f.upper() for f in formats)}, got {found}")
    width, height = image_size(data, part)
    if width * height > max_pixels:
        raise PayloadTooLarge(
            f"'{part}' is {width}x{height} = {width * height} pixels, more than the limit of "
            f"{max_pixels}: downscale it (and its intrinsics) before uploading",
            code="too_many_pixels",
        )
    if expect is not None and (width, height) != expect:
        raise InvalidInput(
            f"'{part}' is {width}x{height} but {expect_what or 'the metadata'} says "
            f"{expect[0]}x{expect[1]}: send matching sizes",
            code="size_mismatch",
        )
    return fmt


def _imdecode(data: bytes, part: str, flags: int) -> np.ndarray:
    arr = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), flags)
    if arr is None:
        raise DecodeError(f"'{part}' could not be decoded (truncated or corrupt): re-encode it")
    return arr


def decode_rgb(
    data: bytes, *, expect: tuple[int, int] | None = None, max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS, part: str = "rgb"
) -> np.ndarray:
    """PNG/JPEG bytes -> (H, W, 3) uint8, RGB order. Grey is replicated, alpha dropped."""
    _check_image(data, part, formats=("png", "jpeg"), max_pixels=max_pixels, expect=expect, expect_what="metadata.rgb")
    arr = _imdecode(data, part, cv2.IMREAD_UNCHANGED)
    if arr.dtype != np.uint8:
        raise DecodeError(f"'{part}' must have 8 bits per channel, got {arr.dtype}: save it as 8-bit")
    if arr.ndim == 2:
        return np.repeat(arr[:, :, None], 3, axis=2)
    if arr.shape[2] == 4:
        return cv2.cvtColor(arr, cv2.COLOR_BGRA2RGB)
    if arr.shape[2] == 3:
        return cv2.cvtColor(arr, cv2.COLOR_BGR2RGB)
    raise DecodeError(f"'{part}' has {arr.shape[2]} channels; send RGB, RGBA or grey")


def decode_grey(
    data: bytes, *, expect: tuple[int, int] | None = None, max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS, part: str
) -> np.ndarray:
    """PNG/JPEG bytes -> (H, W) uint8 grey (stereo images)."""
    _check_image(
        data, part, formats=("png", "jpeg"), max_pixels=max_pixels, expect=expect, expect_what="metadata.stereo"
    )
    arr = _imdecode(data, part, cv2.IMREAD_GRAYSCALE)
    return arr


def decode_masks(
    data: bytes,
    *,
    expect: tuple[int, int],
    n_items: int | None,
    max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS,
    max_items: int = Limits.max_items,
) -> np.ndarray:
    """8- or 16-bit single-channel PNG -> (H, W) uint16; 0 = no food, k = item k (1-based).

    n_items: len(metadata.items); every k in the mask must have its entry there.
    """
    _check_image(
        data,
        "masks",
        formats=("png",),
        max_pixels=max_pixels,
        expect=expect,
        expect_what="metadata.rgb (masks are at rgb resolution)",
    )
    arr = _imdecode(data, "masks", cv2.IMREAD_UNCHANGED)
    if arr.ndim != 2:
        raise DecodeError(
            f"'masks' must be a single-channel PNG (grey), got {arr.shape[2]} channels: "
            "write item numbers 0..K as an 8- or 16-bit grey PNG"
        )
    if arr.dtype not in (np.uint8, np.uint16):
        raise DecodeError(f"'masks' must be 8- or 16-bit, got {arr.dtype}")
    masks = arr.astype(np.uint16)
    labels = np.unique(masks)
    labels = labels[labels > 0]
    if len(labels) > max_items:
        raise InvalidInput(
            f"'masks' holds {len(labels)} items, more than the limit of {max_items}", code="too_many_items"
        )
    if n_items is not None and len(labels) and int(labels.max()) > n_items:
        raise InvalidInput(
            f"'masks' contains item {int(labels.max())} but metadata.items has only {n_items} "
            "entries: describe every mask value k in metadata.items[k-1]",
            code="mask_items_mismatch",
        )
    return masks


def decode_depth(
    data: bytes,
    *,
    encoding: str,
    width: int,
    height: int,
    scale_m: float = 0.001,
    max_pixels: int = DEFAULT_MAX_DEPTH_PIXELS,
) -> np.ndarray:
    """Depth bytes -> (h, w) float32 metres along the optical axis (Z), 0 = missing.

    png16_mm      16-bit grey PNG, value * scale_m (scale_m = 0.001 for millimetres)
    raw_u16le_mm  little-endian uint16, row-major, value * scale_m
    raw_depth16   Android DEPTH16: (value & 0x1FFF) millimetres; the top 3 bits are confidence
    raw_f32le_m   little-endian float32 metres; 0, NaN, inf and negatives are missing
    """
    if width * height > max_pixels:
        raise PayloadTooLarge(
            f"depth {width}x{height} exceeds the limit of {max_pixels} pixels: send the sensor's own depth map",
            code="too_many_pixels",
        )
    if encoding == "png16_mm":
        _check_image(
            data, "depth", formats=("png",), max_pixels=max_pixels, expect=(width, height), expect_what="metadata.depth"
        )
        arr = _imdecode(data, "depth", cv2.IMREAD_UNCHANGED)
        if arr.ndim != 2 or arr.dtype != np.uint16:
            raise DecodeError(
                "'depth' with encoding png16_mm must be a 16-bit single-channel PNG, got "
                f"{arr.dtype} with {1 if arr.ndim == 2 else arr.shape[2]} channel(s): "
                "save the millimetre values as 16-bit grey, or use raw_u16le_mm"
            )
        return (arr.astype(np.float64) * scale_m).astype(np.float32)
    if encoding not in DEPTH_BYTES_PER_PIXEL:
        raise InvalidInput(
            f"unknown depth encoding {encoding!r}: use png16_mm, raw_u16le_mm, raw_depth16 or raw_f32le_m",
            code="unknown_encoding",
        )
    if image_format(data) is not None:
        raise InvalidInput(
            f"'depth' is an image file but metadata.depth.encoding is {encoding!r}: use png16_mm for a 16-bit PNG",
            code="depth_size_mismatch",
        )
    bpp = DEPTH_BYTES_PER_PIXEL[encoding]
    expected = width * height * bpp
    if len(data) != expected:
        raise InvalidInput(
            f"'depth' has {len(data)} bytes but {encoding} at {width}x{height} needs "
            f"{width} x {height} x {bpp} = {expected}: check metadata.depth width/height "
            "and the encoding",
            code="depth_size_mismatch",
        )
    if encoding == "raw_u16le_mm":
        raw = np.frombuffer(data, dtype="<u2").reshape(height, width)
        return (raw.astype(np.float64) * scale_m).astype(np.float32)
    if encoding == "raw_depth16":
        raw = np.frombuffer(data, dtype="<u2").reshape(height, width)
        return ((raw & 0x1FFF).astype(np.float64) * 0.001).astype(np.float32)
    raw = np.frombuffer(data, dtype="<f4").reshape(height, width).astype(np.float32)
    return np.where(np.isfinite(raw) & (raw > 0), raw, np.float32(0.0)).astype(np.float32)


def decode_confidence(data: bytes, *, encoding: str, width: int, height: int) -> np.ndarray:
    """Confidence bytes (PNG or raw, one byte per depth pixel) -> (h, w) float32 in 0..1.

    u8     ARCore 0..255 -> value / 255
    arkit  0 low, 1 medium, 2 high -> value / 2
    """
    if encoding not in ("u8", "arkit"):
        raise InvalidInput(f"unknown confidence encoding {encoding!r}: use u8 or arkit", code="unknown_encoding")
    if image_format(data) == "png":
        _check_image(
            data,
            "confidence",
            formats=("png",),
            max_pixels=width * height,
            expect=(width, height),
            expect_what="metadata.depth (confidence is at depth resolution)",
        )
        arr = _imdecode(data, "confidence", cv2.IMREAD_UNCHANGED)
        if arr.ndim != 2 or arr.dtype != np.uint8:
            raise DecodeError("'confidence' must be an 8-bit single-channel PNG or raw bytes")
    elif image_format(data) == "jpeg":
        raise UnsupportedMediaType("'confidence' must be PNG or raw bytes, not JPEG (lossy)")
    else:
        if len(data) != width * height:
            raise InvalidInput(
                f"'confidence' has {len(data)} bytes but the depth is {width}x{height}, which needs "
                f"{width * height} (one byte per depth pixel)",
                code="confidence_size_mismatch",
            )
        arr = np.frombuffer(data, dtype=np.uint8).reshape(height, width)
    if encoding == "arkit":
        if int(arr.max(initial=0)) > 2:
            raise DecodeError(
                f"'confidence' with encoding arkit holds values up to {int(arr.max())}; ARKit "
                "confidence is 0, 1 or 2 (use encoding u8 for 0..255)"
            )
        return (arr.astype(np.float32) / 2.0).astype(np.float32)
    return (arr.astype(np.float32) / 255.0).astype(np.float32)


def _intrinsics(meta: IntrinsicsIn, width: int, height: int) -> Intrinsics:
    return Intrinsics(fx=meta.fx, fy=meta.fy, cx=meta.cx, cy=meta.cy, width=width, height=height)


def check_parts(metadata: CaptureMetadata, parts: dict[str, bytes]) -> None:
    """Which parts must, may and must not be present, given the metadata (no decoding)."""
    if "rgb" not in parts:
        raise InvalidInput("the 'rgb' part is missing: every capture needs the colour image", code="missing_part")
    has_depth = "depth" in parts
    has_stereo = "stereo_left" in parts or "stereo_right" in parts
    if has_stereo and not ("stereo_left" in parts and "stereo_right" in parts):
        raise InvalidInput("send both 'stereo_left' and 'stereo_right', or neither", code="missing_part")
    if has_depth:
        if metadata.depth is None:
            raise InvalidInput(
                "a 'depth' part was sent without metadata.depth: give its width, height, encoding and intrinsics",
                code="missing_metadata",
            )
        if metadata.depth.intrinsics is None:
            raise InvalidInput(
                "metadata.depth.intrinsics is required (fx, fy, cx, cy in depth pixels): the "
                "server never guesses them from the rgb intrinsics, because the depth image is "
                "usually a crop of a different aspect ratio",
                code="missing_depth_intrinsics",
            )
    if has_stereo and metadata.stereo is None:
        raise InvalidInput(
            "a stereo pair was sent without metadata.stereo: give baseline_mm, intrinsics, width and height",
            code="missing_metadata",
        )
    if metadata.depth is not None and not has_depth:
        raise InvalidInput(
            "metadata.depth describes a depth map but the 'depth' part is missing: send it, or leave metadata.depth "
            "out for an rgb-only capture (its items are found and named, with no volume)",
            code="missing_part",
        )
    if metadata.stereo is not None and not has_stereo:
        raise InvalidInput(
            "metadata.stereo describes a stereo pair but the 'stereo_left' and 'stereo_right' parts are missing",
            code="missing_part",
        )
    if "confidence" in parts and not has_depth:
        raise InvalidInput("'confidence' belongs to a 'depth' part, which is missing", code="missing_part")


def depth_step_m(encoding: str, scale_m: float) -> float:
    """The quantisation step (metres) of a depth encoding: one unit of an integer encoding, 0 for
    float depth."""
    if encoding == "raw_f32le_m":
        return 0.0
    if encoding == "raw_depth16":
        return 0.001
    return float(scale_m)


def decode_capture(
    metadata: CaptureMetadata,
    parts: dict[str, bytes],
    *,
    limits: Limits = Limits(),
    reference: Reference | None = None,
    stereo_calibration: StereoCalibration | None = None,
) -> CaptureInputs:
    """Validate and decode one capture: the decode stage. Returns it at the working
    resolution (limits.working_pixels, server.pipeline.working).

    parts : multipart part name -> bytes (the names of PARTS); unknown names are rejected.
    reference : the resolved reference (e.g. with a bowl profile); default from metadata.
    stereo_calibration : the calibration metadata.stereo.calibration_id names (the server's
        registry resolves it); the raw pair is rectified with it.
    """
    unknown = set(parts) - set(PARTS)
    if unknown:
        raise InvalidInput(
            f"unknown part(s) {sorted(unknown)}: the parts are metadata, {', '.join(PARTS)}",
            code="unknown_part",
        )
    max_items, max_image_pixels, max_depth_pixels = limits.max_items, limits.max_image_pixels, limits.max_depth_pixels
    if len(metadata.items) > max_items:
        raise InvalidInput(
            f"metadata.items has {len(metadata.items)} entries, more than the limit of {max_items}",
            code="too_many_items",
        )
    check_parts(metadata, parts)
    rgb_size = (metadata.rgb.width, metadata.rgb.height)
    if rgb_size[0] * rgb_size[1] > max_image_pixels:
        raise PayloadTooLarge(
            f"metadata.rgb declares {rgb_size[0]}x{rgb_size[1]} = {rgb_size[0] * rgb_size[1]} pixels, more than the "
            f"limit of {max_image_pixels} (a 12 MP phone photo): downscale it (and its intrinsics) before uploading",
            code="too_many_pixels",
        )
    rgb = decode_rgb(parts["rgb"], expect=rgb_size, max_pixels=max_image_pixels)
    rgb_intrinsics = _intrinsics(metadata.rgb.intrinsics, *rgb_size)

    depth_m = depth_intrinsics = confidence = None
    step_m = 0.001
    if "depth" in parts:
        d = metadata.depth
        depth_m = decode_depth(
            parts["depth"],
            encoding=d.encoding,
            width=d.width,
            height=d.height,
            scale_m=d.scale_m,
            max_pixels=max_depth_pixels,
        )
        depth_intrinsics = _intrinsics(d.intrinsics, d.width, d.height)
        step_m = depth_step_m(d.encoding, d.scale_m)
        if "confidence" in parts:
            enc = metadata.confidence.encoding if metadata.confidence else "u8"
            confidence = decode_confidence(parts["confidence"], encoding=enc, width=d.width, height=d.height)

    stereo = None
    if "stereo_left" in parts:
        s = metadata.stereo
        size = (s.width, s.height)
        left = decode_grey(parts["stereo_left"], expect=size, max_pixels=max_image_pixels, part="stereo_left")
        right = decode_grey(parts["stereo_right"], expect=size, max_pixels=max_image_pixels, part="stereo_right")
        if s.calibration_id is None:
            stereo = StereoPair(
                left=left, right=right, intrinsics=_intrinsics(s.intrinsics, *size), baseline_m=s.baseline_mm / 1000.0
            )
        elif stereo_calibration is None:
            raise InvalidInput(
                f"stereo.calibration_id {s.calibration_id!r} names no calibration known here: register it with "
                "POST /v1/stereo/calibrations",
                code="unknown_stereo_calibration",
            )
        else:
            stereo = rectify_pair(left, right, stereo_calibration)

    masks = None
    if "masks" in parts:
        masks = decode_masks(
            parts["masks"],
            expect=rgb_size,
            n_items=len(metadata.items),
            max_pixels=max_image_pixels,
            max_items=max_items,
        )

    items = tuple(
        ItemHint(
            label=i.label,
            ndb_number=i.ndb_number,
            fdc_id=i.fdc_id,
            point=tuple(i.point) if i.point else None,
            box=tuple(i.box) if i.box else None,
        )
        for i in metadata.items
    )
    if reference is None:
        ref = metadata.reference
        reference = Reference(type=ref.type, diameter_mm=ref.diameter_mm, bowl_id=ref.bowl_id)
    decoded = CaptureInputs(
        rgb=rgb,
        rgb_intrinsics=rgb_intrinsics,
        depth_m=depth_m,
        depth_intrinsics=depth_intrinsics,
        depth_step_m=step_m,
        confidence=confidence,
        stereo=stereo,
        masks=masks,
        items=items,
        reference=reference,
        gravity=tuple(metadata.gravity) if metadata.gravity else None,
        bowl_observation=_bowl_observation(metadata),
    )
    return to_working(decoded, limits.working_pixels)


def _bowl_observation(metadata: CaptureMetadata) -> tuple[np.ndarray, np.ndarray] | None:
    obs = metadata.bowl_observation
    if obs is None:
        return None
    return np.asarray(obs.rim_points, dtype=np.float64), np.asarray(obs.level_points, dtype=np.float64)


def encode_depth_png16_mm(depth_m: np.ndarray) -> bytes:
    """(h, w) float metres -> 16-bit grey PNG in millimetres (0 = missing), rounded, clipped."""
    d = np.asarray(depth_m, dtype=np.float64)
    mm = np.where(np.isfinite(d) & (d > 0), np.rint(d * 1000.0), 0.0)
    ok, buf = cv2.imencode(".png", np.clip(mm, 0, 65535).astype(np.uint16))
    if not ok:
        raise DecodeError("could not encode the depth map as PNG")
    return buf.tobytes()
