"""Request and response schemas of meals, intake and corrections (API.md "Additions planned").

A meal item's fields come from server.meals.MealItem, as a result item's come from ItemResult.
"""

from __future__ import annotations

import datetime as dt
import typing
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, create_model, model_validator

from core.metadata import MAX_FDC_ID
from server.meals import MEAL_ITEM_FIELDS, MEAL_ITEM_TYPES
from server.schemas import CaptureOut


def _fields_of(dc_fields, hints) -> dict:
    out: dict = {}
    for f in dc_fields:
        kind = hints[f.name]
        unit = f.metadata["unit"]
        description = f.metadata["description"] + (f" [{unit}]" if unit else "")
        if typing.get_origin(kind) is tuple:
            (inner, *_) = typing.get_args(kind)
            out[f.name] = (list[inner], Field(default_factory=list, description=description))
        else:
            out[f.name] = (kind, Field(default=f.default, description=description))
    return out


MealItemOut = create_model(
    "MealItemOut",
    __doc__="One served item of a meal and how much was eaten.",
    **_fields_of(MEAL_ITEM_FIELDS, MEAL_ITEM_TYPES),
)


class MealTotalsOut(BaseModel):
    """Sums over the meal's items; the sds add each capture's shared depth-scale error linearly."""

    served_ml: float | None = None
    left_ml: float | None = None
    consumed_ml: float | None = None
    consumed_ml_sd: float | None = None
    served_g: float | None = None
    consumed_g: float | None = None
    consumed_g_sd: float | None = None
    energy_kcal: float | None = None
    energy_kcal_sd: float | None = None
    protein_g: float | None = None
    fat_g: float | None = None
    carbohydrate_g: float | None = None


class RegistrationOut(BaseModel):
    """How an after capture's items were laid onto the before capture's."""

    capture: str
    method: Literal["plane", "image", "food_only"] = Field(
        description="plane: footprint centroids on the support plane (mm); image: box centres (pixels, with scale); "
        "food_only: no positions, matched by food"
    )
    rotation_deg: float | None = Field(description="turn of the plate between the photos (null when one pair)")
    shift: list[float] = Field(description="shift of the items, in the method's unit")
    scale: float
    rms: float | None = Field(description="RMS distance of the matched items after registration")
    matched: int


class MealOut(BaseModel):
    meal_id: str | None
    study_id: str | None = None
    participant_id: str | None = None
    served_at: dt.datetime = Field(description="when the before photo was taken")
    date: dt.date = Field(description="the day of served_at in time_zone")
    time_zone: str
    before: str = Field(description="the before capture's id")
    after: list[str] = Field(description="the after captures' ids")
    items: list[MealItemOut]
    totals: MealTotalsOut
    registration: list[RegistrationOut] = Field(default_factory=list)
    warnings: list[str] = Field(default_factory=list)


class IntakeDayOut(BaseModel):
    date: dt.date | None = None
    meals: int
    consumed_ml: float | None = None
    consumed_ml_sd: float | None = None
    consumed_g: float | None = None
    consumed_g_sd: float | None = None
    energy_kcal: float | None = None
    energy_kcal_sd: float | None = None
    protein_g: float | None = None
    fat_g: float | None = None
    carbohydrate_g: float | None = None


class ExcludedMealOut(BaseModel):
    meal_id: str | None
    before: str
    code: str
    message: str


class IntakeOut(BaseModel):
    participant_id: str | None
    study_id: str | None = None
    since: dt.datetime | None = None
    until: dt.datetime | None = None
    time_zone: str
    days: list[IntakeDayOut] = Field(description="per calendar day with a meal, oldest first")
    totals: IntakeDayOut = Field(description="over the whole period (date null)")
    meals: list[MealOut]
    excluded: list[ExcludedMealOut] = Field(description="meals left out of every total, and why")


