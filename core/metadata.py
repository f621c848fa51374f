"""The capture metadata a client sends (API.md, POST /v1/captures `metadata`), as pydantic models.

Shared by the server (which validates it), the pipeline's decode stage and the client
simulator (which builds it). Field names are exact. Limits that an operator may set (how many
items, pixels) are checked by the decode stage against the server's settings; the ceilings here
only bound what is parsed at all.

Values must be physically plausible, each refusal saying what is: text without control
characters, captured_at not in the future beyond clock skew, gravity near 9.8 m/s^2, plates
and bowls of dish size, intrinsics of a real camera (a field of view between FOV_DEG bounds,
near-square pixels, the principal point within one image size of the image: a window cropped
from a larger frame keeps the frame's), images no smaller than MIN_SIDE_PX.
"""

from __future__ import annotations

import math
import unicodedata
from datetime import UTC, datetime, timedelta
from typing import Annotated, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, field_validator, model_validator

# No capture holds more items than this, whatever the server allows (FOODVOL_MAX_ITEMS).
ITEMS_CEILING = 1024
# A phone's clock may run ahead of the server's by this much; a capture later than that was
# not taken yet (a far-future captured_at would sort first in every result list for ever).
CLOCK_SKEW = timedelta(minutes=15)
EARLIEST_CAPTURE = datetime(2000, 1, 1, tzinfo=UTC)
# Standard gravity is 9.81 m/s^2 (9.78..9.83 on Earth's surface); a hand-held phone's gravity
# estimate wobbles by a fraction of that, a vector of another unit (g, or a unit vector) far more.
GRAVITY_MS2 = (7.8, 11.8)
# Saucers to platters, small ramekins to mixing bowls.
DIAMETER_MM = (50.0, 600.0)
# Phone cameras span ~13 mm tele to ~120 degree ultra-wide; depth sensors lie in between.
FOV_DEG = (5.0, 150.0)
MIN_SIDE_PX = {"rgb": 64, "depth": 16, "stereo": 64}


def control_char_at(text: str) -> int | None:
    """The position of the first control character or lone surrogate in text, or None."""
    for k, ch in enumerate(text):
        if unicodedata.category(ch) in ("Cc", "Cs"):
            return k
    return None


def check_text(value: str) -> str:
    """Refuse control characters (NUL, newlines, escapes: they break storage, logs and CSV
    cells) and lone surrogates (not encodable as UTF-8)."""
    k = control_char_at(value)
    if k is not None:
        raise ValueError(
            f"contains the control character U+{ord(value[k]):04X} at position {k}: send printable text only"
        )
    return value


Text = Annotated[str, AfterValidator(check_text)]

DepthEncoding = Literal["png16_mm", "raw_u16le_mm", "raw_depth16", "raw_f32le_m"]
ConfidenceEncoding = Literal["u8", "arkit"]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="ignore")


class IntrinsicsIn(_Strict):
    fx: float
    fy: float
    cx: float
    cy: float

    @field_validator("fx", "fy", "cx", "cy")
    @classmethod
    def _finite(cls, v: float) -> float:
        if not math.isfinite(v):
            raise ValueError("must be a finite number (got NaN or infinity)")
        return v

    @field_validator("fx", "fy")
    @classmethod
    def _positive(cls, v: float) -> float:
        if v <= 0:
            raise ValueError("focal length must be positive, in pixels of this image")
        return v

    def check_camera(self, width: int, height: int, what: str) -> None:
        """ValueError unless these are the intrinsics of a real camera for a width x height image."""
        lo = width / (2.0 * math.tan(math.radians(FOV_DEG[1]) / 2.0))
        hi = width / (2.0 * math.tan(math.radians(FOV_DEG[0]) / 2.0))
        if not lo <= self.fx <= hi:
            raise ValueError(
                f"{what}.intrinsics.fx {self.fx:g} is implausible for an image {width} pixels wide: a field of view "
                f"of {FOV_DEG[0]:g} to {FOV_DEG[1]:g} degrees means fx from {lo:.0f} to {hi:.0f} (pixels of this image)"
            )
        if not 0.5 <= self.fy / self.fx <= 2.0:
            raise ValueError(
                f"{what}.intrinsics fy/fx is {self.fy / self.fx:.3g}: camera pixels are near square (0.5 to 2)"
            )
        # A window read out of a larger sensor (a region of interest) keeps the full frame's
        # principal point, which may lie outside the window: within one image size of it.
        if not (-width <= self.cx <= 2 * width and -height <= self.cy <= 2 * height):
            raise ValueError(
                f"{what}.intrinsics principal point ({self.cx:g}, {self.cy:g}) lies far outside the {width}x{height} "
                "image: cx, cy are pixels of this image (near its centre, or within one image size of it for a "
                "window cropped from a larger frame)"
            )


