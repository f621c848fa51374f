"""run_pipeline(): one capture, from decoded inputs to a measured result, stage by stage.

    segment     items.start_items          supplied masks, or the ONNX segmenter: the plates and
                                           bowls, and where food can lie (its reach), while the
                                           food masks' edge re-cuts run on the pool's threads
    depth       depth.depth_source         the depth part, or depth from the stereo pair
    footprint   footprint.item_footprints  the reach at depth resolution
    condition   depth.condition_depth      confidence, outliers off the reach, smoothing
    support     support.fit_support        the plane the food stands on, fitted off the reach
    scale       plate_rim.plate_scale      the depth scale checked against the plate's diameter
    refine      PendingItems.result        the items, once their re-cuts end
    footprint   footprint.item_footprints  the items at depth resolution
    (a bowl capture instead: bowl_capture.bowl_volumes, the food from the bowl's fill level)
    per item:
      heights      heights.height_field      heights above the reference surface
      integral     integral.integrate        the height integral in the plane frame
      shape prior  shapes.shape_prior        a class's solid shape where the top hides it
      uncertainty  uncertainty.item_volume   millilitres with their sd
    layout      layout.item_positions_mm   where each item lies on the support plane
    nutrition   nutrition.item_result      food, mass, energy and macronutrients
    artefacts   label images, the depth used, a bowl's volume levels (the overlay is drawn from them);
                on a plate or table the pictures go to the caller's sink before the items are measured

Pure: arrays and dataclasses in, a `PipelineOutput` out, no database and no file I/O (the
nutrient lookups go through the FoodResolver passed in). The server calls it in process, a
queue worker calls the same, and so can a researcher rerunning stored captures offline.
Each stage's wall time is returned in `timings_ms`.
"""

from __future__ import annotations

import dataclasses
import functools
import time
import zlib
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np

from core.camera import Intrinsics
from core.errors import DegenerateGeometry, InvalidInput
from core.threads import limit_numeric_threads
from server.pipeline.align import area_fractions
from server.pipeline.bowl_capture import BowlParams, bowl_volumes
from server.pipeline.depth import (
    ConditionedDepth,
    DepthMap,
    DepthParams,
    condition_depth,
    depth_source,
    stability_score,
)
from server.pipeline.footprint import FootprintParams, Footprints, item_footprints
from server.pipeline.heights import HeightParams, height_field
from server.pipeline.inputs import CaptureInputs
from server.pipeline.integral import IntegralParams, integrate
from server.pipeline.items import DescribeFood, FoundItems, Item, PendingItems, Segmenter, start_items
from server.pipeline.layout import at_position, item_positions_mm
from server.pipeline.nutrition import FoodResolver, item_result
from server.pipeline.plate_rim import DepthScale, ScaleParams, plate_scale, with_known_scale
from server.pipeline.result import Artefacts, ArtefactSink, PipelineOutput, Quality
from server.pipeline.shapes import shape_prior
from server.pipeline.stereo import StereoParams
from server.pipeline.support import Support, SupportParams, fit_support
from server.pipeline.uncertainty import ItemVolume, UncertaintyParams, item_volume
from server.pipeline.working import to_upload_frame


@dataclass(frozen=True)
class PipelineParams:
    """Every stage's parameters; each stage reads only its own."""

    stereo: StereoParams = field(default_factory=StereoParams)
    bowl: BowlParams = field(default_factory=BowlParams)
    depth: DepthParams = field(default_factory=DepthParams)
    footprint: FootprintParams = field(default_factory=FootprintParams)
    support: SupportParams = field(default_factory=SupportParams)
    scale: ScaleParams = field(default_factory=ScaleParams)
    heights: HeightParams = field(default_factory=HeightParams)
    integral: IntegralParams = field(default_factory=IntegralParams)
    uncertainty: UncertaintyParams = field(default_factory=UncertaintyParams)
    # An item whose rgb footprint lies more than this share outside the depth image is not
    # measured: the unseen part is missing from the integral, an error of about that share,
    # larger than the method's stated uncertainty. Above `partial_view` it is a lower bound.
    max_outside_depth: float = 0.10
    partial_view: float = 0.02


