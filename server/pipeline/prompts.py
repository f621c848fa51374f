"""The participant's words and taps decide what each item is; the segmenter only finds them.

Two pure helpers for the pipeline (numpy/OpenCV only):

`mask_from_prompt(rgb, point=None, box=None, probabilities=None)`: the mask of the one item a
participant pointed at (a tap, or a box dragged around it), for when the segmenter did not
report it. With the model's per-instance probability maps it takes the instance most probable
at the tap; otherwise OpenCV's GrabCut cuts the item out of its surroundings by colour, seeded
by the box (outside = background) or by a disc around the tap (sure food near the tap, sure
background far from it). The mask is the connected region holding the tap (or the box's
centre); None when nothing sensible comes out.

`assign_named_items(named, scored, rgb)`: the segmenter's food instances matched to the
participant's named items, in this order of evidence:
    1. an item with a point gets the instance whose mask holds the point, or else a mask cut
       from the prompt (source "prompt"); an instance holding the taps of several items (the
       segmenter merged touching foods) is split between them along the image's colour edges
       (watershed from the taps; source "point"). Then every tapped item's mask is re-cut
       around its tap (server.pipeline.tap_cut): a partial instance grows to the food's
       colour edges, a portion's separate pieces join it, the other taps, the plates' rims
       and the items named by a box (step 2) bound it, an instance nobody tapped that the cut
       covers for the most part is taken as a fragment of it, and pixels two cuts claim are
       shared along colour edges;
    2. an item with a box gets the instance that best fills the box (IoU of the mask's box with
       it >= 0.3), or else a mask cut from the box;
    3. the rest, together (Hungarian assignment on the class scores): an item naming a food
       the model knows gets the instance most probable for that food (source "class", needs
       probability >= min_probability); an item naming any other food (free text, a nutrient
       table row) gets the one instance the model calls generic "food" (or cannot name) when
       there is exactly one such item and one such instance, and otherwise none: several
       unnamed foods cannot be told apart without a tap;
    3c. the items still without an instance whose names say a colour (server.pipeline.appearance:
       rice is white, broccoli green) get the instance of that colour, when one pairing of
       names and instances is clearly better than any other (source "appearance"), among the
       instances found and the foods the model scored below its threshold; two foods
       of one colour stay apart; a named food of a colour no instance shows, when the plates
       and bowls found hold one region of that colour no instance covers and no other named
       food still unfound is of that colour, is cut there as if tapped at its middle (source
       "appearance");
    4. when exactly one named item and one instance are left, they are paired by elimination
       (source "elimination", flagged so the pipeline can say so).
Nothing is relabelled silently: every assignment says its source and probability, an item
with no instance is returned in `unassigned` with a warning that says how to recapture, and
instances no item claimed are returned as `unclaimed` (foods the participant did not name).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.optimize import linear_sum_assignment

from core.food_classes import GENERIC_FOOD
from server.pipeline.appearance import colour_distance, colour_region, expected_colours, instance_colour
from server.pipeline.detections import Detection
from server.pipeline.masks import mask_box
from server.pipeline.tap_cut import cut_at_tap, grabcut, others_mask, pixel_at, rim_band, share_contested

Point = tuple[float, float]
Box = tuple[float, float, float, float]

# CIELAB units (appearance.colour_distance): a food's colour under other light and cooking stays
# within COLOUR_MAX_DISTANCE of the table's; a pairing by colour needs every other pairing to be
# COLOUR_MARGIN worse, several times the difference the eye can just see.
COLOUR_MAX_DISTANCE = 40.0
COLOUR_MARGIN = 12.0
# A single pixel's colour is noisier than an instance's median, and a region found by colour
# alone has nothing else to confirm it: its pixels must lie closer to the food's colour.
REGION_MAX_DISTANCE = 25.0


@dataclass(frozen=True)
class NamedItem:
    """One item as the participant named it.

    index : the item's position in the capture's `items` list
    label : the segmenter class it names, when it names one (e.g. "rice"), else None
    name : what to call it in messages (the label, the food's description, the free text)
    point : (x, y) rgb pixels of a tap on the food, or None
    box : (x0, y0, x1, y1) rgb pixels around the food, or None
    """

    index: int
    label: str | None = None
    name: str = ""
    point: Point | None = None
    box: Box | None = None


@dataclass(frozen=True)
class Assigned:
    """A named item and the mask it gets.

    detection : the segmenter's instance (or the prompt's cut, label = the named item's label
        or GENERIC_FOOD); detection_index : its index in the segmentation's items, None for a cut
    source : "point", "box", "prompt", "class", "appearance" or "elimination"
    probability : the model's probability for the named food on that instance (class), 1.0
        for a tap inside its mask, NaN where no probability applies (prompt cut, appearance, elimination)
    """

    item: NamedItem
    detection: Detection
    detection_index: int | None
    source: str
    probability: float


@dataclass(frozen=True)
class Unassigned:
    item: NamedItem
    warning: str


@dataclass(frozen=True)
class Assignment:
    """assigned : in the order of `named`; unassigned : named items without a mask;
    unclaimed : indices of segmenter items no named item took (reported as the segmenter's own)."""

    assigned: tuple[Assigned, ...]
    unassigned: tuple[Unassigned, ...] = ()
    unclaimed: tuple[int, ...] = ()
    warnings: tuple[str, ...] = field(default=())


# ---------------------------------------------------------------------------- prompts


def _in_image(point, w: int, h: int) -> bool:
    """Whether a point lies on a w x h image: pixel 0 starts at -0.5 (pixel centres are at
    integers; a tap on the first column scaled to the working resolution can land there), and
    the API accepts up to w, the last pixel's outer half."""
    x, y = (float(v) for v in point)
    return -0.5 <= x < w and -0.5 <= y < h


def _check_point(point, w: int, h: int) -> tuple[int, int]:
    if not _in_image(point, w, h):
        x, y = (float(v) for v in point)
        raise ValueError(f"point ({x:g}, {y:g}) is outside the {w}x{h} image; give rgb pixel coordinates")
    return pixel_at(point, (h, w))


def _check_box(box, w: int, h: int) -> tuple[int, int, int, int]:
    x0, y0, x1, y1 = (float(v) for v in box)
    x0, x1 = sorted((max(0.0, x0), min(float(w), x1)))
    y0, y1 = sorted((max(0.0, y0), min(float(h), y1)))
    if x1 - x0 < 4 or y1 - y0 < 4:
        raise ValueError(f"box {tuple(box)} covers less than 4x4 pixels of the {w}x{h} image; draw it around the food")
    return int(x0), int(y0), int(np.ceil(x1)), int(np.ceil(y1))


def _component_at(mask: np.ndarray, x: int, y: int) -> np.ndarray | None:
    n, lab = cv2.connectedComponents(mask.astype(np.uint8))
    if lab[y, x] == 0:
        return None
    return lab == lab[y, x]


def _flood_region(rgb: np.ndarray, px: tuple[int, int], within: np.ndarray) -> np.ndarray | None:
    """The colour-coherent region around a tap (OpenCV flood fill on the lightly blurred Lab
    image, within 25 of the tap's lightness and 12 of its colour: a fixed range, since a
    step-by-step one creeps across a blurred edge), or None when it is tiny (a textured food)
    or leaks beyond `within` (the food's colour runs into the plate's)."""
    h, w = rgb.shape[:2]
    lab = cv2.cvtColor(cv2.GaussianBlur(rgb, (0, 0), 1.0), cv2.COLOR_RGB2LAB)
    mask = np.zeros((h + 2, w + 2), np.uint8)
    flags = 4 | cv2.FLOODFILL_MASK_ONLY | cv2.FLOODFILL_FIXED_RANGE | (1 << 8)
    cv2.floodFill(lab, mask, px, (0, 0, 0), (25, 12, 12), (25, 12, 12), flags)
    region = mask[1:-1, 1:-1] > 0
    if region.sum() < 30 or (region & ~within).any():
        return None
    return region


def mask_from_prompt(
    rgb: np.ndarray,
    point: Point | None = None,
    box: Box | None = None,
    probabilities: np.ndarray | None = None,
    *,
    radius_frac: float = 0.12,
    iterations: int = 4,
    min_area_px: int = 50,
    max_px: int = 40000,
) -> np.ndarray | None:
    """The (H, W) bool mask of the item at a tap and/or inside a box, or None.

    rgb : (H, W, 3) uint8 RGB
    point : (x, y) pixels of a tap on the item; box : (x0, y0, x1, y1) pixels around it
    probabilities : optional (K, H, W) float32 per-instance mask probabilities (the model's
        raw masks); the instance most probable at the point (>= 0.5) is taken when one is
    radius_frac : a tap without a box cuts within a disc of this share of the image's shorter
        side (sure food within a sixth of it, sure background beyond 2.5 times it)
    max_px : GrabCut runs on the seeds' extent scaled down to at most this many pixels
    Raises ValueError when neither point nor box is given or they are outside the image.
    """
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"rgb must be an (H, W, 3) uint8 image, got {rgb.shape} {rgb.dtype}")
    h, w = rgb.shape[:2]
    if point is None and box is None:
        raise ValueError("give a point (a tap on the food) or a box around it")
    px = _check_point(point, w, h) if point is not None else None
    bx = _check_box(box, w, h) if box is not None else None
    if px is None:
        px = ((bx[0] + bx[2]) // 2, (bx[1] + bx[3]) // 2)
    if probabilities is not None and point is not None:
        probs = np.asarray(probabilities, dtype=np.float32)
        if probs.ndim != 3 or probs.shape[1:] != (h, w):
            raise ValueError(f"probabilities must be (K, {h}, {w}), got {probs.shape}")
        if len(probs):
            k = int(np.argmax(probs[:, px[1], px[0]]))
            if probs[k, px[1], px[0]] >= 0.5:
                m = _component_at(probs[k] >= 0.5, *px)
                if m is not None and m.sum() >= min_area_px:
                    return m
    seeds = np.full((h, w), cv2.GC_BGD, np.uint8)
    yy, xx = np.mgrid[0:h, 0:w]
    prior = None
    if bx is not None:
        x0, y0, x1, y1 = bx
        seeds[y0:y1, x0:x1] = cv2.GC_PR_FGD
        if point is not None:
            r = max(2, int(0.15 * min(x1 - x0, y1 - y0)))
            seeds[(xx - px[0]) ** 2 + (yy - px[1]) ** 2 <= r * r] = cv2.GC_FGD
    else:
        r = radius_frac * min(h, w)
        d2 = (xx - px[0]) ** 2 + (yy - px[1]) ** 2
        seeds[d2 <= (2.5 * r) ** 2] = cv2.GC_PR_BGD
        region = _flood_region(rgb, px, d2 <= (2.5 * r) ** 2)
        if region is not None:  # the item's extent from its colour: probably food there and just around it
            prior = cv2.dilate(region.astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
            seeds[prior] = cv2.GC_PR_FGD
            seeds[cv2.erode(region.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0] = cv2.GC_FGD
        else:
            prior = d2 <= r * r
            seeds[prior] = cv2.GC_PR_FGD
        seeds[d2 <= (r / 6) ** 2] = cv2.GC_FGD
    # GrabCut on the seeds' extent and a margin of sure background around it (its colour samples)
    ys, xs = np.nonzero(seeds != cv2.GC_BGD)
    margin = max(8, (ys.max() - ys.min() + xs.max() - xs.min()) // 8)
    cy0, cy1 = max(0, ys.min() - margin), min(h, ys.max() + margin + 1)
    cx0, cx1 = max(0, xs.min() - margin), min(w, xs.max() + margin + 1)
    sub = seeds[cy0:cy1, cx0:cx1].copy()
    if not (sub == cv2.GC_BGD).any():  # GrabCut needs background samples: the crop's border
        sub[[0, -1], :] = cv2.GC_BGD
        sub[:, [0, -1]] = cv2.GC_BGD
    cut, _ = grabcut(rgb[cy0:cy1, cx0:cx1], sub, iterations, max_px=max_px)
    seeds = np.full((h, w), cv2.GC_BGD, np.uint8)
    seeds[cy0:cy1, cx0:cx1] = np.where(cut, cv2.GC_PR_FGD, cv2.GC_BGD)
    fg = (seeds == cv2.GC_FGD) | (seeds == cv2.GC_PR_FGD)
    if bx is None and prior is not None and fg.sum() > 2 * prior.sum():
        # GrabCut ran into the plate or the table (their colours overlap the food's): keep the
        # cut within the extent the tap's prior gave the food
        fg &= prior
    fg = cv2.morphologyEx(fg.astype(np.uint8), cv2.MORPH_OPEN, np.ones((3, 3), np.uint8)).astype(bool)
    m = _component_at(fg, *px)
    if m is None or m.sum() < min_area_px:
        return None
    return m


def split_between_taps(rgb: np.ndarray, mask: np.ndarray, points: Sequence[Point]) -> list[np.ndarray]:
    """A mask holding the taps of several items, split between them: each pixel goes to the tap
    its colour region grows from (OpenCV's watershed on the rgb, seeded by a small disc at each
    tap and by everything outside the mask as background). One (H, W) bool mask per point, in
    order; together they cover the mask's pixels that the watershed reaches."""
    h, w = mask.shape
    markers = np.where(mask, 0, 1).astype(np.int32)
    yy, xx = np.mgrid[0:h, 0:w]
    r = max(2, int(0.2 * np.sqrt(mask.sum() / max(len(points), 1) / np.pi)))
    for k, p in enumerate(points):
        x, y = pixel_at(p, mask.shape)
        markers[((xx - x) ** 2 + (yy - y) ** 2 <= r * r) & mask] = 2 + k
    cv2.watershed(np.ascontiguousarray(rgb[..., ::-1]), markers)
    return [(markers == 2 + k) & mask for k in range(len(points))]


# ---------------------------------------------------------------------------- assignment


def _recut_tapped(
    rgb: np.ndarray,
    named: Sequence[NamedItem],
    items: Sequence[Detection],
    result: dict[int, Assigned],
    taken: set[int],
    references: Sequence[np.ndarray],
) -> None:
    """Each tapped item's mask (its instance, its share of a split one, or its prompt cut)
    re-cut from the image around its tap (tap_cut.cut_at_tap). The other taps, the plates'
    rims and the masks of the items already assigned otherwise (by a box) are background, and
    the cuts never keep those items' pixels; the other tapped items' masks and the instances no
    item took are contested ground. An untaken instance that the cuts cover for the most part
    is a fragment of the tapped food and is taken with it; any other keeps its pixels (a food
    nobody named). Pixels two cuts claim are shared along colour edges
    (tap_cut.share_contested). `result` and `taken` are updated in place; masks stay exclusive."""
    tapped = [it for it in named if it.point is not None and it.index in result]
    if not tapped:
        return
    shape = rgb.shape[:2]
    free = [k for k in range(len(items)) if k not in taken]
    before = [result[it.index].detection.mask for it in tapped]
    recut = {it.index for it in tapped}
    fixed = [a.detection.mask for i, a in result.items() if i not in recut]  # another item's by the participant's word
    fixed_any = np.logical_or.reduce(fixed) if fixed else np.zeros(shape, bool)
    rim = np.logical_or.reduce([rim_band(r) for r in references if np.asarray(r).any()] or [np.zeros(shape, bool)])
    cuts = []
    for i, it in enumerate(tapped):
        points = [o.point for o in named if o.point is not None and o.index != it.index]
        held = [m for j, m in enumerate(before) if j != i] + [items[k].mask for k in free]
        contested = np.logical_or.reduce(held) if held else np.zeros(shape, bool)
        m = cut_at_tap(rgb, it.point, before[i], others_mask(shape, fixed, points), contested, rim)
        cuts.append((before[i] if m is None else m) & ~fixed_any)
    cut_any = np.logical_or.reduce(cuts)
    for k in free:
        inst = items[k].mask
        if (inst & cut_any).sum() >= 0.5 * inst.sum():
            taken.add(k)
        else:
            cuts = [c & ~inst for c in cuts]
    for it, m, old in zip(tapped, share_contested(rgb, cuts), before):
        if m.sum() < 50 or not _holds(m, it.point) or np.array_equal(m, old):
            continue
        a = result[it.index]
        result[it.index] = dataclasses.replace(a, detection=dataclasses.replace(a.detection, mask=m, box=mask_box(m)))


def _box_iou(a: Box, b: Box) -> float:
    x0, y0, x1, y1 = max(a[0], b[0]), max(a[1], b[1]), min(a[2], b[2]), min(a[3], b[3])
    inter = max(0.0, x1 - x0) * max(0.0, y1 - y0)
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def _tapped_instance(items: Sequence[Detection], point: Point, fingertip: float = 0.025) -> int | None:
    """The instance a tap is on: the one holding the tapped pixel, unless that pixel is on a
    detached stray part of it (its connected part there under half of it) and another instance
    covers more of the fingertip around the tap (a disc of `fingertip` times the image's
    shorter side), as where a neighbour's mask spilled a blob into the tapped food. None when
    no instance holds the pixel."""
    if not items:
        return None
    h, w = items[0].mask.shape
    if not _in_image(point, w, h):
        return None
    x, y = pixel_at(point, (h, w))
    at = [k for k, d in enumerate(items) if d.mask[y, x]]
    if not at:
        return None
    k0 = at[0]
    part = _component_at(items[k0].mask, x, y)
    if part is None or 2 * np.count_nonzero(part) >= np.count_nonzero(items[k0].mask):
        return k0
    r = fingertip * min(h, w)
    ri = int(np.ceil(r))
    y0, y1, x0, x1 = max(0, y - ri), min(h, y + ri + 1), max(0, x - ri), min(w, x + ri + 1)
    yy, xx = np.mgrid[y0:y1, x0:x1]
    near = (xx - x) ** 2 + (yy - y) ** 2 <= r * r
    counts = [int(np.count_nonzero(d.mask[y0:y1, x0:x1] & near)) for d in items]
    best = int(np.argmax(counts))
    return best if counts[best] > counts[k0] else k0


def _holds(mask: np.ndarray, point: Point) -> bool:
    if not _in_image(point, mask.shape[1], mask.shape[0]):
        return False
    x, y = pixel_at(point, mask.shape)
    return bool(mask[y, x])


def _by_colour(
    named: Sequence[NamedItem],
    free: Sequence[tuple[int, Detection]],
    rgb: np.ndarray,
    *,
    max_distance: float = COLOUR_MAX_DISTANCE,
    margin: float = COLOUR_MARGIN,
) -> list[tuple[NamedItem, int]]:
    """Named items paired with free instances by colour (server.pipeline.appearance): the pairs of
    the assignment of least total colour distance whose distance is under max_distance and for
    which forbidding that one pair costs every other assignment at least `margin` more (a
    distance counts at most max_distance, what leaving the item unpaired costs).
    An item whose name says no colour could be any of the instances: it is counted as at no
    distance from each (and never paired), so a coloured name only gets an instance when the
    colourless items can do without it. Two foods of one colour are never told apart; two
    items of the same food share its instances out between them."""
    expected = [(it, expected_colours(it.name or it.label)) for it in named]
    wanted = [(it, c) for it, c in expected if c is not None]
    seen = [(k, c) for k, d in free if (c := instance_colour(rgb, d.mask)) is not None]
    if not wanted or not seen:
        return []
    n_any = len(expected) - len(wanted)
    distance = np.array([[colour_distance(e, c) for _, c in seen] for _, e in wanted] + [[0.0] * len(seen)] * n_any)
    # A pair farther than max_distance is no pair: it costs what leaving the item unpaired costs,
    # so how far two names of one colour are from some other instance cannot decide between them.
    cost = np.minimum(distance, max_distance)
    rows, cols = linear_sum_assignment(cost)
    best = cost[rows, cols].sum()
    sure = []
    food = [_same_food(it) for it, _ in wanted]
    for i, j in zip(rows, cols):
        if i >= len(wanted) or distance[i, j] >= max_distance:
            continue
        # The pair forbidden (item i is left unpaired at most), and so is giving instance j to
        # another item of the same food: which of two "rice" items takes which rice is the same answer.
        without = cost.copy()
        without[[r for r in range(len(wanted)) if food[r] == food[i]], j] = max_distance
        r2, c2 = linear_sum_assignment(without)
        if without[r2, c2].sum() - best >= margin:
            sure.append((wanted[i][0], seen[j][0]))
    return sure


def _same_food(item: NamedItem) -> tuple[str, str]:
    """What makes two named items the same food (their words, case and spaces aside)."""
    return ((item.label or "").strip().lower(), " ".join((item.name or "").lower().split()))


def _recapture(item: NamedItem, why: str) -> str:
    name = item.name or item.label or f"item {item.index}"
    return (
        f"item {item.index} ({name}) was not found {why}: tap it in the photo (`point`) or draw a `box` around it, "
        "or retake the photo from above with the whole plate in view and the food uncovered"
    )


def assign_named_items(
    named: Sequence[NamedItem],
    items: Sequence[Detection],
    class_scores: Sequence[Mapping[str, float]] | None = None,
    rgb: np.ndarray | None = None,
    *,
    known_labels: frozenset[str] | set[str] = frozenset(),
    min_probability: float = 0.1,
    probabilities: np.ndarray | None = None,
    references: Sequence[np.ndarray] = (),
    reserve: Sequence[Detection] = (),
) -> Assignment:
    """Match the segmenter's food items to the participant's named items (module docstring).

    named : the capture's named items; items : the segmenter's food detections (masks (H, W)
        bool, exclusive); class_scores : one label -> score mapping per item (e.g.
        OnnxSegmenter.segment_scored's item_class_scores); None = each item's own label at its score
    rgb : (H, W, 3) uint8, needed to cut a mask from a point or box prompt (None: no cuts)
    known_labels : the segmenter's food classes; a named label outside them is matched as
        any food (the generic label or an instance the model cannot name)
    min_probability : smallest class probability that pairs an item by class
    probabilities : optional (K, H, W) float32 raw instance probabilities for prompt cuts
    references : (H, W) bool masks of the plates and bowls found; their rim bands are known
        not to be food when a tapped item is re-cut, and a named food the segmenter missed is
        looked for on them by its colour
    reserve : foods the segmenter scored below its threshold (ScoredSegmentation.reserve),
        masks exclusive of `items`; a named item may claim one by its colour (step 3c) only
    """
    if class_scores is None:
        class_scores = [{d.label: d.score} for d in items]
    if len(class_scores) != len(items):
        raise ValueError(f"{len(class_scores)} class-score rows for {len(items)} items; give one per item")
    taken: set[int] = set()
    result: dict[int, Assigned] = {}
    missing: list[Unassigned] = []
    shape = items[0].mask.shape if items else (rgb.shape[:2] if rgb is not None else None)

    def claimed() -> list[np.ndarray]:
        """The masks no later cut or claim may take: the foods the segmenter found and every
        item's mask so far (a tapped item's re-cut may reach past its instance)."""
        return [d.mask for d in items] + [a.detection.mask for a in result.values()]

    def prompt_cut(item: NamedItem, point: Point | None = None) -> np.ndarray | None:
        """A mask cut at the item's prompt (or at `point`, where its colour was found), or None."""
        if rgb is None:
            return None
        at = item.point if point is None else point
        m = mask_from_prompt(rgb, point=at, box=item.box, probabilities=probabilities)
        if m is None:
            return None
        return unclaimed(m)

    def unclaimed(m: np.ndarray) -> np.ndarray | None:
        """A new mask without the pixels of a food the segmenter found or an item assigned
        before (masks stay exclusive), or None when under 50 pixels are left."""
        m = m.copy()
        for taken_mask in claimed():
            m &= ~taken_mask
        return m if m.sum() >= 50 else None

    def assign_cut(item: NamedItem, m: np.ndarray, source: str, score: float = float("nan")) -> None:
        det = Detection(label=item.label or GENERIC_FOOD, score=score, box=mask_box(m), mask=m)
        result[item.index] = Assigned(item, det, None, source, float("nan"))

    def waiting() -> list[NamedItem]:
        """The items with no mask yet and no tap or box (those were dealt with in steps 1-2)."""
        return [it for it in named if it.index not in result and it.point is None and it.box is None]

    def cut(item: NamedItem, source: str) -> bool:
        m = prompt_cut(item)
        if m is not None:
            assign_cut(item, m, source)
        return m is not None

    # 1-2: prompts; an instance holding several items' taps is split between them first
    items = list(items)
    on = [None if it.point is None else _tapped_instance(items, it.point) for it in named]  # each tap's instance
    if rgb is not None:
        for k, d in enumerate(items):
            tapped = [it for it, hit in zip(named, on) if it.point is not None and hit == k]
            if len(tapped) > 1:
                parts = split_between_taps(rgb, d.mask, [it.point for it in tapped])
                for it, part in zip(tapped, parts):
                    if part.sum() >= 50:
                        split = Detection(label=d.label, score=d.score, box=mask_box(part), mask=part)
                        result[it.index] = Assigned(it, split, k, "point", 1.0)
                taken.add(k)
    for item, hit in zip(named, on):
        if item.index in result:
            continue
        if item.point is None and item.box is None:
            continue
        if item.point is not None and shape is not None:
            if not _in_image(item.point, shape[1], shape[0]):
                raise ValueError(f"item {item.index}: point {item.point} is outside the {shape[1]}x{shape[0]} image")
            if hit is not None and hit not in taken:
                taken.add(hit)
                result[item.index] = Assigned(item, items[hit], hit, "point", 1.0)
                continue
        elif item.box is not None:
            ious = [(_box_iou(d.box, item.box), k) for k, d in enumerate(items) if k not in taken]
            if ious and max(ious)[0] >= 0.3:
                k = max(ious)[1]
                taken.add(k)
                result[item.index] = Assigned(item, items[k], k, "box", float("nan"))
                continue
        if not cut(item, "prompt"):
            missing.append(Unassigned(item, _recapture(item, "at the point or box given")))

    if rgb is not None:
        _recut_tapped(rgb, named, items, result, taken, references)

    # 3a: items naming a food the model knows, by its probability (Hungarian over them all)
    rest = waiting()
    known_items = [it for it in rest if it.label is not None and it.label in known_labels]
    free = [k for k in range(len(items)) if k not in taken]
    if known_items and free:
        score = np.array([[float(class_scores[k].get(it.label, 0.0)) for k in free] for it in known_items])
        for i, j in zip(*linear_sum_assignment(-score)):
            if score[i, j] >= min_probability:
                k = free[j]
                taken.add(k)
                result[known_items[i].index] = Assigned(known_items[i], items[k], k, "class", float(score[i, j]))
    # 3b: a food the model cannot name goes to an instance it does not name either, but only
    # when that pairing is the only one: two such items and two such instances cannot be told
    # apart without a tap, and a guess would relabel one food as the other
    rest = waiting()
    unnamed_items = [it for it in rest if it.label is None or it.label not in known_labels]
    free = [k for k in range(len(items)) if k not in taken]
    generic = [k for k in free if items[k].label == GENERIC_FOOD or items[k].label not in known_labels]
    if len(unnamed_items) == 1 and len(generic) == 1:
        k = generic[0]
        p = float(class_scores[k].get(GENERIC_FOOD, items[k].score))
        taken.add(k)
        result[unnamed_items[0].index] = Assigned(unnamed_items[0], items[k], k, "class", p)
    # 3c: the rest by their colours, where one pairing is clearly the best; the foods the model
    # scored below its threshold (the reserve) may be claimed so, and only so
    if rgb is not None:
        spare = [(len(items) + r, d) for r, d in enumerate(reserve)]
        for i, k in _by_colour(
            waiting(),
            [(k, items[k]) for k in range(len(items)) if k not in taken] + spare,
            rgb,
        ):
            if k < len(items):
                taken.add(k)
                result[i.index] = Assigned(i, items[k], k, "appearance", float("nan"))
                continue
            d = reserve[k - len(items)]
            m = unclaimed(d.mask)
            if m is not None:
                assign_cut(i, m, "appearance", d.score)
        # 3d: a food the segmenter missed, cut where its colour is on the dishes (and only there)
        if len(references):
            dishes = np.logical_or.reduce([np.asarray(r, bool) for r in references])
            looking = [(it, e) for it in waiting() if (e := expected_colours(it.name or it.label)) is not None]
            for it, expected in looking:
                within = dishes.copy()
                for taken_mask in claimed():
                    within &= ~taken_mask
                at = colour_region(rgb, expected, within, max_distance=REGION_MAX_DISTANCE, min_area_px=200)
                m = None if at is None else prompt_cut(it, at)
                if m is None:
                    continue
                # as in 3c, the cut must be clearly this name's colour: two named foods of one
                # colour, both missed, are not told apart by which was named first
                seen = instance_colour(rgb, m)
                own = colour_distance(expected, seen)
                others = [e for o, e in looking if o is not it and o.index not in result]
                if own < COLOUR_MAX_DISTANCE and all(colour_distance(e, seen) >= own + COLOUR_MARGIN for e in others):
                    assign_cut(it, m, "appearance")
    # 4: elimination
    rest = waiting()
    free = [k for k in range(len(items)) if k not in taken]
    warnings: list[str] = []
    if len(rest) == 1 and len(free) == 1:
        k = free[0]
        taken.add(k)
        result[rest[0].index] = Assigned(rest[0], items[k], k, "elimination", float("nan"))
        warnings.append(
            f"item {rest[0].index} ({rest[0].name or rest[0].label}) was matched to the one remaining food found, "
            "not by its appearance; tap it (`point`) to be sure"
        )
    else:
        for it in rest:
            why = "among the foods found" if free else "(the segmenter found no other food)"
            missing.append(Unassigned(it, _recapture(it, why)))
    assigned = tuple(result[it.index] for it in named if it.index in result)
    unclaimed = tuple(k for k in range(len(items)) if k not in taken)
    return Assignment(assigned, tuple(missing), unclaimed, tuple(warnings))
