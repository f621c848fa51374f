"""Capture ingest: validate an upload completely, then store it once.

    ingest_capture()   parse and check the metadata, decode every part (the decode stage), then
                       store the capture row and its blobs in one commit (state `queued`);
                       idempotent on (device_id, capture_id)
    submit_capture()   POST /v1/captures: ingest, process in process when the server does
                       (embedded default), and record the first answer, which a retry with the
                       same key gets again byte for byte (API.md)

A rejected request stores nothing.
"""

from __future__ import annotations

import hashlib
import json
import time
import uuid
from dataclasses import dataclass
from datetime import UTC, datetime

from pydantic import ValidationError
from sqlalchemy import select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, sessionmaker

from core.errors import IdempotencyConflict, InvalidInput
from core.metadata import CaptureMetadata
from server.auth import Principal, check_can_create_capture
from server.blobs import BlobStore, strip_metadata
from server.db.models import Capture, CaptureBlob, utc
from server.pipeline.decode import PARTS, Limits, content_type_of, decode_capture
from server.pipeline.inputs import CaptureInputs
from server.processing import Processor, resolve_reference
from server.schemas import CaptureOut
from server.stereo_calibrations import resolve_calibration
from server.views import capture_out


@dataclass(frozen=True)
class CaptureUpload:
    """A POST /v1/captures as received: the metadata part, the other parts, the header key."""

    metadata_raw: bytes | str
    parts: dict[str, bytes]
    idempotency_key: str | None = None


def validation_message(exc: ValidationError, prefix: str) -> str:
    """One readable sentence per pydantic error: 'metadata.rgb.width: ...'."""
    lines = []
    for err in exc.errors():
        loc = ".".join(str(p) for p in (prefix, *err.get("loc", ())) if p != "")
        lines.append(f"{loc}: {err.get('msg', 'invalid')}")
    return "; ".join(lines)


def parse_metadata(raw: bytes | str) -> tuple[CaptureMetadata, dict]:
    """The metadata part -> (validated model, the parsed JSON as sent)."""
    try:
        doc = json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InvalidInput(
            f"the 'metadata' part is not valid JSON ({exc}): send the JSON object of API.md", code="invalid_metadata"
        ) from None
    if not isinstance(doc, dict):
        raise InvalidInput("the 'metadata' part must be a JSON object", code="invalid_metadata")
    try:
        meta = CaptureMetadata.model_validate(doc)
    except ValidationError as exc:
        raise InvalidInput(validation_message(exc, "metadata"), code="invalid_metadata") from None
    return meta, doc


def request_fingerprint(doc: dict, parts: dict[str, bytes]) -> str:
    """SHA-256 over the metadata (canonical JSON) and every part's name and SHA-256."""
    h = hashlib.sha256()
    h.update(json.dumps(doc, sort_keys=True, separators=(",", ":"), default=str).encode())
    for name in sorted(parts):
        h.update(b"\0" + name.encode() + b"\0" + hashlib.sha256(parts[name]).digest())
    return h.hexdigest()


@dataclass(frozen=True)
class IngestOutcome:
    """capture_pk : the stored capture; replayed : it was stored by an earlier request;
    inputs : the decoded capture (None for a replay), for an inline run without decoding again."""

    capture_pk: str
    replayed: bool
    inputs: CaptureInputs | None = None
    decode_ms: float | None = None


