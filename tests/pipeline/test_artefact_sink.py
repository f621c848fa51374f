"""run_pipeline hands each picture over once it is final, exactly as the output holds it, and the
processor stores what was handed over, or the output's own picture where they differ."""

from __future__ import annotations

import dataclasses
import threading

import cv2
import numpy as np

from core.metadata import CaptureMetadata
from server.blobs import LocalBlobStore
from server.pipeline.decode import Limits, decode_capture
from server.pipeline.parallel import pool
from server.pipeline.result import Artefacts
from server.pipeline.run import run_pipeline
from server.processing import ArtefactWrites
from tests.server.synthetic import make_box_capture

IMAGES = ("item_labels", "reference_labels", "depth_used")


def _inputs(limits: Limits = Limits()):
    cap = make_box_capture(0, with_masks=True)
    parts = {k: v[1] for k, v in cap.files.items()}
    return decode_capture(CaptureMetadata.model_validate(cap.metadata), parts, limits=limits)


def _picture(out, kind: str) -> np.ndarray:
    a = out.artefacts
    return {"item_labels": a.item_labels, "reference_labels": a.reference_labels, "depth_used": a.depth_used_m}[kind]


def test_the_pictures_handed_over_are_the_outputs():
    handed: dict[str, np.ndarray] = {}
    out = run_pipeline(_inputs(), artefacts=handed.__setitem__)
    assert sorted(handed) == sorted(IMAGES)
    for kind in IMAGES:
        assert handed[kind] is _picture(out, kind)


def test_labels_scaled_up_to_a_larger_upload_are_not_handed_over():
    # Measured at 160x120 for a 320x240 upload: the label images are made at the end, in the
    # upload's pixels, and only the depth used is handed over early.
    inputs = _inputs(Limits(working_pixels=160 * 120))
    assert inputs.upload_size == (320, 240)
    handed: dict[str, np.ndarray] = {}
    out = run_pipeline(inputs, artefacts=handed.__setitem__)
    assert sorted(handed) == ["depth_used"] and handed["depth_used"] is out.artefacts.depth_used_m
    assert out.artefacts.item_labels.shape == (240, 320)


def test_stored_artefacts_are_the_outputs_even_when_a_handed_over_one_differs(tmp_path):
    blobs = LocalBlobStore(tmp_path)
    writes = ArtefactWrites(blobs)
    out = run_pipeline(_inputs(), artefacts=writes)
    # Stored as handed over: the blobs decode to the output's pictures.
    stored = writes.stored(out)
    assert sorted(stored) == sorted(IMAGES)
    labels = cv2.imdecode(np.frombuffer(blobs.get(stored["item_labels"][0]), np.uint8), cv2.IMREAD_UNCHANGED)
    assert np.array_equal(labels, out.artefacts.item_labels)
    assert stored["item_labels"][1] == len(blobs.get(stored["item_labels"][0]))

    # An output whose picture is not the one handed over stores its own.
    changed = out.artefacts.item_labels.copy()
    changed[0, 0] = 7
    other = dataclasses.replace(out, artefacts=dataclasses.replace(out.artefacts, item_labels=changed))
    restored = writes.stored(other)
    assert restored["reference_labels"] == stored["reference_labels"]
    again = cv2.imdecode(np.frombuffer(blobs.get(restored["item_labels"][0]), np.uint8), cv2.IMREAD_UNCHANGED)
    assert np.array_equal(again, changed)


def test_the_pictures_handed_over_are_not_written_on_the_pipelines_threads(tmp_path):
    # A store whose writes hang: the pipeline's pool, shared by every run in the process, must
    # stay free for OpenCV work while they wait (the writes go to the store's writer threads).
    release = threading.Event()

    class Hanging(LocalBlobStore):
        def put(self, data: bytes) -> str:
            release.wait(10.0)
            return super().put(data)

    blobs = Hanging(tmp_path)
    depth = np.full((12, 16), 0.5, dtype=np.float32)
    try:
        # one picture handed over per pool thread, as by that many runs side by side
        runs = [ArtefactWrites(blobs) for _ in range(pool()._max_workers)]
        for writes in runs:
            writes("depth_used", depth)
        assert pool().submit(lambda: "free").result(timeout=5.0) == "free"
    finally:
        release.set()
    out = dataclasses.replace(run_pipeline(_inputs()), artefacts=Artefacts(depth_used_m=depth))
    for writes in runs:
        sha, size = writes.stored(out)["depth_used"]
        assert size == len(blobs.get(sha))