class RgbMeta(_Strict):
    width: int = Field(ge=MIN_SIDE_PX["rgb"], le=16384)
    height: int = Field(ge=MIN_SIDE_PX["rgb"], le=16384)
    intrinsics: IntrinsicsIn

    @model_validator(mode="after")
    def _camera(self) -> RgbMeta:
        self.intrinsics.check_camera(self.width, self.height, "rgb")
        return self


class DepthMeta(_Strict):
    width: int = Field(ge=MIN_SIDE_PX["depth"], le=4096)
    height: int = Field(ge=MIN_SIDE_PX["depth"], le=4096)
    encoding: DepthEncoding = "png16_mm"
    scale_m: float = Field(default=0.001, gt=0, le=1.0)
    intrinsics: IntrinsicsIn | None = None

    @model_validator(mode="after")
    def _camera(self) -> DepthMeta:
        if self.intrinsics is not None:
            self.intrinsics.check_camera(self.width, self.height, "depth")
        return self


class ConfidenceMeta(_Strict):
    encoding: ConfidenceEncoding = "u8"


class StereoMeta(_Strict):
    """A rectified pair (baseline_mm and the rectified intrinsics), or a raw pair naming its
    rig's registered calibration (calibration_id: the server rectifies it; baseline and
    intrinsics then come from the calibration). width, height: the images sent."""

    baseline_mm: float | None = Field(default=None, gt=0, le=10000)
    intrinsics: IntrinsicsIn | None = None
    width: int = Field(ge=MIN_SIDE_PX["stereo"], le=8192)
    height: int = Field(ge=MIN_SIDE_PX["stereo"], le=8192)
    calibration_id: Text | None = Field(default=None, min_length=1, max_length=128)

    @model_validator(mode="after")
    def _rectified_or_calibrated(self) -> StereoMeta:
        if self.calibration_id is None and (self.baseline_mm is None or self.intrinsics is None):
            raise ValueError(
                'a rectified stereo pair needs "baseline_mm" and "intrinsics"; a raw pair names its rig with '
                '"calibration_id" (POST /v1/stereo/calibrations)'
            )
        if self.intrinsics is not None:
            self.intrinsics.check_camera(self.width, self.height, "stereo")
        return self


class ReferenceMeta(_Strict):
    type: Literal["plate", "bowl", "none"] = "none"
    diameter_mm: float | None = Field(default=None, ge=DIAMETER_MM[0], le=DIAMETER_MM[1])
    bowl_id: Text | None = Field(default=None, max_length=128)

    @model_validator(mode="after")
    def _consistent(self) -> ReferenceMeta:
        if self.type == "bowl" and not self.bowl_id:
            raise ValueError('a "bowl" reference needs "bowl_id": register the bowl with POST /v1/bowls first')
        return self


# FoodData Central ids are a few million; the nutrient table keeps them in a 32-bit column.
MAX_FDC_ID = 2**31 - 1