class CorrectionIn(BaseModel):
    """One correction of the current result of a capture.

    kind food: item_id and ndb_number or fdc_id (any food of the nutrient table)
    kind volume: item_id, volume_ml (volume_ml_sd, volume_kind optional)
    kind mass: item_id, mass_g (a weighed value; mass_g_sd optional)
    kind not_food: item_id
    kind add_item: ndb_number or fdc_id, and volume_ml or mass_g (or both); label, box optional
    kind revert: item_id: back to the pipeline's estimate (an added item is withdrawn)
    reason: always: why (it is kept in the audit trail)
    """

    model_config = ConfigDict(extra="forbid")

    kind: Literal["food", "volume", "mass", "not_food", "add_item", "revert"]
    item_id: str | None = Field(default=None, max_length=64)
    ndb_number: str | None = Field(default=None, max_length=16)
    fdc_id: int | None = Field(default=None, gt=0, le=MAX_FDC_ID)
    volume_ml: float | None = Field(default=None, ge=0, le=20000)
    volume_ml_sd: float | None = Field(default=None, ge=0, le=20000)
    volume_kind: Literal["envelope", "solid", "liquid"] | None = None
    mass_g: float | None = Field(default=None, ge=0, le=20000)
    mass_g_sd: float | None = Field(default=None, ge=0, le=20000)
    label: str | None = Field(default=None, max_length=128)
    box: list[float] | None = Field(default=None, min_length=4, max_length=4)
    reason: str = Field(min_length=1, max_length=2000, description="why the correction is made")

    @model_validator(mode="after")
    def _fits_kind(self) -> CorrectionIn:
        k = self.kind
        if k != "add_item" and not self.item_id:
            raise ValueError(f'a correction of kind "{k}" needs "item_id": the item of GET /v1/captures/{{id}}')
        if k == "add_item" and self.item_id:
            raise ValueError('kind "add_item" adds a new item: leave out "item_id"')
        if k in ("food", "add_item") and self.ndb_number is None and self.fdc_id is None:
            raise ValueError(f'kind "{k}" needs the food: "ndb_number" or "fdc_id" (see GET /v1/foods?q=...)')
        if k == "volume" and self.volume_ml is None:
            raise ValueError('kind "volume" needs "volume_ml"')
        if k == "mass" and self.mass_g is None:
            raise ValueError('kind "mass" needs "mass_g" (a weighed value)')
        if k == "add_item" and self.volume_ml is None and self.mass_g is None:
            raise ValueError('kind "add_item" needs "volume_ml" or "mass_g" (or both)')
        allowed = {
            "food": {"ndb_number", "fdc_id"},
            "volume": {"volume_ml", "volume_ml_sd", "volume_kind"},
            "mass": {"mass_g", "mass_g_sd"},
            "not_food": set(),
            "revert": set(),
            "add_item": {
                "ndb_number",
                "fdc_id",
                "volume_ml",
                "volume_ml_sd",
                "volume_kind",
                "mass_g",
                "mass_g_sd",
                "label",
                "box",
            },
        }[k]
        extra = sorted(n for n in self.model_fields_set - {"kind", "item_id", "reason"} if n not in allowed)
        if extra:
            raise ValueError(f'kind "{k}" takes no {", ".join(extra)}: send those with a correction of their own kind')
        return self


class CorrectionLinkOut(BaseModel):
    applies: bool
    item_id: str | None = None
    note: str | None = None


class CorrectionEventOut(BaseModel):
    """One event of the audit trail."""

    event_id: str
    sequence: int = Field(description="1, 2, ... per capture: the order corrections apply in")
    kind: str
    item_id: str | None = Field(
        description="the item corrected, in result version result_version (add_item: the new item)"
    )
    result_version: int = Field(description="the result version the correction was made on")
    changes: dict = Field(description="what it sets (food: ndb_number, fdc_id, description of the food used)")
    before: dict | None = Field(description="the item's values before it (null for add_item)")
    reason: str
    token_id: str = Field(description="the token that made it")
    role: str = Field(description="that token's role")
    created_at: dt.datetime
    current: CorrectionLinkOut | None = Field(
        default=None, description="whether it applies to the capture's current result, to which item, or why not"
    )


class CorrectionOut(BaseModel):
    event: CorrectionEventOut
    capture: CaptureOut


class HistoryOut(BaseModel):
    capture: str
    events: list[CorrectionEventOut]
