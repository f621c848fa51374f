"""The decode stage's output: everything the pipeline needs about one capture, as arrays.

SI units inside (metres); millilitres and grams only at the edges, as the names say.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from core.camera import Intrinsics
from server.pipeline.bowl_template import BowlTemplate

ReferenceType = Literal["plate", "bowl", "none"]


@dataclass(frozen=True)
class Reference:
    """What the food stands on. diameter_mm only for plates; for a registered bowl its interior
    (bowl_template) and the sd of its measured capacity."""

    type: ReferenceType = "none"
    diameter_mm: float | None = None
    bowl_id: str | None = None
    bowl_template: BowlTemplate | None = None
    bowl_capacity_sd_ml: float | None = None


@dataclass(frozen=True)
class ItemHint:
    """What the client says about item k (1-based): its label or food, and where it is.

    point : (x, y) rgb pixels, a tap on the food; box : (x0, y0, x1, y1) rgb pixels
    """

    label: str | None = None
    ndb_number: str | None = None
    fdc_id: int | None = None
    point: tuple[float, float] | None = None
    box: tuple[float, float, float, float] | None = None


@dataclass(frozen=True)
class StereoPair:
    """Rectified stereo pair. left, right: (H, W) uint8 grey. baseline in metres."""

    left: np.ndarray
    right: np.ndarray
    intrinsics: Intrinsics
    baseline_m: float


@dataclass(frozen=True)
class CaptureInputs:
    """One capture, decoded and validated.

    rgb : (H, W, 3) uint8, RGB order
    depth_m : (h, w) float32, metres along the optical axis, 0 = missing
    depth_step_m : the depth's quantisation step in metres (0.001 for millimetre depth,
        0.0001 for RealSense's 0.1 mm, 0 for float depth), from the encoding
    confidence : (h, w) float32 in 0..1 (1 = most confident), same size as depth
    masks : (H, W) uint16 at rgb resolution, 0 = no food, k = item k (1-based)
    gravity : (3,) gravity in the camera frame (x right, y down, z forward), m/s^2
    """

    rgb: np.ndarray
    rgb_intrinsics: Intrinsics
    depth_m: np.ndarray | None = None
    depth_intrinsics: Intrinsics | None = None
    depth_step_m: float = 0.001
    confidence: np.ndarray | None = None
    stereo: StereoPair | None = None
    masks: np.ndarray | None = None
    items: tuple[ItemHint, ...] = ()
    reference: Reference = field(default_factory=Reference)
    gravity: tuple[float, float, float] | None = None
    # (rim_points (n, 2), level_points (n, 2)) rgb pixels clicked on a bowl capture, or None
    bowl_observation: tuple[np.ndarray, np.ndarray] | None = None
    # (width, height) of the rgb as uploaded, when the working resolution is smaller
    upload_size: tuple[int, int] | None = None
