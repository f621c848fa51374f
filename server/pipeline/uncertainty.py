"""Uncertainty stage: one item's volume in millilitres and its standard uncertainty.

volume_ml_sd combines, in quadrature:
- the reference surface's error at the item's scale, measured on the capture's own plate: the
  item's footprint is laid on bare plate, its heights there are hidden and filled from around
  exactly as the item's reference is, and the fill's RMS error is the noise term (white and
  correlated sensor error alike, whatever its correlation length, and the interpolation's own
  error with it);
- for stereo depth, the matcher's sub-pixel disparity error (measured on the capture), which
  moves an item's mean height by dZ = Z^2 / (f B) times its mean over the footprint and
  averages over the matching windows it covers; and an error of the item's mean height common
  to the whole item, which does not average (the windows at its rims straddle the step down
  to the plate, so it follows the item's relief, not the matcher's noise on flat texture);
- the edge-position uncertainty of the boundary strip (a uniform error within a pixel);
- the method's own error on noiseless depth (edge strips, the share of an occluded gap that is
  food, the reference under the item);
- for an item without a label (or the generic "food"), whose edge profile is read from the depth, the share of the
  occluded gap behind its edges that is food: the profile is read from three pixels at the
  contour, finer than a phone's smoothed depth resolves, so on sensor depth the share is
  taken as unresolved between a wall's 0 and an edge along the line of sight's 1 (uniform),
  and the term is the RMS error of the share counted, s, about it: sqrt((s - 1/2)^2 + 1/12)
  of the gap; on stereo depth the share's error was measured (the share read on stereo
  depth against the one read on exact depth, held-out simulated captures), and the term is
  that RMS error times the gap;
- the shape prior's;
- and the depth scale's, 3 x its relative sd (the shared part: the totals add it linearly).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy import ndimage

from server.pipeline.depth import ConditionedDepth, DepthMap
from server.pipeline.heights import HeightField, fill_heights
from server.pipeline.integral import Integral
from server.pipeline.plate_rim import DepthScale
from server.pipeline.shapes import Shaped
from server.pipeline.support import Support, dilate_px

M3_TO_ML = 1e6


@dataclass(frozen=True)
class UncertaintyParams:
    """probes, min_probes : places of bare plate the footprint is laid on (fewer: the window
        estimate, an upper bound);
    method_relative_sd : the plain height integral's own error on noiseless depth, measured as
        the RMS relative error on exact-depth simulator captures of the foods without a shape
        prior (bench.volume_accuracy --profiles ideal, on a seed the benchmark does not use);
    stereo_window_px : the pixels over which the stereo matcher's errors are one (its window, about
        4 pi sd_w^2): an item's mean disparity averages footprint / window independent errors;
    stereo_common_height_m : the sd of the error of an item's mean height common to the item
        (rims and walls, which do not average out): the RMS over items of the mean height
        error less its independent part, on simulated captures of FOODCAM's five models on
        both rigs (bench.stereo_sd_parts, a seed the stereo bench does not use);
    gap_share_sd : the sd of a share uniform on [0, 1] (sensor depth: the share unresolved);
    stereo_gap_share_sd : on stereo depth, the RMS difference between the share read from the
        stereo depth and the one read from exact depth on simulated captures of a seed the
        stereo bench does not use (the exact depth's own error is in method_relative_sd)."""

    probes: int = 12
    min_probes: int = 4
    method_relative_sd: float = 0.015
    gap_share_sd: float = 1.0 / np.sqrt(12.0)
    stereo_window_px: float = 80.0
    stereo_common_height_m: float = 0.00066
    stereo_gap_share_sd: float = 0.12


@dataclass(frozen=True)
class ItemVolume:
    """One item's measured volume (NaN when not measured), in the capture's true scale;
    volume_ml_sd includes the depth scale's part, which every item of the capture shares."""

    volume_ml: float
    volume_ml_sd: float
    method: str
    volume_kind: str | None = None  # as the measuring stage said (volume_kind.py)
    footprint_cm2: float | None = None
    max_height_mm: float | None = None
    warnings: tuple[str, ...] = ()


def _window_noise(resid: np.ndarray, ok: np.ndarray, side_px: int) -> float:
    """sd (metres) of the mean of `resid` over side x side windows that are >= 80 % `ok`."""
    if side_px < 1 or ok.sum() < side_px * side_px:
        return float("nan")
    r = np.where(ok, resid, 0.0)
    cnt = ndimage.uniform_filter(ok.astype(np.float64), side_px, mode="constant")
    tot = ndimage.uniform_filter(r, side_px, mode="constant")
    good = cnt >= 0.8
    if good.sum() < 10:
        return float("nan")
    means = tot[good] / cnt[good]
    return float(np.sqrt(np.mean(means**2)))


def reference_noise(
    own: np.ndarray,
    resid: np.ndarray,
    ok: np.ndarray,
    reach_px: float,
    rng: np.random.Generator,
    *,
    gap_px: int = 2,
    probes: int = 12,
    min_probes: int = 4,
) -> float:
    """RMS error (metres) of the item's mean reference height, measured on bare plate.

    own : (h, w) the item's ownership weights; resid : (h, w) plate heights above the plane
    (metres), trusted where ok : (h, w) bool; reach_px : how far from the footprint the
    reference is interpolated from (as in heights.height_field); gap_px : the support's gap
    around the footprint. NaN with fewer than min_probes places where the footprint and its
    gap fit on the plate.
    """
    foot = own > 0
    ys, xs = np.nonzero(foot)
    if len(ys) == 0:
        return float("nan")
    y0, x0 = ys.min(), xs.min()
    fh, fw = ys.max() - y0 + 1, xs.max() - x0 + 1
    pad = gap_px
    kern = np.zeros((fh + 2 * pad, fw + 2 * pad), np.uint8)
    kern[ys - y0 + pad, xs - x0 + pad] = 1
    kern = cv2.dilate(kern, np.ones((2 * pad + 1, 2 * pad + 1), np.uint8))
    # Anchors where the footprint and its gap lie wholly on trusted plate (the image's outside
    # is not plate).
    fits = cv2.erode(ok.astype(np.uint8), kern, anchor=(0, 0), borderType=cv2.BORDER_CONSTANT, borderValue=0) > 0
    ay, ax = np.nonzero(fits)
    if len(ay) < min_probes:
        return float("nan")
    pick = rng.choice(len(ay), size=min(probes, len(ay)), replace=False)
    h, w = ok.shape
    m = int(np.ceil(reach_px)) + 1
    errs = []
    for j in pick:
        # The footprint moved so that its box corner (less the gap) sits at the anchor.
        py, px = ys - y0 + pad + ay[j], xs - x0 + pad + ax[j]
        wy0, wy1 = max(py.min() - m, 0), min(py.max() + m + 1, h)
        wx0, wx1 = max(px.min() - m, 0), min(px.max() + m + 1, w)
        probe = np.zeros((wy1 - wy0, wx1 - wx0), bool)
        probe[py - wy0, px - wx0] = True
        weights = np.zeros(probe.shape)
        weights[py - wy0, px - wx0] = own[ys, xs]
        hidden = dilate_px(probe, gap_px)
        okw = ok[wy0:wy1, wx0:wx1]
        known = okw & ~hidden
        near = ndimage.distance_transform_edt(~probe) <= reach_px
        r = resid[wy0:wy1, wx0:wx1]
        fill = fill_heights(np.where(known, r, 0.0), known, np.zeros(probe.shape, int), where=near & ~known)
        if not np.isfinite(fill[probe]).all():
            continue
        # Over the footprint only: the window's other pixels (food, table) are no reference.
        w_p = weights[probe]
        errs.append(float(np.sum(w_p * (r[probe] - fill[probe])) / np.sum(w_p)))
    if len(errs) < min_probes:
        return float("nan")
    return float(np.sqrt(np.mean(np.square(errs))))


def item_volume(
    field: HeightField,
    integral: Integral,
    shaped: Shaped,
    cond: ConditionedDepth,
    depth: DepthMap,
    support: Support,
    scale: DepthScale,
    gap_px: int,
    rng: np.random.Generator,
    params: UncertaintyParams = UncertaintyParams(),
) -> ItemVolume:
    """The uncertainty stage: the item's volume corrected by the depth scale, with its sd."""
    own = field.own
    n_own = int((own > 0).sum())
    sigma_fp = reference_noise(
        own,
        support.plate_resid_m,
        support.plate,
        field.reach_px,
        rng,
        gap_px=gap_px,
        probes=params.probes,
        min_probes=params.min_probes,
    )
    if not np.isfinite(sigma_fp):
        # Too little bare plate to lay the footprint on: the spread of the plate's mean over
        # windows of the footprint's size (an upper bound: no reference subtracted).
        sigma_fp = _window_noise(support.plate_resid_m, support.plate, max(int(round(np.sqrt(n_own))), 1))
    if not np.isfinite(sigma_fp):
        sigma_fp = max(cond.noise_sigma_m, depth.step_m, 1e-4) / np.sqrt(max(n_own, 1))
    fp_m2 = integral.footprint_m2
    sd_noise = fp_m2 * sigma_fp
    edge_v = integral.volume_px_m3[integral.edge & (own > 0)]
    sd_edge = float(np.sqrt(np.sum(edge_v**2) / 12.0))
    v_m3 = shaped.volume_m3
    sd_stereo = 0.0
    st = depth.stereo
    if st is not None and np.isfinite(st.disparity_sd_px):
        seen = (own > 0) & cond.valid
        z_item = float(np.median(cond.depth_m[seen])) if seen.any() else float(np.median(cond.depth_m[cond.valid]))
        n_eff = max(n_own / params.stereo_window_px, 1.0)
        dz = st.depth_resolution_mm_at(z_item) * 1e-3
        sd_stereo = fp_m2 * float(np.hypot(dz / np.sqrt(n_eff), params.stereo_common_height_m))
    sd_gap = 0.0
    if integral.profile_read and st is not None:
        sd_gap = integral.gap_m3 * params.stereo_gap_share_sd
    elif integral.profile_read:
        # the RMS error of the share counted about a share uniform on [0, 1]
        sd_gap = integral.gap_m3 * float(np.hypot(integral.gap_share_mean - 0.5, params.gap_share_sd))
    sd_geom_m3 = float(
        np.sqrt(
            sd_noise**2
            + sd_gap**2
            + sd_edge**2
            + (shaped.relative_sd * v_m3) ** 2
            + (params.method_relative_sd * v_m3) ** 2
            + sd_stereo**2
        )
    )
    s = scale.factor
    v_ml = v_m3 * s**3 * M3_TO_ML
    sd_ml = float(np.hypot(sd_geom_m3 * s**3 * M3_TO_ML, 3.0 * scale.relative_sd * v_ml))
    warnings = field.warnings + shaped.warnings
    if v_ml < 0:
        warnings += ("the item measures below the plate (negative volume): reported as 0",)
        v_ml = 0.0
    seen_h = field.height_m[(own > 0) & np.isfinite(field.height_m)]
    max_h = float(seen_h.max()) if seen_h.size else 0.0
    return ItemVolume(
        volume_ml=float(v_ml),
        volume_ml_sd=sd_ml,
        method=shaped.method,
        volume_kind=shaped.volume_kind,
        footprint_cm2=fp_m2 * s**2 * 1e4,
        max_height_mm=max_h * s * 1000.0,
        warnings=warnings,
    )
