"""Stereo calibrations: the domain functions behind /v1/stereo/calibrations.

    register_calibration()   validate the uploaded calibration file (the JSON `foodvol stereo
                             calibrate` writes, server.pipeline.stereo_calibration), store one
                             `stereo_calibrations` row in the caller's study
    readable_calibration()   a stored calibration the caller may read, or NotFound / Forbidden
    calibration_out()        the registry entry of a row (API.md's response)
    resolve_calibration()    the calibration a capture's metadata.stereo.calibration_id names,
                             for rectifying its pair (ingest and processing)

Who may do what is as for bowls: researchers and admins register (a researcher's calibration
belongs to its study; an admin may name a study, or none for one every study may use); admins
read every calibration, researchers and devices those of their study and the shared ones.
"""

from __future__ import annotations

import json
import uuid
from datetime import UTC, datetime

from sqlalchemy.orm import Session

from core.errors import Forbidden, InvalidInput, NotFound
from core.metadata import CaptureMetadata
from server.auth import Principal, can_read_registry, registry_study
from server.db.models import StereoCalibrationRow
from server.pipeline.stereo_calibration import StereoCalibration

MAX_NAME = 256


def parse_calibration(raw: bytes | str) -> tuple[StereoCalibration, dict]:
    """The uploaded file -> (parsed calibration, the document in its canonical form)."""
    try:
        doc = json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InvalidInput(
            f"the stereo calibration is not valid JSON ({exc}): upload the file `foodvol stereo calibrate` wrote",
            code="invalid_stereo_calibration",
        ) from None
    try:
        cal = StereoCalibration.from_json(doc)
    except InvalidInput as exc:
        raise InvalidInput(exc.message, code="invalid_stereo_calibration") from None
    if not cal.baseline_m > 0 or not cal.P1[0, 0] > 0:
        raise InvalidInput(
            f"the stereo calibration's rectified baseline ({cal.baseline_m} m) and focal length "
            f"({cal.P1[0, 0]} px) must be positive: recalibrate the rig",
            code="invalid_stereo_calibration",
        )
    return cal, cal.to_json()


def register_calibration(
    session: Session, principal: Principal, raw: bytes | str, name: str | None = None, study_id: str | None = None
) -> dict:
    """Validate and store a calibration file; return its registry entry."""
    if name is not None and len(name) > MAX_NAME:
        raise InvalidInput(f"name is {len(name)} characters long; at most {MAX_NAME}")
    _, doc = parse_calibration(raw)
    row = StereoCalibrationRow(
        id=str(uuid.uuid4()),
        name=name,
        study_id=registry_study(principal, study_id, "calibrations"),
        created_at=datetime.now(UTC),
        calibration=doc,
    )
    session.add(row)
    session.commit()
    return calibration_out(row)


def readable_calibration(session: Session, principal: Principal, calibration_id: str) -> StereoCalibrationRow:
    row = session.get(StereoCalibrationRow, calibration_id) if len(calibration_id) <= 36 else None
    if row is None:
        raise NotFound(
            f"no stereo calibration with id {calibration_id!r}: use the 'id' returned by POST /v1/stereo/calibrations"
        )
    if not can_read_registry(principal, row.study_id):
        raise Forbidden("this token may not read this stereo calibration: calibrations are read within their study")
    return row


def calibration_out(row: StereoCalibrationRow) -> dict:
    doc = row.calibration
    created = row.created_at if row.created_at.tzinfo else row.created_at.replace(tzinfo=UTC)
    rect = doc["rectified"]
    return {
        "id": row.id,
        "name": row.name,
        "study_id": row.study_id,
        "created_at": created.isoformat(),
        "image_size": doc["image_size"],
        "baseline_mm": round(rect["baseline_m"] * 1000.0, 4),
        "rectified_intrinsics": {k: rect[k] for k in ("fx", "fy", "cx", "cy")},
        "rms_reprojection_px": doc["rms_reprojection_px"].get("stereo"),
        "pairs_used": doc.get("pairs_used"),
        "calibration": doc,
    }


def resolve_calibration(
    session: Session, meta: CaptureMetadata, study_id: str | None = None
) -> StereoCalibration | None:
    """The calibration metadata.stereo.calibration_id names (None when it names none); a
    calibration of another study is not found. study_id : the capture's study."""
    cal_id = meta.stereo.calibration_id if meta.stereo is not None else None
    if cal_id is None:
        return None
    row = session.get(StereoCalibrationRow, cal_id) if len(cal_id) <= 36 else None
    if row is None or (row.study_id is not None and study_id is not None and row.study_id != study_id):
        raise InvalidInput(
            f"stereo.calibration_id {cal_id!r} is not a registered stereo calibration of this study: upload the "
            "rig's calibration file with POST /v1/stereo/calibrations and use the id it returns",
            code="unknown_stereo_calibration",
        )
    return StereoCalibration.from_json(row.calibration)
