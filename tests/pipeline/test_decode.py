"""server.pipeline.decode: every encoding of API.md against analytic values, and the size
checks that must fire before any pixel is decoded."""

from __future__ import annotations

import struct
import zlib

import cv2
import numpy as np
import pytest

from core.errors import DecodeError, InvalidInput, PayloadTooLarge, UnsupportedMediaType
from core.metadata import CaptureMetadata
from server.pipeline.decode import (
    decode_capture,
    decode_confidence,
    decode_depth,
    decode_masks,
    decode_rgb,
    encode_depth_png16_mm,
)

W, H = 16, 9


@pytest.fixture
def depth_mm() -> np.ndarray:
    rng = np.random.default_rng(0)
    d = rng.integers(200, 1200, size=(H, W)).astype(np.uint16)
    d[0, 0] = 0  # a hole
    return d


def test_png16_mm(depth_mm):
    png = cv2.imencode(".png", depth_mm)[1].tobytes()
    got = decode_depth(png, encoding="png16_mm", width=W, height=H)
    assert got.dtype == np.float32
    # float32 holds mm/1000 to ~1e-7 relative; 1e-6 m is far below the 1 mm quantum.
    np.testing.assert_allclose(got, depth_mm / 1000.0, atol=1e-6)
    assert got[0, 0] == 0


def test_png16_scale_for_realsense(depth_mm):
    png = cv2.imencode(".png", depth_mm)[1].tobytes()
    got = decode_depth(png, encoding="png16_mm", width=W, height=H, scale_m=0.000125)
    np.testing.assert_allclose(got, depth_mm * 0.000125, rtol=1e-6)


def test_raw_u16le(depth_mm):
    got = decode_depth(depth_mm.astype("<u2").tobytes(), encoding="raw_u16le_mm", width=W, height=H)
    np.testing.assert_allclose(got, depth_mm / 1000.0, atol=1e-6)
    big_endian = depth_mm.astype(">u2").tobytes()  # the wrong byte order must not decode to the same values
    assert not np.allclose(decode_depth(big_endian, encoding="raw_u16le_mm", width=W, height=H), got)


def test_raw_depth16_masks_confidence_bits(depth_mm):
    raw = (depth_mm | np.uint16(0x7 << 13)).astype("<u2").tobytes()  # all three confidence bits set
    got = decode_depth(raw, encoding="raw_depth16", width=W, height=H)
    np.testing.assert_allclose(got, (depth_mm & 0x1FFF) / 1000.0, atol=1e-6)


def test_raw_f32_missing_values(depth_mm):
    d = depth_mm / 1000.0
    d = d.astype(np.float32)
    d[1, 1], d[2, 2], d[3, 3] = np.nan, -0.5, np.inf
    got = decode_depth(d.astype("<f4").tobytes(), encoding="raw_f32le_m", width=W, height=H)
    assert got[1, 1] == got[2, 2] == got[3, 3] == 0
    assert got[4, 4] == d[4, 4]


@pytest.mark.parametrize("encoding,bpp", [("raw_u16le_mm", 2), ("raw_depth16", 2), ("raw_f32le_m", 4)])
def test_raw_byte_length_must_match(encoding, bpp):
    with pytest.raises(InvalidInput, match=f"{W} x {H} x {bpp}") as exc:
        decode_depth(b"\0" * (W * H * bpp + 1), encoding=encoding, width=W, height=H)
    assert exc.value.code == "depth_size_mismatch"


def test_depth_png_errors(depth_mm):
    eight_bit = cv2.imencode(".png", (depth_mm // 8).astype(np.uint8))[1].tobytes()
    with pytest.raises(DecodeError, match="16-bit"):
        decode_depth(eight_bit, encoding="png16_mm", width=W, height=H)
    with pytest.raises(InvalidInput, match="16x9") as exc:
        decode_depth(cv2.imencode(".png", depth_mm)[1].tobytes(), encoding="png16_mm", width=W, height=H + 1)
    assert exc.value.code == "size_mismatch"
    with pytest.raises(UnsupportedMediaType):
        decode_depth(
            cv2.imencode(".jpg", depth_mm.astype(np.uint8))[1].tobytes(), encoding="png16_mm", width=W, height=H
        )
    with pytest.raises(InvalidInput) as exc:
        decode_depth(b"\0" * (W * H * 2), encoding="zz", width=W, height=H)
    assert exc.value.code == "unknown_encoding"


def test_confidence_u8_and_arkit():
    rng = np.random.default_rng(1)
    u8 = rng.integers(0, 256, size=(H, W)).astype(np.uint8)
    np.testing.assert_allclose(decode_confidence(u8.tobytes(), encoding="u8", width=W, height=H), u8 / 255.0, atol=1e-7)
    png = cv2.imencode(".png", u8)[1].tobytes()
    np.testing.assert_allclose(decode_confidence(png, encoding="u8", width=W, height=H), u8 / 255.0, atol=1e-7)
    ark = rng.integers(0, 3, size=(H, W)).astype(np.uint8)
    np.testing.assert_allclose(decode_confidence(ark.tobytes(), encoding="arkit", width=W, height=H), ark / 2.0)
    with pytest.raises(DecodeError, match="0, 1 or 2"):
        decode_confidence(u8.tobytes(), encoding="arkit", width=W, height=H)
    with pytest.raises(InvalidInput):
        decode_confidence(u8.tobytes()[:-1], encoding="u8", width=W, height=H)


def test_rgb_channels_and_order():
    bgr = np.zeros((H, W, 3), np.uint8)
    bgr[..., 0] = 200  # blue in OpenCV order
    rgb = decode_rgb(cv2.imencode(".png", bgr)[1].tobytes(), expect=(W, H))
    assert rgb.shape == (H, W, 3) and rgb[0, 0].tolist() == [0, 0, 200]
    grey = decode_rgb(cv2.imencode(".png", np.full((H, W), 7, np.uint8))[1].tobytes())
    assert grey.shape == (H, W, 3) and (grey == 7).all()
    with pytest.raises(UnsupportedMediaType):
        decode_rgb(b"BM" + b"\0" * 100)


def _bomb_png(width: int, height: int) -> bytes:
    def chunk(t, p):
        return struct.pack(">I", len(p)) + t + p + struct.pack(">I", zlib.crc32(t + p))

    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0))
        + chunk(b"IDAT", zlib.compress(b"\0" * 16))
        + chunk(b"IEND", b"")
    )


