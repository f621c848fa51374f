"""Processing: queued | done | failed -> processing -> done | failed, around run_pipeline.

`Processor.process(capture_pk, inputs=None)` is the one processing entry point: the embedded
default calls it in process with the inputs the ingest decoded, and a worker calls it with the
capture id alone, decoding the stored blobs through the same decode stage. Its `pipeline`
attribute (CaptureInputs -> PipelineOutput) is swappable, e.g. by tests that inject a failure.
A failure of any kind leaves the capture stored, marked failed, with its error. Every run adds
a result version with its own artefacts; older versions keep theirs.
"""

from __future__ import annotations

import logging
import math
import time
import uuid
from collections.abc import Callable
from datetime import UTC, datetime, timedelta

import cv2
import numpy as np
from sqlalchemy import func, or_, select, update
from sqlalchemy.orm import Session, sessionmaker

from core.errors import Conflict, FoodvolError, InvalidInput, NotFound
from core.metadata import CaptureMetadata
from server.blobs import BlobStore
from server.corrections import on_new_result
from server.db.models import Bowl, Capture, Result, ResultArtefact, ResultItem
from server.pipeline.bowl_template import BowlTemplate
from server.pipeline.decode import Limits, decode_capture, encode_depth_png16_mm
from server.pipeline.inputs import CaptureInputs, Reference
from server.pipeline.result import PIPELINE_VERSION, PipelineOutput
from server.stereo_calibrations import resolve_calibration

log = logging.getLogger(__name__)

# No pipeline run takes anywhere near this long; a capture stuck in "processing" for longer
# belongs to a process that died.
STALE_PROCESSING_S = 600
PipelineFn = Callable[[CaptureInputs], PipelineOutput]
# Label images compress well and are read rarely: a fast PNG level keeps the store cheap.
_PNG_FAST = [cv2.IMWRITE_PNG_COMPRESSION, 1]


def resolve_reference(session: Session, meta: CaptureMetadata, study_id: str | None = None) -> Reference:
    """The capture's reference with what the server knows of it (a registered bowl's profile).
    study_id : the study the capture belongs to; a bowl of another study is not found."""
    ref = meta.reference
    if ref.type != "bowl":
        return Reference(type=ref.type, diameter_mm=ref.diameter_mm)
    bowl = session.get(Bowl, ref.bowl_id)
    if bowl is None or (bowl.study_id is not None and study_id is not None and bowl.study_id != study_id):
        raise InvalidInput(
            f"reference.bowl_id {ref.bowl_id!r} is not a registered bowl of this study: register it "
            "with POST /v1/bowls and use the id it returns",
            code="unknown_bowl",
        )
    return Reference(
        type="bowl",
        bowl_id=bowl.id,
        bowl_template=BowlTemplate.from_profile_json(bowl.body["profile"]),
        bowl_capacity_sd_ml=bowl.body.get("capacity_ml_sd"),
    )


def _clean(value):
    """JSON-safe copy: NaN/inf -> None, numpy scalars -> Python, tuples -> lists."""
    if isinstance(value, dict):
        return {str(k): _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    if isinstance(value, (np.floating, float)):
        f = float(value)
        return f if math.isfinite(f) else None
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, np.ndarray):
        return _clean(value.tolist())
    return value


