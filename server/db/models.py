"""Capture-side tables: tokens, captures, their blobs, result versions, their items and
artefacts, bowls.

A capture row and its blob rows (the parts as uploaded) are committed before any processing.
Every processing run adds one `Result` (version 1, 2, ...) with its `ResultArtefact`s (the
pictures of how it was reached); `Capture.current_result_id` points at the newest successful
one, and older versions are kept whole. `ResultItem` holds one row per food item of a result:
the item itself is its JSON body (server.pipeline.result.ItemResult), beside the capture's
study/participant/time copied in so that `/v1/results` is one indexed keyset query.
"""

from __future__ import annotations

from datetime import UTC, datetime

from sqlalchemy import (
    JSON,
    DateTime,
    ForeignKey,
    Index,
    Integer,
    String,
    Text,
    UniqueConstraint,
)
from sqlalchemy.orm import Mapped, mapped_column, relationship

from core.db import Base

STATUSES = ("queued", "processing", "done", "failed")
ROLES = ("device", "researcher", "admin")


def utcnow() -> datetime:
    return datetime.now(UTC)


def utc(dt: datetime | None) -> datetime | None:
    """Aware UTC datetime (naive values are taken as UTC, as SQLite returns them)."""
    if dt is None:
        return None
    return dt.replace(tzinfo=UTC) if dt.tzinfo is None else dt.astimezone(UTC)


class ApiToken(Base):
    """A bearer token. Only its SHA-256 is stored; the token itself is shown once."""

    __tablename__ = "api_tokens"

    id: Mapped[str] = mapped_column(String(36), primary_key=True)
    token_sha256: Mapped[str] = mapped_column(String(64), unique=True)
    role: Mapped[str] = mapped_column(String(16))
    study_id: Mapped[str | None] = mapped_column(String(128))
    device_id: Mapped[str | None] = mapped_column(String(128))
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    revoked_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))
    # None: the token lasts until it is revoked.
    expires_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))


class Capture(Base):
    __tablename__ = "captures"
    __table_args__ = (
        # The idempotency key: one device id enrolled in two studies keeps two namespaces.
        UniqueConstraint("study_id", "device_id", "capture_id", name="uq_captures_study_device_capture"),
        Index("ix_captures_study_sort", "study_id", "sort_at"),
        Index("ix_captures_status_received", "status", "received_at"),
        Index("ix_captures_meal", "meal_id"),
        Index("ix_captures_participant_sort", "participant_id", "sort_at"),
        Index("ix_captures_current_result", "current_result_id"),
    )

    id: Mapped[str] = mapped_column(String(36), primary_key=True)
    capture_id: Mapped[str] = mapped_column(String(128))
    device_id: Mapped[str] = mapped_column(String(128))
    participant_id: Mapped[str | None] = mapped_column(String(128))
    study_id: Mapped[str | None] = mapped_column(String(128))
    captured_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))
    received_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    # captured_at when the client sent it, else received_at: the order of /v1/results.
    sort_at: Mapped[datetime] = mapped_column(DateTime(timezone=True))
    meal_id: Mapped[str | None] = mapped_column(String(128))
    meal_phase: Mapped[str | None] = mapped_column(String(16))
    # SHA-256 over the metadata and every part: a retry must carry the same one.
    request_sha256: Mapped[str] = mapped_column(String(64))
    metadata_json: Mapped[dict] = mapped_column(JSON)
    status: Mapped[str] = mapped_column(String(16), default="queued")
    error_code: Mapped[str | None] = mapped_column(String(64))
    error_message: Mapped[str | None] = mapped_column(Text)
    current_result_id: Mapped[int | None] = mapped_column(
        ForeignKey("results.id", use_alter=True, name="fk_captures_current_result")
    )
    updated_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow, onupdate=utcnow)
    # The body and status of the answer to the first POST: a retry with the same key gets
    # exactly it again (API.md), even after a reprocess has made a newer result current.
    first_response_json: Mapped[dict | None] = mapped_column(JSON)
    first_response_status: Mapped[int | None] = mapped_column(Integer)
    # The lease of a run in progress (status "processing"): which process holds it and until
    # when. A lease that ends unrenewed belongs to a run that died; the capture is claimed again.
    claimed_by: Mapped[str | None] = mapped_column(String(64))
    lease_until: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))

    blobs: Mapped[list[CaptureBlob]] = relationship(
        back_populates="capture", cascade="all, delete-orphan", lazy="selectin"
    )
    current_result: Mapped[Result | None] = relationship(foreign_keys=[current_result_id], lazy="joined")


