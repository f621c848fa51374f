"""Tapped foods re-cut from the image: GrabCut seeded with what the tap says is food and what
the rest of the scene says is not.

A participant's tap on a food is certain evidence; the segmenter's instance under it, or a
first cut from the tap alone, is only a guess of the food's extent (an instance often covers
half a food the model has not seen, or runs into a neighbour of the same colour).
`cut_at_tap` re-cuts that guess with OpenCV's GrabCut on a crop around it:

- sure food: the part of the guess's core and of a small disc at the tap that is connected to
  the tap and has the colour of the food at the tap (`like_colour`; the tap is on the food:
  the mask must hold it);
- probably food: the guess, and the parts of the crop beyond it that have the sure food's
  colour and do not run out of the searched crop (the rest of a partial instance, a
  portion's other pieces);
- probably not food: the rest of the crop near the guess (a partial instance grows into it
  where its colour is the food's), and the masks other tapped items hold for now;
- sure background: the crop beyond reach, the other foods (small discs at the other items'
  taps, instances nobody tapped) and the plate's rim band (the plate's colour, where food
  rarely lies).

Beyond the guess's reach only whole, bounded parts are added: the rest of the tap's own
region (the instance was partial) and separate pieces of a size like the tapped one's (a
portion of grapes, meatballs, nuggets is one item), each inside the crop (a part the crop
cuts is the plate or the table) and touching no other food.

`share_contested` then makes the cuts of several tapped items exclusive along the image's
colour edges. Pure numpy/OpenCV; masks are (H, W) bool at rgb resolution.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

Point = tuple[float, float]


def pixel_at(point: Point, shape: tuple[int, ...]) -> tuple[int, int]:
    """(column, row) of the pixel holding point (x, y) in an image of shape (H, W, ...): pixel
    centres sit at integer coordinates (core.camera), so pixel u covers [u - 0.5, u + 0.5) and
    the point is in pixel floor(x + 0.5). A point on the image's outer half pixel (the API
    accepts x < W) is on the edge pixel."""
    h, w = shape[:2]
    u, v = int(np.floor(float(point[0]) + 0.5)), int(np.floor(float(point[1]) + 0.5))
    return min(max(u, 0), w - 1), min(max(v, 0), h - 1)


def disc(shape: tuple[int, int], point: Point, radius_px: float) -> np.ndarray:
    """(H, W) bool disc of radius_px around the pixel holding point (x, y)."""
    out = np.zeros(shape, np.uint8)
    cv2.circle(out, pixel_at(point, shape), max(1, int(round(radius_px))), 1, -1)
    return out.astype(bool)


def rim_band(plate: np.ndarray, share: float = 0.05) -> np.ndarray:
    """The band just inside a plate's outline, `share` of its equivalent radius wide: (H, W) bool."""
    plate = np.asarray(plate, bool)
    k = max(2, int(share * np.sqrt(plate.sum() / np.pi)))
    inner = cv2.erode(plate.astype(np.uint8), np.ones((2 * k + 1, 2 * k + 1), np.uint8)).astype(bool)
    return plate & ~inner


def _dilate(mask: np.ndarray, r: int) -> np.ndarray:
    if r <= 0:
        return mask.copy()
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    return cv2.dilate(mask.astype(np.uint8), k).astype(bool)


