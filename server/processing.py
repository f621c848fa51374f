"""Processing: queued | done | failed -> processing -> done | failed, around run_pipeline.

`Processor.process(capture_pk, inputs=None)` is the one processing entry point: the embedded
default calls it in process with the inputs the ingest decoded, and a worker calls it with the
capture id alone, decoding the stored blobs through the same decode stage. Its `pipeline`
attribute (CaptureInputs -> PipelineOutput) is swappable, e.g. by tests that inject a failure; one
that takes an `artefacts` keyword (run_pipeline) hands its pictures over as soon as they are final,
and they are stored while the run goes on (ArtefactWrites).
A failure of any kind leaves the capture stored, marked failed, with its error. Every run adds
a result version with its own artefacts; older versions keep theirs.

Runs hold leases. A claim is one conditional UPDATE (exact on SQLite, whose writers take turns,
and on PostgreSQL, which re-checks the condition on the row it locked): it takes a queued
capture, or one whose lease ended, and records who holds it (`claimed_by`) and until when
(`lease_until`); a heartbeat renews the lease while the run lasts. A run that dies stops
renewing, and the capture is claimed again once the lease ends (`reclaim()` puts it back in the
queue; `process_queued()` takes it). A `done` or `failed` capture is never claimed again except
by an explicit reprocess (`again=True`). A run stores its result only while it still holds the
lease, so a run that lost its lease (e.g. paused past it) cannot store a second result. An
ingest that runs its capture at once claims it in the capture's own first commit (`claim_new`)
and runs it under the slot it decoded in (`run_claimed`).
Concurrent runs are bounded by a semaphore (`slot()`), sized from the memory one run needs.
"""

from __future__ import annotations

import inspect
import logging
import math
import os
import socket
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from concurrent.futures import Future
from contextlib import contextmanager
from datetime import UTC, datetime, timedelta

import cv2
import numpy as np
from sqlalchemy import and_, func, or_, select, true, update
from sqlalchemy.orm import Session, lazyload, sessionmaker

from core.errors import Conflict, FoodvolError, InvalidInput, NotFound
from core.metadata import CaptureMetadata
from server.blobs import BlobStore
from server.corrections import on_new_result
from server.db.models import Bowl, Capture, Result, ResultArtefact, ResultItem
from server.overlays import levels_json
from server.pipeline.bowl_template import BowlTemplate
from server.pipeline.decode import Limits, decode_capture, encode_depth_png16_mm
from server.pipeline.inputs import CaptureInputs, Reference
from server.pipeline.parallel import pool
from server.pipeline.result import PIPELINE_VERSION, PipelineOutput
from server.stereo_calibrations import resolve_calibration

log = logging.getLogger(__name__)

# A run renews its lease every third of it, so a lease ends only when its holder stopped
# (killed, frozen) for a whole lease.
DEFAULT_LEASE_S = 60.0
PipelineFn = Callable[[CaptureInputs], PipelineOutput]
# Called with the session and the capture in the transaction that settles a run (done or
# failed), before its commit: work that must be durable with the outcome (the first answer).
Settle = Callable[[Session, Capture], object]
# Label images are long runs of one value, which deflate packs alone: PNG's per-row filter
# search costs several times the compression and gains nothing on them.
_PNG_FAST = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_NONE]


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


# How each image artefact is stored, by the name run_pipeline gives it (ArtefactSink).
_ENCODERS: dict[str, Callable[[np.ndarray], bytes]] = {
    "depth_used": encode_depth_png16_mm,
    "item_labels": _png,
    "reference_labels": _png,
}


def _images(output: PipelineOutput) -> dict[str, np.ndarray]:
    a = output.artefacts
    found = {"depth_used": a.depth_used_m, "item_labels": a.item_labels, "reference_labels": a.reference_labels}
    return {kind: image for kind, image in found.items() if image is not None}


def _same(a: np.ndarray, b: np.ndarray) -> bool:
    return a is b or (a.dtype == b.dtype and np.array_equal(a, b))


