"""overlay.png of a result version: drawn the first time it is asked for, then kept.

A run stores what the picture is made of (the item label image, a bowl's volume levels, both in
the upload's pixels) and the result's items; the picture itself is drawn from those and the
capture's stored rgb by server.pipeline.overlay.draw_overlay at the working resolution, so the
capture's own request does not wait for a picture that may be looked at later or never. The
first request for it stores it as the version's `overlay` artefact; two first requests at once
store the same bytes once. Keeping it is best effort: a request that drew the picture answers
with it even if the database will not take it now.

`overlay_thumbnail` is the picture at thumbnail size for lists: from the kept overlay when there
is one, else drawn small (a JPEG photo decoded at a reduced scale, a PNG one averaged down;
the masks and outlines without captions or a bowl's levels) and not kept, so a first look at a
long list does not draw and store every full-size overlay.
"""

from __future__ import annotations

import json
import logging
import threading
from collections.abc import Callable
from contextlib import AbstractContextManager

import cv2
import numpy as np
from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session

from core.errors import DecodeError
from server.blobs import BlobStore
from server.db.models import Capture, Result, ResultArtefact
from server.pipeline.decode import decode_rgb, image_format
from server.pipeline.overlay import draw_overlay, encode_png_rgb
from server.pipeline.working import working_size

log = logging.getLogger(__name__)


def levels_json(levels: tuple[tuple[float, np.ndarray], ...]) -> bytes:
    """A bowl's drawn volume levels as stored with its result version (points in upload pixels)."""
    doc = [{"volume_ml": float(v), "points": np.round(np.asarray(p, dtype=np.float64), 2).tolist()} for v, p in levels]
    return json.dumps(doc, separators=(",", ":")).encode()


def _levels(data: bytes | None, scale: tuple[float, float]) -> tuple[tuple[float, np.ndarray], ...]:
    """Stored levels, their points taken from upload pixels to the drawing's by scale (sx, sy)."""
    if not data:
        return ()
    s = np.asarray(scale)
    return tuple(
        (float(level["volume_ml"]), (np.asarray(level["points"], dtype=np.float64).reshape(-1, 2) + 0.5) * s - 0.5)
        for level in json.loads(data)
    )


def _rgb(blobs: BlobStore, capture: Capture) -> np.ndarray:
    blob = next(b for b in capture.blobs if b.kind == "rgb")
    meta = capture.metadata_json["rgb"]
    return decode_rgb(blobs.get(blob.sha256), expect=(meta["width"], meta["height"]))


def overlay_png(
    session: Session,
    blobs: BlobStore,
    artefact: Callable[[Result | None, str], bytes | None],
    capture: Capture,
    result: Result | None,
    *,
    working_pixels: int,
    slot: Callable[[], AbstractContextManager],
) -> bytes:
    """The overlay of `result` (the rgb image alone when there is no measured result).

    artefact : reads one artefact of a result version (Processor.artefact)
    working_pixels : the pipeline's working resolution (Limits.working_pixels): the picture
        has the size a run measures at
    slot : a place among the process's bounded runs (Processor.slot): drawing decodes the
        full upload, so concurrent drawings are bounded like runs
    """
    stored = artefact(result, "overlay")
    if stored is not None:
        return stored
    labels_png = artefact(result, "item_labels")
    with slot():
        rgb = _rgb(blobs, capture)
        if labels_png is None:  # not measured (yet), or failed: the photo as it is
            return encode_png_rgb(rgb)
        h, w = rgb.shape[:2]
        ww, wh = working_size(w, h, working_pixels)
        labels = cv2.imdecode(np.frombuffer(labels_png, np.uint8), cv2.IMREAD_UNCHANGED)
        if (ww, wh) != (w, h):
            rgb = cv2.resize(rgb, (ww, wh), interpolation=cv2.INTER_AREA)
        if labels.shape != (wh, ww):
            labels = cv2.resize(labels, (ww, wh), interpolation=cv2.INTER_NEAREST)
        levels = _levels(artefact(result, "overlay_levels"), (ww / w, wh / h))
        data = encode_png_rgb(draw_overlay(rgb, labels, list(result.body.get("items", [])), levels=levels))
    _keep(session, blobs, result, data)
    return data