class _Timer:
    def __init__(self) -> None:
        self.ms: dict[str, float] = {}

    @contextmanager
    def __call__(self, stage: str):
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.ms[stage] = self.ms.get(stage, 0.0) + (time.perf_counter() - t0) * 1000.0


def run_pipeline(
    inputs: CaptureInputs,
    *,
    segmenter: Segmenter | None = None,
    foods: FoodResolver | None = None,
    params: PipelineParams = PipelineParams(),
    found: FoundItems | None = None,
    artefacts: ArtefactSink | None = None,
) -> PipelineOutput:
    """Measure one capture: items, volumes and nutrients.

    inputs : decoded, validated CaptureInputs (server.pipeline.decode.decode_capture)
    segmenter : used when inputs.masks is None and `found` is not given
    foods : nutrient resolver; without it items carry volumes but no nutrients
    found : the items, when the caller has them already (benchmarks, offline reruns)
    artefacts : given each image artefact once it is final (on a plate or table, before the
        items are measured), e.g. to store it meanwhile
    Raises PipelineError subclasses (DegenerateGeometry, ModelError) on unmeasurable input.
    The numeric libraries run single-threaded in this process from the first call on
    (core.threads: the arrays are small, and captures run concurrently instead).
    """
    limit_numeric_threads()
    timer = _Timer()
    rgb_i = inputs.rgb_intrinsics
    images: dict[str, np.ndarray] = {}  # the image artefacts known so far

    def publish(kind: str, image: np.ndarray) -> None:
        images[kind] = image
        if artefacts is not None:
            artefacts(kind, image)

    with timer("segment"):
        pending = (
            start_items(inputs, segmenter, _describer(foods))
            if found is None
            else PendingItems.done(found, (rgb_i.height, rgb_i.width))
        )
    try:
        if inputs.reference.type == "bowl" or inputs.depth_m is None:
            # the bowl's fill, and a stereo pair matched at the items' outlines, read the items' masks
            found = _items(pending, timer)
        with timer("depth"):
            depth = depth_source(inputs, params.stereo, None if found is None else [item.mask for item in found.items])
        quality_warnings: list[str] = []
        bowl, levels, positions = None, (), None
        if inputs.reference.type == "bowl":
            with timer("bowl"):
                # a stereo capture's depth is the triangulated map, not a depth part
                seen = inputs
                if depth is not None and inputs.depth_m is None:
                    seen = dataclasses.replace(
                        inputs, depth_m=depth.depth_m, depth_intrinsics=depth.intrinsics, confidence=depth.confidence
                    )
                outcome = bowl_volumes(seen, found, params.bowl)
            volumes, bowl, levels = outcome.volumes, outcome.bowl, outcome.levels
            reference = {"type": "bowl", "bowl_id": inputs.reference.bowl_id}
            quality = Quality(
                valid_depth_fraction=None if depth is None else round(float((depth.depth_m > 0).mean()), 4),
                stability=None,
                warnings=tuple(outcome.fill.warnings),
            )
            scale, depth_used = DepthScale(relative_sd=0.0), None if depth is None else depth.depth_m
        elif depth is None:
            volumes, reference, quality = _rgb_only(inputs, found)
            scale, depth_used = DepthScale(), None
        else:
            di = depth.intrinsics
            # Until the segmenter's edge re-cuts end, the support plane and the plate's scale, which
            # only keep off the food, work from where food can lie (the reach): it holds every
            # item's final mask.
            with timer("footprint"):
                reach = item_footprints([pending.reach] if pending.reach.any() else [], di, rgb_i, params.footprint)
            with timer("condition"):
                cond = condition_depth(
                    depth.depth_m, depth.confidence, relief=reach.relief, step_m=depth.step_m, params=params.depth
                )
            if cond.valid.sum() == 0:
                raise DegenerateGeometry(
                    "the depth map has no valid pixel: every value is 0, negative or low-confidence; "
                    "retake the capture with the depth sensor active"
                )
            with timer("support"):
                support_off = functools.partial(
                    fit_support,
                    cond,
                    di,
                    gravity=inputs.gravity,
                    step_m=depth.step_m,
                    plate_fractions=_plate_fractions(pending.references, di, rgb_i),
                    params=params.support,
                )
                support = support_off(reach.covered)
            with timer("scale"):
                scale = DepthScale(relative_sd=params.scale.default_relative_sd)
                if inputs.reference.type == "plate":
                    plate_mask = pending.references[0] if pending.references else None
                    scale = plate_scale(
                        inputs.rgb,
                        rgb_i,
                        di,
                        cond,
                        support,
                        inputs.reference.diameter_mm,
                        pending.reach,
                        plate_mask,
                        params.scale,
                    )
                if depth.stereo is not None:
                    scale = with_known_scale(scale, params.stereo.scale_relative_sd)
            found = _items(pending, timer)
            with timer("artefacts"):
                publish("depth_used", np.where(cond.valid, cond.depth_m * scale.factor, 0.0).astype(np.float32))
                # Label images scaled up to an upload above the working resolution wait for the end:
                # held through the items' measurement, they would raise the run's peak memory.
                if inputs.upload_size is None:
                    publish("item_labels", found.label_image((rgb_i.height, rgb_i.width)))
                    publish("reference_labels", found.reference_image((rgb_i.height, rgb_i.width)))
            masks = [item.mask for item in found.items]
            with timer("footprint"):
                fp = item_footprints(masks, di, rgb_i, params.footprint)
            if not np.array_equal(fp.covered, reach.covered):
                # The items' own edges for the support measured around them; the plane and the
                # plate's scale stay the reach's.
                with timer("support"):
                    support = support_off(fp.covered, fitted=support)
            volumes = []
            for k, item in enumerate(found.items):
                with timer("items"):
                    volumes.append(_measure_item(k, item, fp, cond, depth, support, scale, rgb_i, params))
            reference = {"type": inputs.reference.type, "plane_rmse_mm": round(support.plane.rmse_m * 1000.0, 3)}
            reference.update(scale.reference or {})
            quality_warnings += scale.warnings
            if cond.valid_fraction < 0.5:
                quality_warnings.append(
                    f"only {cond.valid_fraction:.0%} of depth pixels are valid: move closer or improve lighting"
                )
            if found.in_bowl():
                quality_warnings.append(
                    "the food is in a bowl but the capture declares none, so its volume is measured as if it "
                    "stood on a flat surface: register the bowl once (POST /v1/bowls) and send "
                    'reference {"type": "bowl", "bowl_id": ...} with captures of it'
                )
            quality = Quality(
                valid_depth_fraction=round(cond.valid_fraction, 4),
                stability=round(_stability(fp, cond, support, volumes), 4),
                warnings=tuple(quality_warnings),
                **_stereo_quality(depth, cond, support),
            )
            depth_used = images["depth_used"]
            with timer("layout"):
                positions = item_positions_mm(
                    masks, fp, cond.valid, support.points_m, support.plane, rgb_i, scale.factor
                )

        with timer("nutrition"):
            results = tuple(item_result(item, vol, foods) for item, vol in zip(found.items, volumes))
            if positions is not None:
                results = tuple(at_position(r, p) for r, p in zip(results, positions))
        with timer("artefacts"):
            shape = (rgb_i.height, rgb_i.width)
            if "item_labels" not in images:
                images["item_labels"] = found.label_image(shape)
                images["reference_labels"] = found.reference_image(shape)
            pictures = Artefacts(
                item_labels=images["item_labels"],
                reference_labels=images["reference_labels"],
                depth_used_m=depth_used,
                overlay_levels=levels,
            )
        output = PipelineOutput(
            items=results,
            reference=reference,
            quality=quality,
            scale_relative_sd=scale.relative_sd if depth is not None else 0.0,
            bowl=bowl,
            model_version=found.model_version,
            nutrient_db_version=foods.version() if foods is not None else None,
            artefacts=pictures,
            timings_ms=timer.ms,
        )
        return to_upload_frame(output, inputs)
    except BaseException:
        pending.cancel()  # the re-cuts not started yet would only keep the pool busy
        raise


