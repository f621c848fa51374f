"""Depth conditioning: what is dropped, what is kept, and that nothing is biased."""

from __future__ import annotations

import numpy as np
import pytest

from core.errors import InvalidInput
from server.pipeline.depth import condition_depth, masked_bilateral, stability_score


def test_zeros_negatives_nan_and_low_confidence_are_dropped():
    z = np.full((20, 30), 0.4)
    z[0, 0], z[0, 1], z[0, 2] = 0.0, -1.0, np.nan
    conf = np.ones_like(z)
    conf[5, 5] = 0.05
    c = condition_depth(z, conf)
    assert not c.valid[0, 0] and not c.valid[0, 1] and not c.valid[0, 2] and not c.valid[5, 5]
    assert c.valid.sum() == z.size - 4
    assert c.valid_fraction == pytest.approx((z.size - 4) / z.size)
    assert np.all(c.depth_m[~c.valid] == 0)


def test_iqr_removes_spikes_without_biasing_the_mean():
    rng = np.random.default_rng(4)
    z = 0.4 + rng.normal(0, 0.001, (90, 160))
    spikes = rng.choice(z.size, 40, replace=False)
    z.flat[spikes[:20]] += 0.05
    z.flat[spikes[20:]] -= 0.05
    c = condition_depth(z)
    assert not c.valid.flat[spikes].any()  # every spike removed
    # Tukey's far-out fence removes ~2e-6 of Gaussian pixels: at most a handful of others.
    assert c.removed_outliers <= 40 + 10
    # The kept mean equals the true 0.4 m within the noise's standard error (1e-3/sqrt(14k)).
    assert c.depth_m[c.valid].mean() == pytest.approx(0.4, abs=5e-5)
    assert c.noise_sigma_m == pytest.approx(0.001, rel=0.15)  # MAD estimate of sigma


def test_bilateral_keeps_a_step_edge_and_ignores_holes():
    z = np.full((10, 20), 0.40)
    z[:, 10:] = 0.37  # a 3 cm step
    valid = np.ones_like(z, bool)
    valid[4, 3] = False
    out = masked_bilateral(np.where(valid, z, 0.0), valid, sigma_space_px=1.0, sigma_range_m=0.003)
    # 3 cm is 10 range sigmas: the weight across the edge is exp(-50), the step stays exact.
    np.testing.assert_allclose(out[:, :10][valid[:, :10]], 0.40, atol=1e-9)
    np.testing.assert_allclose(out[:, 10:], 0.37, atol=1e-9)
    assert out[4, 3] == 0.0  # a hole stays a hole, and its zero leaks nowhere


def test_shape_mismatch_is_a_clear_error():
    with pytest.raises(InvalidInput, match="confidence"):
        condition_depth(np.ones((9, 16)), np.ones((8, 16)))


def test_stability_is_one_when_perfect_and_falls_with_each_factor():
    assert stability_score(1.0, 0.0, 0.0) == 1.0
    assert stability_score(0.5, 0.0, 0.0) == pytest.approx(0.5)
    assert stability_score(1.0, 0.005, 0.0) == pytest.approx(np.exp(-1))
    assert stability_score(1.0, 0.0, 1.0) == pytest.approx(0.5)


def test_bilateral_equals_the_direct_sum_over_every_offset():
    """Each range weight is computed once for a pair of pixels; the result is the plain
    weighted mean over the window, bit for bit."""
    rng = np.random.default_rng(8)
    for radius in (1, 2, 3):
        z = 0.3 + rng.normal(0, 0.002, (23, 31))
        valid = rng.random(z.shape) > 0.2
        zv = np.where(valid, z, 0.0)
        zp, vp = np.pad(zv, radius), np.pad(valid.astype(np.float64), radius)
        num, den = np.zeros(z.shape), np.zeros(z.shape)
        for dy in range(-radius, radius + 1):
            for dx in range(-radius, radius + 1):
                zn = zp[radius + dy : radius + dy + z.shape[0], radius + dx : radius + dx + z.shape[1]]
                vn = vp[radius + dy : radius + dy + z.shape[0], radius + dx : radius + dx + z.shape[1]]
                wgt = np.exp(-(dx * dx + dy * dy) / 2.0) * np.exp(-((zn - zv) ** 2) / (2.0 * 0.003**2)) * vn
                num += wgt * zn
                den += wgt
        want = np.where(valid & (den > 0), num / np.where(den > 0, den, 1.0), 0.0)
        np.testing.assert_array_equal(masked_bilateral(z, valid, 1.0, 0.003, radius_px=radius), want)
