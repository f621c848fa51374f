"""Segment stage: the items to measure, from the supplied masks or from the segmenter.

Supplied masks (the `masks` part) are authoritative: item k is the pixels of value k, described
by the client's items[k-1]. Without them the segmenter finds the food items and, apart from
them, the plates and bowls. The participant's words are authoritative too: when the capture's
`items` name the foods, the segmenter's instances are assigned to them (prompts.py: by a tap or
box, by the model's class probability where it knows the food, by colour, by elimination), each named item
keeps its own label and food, a named item that cannot be found is reported with a warning that
says how to recapture, and instances nobody named are reported as the segmenter's own. Item k
is items[k-1] of the capture (segmenter items the participant did not name come after), so
masks.png numbers every item.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from core.errors import ModelError
from core.food_classes import GENERIC_FOOD, REFERENCE_CLASSES
from server.pipeline.detections import Segmentation
from server.pipeline.inputs import CaptureInputs, ItemHint
from server.pipeline.masks import mask_box
from server.pipeline.prompts import NamedItem, assign_named_items

# Segmenter labels that are not a food a participant could name.
NOT_FOOD = frozenset({"__background__", GENERIC_FOOD, *REFERENCE_CLASSES})


class Segmenter(Protocol):
    model_version: str

    def segment(self, rgb: np.ndarray, hints: tuple[ItemHint, ...]) -> Segmentation: ...


@dataclass(frozen=True)
class Item:
    """One item to measure. mask : (H, W) bool at rgb resolution (all False for a named item that
    was not found); box : x0, y0, x1, y1 rgb pixels; named : the participant named it (its label
    is theirs); warnings : how it was found, or why it was not."""

    mask: np.ndarray
    mask_index: int
    label: str | None
    score: float | None
    box: tuple[float, float, float, float]
    hint: ItemHint
    named: bool = False
    warnings: tuple[str, ...] = ()


@dataclass(frozen=True)
class FoundItems:
    """items : in mask_index order; references : (H, W) bool masks of the plates and bowls found;
    reference_labels : what each reference is ("plate", "bowl"), when a segmenter found them."""

    items: tuple[Item, ...]
    references: tuple[np.ndarray, ...] = ()
    model_version: str | None = None
    reference_labels: tuple[str, ...] = ()

    def in_bowl(self) -> bool:
        """Whether a found bowl holds most of some item's pixels."""
        bowls = [m for m, label in zip(self.references, self.reference_labels) if label == "bowl"]
        return any(
            np.count_nonzero(item.mask & bowl) > 0.5 * np.count_nonzero(item.mask)
            for item in self.items
            for bowl in bowls
            if item.mask.any()
        )

    @classmethod
    def from_masks(
        cls,
        masks: list[np.ndarray],
        labels: list[str | None],
        references: list[np.ndarray] | tuple[np.ndarray, ...] = (),
    ) -> FoundItems:
        """Items from masks given directly (benchmarks, offline reruns): item k is masks[k-1]."""
        if len(labels) != len(masks):
            raise ValueError(f"{len(masks)} item masks but {len(labels)} labels: pass one label (or None) per mask")
        items = tuple(
            Item(np.asarray(m, dtype=bool), k, label, None, mask_box(m), ItemHint(label=label))
            for k, (m, label) in enumerate(zip(masks, labels), start=1)
        )
        return cls(items=items, references=tuple(np.asarray(r, dtype=bool) for r in references))

    def label_image(self, shape: tuple[int, int]) -> np.ndarray:
        """(H, W) uint16: 0 = no item, k = the item with mask_index k."""
        out = np.zeros(shape, dtype=np.uint16)
        for item in self.items:
            out[item.mask] = item.mask_index
        return out

    def reference_image(self, shape: tuple[int, int]) -> np.ndarray:
        """(H, W) uint16: 0 = none, k = the k-th plate or bowl found."""
        out = np.zeros(shape, dtype=np.uint16)
        for k, m in enumerate(self.references, start=1):
            out[m & (out == 0)] = k
        return out


@dataclass
class PendingItems:
    """The segment stage while its food masks' edge re-cuts may still run: the plates and bowls
    are final, and `reach` holds every pixel a food item's final mask can cover, so what only
    has to stay off the food (the depth's conditioning, the support plane, the plate's rim) can
    go on meanwhile. `result()` waits for the items; `cancel()` drops the re-cuts not started
    yet, when the capture fails before it needs them.

    references : (H, W) bool masks of the plates and bowls; reach : (H, W) bool
    """

    references: tuple[np.ndarray, ...]
    reach: np.ndarray
    finish: Callable[[], FoundItems]
    cancel: Callable[[], None] = lambda: None
    _done: FoundItems | None = None

    @classmethod
    def done(cls, found: FoundItems, shape: tuple[int, int]) -> PendingItems:
        """Items already final: their masks are the reach."""
        reach = np.zeros(shape, bool)
        for item in found.items:
            reach |= item.mask
        return cls(references=found.references, reach=reach, finish=lambda: found, _done=found)

    def result(self) -> FoundItems:
        if self._done is None:
            self._done = self.finish()
        return self._done


def start_items(
    inputs: CaptureInputs, segmenter: Segmenter | None, describe: DescribeFood | None = None
) -> PendingItems:
    """The segment stage, returned as soon as the segmenter's re-cuts are under way (a segmenter
    with `segment_started`, no named items); otherwise find_items, whole."""
    if inputs.masks is None and not _named_any(inputs) and hasattr(segmenter, "segment_started"):
        pending = segmenter.segment_started(inputs.rgb, inputs.items)
        version = getattr(segmenter, "model_version", None)
        return PendingItems(
            references=tuple(d.mask for d in pending.references),
            reach=pending.reach,
            finish=lambda: _found(pending.result().segmentation, version),
            cancel=pending.cancel,
        )
    return PendingItems.done(find_items(inputs, segmenter, describe), inputs.rgb.shape[:2])