def ingest_capture(
    session: Session,
    blobs: BlobStore,
    principal: Principal,
    metadata_raw: bytes | str,
    parts: dict[str, bytes],
    idempotency_key: str | None,
    limits: Limits,
) -> IngestOutcome:
    """Validate a capture completely, then store it (row + blobs) in one commit.

    A retry (same device_id and capture_id, same bytes) returns the stored capture; the same
    key with different bytes is IdempotencyConflict. Nothing is stored for a rejected request.
    """
    meta, doc = parse_metadata(metadata_raw)
    if idempotency_key is not None:
        idempotency_key = idempotency_key.strip()
        if not idempotency_key or len(idempotency_key) > 128:
            raise InvalidInput("the Idempotency-Key header must be 1 to 128 characters", code="invalid_idempotency_key")
        if meta.capture_id is not None and meta.capture_id != idempotency_key:
            raise InvalidInput(
                f"the Idempotency-Key header ({idempotency_key!r}) differs from metadata.capture_id "
                f"({meta.capture_id!r}): send the same value, or only one of them",
                code="idempotency_key_mismatch",
            )
    check_can_create_capture(principal, meta.device_id, meta.study_id)
    study_id = meta.study_id or principal.study_id
    capture_id = meta.capture_id or idempotency_key or str(uuid.uuid4())
    fingerprint = request_fingerprint(doc, parts)

    existing = _existing(session, meta.device_id, capture_id, fingerprint)
    if existing is not None:
        return IngestOutcome(existing, replayed=True)

    reference = resolve_reference(session, meta, study_id)
    calibration = resolve_calibration(session, meta, study_id)
    t0 = time.perf_counter()
    inputs = decode_capture(meta, parts, limits=limits, reference=reference, stereo_calibration=calibration)
    decode_ms = (time.perf_counter() - t0) * 1000.0

    now = datetime.now(UTC)
    captured_at = utc(meta.captured_at)
    capture = Capture(
        id=str(uuid.uuid4()),
        capture_id=capture_id,
        device_id=meta.device_id,
        participant_id=meta.participant_id,
        study_id=study_id,
        captured_at=captured_at,
        received_at=now,
        sort_at=captured_at or now,
        meal_id=meta.meal_id,
        meal_phase=meta.meal_phase,
        request_sha256=fingerprint,
        metadata_json=doc,
        status="queued",
        updated_at=now,
    )
    stored = {name: strip_metadata(parts[name]) for name in PARTS if name in parts}  # may raise: before any write
    for name, data in stored.items():
        capture.blobs.append(
            CaptureBlob(kind=name, sha256=blobs.put(data), size_bytes=len(data), content_type=content_type_of(data))
        )
    session.add(capture)
    try:
        session.commit()
    except IntegrityError:
        # A concurrent identical post won the race on (device_id, capture_id).
        session.rollback()
        existing = _existing(session, meta.device_id, capture_id, fingerprint)
        if existing is None:
            raise
        return IngestOutcome(existing, replayed=True)
    return IngestOutcome(capture.id, replayed=False, inputs=inputs, decode_ms=decode_ms)


def _existing(session: Session, device_id: str, capture_id: str, fingerprint: str) -> str | None:
    row = session.execute(
        select(Capture.id, Capture.request_sha256).where(
            Capture.device_id == device_id, Capture.capture_id == capture_id
        )
    ).first()
    if row is None:
        return None
    if row.request_sha256 != fingerprint:
        raise IdempotencyConflict(
            f"capture {capture_id!r} of device {device_id!r} was already stored with a "
            "different body: a retry must resend the same bytes; use a new capture_id "
            "(or Idempotency-Key) for a new capture"
        )
    return row.id


@dataclass(frozen=True)
class Answer:
    """What POST /v1/captures answers: status, JSON body, and whether it is a replay."""

    status: int
    body: dict
    capture_pk: str
    replayed: bool


def submit_capture(
    session_factory: sessionmaker[Session],
    blobs: BlobStore,
    processor: Processor,
    principal: Principal,
    upload: CaptureUpload,
    limits: Limits,
    process_inline: bool,
) -> Answer:
    """Ingest, process in process if the server does (the decoded inputs go straight to the
    pipeline), and answer; the first answer is stored with the capture for its retries."""
    with session_factory() as session:
        outcome = ingest_capture(
            session, blobs, principal, upload.metadata_raw, upload.parts, upload.idempotency_key, limits
        )
    if not outcome.replayed and process_inline:
        processor.process(outcome.capture_pk, inputs=outcome.inputs, decode_ms=outcome.decode_ms)
    with session_factory() as session:
        capture = session.get(Capture, outcome.capture_pk)
        if outcome.replayed and capture.first_response_json is not None:
            return Answer(capture.first_response_status, capture.first_response_json, capture.id, True)
        status = 201 if capture.status in ("done", "failed") else 202
        body = CaptureOut.model_validate(capture_out(capture)).model_dump(mode="json")
        if not outcome.replayed:
            capture.first_response_json, capture.first_response_status = body, status
            session.commit()
        # A replay before the first request was answered gets the state so far.
        return Answer(status, body, capture.id, outcome.replayed)