def grabcut(rgb: np.ndarray, seeds: np.ndarray, iterations: int, *, max_px: int = 20000) -> tuple[np.ndarray, float]:
    """OpenCV's GrabCut from a seed mask (cv2.GC_* values), on the image scaled down to at most
    max_px pixels when it is larger. rgb : (H, W, 3) uint8 RGB; seeds : (H, W) uint8.
    Returns the (H, W) bool foreground at full size (sure seeds kept as given) and the scale used."""
    h, w = seeds.shape
    scale = min(1.0, float(np.sqrt(max_px / max(h * w, 1))))
    image = np.ascontiguousarray(rgb[..., ::-1])  # GrabCut expects BGR
    work = seeds.copy()
    if scale < 1.0:
        size = (max(2, int(round(w * scale))), max(2, int(round(h * scale))))
        image = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
        work = cv2.resize(seeds, size, interpolation=cv2.INTER_NEAREST)
    is_fg = (work == cv2.GC_FGD) | (work == cv2.GC_PR_FGD)
    if not is_fg.any() or is_fg.all():
        return (seeds == cv2.GC_FGD) | (seeds == cv2.GC_PR_FGD), scale
    fg_model, bg_model = np.zeros((1, 65)), np.zeros((1, 65))
    cv2.setRNGSeed(0)  # GrabCut's k-means starts from OpenCV's (per-thread) generator: same capture, same cut
    cv2.grabCut(image, work, None, bg_model, fg_model, iterations, cv2.GC_INIT_WITH_MASK)
    fg = (work == cv2.GC_FGD) | (work == cv2.GC_PR_FGD)
    if scale < 1.0:
        fg = cv2.resize(fg.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST).astype(bool)
        fg = (fg | (seeds == cv2.GC_FGD)) & (seeds != cv2.GC_BGD)
    return fg, scale


def like_colour(
    lab: np.ndarray,
    sample: np.ndarray,
    where: np.ndarray,
    *,
    noise: float = 2.0,
    chi2: float = 11.34,
    max_px: int | None = None,
) -> np.ndarray:
    """(H, W) bool: the pixels of `where` whose colour could be drawn from the sample's, by the
    Mahalanobis distance to its mean under its covariance plus the image noise (`noise` sd in
    8-bit CIELAB units per channel, which keeps a flat-coloured sample from matching only
    itself), within the chi-square bound of 3 degrees of freedom at 99 % (`chi2`).
    lab : (H, W, 3) uint8 OpenCV CIELAB; sample, where : (H, W) bool. Nothing matches when the
    sample has fewer than 4 pixels. max_px : decide on the image scaled down to at most this
    many pixels (area means), as GrabCut will see it, and scale the answer back up."""
    out = np.zeros(sample.shape, bool)
    if np.count_nonzero(sample) < 4 or not where.any():
        return out
    pts = lab[sample].astype(np.float64)
    cov = np.cov(pts, rowvar=False) + noise**2 * np.eye(3)
    whiten = np.linalg.cholesky(np.linalg.inv(cov))  # d2 = |(c - mean) @ whiten|^2
    h, w = sample.shape
    scale = 1.0 if max_px is None else min(1.0, float(np.sqrt(max_px / max(h * w, 1))))
    work, at = lab, where
    if scale < 1.0:
        size = (max(2, int(round(w * scale))), max(2, int(round(h * scale))))
        work = cv2.resize(lab, size, interpolation=cv2.INTER_AREA)
        at = cv2.resize(where.astype(np.uint8), size, interpolation=cv2.INTER_NEAREST).astype(bool)
    y = (work[at].astype(np.float64) - pts.mean(axis=0)) @ whiten
    small = np.zeros(at.shape, bool)
    small[at] = (y * y).sum(axis=1) <= chi2
    if scale < 1.0:
        small = cv2.resize(small.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST).astype(bool)
    return small & where


def _inside(mask: np.ndarray, within: np.ndarray) -> np.ndarray:
    """The connected parts of an (H, W) bool mask that touch neither its border nor a
    pixel outside `within` (H, W) bool, the region searched: a part cut off there runs on."""
    n, lab = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)
    beyond = np.pad(~np.asarray(within, bool), 1, constant_values=True).astype(np.uint8)
    edge = cv2.dilate(beyond, np.ones((3, 3), np.uint8))[1:-1, 1:-1].astype(bool)
    ok = np.ones(n, bool)
    ok[0] = False
    ok[lab[edge & mask]] = False
    return ok[lab]