class CaptureBlob(Base):
    """One uploaded part of a capture (rgb, depth, confidence, stereo_left/right, masks). The
    bytes live in the content-addressed blob store under `sha256`."""

    __tablename__ = "capture_blobs"
    __table_args__ = (UniqueConstraint("capture_pk", "kind", name="uq_capture_blobs_kind"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    capture_pk: Mapped[str] = mapped_column(ForeignKey("captures.id", ondelete="CASCADE"))
    kind: Mapped[str] = mapped_column(String(32))
    sha256: Mapped[str] = mapped_column(String(64), index=True)
    size_bytes: Mapped[int] = mapped_column(Integer)
    content_type: Mapped[str] = mapped_column(String(64))

    capture: Mapped[Capture] = relationship(back_populates="blobs")


class Result(Base):
    """One processing run of a capture; failed runs are kept too, with their error."""

    __tablename__ = "results"
    __table_args__ = (UniqueConstraint("capture_pk", "version", name="uq_results_capture_version"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    capture_pk: Mapped[str] = mapped_column(ForeignKey("captures.id", ondelete="CASCADE"), index=True)
    version: Mapped[int] = mapped_column(Integer)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    status: Mapped[str] = mapped_column(String(16))
    pipeline_version: Mapped[str] = mapped_column(String(64))
    model_version: Mapped[str | None] = mapped_column(String(128))
    nutrient_db_version: Mapped[str | None] = mapped_column(String(128))
    error_code: Mapped[str | None] = mapped_column(String(64))
    error_message: Mapped[str | None] = mapped_column(Text)
    # The `result` object of API.md as it was answered.
    body: Mapped[dict | None] = mapped_column(JSON)
    # The same with the capture's corrections applied (server/corrections.py), while any apply;
    # `body` stays the pipeline's estimate.
    corrected_body: Mapped[dict | None] = mapped_column(JSON)
    timings_ms: Mapped[dict | None] = mapped_column(JSON)

    artefacts: Mapped[list[ResultArtefact]] = relationship(cascade="all, delete-orphan", lazy="selectin")


class ResultArtefact(Base):
    """An artefact of one result version in the blob store under `sha256`: the pictures a run
    stores (depth_used, item_labels, reference_labels), a bowl's overlay_levels (JSON), and the
    overlay once it was first asked for (server/overlays.py)."""

    __tablename__ = "result_artefacts"
    __table_args__ = (UniqueConstraint("result_id", "kind", name="uq_result_artefacts_kind"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    result_id: Mapped[int] = mapped_column(ForeignKey("results.id", ondelete="CASCADE"), index=True)
    kind: Mapped[str] = mapped_column(String(32))
    sha256: Mapped[str] = mapped_column(String(64), index=True)
    size_bytes: Mapped[int] = mapped_column(Integer)
    content_type: Mapped[str] = mapped_column(String(64))


class ResultItem(Base):
    __tablename__ = "result_items"
    # One per results filter, in the keyset order of /v1/results (migration 0009).
    __table_args__ = (
        Index("ix_result_items_sort", "sort_at", "id"),
        Index("ix_result_items_study_sort", "study_id", "sort_at", "id"),
        Index("ix_result_items_participant_sort", "participant_id", "sort_at", "id"),
        Index("ix_result_items_device_sort", "device_id", "sort_at", "id"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    result_id: Mapped[int] = mapped_column(ForeignKey("results.id", ondelete="CASCADE"), index=True)
    capture_pk: Mapped[str] = mapped_column(ForeignKey("captures.id", ondelete="CASCADE"), index=True)
    item_id: Mapped[str] = mapped_column(String(36))
    position: Mapped[int] = mapped_column(Integer)
    study_id: Mapped[str | None] = mapped_column(String(128), index=True)
    participant_id: Mapped[str | None] = mapped_column(String(128))
    device_id: Mapped[str] = mapped_column(String(128))
    sort_at: Mapped[datetime] = mapped_column(DateTime(timezone=True))
    body: Mapped[dict] = mapped_column(JSON)


class Bowl(Base):
    """A registered bowl (POST /v1/bowls). Measured by the bowl module when it exists."""

    __tablename__ = "bowls"

    id: Mapped[str] = mapped_column(String(36), primary_key=True)
    name: Mapped[str] = mapped_column(String(256))
    study_id: Mapped[str | None] = mapped_column(String(128))
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    request: Mapped[dict] = mapped_column(JSON)
    body: Mapped[dict] = mapped_column(JSON)


class StereoCalibrationRow(Base):
    """A registered stereo calibration (POST /v1/stereo/calibrations): the file `foodvol stereo
    calibrate` writes, as uploaded and validated (server/stereo_calibrations.py)."""

    __tablename__ = "stereo_calibrations"
    __table_args__ = (Index("ix_stereo_calibrations_study", "study_id"),)

    id: Mapped[str] = mapped_column(String(36), primary_key=True)
    name: Mapped[str | None] = mapped_column(String(256))
    study_id: Mapped[str | None] = mapped_column(String(128))
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    calibration: Mapped[dict] = mapped_column(JSON)


class CorrectionEvent(Base):
    """One correction of a capture's result (server/corrections.py), append-only: no route or
    command updates or deletes a row, and the database refuses both (triggers of migration 0007).

    kind : food | volume | mass | not_food | add_item | revert
    item_id : the item corrected, in the result version `result_version` it was made on (for
        add_item: the id the added item got there)
    target : the corrected item's identity as the pipeline estimated it (mask_index, label,
        ndb_number, fdc_id, score, box, plane position; an added item: {"added_by": event_id}),
        for finding it again in a reprocessed result
    changes : what the correction sets, with a snapshot of the nutrient-table food it uses
    before : the item's values that it changes, as they were
    """

    __tablename__ = "correction_events"
    __table_args__ = (
        UniqueConstraint("event_id", name="uq_correction_events_event_id"),
        UniqueConstraint("capture_pk", "sequence", name="uq_correction_events_sequence"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    event_id: Mapped[str] = mapped_column(String(36))
    capture_pk: Mapped[str] = mapped_column(ForeignKey("captures.id"), index=True)
    # 1, 2, ... per capture: the order the corrections apply in (and a guard against two
    # concurrent appends taking the same place).
    sequence: Mapped[int] = mapped_column(Integer)
    result_version: Mapped[int] = mapped_column(Integer)
    kind: Mapped[str] = mapped_column(String(16))
    item_id: Mapped[str | None] = mapped_column(String(36))
    target: Mapped[dict | None] = mapped_column(JSON)
    changes: Mapped[dict] = mapped_column(JSON)
    before: Mapped[dict | None] = mapped_column(JSON)
    reason: Mapped[str] = mapped_column(Text)
    token_id: Mapped[str] = mapped_column(String(36))
    role: Mapped[str] = mapped_column(String(16))
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