def _keep(session: Session, blobs: BlobStore, result: Result, data: bytes) -> None:
    """Store the drawn picture as the version's artefact. A concurrent first request may have
    stored it already (the same bytes: drawing is deterministic), and a database that will not
    take the row now only means the next request draws it again."""
    try:
        sha = blobs.put(data)
        session.add(
            ResultArtefact(
                result_id=result.id, kind="overlay", sha256=sha, size_bytes=len(data), content_type="image/png"
            )
        )
        session.commit()
    except (SQLAlchemyError, OSError) as exc:
        session.rollback()
        log.info("overlay of result %s not kept (%s): it is drawn again next time", result.id, type(exc).__name__)


# Thumbnails drawn at once: each decodes a photo (a PNG whole) and a full-size label image, so a
# long list asked for at once must not decode all of them side by side. They do not take the
# run slots, so a list does not wait behind the captures being measured.
_THUMBNAILS = threading.BoundedSemaphore(2)


def overlay_thumbnail(
    blobs: BlobStore,
    artefact: Callable[[Result | None, str], bytes | None],
    capture: Capture,
    result: Result | None,
    width: int,
) -> np.ndarray:
    """(h, width, 3) uint8 RGB: the overlay of `result` at `width` pixels wide (the photo alone
    when there is no measured result)."""
    stored = artefact(result, "overlay")
    if stored is not None:
        return _fit(cv2.cvtColor(_decoded(stored, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB), width)
    with _THUMBNAILS:
        blob = next(b for b in capture.blobs if b.kind == "rgb")
        full_w = int(capture.metadata_json["rgb"]["width"])
        factor, reduce = next(((f, flag) for f, flag in _REDUCED if full_w // f >= 2 * width), (1, cv2.IMREAD_COLOR))
        data = blobs.get(blob.sha256)
        if image_format(data) == "jpeg":
            # JPEG decodes at 1/2, 1/4 or 1/8 scale for little more than the cost of reading it
            photo = _decoded(data, reduce | cv2.IMREAD_IGNORE_ORIENTATION)
        else:
            # OpenCV's reduced decode of a PNG decodes it whole and shrinks it bilinearly, which
            # aliases fine texture: it is averaged down instead
            photo = _decoded(data, cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
            if factor > 1:
                size = (photo.shape[1] // factor, photo.shape[0] // factor)
                photo = cv2.resize(photo, size, interpolation=cv2.INTER_AREA)
        rgb = cv2.cvtColor(photo, cv2.COLOR_BGR2RGB)
        labels_png = artefact(result, "item_labels")
        if labels_png is None:
            return _fit(rgb, width)
        labels = _decoded(labels_png, cv2.IMREAD_UNCHANGED)
        h, w = rgb.shape[:2]
        labels = cv2.resize(labels, (w, h), interpolation=cv2.INTER_NEAREST)
        return _fit(draw_overlay(rgb, labels, list(result.body.get("items", [])), captions=False), width)


_REDUCED = ((8, cv2.IMREAD_REDUCED_COLOR_8), (4, cv2.IMREAD_REDUCED_COLOR_4), (2, cv2.IMREAD_REDUCED_COLOR_2))


def _decoded(data: bytes, flags: int) -> np.ndarray:
    image = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    if image is None:
        raise DecodeError("a stored picture could not be decoded")
    return image


def _fit(rgb: np.ndarray, width: int) -> np.ndarray:
    h, w = rgb.shape[:2]
    height = max(1, round(h * width / w))
    return cv2.resize(rgb, (width, height), interpolation=cv2.INTER_AREA)
