"""/v1/stereo/calibrations: register a stereo rig's calibration (the JSON file `foodvol stereo
calibrate` writes, as the request body), read it back. Captures whose metadata.stereo names it
by calibration_id send the raw (unrectified) pair; the server rectifies it before matching."""

from __future__ import annotations

from fastapi import APIRouter, Query, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse

from core.errors import PayloadTooLarge, UnsupportedMediaType
from server.api.deps import PrincipalDep, ResearcherDep, SessionDep
from server.api.responses import errors
from server.schemas import StereoCalibrationOut
from server.stereo_calibrations import calibration_out, readable_calibration, register_calibration

router = APIRouter(prefix="/v1/stereo/calibrations", tags=["stereo"])

# A calibration file is a few kilobytes of matrices.
MAX_BYTES = 256 * 1024

_REQUEST_BODY = {
    "requestBody": {
        "required": True,
        "content": {
            "application/json": {
                "schema": {
                    "type": "object",
                    "description": "the calibration file `foodvol stereo calibrate` writes "
                    '("format": "foodvol-stereo-calibration", "version": 1)',
                }
            }
        },
    }
}


@router.post(
    "",
    status_code=201,
    response_model=StereoCalibrationOut,
    openapi_extra=_REQUEST_BODY,
    responses=errors(401, 403, 413, 415, 422),
)
async def create_calibration(
    request: Request,
    session: SessionDep,
    principal: ResearcherDep,
    name: str | None = Query(default=None, max_length=256, description="a name for the rig"),
    study_id: str | None = Query(default=None, max_length=128, description="admin only: the study it belongs to"),
):
    """Register a stereo calibration (researcher/admin)."""
    content_type = request.headers.get("content-type", "").lower()
    if not content_type.startswith("application/json"):
        raise UnsupportedMediaType(
            "POST /v1/stereo/calibrations takes the calibration file as application/json, "
            f"got {content_type or 'no type'!r}"
        )
    raw = await request.body()
    if len(raw) > MAX_BYTES:
        raise PayloadTooLarge(f"a stereo calibration file is at most {MAX_BYTES} bytes, got {len(raw)}")
    body = await run_in_threadpool(register_calibration, session, principal, raw, name, study_id)
    body = StereoCalibrationOut.model_validate(body).model_dump(mode="json")
    return JSONResponse(body, status_code=201, headers={"Location": f"/v1/stereo/calibrations/{body['id']}"})


@router.get("/{calibration_id}", response_model=StereoCalibrationOut, responses=errors(401, 403, 404))
def get_calibration(calibration_id: str, session: SessionDep, principal: PrincipalDep):
    """A registered stereo calibration: image size, rectified baseline and intrinsics, the file."""
    return calibration_out(readable_calibration(session, principal, calibration_id))