class ItemMeta(_Strict):
    """One item the participant names: a segmenter class or any words (`label`), a food of the
    nutrient table (`ndb_number`, `fdc_id`), and where it is: a tap (`point`, rgb pixels) or a
    box around it (`box`: x0, y0, x1, y1)."""

    label: Text | None = Field(default=None, max_length=128)
    ndb_number: Text | None = Field(default=None, max_length=16)
    fdc_id: int | None = Field(default=None, ge=0, le=MAX_FDC_ID)
    point: tuple[float, float] | None = None
    box: tuple[float, float, float, float] | None = None

    @model_validator(mode="after")
    def _place(self) -> ItemMeta:
        numbers = list(self.point or ()) + list(self.box or ())
        if not all(math.isfinite(v) for v in numbers):
            raise ValueError("point and box must be finite numbers (rgb pixels)")
        if self.box is not None and not (self.box[0] < self.box[2] and self.box[1] < self.box[3]):
            raise ValueError(f"box {list(self.box)} must be [x0, y0, x1, y1] with x0 < x1 and y0 < y1 (rgb pixels)")
        return self


class BowlObservation(_Strict):
    rim_points: list[tuple[float, float]] = Field(min_length=5, max_length=4096)
    level_points: list[tuple[float, float]] = Field(min_length=5, max_length=4096)


class CaptureMetadata(_Strict):
    capture_id: Text | None = Field(default=None, max_length=128)
    device_id: Text = Field(min_length=1, max_length=128)
    participant_id: Text | None = Field(default=None, max_length=128)
    study_id: Text | None = Field(default=None, max_length=128)
    captured_at: datetime | None = None
    meal_id: Text | None = Field(default=None, max_length=128)
    meal_phase: Literal["before", "after"] | None = None
    rgb: RgbMeta
    depth: DepthMeta | None = None
    confidence: ConfidenceMeta | None = None
    stereo: StereoMeta | None = None
    gravity: tuple[float, float, float] | None = None
    reference: ReferenceMeta = Field(default_factory=ReferenceMeta)
    items: list[ItemMeta] = Field(default_factory=list, max_length=ITEMS_CEILING)
    bowl_observation: BowlObservation | None = None

    @model_validator(mode="after")
    def _items_in_view(self) -> CaptureMetadata:
        w, h = self.rgb.width, self.rgb.height
        for k, item in enumerate(self.items):
            if item.point is not None and not (0 <= item.point[0] < w and 0 <= item.point[1] < h):
                raise ValueError(f"items[{k}].point {list(item.point)} lies outside the {w}x{h} rgb image")
            if item.box is not None and (item.box[0] >= w or item.box[1] >= h or item.box[2] <= 0 or item.box[3] <= 0):
                raise ValueError(f"items[{k}].box {list(item.box)} lies outside the {w}x{h} rgb image")
        return self

    @field_validator("gravity")
    @classmethod
    def _gravity_finite(cls, v):
        if v is not None and not all(math.isfinite(x) for x in v):
            raise ValueError("gravity must be three finite numbers in m/s^2")
        if v is not None and not GRAVITY_MS2[0] <= math.hypot(*v) <= GRAVITY_MS2[1]:
            raise ValueError(
                f"gravity {list(v)} has a norm of {math.hypot(*v):.3g} m/s^2; on Earth it is 9.81, so send the "
                f"phone's gravity vector in m/s^2 (a norm of {GRAVITY_MS2[0]:g} to {GRAVITY_MS2[1]:g}), not in g or "
                "as a unit vector"
            )
        return v

    @field_validator("captured_at")
    @classmethod
    def _captured_when(cls, v: datetime | None) -> datetime | None:
        if v is None:
            return v
        at = v.replace(tzinfo=UTC) if v.tzinfo is None else v
        latest = datetime.now(UTC) + CLOCK_SKEW
        if at > latest:
            raise ValueError(
                f"captured_at {v.isoformat()} is in the future (the server's clock reads "
                f"{datetime.now(UTC).isoformat(timespec='seconds')}, allowing {CLOCK_SKEW.seconds // 60} minutes of "
                "clock skew): send the time the photo was taken, with its UTC offset"
            )
        if at < EARLIEST_CAPTURE:
            raise ValueError(f"captured_at {v.isoformat()} is before {EARLIEST_CAPTURE.year}: send the real time")
        return v
