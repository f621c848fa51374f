"""Instance segmentation with any ONNX model that has torchvision's Mask R-CNN contract.

Contract of the ONNX file:
    input  `image` (the first input, whatever its name): float32 (3, H, W), RGB in 0..1
    outputs boxes (N, 4) x0 y0 x1 y1 input pixels, labels (N) int64 class ids,
            scores (N) float32, masks (N, 1, H, W) float32 probabilities, or (N, 1, h, w) on a
            coarser grid covering the same image (the shipped model's, ONNX metadata
            `mask_size` = features): the masks kept are resized to the image here
Outputs are found by name (boxes, labels, scores, masks) and otherwise by position, in
torchvision's order. An optional fifth output `class_scores` (N, L) float32, each row a
detection's class probabilities over the L labels (the class-agnostic FoodSeg models write
it), is read when present: hints and `segment_scored` use it; a model without it still loads.
Class names come from the ONNX metadata key `labels` (a JSON list, index = class id,
0 = background) or from a `labels.json` beside the file; the model version from the metadata key `model_version` or, failing that, the file's hash.
The score threshold is a property of the model: unless the caller gives one, it is the
metadata key `score_threshold` (chosen on a validation split when the model was exported),
else DEFAULT_SCORE_THRESHOLD.

A model with a fixed input size gets the image resized to it and its masks resized back; one
whose graph resizes any image to an internal size (metadata `input_size`) gets a larger image
area-averaged down to that size first.

Post-processing (pure numpy/OpenCV):
    1. candidates: score >= min(score_threshold, alternative_threshold), mask area at
       mask_threshold >= min_area_px (tiny items are dropped);
    2. duplicates of one object (mask IoU >= duplicate_iou, any class) are grouped; a group
       is kept if its best score >= score_threshold, and its other members are the
       alternative classes of that object. The food candidates below score_threshold that
       duplicate no group are dropped, except that `segment_scored`, when the hints name more
       items than foods are kept, offers the best of them (one per object, re-cut in step 5,
       off the items' pixels) as a reserve that only a named item's colour may claim;
    3. hints: when the best class is not among the client's hint labels but an alternative
       is, the alternative wins (e.g. oatmeal vs mashed potatoes, soup vs tea); with class
       scores, a hinted food whose probability is >= alternative_threshold wins the same way
       (the generic label "food" always gives way to a hinted food the model finds likely);
    4. plate and bowl detections become `references`, the rest `items`;
    5. edge refinement (refine_iterations > 0): each food item's mask is re-cut by OpenCV's
       GrabCut on a crop around it, seeded from the model's probabilities (>= 0.95 food,
       >= 0.5 probably food, >= 0.1 probably not, below that not), so its edges follow the
       image's colours instead of the model's 4-pixel mask cells. A cut that keeps less than
       half or more than 1.5 times the model's area is taken as a failure and not used;
    6. food masks do not overlap: a pixel that two or more food masks claim goes to the one
       whose model probability is highest there (a pixel sees one surface). Overlaps came from
       masks spilling onto a neighbouring food (most often after the edge re-cut); the volume
       stage shares such pixels between the items, so each took part of the other's volume;
    7. plates and bowls (reference_outline): each reference mask becomes a clean dish outline
       (server.pipeline.containers.regularise_outline: its ellipse, or its convex hull), and
       with rim_ellipses the dish rims found in the image as ellipses that hold food and that
       no reference covers are added as plates (containers.fill_missing_references).
The session is created once; `segment` keeps no state, so threads may share one instance.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
from collections.abc import Collection, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from core.errors import InvalidInput, ModelError
from core.food_classes import REFERENCE_CLASSES
from server.pipeline.containers import fill_missing_references, find_ellipses, regularise_outline
from server.pipeline.detections import Detection, PendingSegmentation, ScoredSegmentation, Segmentation
from server.pipeline.inputs import ItemHint
from server.pipeline.masks import mask_box
from server.pipeline.parallel import pool
from server.pipeline.window import Window

log = logging.getLogger(__name__)

OUTPUT_ORDER = ("boxes", "labels", "scores", "masks")
CLASS_SCORES = "class_scores"  # optional fifth output
BACKGROUND_NAMES = frozenset({"__background__", "background", "N/A", ""})
DEFAULT_SCORE_THRESHOLD = 0.5  # for a model whose metadata recommends none
# Objects with fewer mask pixels at rgb resolution are dropped (FOODVOL_MIN_AREA_PX).
DEFAULT_MIN_AREA_PX = 200
# The edge re-cut's seeds: below this probability a pixel is sure background to it
SEED_FLOOR = 0.1


@dataclass(frozen=True)
class _Candidate:
    label: str
    score: float
    box: tuple[float, float, float, float]
    mask: np.ndarray  # (H, W) bool
    area: int
    prob: np.ndarray  # (H, W) float32 mask probabilities, for the edge refinement
    class_scores: dict[str, float] | None = None  # label -> probability, when the model gives them


class OnnxSegmenter:
    """Load an ONNX instance segmenter once and segment rgb images with it.

    path : the .onnx file
    score_threshold : minimum score of a reported object (0..1); None = the model's own
        (metadata `score_threshold`), else DEFAULT_SCORE_THRESHOLD
    mask_threshold : probability at which a mask pixel belongs to the object (0..1)
    min_area_px : objects with fewer mask pixels (at rgb resolution) are dropped
    alternative_threshold : minimum score of an alternative class that a hint may select
    duplicate_iou : mask IoU at which two detections are taken as the same object
    labels : class names, index = class id; overrides the file's metadata and labels.json
    reference_classes : class names reported as references rather than food items
    intra_op_threads : onnxruntime intra-op threads (None = onnxruntime's default)
    refine_iterations : GrabCut iterations of the edge refinement of food masks (0 = off)
    reference_outline : regularise plate and bowl masks into whole dish outlines (step 7)
    rim_ellipses : add plates found as rim ellipses where the model found none (step 7)
    """

    def __init__(
        self,
        path: str | Path,
        score_threshold: float | None = None,
        mask_threshold: float = 0.5,
        min_area_px: int = DEFAULT_MIN_AREA_PX,
        *,
        alternative_threshold: float = 0.1,
        duplicate_iou: float = 0.6,
        labels: Sequence[str] | None = None,
        reference_classes: Collection[str] = REFERENCE_CLASSES,
        intra_op_threads: int | None = None,
        refine_iterations: int = 1,
        reference_outline: bool = True,
        rim_ellipses: bool = True,
    ) -> None:
        import onnxruntime as ort

        for name, value in (
            ("score_threshold", 0.0 if score_threshold is None else score_threshold),
            ("mask_threshold", mask_threshold),
            ("alternative_threshold", alternative_threshold),
            ("duplicate_iou", duplicate_iou),
        ):
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"{name} must be in 0..1, got {value}")
        if min_area_px < 0:
            raise ValueError(f"min_area_px must be >= 0, got {min_area_px}")
        if refine_iterations < 0:
            raise ValueError(f"refine_iterations must be >= 0, got {refine_iterations}")
        self.refine_iterations = int(refine_iterations)
        self.reference_outline = bool(reference_outline)
        self.rim_ellipses = bool(rim_ellipses)
        self.path = Path(path)
        if not self.path.is_file():
            raise ModelError(
                f"segmenter model {self.path} not found; set FOODVOL_MODEL_PATH to an ONNX file "
                "(the shipped one is models/foodseg.onnx)"
            )
        self.mask_threshold = float(mask_threshold)
        self.min_area_px = int(min_area_px)
        self.alternative_threshold = float(alternative_threshold)
        self.duplicate_iou = float(duplicate_iou)
        self.reference_classes = frozenset(reference_classes)

        options = ort.SessionOptions()
        # Spinning worker threads would burn the cores that concurrent captures need.
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        if intra_op_threads is not None:
            options.intra_op_num_threads = int(intra_op_threads)
        try:
            self._session = ort.InferenceSession(
                str(self.path), sess_options=options, providers=["CPUExecutionProvider"]
            )
        except Exception as exc:  # onnxruntime raises its own exception types
            raise ModelError(f"cannot load segmenter {self.path}: {exc}; is it a valid ONNX file?") from exc
        meta = self._session.get_modelmeta().custom_metadata_map
        self.metadata: dict[str, str] = dict(meta)
        self.labels: tuple[str, ...] = tuple(labels) if labels is not None else self._read_labels(meta)
        self.model_version: str = meta.get("model_version") or self._file_version()
        if score_threshold is not None:
            self.score_threshold, self.score_threshold_source = float(score_threshold), "caller"
        elif "score_threshold" in meta:
            self.score_threshold, self.score_threshold_source = (
                self._read_threshold(meta["score_threshold"]),
                "model metadata",
            )
        else:
            self.score_threshold, self.score_threshold_source = DEFAULT_SCORE_THRESHOLD, "default"

        self.score_floor = self._read_floor(meta.get("score_floor"))
        if min(self.score_threshold, self.alternative_threshold) < self.score_floor:
            log.warning(
                "segmenter %s leaves out detections scoring below %.3g in its graph, so thresholds below that "
                "(score %.3g, alternative %.3g) act as %.3g; re-export it with a lower --score-floor",
                self.path.name,
                self.score_floor,
                self.score_threshold,
                self.alternative_threshold,
                self.score_floor,
            )

        inputs = self._session.get_inputs()
        if len(inputs) != 1:
            raise ModelError(f"segmenter {self.path} has {len(inputs)} inputs; the contract is one `image` (3, H, W)")
        self._input_name = inputs[0].name
        shape = inputs[0].shape
        if len(shape) != 3:
            raise ModelError(f"segmenter input {self._input_name} has shape {shape}; the contract is (3, H, W)")
        self._fixed_hw = (shape[1], shape[2]) if all(isinstance(d, int) for d in shape[1:]) else None
        self._internal_hw = _internal_size(meta.get("input_size"))

        names = [o.name for o in self._session.get_outputs()]
        if len(names) < 4:
            raise ModelError(f"segmenter {self.path} has outputs {names}; the contract is boxes, labels, scores, masks")
        self._output_names = list(OUTPUT_ORDER) if set(OUTPUT_ORDER) <= set(names) else names[:4]
        if CLASS_SCORES in names:
            self._output_names.append(CLASS_SCORES)
        log.info(
            "segmenter %s loaded: %d classes, version %s, score threshold %.3g (%s)",
            self.path.name,
            len(self.labels),
            self.model_version,
            self.score_threshold,
            self.score_threshold_source,
        )

    def _read_threshold(self, text: str) -> float:
        return self._read_share(
            text,
            f"segmenter {self.path} has metadata score_threshold={text!r}; it must be a number in 0..1 "
            "(fix the file's metadata, or set FOODVOL_SCORE_THRESHOLD to override it)",
        )

    def _read_floor(self, text: str | None) -> float:
        """The metadata's `score_floor`: the graph leaves out detections scoring below it."""
        if text is None:
            return 0.0
        return self._read_share(
            text,
            f"score_floor {text!r} in the metadata of {self.path.name} is not a number in 0..1; "
            "re-export the model or remove the key",
        )

    @staticmethod
    def _read_share(text: str, error: str) -> float:
        """A metadata value that must be a number in 0..1; ModelError(error) otherwise."""
        try:
            value = float(text)
        except ValueError:
            value = float("nan")
        if not 0.0 <= value <= 1.0:
            raise ModelError(error)
        return value

    def _read_labels(self, meta: dict[str, str]) -> tuple[str, ...]:
        if "labels" in meta:
            source, text = f"the metadata of {self.path}", meta["labels"]
        else:
            beside = self.path.parent / "labels.json"
            if not beside.is_file():
                raise ModelError(
                    f"segmenter {self.path} has no `labels` metadata and no labels.json beside it; "
                    "write the class names as a JSON list (index = class id, 0 = background) "
                    f"to {beside}"
                )
            source, text = str(beside), beside.read_text()
        try:
            labels = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ModelError(
                f"labels in {source} are not valid JSON ({exc}); expected a JSON list of class names"
            ) from exc
        if not isinstance(labels, list) or not all(isinstance(x, str) for x in labels) or len(labels) < 2:
            raise ModelError(
                f"labels in {source} must be a JSON list of at least two class names (index = class id, 0 = background)"
            )
        return tuple(labels)

    def _file_version(self) -> str:
        digest = hashlib.sha256(self.path.read_bytes()).hexdigest()[:12]
        return f"{self.path.stem}-sha256:{digest}"

    def segment(self, rgb: np.ndarray, hints: tuple[ItemHint, ...] = ()) -> Segmentation:
        """Segment one image.

        rgb : (H, W, 3) uint8, RGB order
        hints : the client's item labels; they pick between classes the model found ambiguous
        Returns items (food) and references (plate, bowl), masks (H, W) bool at rgb resolution,
        boxes in rgb pixels, each group sorted by descending score.
        """
        rgb = np.asarray(rgb)
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise InvalidInput(f"segmenter input must be an (H, W, 3) uint8 RGB image, got {rgb.shape} {rgb.dtype}")
        return self._postprocess(self._run(rgb), rgb, hints)

    def segment_scored(self, rgb: np.ndarray, hints: tuple[ItemHint, ...] = ()) -> ScoredSegmentation:
        """`segment`, plus each food item's class scores (see ScoredSegmentation) and, when the
        hints name more items than it finds foods, as many of the best foods it scored below
        its threshold (score >= alternative_threshold, re-cut like the others) as a reserve."""
        return self.segment_started(rgb, hints, reserve_for=len(hints)).result()

    def segment_started(
        self, rgb: np.ndarray, hints: tuple[ItemHint, ...] = (), *, reserve_for: int = 0
    ) -> PendingSegmentation:
        """`segment_scored`, returned once the plates and bowls and the region the food can
        cover are known; the food masks' edge re-cuts go on on the pool's threads (OpenCV's
        GrabCut releases the GIL) until `result()` is asked for. reserve_for : the number of
        items named (0: no reserve)."""
        rgb = np.asarray(rgb)
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise InvalidInput(f"segmenter input must be an (H, W, 3) uint8 RGB image, got {rgb.shape} {rgb.dtype}")
        return self._postprocess_started(self._run(rgb), rgb, hints, reserve_for)

    def _postprocess(
        self, raw: tuple[np.ndarray, ...], rgb: np.ndarray, hints: tuple[ItemHint, ...] = ()
    ) -> Segmentation:
        """Steps 1-7 of the module docstring on the raw outputs of `_run` for `rgb` (H, W, 3) uint8."""
        return self._postprocess_started(raw, rgb, hints).result().segmentation

    def _postprocess_scored(
        self, raw: tuple[np.ndarray, ...], rgb: np.ndarray, hints: tuple[ItemHint, ...] = ()
    ) -> ScoredSegmentation:
        return self._postprocess_started(raw, rgb, hints).result()

    def _postprocess_started(
        self, raw: tuple[np.ndarray, ...], rgb: np.ndarray, hints: tuple[ItemHint, ...] = (), reserve_for: int = 0
    ) -> PendingSegmentation:
        """reserve_for : the number of items named; the reserve makes up the foods found to it."""
        # the dish rims depend on the image only: found on a pool thread meanwhile
        rims = pool().submit(find_ellipses, rgb) if self.rim_ellipses else None
        candidates = self._candidates(*raw, size=rgb.shape[:2])
        hint_labels = {hint.label for hint in hints if hint.label}
        groups = self._group(candidates)
        n_food = sum(1 for g in groups if g[0].label not in self.reference_classes)
        spare = self._spare(candidates, groups, reserve_for - n_food)
        spare_cuts = {
            k: pool().submit(refine_edges, rgb, c.prob, self.refine_iterations)
            for k, c in enumerate(spare)
            if self.refine_iterations
        }
        chosen = [self._resolve(group, hint_labels) for group in groups]
        cuts = self._start_refine(rgb, groups, chosen)
        food = [k for k, d in enumerate(chosen) if d.label not in self.reference_classes]
        refs = [d for d in chosen if d.label in self.reference_classes]
        if self.reference_outline:
            refs = [dataclasses.replace(d, mask=m, box=mask_box(m)) for d in refs for m in [regularise_outline(d.mask)]]
        if rims is not None:
            # Which rims hold food is asked of the model's own food masks: the re-cuts move their
            # edges by a few pixels, far less than the containment the rule asks for.
            _, coarse = exclusive_masks_indexed([(chosen[k], groups[k][0].prob) for k in food], self.min_area_px)
            refs = fill_missing_references(refs, rims.result(), [d.mask for d in coarse], rgb.shape[:2])
        refs = tuple(refs)
        reach = np.zeros(rgb.shape[:2], bool)
        for k in food:
            # a re-cut that fails or changes the area too much keeps the model's mask, which a
            # mask_threshold below the seed floor makes wider than the floor
            reach |= chosen[k].mask
            if k in cuts:
                reach |= groups[k][0].prob >= SEED_FLOOR

        def finish() -> ScoredSegmentation:
            refined = self._refined(groups, chosen, cuts)
            pairs = [(refined[k], groups[k]) for k in food]
            kept, items = exclusive_masks_indexed([(d, g[0].prob) for d, g in pairs], self.min_area_px)
            scores = tuple(_group_scores(pairs[k][1]) for k in kept)
            return ScoredSegmentation(
                Segmentation(items=tuple(items), references=refs, model_version=self.model_version),
                scores,
                self._reserve(spare, spare_cuts, items),
            )

        def cancel() -> None:
            for cut in [*cuts.values(), *spare_cuts.values()]:
                cut.cancel()

        return PendingSegmentation(references=refs, reach=reach, finish=finish, cancel=cancel)

    def _run(self, rgb: np.ndarray) -> tuple[np.ndarray, ...]:
        h, w = rgb.shape[:2]
        image = rgb
        # A graph that resizes to an internal size itself does it bilinearly, which aliases a large
        # image; area averaging here is how its training images were made smaller.
        target = self._fixed_hw or (
            self._internal_hw if self._internal_hw and h * w > np.prod(self._internal_hw) else None
        )
        if target is not None and target != (h, w):
            image = cv2.resize(rgb, (target[1], target[0]), interpolation=cv2.INTER_AREA)
        tensor = np.ascontiguousarray(image.transpose(2, 0, 1), dtype=np.float32)
        np.divide(tensor, np.float32(255.0), out=tensor)  # in place: one image-sized array less
        try:
            outputs = self._session.run(self._output_names, {self._input_name: tensor})
        except Exception as exc:
            raise ModelError(f"segmenter {self.path.name} failed on a {w}x{h} image: {exc}") from exc
        boxes, labels, scores, masks = outputs[:4]
        class_scores = np.asarray(outputs[4], dtype=np.float32) if len(outputs) > 4 else None
        boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
        labels = np.asarray(labels).reshape(-1).astype(np.int64)
        scores = np.asarray(scores, dtype=np.float64).reshape(-1)
        masks = np.asarray(masks, dtype=np.float32)
        n = len(scores)
        if len(boxes) != n or len(labels) != n or masks.shape[0] != n or masks.ndim != 4:
            raise ModelError(
                f"segmenter {self.path.name} broke the output contract: boxes {boxes.shape}, "
                f"labels {labels.shape}, scores {scores.shape}, masks {masks.shape}"
            )
        if n and (labels.min() < 0 or labels.max() >= len(self.labels)):
            raise ModelError(
                f"segmenter {self.path.name} returned class id {int(labels.max())} but has only "
                f"{len(self.labels)} label names; fix its `labels` metadata or labels.json"
            )
        if class_scores is not None and class_scores.shape != (n, len(self.labels)):
            raise ModelError(
                f"segmenter {self.path.name} returned class_scores {class_scores.shape}; "
                f"expected ({n}, {len(self.labels)}), one probability per label"
            )
        if image is not rgb:
            sy, sx = h / image.shape[0], w / image.shape[1]
            boxes = boxes * np.array([sx, sy, sx, sy])
        return boxes, labels, scores, masks[:, 0], class_scores

    def _candidates(
        self, boxes, labels, scores, masks, class_scores=None, size: tuple[int, int] = (0, 0)
    ) -> list[_Candidate]:
        h, w = size
        floor = min(self.score_threshold, self.alternative_threshold)
        out = []
        for i in np.argsort(-scores, kind="stable"):
            name = self.labels[labels[i]]
            if scores[i] < floor or name in BACKGROUND_NAMES:
                continue
            prob = masks[i]
            resized = prob.shape != (h, w)
            win = Window(0, h, 0, w, (h, w))
            if resized:  # a model that gives masks on a coarser grid (the shipped one) or at its fixed size
                prob, win = _upsampled(prob, (h, w), floor=min(self.mask_threshold, SEED_FLOOR))
            # Outside the upsampled window prob is 0, below a mask_threshold > 0 (which windows).
            inner = win.crop(prob) >= self.mask_threshold
            area = int(np.count_nonzero(inner))
            if area < max(self.min_area_px, 1):
                continue
            mask = win.paste(inner, False)
            if resized:
                bx0, by0, bx1, by1 = mask_box(inner)
                box = (bx0 + win.x0, by0 + win.y0, bx1 + win.x0, by1 + win.y0)
            else:
                x0, y0, x1, y1 = (float(v) for v in boxes[i])
                box = (min(max(x0, 0.0), w), min(max(y0, 0.0), h), min(max(x1, 0.0), w), min(max(y1, 0.0), h))
            named = None
            if class_scores is not None:
                named = {
                    self.labels[j]: float(class_scores[i, j])
                    for j in np.flatnonzero(class_scores[i] >= 0.01)
                    if self.labels[j] not in BACKGROUND_NAMES
                }
            out.append(_Candidate(name, float(scores[i]), box, mask, area, prob, named))
        return out

    def _group(self, candidates: list[_Candidate]) -> list[list[_Candidate]]:
        """Greedy grouping in score order; a group is led by a detection above score_threshold."""
        groups: list[list[_Candidate]] = []
        for cand in candidates:
            for group in groups:
                if _mask_iou(group[0], cand) >= self.duplicate_iou:
                    group.append(cand)
                    break
            else:
                if cand.score >= self.score_threshold:
                    groups.append([cand])
        return groups

    def _spare(self, candidates: list[_Candidate], groups: list[list[_Candidate]], n: int) -> list[_Candidate]:
        """Up to n food candidates below score_threshold, best first, that duplicate neither a
        kept group nor each other (the reserve's candidates)."""
        out: list[_Candidate] = []
        if n <= 0:
            return out
        leads = [g[0] for g in groups]
        for cand in candidates:
            if len(out) == n:
                break
            if cand.score >= self.score_threshold or cand.label in self.reference_classes:
                continue
            # a kept object's alternative classes duplicate its lead, so they are left out too
            if all(_mask_iou(o, cand) < self.duplicate_iou for o in leads + out):
                out.append(cand)
        return out

    def _reserve(self, spare: list[_Candidate], cuts: dict, items: Sequence[Detection]) -> tuple[Detection, ...]:
        """The spare candidates as detections: re-cut (when the cut kept a plausible area), off
        every food item's pixels, and at least min_area_px large."""
        if not spare:
            return ()
        taken = np.zeros(spare[0].mask.shape, bool)
        for d in items:
            taken |= d.mask
        out = []
        for k, c in enumerate(spare):
            refined = cuts[k].result() if k in cuts else None
            mask = (refined if _plausible_cut(refined, c.area) else c.mask) & ~taken
            if np.count_nonzero(mask) >= max(self.min_area_px, 1):
                taken |= mask
                out.append(Detection(label=c.label, score=c.score, box=mask_box(mask), mask=mask))
        return tuple(out)

    def _start_refine(self, rgb: np.ndarray, groups: list[list[_Candidate]], chosen: list[Detection]) -> dict:
        """Step 5 begun: each food mask's re-cut along the image's colours, submitted to the pool
        (side by side on the cores: OpenCV's GrabCut releases the GIL). {k: future}."""
        if not self.refine_iterations:
            return {}
        return {
            k: pool().submit(refine_edges, rgb, groups[k][0].prob, self.refine_iterations)
            for k, d in enumerate(chosen)
            if d.label not in self.reference_classes
        }

    def _refined(self, groups: list[list[_Candidate]], chosen: list[Detection], cuts: dict) -> list[Detection]:
        """Step 5 ended: the detections with the re-cut masks that kept a plausible area."""
        out = list(chosen)
        for k, cut in cuts.items():
            refined, lead = cut.result(), groups[k][0]
            if _plausible_cut(refined, lead.area):
                out[k] = dataclasses.replace(chosen[k], mask=refined, box=mask_box(refined))
        return out

    def _resolve(self, group: list[_Candidate], hint_labels: set[str]) -> Detection:
        lead = group[0]
        best = lead
        if hint_labels and lead.label not in hint_labels:
            is_ref = lead.label in self.reference_classes
            hinted = [
                c
                for c in group[1:]
                if c.label in hint_labels
                and c.score >= self.alternative_threshold
                and (c.label in self.reference_classes) == is_ref
            ]
            if hinted:
                best = hinted[0]
                log.debug("hint changed %s (%.2f) to %s (%.2f)", lead.label, lead.score, best.label, best.score)
            elif lead.class_scores and not is_ref:
                likely = [
                    (p, label)
                    for label, p in lead.class_scores.items()
                    if label in hint_labels and label not in self.reference_classes and p >= self.alternative_threshold
                ]
                if likely:
                    best = dataclasses.replace(lead, label=max(likely)[1])
                    log.debug("hint changed %s to %s (p %.2f)", lead.label, best.label, max(likely)[0])
        return Detection(label=best.label, score=best.score, box=lead.box, mask=lead.mask)


_LOGIT_CLIP = 1e-7  # float32 sigmoid reaches exactly 0 or 1 beyond about +-16.6


def _mask_iou(a: _Candidate, b: _Candidate) -> float:
    inter = int(np.count_nonzero(a.mask & b.mask))
    return inter / (a.area + b.area - inter)


def _plausible_cut(refined: np.ndarray | None, area: int) -> bool:
    """Whether an edge re-cut is kept: it keeps between half and 1.5 times the model's area
    (beyond that the cut failed)."""
    return refined is not None and 0.5 * area <= np.count_nonzero(refined) <= 1.5 * area


def upsample_probabilities(prob: np.ndarray, size: tuple[int, int], floor: float = 0.0) -> np.ndarray:
    """(h, w) float32 mask probabilities -> (H, W), interpolated bilinearly as logits: what a
    graph that upsamples its mask logits before the sigmoid (torchvision's, FoodSeg v4) gives,
    so a model that leaves the resize to the caller gets the same masks. Interpolating the
    probabilities instead widens every edge's soft band, which moves the 0.1 and 0.95 levels
    the edge re-cut is seeded from.

    floor : probabilities below it may come out as 0. On a grid that divides the image, only
    the cells near those of at least half the floor are resized (bilinear weights depend on
    the output pixel's offset within its cell, so a window aligned to cells gives the same
    values); every other output pixel mixes logits below the floor's and stays below it."""
    return _upsampled(prob, size, floor)[0]


def _upsampled(prob: np.ndarray, size: tuple[int, int], floor: float = 0.0) -> tuple[np.ndarray, Window]:
    """upsample_probabilities, and the window of the output outside which it is 0."""
    h, w = prob.shape
    sy, sx = size[0] // h, size[1] // w
    if floor <= 0.0 or (sy * h, sx * w) != tuple(size):
        return _sigmoid_resized(prob, size), Window(0, size[0], 0, size[1], tuple(size))
    near = prob >= 0.5 * floor
    out = np.zeros(size, np.float32)
    if not near.any():
        return out, Window(0, 0, 0, 0, tuple(size))
    rows, cols = np.flatnonzero(near.any(axis=1)), np.flatnonzero(near.any(axis=0))
    pad = 2  # cells; the window's outermost output cells (clamped at its edge) are dropped
    r0, r1 = max(0, rows[0] - pad), min(h, rows[-1] + 1 + pad)
    c0, c1 = max(0, cols[0] - pad), min(w, cols[-1] + 1 + pad)
    up = _sigmoid_resized(
        prob[r0:r1, c0:c1], ((r1 - r0) * sy, (c1 - c0) * sx), crop=(r0 > 0, r1 < h, c0 > 0, c1 < w), cell=(sy, sx)
    )
    y0, x0 = (r0 + (r0 > 0)) * sy, (c0 + (c0 > 0)) * sx
    out[y0 : y0 + up.shape[0], x0 : x0 + up.shape[1]] = up
    return out, Window(y0, y0 + up.shape[0], x0, x0 + up.shape[1], tuple(size))


def _sigmoid_resized(
    prob: np.ndarray,
    size: tuple[int, int],
    crop: tuple[bool, bool, bool, bool] = (False,) * 4,
    cell: tuple[int, int] = (1, 1),
) -> np.ndarray:
    """The sigmoid of the bilinearly resized logits of (h, w) probabilities, without the output
    cells (cell = (rows, cols) pixels) along the edges that `crop` (top, bottom, left, right) says
    were cut from a larger grid."""
    p = np.clip(prob.astype(np.float32), _LOGIT_CLIP, 1.0 - _LOGIT_CLIP)
    logit = np.log(p / (1.0 - p))
    up = cv2.resize(logit, (size[1], size[0]), interpolation=cv2.INTER_LINEAR)
    top, bottom, left, right = crop
    out = -up[top * cell[0] : size[0] - bottom * cell[0], left * cell[1] : size[1] - right * cell[1]]
    # 1 / (1 + exp(-up)), in place on the one new array
    cv2.exp(out, dst=out)
    np.add(out, 1.0, out=out)
    return np.divide(1.0, out, out=out)


def _internal_size(text: str | None) -> tuple[int, int] | None:
    """The metadata's `input_size` "[H, W]" (the size the graph resizes any image to), or None."""
    try:
        h, w = (int(v) for v in json.loads(text))
    except (TypeError, ValueError):
        return None
    return (h, w) if h > 0 and w > 0 else None


def refine_edges(rgb: np.ndarray, prob: np.ndarray, iterations: int, margin_px: int = 12) -> np.ndarray | None:
    """Re-cut one object's mask along the image's colours with GrabCut, on a crop around it.

    rgb : (H, W, 3) uint8 RGB; prob : (H, W) float32 mask probabilities of the object
    margin_px : crop margin beyond the pixels of probability >= 0.1 (background colour samples)
    Returns the (H, W) bool mask, or None when the probabilities give no sure object or no sure
    background to learn the two colour models from.
    """
    h, w = prob.shape
    bx0, by0, bx1, by1 = (int(v) for v in mask_box(prob >= SEED_FLOOR))
    if bx1 == 0:
        return None
    y0, y1 = max(0, by0 - margin_px), min(h, by1 + margin_px)
    x0, x1 = max(0, bx0 - margin_px), min(w, bx1 + margin_px)
    p = prob[y0:y1, x0:x1]
    seeds = np.full(p.shape, cv2.GC_BGD, np.uint8)
    seeds[p >= SEED_FLOOR] = cv2.GC_PR_BGD
    seeds[p >= 0.5] = cv2.GC_PR_FGD
    seeds[p >= 0.95] = cv2.GC_FGD
    if not (seeds == cv2.GC_FGD).any() or not (seeds == cv2.GC_BGD).any():
        return None
    crop = np.ascontiguousarray(rgb[y0:y1, x0:x1, ::-1])  # GrabCut's colour models do not care, but it expects BGR
    cv2.setRNGSeed(0)  # GrabCut's k-means starts from random centres: the same capture cuts the same each time
    cv2.grabCut(crop, seeds, None, np.zeros((1, 65)), np.zeros((1, 65)), iterations, cv2.GC_INIT_WITH_MASK)
    out = np.zeros((h, w), bool)
    out[y0:y1, x0:x1] = (seeds == cv2.GC_FGD) | (seeds == cv2.GC_PR_FGD)
    return out


def exclusive_masks(detections: Sequence[tuple[Detection, np.ndarray]], min_area_px: int = 1) -> list[Detection]:
    """Food detections with overlaps resolved: each pixel in two or more masks stays only in the
    mask whose probability (the (H, W) array paired with each detection) is highest there. A
    detection left with fewer than min_area_px pixels is dropped."""
    return exclusive_masks_indexed(detections, min_area_px)[1]


def exclusive_masks_indexed(
    detections: Sequence[tuple[Detection, np.ndarray]], min_area_px: int = 1
) -> tuple[list[int], list[Detection]]:
    """exclusive_masks, also returning the input index of each detection kept."""
    everything = list(range(len(detections))), [d for d, _ in detections]
    if len(detections) < 2:
        return everything
    # Shared pixels lie where two masks' boxes meet: the owners are found on the box around those meetings.
    meet = _box_of_overlaps([mask_box(d.mask) for d, _ in detections])
    if meet is None:
        return everything
    x0, y0, x1, y1 = meet
    masks = np.stack([d.mask[y0:y1, x0:x1] for d, _ in detections])
    shared = masks.sum(axis=0) > 1
    if not shared.any():
        return everything
    probs = np.stack([p[y0:y1, x0:x1] for _, p in detections])
    owner = np.argmax(np.where(masks, probs, -np.inf), axis=0)
    kept, out = [], []
    for k, (d, _) in enumerate(detections):
        lost = masks[k] & shared & (owner != k)
        n_lost = np.count_nonzero(lost)
        if np.count_nonzero(d.mask) - n_lost >= max(min_area_px, 1):
            kept.append(k)
            if n_lost:
                m = d.mask.copy()
                m[y0:y1, x0:x1] &= ~lost
                d = dataclasses.replace(d, mask=m, box=mask_box(m))
            out.append(d)
    return kept, out


def _box_of_overlaps(boxes: Sequence[tuple[float, float, float, float]]) -> tuple[int, int, int, int] | None:
    """(x0, y0, x1, y1) pixels enclosing where any two of the boxes (mask_box's) meet, or None."""
    meets = []
    for i, a in enumerate(boxes):
        for b in boxes[i + 1 :]:
            x0, y0, x1, y1 = max(a[0], b[0]), max(a[1], b[1]), min(a[2], b[2]), min(a[3], b[3])
            if x0 < x1 and y0 < y1:
                meets.append((x0, y0, x1, y1))
    if not meets:
        return None
    x0, y0, _, _ = np.min(meets, axis=0)
    _, _, x1, y1 = np.max(meets, axis=0)
    return int(x0), int(y0), int(x1), int(y1)


def _group_scores(group: list[_Candidate]) -> dict[str, float]:
    """Class scores of one object: the model's probabilities if it gives them, else the best
    score of each class among the object's duplicate detections."""
    if group[0].class_scores:
        return dict(group[0].class_scores)
    out: dict[str, float] = {}
    for c in group:
        out[c.label] = max(out.get(c.label, 0.0), c.score)
    return out
