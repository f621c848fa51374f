"""Bowl registration: the domain functions behind /v1/bowls.

    register_bowl()   validate the request, measure the bowl (server.pipeline.bowl_ruler,
                      ruler_image, bowl_depth), store one `bowls` row (and the photos as
                      blobs) in the caller's study; returns the registry entry
    readable_bowl()   a stored bowl the caller may read, or NotFound / Forbidden
    bowl_out()        the registry entry of a row (API.md's response)
    template_of()     the BowlTemplate of a row, for bowl captures

Who may do what: researchers and admins register (a researcher's bowl belongs to its study;
an admin may name a study, or none for a bowl every study may use); admins read every bowl,
researchers and devices those of their study and the shared ones.
"""

from __future__ import annotations

import json
import uuid
from datetime import UTC, datetime

from pydantic import ValidationError
from sqlalchemy.orm import Session

from core.camera import Intrinsics
from core.errors import DegenerateGeometry, Forbidden, InvalidInput, NotFound
from server.auth import Principal, can_read_registry, registry_study
from server.blobs import BlobStore, strip_metadata
from server.db.models import Bowl
from server.pipeline.bowl_ruler import BowlMeasurement, reconstruct, reconstruct_paper, validate_observation
from server.pipeline.bowl_template import BowlTemplate
from server.pipeline.decode import DEFAULT_MAX_IMAGE_PIXELS, decode_confidence, decode_depth, decode_rgb
from server.schemas import BowlRequest

IMAGE_PARTS = {"ruler": (), "ruler_paper": (), "ruler_image": ("image",), "depth": ("rgb", "depth")}
OPTIONAL_PARTS = {"depth": ("confidence",)}
PART_NAMES = ("image", "rgb", "depth", "confidence")


def _validation_message(exc: ValidationError) -> str:
    lines = []
    for err in exc.errors():
        loc = ".".join(str(p) for p in err.get("loc", ()) if p != "")
        lines.append(f"{loc or 'body'}: {err.get('msg', 'invalid')}")
    return "; ".join(lines) + ". Fix these fields and retry (API.md, Bowls)."


def parse_request(raw: bytes | str) -> tuple[BowlRequest, dict]:
    """The JSON body (or `metadata` part) -> (validated request, the JSON as sent)."""
    try:
        doc = json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InvalidInput(f"the bowl request is not valid JSON ({exc}): send the JSON object of API.md") from None
    if not isinstance(doc, dict):
        raise InvalidInput("the bowl request must be a JSON object (API.md, Bowls)")
    try:
        return BowlRequest.model_validate(doc), doc
    except ValidationError as exc:
        raise InvalidInput(_validation_message(exc), code="invalid_bowl_request") from None


def _camera(req: BowlRequest) -> Intrinsics:
    c = req.camera
    return Intrinsics(fx=c.fx, fy=c.fy, cx=c.cx, cy=c.cy, width=c.width, height=c.height)


def _check_parts(req: BowlRequest, parts: dict[str, bytes]) -> None:
    need = IMAGE_PARTS[req.method]
    allowed = set(need) | set(OPTIONAL_PARTS.get(req.method, ()))
    extra = sorted(set(parts) - allowed)
    if extra:
        takes = f"the parts {', '.join(sorted(allowed))}" if allowed else "no image parts (JSON landmarks only)"
        raise InvalidInput(
            f"method {req.method!r} takes {takes}; got {', '.join(extra)} as well", code="unexpected_part"
        )
    missing = [p for p in need if p not in parts]
    if missing:
        raise InvalidInput(
            f"method {req.method!r} needs the multipart part(s) {', '.join(missing)} beside 'metadata' "
            "(see API.md, Bowls)",
            code="missing_part",
        )


