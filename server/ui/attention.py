"""What in a capture needs a researcher's attention, most serious first.

    flags(capture) -> list[Flag]     capture: the dict of server.views.capture_out

A failed capture, an item the segmenter named with low confidence, an item partly or wholly
outside the depth image (its volume is a lower bound, or missing), a food item without a
volume, and a capture whose depth the pipeline trusts little. The other warnings of the
result are shown too, after these, as notes.
"""

from __future__ import annotations

from dataclasses import dataclass

# Below this segmenter score a named item is as likely mislabelled as not (the model card's
# calibration puts most wrong labels under it).
LOW_SCORE = 0.5
# The pipeline's stability score in 0..1; under this the depth disagreed with itself.
LOW_STABILITY = 0.5

FAILED, LOW_CONFIDENCE, OUTSIDE_DEPTH, NO_VOLUME, UNSTABLE, PENDING, NOTE = (
    "failed",
    "low_confidence",
    "outside_depth",
    "no_volume",
    "unstable_depth",
    "pending",
    "note",
)
SEVERITY = (FAILED, LOW_CONFIDENCE, OUTSIDE_DEPTH, NO_VOLUME, UNSTABLE, PENDING, NOTE)


@dataclass(frozen=True)
class Flag:
    kind: str
    text: str

    @property
    def needs_attention(self) -> bool:
        return self.kind not in (NOTE, PENDING)


def _item_name(item: dict) -> str:
    return item.get("label") or item.get("food_description") or f"item {item.get('mask_index')}"


def flags(capture: dict) -> list[Flag]:
    status = capture.get("status")
    if status == "failed":
        error = capture.get("error") or {}
        return [Flag(FAILED, f"failed: {error.get('message') or error.get('code') or 'no reason recorded'}")]
    result = capture.get("result")
    if result is None:
        return [Flag(PENDING, f"{status}: not measured yet")]
    out: list[Flag] = []
    for item in result.get("items", []):
        if not item.get("is_food", True):
            continue
        name = _item_name(item)
        score = item.get("score")
        if score is not None and score < LOW_SCORE and item.get("food_source") != "corrected":
            out.append(Flag(LOW_CONFIDENCE, f"{name}: low confidence ({score:.2f})"))
        for warning in item.get("warnings", []):
            if "outside the depth image" in warning:
                out.append(Flag(OUTSIDE_DEPTH, f"{name}: {warning}"))
        if item.get("volume_ml") is None and item.get("mass_g") is None:
            out.append(Flag(NO_VOLUME, f"{name}: no volume measured"))
    stability = (result.get("quality") or {}).get("stability")
    if stability is not None and stability < LOW_STABILITY:
        out.append(Flag(UNSTABLE, f"depth stability {stability:.2f}: figures less certain than usual"))
    for warning in (result.get("quality") or {}).get("warnings", []):
        out.append(Flag(NOTE, warning))
    for item in result.get("items", []):
        out += [
            Flag(NOTE, f"{_item_name(item)}: {w}")
            for w in item.get("warnings", [])
            if "outside the depth image" not in w
        ]
    return sorted(out, key=lambda f: SEVERITY.index(f.kind))


def needs_attention(capture: dict) -> bool:
    return any(f.needs_attention for f in flags(capture))
