"""The per-item stages computed in a window around each item give the whole image's numbers."""

from __future__ import annotations

import dataclasses

import numpy as np

from server.pipeline.run import measure_scene
from server.pipeline.window import Window

from .analytic import Box, Pose, SphericalCap, render


def test_crop_and_paste_keep_the_window_in_place():
    mask = np.zeros((9, 12), bool)
    mask[1, 10] = mask[3, 4] = True
    win = Window.around(mask, 2)
    assert (win.y0, win.y1, win.x0, win.x1) == (0, 6, 2, 12)  # cut at the top and right edges
    image = np.arange(9 * 12 * 3, dtype=float).reshape(9, 12, 3)
    pasted = win.paste(win.crop(image), np.nan)
    assert np.array_equal(pasted[0:6, 2:12], image[0:6, 2:12])
    assert np.isnan(pasted[6:]).all() and np.isnan(pasted[:, :2]).all()
    assert Window.around(np.zeros((4, 5), bool), 3) == Window(0, 4, 0, 5, (4, 5))


def test_windowed_items_measure_as_on_the_whole_image(monkeypatch):
    # Noise and holes make every fill, the local plane's RANSAC draws and the edge profile
    # read count; one item lies at the image's edge, where its window is cut. Equal to the
    # last bit: the windows hold every neighbourhood the stages read.
    rng = np.random.default_rng(3)
    solids = [
        SphericalCap(r_m=0.03, h_m=0.02, centre_xy=(-0.05, 0.0)),
        Box(lo=(0.02, -0.02, 0.0), hi=(0.06, 0.02, 0.025)),
        SphericalCap(r_m=0.025, h_m=0.015, centre_xy=(0.15, 0.1)),
    ]
    inputs, masks = render(solids, Pose(tilt_deg=15.0, distance_m=0.4))
    z = inputs.depth_m + rng.normal(0.0, 0.0015, inputs.depth_m.shape).astype(np.float32)
    z[rng.random(z.shape) < 0.05] = 0.0
    inputs = dataclasses.replace(inputs, depth_m=z)
    labels = ["rice", "brownie", None]
    windowed = measure_scene(inputs, masks, labels).items
    monkeypatch.setattr(
        Window,
        "around",
        classmethod(lambda cls, mask, margin_px: cls(0, *mask.shape[:1], 0, mask.shape[1], mask.shape)),
    )
    whole = measure_scene(inputs, masks, labels).items
    assert all(np.isfinite(it.volume_ml) for it in whole)
    assert [repr(it) for it in windowed] == [repr(it) for it in whole]
