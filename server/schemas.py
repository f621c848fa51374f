"""Response schemas of the HTTP contract (../shared/API.md). Field names are exact.

The request's capture metadata lives in core.metadata (the client simulator builds it too); a
result item's fields come from the pipeline's one definition, server.pipeline.result.ItemResult.
"""

from __future__ import annotations

import typing
from datetime import datetime
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, create_model, model_serializer, model_validator

from core.metadata import ConfidenceMeta, DepthMeta, RgbMeta
from server.pipeline.result import ITEM_FIELDS, ITEM_TYPES

CaptureStatus = Literal["queued", "processing", "done", "failed"]


class ErrorDetail(BaseModel):
    code: str
    message: str


class ErrorBody(BaseModel):
    """Every error: {"error": {"code", "message"}}."""

    error: ErrorDetail


def _item_schema_fields() -> dict:
    """ItemOut's fields from the pipeline's ItemResult: names, types, defaults, descriptions."""
    fields: dict = {}
    for f in ITEM_FIELDS:
        kind = ITEM_TYPES[f.name]
        unit = f.metadata["unit"]
        description = f.metadata["description"] + (f" [{unit}]" if unit else "")
        if typing.get_origin(kind) is tuple:
            (inner, *_) = typing.get_args(kind)
            fields[f.name] = (list[inner], Field(default_factory=list, description=description))
        elif f.name == "item_id":
            fields[f.name] = (str, Field(description=description))
        else:
            fields[f.name] = (kind, Field(default=f.default, description=description))
    return fields


ItemOut = create_model("ItemOut", __doc__="One measured food item.", **_item_schema_fields())


class TotalsOut(BaseModel):
    """Sums over the capture's items. The sds add the items' own parts in quadrature and the
    depth scale's part, shared by every item, linearly."""

    volume_ml: float
    mass_g: float
    energy_kcal: float
    protein_g: float
    fat_g: float
    carbohydrate_g: float
    volume_ml_sd: float | None = None
    mass_g_sd: float | None = None
    energy_kcal_sd: float | None = None


class QualityOut(BaseModel):
    valid_depth_fraction: float | None = None
    stability: float | None = None
    warnings: list[str] = Field(default_factory=list)
    matched_disparity_fraction: float | None = Field(
        default=None, description="stereo: share of pixels the matcher found, before hole filling"
    )
    disparity_sd_px: float | None = Field(default=None, description="stereo: the matcher's sub-pixel error [px]")
    depth_resolution_mm: float | None = Field(
        default=None, description="stereo: depth resolution at the plate, z^2 dd / (f b) [mm]"
    )


class BowlFillOut(BaseModel):
    """The food in a registered bowl (bowl captures only)."""

    bowl_id: str
    fullness: float | None = Field(default=None, description="fill volume / the bowl's capacity")
    fill_volume_ml: float | None = None
    fill_volume_ml_sd: float | None = None
    level_mm: float | None = Field(default=None, description="the food's level above the bowl's bottom")
    method: str | None = Field(default=None, description="depth, clicked (rim and level points) or area_ratio")
    kind: str | None = Field(default=None, description="liquid (a flat level) or solid (may heap)")


class EstimateOut(BaseModel):
    """A result's items and totals as the pipeline estimated them."""

    items: list[ItemOut]
    totals: TotalsOut


class CorrectionLinkOut(BaseModel):
    event_id: str
    kind: str
    applies: bool = Field(description="false when the corrected item is not in this result version")
    item_id: str | None = Field(default=None, description="the item of this result version it applies to")
    note: str | None = Field(default=None, description="why it does not apply, and what to do")


