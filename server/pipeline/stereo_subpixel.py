"""Sub-pixel disparity by Gauss-Newton refinement of the matching window, with its error.

A semi-global matcher's disparities are whole pixels plus a parabola through three costs,
which on a projected dot pattern locks to whole pixels (one pixel of disparity is several
millimetres of depth at a table-top rig's range). The refinement here treats the window
around each pixel as a small image patch and solves for the shift that best explains it:
with e(d) = L(x) - R(x - d) summed over the window, d <- d - sum(e g) / sum(g^2), where g is the
right image's horizontal gradient at x - d. Both images are first normalised locally (the
mean and the contrast over a 15-pixel neighbourhood removed), so the projector's flicker and
exposure differences between the two cameras do not bias the shift. The right image is
resampled at the current disparity of each pixel (bicubic), so the window follows a slanted
surface; three iterations reach the fixed point from within half a pixel.

The least-squares fit also gives each disparity's standard error, sigma_d^2 = s^2 / sum(g^2)
with s^2 the residual variance of the window, per pixel. It treats the window's residuals as
independent, which the blurred images' are not, and reads about two thirds of the true
scatter on the simulated rigs; depth_from_stereo therefore measures its error on planes of
the capture instead (stereo.disparity_sd).
"""

from __future__ import annotations

import cv2
import numpy as np

# Gaussian weight of the refinement window, sd in pixels (about a 7x7 support).
WINDOW_SD_PX = 1.5
# Local normalisation: mean and contrast are measured over a Gaussian of this sd (pixels).
NORMALISE_SD_PX = 5.0
ITERATIONS = 3
# A step larger than this (pixels) in one iteration means the window has no clear minimum
# near the matcher's disparity: the pixel keeps its matcher value and is flagged.
MAX_STEP_PX = 1.0


def normalise(img: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """(H, W) any -> (H, W) float32 with the local mean removed and divided by the local
    contrast (both over a Gaussian of NORMALISE_SD_PX), plus a floor of 1 grey level.

    mask : (H, W) bool or None; given, the mean and contrast are those of the mask's pixels
    alone (a surface normalised by its own statistics, not by a brighter one beside it); the
    pixels near it are normalised by the same statistics, so interpolating across its border
    sees the image as it is, and pixels far from it (Gaussian weight below 1e-3) are 0."""
    a = np.asarray(img, dtype=np.float32)
    k = (0, 0)
    if mask is None:
        mu = cv2.GaussianBlur(a, k, NORMALISE_SD_PX)
        d = a - mu
        sd = np.sqrt(cv2.GaussianBlur(d * d, k, NORMALISE_SD_PX))
        return d / np.maximum(sd, 1.0)
    m = np.asarray(mask, dtype=np.float32)
    with np.errstate(divide="ignore", invalid="ignore"):
        wsum = cv2.GaussianBlur(m, k, NORMALISE_SD_PX)
        mu = cv2.GaussianBlur(a * m, k, NORMALISE_SD_PX) / wsum
        var = cv2.GaussianBlur(a * a * m, k, NORMALISE_SD_PX) / wsum - mu * mu
        out = (a - mu) / np.sqrt(np.maximum(var, 1.0))
    return np.where(wsum > 1e-3, out, 0.0).astype(np.float32)


def refine_disparity(
    left: np.ndarray, right: np.ndarray, disp: np.ndarray, valid: np.ndarray, iterations: int = ITERATIONS
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Gauss-Newton sub-pixel refinement of a rectified pair's disparities.

    left, right : (H, W) uint8 or float, rectified (a scene point at disparity d sits at
    x in the left image and x - d in the right); disp : (H, W) float disparities (px), trusted
    where valid : (H, W) bool (the windows hold valid pixels only); iterations : Gauss-Newton
    steps. Returns (disparity (H, W) float64, standard error (H, W)
    float64 px, converged (H, W) bool). Pixels outside valid are returned unchanged with
    standard error inf; pixels whose steps did not settle are not converged.
    """
    return refine_normalised(normalise(left), normalise(right), disp, valid, iterations)


def refine_normalised(
    Ln: np.ndarray, Rn: np.ndarray, disp: np.ndarray, valid: np.ndarray, iterations: int = ITERATIONS
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """refine_disparity on images already normalised (normalise), e.g. each by the statistics
    of one surface's pixels: Ln, Rn (H, W) float32; the rest as refine_disparity."""
    Ln = np.asarray(Ln, dtype=np.float32)
    Rn = np.asarray(Rn, dtype=np.float32)
    Gx = cv2.Sobel(Rn, cv2.CV_32F, 1, 0, ksize=1, scale=0.5)  # central difference
    H, W = Ln.shape
    xs, ys = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    w = valid.astype(np.float32)
    d = np.where(valid, disp, 0.0).astype(np.float32)
    ok = valid.copy()

    def wsum(a: np.ndarray) -> np.ndarray:
        return cv2.GaussianBlur(a, (0, 0), WINDOW_SD_PX)

    for _ in range(iterations):
        mapx = xs - d
        Rw = cv2.remap(Rn, mapx, ys, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)
        Gw = cv2.remap(Gx, mapx, ys, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)
        e = Ln - Rw
        num = wsum(w * e * Gw)
        den = wsum(w * Gw * Gw)
        with np.errstate(divide="ignore", invalid="ignore"):
            step = np.where(den > 1e-6, num / den, 0.0)
        big = np.abs(step) > MAX_STEP_PX
        ok &= ~big
        # e = L(x) - R(x - d): de/dd = +R'(x - d), so the Gauss-Newton step is -sum(e g) / sum(g^2)
        d = np.where(ok, d - step, d).astype(np.float32)
    # residual variance of the converged window, and the fit's standard error
    mapx = xs - d
    Rw = cv2.remap(Rn, mapx, ys, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)
    Gw = cv2.remap(Gx, mapx, ys, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)
    e = Ln - Rw
    # effective number of samples of a Gaussian window: 4 pi sd^2
    n_eff = 4.0 * np.pi * WINDOW_SD_PX**2
    s2 = wsum(w * e * e) / np.maximum(wsum(w), 1e-6) * n_eff / max(n_eff - 1.0, 1.0)
    g2 = wsum(w * Gw * Gw) / np.maximum(wsum(w), 1e-6) * n_eff
    with np.errstate(divide="ignore", invalid="ignore"):
        se = np.sqrt(s2 / g2)
    out = np.where(ok, d.astype(np.float64), np.asarray(disp, dtype=np.float64))
    se = np.where(ok & np.isfinite(se), se, np.inf).astype(np.float64)
    return out, se, ok