class ArtefactWrites:
    """The pipeline's ArtefactSink: each picture it hands over is encoded on the pipeline's pool
    and written on the blob store's writer threads at once, while the run goes on. `stored(output)`
    then gives every artefact of the output as (sha256, size), waiting for those started and
    writing the rest (or any that differs from what was handed over). A run that fails leaves what
    it wrote to the orphan sweep."""

    def __init__(self, blobs: BlobStore) -> None:
        self.blobs = blobs
        self._started: dict[str, tuple[np.ndarray, Future[tuple[Future[str], int]]]] = {}

    def __call__(self, kind: str, image: np.ndarray) -> None:
        if kind in _ENCODERS:
            self._started[kind] = (image, pool().submit(self._encode_and_put, kind, image))

    def _encode_and_put(self, kind: str, image: np.ndarray) -> tuple[Future[str], int]:
        # The write waits on the disk or the network: on the pipeline's few threads it would hold
        # up the OpenCV work of the captures running beside this one.
        data = _ENCODERS[kind](image)
        return self.blobs.start_puts([data])[0], len(data)

    def stored(self, output: PipelineOutput) -> dict[str, tuple[str, int]]:
        images = _images(output)
        early = {
            kind: started[1]
            for kind, started in self._started.items()
            if kind in images and _same(started[0], images[kind])
        }
        # the rest compressed side by side (OpenCV releases the GIL)
        kinds = [kind for kind in images if kind not in early]
        rest = dict(zip(kinds, pool().map(lambda kind: _ENCODERS[kind](images[kind]), kinds)))
        if output.artefacts.overlay_levels:
            rest["overlay_levels"] = levels_json(output.artefacts.overlay_levels)
        shas = self.blobs.put_many(list(rest.values()))
        stored = {}
        for kind, encoded in early.items():
            put, size = encoded.result()
            stored[kind] = (put.result(), size)
        stored.update({kind: (sha, len(data)) for (kind, data), sha in zip(rest.items(), shas)})
        return stored


def _takes_keyword(fn: Callable, name: str) -> bool:
    try:
        return name in inspect.signature(fn).parameters
    except (TypeError, ValueError):  # no signature to read (a builtin)
        return False