def _measure_item(
    k: int,
    item: Item,
    fp: Footprints,
    cond: ConditionedDepth,
    depth: DepthMap,
    support: Support,
    scale: DepthScale,
    rgb_i: Intrinsics,
    params: PipelineParams,
) -> ItemVolume:
    """heights -> integral -> shape prior -> uncertainty, for item k."""
    if not item.mask.any():  # a named item the segmenter did not find: its warning says why
        return _unmeasured(*item.warnings) if item.warnings else _unmeasured("the item has no pixels")
    if not (fp.weights[k] > 0).any():
        return _unmeasured("item lies outside the depth image: no volume")
    outside = float(fp.outside[k])
    if outside > params.max_outside_depth:
        return _unmeasured(
            f"{outside:.0%} of the item is outside the depth image (more than {params.max_outside_depth:.0%}): "
            "not measured; retake the photo with the whole item near the middle of the view"
        )
    rng = _item_rng(item)
    di = depth.intrinsics
    field_k = height_field(k, fp, cond, support, di, rng, params.heights)
    integral = integrate(k, item.label, field_k, fp, support, params.integral)
    shaped = shape_prior(k, item.label, item.mask, field_k, integral, fp, cond, support, di, rgb_i)
    volume = item_volume(
        field_k, integral, shaped, cond, depth, support, scale, params.support.gap_px, rng, params.uncertainty
    )
    if outside > params.partial_view:
        volume = _with_warning(volume, f"{outside:.0%} of the item is outside the depth image: volume is a lower bound")
    return volume