def _component(mask: np.ndarray, x: int, y: int) -> np.ndarray | None:
    _, lab = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)
    return None if lab[y, x] == 0 else lab == lab[y, x]


def cut_at_tap(
    rgb: np.ndarray,
    point: Point,
    guess: np.ndarray,
    others: np.ndarray | None = None,
    contested: np.ndarray | None = None,
    rim: np.ndarray | None = None,
    *,
    reach: float = 0.6,
    pieces_reach: float = 4.0,
    core_share: float = 0.5,
    iterations: int = 3,
    min_area_px: int = 50,
    max_px: int = 20000,
) -> np.ndarray | None:
    """The tapped food's (H, W) bool mask re-cut from `guess`, or None when the cut fails.

    rgb : (H, W, 3) uint8 RGB
    point : (x, y) rgb pixels of the tap; guess : (H, W) bool, the food's extent as first found
    others : (H, W) bool pixels of other foods (the other taps' discs, instances nobody tapped)
    contested : (H, W) bool pixels other tapped items hold for now (share_contested settles them)
    rim : (H, W) bool the plates' rim bands (rim_band)
    reach : the guess grows by at most this share of its equivalent radius in one piece
    core_share : guess pixels deeper inside it than this share of its equivalent radius are
        sure food where their colour is the food's at the tap
    pieces_reach : the crop, where the rest of the food and its other pieces are looked for,
        extends this many equivalent radii beyond the guess
    max_px : GrabCut runs on the crop scaled down to at most this many pixels (its cost grows
        with them), the edges then settled at full resolution by `half_covered`
    The cut always holds the tap; None when the tap is neither in the guess nor beside it, or
    the tap's part of the cut is smaller than min_area_px.
    """
    rgb = np.asarray(rgb)
    guess = np.asarray(guess, bool)
    h, w = guess.shape
    x, y = pixel_at(point, guess.shape)
    area = int(np.count_nonzero(guess))
    if area < min_area_px:
        return None
    r_eq = np.sqrt(area / np.pi)
    if not guess[y, x]:  # the tap is on the food: a tap just off the guess (a hole, an edge) joins it
        tap = disc(guess.shape, point, max(2.0, 0.2 * r_eq))
        if not (_dilate(tap, 1) & guess).any():
            return None
        guess = guess | tap
    grow = max(3, int(reach * r_eq))
    far = max(grow, int(pieces_reach * r_eq))
    ys, xs = np.nonzero(guess)
    x0, x1 = max(0, xs.min() - far - 2), min(w, xs.max() + far + 3)
    y0, y1 = max(0, ys.min() - far - 2), min(h, ys.max() + far + 3)
    g = guess[y0:y1, x0:x1]

    def crop(m: np.ndarray | None) -> np.ndarray:
        return np.zeros_like(g) if m is None else np.asarray(m, bool)[y0:y1, x0:x1] & ~g

    other, soft, ring = crop(others), crop(contested), crop(rim)
    dist = cv2.distanceTransform((~g).astype(np.uint8), cv2.DIST_L2, 3)
    near = dist <= grow
    seeds = np.full(g.shape, cv2.GC_BGD, np.uint8)
    seeds[dist <= far] = cv2.GC_PR_BGD
    seeds[g] = cv2.GC_PR_FGD
    seeds[soft] = cv2.GC_PR_BGD
    seeds[other | ring] = cv2.GC_BGD
    # the guess's core: an instance's interior is food, its edges are what is in doubt
    dist_in = cv2.distanceTransform(np.pad(g, 1).astype(np.uint8), cv2.DIST_L2, 3)[1:-1, 1:-1]
    core = dist_in > core_share * r_eq
    # sure food, so GrabCut cannot give the whole guess away to a background of similar
    # colour: the part of the core and of a disc at the tap that is connected to the tap and
    # looks like the food right at it (a guess that spilled onto the plate has plate in its core)
    lab = cv2.cvtColor(np.ascontiguousarray(rgb[y0:y1, x0:x1]), cv2.COLOR_RGB2LAB)
    tx, ty = x - x0, y - y0
    inner = (core | disc(g.shape, (tx, ty), max(2.0, 0.2 * r_eq))) & g
    sure = _component(like_colour(lab, disc(g.shape, (tx, ty), 2.0) & g, inner), tx, ty)
    if sure is None:
        sure = disc(g.shape, (tx, ty), 1.0) & g
    seeds[sure] = cv2.GC_FGD
    # pixels beyond the guess that look like the sure food start as probably food: GrabCut
    # keeps what it starts as background when its colour is in the background's model, so the
    # rest of a partial instance and a portion's other pieces would be lost to it. A region of
    # that colour running out of the searched crop (beyond `far`, or the image's edge) is the
    # plate or the table, not the food.
    alike = like_colour(lab, sure, (seeds == cv2.GC_PR_BGD) & ~soft, max_px=max_px)
    seeds[_inside(alike, dist <= far)] = cv2.GC_PR_FGD
    fg, scale = grabcut(rgb[y0:y1, x0:x1], seeds, iterations, max_px=max_px)
    fg = cv2.morphologyEx(fg.astype(np.uint8), cv2.MORPH_OPEN, np.ones((3, 3), np.uint8)).astype(bool)
    at_tap = _component(fg, x - x0, y - y0)
    if at_tap is None:
        return None
    main = at_tap & near
    main_area = int(np.count_nonzero(main))
    if main_area < min_area_px:
        return None
    keep = main.copy()
    n, lab, stats, _ = cv2.connectedComponentsWithStats((fg & ~main).astype(np.uint8), connectivity=8)
    touching = _dilate(other, 2)
    for j in range(1, n):
        cx0, cy0, cw, ch, a = stats[j]
        part = lab == j
        smallest = 0.1 if (part & at_tap).any() else 0.4  # the food's own rest, or a piece like the tapped one
        if not smallest * main_area <= a <= 2.5 * main_area:
            continue
        if cx0 == 0 or cy0 == 0 or cx0 + cw >= g.shape[1] or cy0 + ch >= g.shape[0]:
            continue
        if not (part & touching).any():
            keep |= part
    # a cut at a reduced scale has edges up to 1/scale pixels off: each pass moves them by one
    ys, xs = np.nonzero(keep)
    m = 12  # half_covered's window and bands
    by0, by1 = max(0, ys.min() - m), min(g.shape[0], ys.max() + m + 1)
    bx0, bx1 = max(0, xs.min() - m), min(g.shape[1], xs.max() + m + 1)
    sub_rgb, sub = rgb[y0 + by0 : y0 + by1, x0 + bx0 : x0 + bx1], keep[by0:by1, bx0:bx1]
    for _ in range(1 + int(np.ceil(1.0 / scale))):
        edged = half_covered(sub_rgb, sub)
        if not edged[y - y0 - by0, x - x0 - bx0] or np.array_equal(edged, sub):
            break
        sub = edged
    out = np.zeros((h, w), bool)
    out[y0 + by0 : y0 + by1, x0 + bx0 : x0 + bx1] = sub
    return out


