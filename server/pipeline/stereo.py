"""Depth from a rectified stereo pair, FOODCAM-style, so stereo captures reach the same
measure_scene as phone depth.

The pair is rectified (epipolar lines are image rows) and shares the left camera's
intrinsics; a point at depth Z appears d = f B / Z pixels further left in the right image,
so Z = f B / d. Steps (depth_from_stereo):

1. Check the pair: one size, the size its intrinsics say, a positive baseline, texture.
2. The disparity range: from the caller's depth range, else from a matching pass at a
   quarter of the resolution over every disparity a table-top rig can see (0.15-6 m), so the
   full-resolution search spans only the scene's own disparities (the matcher leaves the
   first min+range columns of the left image empty, and a narrow range keeps that band thin).
3. Semi-global matching (OpenCV StereoSGBM, all eight paths) on both images normalised for
   local mean and contrast (the projector's flicker and the two exposures then do not
   matter), from the left and, on the mirrored pair, from the right.
4. Sub-pixel disparities by Gauss-Newton refinement of the matching window
   (stereo_subpixel), which removes the matcher's pixel locking, for both maps.
5. Left-right check: a left disparity d at x is kept when the right map at x - d agrees within
   ``lr_tolerance_px``; small islands of disparity that differ from their surroundings
   (speckles) are removed.
6. With the items' regions (their masks in the left rectified frame), the pixels near their
   outlines are matched again with windows cut to their own side (stereo_edges).
7. Holes (stereo_fill): occlusions take the background's disparity, mismatches inside one
   surface are filled from their rim, holes across a depth edge stay empty. FOODCAM's Gaussian
   interpolation and median filter is the alternative ``fill="foodcam"``.

The matcher's sub-pixel error is measured on the capture itself: a plane in the scene is a
plane in (u, v, d), so the scatter of the matched disparities about planes fitted to small
blocks (most of a table-top capture is table and plate) is ``disparity_sd_px``. FOODCAM's eq. 1 turns it into
the depth resolution dz = z^2 dd / (f b) at the plate's distance.

The left rectified camera is assumed to share its centre and orientation with the RGB
camera (the masks are aligned through both intrinsics, as for phone depth).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np

from core.camera import Intrinsics
from core.errors import InvalidInput
from server.pipeline.inputs import StereoPair
from server.pipeline.stereo_edges import refine_at_outlines
from server.pipeline.stereo_fill import FILLED, MATCHED, OCCLUSION, fill_foodcam, fill_holes
from server.pipeline.stereo_subpixel import normalise, refine_disparity

# Depths a table-top rig can see, for the coarse search when the caller gives none (m).
SEARCH_DEPTH_M = (0.15, 6.0)
COARSE_FACTOR = 4
# A pair is textureless when fewer than this share of its pixels have a local contrast
# (sd over ~10 px) of at least TEXTURE_MIN_DN grey levels: sensor noise alone is ~1-2.
TEXTURE_MIN_SHARE = 0.05
TEXTURE_MIN_DN = 4.0
# Fewer matched pixels than this share: the pair is not a rectified pair of one scene.
MIN_MATCHED_SHARE = 0.05


@dataclass(frozen=True)
class StereoParams:
    """Settings of depth_from_stereo.

    min_depth_m, max_depth_m : the depths to search; None = found by a coarse pass.
    block_size : the semi-global matcher's window (odd, pixels).
    lr_tolerance_px : largest left-right disagreement kept (pixels).
    fill : "ours" (stereo_fill.fill_holes), "foodcam" (Gaussian interpolation + median) or
        "none" (matched pixels only).
    fill_occlusions : with fill="ours", give occluded pixels the background's depth.
    max_fill_spread_px : with fill="ours", fill a mismatch hole only when its rim's disparities
        spread (5-95 %) less than this.
    match_at_outlines : given the items' regions, match the pixels near their outlines again
        with windows on their own side (stereo_edges).
    scale_relative_sd : relative sd of the depth scale f B of a calibrated pair (a chessboard
        calibration fixes f and B to a few tenths of a percent: the printed square's size and
        the fit's own error); the plate check is weighed against it (plate_rim.with_known_scale);
        inf = no prior (the plate check alone decides, as for depth from motion).
    """

    min_depth_m: float | None = None
    max_depth_m: float | None = None
    block_size: int = 5
    uniqueness_ratio: int = 5
    lr_tolerance_px: float = 1.0
    speckle_px: int = 60
    fill: Literal["ours", "foodcam", "none"] = "ours"
    fill_occlusions: bool = True
    max_fill_spread_px: float = 2.0
    match_at_outlines: bool = True
    scale_relative_sd: float = 0.003


@dataclass(frozen=True)
class StereoDepth:
    """Depth of a rectified pair, with its quality.

    depth_m : (H, W) float32 metres along the optical axis, 0 = none
    disparity_px : (H, W) float32 disparity (px) the depth comes from, 0 = none
    source : (H, W) uint8 per pixel: 0 none, 1 matched, 2 filled inside a surface, 3 occluded
        (background depth)
    intrinsics : of depth_m (the left rectified camera)
    valid_fraction : share of all pixels matched and consistent (source 1)
    filled_fraction : share of all pixels with a depth (source 1-3)
    disparity_sd_px : the matcher's sub-pixel error (sd of one matched disparity, px)
    plate_distance_m : median depth of the matched pixels (the plate or table on a table-top
        capture); depth_resolution_mm is FOODCAM's eq. 1 there with dd = disparity_sd_px
    disparity_range_px : (lo, hi) searched
    """

    depth_m: np.ndarray
    disparity_px: np.ndarray
    source: np.ndarray
    intrinsics: Intrinsics
    baseline_m: float
    valid_fraction: float
    filled_fraction: float
    disparity_sd_px: float
    plate_distance_m: float
    depth_resolution_mm: float
    disparity_range_px: tuple[int, int]

    def depth_resolution_mm_at(self, distance_m: float) -> float:
        return depth_resolution_m(distance_m, self.intrinsics.fx, self.baseline_m, self.disparity_sd_px) * 1e3


def depth_resolution_m(distance_m: float, focal_px: float, baseline_m: float, disparity_sd_px: float) -> float:
    """FOODCAM's eq. 1: dz = z^2 dd / (f b) (metres; f and dd in pixels)."""
    return float(distance_m) ** 2 * float(disparity_sd_px) / (float(focal_px) * float(baseline_m))


def _grey(img: np.ndarray, name: str) -> np.ndarray:
    a = np.asarray(img)
    if a.ndim == 3 and a.shape[2] in (3, 4):
        a = cv2.cvtColor(a[..., :3], cv2.COLOR_RGB2GRAY)
    if a.ndim != 2:
        raise InvalidInput(f"stereo {name} image must be grey or colour, got shape {a.shape}")
    if a.dtype != np.uint8:
        a = cv2.normalize(a.astype(np.float64), None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    return a


def check_pair(pair: StereoPair) -> tuple[np.ndarray, np.ndarray]:
    """The pair's (left, right) (H, W) uint8 grey images, or InvalidInput saying what is wrong."""
    left = _grey(pair.left, "left")
    right = _grey(pair.right, "right")
    if left.shape != right.shape:
        raise InvalidInput(
            f"stereo images differ in size ({left.shape[1]}x{left.shape[0]} vs {right.shape[1]}x{right.shape[0]}): "
            "send a rectified pair of one size"
        )
    K = pair.intrinsics
    if left.shape != (K.height, K.width):
        raise InvalidInput(
            f"stereo images are {left.shape[1]}x{left.shape[0]} but stereo intrinsics say {K.width}x{K.height}: "
            "send the intrinsics of the rectified images"
        )
    if not (np.isfinite(pair.baseline_m) and pair.baseline_m > 0):
        raise InvalidInput(f"stereo baseline must be a positive number of metres, got {pair.baseline_m}")
    if min(left.shape) < 32:
        raise InvalidInput(f"stereo images of {left.shape[1]}x{left.shape[0]} are too small to match (32x32 at least)")
    for name, img in (("left", left), ("right", right)):
        a = img.astype(np.float32)
        mu = cv2.blur(a, (9, 9))
        sd = np.sqrt(np.maximum(cv2.blur(a * a, (9, 9)) - mu * mu, 0.0))
        share = float((sd >= TEXTURE_MIN_DN).mean())
        if share < TEXTURE_MIN_SHARE:
            raise InvalidInput(
                f"the {name} stereo image has no texture to match ({share:.1%} of its pixels show contrast): "
                "is the dot projector on, the lens uncovered and the exposure right?",
                code="stereo_no_texture",
            )
    return left, right


def _sgbm(left: np.ndarray, right: np.ndarray, d_min: int, n_disp: int, params: StereoParams) -> np.ndarray:
    """(H, W) float64 disparities of a rectified pair from OpenCV's semi-global matcher,
    NaN where it has none."""
    bs = params.block_size
    m = cv2.StereoSGBM_create(
        minDisparity=d_min,
        numDisparities=n_disp,
        blockSize=bs,
        P1=8 * bs * bs,
        P2=32 * bs * bs,
        disp12MaxDiff=-1,  # the explicit left-right check below, on refined disparities
        uniquenessRatio=params.uniqueness_ratio,
        speckleWindowSize=0,
        mode=cv2.STEREO_SGBM_MODE_HH,
    )
    # OpenCV leaves the first min + range columns empty; padding both images on the left by
    # that much moves the empty band into the padding, so every pixel whose match lies inside
    # the right image gets a disparity (those whose match would lie left of it are cut below)
    pad = max(d_min + n_disp, 0)
    raw = m.compute(
        cv2.copyMakeBorder(left, 0, 0, pad, 0, cv2.BORDER_REFLECT_101),
        cv2.copyMakeBorder(right, 0, 0, pad, 0, cv2.BORDER_REFLECT_101),
    )[:, pad:]
    d = raw.astype(np.float64) / 16.0  # fixed point, 4 fractional bits
    x = np.arange(left.shape[1])[None, :]
    return np.where((raw >= (d_min * 16)) & (x - d >= 0), d, np.nan)


def _to8(a: np.ndarray) -> np.ndarray:
    """Normalised image (unit local contrast) -> uint8 around 128, for the matcher."""
    return np.clip(a * 40.0 + 128.0, 0, 255).astype(np.uint8)


def disparity_range(
    left8: np.ndarray, right8: np.ndarray, K: Intrinsics, baseline_m: float, params: StereoParams
) -> tuple[int, int]:
    """(lo, hi) whole-pixel disparities to search at full resolution."""
    fb = K.fx * baseline_m
    W = left8.shape[1]
    if params.min_depth_m is not None or params.max_depth_m is not None:
        zmin = params.min_depth_m if params.min_depth_m is not None else SEARCH_DEPTH_M[0]
        zmax = params.max_depth_m if params.max_depth_m is not None else SEARCH_DEPTH_M[1]
        if not (0 < zmin < zmax):
            raise InvalidInput(f"stereo depth range must satisfy 0 < min < max, got {zmin}-{zmax} m")
        return int(np.floor(fb / zmax)), int(np.ceil(fb / zmin))
    f = COARSE_FACTOR
    small = [cv2.resize(a, (a.shape[1] // f, a.shape[0] // f), interpolation=cv2.INTER_AREA) for a in (left8, right8)]
    lo = int(np.floor(fb / SEARCH_DEPTH_M[1] / f))
    # at most half the coarse width: beyond it the matcher has too few columns to be trusted
    hi = min(int(np.ceil(fb / SEARCH_DEPTH_M[0] / f)), max(small[0].shape[1] // 2, lo + 16))
    n = max(16, int(np.ceil((hi - lo) / 16.0)) * 16)
    d = _sgbm(small[0], small[1], lo, n, StereoParams(block_size=5, uniqueness_ratio=10))
    good = d[np.isfinite(d)]
    # the matcher piles mismatches at the ends of its range: those are not the scene's
    good = good[(good > lo + 1) & (good < lo + n - 2)]
    if good.size < MIN_MATCHED_SHARE * d.size:
        raise InvalidInput(
            f"the stereo pair matched at only {good.size / d.size:.1%} of its pixels on a coarse search over "
            f"{SEARCH_DEPTH_M[0]}-{SEARCH_DEPTH_M[1]} m: send a rectified pair (rows aligned) of one scene, "
            "or name the rig's calibration so the server rectifies it",
            code="stereo_unmatched",
        )
    # the disparities the scene holds: coarse one-pixel bins with at least 0.1 % of the matches
    # (stray mismatches scatter thinly over many bins, surfaces pile up in a few)
    counts = np.bincount(np.clip(np.rint(good).astype(np.int64) - lo, 0, None))
    held = np.nonzero(counts >= max(0.001 * good.size, 3))[0]
    if held.size == 0:
        held = np.array([int(np.median(good)) - lo])
    # the run of held bins (gaps of up to two bins) around the fullest bin
    peak = int(np.argmax(counts))
    i = int(np.searchsorted(held, peak))
    a = b = min(i, held.size - 1)
    while a > 0 and held[a] - held[a - 1] <= 3:
        a -= 1
    while b < held.size - 1 and held[b + 1] - held[b] <= 3:
        b += 1
    held = held[a : b + 1]
    # a quarter-resolution pixel is 4 pixels; the margin takes in what the bins cut
    d_lo = int((held[0] + lo) * f) - 3 * f
    d_hi = int((held[-1] + lo) * f) + 3 * f
    return max(d_lo, 0), min(d_hi, W - 16)


def _lr_consistent(dl: np.ndarray, dr: np.ndarray, tol: float) -> np.ndarray:
    """Left pixels whose disparity the right map confirms (both (H, W), NaN = none)."""
    H, W = dl.shape
    x = np.arange(W)[None, :]
    xr = np.rint(x - np.nan_to_num(dl, nan=-1e6)).astype(np.int64)
    inside = np.isfinite(dl) & (xr >= 0) & (xr < W)
    back = np.take_along_axis(dr, np.clip(xr, 0, W - 1), axis=1)
    with np.errstate(invalid="ignore"):
        return inside & np.isfinite(back) & (np.abs(dl - back) <= tol)


def _despeckle(disp: np.ndarray, valid: np.ndarray, max_size: int) -> np.ndarray:
    """valid without the islands of fewer than max_size pixels whose disparities differ from
    their surroundings by more than a pixel (OpenCV's speckle filter)."""
    if max_size <= 0:
        return valid
    d16 = np.where(valid, np.rint(disp * 16.0), -16).astype(np.int16)
    cv2.filterSpeckles(d16, -16, max_size, 16)
    return valid & (d16 != -16)


# Blocks of this many pixels square measure the matcher's error on locally planar surfaces.
SD_BLOCK_PX = 24


def disparity_sd(disp: np.ndarray, valid: np.ndarray, block: int = SD_BLOCK_PX) -> float:
    """The matcher's sub-pixel error (px), measured on the capture itself.

    A plane in the scene is a plane in (u, v, d), so on every block of block x block pixels
    that is at least 90 % matched a plane is fitted to the disparities by least squares, and
    the robust sd (1.4826 MAD) of its residuals is that block's error; the median over the
    blocks is the capture's (blocks across depth edges, the minority on a table-top scene,
    fall above it). NaN when no block qualifies."""
    H, W = disp.shape
    yy, xx = np.mgrid[0:block, 0:block].astype(np.float64)
    A_full = np.column_stack([np.ones(block * block), xx.ravel() - block / 2, yy.ravel() - block / 2])
    sds = []
    for r in range(0, H - block + 1, block):
        for c in range(0, W - block + 1, block):
            m = valid[r : r + block, c : c + block].ravel()
            if m.mean() < 0.9:
                continue
            d = disp[r : r + block, c : c + block].ravel()[m]
            A = A_full[m]
            coef, *_ = np.linalg.lstsq(A, d, rcond=None)
            res = d - A @ coef
            sds.append(1.4826 * np.median(np.abs(res - np.median(res))))
    return float(np.median(sds)) if sds else float("nan")


def match(
    left: np.ndarray, right: np.ndarray, d_lo: int, d_hi: int, params: StereoParams, regions: np.ndarray | None = None
):
    """Refined, left-right checked disparities of a rectified pair.

    left, right : (H, W) uint8; regions : (H, W) int items' regions (0 = none) or None: near
    their outlines the disparities are matched again on one side (stereo_edges). Returns (disparity (H, W) float64 NaN = none, consistent
    (H, W) bool, disparity_sd_px)."""
    Ln, Rn = normalise(left), normalise(right)
    L8, R8 = _to8(Ln), _to8(Rn)
    n = max(16, int(np.ceil((d_hi - d_lo + 1) / 16.0)) * 16)
    dl = _sgbm(L8, R8, d_lo, n, params)
    # right-referenced map: the mirrored pair, right image as the reference
    dr = _sgbm(R8[:, ::-1].copy(), L8[:, ::-1].copy(), d_lo, n, params)[:, ::-1]
    vl, vr = np.isfinite(dl), np.isfinite(dr)
    dl_ref, _, okl = refine_disparity(left, right, np.nan_to_num(dl), vl)
    # refining the right map: the mirrored pair again
    dr_ref, _, okr = refine_disparity(right[:, ::-1], left[:, ::-1], np.nan_to_num(dr[:, ::-1]), vr[:, ::-1])
    dr_ref, okr = dr_ref[:, ::-1], okr[:, ::-1]
    dl = np.where(vl & okl, dl_ref, np.nan)
    dr = np.where(vr & okr, dr_ref, np.nan)
    cons = _lr_consistent(dl, dr, params.lr_tolerance_px)
    cons = _despeckle(dl, cons, params.speckle_px)
    sd = disparity_sd(dl, cons)
    if regions is not None:
        dl, cons = refine_at_outlines(left, right, np.where(cons, dl, 0.0), cons, regions)
    return np.where(cons, dl, np.nan), cons, sd


def depth_from_stereo(
    pair: StereoPair, params: StereoParams = StereoParams(), regions: np.ndarray | None = None
) -> StereoDepth:
    """Rectified pair -> StereoDepth (depth in metres along the optical axis, 0 = none, with the
    left camera's intrinsics, its coverage and its error). Raises InvalidInput for a pair that
    cannot be matched: sizes that differ or disagree with the intrinsics, no texture, or
    images whose rows are not aligned (not rectified, or not a pair)."""
    left, right = check_pair(pair)
    K = pair.intrinsics
    fb = K.fx * pair.baseline_m
    L8, R8 = _to8(normalise(left)), _to8(normalise(right))
    d_lo, d_hi = disparity_range(L8, R8, K, pair.baseline_m, params)
    if regions is not None and regions.shape != left.shape:
        raise InvalidInput(f"item regions are {regions.shape}, the stereo images {left.shape}")
    disp, cons, sd = match(left, right, d_lo, d_hi, params, regions)
    if cons.mean() < MIN_MATCHED_SHARE:
        raise InvalidInput(
            f"the stereo pair matched at only {cons.mean():.1%} of its pixels: send a rectified pair (rows aligned) "
            "of one scene, or name the rig's calibration so the server rectifies it",
            code="stereo_unmatched",
        )
    if params.fill == "ours":
        d, src = fill_holes(disp, cons, params.max_fill_spread_px, params.fill_occlusions)
    elif params.fill == "foodcam":
        d = fill_foodcam(disp, cons)
        src = np.where(cons, MATCHED, np.where(d > 0, FILLED, 0)).astype(np.uint8)
    elif params.fill == "none":
        d = np.where(cons, disp, 0.0)
        src = cons.astype(np.uint8) * MATCHED
    else:
        raise InvalidInput(f"unknown stereo fill {params.fill!r}: use 'ours', 'foodcam' or 'none'")
    has = (d > 0.5) & (src > 0)
    with np.errstate(divide="ignore"):
        z = np.where(has, fb / np.where(has, d, 1.0), 0.0)
    zmin = params.min_depth_m or 0.0
    zmax = params.max_depth_m or np.inf
    keep = (z >= zmin) & (z <= zmax) & has
    z = np.where(keep, z, 0.0)
    src = np.where(keep, src, 0).astype(np.uint8)
    matched = src == MATCHED
    z_plate = float(np.median(z[matched])) if matched.any() else float("nan")
    return StereoDepth(
        depth_m=z.astype(np.float32),
        disparity_px=np.where(keep, d, 0.0).astype(np.float32),
        source=src,
        intrinsics=K,
        baseline_m=float(pair.baseline_m),
        valid_fraction=float(matched.mean()),
        filled_fraction=float(keep.mean()),
        disparity_sd_px=sd,
        plate_distance_m=z_plate,
        depth_resolution_mm=depth_resolution_m(z_plate, K.fx, pair.baseline_m, sd) * 1e3,
        disparity_range_px=(d_lo, d_hi),
    )


__all__ = [
    "FILLED",
    "MATCHED",
    "OCCLUSION",
    "StereoDepth",
    "StereoParams",
    "depth_from_stereo",
    "depth_resolution_m",
]
