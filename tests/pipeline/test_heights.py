"""heights.fill_heights: the harmonic fill of missing heights."""

from __future__ import annotations

import numpy as np
import pytest

from server.pipeline.heights import fill_heights


@pytest.mark.parametrize(
    "hole",
    [
        (slice(30, 40), slice(10, 150)),
        (slice(5, 85), slice(70, 80)),
        (slice(20, 70), slice(40, 120)),
        (slice(1, 89), slice(1, 159)),
    ],
)
def test_a_hole_in_a_plane_is_filled_with_the_plane(hole):
    # A plane is harmonic, so its Laplace fill is itself, whichever way the hole is long and
    # whichever solver (banded or sparse) the hole's size selects.
    yy, xx = np.mgrid[0:90, 0:160]
    z = 0.01 + 1e-4 * xx - 2e-4 * yy
    known = np.ones(z.shape, bool)
    known[hole] = False
    out = fill_heights(np.where(known, z, 0.0), known, np.zeros(z.shape, int))
    np.testing.assert_allclose(out, z, atol=1e-12)


def test_a_region_is_filled_only_from_its_own_pixels():
    z = np.zeros((20, 30))
    region = np.zeros((20, 30), int)
    region[:, 15:] = 1
    z[:, 15:] = 0.05
    known = np.ones(z.shape, bool)
    known[5:15, 10:20] = False  # a hole across the boundary
    known[0:3, 25:30] = False
    region[0:3, 25:30] = 2  # a region of its own with no known pixel: stays unknown
    out = fill_heights(z, known, region)
    assert np.allclose(out[5:15, 10:15], 0.0) and np.allclose(out[5:15, 15:20], 0.05)
    assert np.isnan(out[0:3, 25:30]).all()