def _png(image: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", image, _PNG_FAST)
    if not ok:
        raise ValueError("could not encode an artefact as PNG")
    return buf.tobytes()


def encode_artefacts(output: PipelineOutput) -> dict[str, bytes]:
    """The result's artefacts as stored: kind -> PNG bytes."""
    a = output.artefacts
    out = {}
    if a.depth_used_m is not None:
        out["depth_used"] = encode_depth_png16_mm(a.depth_used_m)
    if a.item_labels is not None:
        out["item_labels"] = _png(a.item_labels)
    if a.reference_labels is not None:
        out["reference_labels"] = _png(a.reference_labels)
    if a.overlay_rgb is not None:
        out["overlay"] = _png(cv2.cvtColor(a.overlay_rgb, cv2.COLOR_RGB2BGR))
    return out


class Processor:
    """Runs stored captures through the pipeline. Thread-safe; one per app."""

    def __init__(
        self, session_factory: sessionmaker[Session], blobs: BlobStore, pipeline: PipelineFn, limits: Limits = Limits()
    ) -> None:
        self.session_factory = session_factory
        self.blobs = blobs
        self.pipeline = pipeline
        self.limits = limits

    def load_inputs(self, session: Session, capture: Capture) -> CaptureInputs:
        """Decode a stored capture from its verified blobs (the decode stage, as at ingest)."""
        meta = CaptureMetadata.model_validate(capture.metadata_json)
        parts = {b.kind: self.blobs.get(b.sha256) for b in capture.blobs}
        reference = resolve_reference(session, meta, capture.study_id)
        calibration = resolve_calibration(session, meta, capture.study_id)
        return decode_capture(meta, parts, limits=self.limits, reference=reference, stereo_calibration=calibration)

    def process(self, capture_pk: str, inputs: CaptureInputs | None = None, decode_ms: float | None = None) -> str:
        """queued/done/failed -> processing -> done | failed. Returns the final status.

        inputs : the capture already decoded (by the ingest, which took decode_ms), else
        decoded from its blobs. Conflict if another run of this capture is in progress.
        """
        self._claim(capture_pk)
        timings: dict[str, float] = {} if decode_ms is None else {"decode": decode_ms}
        try:
            if inputs is None:
                t0 = time.perf_counter()
                with self.session_factory() as session:
                    inputs = self.load_inputs(session, session.get(Capture, capture_pk))
                timings["decode"] = (time.perf_counter() - t0) * 1000.0
            output = self.pipeline(inputs)
            timings.update(output.timings_ms)
            self._store_success(capture_pk, output, timings)
            log.info(
                "capture %s done: %d items, %s",
                capture_pk,
                len(output.items),
                ", ".join(f"{k} {v:.0f} ms" for k, v in timings.items()),
            )
            return "done"
        except Exception as exc:  # any failure: keep the capture, record why
            if isinstance(exc, FoodvolError):
                code, message = exc.code, exc.message
                log.warning("capture %s failed: %s: %s", capture_pk, code, message)
            else:
                code, message = "internal_error", f"{type(exc).__name__}: {exc}"
                log.exception("capture %s failed with an unexpected error", capture_pk)
            self._store_failure(capture_pk, code, message, timings)
            return "failed"

    def _claim(self, capture_pk: str) -> None:
        now = datetime.now(UTC)
        with self.session_factory() as session:
            # A run that has been "processing" for longer than STALE_PROCESSING_S died with its
            # process (a crash mid-run); it may be claimed again.
            claimable = or_(
                Capture.status != "processing", Capture.updated_at < now - timedelta(seconds=STALE_PROCESSING_S)
            )
            claimed = session.execute(
                update(Capture).where(Capture.id == capture_pk, claimable).values(status="processing", updated_at=now)
            )
            session.commit()
            if claimed.rowcount != 1:
                if session.get(Capture, capture_pk) is None:
                    raise NotFound(f"no capture with id {capture_pk!r}")
                raise Conflict("this capture is being processed right now: wait for it to finish, then retry")

    def process_queued(self, limit: int = 100) -> int:
        """Process up to `limit` queued captures, oldest first (the worker loop's step).
        Returns how many were taken; one claimed by another worker meanwhile is skipped."""
        with self.session_factory() as session:
            pks = session.scalars(
                select(Capture.id).where(Capture.status == "queued").order_by(Capture.received_at).limit(limit)
            ).all()
        taken = 0
        for pk in pks:
            try:
                self.process(pk)
                taken += 1
            except Conflict:
                continue
        return taken

    def _next_version(self, session: Session, capture_pk: str) -> int:
        current = session.scalar(select(func.max(Result.version)).where(Result.capture_pk == capture_pk))
        return (current or 0) + 1

    def _store_success(self, capture_pk: str, output: PipelineOutput, timings: dict[str, float]) -> None:
        t0 = time.perf_counter()
        stored = {kind: (self.blobs.put(data), len(data)) for kind, data in encode_artefacts(output).items()}
        with self.session_factory() as session:
            capture = session.get(Capture, capture_pk)
            body = _clean(output.result_body())
            body["items"] = [{**item, "item_id": str(uuid.uuid4())} for item in body["items"]]
            result = Result(
                capture_pk=capture_pk,
                version=self._next_version(session, capture_pk),
                status="done",
                pipeline_version=output.pipeline_version,
                model_version=output.model_version,
                nutrient_db_version=output.nutrient_db_version,
                body=body,
            )
            for kind, (sha, size) in stored.items():
                result.artefacts.append(
                    ResultArtefact(kind=kind, sha256=sha, size_bytes=size, content_type="image/png")
                )
            session.add(result)
            session.flush()
            for position, item in enumerate(body["items"]):
                session.add(
                    ResultItem(
                        result_id=result.id,
                        capture_pk=capture_pk,
                        item_id=item["item_id"],
                        position=position,
                        study_id=capture.study_id,
                        participant_id=capture.participant_id,
                        device_id=capture.device_id,
                        sort_at=capture.sort_at,
                        body=item,
                    )
                )
            timings["store"] = (time.perf_counter() - t0) * 1000.0
            result.timings_ms = _clean(timings)
            capture.status = "done"
            capture.error_code = capture.error_message = None
            capture.current_result_id = result.id
            on_new_result(session, capture, result)  # corrections that still apply carry over
            session.commit()

    def _store_failure(self, capture_pk: str, code: str, message: str, timings: dict[str, float]) -> None:
        with self.session_factory() as session:
            capture = session.get(Capture, capture_pk)
            session.add(
                Result(
                    capture_pk=capture_pk,
                    version=self._next_version(session, capture_pk),
                    status="failed",
                    pipeline_version=PIPELINE_VERSION,
                    error_code=code,
                    error_message=message,
                    timings_ms=_clean(timings),
                )
            )
            capture.status = "failed"
            capture.error_code, capture.error_message = code, message
            session.commit()

    def artefact(self, result: Result | None, kind: str) -> bytes | None:
        """The bytes of one artefact of a result version, or None."""
        if result is None:
            return None
        for a in result.artefacts:
            if a.kind == kind:
                return self.blobs.get(a.sha256)
        return None