def test_pixel_count_checked_from_the_header():
    # 30000 x 30000 would need 900 MB decoded; the check reads only the 33-byte header.
    with pytest.raises(PayloadTooLarge) as exc:
        decode_rgb(_bomb_png(30000, 30000), max_pixels=50_000_000)
    assert exc.value.code == "too_many_pixels"


def test_masks():
    m = np.zeros((H, W), np.uint16)
    m[2:4, 2:4], m[5:7, 8:12] = 1, 300
    got = decode_masks(cv2.imencode(".png", m)[1].tobytes(), expect=(W, H), n_items=300, max_items=64)
    assert np.array_equal(got, m)
    with pytest.raises(InvalidInput, match="item 300") as exc:
        decode_masks(cv2.imencode(".png", m)[1].tobytes(), expect=(W, H), n_items=2)
    assert exc.value.code == "mask_items_mismatch"
    colour = cv2.imencode(".png", np.zeros((H, W, 3), np.uint8))[1].tobytes()
    with pytest.raises(DecodeError, match="single-channel"):
        decode_masks(colour, expect=(W, H), n_items=1)
    many = np.arange(W * H, dtype=np.uint16).reshape(H, W)
    with pytest.raises(InvalidInput) as exc:
        decode_masks(cv2.imencode(".png", many)[1].tobytes(), expect=(W, H), n_items=None, max_items=64)
    assert exc.value.code == "too_many_items"


# The smallest capture the metadata allows (core.metadata.MIN_SIDE_PX).
MW, MH = 64, 64
CAMERA = {"fx": 60.0, "fy": 60.0, "cx": 31.5, "cy": 31.5}


def _meta(**depth):
    return CaptureMetadata.model_validate(
        {
            "device_id": "d",
            "rgb": {"width": MW, "height": MH, "intrinsics": CAMERA},
            "depth": {"width": MW, "height": MH, "encoding": "raw_u16le_mm", **depth},
        }
    )


def test_decode_capture_requires_depth_intrinsics():
    depth_mm = np.random.default_rng(3).integers(200, 1200, size=(MH, MW)).astype(np.uint16)
    rgb = cv2.imencode(".png", np.zeros((MH, MW, 3), np.uint8))[1].tobytes()
    parts = {"rgb": rgb, "depth": depth_mm.astype("<u2").tobytes()}
    with pytest.raises(InvalidInput, match="never guesses") as exc:
        decode_capture(_meta(), parts)
    assert exc.value.code == "missing_depth_intrinsics"
    inputs = decode_capture(_meta(intrinsics=CAMERA), parts)
    assert inputs.depth_intrinsics.fx == 60.0 and inputs.depth_intrinsics.width == MW
    np.testing.assert_allclose(inputs.depth_m, depth_mm / 1000.0, atol=1e-6)
    with pytest.raises(InvalidInput, match="stereo"):
        decode_capture(_meta(intrinsics=CAMERA), {"rgb": rgb, "depth": parts["depth"], "stereo_left": rgb})


def test_depth_png_round_trip(depth_mm):
    png = encode_depth_png16_mm(depth_mm / 1000.0)
    assert np.array_equal(cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED), depth_mm)


def test_a_principal_point_may_lie_outside_a_cropped_window_but_not_far_outside():
    """A window read out of a larger sensor (FOODCAM's region of interest) keeps the frame's
    principal point: accepted within one image size of the window, refused beyond."""
    from core.metadata import IntrinsicsIn

    IntrinsicsIn(fx=500.0, fy=500.0, cx=-300.0, cy=700.0).check_camera(640, 480, "rgb")
    IntrinsicsIn(fx=500.0, fy=500.0, cx=1279.0, cy=-479.0).check_camera(640, 480, "rgb")
    for cx, cy in ((-641.0, 240.0), (320.0, 961.0)):
        with pytest.raises(ValueError, match="principal point"):
            IntrinsicsIn(fx=500.0, fy=500.0, cx=cx, cy=cy).check_camera(640, 480, "rgb")


def test_an_fdc_id_beyond_the_nutrient_tables_column_is_refused():
    from pydantic import ValidationError

    base = {"device_id": "d", "rgb": {"width": MW, "height": MH, "intrinsics": CAMERA}}
    assert CaptureMetadata.model_validate({**base, "items": [{"fdc_id": 2_710_000}]}).items[0].fdc_id == 2_710_000
    with pytest.raises(ValidationError, match="less than or equal"):
        CaptureMetadata.model_validate({**base, "items": [{"fdc_id": 2**63}]})
