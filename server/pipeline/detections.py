"""The segment stage's output: the instances a segmenter found, food apart from plates and bowls."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Detection:
    """One instance from the segmenter, after post-processing.

    mask : (H, W) bool at rgb resolution
    box : (x0, y0, x1, y1) rgb pixels
    """

    label: str
    score: float
    box: tuple[float, float, float, float]
    mask: np.ndarray


@dataclass(frozen=True)
class Segmentation:
    """Food items and, apart from them, the reference objects (plate, bowl) found."""

    items: tuple[Detection, ...]
    references: tuple[Detection, ...] = ()
    model_version: str = ""


@dataclass(frozen=True)
class ScoredSegmentation:
    """A segmentation plus, for each food item, what the model thinks it may be.

    segmentation : as `OnnxSegmenter.segment` returns it
    item_class_scores : one dict per segmentation.items entry, label -> score: the model's
        class probabilities when it writes `class_scores`, else the scores of the classes its
        duplicate detections of the same object gave (the best at least). Named-item
        assignment (server.pipeline.prompts) reads them.
    reserve : foods the model scored below its threshold, asked for when the participant named
        more foods than it found (masks exclusive of the items'); not foods found: only a named
        item's evidence (its colour) may claim one
    """

    segmentation: Segmentation
    item_class_scores: tuple[dict[str, float], ...]
    reserve: tuple[Detection, ...] = ()


@dataclass
class PendingSegmentation:
    """A segmentation whose food masks are still being re-cut on the pool's threads.

    references : the plates and bowls, final
    reach : (H, W) bool, every pixel a food item's final mask can cover (the re-cut keeps an
        item inside its model probability's seed floor), so what only needs to stay off the
        food can go on before the re-cuts end
    finish : waits for the re-cuts, on the caller's thread, and returns the segmentation
    cancel : drops the re-cuts not started yet (the capture failed before it needed them)
    """

    references: tuple[Detection, ...]
    reach: np.ndarray
    finish: Callable[[], ScoredSegmentation]
    cancel: Callable[[], None] = lambda: None
    _done: ScoredSegmentation | None = field(default=None, repr=False)

    def result(self) -> ScoredSegmentation:
        if self._done is None:
            self._done = self.finish()
        return self._done