def measure(
    req: BowlRequest, parts: dict[str, bytes], max_image_pixels: int = DEFAULT_MAX_IMAGE_PIXELS
) -> BowlMeasurement:
    """Measure the bowl of a validated request (pure: no database, no blobs)."""
    _check_parts(req, parts)
    if req.method in ("ruler", "ruler_paper"):
        fb = (req.flat_bottom.s_min_mm, req.flat_bottom.s_max_mm) if req.flat_bottom else None
        obs = validate_observation(
            _camera(req),
            req.ruler.width_mm,
            [lm.s_mm for lm in req.landmarks],
            [lm.top for lm in req.landmarks],
            [lm.bottom for lm in req.landmarks],
            fb,
        )
        return reconstruct(obs) if req.method == "ruler" else reconstruct_paper(obs)
    if req.method == "ruler_image":
        from server.pipeline.ruler_image import measure_ruler_image

        K = _camera(req)
        rgb = decode_rgb(parts["image"], expect=(K.width, K.height), max_pixels=max_image_pixels, part="image")
        fb = (req.flat_bottom.s_min_mm, req.flat_bottom.s_max_mm) if req.flat_bottom else None
        return measure_ruler_image(rgb, K, req.ruler.width_mm, req.ruler.marker_spacing_mm, flat_bottom_mm=fb)
    from server.pipeline.bowl_depth import measure_empty_bowl

    r, d = req.rgb, req.depth
    K_rgb = Intrinsics(
        fx=r.intrinsics.fx, fy=r.intrinsics.fy, cx=r.intrinsics.cx, cy=r.intrinsics.cy, width=r.width, height=r.height
    )
    K_d = Intrinsics(
        fx=d.intrinsics.fx, fy=d.intrinsics.fy, cx=d.intrinsics.cx, cy=d.intrinsics.cy, width=d.width, height=d.height
    )
    rgb = decode_rgb(parts["rgb"], expect=(r.width, r.height), max_pixels=max_image_pixels)
    depth_m = decode_depth(parts["depth"], encoding=d.encoding, width=d.width, height=d.height, scale_m=d.scale_m)
    conf = None
    if "confidence" in parts:
        enc = req.confidence.encoding if req.confidence else "u8"
        conf = decode_confidence(parts["confidence"], encoding=enc, width=d.width, height=d.height)
    return measure_empty_bowl(rgb, K_rgb, depth_m, K_d, gravity=req.gravity, confidence=conf)


def register_bowl(
    session: Session,
    blobs: BlobStore,
    principal: Principal,
    raw: bytes | str,
    parts: dict[str, bytes],
    max_image_pixels: int = DEFAULT_MAX_IMAGE_PIXELS,
) -> dict:
    """Validate, measure and store a bowl; return its registry entry (BowlOut as a dict).
    Nothing is stored when the request is refused or the bowl cannot be measured."""
    req, doc = parse_request(raw)
    study_id = registry_study(principal, req.study_id, "bowls")
    try:
        m = measure(req, parts, max_image_pixels)
    except DegenerateGeometry as exc:  # the input described no bowl: the caller's to fix
        raise InvalidInput(exc.message, code="not_a_bowl") from None
    t = m.template
    stored = {}
    for name, data in parts.items():
        clean = strip_metadata(data) if name in ("image", "rgb") else data
        stored[name] = {"sha256": blobs.put(clean), "size_bytes": len(clean)}
    body = {
        "name": req.name,
        "method": req.method,
        "diameter_mm": round(t.diameter_mm, 3),
        "depth_mm": round(t.depth_mm, 3),
        "capacity_ml": round(t.capacity_ml, 3),
        "capacity_ml_sd": None if m.capacity_ml_sd is None else round(m.capacity_ml_sd, 3),
        "profile": t.profile_json(),
        "levels": t.levels(),
        "fit": m.fit,
        "warnings": list(m.warnings),
    }
    row = Bowl(
        id=str(uuid.uuid4()),
        name=req.name,
        study_id=study_id,
        created_at=datetime.now(UTC),
        request={**doc, "parts": stored},
        body=body,
    )
    session.add(row)
    session.commit()
    return bowl_out(row)


def readable_bowl(session: Session, principal: Principal, bowl_id: str) -> Bowl:
    row = session.get(Bowl, bowl_id) if len(bowl_id) <= 36 else None
    if row is None:
        raise NotFound(f"no bowl with id {bowl_id!r}: use the 'id' returned by POST /v1/bowls")
    if not can_read_registry(principal, row.study_id):
        raise Forbidden("this token may not read this bowl: bowls are read within their study")
    return row


def bowl_out(row: Bowl) -> dict:
    created = row.created_at if row.created_at.tzinfo else row.created_at.replace(tzinfo=UTC)
    return {"id": row.id, "study_id": row.study_id, "created_at": created.isoformat(), **row.body}


def template_of(row: Bowl) -> BowlTemplate:
    """The stored bowl's interior, for measuring captures against it."""
    return BowlTemplate.from_profile_json(row.body["profile"])
