"""The working resolution: a capture downscaled for the pipeline still points at the same
places (a project/unproject round trip through the scaled intrinsics; taps stay on their
item's mask), and one that fits is left as it is."""

from __future__ import annotations

import numpy as np

from core.camera import Intrinsics
from server.pipeline.inputs import CaptureInputs, ItemHint
from server.pipeline.masks import mask_box
from server.pipeline.result import Artefacts, ItemResult, PipelineOutput, Quality
from server.pipeline.working import scale_intrinsics, to_upload_frame, to_working, working_size


def test_working_size_keeps_the_aspect_within_the_budget():
    w, h = working_size(4032, 3024, 1280 * 960)
    assert w * h <= 1280 * 960 and abs(w / h - 4032 / 3024) < 2e-3
    assert working_size(640, 480, 1280 * 960) == (640, 480)


def test_scaled_intrinsics_project_a_point_where_the_scaled_image_shows_it():
    k = Intrinsics(fx=3600.0, fy=3590.0, cx=2010.3, cy=1515.7, width=4032, height=3024)
    ks = scale_intrinsics(k, 1277, 957)
    rng = np.random.default_rng(0)
    xyz = rng.uniform([-0.2, -0.15, 0.3], [0.2, 0.15, 0.6], (50, 3))
    u, v = k.fx * xyz[:, 0] / xyz[:, 2] + k.cx, k.fy * xyz[:, 1] / xyz[:, 2] + k.cy
    us, vs = ks.fx * xyz[:, 0] / xyz[:, 2] + ks.cx, ks.fy * xyz[:, 1] / xyz[:, 2] + ks.cy
    # Pixel centres at integers: the same scene point lands at (u + 1/2) s - 1/2.
    np.testing.assert_allclose(us, (u + 0.5) * 1277 / 4032 - 0.5, atol=1e-9)
    np.testing.assert_allclose(vs, (v + 0.5) * 957 / 3024 - 0.5, atol=1e-9)


def test_taps_boxes_and_masks_stay_together():
    h, w = 3000, 4000
    masks = np.zeros((h, w), np.uint16)
    masks[1000:1400, 500:900] = 1
    masks[2000:2600, 3000:3500] = 2
    k = Intrinsics(fx=3600.0, fy=3600.0, cx=1999.5, cy=1499.5, width=w, height=h)
    inputs = CaptureInputs(
        rgb=np.zeros((h, w, 3), np.uint8),
        rgb_intrinsics=k,
        masks=masks,
        items=(ItemHint(label="a", point=(700.0, 1200.0)), ItemHint(label="b", box=(3000.0, 2000.0, 3499.0, 2599.0))),
        bowl_observation=(np.array([[700.0, 1200.0]] * 5), np.array([[3250.0, 2300.0]] * 5)),
    )
    out = to_working(inputs, 1000 * 750)
    assert out.rgb.shape == (750, 1000, 3) and out.masks.shape == (750, 1000)
    assert out.rgb_intrinsics.width == 1000 and out.rgb_intrinsics.fx == 900.0
    px, py = out.items[0].point
    assert out.masks[round(py), round(px)] == 1
    x0, y0, x1, y1 = out.items[1].box
    inside = out.masks[round(y0) + 1 : round(y1), round(x0) + 1 : round(x1)]
    assert inside.size and (inside == 2).all()
    rim, level = out.bowl_observation
    assert out.masks[round(rim[0, 1]), round(rim[0, 0])] == 1 and out.masks[round(level[0, 1]), round(level[0, 0])] == 2
    assert inputs.masks.shape == (h, w)  # the input is not changed
    small = CaptureInputs(rgb=np.zeros((480, 640, 3), np.uint8), rgb_intrinsics=scale_intrinsics(k, 640, 480))
    assert to_working(small, 1000 * 750) is small


def test_results_come_back_in_the_uploaded_pixels():
    """masks.png at rgb resolution and boxes in rgb pixels (API.md), whatever the working size."""
    h, w = 3000, 4000
    masks = np.zeros((h, w), np.uint16)
    masks[1000:1400, 500:900] = 1
    k = Intrinsics(fx=3600.0, fy=3600.0, cx=1999.5, cy=1499.5, width=w, height=h)
    inputs = CaptureInputs(rgb=np.zeros((h, w, 3), np.uint8), rgb_intrinsics=k, masks=masks)
    work = to_working(inputs, 1000 * 750)
    assert work.upload_size == (w, h)
    x0, y0, x1, y1 = mask_box(work.masks == 1)
    output = PipelineOutput(
        items=(ItemResult(mask_index=1, box=(x0, y0, x1, y1)),),
        reference={"type": "plate"},
        quality=Quality(valid_depth_fraction=None, stability=None),
        artefacts=Artefacts(
            item_labels=work.masks,
            reference_labels=np.zeros_like(work.masks),
            overlay_levels=((50.0, np.array([[99.5, 49.5], [0.0, 0.0]])),),  # a bowl's level, working pixels
        ),
    )
    back = to_upload_frame(output, work)
    assert back.artefacts.item_labels.shape == (h, w) and back.artefacts.reference_labels.shape == (h, w)
    # pixel centres at integers: u' = (u + 1/2) s - 1/2 with s = 4 here
    np.testing.assert_allclose(back.artefacts.overlay_levels[0][1], [[399.5, 199.5], [1.5, 1.5]])
    assert (back.artefacts.item_labels == masks).mean() > 0.999
    np.testing.assert_allclose(back.items[0].box, (500, 1000, 900, 1400), atol=1e-9)
    assert (
        to_upload_frame(
            output,
            to_working(
                CaptureInputs(rgb=np.zeros((480, 640, 3), np.uint8), rgb_intrinsics=scale_intrinsics(k, 640, 480)),
                1000 * 750,
            ),
        )
        is output
    )