def _rgb_only(inputs: CaptureInputs, found: FoundItems) -> tuple[list[ItemVolume], dict, Quality]:
    """No depth: no volumes, but each item's area when a plate of known diameter gives the
    scale (area-based, assuming a top-down view)."""
    warnings = ["no depth map: volumes cannot be measured; send a depth image or a stereo pair"]
    reference: dict = {"type": inputs.reference.type, "plane_rmse_mm": None}
    mm_per_px = None
    if inputs.reference.type == "plate" and inputs.reference.diameter_mm and found.references:
        area_px = float(found.references[0].sum())
        if area_px > 0:
            mm_per_px = inputs.reference.diameter_mm / (2.0 * np.sqrt(area_px / np.pi))
            reference["scale_mm_per_px"] = mm_per_px
            warnings.append(
                "areas use the plate's known diameter as the only scale (area-based, assumes a top-down view)"
            )
    if mm_per_px is None:
        warnings.append("no plate of known diameter was found either, so not even areas have a scale")
    volumes = []
    for item in found.items:
        area_cm2 = float(item.mask.sum()) * mm_per_px**2 / 100.0 if mm_per_px else None
        volumes.append(
            ItemVolume(
                volume_ml=float("nan"),
                volume_ml_sd=float("nan"),
                method="area_only" if area_cm2 else "none",
                footprint_cm2=area_cm2,
                warnings=("no volume without depth",),
            )
        )
    return volumes, reference, Quality(valid_depth_fraction=0.0, stability=0.0, warnings=tuple(warnings))


