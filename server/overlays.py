"""overlay.png of a result version: drawn the first time it is asked for, then kept.

A run stores what the picture is made of (the item label image, a bowl's volume levels) and
the result's items; the picture itself is drawn from those and the capture's stored rgb by
server.pipeline.overlay.draw_overlay at the working resolution, the one the run measured at.
Most captures of a study are never looked at one by one, so a run does not spend its time
(or the blob store its space) on a picture nobody opens. The first request stores it as the
version's `overlay` artefact; two first requests at once store the same bytes once.
"""

from __future__ import annotations

import json

import cv2
import numpy as np
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from server.blobs import BlobStore
from server.db.models import Capture, Result, ResultArtefact
from server.pipeline.decode import decode_rgb
from server.pipeline.overlay import draw_overlay, encode_png_rgb
from server.pipeline.working import working_size


def levels_json(levels: tuple[tuple[float, np.ndarray], ...]) -> bytes:
    """A bowl's drawn volume levels as stored with its result version."""
    doc = [{"volume_ml": float(v), "points": np.round(np.asarray(p, dtype=np.float64), 2).tolist()} for v, p in levels]
    return json.dumps(doc, separators=(",", ":")).encode()


def _levels(data: bytes | None) -> tuple[tuple[float, np.ndarray], ...]:
    if not data:
        return ()
    return tuple(
        (float(level["volume_ml"]), np.asarray(level["points"], dtype=np.float64)) for level in json.loads(data)
    )


def _artefact(blobs: BlobStore, result: Result, kind: str) -> bytes | None:
    for a in result.artefacts:
        if a.kind == kind:
            return blobs.get(a.sha256)
    return None


def _rgb(blobs: BlobStore, capture: Capture) -> np.ndarray:
    blob = next(b for b in capture.blobs if b.kind == "rgb")
    meta = capture.metadata_json["rgb"]
    return decode_rgb(blobs.get(blob.sha256), expect=(meta["width"], meta["height"]))


def overlay_png(
    session: Session, blobs: BlobStore, capture: Capture, result: Result | None, working_pixels: int
) -> bytes:
    """The overlay of `result` (the rgb image alone when there is no measured result).

    working_pixels : the pipeline's working resolution (Limits.working_pixels), so the picture
        has the size the run measured at and the levels' pixels fall where they were drawn.
    """
    stored = None if result is None else _artefact(blobs, result, "overlay")
    if stored is not None:
        return stored
    rgb = _rgb(blobs, capture)
    labels_png = None if result is None else _artefact(blobs, result, "item_labels")
    if labels_png is None:  # not measured (yet), or failed: the photo as it is
        return encode_png_rgb(rgb)
    h, w = rgb.shape[:2]
    ww, wh = working_size(w, h, working_pixels)
    labels = cv2.imdecode(np.frombuffer(labels_png, np.uint8), cv2.IMREAD_UNCHANGED)
    if (ww, wh) != (w, h):
        rgb = cv2.resize(rgb, (ww, wh), interpolation=cv2.INTER_AREA)
    if labels.shape != (wh, ww):
        labels = cv2.resize(labels, (ww, wh), interpolation=cv2.INTER_NEAREST)
    picture = draw_overlay(
        rgb, labels, list(result.body.get("items", [])), levels=_levels(_artefact(blobs, result, "overlay_levels"))
    )
    data = encode_png_rgb(picture)
    _keep(session, blobs, result, data)
    return data


def _keep(session: Session, blobs: BlobStore, result: Result, data: bytes) -> None:
    """Store the drawn picture as the version's artefact; a concurrent first request may have
    stored it already (the same bytes: drawing is deterministic)."""
    sha = blobs.put(data)
    session.add(
        ResultArtefact(result_id=result.id, kind="overlay", sha256=sha, size_bytes=len(data), content_type="image/png")
    )
    try:
        session.commit()
    except IntegrityError:
        session.rollback()
