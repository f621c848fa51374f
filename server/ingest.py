"""Capture ingest: validate an upload completely, then store it once.

    ingest_capture()   parse and check the metadata, decode every part (the decode stage), then
                       store the capture row and its blobs in one commit (state `queued`, or
                       already claimed by the run that follows); idempotent on (study_id,
                       device_id, capture_id)
    submit_capture()   POST /v1/captures: ingest, process in process when the server does
                       (embedded default), and record the first final answer (201), which a
                       retry with the same key gets again byte for byte (API.md); a retry of a
                       capture not yet measured gets its state, and in process runs it if its
                       run died (queued, or its lease ended)

A rejected request stores nothing. Nothing is answered before what it reports is on disk: an
inline run's capture commits with its claim without waiting for the disk, and the commit of its
outcome, with the answer, waits for both (server/db/session.py, DEFER_SYNC).
"""

from __future__ import annotations

import hashlib
import json
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime

import numpy as np
from pydantic import ValidationError
from sqlalchemy import event, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, sessionmaker

from core.errors import Conflict, IdempotencyConflict, InvalidInput, PayloadTooLarge
from core.metadata import CaptureMetadata, check_text
from server.auth import Principal, capture_study
from server.blobs import BlobStore, strip_metadata
from server.db.models import Capture, CaptureBlob, utc
from server.db.session import DEFER_SYNC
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


# The metadata of API.md nests four levels deep; a document much deeper is an attack on the
# parser (Python's json recurses), and a megabyte holds thousands of clicked points.
MAX_METADATA_DEPTH = 32
MAX_METADATA_BYTES = 1024 * 1024


def json_depth(raw: bytes) -> int:
    """The deepest nesting of arrays and objects in a JSON text, counted without parsing it, in
    one linear pass (a backtracking pattern for strings would take quadratic time on crafted
    input): a quote ends or starts a string unless an odd run of backslashes precedes it, and
    brackets inside strings do not count."""
    b = np.frombuffer(raw, dtype=np.uint8)
    if b.size == 0:
        return 0
    idx = np.arange(b.size, dtype=np.int32)  # a megabyte at most (MAX_METADATA_BYTES)
    backslash = b == ord("\\")
    last_other = np.maximum.accumulate(np.where(backslash, -1, idx))
    run_before = np.empty(b.size, dtype=np.int32)
    run_before[0] = 0
    run_before[1:] = idx[:-1] - last_other[:-1]
    quote = (b == ord('"')) & (run_before % 2 == 0)
    in_string = (np.cumsum(quote, dtype=np.int32) - quote) % 2 == 1
    opening = ((b == ord("[")) | (b == ord("{"))) & ~in_string & ~quote
    closing = ((b == ord("]")) | (b == ord("}"))) & ~in_string & ~quote
    steps = opening.astype(np.int32) - closing.astype(np.int32)
    return max(int(np.cumsum(steps, dtype=np.int32).max()), 0)


def parse_metadata(raw: bytes | str) -> tuple[CaptureMetadata, dict]:
    """The metadata part (as sent: a text field or a file, UTF-8) -> (validated model, the
    parsed JSON as sent). The same limits apply however it was sent."""
    data = raw.encode("utf-8", "surrogatepass") if isinstance(raw, str) else bytes(raw)
    if len(data) > MAX_METADATA_BYTES:
        raise PayloadTooLarge(
            f"the 'metadata' part is {len(data)} bytes, more than the limit of {MAX_METADATA_BYTES}: "
            "send the JSON object of API.md, not data",
            code="metadata_too_large",
        )
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise InvalidInput(
            f"the 'metadata' part is not valid UTF-8 (byte {exc.start}): encode the JSON as UTF-8",
            code="invalid_metadata",
        ) from None
    depth = json_depth(data)
    if depth > MAX_METADATA_DEPTH:
        raise InvalidInput(
            f"the 'metadata' JSON nests {depth} levels deep, more than {MAX_METADATA_DEPTH}: the metadata of "
            "API.md nests four",
            code="invalid_metadata",
        )
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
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


# Called with the session and the new capture's id after its rows are flushed and before the
# commit: work that must commit with the capture or not at all (its job in the queue).
Enqueue = Callable[[Session, str], object]
# Called with the new capture before its commit, to claim it for a run that follows at once
# (Processor.claim_new); returns the run.
Claim = Callable[[Capture], str]


@dataclass(frozen=True)
class IngestOutcome:
    """capture_pk : the stored capture; replayed : it was stored by an earlier request;
    inputs : the decoded capture (None for a replay), for an inline run without decoding again;
    run : the run it was claimed for (with claim)."""

    capture_pk: str
    replayed: bool
    inputs: CaptureInputs | None = None
    decode_ms: float | None = None
    run: str | None = None