class ResultOut(BaseModel):
    items: list[ItemOut]
    totals: TotalsOut
    reference: dict
    bowl: BowlFillOut | None = Field(default=None, description="present for bowl captures only")
    quality: QualityOut
    pipeline_version: str
    model_version: str | None = None
    nutrient_db_version: str | None = None
    result_version: int = Field(description="1 for the first processing run, +1 per reprocess")
    created_at: datetime
    timings_ms: dict[str, float] = Field(default_factory=dict, description="wall time per pipeline stage")
    scale_relative_sd: float | None = Field(
        default=None, description="relative sd of the depth scale, shared by every item's volume of this capture"
    )
    estimated: EstimateOut | None = Field(
        default=None,
        description="the pipeline's own items and totals, before corrections (present while corrections apply)",
    )
    corrections: list[CorrectionLinkOut] = Field(
        default_factory=list,
        description="each correction event of the capture and whether it applies to this result version",
    )

    @model_serializer(mode="wrap")
    def _bowl_only_for_bowl_captures(self, handler):
        data = handler(self)
        if isinstance(data, dict) and data.get("bowl") is None:
            data.pop("bowl", None)
        return data


class CaptureOut(BaseModel):
    id: str
    capture_id: str
    status: CaptureStatus
    device_id: str
    participant_id: str | None = None
    study_id: str | None = None
    captured_at: datetime | None = None
    received_at: datetime
    meal_id: str | None = None
    meal_phase: str | None = None
    error: ErrorDetail | None = None
    result: ResultOut | None = None


class ResultVersionOut(BaseModel):
    result_version: int
    status: Literal["done", "failed"]
    created_at: datetime
    pipeline_version: str
    model_version: str | None = None
    nutrient_db_version: str | None = None
    error: ErrorDetail | None = None
    result: ResultOut | None = None


# The columns of a results row around its item's: which capture, and which result version.
ROW_CAPTURE_FIELDS: dict = {
    "capture": (str, Field(description="the server's capture id (GET /v1/captures/{id})")),
    "capture_id": (str, Field(description="the client's capture id")),
    "device_id": (str, Field(description="the device that made the capture")),
    "participant_id": (str | None, Field(default=None, description="the participant, as the capture's metadata says")),
    "study_id": (str | None, Field(default=None, description="the study the capture belongs to")),
    "captured_at": (datetime | None, Field(default=None, description="when the photo was taken (UTC)")),
    "meal_id": (str | None, Field(default=None, description="the meal the capture belongs to (GET /v1/meals/{id})")),
    "meal_phase": (str | None, Field(default=None, description="before (what was served) or after (what was left)")),
}
ROW_RESULT_FIELDS: dict = {
    "result_version": (int, Field(description="1 for the first processing run, +1 per reprocess")),
    "pipeline_version": (str, Field(description="the pipeline that measured the item")),
    "model_version": (str | None, Field(default=None, description="the segmenter model, null for supplied masks")),
    "nutrient_db_version": (str | None, Field(default=None, description="the nutrient table release used")),
}
ResultRowOut = create_model(
    "ResultRowOut",
    __base__=ItemOut,
    __doc__="One item of a done capture, with the capture it belongs to (GET /v1/results).",
    **ROW_CAPTURE_FIELDS,
    **ROW_RESULT_FIELDS,
)


class ResultsPage(BaseModel):
    items: list[ResultRowOut]
    next_page_token: str | None = None


class ModelHealth(BaseModel):
    loaded: bool
    path: str
    model_version: str | None = None
    error: str | None = None


class HealthOut(BaseModel):
    status: Literal["ok", "degraded"]
    database: Literal["ok"]
    model: ModelHealth
    nutrient_db_version: str | None = None
    pipeline_version: str


# ---------------------------------------------------------------------------------------
# Bowls: POST /v1/bowls, GET /v1/bowls/{id}. The landmark methods (ruler, ruler_paper) send
# BowlRequest as the JSON body; the image methods (ruler_image, depth) send it as the
# `metadata` part of a multipart body, with the images as the parts `image` (ruler_image) or
# `rgb`, `depth` and optionally `confidence` (depth, encoded as for captures).

BowlMethod = Literal["ruler", "ruler_paper", "ruler_image", "depth"]


class _Finite(BaseModel):
    """NaN and infinity are refused wherever a number is expected."""

    model_config = ConfigDict(extra="ignore", allow_inf_nan=False)


class BowlCameraIn(_Finite):
    width: int = Field(gt=0, le=16384)
    height: int = Field(gt=0, le=16384)
    fx: float = Field(gt=0, description="focal length, pixels of this photo")
    fy: float = Field(gt=0)
    cx: float
    cy: float