def _stereo_quality(depth: DepthMap, cond: ConditionedDepth, support: Support) -> dict:
    """The stereo matcher's figures for the quality block (empty for other depth)."""
    st = depth.stereo
    if st is None:
        return {}
    plate = support.plate & cond.valid
    z_plate = float(np.median(cond.depth_m[plate])) if plate.any() else st.plate_distance_m
    return {
        "matched_disparity_fraction": round(st.valid_fraction, 4),
        "disparity_sd_px": round(st.disparity_sd_px, 4) if np.isfinite(st.disparity_sd_px) else None,
        "depth_resolution_mm": round(st.depth_resolution_mm_at(z_plate), 3)
        if np.isfinite(st.disparity_sd_px)
        else None,
    }


def _unmeasured(*warnings: str) -> ItemVolume:
    return ItemVolume(volume_ml=float("nan"), volume_ml_sd=float("nan"), method="none", warnings=warnings)


def _with_warning(volume: ItemVolume, warning: str) -> ItemVolume:
    return dataclasses.replace(volume, warnings=(warning,) + volume.warnings)


def _item_rng(item: Item) -> np.random.Generator:
    """A generator seeded by the item's own mask, so that its volume does not depend on the
    other items of the capture or the order they are measured in."""
    return np.random.default_rng(zlib.crc32(np.packbits(item.mask).tobytes()))


def _describer(foods: FoodResolver | None) -> DescribeFood | None:
    """A table food's description by ndb_number or fdc_id, for the segment stage to read its colour."""
    if foods is None:
        return None

    def describe(ndb_number: str | None, fdc_id: int | None) -> str | None:
        food = foods.resolve(None, ndb_number, fdc_id)
        return None if food is None else food.description

    return describe


def _items(pending: PendingItems, timer: _Timer) -> FoundItems:
    """The segment stage's items: the wait for the edge re-cuts still running is `refine`."""
    with timer("refine"):
        return pending.result()


def _plate_fractions(references: tuple[np.ndarray, ...], di: Intrinsics, rgb_i: Intrinsics) -> np.ndarray | None:
    """(h, w) the plates' and bowls' area fractions of each depth pixel, or None."""
    if not references:
        return None
    return np.maximum.reduce([area_fractions(m, di, rgb_i) for m in references])


def _stability(fp: Footprints, cond: ConditionedDepth, support: Support, volumes: list[ItemVolume]) -> float:
    """stability_score over the capture's items: their measured share of depth pixels, the
    plane's flatness and the relative sd of their total volume."""
    valid_n = [(cond.valid[w > 0].mean() if (w > 0).any() else 0.0, int((w > 0).sum())) for w in fp.weights]
    n = sum(c for _, c in valid_n)
    valid_items = sum(f * c for f, c in valid_n) / n if n else cond.valid_fraction
    measured = [v for v in volumes if v.volume_ml > 0]
    rel_sd = (
        float(np.sqrt(sum(v.volume_ml_sd**2 for v in measured)) / sum(v.volume_ml for v in measured))
        if measured
        else 0.0
    )
    return stability_score(valid_items, support.plane.rmse_m, rel_sd)


def measure_scene(
    inputs: CaptureInputs,
    item_masks: list[np.ndarray],
    labels: list[str | None],
    reference_masks: list[np.ndarray] | tuple[np.ndarray, ...] = (),
    params: PipelineParams = PipelineParams(),
) -> PipelineOutput:
    """The pipeline on masks given directly (benchmarks, tests, offline reruns): item k is
    item_masks[k-1] with labels[k-1]; reference_masks are the plates (or bowls) known. No
    nutrients; items[k-1] of the output is item k."""
    shape = (inputs.rgb_intrinsics.height, inputs.rgb_intrinsics.width)
    for i, m in enumerate(item_masks):
        if np.asarray(m).shape != shape:
            raise InvalidInput(
                f"item mask {i} has shape {np.asarray(m).shape} but the rgb image is {shape[0]}x{shape[1]}: "
                "masks must be at rgb resolution"
            )
    if len(labels) != len(item_masks):
        raise InvalidInput(f"{len(item_masks)} item masks but {len(labels)} labels: pass one label (or None) per mask")
    return run_pipeline(inputs, params=params, found=FoundItems.from_masks(item_masks, labels, reference_masks))