def ingest_capture(
    session: Session,
    blobs: BlobStore,
    principal: Principal,
    metadata_raw: bytes | str,
    parts: dict[str, bytes],
    idempotency_key: str | None,
    limits: Limits,
    enqueue: Enqueue | None = None,
    claim: Claim | None = None,
) -> IngestOutcome:
    """Validate a capture completely, then store it (row + blobs) in one commit.

    The blobs are written first (content-addressed, each whole or absent), then the rows and,
    with enqueue, the capture's job commit in one transaction: a crash before the commit leaves
    at most unreferenced blobs, which the orphan sweep removes (server/blob_gc.py). With claim,
    the capture commits claimed by the run that claim returns (a crash after the commit leaves
    it to be claimed again once that lease ends, as a run that dies does).

    A retry (same device_id and capture_id, same bytes) returns the stored capture; the same
    key with different bytes is IdempotencyConflict. Nothing is stored for a rejected request.
    """
    meta, doc = parse_metadata(metadata_raw)
    if idempotency_key is not None:
        idempotency_key = idempotency_key.strip()
        if not idempotency_key or len(idempotency_key) > 128:
            raise InvalidInput("the Idempotency-Key header must be 1 to 128 characters", code="invalid_idempotency_key")
        try:
            check_text(idempotency_key)
        except ValueError as exc:
            raise InvalidInput(f"the Idempotency-Key header {exc}", code="invalid_idempotency_key") from None
        if meta.capture_id is not None and meta.capture_id != idempotency_key:
            raise InvalidInput(
                f"the Idempotency-Key header ({idempotency_key!r}) differs from metadata.capture_id "
                f"({meta.capture_id!r}): send the same value, or only one of them",
                code="idempotency_key_mismatch",
            )
    study_id = capture_study(principal, meta.device_id, meta.study_id)
    capture_id = meta.capture_id or idempotency_key or str(uuid.uuid4())
    fingerprint = request_fingerprint(doc, parts)

    existing = _existing(session, study_id, meta.device_id, capture_id, fingerprint)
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
    for (name, data), sha in zip(stored.items(), blobs.put_many(list(stored.values()))):
        capture.blobs.append(
            CaptureBlob(kind=name, sha256=sha, size_bytes=len(data), content_type=content_type_of(data))
        )
    run = claim(capture) if claim is not None else None
    session.add(capture)
    try:
        if enqueue is not None:
            session.flush()
            enqueue(session, capture.id)
        session.commit()
    except IntegrityError:
        # A concurrent identical post won the race on (study_id, device_id, capture_id).
        session.rollback()
        existing = _existing(session, study_id, meta.device_id, capture_id, fingerprint)
        if existing is None:
            raise
        return IngestOutcome(existing, replayed=True)
    return IngestOutcome(capture.id, replayed=False, inputs=inputs, decode_ms=decode_ms, run=run)


def _existing(session: Session, study_id: str, device_id: str, capture_id: str, fingerprint: str) -> str | None:
    row = session.execute(
        select(Capture.id, Capture.request_sha256).where(
            Capture.study_id == study_id, Capture.device_id == device_id, Capture.capture_id == capture_id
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
    enqueue: Enqueue | None = None,
) -> Answer:
    """Ingest (decoding under one of the processor's run slots), process in process if the
    server does (the decoded inputs go straight to the pipeline, in the same slot), and answer;
    the first final answer is stored with the capture for its retries.
    enqueue : the job queue's defer (server/queue.py): the capture is left to a worker (202)."""
    inline = process_inline and enqueue is None
    answered: list[dict] = []

    def first_answer(session: Session, capture: Capture) -> None:
        # In the run's last transaction: the answer is durable with the result it reports, and
        # is the answer only once that transaction has committed.
        if capture.first_response_json is None:
            body = _body(capture)
            capture.first_response_json, capture.first_response_status = body, 201
            event.listen(session, "after_commit", lambda _: answered.append(body), once=True)

    with processor.slot():
        # An inline run's capture commits with its claim, not waiting for the disk: the run's
        # last commit, which does, precedes any answer (or the barrier below does).
        with session_factory(info={DEFER_SYNC: inline}) as session:
            outcome = ingest_capture(
                session,
                blobs,
                principal,
                upload.metadata_raw,
                upload.parts,
                upload.idempotency_key,
                limits,
                enqueue,
                processor.claim_new if inline else None,
            )
        if outcome.run is not None:
            processor.run_claimed(outcome.capture_pk, outcome.run, outcome.inputs, outcome.decode_ms, first_answer)
    if inline and outcome.run is None:
        try:
            # A retry runs its capture only if its run died (queued after a crash, or its lease
            # ended): process() claims exactly, or leaves it.
            processor.process(outcome.capture_pk, settle=first_answer)
        except Conflict:
            pass  # a live run holds it (e.g. the first post while its retry arrives): its state so far
    if answered:
        return Answer(201, answered[-1], outcome.capture_pk, outcome.replayed)
    with session_factory() as session:
        capture = session.get(Capture, outcome.capture_pk)
        if outcome.replayed and capture.first_response_json is not None:
            return Answer(capture.first_response_status, capture.first_response_json, capture.id, True)
        final = capture.status in ("done", "failed")
        body = _body(capture)
        if final:
            capture.first_response_json, capture.first_response_status = body, 201
            session.commit()
        elif inline:
            # Not settled (a live run holds it, or this one lost its lease): its ingest may not
            # be on disk yet, and a commit that waits for the disk puts it there before the 202.
            capture.updated_at = datetime.now(UTC)
            session.commit()
        # Not measured yet (queued for a worker, or a run in progress): the state so far, 202.
        return Answer(201 if final else 202, body, capture.id, outcome.replayed)


def _body(capture: Capture) -> dict:
    return CaptureOut.model_validate(capture_out(capture)).model_dump(mode="json")
