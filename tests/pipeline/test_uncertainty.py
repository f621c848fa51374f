"""uncertainty.reference_noise: where the item's footprint is laid on bare plate."""

from __future__ import annotations

import numpy as np

from server.pipeline.uncertainty import reference_noise


def test_the_footprint_and_its_gap_are_laid_only_inside_the_image():
    # A 3 x 3 footprint with a 2-pixel gap spans 7 x 7 pixels: on a 20 x 20 plate it fits at
    # 14 x 14 places, none reaching past the image's edge. A flat plate is filled exactly, so
    # the noise is 0 with min_probes at the number of places, and unknown (NaN) with one more.
    own = np.zeros((20, 20))
    own[8:11, 8:11] = 1.0
    ok = np.ones((20, 20), bool)
    resid = np.zeros((20, 20))
    places = 14 * 14
    rng = np.random.default_rng(0)
    assert reference_noise(own, resid, ok, 2.0, rng, gap_px=2, probes=places, min_probes=places) == 0.0
    assert np.isnan(reference_noise(own, resid, ok, 2.0, rng, gap_px=2, probes=places, min_probes=places + 1))


def test_a_probe_beside_food_or_table_still_measures_the_plate():
    # Pixels that are not plate (the food itself, the table) in a probe's window are neither
    # reference nor footprint: they must not turn the probe's error into NaN. A plate at a
    # constant height is filled exactly, so every probe reads 0.
    h, w = 40, 40
    own = np.zeros((h, w))
    own[18:22, 18:22] = 1.0
    ok = np.ones((h, w), bool)
    ok[16:24, 16:24] = False  # the item and its gap
    ok[:, :3] = False  # the table at the plate's edge
    resid = np.full((h, w), 0.0015)
    rng = np.random.default_rng(0)
    sigma = reference_noise(own, resid, ok, 4.0, rng, gap_px=2, probes=12, min_probes=4)
    assert np.isfinite(sigma) and sigma < 1e-9