def find_items(inputs: CaptureInputs, segmenter: Segmenter | None, describe: DescribeFood | None = None) -> FoundItems:
    """The segment stage. ModelError when the capture has no masks and no segmenter is loaded.
    describe : a table food's description, for named items given by ndb_number or fdc_id."""
    if inputs.masks is not None:
        present = sorted(int(k) for k in np.unique(inputs.masks) if k > 0)
        items = []
        for k in present:
            mask = inputs.masks == k
            hint = inputs.items[k - 1] if k - 1 < len(inputs.items) else ItemHint()
            items.append(Item(mask, k, hint.label, None, mask_box(mask), hint))
        return FoundItems(items=tuple(items))
    if segmenter is None:
        raise ModelError(
            "no segmenter is loaded, so a capture without 'masks' cannot be measured: supply a "
            "'masks' PNG, or install the ONNX model at FOODVOL_MODEL_PATH and restart"
        )
    if _named_any(inputs):
        return _named(inputs, segmenter, describe)
    return _found(segmenter.segment(inputs.rgb, inputs.items), getattr(segmenter, "model_version", None))


def _named_any(inputs: CaptureInputs) -> bool:
    """Whether the participant named or pointed at any item (their words are then authoritative)."""
    return any(h.label or h.ndb_number or h.fdc_id is not None or h.point or h.box for h in inputs.items)


def _found(seg: Segmentation, model_version: str | None) -> FoundItems:
    """The segmenter's instances as the capture's items, in its order."""
    items = tuple(
        Item(d.mask, k, d.label, float(d.score), tuple(float(b) for b in d.box), ItemHint(label=d.label))
        for k, d in enumerate(seg.items, start=1)
    )
    return FoundItems(
        items=items,
        references=tuple(d.mask for d in seg.references),
        model_version=seg.model_version or model_version,
        reference_labels=tuple(d.label for d in seg.references),
    )


# A nutrient-table food's description from its ndb_number and fdc_id (None when not found).
DescribeFood = Callable[[str | None, int | None], str | None]


def _name(hint: ItemHint, describe: DescribeFood | None) -> str:
    """What the participant called the food: their words, or the nutrient table's description
    (which appearance.py reads the food's colours from)."""
    if hint.label:
        return hint.label
    if (hint.ndb_number or hint.fdc_id is not None) and describe is not None and not (hint.point or hint.box):
        description = describe(hint.ndb_number, hint.fdc_id)
        if description:
            return description
    return f"NDB {hint.ndb_number}" if hint.ndb_number else f"FDC {hint.fdc_id}" if hint.fdc_id else ""


def _named(inputs: CaptureInputs, segmenter: Segmenter, describe: DescribeFood | None = None) -> FoundItems:
    """The segmenter's instances assigned to the participant's named items (prompts.py)."""
    reserve = ()
    if hasattr(segmenter, "segment_scored"):
        scored = segmenter.segment_scored(inputs.rgb, inputs.items)
        seg, class_scores, reserve = scored.segmentation, scored.item_class_scores, scored.reserve
    else:  # any segmenter with the plain contract: each instance's own label at its score
        seg, class_scores = segmenter.segment(inputs.rgb, inputs.items), None
    known = frozenset(getattr(segmenter, "labels", ())) - NOT_FOOD
    named = [
        NamedItem(
            index=i,
            label=h.label,
            name=_name(h, describe),
            point=h.point,
            box=h.box,
        )
        for i, h in enumerate(inputs.items)
    ]
    found = assign_named_items(
        named,
        seg.items,
        class_scores,
        inputs.rgb,
        known_labels=known,
        references=[d.mask for d in seg.references],
        reserve=reserve,
    )
    shape = inputs.rgb.shape[:2]
    by_index = {a.item.index: a for a in found.assigned}
    missing = {u.item.index: u.warning for u in found.unassigned}
    items = []
    for i, hint in enumerate(inputs.items):
        a = by_index.get(i)
        if a is None:
            empty = np.zeros(shape, bool)
            items.append(Item(empty, i + 1, hint.label, None, (0.0, 0.0, 0.0, 0.0), hint, True, (missing[i],)))
            continue
        d = a.detection
        how = {
            "point": (),
            "box": (),
            "class": (),
            "appearance": ("found by its colour, not a tap: tap it (`point`) to be sure",),
        }.get(a.source, (f"found by {a.source}",))
        label = hint.label or (d.label if d.label != GENERIC_FOOD else None)
        score = float(d.score) if np.isfinite(d.score) else None
        items.append(Item(d.mask, i + 1, label, score, mask_box(d.mask), hint, True, how))
    warnings = found.warnings
    for j, k in enumerate(found.unclaimed, start=len(inputs.items) + 1):
        d = seg.items[k]
        items.append(
            Item(d.mask, j, d.label, float(d.score), tuple(float(b) for b in d.box), ItemHint(label=d.label), False, ())
        )
    if warnings:  # the elimination's note goes on the item it concerns
        items = [
            dataclasses.replace(it, warnings=it.warnings + warnings) if "found by elimination" in it.warnings else it
            for it in items
        ]
    return FoundItems(
        items=tuple(items),
        references=tuple(d.mask for d in seg.references),
        model_version=seg.model_version or getattr(segmenter, "model_version", None),
        reference_labels=tuple(d.label for d in seg.references),
    )
