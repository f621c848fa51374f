"""The working resolution: the pipeline's memory and time grow with the rgb's pixels, so a
capture is measured on its rgb (and masks, and stereo pair) downscaled to at most
`max_pixels`, whatever was uploaded; the upload itself is stored at full resolution.

Everything given in rgb pixels follows the same map, so it still points at the same place:
intrinsics, the items' taps and boxes, a bowl's clicked rim and level points. Pixel centres
sit at integer coordinates (core.camera), so a coordinate maps as u' = (u + 1/2) s - 1/2 for a
scale s. Depth is left at its own resolution (its own intrinsics; bounded by its own limit).

The result is mapped back to the upload's pixels (to_upload_frame). Pure: arrays in, arrays out.
"""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np

from core.camera import Intrinsics
from server.pipeline.inputs import CaptureInputs, ItemHint, StereoPair
from server.pipeline.result import PipelineOutput

# 1280 x 960: the segmenter sees a few hundred pixels a side, and phone depth (256x192 to
# 640x480) is far coarser, so finer rgb adds memory and time, not accuracy.
DEFAULT_WORKING_PIXELS = 1280 * 960


def working_size(width: int, height: int, max_pixels: int) -> tuple[int, int]:
    """(w, h) with w * h <= max_pixels and the aspect ratio kept (the size itself if it fits)."""
    if width * height <= max_pixels:
        return width, height
    s = math.sqrt(max_pixels / (width * height))
    return max(1, math.floor(width * s)), max(1, math.floor(height * s))


def _map(value: float, s: float) -> float:
    return (value + 0.5) * s - 0.5


def scale_intrinsics(k: Intrinsics, width: int, height: int) -> Intrinsics:
    """The intrinsics of the same camera with its image resized to width x height."""
    sx, sy = width / k.width, height / k.height
    return Intrinsics(fx=k.fx * sx, fy=k.fy * sy, cx=_map(k.cx, sx), cy=_map(k.cy, sy), width=width, height=height)


def _hint(h: ItemHint, sx: float, sy: float) -> ItemHint:
    point = None if h.point is None else (_map(h.point[0], sx), _map(h.point[1], sy))
    box = None
    if h.box is not None:
        box = (_map(h.box[0], sx), _map(h.box[1], sy), _map(h.box[2], sx), _map(h.box[3], sy))
    return dataclasses.replace(h, point=point, box=box)


def _stereo(pair: StereoPair, max_pixels: int) -> StereoPair:
    h, w = pair.left.shape
    nw, nh = working_size(w, h, max_pixels)
    if (nw, nh) == (w, h):
        return pair
    return StereoPair(
        left=cv2.resize(pair.left, (nw, nh), interpolation=cv2.INTER_AREA),
        right=cv2.resize(pair.right, (nw, nh), interpolation=cv2.INTER_AREA),
        intrinsics=scale_intrinsics(pair.intrinsics, nw, nh),
        baseline_m=pair.baseline_m,
    )


def to_working(inputs: CaptureInputs, max_pixels: int = DEFAULT_WORKING_PIXELS) -> CaptureInputs:
    """The capture at the working resolution (the same object when it already fits).

    rgb : area-averaged; masks : nearest label (labels must not blend); stereo : its own
    images to the same pixel budget, the baseline unchanged.
    """
    h, w = inputs.rgb.shape[:2]
    nw, nh = working_size(w, h, max_pixels)
    stereo = None if inputs.stereo is None else _stereo(inputs.stereo, max_pixels)
    if (nw, nh) == (w, h):
        return inputs if stereo is inputs.stereo else dataclasses.replace(inputs, stereo=stereo)
    sx, sy = nw / w, nh / h
    masks = None
    if inputs.masks is not None:
        masks = cv2.resize(inputs.masks, (nw, nh), interpolation=cv2.INTER_NEAREST)
    bowl_observation = None
    if inputs.bowl_observation is not None:
        scale = np.array([sx, sy])
        bowl_observation = tuple((np.asarray(p, dtype=np.float64) + 0.5) * scale - 0.5 for p in inputs.bowl_observation)
    return dataclasses.replace(
        inputs,
        rgb=cv2.resize(inputs.rgb, (nw, nh), interpolation=cv2.INTER_AREA),
        rgb_intrinsics=scale_intrinsics(inputs.rgb_intrinsics, nw, nh),
        masks=masks,
        items=tuple(_hint(i, sx, sy) for i in inputs.items),
        stereo=stereo,
        bowl_observation=bowl_observation,
        upload_size=(w, h),
    )


def to_upload_frame(output: PipelineOutput, inputs: CaptureInputs) -> PipelineOutput:
    """The result in the uploaded rgb's pixels (API.md: masks at rgb resolution, boxes in rgb
    pixels): label images scaled up by nearest label, item boxes (pixel edges) and a bowl's
    overlay levels scaled. The same object when nothing was scaled."""
    if inputs.upload_size is None:
        return output
    w, h = inputs.upload_size
    wh, ww = inputs.rgb.shape[:2]
    sx, sy = w / ww, h / wh

    def up(labels: np.ndarray | None) -> np.ndarray | None:
        return None if labels is None else cv2.resize(labels, (w, h), interpolation=cv2.INTER_NEAREST)

    def box(b: tuple[float, ...]) -> tuple[float, ...]:
        return tuple(float(v) * (sx if k % 2 == 0 else sy) for k, v in enumerate(b)) if len(b) == 4 else b

    a = output.artefacts
    scale = np.array([sx, sy])
    levels = tuple((v, (np.asarray(p, dtype=np.float64) + 0.5) * scale - 0.5) for v, p in a.overlay_levels)
    artefacts = dataclasses.replace(
        a, item_labels=up(a.item_labels), reference_labels=up(a.reference_labels), overlay_levels=levels
    )
    items = tuple(dataclasses.replace(i, box=box(i.box)) for i in output.items)
    return dataclasses.replace(output, items=items, artefacts=artefacts)