class Processor:
    """Runs stored captures through the pipeline. Thread-safe; one per app or worker.

    lease_s : how long a claim lasts unrenewed; max_runs : pipeline runs at once in this process.
    """

    def __init__(
        self,
        session_factory: sessionmaker[Session],
        blobs: BlobStore,
        pipeline: PipelineFn,
        limits: Limits = Limits(),
        *,
        lease_s: float = DEFAULT_LEASE_S,
        max_runs: int = 1,
    ) -> None:
        self.session_factory = session_factory
        self.blobs = blobs
        self.pipeline = pipeline
        self.limits = limits
        self.lease_s = float(lease_s)
        self.max_runs = max_runs
        self._runs = threading.BoundedSemaphore(max_runs)
        # Names this process in claimed_by; each claim adds its own run id.
        self.holder = f"{socket.gethostname()[:30]}:{os.getpid()}"

    @contextmanager
    def slot(self) -> Iterator[None]:
        """One of the max_runs places for a decode or pipeline run (waits for one)."""
        with self._runs:
            yield

    def load_inputs(self, session: Session, capture: Capture) -> CaptureInputs:
        """Decode a stored capture from its verified blobs (the decode stage, as at ingest)."""
        meta = CaptureMetadata.model_validate(capture.metadata_json)
        parts = {b.kind: self.blobs.get(b.sha256) for b in capture.blobs}
        reference = resolve_reference(session, meta, capture.study_id)
        calibration = resolve_calibration(session, meta, capture.study_id)
        return decode_capture(meta, parts, limits=self.limits, reference=reference, stereo_calibration=calibration)

    def process(
        self,
        capture_pk: str,
        inputs: CaptureInputs | None = None,
        decode_ms: float | None = None,
        *,
        again: bool = False,
        settle: Settle | None = None,
    ) -> str:
        """Claim the capture and run it: queued (or lease ended) -> processing -> done | failed.
        Returns the capture's status afterwards.

        inputs : the capture already decoded (by the ingest, which took decode_ms), else
        decoded from its blobs. again : also run a done or failed capture (a reprocess);
        without it such a capture is left as it is and its status returned. settle : called in
        the transaction that stores this run's outcome, if it does. Conflict if a run of this
        capture holds a live lease; NotFound if there is no such capture.
        """
        with self.slot():
            run = self._claim(capture_pk, again=again)
            if run is None:
                return self._status(capture_pk)
            return self._run(capture_pk, run, inputs, decode_ms, settle)

    def claim_new(self, capture: Capture) -> str:
        """Claim a capture being stored, before its first commit: it is committed already held
        by a new run (as `_claim` would leave it, without a commit of its own). Returns the run,
        for `run_claimed`."""
        now = datetime.now(UTC)
        run = self._run_id()
        capture.status, capture.claimed_by = "processing", run
        capture.lease_until = now + timedelta(seconds=self.lease_s)
        return run

    def run_claimed(
        self, capture_pk: str, run: str, inputs: CaptureInputs, decode_ms: float, settle: Settle | None = None
    ) -> str:
        """Run a capture claimed by `claim_new`, in the slot the caller holds (that of its decode)."""
        return self._run(capture_pk, run, inputs, decode_ms, settle)

    def _run_id(self) -> str:
        return f"{self.holder}/{uuid.uuid4().hex[:12]}"

    def _status(self, capture_pk: str) -> str:
        with self.session_factory() as session:
            return session.scalar(select(Capture.status).where(Capture.id == capture_pk))

    def _run(
        self,
        capture_pk: str,
        run: str,
        inputs: CaptureInputs | None,
        decode_ms: float | None,
        settle: Settle | None = None,
    ) -> str:
        timings: dict[str, float] = {} if decode_ms is None else {"decode": decode_ms}
        with self._heartbeat(capture_pk, run):
            try:
                if inputs is None:
                    t0 = time.perf_counter()
                    with self.session_factory() as session:
                        inputs = self.load_inputs(session, session.get(Capture, capture_pk))
                    timings["decode"] = (time.perf_counter() - t0) * 1000.0
                writes = ArtefactWrites(self.blobs)
                # read at each run, not once: `pipeline` may be swapped for one without the keyword
                if _takes_keyword(self.pipeline, "artefacts"):
                    output = self.pipeline(inputs, artefacts=writes)
                else:
                    output = self.pipeline(inputs)
                inputs = None  # the arrays may go before the result is encoded
                timings.update(output.timings_ms)
                if not self._store_success(capture_pk, run, output, writes, timings, settle):
                    return self._status(capture_pk)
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
                if not self._store_failure(capture_pk, run, code, message, timings, settle):
                    return self._status(capture_pk)
                return "failed"

    def _lease_ended(self, now: datetime):
        return and_(Capture.status == "processing", or_(Capture.lease_until.is_(None), Capture.lease_until < now))

    def _claim(self, capture_pk: str, *, again: bool = False, strict: bool = True) -> str | None:
        """Take the capture with one conditional UPDATE; returns the run's claimed_by, or None
        for a done/failed capture (without `again`). strict: Conflict/NotFound when another run
        holds it or it does not exist; otherwise None for those too."""
        now = datetime.now(UTC)
        run = self._run_id()
        claimable = or_(Capture.status == "queued", self._lease_ended(now))
        if again:
            claimable = or_(claimable, Capture.status.in_(("done", "failed")))
        with self.session_factory() as session:
            claimed = session.execute(
                update(Capture)
                .where(Capture.id == capture_pk, claimable)
                .values(
                    status="processing",
                    claimed_by=run,
                    lease_until=now + timedelta(seconds=self.lease_s),
                    updated_at=now,
                )
            )
            session.commit()
            if claimed.rowcount == 1:
                return run
            status = session.scalar(select(Capture.status).where(Capture.id == capture_pk))
        if status is None and strict:
            raise NotFound(f"no capture with id {capture_pk!r}")
        if status == "processing" and strict:
            raise Conflict("this capture is being processed right now: wait for it to finish, then retry")
        return None

    @contextmanager
    def _heartbeat(self, capture_pk: str, run: str) -> Iterator[None]:
        """Renew the run's lease every third of it until the block ends."""
        stop = threading.Event()

        def renew() -> None:
            while not stop.wait(self.lease_s / 3.0):
                try:
                    with self.session_factory() as session:
                        renewed = session.execute(
                            update(Capture)
                            .where(Capture.id == capture_pk, Capture.claimed_by == run, Capture.status == "processing")
                            .values(lease_until=datetime.now(UTC) + timedelta(seconds=self.lease_s))
                        )
                        session.commit()
                    if renewed.rowcount != 1:
                        log.warning(
                            "capture %s: the lease of run %s was taken over; its result will be dropped",
                            capture_pk,
                            run,
                        )
                        return
                except Exception:  # a database hiccup: the next beat tries again
                    log.exception("capture %s: could not renew the lease", capture_pk)

        beat = threading.Thread(target=renew, name=f"lease-{capture_pk[:8]}", daemon=True)
        beat.start()
        try:
            yield
        finally:
            stop.set()
            beat.join()

    def _hold(self, session: Session, capture_pk: str, run: str) -> Capture | None:
        """Inside a store transaction: the capture if `run` still holds it. The UPDATE locks the
        row (PostgreSQL) or the database (SQLite) until commit, so no claim can slip between
        this check and the commit."""
        held = session.execute(
            update(Capture)
            .where(Capture.id == capture_pk, Capture.claimed_by == run, Capture.status == "processing")
            .values(updated_at=datetime.now(UTC))
        )
        if held.rowcount != 1:
            session.rollback()
            log.warning("capture %s: run %s lost its lease before storing; its result is dropped", capture_pk, run)
            return None
        # The store reads none of the capture's blob rows: loaded only if something asks.
        return session.get(Capture, capture_pk, populate_existing=True, options=[lazyload(Capture.blobs)])

    def reclaim(self) -> int:
        """Put every capture whose lease ended back in the queue (at start-up and
        periodically). Returns how many."""
        now = datetime.now(UTC)
        with self.session_factory() as session:
            reclaimed = session.execute(
                update(Capture)
                .where(self._lease_ended(now))
                .values(status="queued", claimed_by=None, lease_until=None, updated_at=now)
            )
            session.commit()
        if reclaimed.rowcount:
            log.warning("reclaimed %d captures whose run died (lease ended)", reclaimed.rowcount)
        return reclaimed.rowcount

    def process_queued(self, limit: int = 100, *, older_than_s: float = 0.0) -> int:
        """Run up to `limit` claimable captures (queued, or lease ended), oldest first, one
        claim at a time: the worker loop's step. older_than_s: only captures received that
        long ago (the in-process sweep leaves fresh ones to the request that stored them).
        Returns how many this call ran; one another worker claimed first is skipped."""
        taken = 0
        skipped: set[str] = set()
        while taken < limit:
            now = datetime.now(UTC)
            with self.session_factory() as session:
                pk = session.scalar(
                    select(Capture.id)
                    .where(
                        or_(Capture.status == "queued", self._lease_ended(now)),
                        Capture.received_at <= now - timedelta(seconds=older_than_s),
                        Capture.id.not_in(skipped) if skipped else true(),
                    )
                    .order_by(Capture.received_at)
                    .limit(1)
                )
            if pk is None:
                return taken
            with self.slot():
                run = self._claim(pk, strict=False)
                if run is None:
                    skipped.add(pk)
                    continue
                self._run(pk, run, None, None)
            taken += 1
        return taken

    def _next_version(self, session: Session, capture_pk: str) -> int:
        current = session.scalar(select(func.max(Result.version)).where(Result.capture_pk == capture_pk))
        return (current or 0) + 1

    def _store_success(
        self,
        capture_pk: str,
        run: str,
        output: PipelineOutput,
        writes: ArtefactWrites,
        timings: dict[str, float],
        settle: Settle | None,
    ) -> bool:
        """Store the run's result if it still holds the lease; False if it lost it."""
        t0 = time.perf_counter()
        stored = writes.stored(output)
        with self.session_factory() as session:
            capture = self._hold(session, capture_pk, run)
            if capture is None:
                return False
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
                content_type = "application/json" if kind == "overlay_levels" else "image/png"
                result.artefacts.append(
                    ResultArtefact(kind=kind, sha256=sha, size_bytes=size, content_type=content_type)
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
            capture.claimed_by = capture.lease_until = None
            capture.current_result_id = result.id
            session.expire(capture, ["current_result"])  # loaded again from the identity map
            on_new_result(session, capture, result)  # corrections that still apply carry over
            if settle is not None:
                settle(session, capture)
            session.commit()
        return True

    def _store_failure(
        self, capture_pk: str, run: str, code: str, message: str, timings: dict[str, float], settle: Settle | None
    ) -> bool:
        with self.session_factory() as session:
            capture = self._hold(session, capture_pk, run)
            if capture is None:
                return False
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
            capture.claimed_by = capture.lease_until = None
            if settle is not None:
                settle(session, capture)
            session.commit()
        return True

    def artefact(self, result: Result | None, kind: str) -> bytes | None:
        """The bytes of one artefact of a result version, or None."""
        if result is None:
            return None
        for a in result.artefacts:
            if a.kind == kind:
                return self.blobs.get(a.sha256)
        return None
