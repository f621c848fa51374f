"""Food masks from the segmenter never overlap (segment.exclusive_masks)."""

from __future__ import annotations

import numpy as np

from server.pipeline.detections import Detection
from server.pipeline.segment import exclusive_masks


def _det(label: str, mask: np.ndarray) -> Detection:
    ys, xs = np.nonzero(mask)
    return Detection(
        label=label,
        score=0.9,
        box=(float(xs.min()), float(ys.min()), float(xs.max() + 1), float(ys.max() + 1)),
        mask=mask,
    )


def test_a_shared_pixel_goes_to_the_mask_most_probable_there():
    a = np.zeros((20, 30), bool)
    a[2:12, 2:20] = True
    b = np.zeros((20, 30), bool)
    b[5:18, 15:28] = True  # overlaps a on rows 5-11, columns 15-19
    pa = np.where(a, 0.9, 0.0).astype(np.float32)
    pb = np.where(b, 0.6, 0.0).astype(np.float32)
    pb[5:12, 18:20] = 0.95  # b is the more probable on the overlap's last two columns
    out = exclusive_masks([(_det("rice", a), pa), (_det("egg", b), pb)])
    assert [d.label for d in out] == ["rice", "egg"]
    assert not (out[0].mask & out[1].mask).any()
    assert (out[0].mask | out[1].mask).sum() == (a | b).sum()  # nothing is lost
    assert out[0].mask[5:12, 15:18].all() and not out[0].mask[5:12, 18:20].any()
    assert out[1].box == (15.0, 5.0, 28.0, 18.0)
    assert out[0].box == (2.0, 2.0, 20.0, 12.0)  # rows 2-4 keep columns 18-19


def test_masks_without_overlap_are_returned_unchanged_and_an_emptied_one_is_dropped():
    a = np.zeros((10, 10), bool)
    a[:5] = True
    b = ~a
    da, db = _det("rice", a), _det("egg", b)
    assert exclusive_masks([(da, a.astype(np.float32)), (db, b.astype(np.float32))]) == [da, db]
    inner = np.zeros((10, 10), bool)
    inner[1:3, 1:3] = True  # wholly inside a, and less probable there
    out = exclusive_masks(
        [(da, np.full((10, 10), 0.9, np.float32)), (_det("pea", inner), np.full((10, 10), 0.5, np.float32))]
    )
    assert [d.label for d in out] == ["rice"]


def _exclusive_on_the_whole_image(detections, min_area_px):
    """The rule of exclusive_masks written plainly, on every pixel of the image."""
    masks = np.stack([d.mask for d, _ in detections])
    shared = masks.sum(axis=0) > 1
    owner = np.argmax(np.where(masks, np.stack([p for _, p in detections]), -np.inf), axis=0)
    out = []
    for k, (d, _) in enumerate(detections):
        m = d.mask & ~(shared & (owner != k))
        if m.sum() >= max(min_area_px, 1):
            out.append((d.label, m))
    return out


def test_the_owners_found_on_the_overlaps_box_are_those_of_the_whole_image():
    rng = np.random.default_rng(0)
    for _ in range(300):
        h, w = rng.integers(5, 40, 2)
        dets = []
        for k in range(rng.integers(2, 5)):
            mask = np.zeros((h, w), bool)
            y0, x0 = rng.integers(0, h - 1), rng.integers(0, w - 1)
            mask[y0 : y0 + rng.integers(1, h), x0 : x0 + rng.integers(1, w)] = True
            mask &= rng.random((h, w)) < 0.8
            mask[y0, x0] = True
            # probabilities in tenths: ties, which go to the first mask
            dets.append((_det(f"food{k}", mask), np.round(rng.random((h, w)), 1).astype(np.float32)))
        min_area = int(rng.integers(1, 20))
        # without overlaps every detection is returned as it came, as on the whole image
        expected = _exclusive_on_the_whole_image(dets, min_area)
        if not any((a.mask & b.mask).any() for i, (a, _) in enumerate(dets) for b, _ in dets[i + 1 :]):
            expected = [(d.label, d.mask) for d, _ in dets]
        got = exclusive_masks(dets, min_area)
        assert [d.label for d in got] == [label for label, _ in expected]
        for d, (_, m) in zip(got, expected):
            assert np.array_equal(d.mask, m)
            ys, xs = np.nonzero(m)
            assert d.box == (float(xs.min()), float(ys.min()), float(xs.max() + 1), float(ys.max() + 1))