def half_covered(rgb: np.ndarray, mask: np.ndarray, *, window_px: int = 9, min_contrast: float = 15.0) -> np.ndarray:
    """A mask's edge pixels decided by how much of each the food covers: an edge pixel's colour
    is a mix of the food's and its surroundings' (lens blur, demosaicing, JPEG), so it is
    alpha = (c - b) . (f - b) / |f - b|^2 of the way from the local background colour b to the
    local food colour f (means over window_px of the pixels 2 px inside and 2-3 px outside the
    edge), and belongs to the food when alpha >= 0.5, as an annotator or a renderer sampling the
    pixel's centre would have it. Pixels where food and background differ by less than
    min_contrast (RGB units) stay as they are. rgb : (H, W, 3) uint8; mask : (H, W) bool."""
    m = mask.astype(np.uint8)
    k3 = np.ones((3, 3), np.uint8)
    inside = cv2.erode(m, k3, iterations=2).astype(np.float32)
    outside = (cv2.dilate(m, k3, iterations=3) & ~cv2.dilate(m, k3, iterations=1)).astype(np.float32)
    band = (cv2.dilate(m, k3) & ~cv2.erode(m, k3)).astype(bool)
    img = rgb.astype(np.float32)
    size = (window_px, window_px)

    def local_mean(weight: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n = cv2.boxFilter(weight, -1, size, normalize=False)
        s = cv2.boxFilter(img * weight[..., None], -1, size, normalize=False)
        return s / np.maximum(n, 1e-6)[..., None], n

    f, nf = local_mean(inside)
    b, nb = local_mean(outside)
    d = f - b
    d2 = (d * d).sum(axis=2)
    alpha = ((img - b) * d).sum(axis=2) / np.maximum(d2, 1e-6)
    decide = band & (nf > 0) & (nb > 0) & (d2 >= min_contrast**2)
    out = mask.copy()
    out[decide] = alpha[decide] >= 0.5
    return out


def share_contested(rgb: np.ndarray, masks: Sequence[np.ndarray]) -> list[np.ndarray]:
    """Masks made exclusive. A pixel two or more masks claim goes to the claimant whose own
    (uncontested) region OpenCV's watershed on the rgb reaches it from first, so contested
    ground splits along the image's colour edges; a contested part apart from every claimant's
    own region (a separate piece two cuts took) goes to the nearest claimant. (H, W) bool each."""
    masks = [np.asarray(m, bool) for m in masks]
    if len(masks) < 2:
        return masks
    count = np.sum(masks, axis=0)
    contested = count > 1
    if not contested.any():
        return masks
    ys, xs = np.nonzero(count)
    y0, y1 = max(0, ys.min() - 2), min(count.shape[0], ys.max() + 3)
    x0, x1 = max(0, xs.min() - 2), min(count.shape[1], xs.max() + 3)
    crop = [m[y0:y1, x0:x1] for m in masks]
    fought = contested[y0:y1, x0:x1]
    markers = np.ones(fought.shape, np.int32)
    for k, m in enumerate(crop):
        markers[m & ~fought] = 2 + k
    markers[fought] = 0
    cv2.watershed(np.ascontiguousarray(rgb[y0:y1, x0:x1, ::-1]), markers)
    owner = np.where(fought, markers - 2, -1)
    claimants = [k for k, m in enumerate(crop) if (m & fought).any()]
    left = fought & ~np.isin(owner, claimants)
    if left.any():
        n, lab = cv2.connectedComponents(left.astype(np.uint8), connectivity=8)
        dist = {k: cv2.distanceTransform((~(crop[k] & ~fought)).astype(np.uint8), cv2.DIST_L2, 3) for k in claimants}
        for j in range(1, n):
            part = lab == j
            mine = [k for k in claimants if (crop[k] & part).any()]
            owner[part] = min(mine, key=lambda k: float(dist[k][part].min()))
    out = []
    for k, m in enumerate(masks):
        o = m & ~contested
        o[y0:y1, x0:x1] |= fought & crop[k] & (owner == k)
        out.append(o)
    return out


def others_mask(
    shape: tuple[int, int], masks: Sequence[np.ndarray], points: Sequence[Point], tap_radius_px: float = 4.0
) -> np.ndarray:
    """(H, W) bool: other foods' masks and small discs at the other items' taps."""
    out = np.zeros(shape, bool)
    for m in masks:
        out |= np.asarray(m, bool)
    for p in points:
        out |= disc(shape, p, tap_radius_px)
    return out
