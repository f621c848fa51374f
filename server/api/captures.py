"""/v1/captures: ingest (multipart), read, reprocess, and the pictures of a result
(depth.png, overlay.png, masks.png)."""

from __future__ import annotations

from typing import Annotated, Literal

import numpy as np
from fastapi import APIRouter, Query, Response
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse
from sqlalchemy import select
from sqlalchemy.orm import Session

from core.errors import Forbidden, NotFound
from core.metadata import CaptureMetadata
from server.api.deps import (
    BlobsDep,
    PrincipalDep,
    ProcessorDep,
    QueueDep,
    ResearcherDep,
    SessionDep,
    SessionFactoryDep,
    SettingsDep,
)
from server.api.responses import PNG_RESPONSE, errors
from server.api.upload import OPENAPI_BODY, UploadDep
from server.auth import Principal, can_read_capture
from server.blobs import BlobStore
from server.db.models import Capture, Result
from server.ingest import submit_capture
from server.overlays import overlay_png, overlay_thumbnail
from server.pipeline.decode import decode_depth, encode_depth_png16_mm
from server.processing import Processor
from server.schemas import CaptureOut, ResultVersionOut
from server.views import capture_out, version_out

router = APIRouter(prefix="/v1/captures", tags=["captures"])


def _readable_capture(session, principal: Principal, capture_pk: str) -> Capture:
    capture = session.get(Capture, capture_pk)
    if capture is None:
        raise NotFound(f"no capture with id {capture_pk!r}: use the 'id' returned by POST /v1/captures")
    if not can_read_capture(principal, capture):
        raise Forbidden(
            "this token may not read this capture: devices read their own captures, researchers those of their study"
        )
    return capture


@router.post(
    "",
    status_code=201,
    response_model=CaptureOut,
    openapi_extra=OPENAPI_BODY,
    responses={
        202: {"model": CaptureOut, "description": "stored, queued for a worker"},
        **errors(400, 401, 403, 413, 415, 422),
    },
)
async def create_capture(
    upload: UploadDep,
    session_factory: SessionFactoryDep,
    blobs: BlobsDep,
    principal: PrincipalDep,
    processor: ProcessorDep,
    settings: SettingsDep,
    queue: QueueDep,
):
    """Store a capture (metadata + images) and, on the embedded default, measure it before answering;
    with a job queue (FOODVOL_JOB_QUEUE) it is stored with its job and answered 202."""
    answer = await run_in_threadpool(
        submit_capture,
        session_factory,
        blobs,
        processor,
        principal,
        upload,
        settings.limits,
        settings.process_inline,
        queue.defer if queue is not None else None,
    )
    headers = {"Location": f"/v1/captures/{answer.capture_pk}"}
    if answer.replayed:
        headers["Idempotent-Replayed"] = "true"
    return JSONResponse(answer.body, status_code=answer.status, headers=headers)


@router.get("/{id}", response_model=CaptureOut, responses=errors(401, 403, 404))
def get_capture(id: str, session: SessionDep, principal: PrincipalDep):
    """The capture, its status and its current result."""
    return capture_out(_readable_capture(session, principal, id))


@router.get("/{id}/results", response_model=list[ResultVersionOut], responses=errors(401, 403, 404))
def list_result_versions(id: str, session: SessionDep, principal: PrincipalDep):
    """Every processing run of the capture, oldest first (failed runs included)."""
    capture = _readable_capture(session, principal, id)
    rows = session.scalars(select(Result).where(Result.capture_pk == capture.id).order_by(Result.version)).all()
    return [version_out(r) for r in rows]


@router.post(
    "/{id}/reprocess",
    response_model=CaptureOut,
    responses={202: {"model": CaptureOut, "description": "queued for a worker"}, **errors(401, 403, 404, 409)},
)
def reprocess_capture(id: str, session: SessionDep, principal: ResearcherDep, processor: ProcessorDep, queue: QueueDep):
    """Run the pipeline again; the new result becomes a new version, the old ones are kept. With a
    job queue the run is left to a worker (202)."""
    capture = _readable_capture(session, principal, id)
    if queue is not None:
        queue.reprocess(session, capture)
        body = CaptureOut.model_validate(capture_out(capture)).model_dump(mode="json")
        return JSONResponse(body, status_code=202)
    processor.process(capture.id, again=True)
    session.expire_all()
    return capture_out(session.get(Capture, capture.id))


