"""The capture metadata a client sends (API.md, POST /v1/captures `metadata`), as pydantic models.

Shared by the server (which validates it), the pipeline's decode stage and the client
simulator (which builds it). Field names are exact. Limits that an operator may set (how many
items, pixels) are checked by the decode stage against the server's settings; the ceilings here
only bound what is parsed at all.
"""

from __future__ import annotations

import math
from datetime import datetime
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

# No capture holds more items than this, whatever the server allows (FOODVOL_MAX_ITEMS).
ITEMS_CEILING = 1024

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


class RgbMeta(_Strict):
    width: int = Field(gt=0, le=16384)
    height: int = Field(gt=0, le=16384)
    intrinsics: IntrinsicsIn


class DepthMeta(_Strict):
    width: int = Field(gt=0, le=4096)
    height: int = Field(gt=0, le=4096)
    encoding: DepthEncoding = "png16_mm"
    scale_m: float = Field(default=0.001, gt=0, le=1.0)
    intrinsics: IntrinsicsIn | None = None


class ConfidenceMeta(_Strict):
    encoding: ConfidenceEncoding = "u8"


class StereoMeta(_Strict):
    """A rectified pair (baseline_mm and the rectified intrinsics), or a raw pair naming its
    rig's registered calibration (calibration_id: the server rectifies it; baseline and
    intrinsics then come from the calibration). width, height: the images sent."""

    baseline_mm: float | None = Field(default=None, gt=0, le=10000)
    intrinsics: IntrinsicsIn | None = None
    width: int = Field(gt=0, le=8192)
    height: int = Field(gt=0, le=8192)
    calibration_id: str | None = Field(default=None, min_length=1, max_length=128)

    @model_validator(mode="after")
    def _rectified_or_calibrated(self) -> StereoMeta:
        if self.calibration_id is None and (self.baseline_mm is None or self.intrinsics is None):
            raise ValueError(
                'a rectified stereo pair needs "baseline_mm" and "intrinsics"; a raw pair names its rig with '
                '"calibration_id" (POST /v1/stereo/calibrations)'
            )
        return self


class ReferenceMeta(_Strict):
    type: Literal["plate", "bowl", "none"] = "none"
    diameter_mm: float | None = Field(default=None, gt=0, le=2000)
    bowl_id: str | None = Field(default=None, max_length=128)

    @model_validator(mode="after")
    def _consistent(self) -> ReferenceMeta:
        if self.type == "bowl" and not self.bowl_id:
            raise ValueError('a "bowl" reference needs "bowl_id": register the bowl with POST /v1/bowls first')
        return self


class ItemMeta(_Strict):
    """One item the participant names: a segmenter class or any words (`label`), a food of the
    nutrient table (`ndb_number`, `fdc_id`), and where it is: a tap (`point`, rgb pixels) or a
    box around it (`box`: x0, y0, x1, y1)."""

    label: str | None = Field(default=None, max_length=128)
    ndb_number: str | None = Field(default=None, max_length=16)
    fdc_id: int | None = Field(default=None, ge=0)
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
    capture_id: str | None = Field(default=None, max_length=128)
    device_id: str = Field(min_length=1, max_length=128)
    participant_id: str | None = Field(default=None, max_length=128)
    study_id: str | None = Field(default=None, max_length=128)
    captured_at: datetime | None = None
    meal_id: str | None = Field(default=None, max_length=128)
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
        return v