class RulerSpecIn(_Finite):
    width_mm: float = Field(gt=0, le=200, description="the paper ruler's width")
    marker_spacing_mm: float | None = Field(
        default=None, gt=0, le=500, description="distance between markers along the ruler (ruler_image)"
    )


class LandmarkIn(_Finite):
    s_mm: float = Field(description="position along the tape, increasing with image x")
    top: tuple[float, float] = Field(description="pixel where the marker meets the ruler's upper edge")
    bottom: tuple[float, float] = Field(description="pixel where the marker meets the ruler's lower edge")


class FlatBottomIn(_Finite):
    s_min_mm: float
    s_max_mm: float


class BowlRequest(_Finite):
    name: str = Field(min_length=1, max_length=256)
    method: BowlMethod = "ruler"
    study_id: str | None = Field(
        default=None, max_length=128, description="admin tokens only; a researcher's bowl joins its own study"
    )
    camera: BowlCameraIn | None = Field(default=None, description="ruler, ruler_paper, ruler_image")
    ruler: RulerSpecIn | None = Field(default=None, description="ruler, ruler_paper, ruler_image")
    landmarks: list[LandmarkIn] | None = Field(default=None, max_length=2000, description="ruler, ruler_paper")
    flat_bottom: FlatBottomIn | None = None
    rgb: RgbMeta | None = Field(default=None, description="depth: the empty bowl's colour image")
    depth: DepthMeta | None = Field(default=None, description="depth: its depth map (intrinsics required)")
    confidence: ConfidenceMeta | None = None
    gravity: tuple[float, float, float] | None = Field(default=None, description="depth: camera frame, m/s^2")

    @model_validator(mode="after")
    def _fields_for_method(self) -> BowlRequest:
        need = {
            "ruler": ("camera", "ruler", "landmarks"),
            "ruler_paper": ("camera", "ruler", "landmarks"),
            "ruler_image": ("camera", "ruler"),
            "depth": ("rgb", "depth"),
        }[self.method]
        missing = [k for k in need if getattr(self, k) is None]
        if missing:
            raise ValueError(f"method {self.method!r} needs {', '.join(missing)} (see API.md, Bowls)")
        if self.method == "ruler_image" and self.ruler.marker_spacing_mm is None:
            raise ValueError("method 'ruler_image' needs ruler.marker_spacing_mm, the distance between markers")
        if self.method == "depth" and self.depth.intrinsics is None:
            raise ValueError("method 'depth' needs depth.intrinsics (depth pixels), as captures do")
        return self


class BowlProfilePointOut(BaseModel):
    radius_mm: float
    height_mm: float


class BowlLevelOut(BaseModel):
    height_mm: float
    volume_ml: float


class StereoIntrinsicsOut(BaseModel):
    fx: float
    fy: float
    cx: float
    cy: float


class StereoCalibrationOut(BaseModel):
    id: str
    name: str | None = None
    study_id: str | None = None
    created_at: datetime
    image_size: list[int] = Field(description="[width, height] of the raw images the calibration is for [px]")
    baseline_mm: float = Field(description="baseline of the rectified pair [mm]")
    rectified_intrinsics: StereoIntrinsicsOut = Field(description="the left rectified camera's [px]")
    rms_reprojection_px: float | None = Field(default=None, description="the stereo calibration's RMS error [px]")
    pairs_used: int | None = None
    calibration: dict = Field(description="the calibration file as stored (format foodvol-stereo-calibration)")


class BowlOut(BaseModel):
    id: str
    name: str
    method: BowlMethod
    study_id: str | None = None
    created_at: datetime
    diameter_mm: float
    depth_mm: float
    capacity_ml: float
    capacity_ml_sd: float | None = Field(default=None, description="1-sd uncertainty (method ruler)")
    profile: list[BowlProfilePointOut] = Field(description="interior cross-section, bottom centre to rim")
    levels: list[BowlLevelOut] = Field(description="fill height -> volume")
    fit: dict = Field(default_factory=dict, description="method diagnostics (residuals, camera pose found)")
    warnings: list[str] = Field(default_factory=list)
