"""Depth stage: where the capture's depth comes from, and how it is cleaned.

`depth_source` gives the depth map the volumes are computed from: the phone's depth part, or
depth triangulated from the stereo pair (stereo.py); None for an rgb-only capture.

`condition_depth` cleans it in three steps, each chosen so that it cannot bias a volume:

1. Drop what the sensor itself marks as unusable: non-finite, zero or negative depth, and
   pixels whose confidence is below a threshold.
2. Remove isolated outliers with an IQR rule on the residual from the median of the 8
   neighbours, on the support only (where relief at the pixel scale is not real). The rule is
   symmetric (too near and too far alike) and removed pixels become holes that later steps
   fill from their neighbours, so a removal moves no volume.
3. Edge-preserving (bilateral) smoothing, normalised over valid neighbours. The smoothed map
   is used where a low-noise surface helps (RANSAC inlier tests, occlusion tests); the
   volume integral itself sums heights over many pixels, which already averages white noise
   away, and does so without the small loss at curved tops and sharp edges that any
   smoothing of the surface causes.

Quality figures: the valid-depth fraction, the per-pixel noise estimated from the data
(median absolute deviation of the residual from the local median, scaled to a Gaussian
sigma), and a stability score (see `stability_score`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.camera import Intrinsics
from core.errors import InvalidInput
from core.robust import MAD_TO_SIGMA
from server.pipeline.align import area_fractions
from server.pipeline.inputs import CaptureInputs
from server.pipeline.stereo import StereoDepth, StereoParams, depth_from_stereo


@dataclass(frozen=True)
class DepthParams:
    """min_confidence : ARCore confidence is 0..255, decoded to 0..1; ARCore's own samples treat
        values below about a fifth of full scale as unreliable.
    iqr_fence : residual-from-median outliers beyond Q3 + k IQR (or below Q1 - k IQR) are
        removed; k = 3 is Tukey's "far out" fence (about 2 pixels in a million for Gaussian noise).
    """

    min_confidence: float = 0.2
    iqr_fence: float = 3.0
    bilateral_sigma_space_px: float = 1.0
    bilateral_radius_px: int = 2


@dataclass(frozen=True)
class DepthMap:
    """The depth a capture's volumes come from, before cleaning.

    depth_m : (h, w) float32, metres along the optical axis, 0 = missing
    confidence : (h, w) float32 in 0..1 or None
    step_m : the depth's quantisation step (metres), 0 for continuous values
    stereo : the matcher's result (coverage, disparity sd, f x b) when the depth was
        triangulated from a stereo pair, else None
    """

    depth_m: np.ndarray
    intrinsics: Intrinsics
    confidence: np.ndarray | None = None
    step_m: float = 0.001
    stereo: StereoDepth | None = None


def depth_source(
    inputs: CaptureInputs, stereo_params: StereoParams = StereoParams(), masks: list[np.ndarray] | None = None
) -> DepthMap | None:
    """The capture's depth map: the depth part, else triangulated from the stereo pair.

    masks : the items' (H, W) bool masks at rgb resolution; a stereo pair is matched near
    their outlines with windows on one side of each (stereo_edges)."""
    if inputs.depth_m is not None:
        di = inputs.depth_intrinsics
        if di is None:
            raise InvalidInput(
                "depth intrinsics are required (metadata.depth.intrinsics, in depth pixels): "
                "rgb and depth differ in aspect ratio, so they cannot be guessed"
            )
        z = np.asarray(inputs.depth_m)
        if z.shape != (di.height, di.width):
            raise InvalidInput(f"depth map is {z.shape[1]}x{z.shape[0]} but its intrinsics say {di.width}x{di.height}")
        return DepthMap(depth_m=z, intrinsics=di, confidence=inputs.confidence, step_m=inputs.depth_step_m)
    if inputs.stereo is not None:
        regions = None
        if masks and stereo_params.match_at_outlines:
            regions = item_regions(masks, inputs.stereo.intrinsics, inputs.rgb_intrinsics)
        st = depth_from_stereo(inputs.stereo, stereo_params, regions=regions)
        return DepthMap(depth_m=st.depth_m, intrinsics=st.intrinsics, step_m=0.0, stereo=st)
    return None


def item_regions(masks: list[np.ndarray], stereo: Intrinsics, rgb: Intrinsics) -> np.ndarray:
    """(h, w) int at stereo resolution: k where item k (1-based) covers the largest share of
    the pixel and at least half of it, 0 elsewhere (the first item wins a tie).

    masks : the items' (H, W) bool masks at rgb resolution. A running maximum over the items,
    so that memory does not grow with their number."""
    best = np.zeros((stereo.height, stereo.width))
    which = np.zeros((stereo.height, stereo.width), np.int64)
    for k, m in enumerate(masks, start=1):
        fr = area_fractions(m, stereo, rgb)
        more = fr > best
        best[more] = fr[more]
        which[more] = k
    return np.where(best >= 0.5, which, 0)


@dataclass(frozen=True)
class ConditionedDepth:
    """Cleaned depth and what was learned about it.

    depth_m : (h, w) float64, metres along the optical axis, 0 = missing (after steps 1-2)
    smooth_m : (h, w) float64, bilateral-smoothed depth_m, 0 = missing
    valid : (h, w) bool, depth_m > 0
    noise_sigma_m : per-pixel white-noise sigma in metres, estimated from the data
    valid_fraction : share of depth pixels that survived conditioning
    removed_outliers : how many pixels the IQR rule removed
    """

    depth_m: np.ndarray
    smooth_m: np.ndarray
    valid: np.ndarray
    noise_sigma_m: float
    valid_fraction: float
    removed_outliers: int


def _neighbour_median(depth_m: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Median of the valid 8-neighbours of every pixel (the pixel itself excluded, so that a
    spike cannot pull its own reference); NaN where no neighbour is valid."""
    h, w = depth_m.shape
    padded = np.pad(np.where(valid, depth_m, np.nan), 1, constant_values=np.nan)
    stack = np.stack(
        [padded[dy : dy + h, dx : dx + w] for dy in range(3) for dx in range(3) if (dy, dx) != (1, 1)], axis=0
    )
    stack.sort(axis=0)  # NaN sorts last: the first n entries are the n valid neighbours
    n = np.isfinite(stack).sum(axis=0)
    lo = np.take_along_axis(stack, np.maximum((n - 1) // 2, 0)[None], axis=0)[0]
    hi = np.take_along_axis(stack, np.maximum(n // 2, 0)[None], axis=0)[0]
    return np.where(n > 0, 0.5 * (lo + hi), np.nan)


def _range_weights(zp: np.ndarray, r: int, two_var: float) -> dict[tuple[int, int], np.ndarray]:
    """Range weights exp(-(z[q + d] - z[q])^2 / two_var) on the padded depth, for the offsets d
    of one half of the window (the other half's weight at a pixel is this one's at the
    neighbour, so each exp is taken once). Zero where q + d leaves the padded image."""
    H, W = zp.shape
    half = {}
    for dy in range(0, r + 1):
        for dx in range(-r, r + 1):
            if dy == 0 and dx <= 0:
                continue
            g = np.zeros((H, W))
            x0, x1 = max(0, -dx), W - max(0, dx)
            g[: H - dy, x0:x1] = np.exp(-((zp[dy:, x0 + dx : x1 + dx] - zp[: H - dy, x0:x1]) ** 2) / two_var)
            half[dy, dx] = g
    return half


def masked_bilateral(
    depth_m: np.ndarray, valid: np.ndarray, sigma_space_px: float, sigma_range_m: float, radius_px: int = 2
) -> np.ndarray:
    """Bilateral filter that ignores missing pixels.

    depth_m : (h, w) float64 metres, valid : (h, w) bool. Returns (h, w) float64 with 0 where
    the pixel itself is missing. Weights are spatial Gaussian x range Gaussian x validity,
    normalised per pixel, so missing neighbours neither pull the value towards 0 nor leak.
    """
    h, w = depth_m.shape
    r = int(radius_px)
    z = np.where(valid, depth_m, 0.0)
    zp = np.pad(z, r)
    vp = np.pad(valid.astype(np.float64), r)
    half = _range_weights(zp, r, 2.0 * sigma_range_m**2)
    num = np.zeros((h, w))
    den = np.zeros((h, w))
    wgt = np.empty((h, w))
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            ws = np.exp(-(dx * dx + dy * dy) / (2.0 * sigma_space_px**2))
            zn = zp[r + dy : r + dy + h, r + dx : r + dx + w]
            vn = vp[r + dy : r + dy + h, r + dx : r + dx + w]
            if (dy, dx) == (0, 0):
                wr = np.ones((h, w))
            elif (dy, dx) in half:
                wr = half[dy, dx][r : r + h, r : r + w]
            else:  # the neighbour's weight towards this pixel
                wr = half[-dy, -dx][r + dy : r + dy + h, r + dx : r + dx + w]
            np.multiply(wr, ws, out=wgt)
            wgt *= vn
            den += wgt
            wgt *= zn
            num += wgt
    out = np.zeros((h, w))
    ok = valid & (den > 0)
    out[ok] = num[ok] / den[ok]
    return out


def condition_depth(
    depth_m: np.ndarray,
    confidence: np.ndarray | None = None,
    *,
    relief: np.ndarray | None = None,
    step_m: float = 0.001,
    params: DepthParams = DepthParams(),
) -> ConditionedDepth:
    """Clean a decoded depth map.

    depth_m : (h, w) float, metres along the optical axis; 0, negative or NaN = missing
    confidence : (h, w) float in 0..1 (1 = most confident) or None
    relief : (h, w) bool or None, pixels where relief at the pixel scale is real (the food
        items and their edges): the outlier fence is learned and applied only elsewhere, on
        the support, which is smooth. A chickpea spans three depth pixels and its top differs
        from its neighbours' median by its whole height; removing it would remove volume.
    step_m : the depth's quantisation step; half of it floors the fence's IQR, so that the
        fence stays meaningful on noiseless depth.
    """
    z = np.asarray(depth_m, dtype=np.float64)
    if z.ndim != 2:
        raise InvalidInput(f"depth must be a 2-D (height, width) array, got shape {z.shape}")
    valid = np.isfinite(z) & (z > 0)
    if confidence is not None:
        c = np.asarray(confidence, dtype=np.float64)
        if c.shape != z.shape:
            raise InvalidInput(
                f"confidence has shape {c.shape} but depth has {z.shape}: "
                "send a confidence image of the depth image's size"
            )
        valid &= np.isfinite(c) & (c >= params.min_confidence)
    z = np.where(valid, z, 0.0)
    fence = params.iqr_fence

    removed = 0
    noise_sigma = 0.0
    if valid.sum() >= 9:
        med = _neighbour_median(z, valid)
        smooth_area = valid if relief is None else valid & ~np.asarray(relief, dtype=bool)
        if smooth_area.sum() < 9:
            smooth_area = valid
        resid = np.where(smooth_area & np.isfinite(med), z - med, np.nan)
        rv = resid[np.isfinite(resid)]
        if rv.size >= 9:
            q1, q3 = np.percentile(rv, [25, 75])
            iqr = max(q3 - q1, 0.5 * step_m, 1e-5)
            bad = np.isfinite(resid) & ((resid < q1 - fence * iqr) | (resid > q3 + fence * iqr))
            if relief is not None:
                bad &= ~np.asarray(relief, dtype=bool)
            removed = int(bad.sum())
            valid &= ~bad
            z = np.where(valid, z, 0.0)
            good = rv[(rv >= q1 - fence * iqr) & (rv <= q3 + fence * iqr)]
            # residual = noise - median of 8 neighbours' noise; the median of n Gaussian values
            # has variance ~ pi sigma^2 / (2 n), so sd(residual) = sigma sqrt(1 + pi / 16).
            mad = float(np.median(np.abs(good - np.median(good))))
            noise_sigma = MAD_TO_SIGMA * mad / float(np.sqrt(1.0 + np.pi / 16.0))

    sigma_range = max(3.0 * noise_sigma, 2.0 * step_m, 0.0002)
    smooth = masked_bilateral(
        z,
        valid,
        sigma_space_px=params.bilateral_sigma_space_px,
        sigma_range_m=sigma_range,
        radius_px=params.bilateral_radius_px,
    )
    return ConditionedDepth(
        depth_m=z,
        smooth_m=smooth,
        valid=valid,
        noise_sigma_m=noise_sigma,
        valid_fraction=float(valid.mean()),
        removed_outliers=removed,
    )


def stability_score(valid_fraction_items: float, plane_rmse_m: float, relative_volume_sd: float) -> float:
    """How far a researcher can rely on this capture's volumes, in 0..1.

    The product of three factors, each 1 when perfect:
      - the share of item depth pixels that were measured (not filled from neighbours);
      - exp(-(plane_rmse / 5 mm)^2): a support surface that is not flat to a few mm means
        the reference (and so every height) is in doubt;
      - 1 / (1 + relative_sd), relative_sd = sqrt(sum sd_i^2) / sum V_i over the items, the
        propagated uncertainty of the total volume.
    A capture of typical phone quality scores about 0.8-0.95; below 0.5 it should be retaken.
    """
    f_valid = float(np.clip(valid_fraction_items, 0.0, 1.0))
    f_plane = float(np.exp(-((plane_rmse_m / 0.005) ** 2)))
    f_sd = 1.0 / (1.0 + max(float(relative_volume_sd), 0.0))
    return float(np.clip(f_valid * f_plane * f_sd, 0.0, 1.0))
