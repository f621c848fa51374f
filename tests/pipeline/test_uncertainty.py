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
