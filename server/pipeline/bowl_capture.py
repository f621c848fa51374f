"""Bowl stage: the food in a registered bowl, from how full the bowl is.

A capture that references a bowl (`reference: {"type": "bowl", "bowl_id"}`) is measured against
the bowl's template, not the plate's plane: the bowl hides its own interior under the food, so
the food's volume is the template's below the food's surface (bowl_fill.py: from depth, from
clicked rim and level points, or from the food area ratio). Liquids (soup, tea) take a flat
level; heaped solids add the dome the depth sees. The bowl's food is one item: the participant's
(or the segmenter's) item in the bowl gets the fill; other items of the capture are not measured.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.food_classes import FOOD_FORMS
from server.pipeline.bowl_fill import FillInputs, FillResult, measure_fill
from server.pipeline.bowl_rim import visible_circle_points, visible_curve_points
from server.pipeline.inputs import CaptureInputs
from server.pipeline.items import FoundItems
from server.pipeline.uncertainty import ItemVolume


@dataclass(frozen=True)
class BowlParams:
    """level_step_ml : the overlay draws the template's volume levels this far apart."""

    level_step_ml: float = 50.0


@dataclass(frozen=True)
class BowlOutcome:
    """volumes : one per found item, in order; bowl : API.md's result.bowl; levels : (n, 2) rgb
    pixels of each drawn volume level with its mL, for the overlay."""

    volumes: list[ItemVolume]
    bowl: dict
    fill: FillResult
    levels: tuple[tuple[float, np.ndarray], ...]


def _kind(label: str | None) -> str | None:
    form = FOOD_FORMS.get(label or "")
    return "liquid" if form == "liquid" else "solid" if form is not None else None


def bowl_volumes(inputs: CaptureInputs, found: FoundItems, params: BowlParams = BowlParams()) -> BowlOutcome:
    """The bowl stage. Raises InvalidInput (a capture that cannot be measured against a bowl:
    no depth and no clicked points) or DegenerateGeometry (the bowl is not found)."""
    ref = inputs.reference
    template = ref.bowl_template
    # The bowl's food: the largest item found (a named item not found still takes the fill:
    # the fill needs no mask with depth or clicks).
    sizes = [int(item.mask.sum()) for item in found.items]
    target = int(np.argmax(sizes)) if sizes else None
    item = found.items[target] if target is not None else None
    food_mask = item.mask if item is not None and item.mask.any() else None
    obs = inputs.bowl_observation
    fill = measure_fill(
        FillInputs(
            template,
            inputs.rgb_intrinsics,
            rgb=inputs.rgb,
            depth_m=inputs.depth_m,
            depth_intrinsics=inputs.depth_intrinsics,
            confidence=inputs.confidence,
            gravity=inputs.gravity,
            food_mask=food_mask,
            rim_points=obs[0] if obs is not None else None,
            level_points=obs[1] if obs is not None else None,
            kind=_kind(item.label if item is not None else None),
            capacity_ml_sd=ref.bowl_capacity_sd_ml,
        )
    )
    volumes = []
    for k in range(len(found.items)):
        if k == target:
            volumes.append(
                ItemVolume(
                    volume_ml=fill.fill_volume_ml,
                    volume_ml_sd=fill.fill_volume_ml_sd,
                    method=f"bowl_fill_{fill.method}",
                    volume_kind="liquid" if fill.kind == "liquid" else None,
                    warnings=tuple(fill.warnings),
                )
            )
        else:
            volumes.append(
                ItemVolume(
                    volume_ml=float("nan"),
                    volume_ml_sd=float("nan"),
                    method="none",
                    warnings=("a bowl capture measures the bowl's food as one item; photograph other foods apart",),
                )
            )
    bowl = {
        "bowl_id": ref.bowl_id,
        "fullness": round(float(fill.fullness), 4),
        "fill_volume_ml": round(float(fill.fill_volume_ml), 2),
        "fill_volume_ml_sd": round(float(fill.fill_volume_ml_sd), 2),
        "level_mm": round(float(fill.level_mm), 2),
        "method": fill.method,
        "kind": fill.kind,
    }
    levels = []
    # a held bowl's levels are where a level liquid of each volume would meet its tilted wall
    held = fill.diagnostics.get("model") == "held" and inputs.gravity is not None
    if held:
        g = np.asarray(inputs.gravity, dtype=np.float64)
        n_b = fill.pose.basis().T @ (-g / np.linalg.norm(g))
    for level in template.volume_levels(params.level_step_ml):
        if held:
            c = template.plane_offset_for_volume(n_b, level["volume_ml"])
            if c is None:
                continue
            pts, _ = visible_curve_points(
                inputs.rgb_intrinsics, fill.pose, template, template.level_curve_mm(n_b, c, 360)
            )
        else:
            _, pts, _ = visible_circle_points(inputs.rgb_intrinsics, fill.pose, template, level["height_mm"])
        if len(pts):
            levels.append((float(level["volume_ml"]), pts))
    return BowlOutcome(volumes=volumes, bowl=bowl, fill=fill, levels=tuple(levels))