VersionQ = Annotated[
    int | None, Query(ge=1, description="a result version (GET /v1/captures/{id}/results); default the current one")
]


def _result(session, capture: Capture, version: int | None) -> Result | None:
    if version is None:
        return capture.current_result if capture.status == "done" else None
    result = session.scalar(select(Result).where(Result.capture_pk == capture.id, Result.version == version))
    if result is None:
        raise NotFound(
            f"capture {capture.id!r} has no result version {version}: see GET /v1/captures/{capture.id}/results"
        )
    return result


def _png(data: bytes) -> Response:
    return Response(content=data, media_type="image/png")


@router.get("/{id}/depth.png", response_class=Response, responses={**PNG_RESPONSE, **errors(401, 403, 404)})
def get_depth_png(
    id: str,
    session: SessionDep,
    principal: PrincipalDep,
    blobs: BlobsDep,
    processor: ProcessorDep,
    result_version: VersionQ = None,
):
    """16-bit PNG (mm) of the depth the volume was computed from, at depth resolution."""
    capture = _readable_capture(session, principal, id)
    data = processor.artefact(_result(session, capture, result_version), "depth_used")
    if data is not None:
        return _png(data)
    by_kind = {b.kind: b for b in capture.blobs}
    if "depth" not in by_kind:
        raise NotFound("this capture has no depth map yet (stereo captures get one once the stereo stage ran)")
    # The depth stage has not produced conditioned depth (e.g. a later stage failed first):
    # serve the decoded input depth, which is what the pipeline started from.
    d = CaptureMetadata.model_validate(capture.metadata_json).depth
    depth_m = decode_depth(
        blobs.get(by_kind["depth"].sha256), encoding=d.encoding, width=d.width, height=d.height, scale_m=d.scale_m
    )
    return _png(encode_depth_png16_mm(depth_m))


@router.get("/{id}/overlay.png", response_class=Response, responses={**PNG_RESPONSE, **errors(401, 403, 404)})
def get_overlay_png(
    id: str,
    session: SessionDep,
    principal: PrincipalDep,
    blobs: BlobsDep,
    processor: ProcessorDep,
    result_version: VersionQ = None,
):
    """The rgb image with the result's item masks, labels and volumes drawn on it (the rgb image
    alone while the capture is not measured)."""
    capture = _readable_capture(session, principal, id)
    result = _result(session, capture, result_version)
    png = overlay_png(
        session,
        blobs,
        processor.artefact,
        capture,
        result,
        working_pixels=processor.limits.working_pixels,
        slot=processor.slot,
    )
    return _png(png)


def overlay_thumbnail_rgb(
    id: str, session: Session, principal: Principal, blobs: BlobStore, processor: Processor, width: int
) -> np.ndarray:
    """The current result's overlay at `width` pixels wide, RGB (for the web page's lists)."""
    capture = _readable_capture(session, principal, id)
    return overlay_thumbnail(blobs, processor.artefact, capture, _result(session, capture, None), width)


@router.get("/{id}/masks.png", response_class=Response, responses={**PNG_RESPONSE, **errors(401, 403, 404, 422)})
def get_masks_png(
    id: str,
    session: SessionDep,
    principal: PrincipalDep,
    processor: ProcessorDep,
    layer: Annotated[
        Literal["items", "references"], Query(description="food items, or the plates and bowls")
    ] = "items",
    result_version: VersionQ = None,
):
    """16-bit PNG at rgb resolution: pixel = the item's mask_index (0 = none), or with
    layer=references the k-th plate or bowl found."""
    capture = _readable_capture(session, principal, id)
    result = _result(session, capture, result_version)
    data = processor.artefact(result, "item_labels" if layer == "items" else "reference_labels")
    if data is None:
        raise NotFound(
            "this capture has no measured result yet (or it predates stored masks): wait for it, or reprocess it"
        )
    return _png(data)
