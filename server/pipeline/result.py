"""What the pipeline returns: the measured items, their totals and the capture's artefacts.

`ItemResult` is the one definition of a result item. The HTTP schema (server.schemas.ItemOut),
the stored rows, `/v1/results` and every export take their fields, types, units and
descriptions from it (`ITEM_FIELDS`), so a field added here appears everywhere at once.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import datetime

import numpy as np

PIPELINE_VERSION = "foodvol-pipeline/0.2.0"

# What run_pipeline hands each image artefact to ("item_labels", "reference_labels",
# "depth_used") as soon as it is final, as the output's Artefacts will hold it: the caller can
# store the pictures while the items are still being measured.
ArtefactSink = Callable[[str, np.ndarray], None]


def _f(description: str, unit: str | None = None, *, export: bool = True, default=None):
    """A result field: its description and unit travel with it into the schema and exports;
    export=False keeps structured fields (lists) out of the flat tables."""
    meta = {"description": description, "unit": unit, "export": export}
    if isinstance(default, (list, tuple)):
        return field(default=(), metadata=meta)
    return field(default=default, metadata=meta)


@dataclass(frozen=True)
class ItemResult:
    """One measured food item (API.md's result item)."""

    item_id: str | None = _f("id of the item, unique within the server; assigned when the result is stored")
    mask_index: int | None = _f("k of the supplied mask, or of the item in masks.png (1-based)")
    label: str | None = _f("segmenter class name, or the client's label")
    score: float | None = _f("segmenter confidence in 0..1; null for supplied masks")
    ndb_number: str | None = _f("USDA SR28 NDB number of the food")
    fdc_id: int | None = _f("FoodData Central id of the food")
    food_description: str | None = _f("the nutrient table's description of the food")
    volume_ml: float | None = _f("measured volume", "mL")
    volume_ml_sd: float | None = _f("standard uncertainty of volume_ml", "mL")
    volume_kind: str | None = _f(
        "what the volume is: envelope (a heap, air included), solid (the item's own) or liquid"
    )
    density_g_per_ml: float | None = _f("density used for volume -> mass", "g/mL")
    density_source: str | None = _f("where the density came from")
    mass_g: float | None = _f("estimated mass", "g")
    mass_g_sd: float | None = _f("standard uncertainty of mass_g", "g")
    energy_kcal: float | None = _f("energy", "kcal")
    energy_kcal_sd: float | None = _f("standard uncertainty of energy_kcal", "kcal")
    protein_g: float | None = _f("protein", "g")
    fat_g: float | None = _f("total fat", "g")
    carbohydrate_g: float | None = _f("carbohydrate by difference", "g")
    method: str | None = _f("how the volume was measured (height_integral, a shape prior, none)")
    footprint_cm2: float | None = _f("the item's area on the plane it stands on", "cm^2")
    max_height_mm: float | None = _f("the item's greatest height above the plate", "mm")
    plane_x_mm: float | None = _f(
        "x of the item's footprint centroid on the support plane, in this capture's plane frame (origin the foot of "
        "the camera, x the camera's x axis projected on the plane): compares with another capture's only after the "
        "rotation and shift between them (the meal matching finds it)",
        "mm",
    )
    plane_y_mm: float | None = _f("y of the footprint centroid in the same frame (y = plane normal x x)", "mm")
    # Provenance: the pipeline's items are estimates; server/corrections.py sets these fields
    # on the current result when corrections apply (the estimate itself stays in the result).
    is_food: bool = _f("false when a correction marked the item as not food: it then counts in no total", default=True)
    value_source: str = _f(
        "estimated (the pipeline's figures), corrected (a correction changed a value) or added (an item a "
        "correction added)",
        default="estimated",
    )
    food_source: str = _f(
        "where the food (ndb_number, fdc_id, food_description) came from: estimated | corrected", default="estimated"
    )
    volume_source: str = _f("where volume_ml came from: estimated | corrected", default="estimated")
    mass_source: str = _f(
        "where mass_g came from: estimated | derived (from a corrected volume or food) | corrected (weighed); "
        "energy and nutrients follow the mass and the food",
        default="estimated",
    )
    corrected_by: str | None = _f("role:token_id of the token that made the item's latest correction")
    corrected_at: datetime | None = _f("when the item's latest correction was made (UTC)")
    estimated_ndb_number: str | None = _f("the pipeline's ndb_number, when a correction changed the item")
    estimated_fdc_id: int | None = _f("the pipeline's fdc_id, when a correction changed the item")
    estimated_volume_ml: float | None = _f("the pipeline's volume_ml, when a correction changed the item", "mL")
    estimated_mass_g: float | None = _f("the pipeline's mass_g, when a correction changed the item", "g")
    estimated_energy_kcal: float | None = _f("the pipeline's energy_kcal, when a correction changed the item", "kcal")
    box: tuple[float, ...] = _f("x0, y0, x1, y1 in rgb pixels (pixel edges)", "px", export=False, default=())
    warnings: tuple[str, ...] = _f("what limits this item's figures, and how to recapture", export=False, default=())

    def to_dict(self) -> dict:
        out = dataclasses.asdict(self)
        if self.corrected_at is not None:
            out["corrected_at"] = self.corrected_at.isoformat()
        out["box"] = list(self.box)
        out["warnings"] = list(self.warnings)
        return out


ITEM_FIELDS: tuple[dataclasses.Field, ...] = dataclasses.fields(ItemResult)
ITEM_TYPES: dict[str, typing.Any] = typing.get_type_hints(ItemResult)
# The fields of a flat row (CSV, Parquet): every scalar field, in definition order.
ITEM_COLUMNS: tuple[str, ...] = tuple(f.name for f in ITEM_FIELDS if f.metadata["export"])

TOTAL_NAMES = ("volume_ml", "mass_g", "energy_kcal", "protein_g", "fat_g", "carbohydrate_g")


@dataclass(frozen=True)
class Quality:
    """How far the capture's depth can be trusted. For stereo captures also the share of pixels
    the matcher found (before any hole filling), its measured sub-pixel disparity error and the
    depth resolution it gives at the plate, dz = z^2 dd / (f b) (FOODCAM's eq. 1)."""

    valid_depth_fraction: float | None
    stability: float | None
    warnings: tuple[str, ...] = ()
    matched_disparity_fraction: float | None = None
    disparity_sd_px: float | None = None
    depth_resolution_mm: float | None = None


@dataclass(frozen=True)
class Artefacts:
    """Pictures of how the result was reached, stored with the result version.

    item_labels : (H, W) uint16 at rgb resolution, 0 = none, k = the item with mask_index k
    reference_labels : (H, W) uint16 at rgb resolution, 0 = none, k = the k-th plate or bowl found
    depth_used_m : (h, w) float32 metres, the depth the volumes were computed from (0 = none)
    overlay_levels : a bowl's volume levels as the overlay draws them: (volume_ml, (n, 2) rgb
        pixels) each. The overlay itself (overlay.draw_overlay, server/overlays.py) is drawn
        from these artefacts when it is first asked for, not by every run.
    """

    item_labels: np.ndarray | None = None
    reference_labels: np.ndarray | None = None
    depth_used_m: np.ndarray | None = None
    overlay_levels: tuple[tuple[float, np.ndarray], ...] = ()


@dataclass(frozen=True)
class PipelineOutput:
    items: tuple[ItemResult, ...]
    reference: dict
    quality: Quality
    # Relative sd of the depth scale, shared by every item's volume: it does not average out
    # in the totals (the rest of each item's sd is independent of the others').
    scale_relative_sd: float = 0.0
    bowl: dict | None = None
    pipeline_version: str = PIPELINE_VERSION
    model_version: str | None = None
    nutrient_db_version: str | None = None
    artefacts: Artefacts = field(default_factory=Artefacts)
    timings_ms: dict[str, float] = field(default_factory=dict)

    def totals(self) -> dict:
        return totals_of([i.to_dict() for i in self.items], self.scale_relative_sd)

    def result_body(self) -> dict:
        """The `result` object of API.md (items without item_id)."""
        body = {
            "items": [i.to_dict() for i in self.items],
            "totals": self.totals(),
            "reference": self.reference,
            "quality": {k: v for k, v in dataclasses.asdict(self.quality).items() if v is not None}
            | {"warnings": list(self.quality.warnings)},
            "pipeline_version": self.pipeline_version,
            "model_version": self.model_version,
            "nutrient_db_version": self.nutrient_db_version,
            "scale_relative_sd": self.scale_relative_sd,
        }
        if self.bowl is not None:
            body["bowl"] = self.bowl
        return body


def totals_of(items: list[dict], scale_relative_sd: float = 0.0) -> dict:
    """Sums over result items, with sds: an item's sd has a part shared by every item (the depth
    scale, 3 x its relative sd on volume) that adds linearly, and a part of its own that adds in
    quadrature. Items without a value count as nothing."""
    out: dict[str, float] = {}
    for name in TOTAL_NAMES:
        out[name] = float(sum(i[name] for i in items if i.get(name) is not None))
    for name in ("volume_ml", "mass_g", "energy_kcal"):
        own_var, shared = 0.0, 0.0
        for i in items:
            value, sd = i.get(name), i.get(f"{name}_sd")
            if value is None or sd is None:
                continue
            common = 3.0 * scale_relative_sd * value
            own_var += max(sd * sd - common * common, 0.0)
            shared += common
        out[f"{name}_sd"] = math.sqrt(own_var + shared * shared)
    return out
