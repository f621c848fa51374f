"""The capture job queue: procrastinate (jobs are rows of the same PostgreSQL database).

    CaptureQueue.defer(session, capture_pk)   the capture's job, in the caller's transaction: the
                                              capture row and its job commit together or not at all
    CaptureQueue.reprocess(session, capture)  a new run of a stored capture, through the queue
    CaptureQueue.work(processor, ...)         a worker: runs jobs, beats, recovers dead workers' jobs

A job runs the one pipeline entry point, Processor.process(capture_pk). Its lock is the capture
id, so two runs of one capture never overlap. Results are written once per job: a job carries
the capture's newest result version when it was deferred (`after`), and a run that finds a
settled version newer than that (a dead worker committed it before the job was marked done) has
nothing left to do.

Failures: a capture's own fault (a FoodvolError of the pipeline: bad input, no plate found) is
settled at once, `failed` with its reason; the same bytes would fail the same way. A failure of
the server (storage, database, an unexpected error) is retried with exponential back-off, and so
is the job of a worker that died (its heartbeat stopped: procrastinate's workers table); after
FOODVOL_JOB_MAX_ATTEMPTS tries the capture ends `failed` with the last reason.
"""

from __future__ import annotations

import asyncio
import logging
from datetime import UTC, datetime, timedelta
from pathlib import Path

from procrastinate import App, BaseRetryStrategy, JobContext, PsycopgConnector, RetryDecision
from procrastinate.jobs import Job, Status
from sqlalchemy import func, select, text, update
from sqlalchemy.engine import make_url
from sqlalchemy.orm import Session, sessionmaker

from core.errors import Conflict
from server.db.models import Capture, Result
from server.processing import Processor

log = logging.getLogger(__name__)

TASK = "foodvol.process_capture"
QUEUE = "captures"
# Error codes of the server's own failures: worth another try. Every other code is the capture's.
RETRYABLE = {"internal_error", "storage_error", "blob_corrupt"}


def conninfo(database_url: str) -> str:
    """libpq's URL for a SQLAlchemy PostgreSQL URL (its search_path option kept)."""
    return make_url(database_url).set(drivername="postgresql").render_as_string(hide_password=False)


class RetryLater(Exception):
    """A run that failed for the server's reasons; procrastinate schedules the next try."""


class GaveUp(Exception):
    """The last try failed; the capture is marked failed."""


class Backoff(BaseRetryStrategy):
    """Try k+1 waits base * 2**(k-1) seconds (at most max_s); none after max_attempts tries."""

    def __init__(self, max_attempts: int, base_s: float, max_s: float) -> None:
        self.max_attempts, self.base_s, self.max_s = max_attempts, base_s, max_s

    def delay_s(self, attempts: int) -> float:
        return min(self.max_s, self.base_s * 2 ** max(attempts - 1, 0))

    def get_retry_decision(self, *, exception: BaseException, job: Job) -> RetryDecision | None:
        tries = job.attempts + 1
        if isinstance(exception, GaveUp) or tries >= self.max_attempts:
            return None
        return RetryDecision(retry_in={"seconds": self.delay_s(tries)})


def newest_version(session: Session, capture_pk: str) -> int:
    return session.scalar(select(func.max(Result.version)).where(Result.capture_pk == capture_pk)) or 0


def settled_after(session: Session, capture_pk: str, after: int) -> bool:
    """Whether a version newer than `after` already settled the capture: done, or failed for
    the capture's own reasons."""
    rows = session.execute(
        select(Result.status, Result.error_code).where(Result.capture_pk == capture_pk, Result.version > after)
    ).all()
    return any(r.status == "done" or r.error_code not in RETRYABLE for r in rows)


class CaptureQueue:
    def __init__(
        self,
        database_url: str,
        *,
        max_attempts: int = 5,
        retry_base_s: float = 2.0,
        retry_max_s: float = 300.0,
        heartbeat_s: float = 5.0,
        stalled_s: float = 30.0,
        recovery_s: float = 10.0,
    ) -> None:
        self.app = App(connector=PsycopgConnector(conninfo=conninfo(database_url)))
        self.backoff = Backoff(max_attempts, retry_base_s, retry_max_s)
        self.max_attempts = max_attempts
        self.heartbeat_s, self.stalled_s, self.recovery_s = heartbeat_s, stalled_s, recovery_s
        self.app.task(name=TASK, queue=QUEUE, pass_context=True, retry=self.backoff)(_process_capture)

    @classmethod
    def from_settings(cls, settings) -> CaptureQueue:
        return cls(
            settings.database_url,
            max_attempts=settings.job_max_attempts,
            retry_base_s=settings.job_retry_base_s,
            retry_max_s=settings.job_retry_max_s,
            heartbeat_s=settings.worker_heartbeat_s,
            stalled_s=settings.worker_stalled_s,
            recovery_s=settings.worker_recovery_s,
        )

    # -- the API side ---------------------------------------------------------------------

    def defer(self, session: Session, capture_pk: str, after: int = 0) -> int:
        """Insert the capture's job on the session's own connection: it commits, or rolls back,
        with whatever the session holds (the capture row). Returns the job id."""
        connection = session.connection().connection.driver_connection
        deferrer = self.app.configure_task(TASK, lock=capture_pk, queue=QUEUE, connection=connection)
        return deferrer.defer(capture_pk=capture_pk, after=after)

    def reprocess(self, session: Session, capture: Capture) -> int:
        """Queue a new run of a stored capture (it becomes `queued`), committed with its job.
        Conflict while a run is in progress (its result would settle the new job unseen)."""
        if capture.status == "processing":
            raise Conflict("this capture is being processed right now: wait for it to finish, then reprocess")
        after = newest_version(session, capture.id)
        capture.status = "queued"
        job_id = self.defer(session, capture.id, after=after)
        session.commit()
        return job_id

    # -- the worker side ------------------------------------------------------------------

    async def work(
        self, processor: Processor, *, concurrency: int = 1, once: bool = False, alive_file: Path | None = None
    ) -> None:
        """Run a worker until stopped (SIGINT/SIGTERM let the jobs in hand finish), or with once
        until the queue is empty. Beside it, a round of stalled-job recovery every recovery_s;
        alive_file is touched after each (a container health check)."""
        async with self.app.open_async():
            recovery = asyncio.create_task(self._recover_forever(processor, alive_file))
            try:
                await self.app.run_worker_async(
                    queues=[QUEUE],
                    concurrency=concurrency,
                    wait=not once,
                    additional_context={"processor": processor, "queue": self},
                    update_heartbeat_interval=self.heartbeat_s,
                    stalled_worker_timeout=self.stalled_s,
                    fetch_job_polling_interval=min(5.0, self.recovery_s),
                )
            finally:
                recovery.cancel()

    async def _recover_forever(self, processor: Processor, alive_file: Path | None) -> None:
        while True:
            try:
                await self.recover_stalled(processor.session_factory)
                if alive_file is not None:
                    alive_file.touch()
            except Exception:  # the next round tries again; a worker keeps working meanwhile
                log.exception("stalled-job recovery failed")
            await asyncio.sleep(self.recovery_s)

    async def recover_stalled(self, session_factory: sessionmaker[Session]) -> int:
        """Give the jobs of dead workers (no heartbeat for stalled_s) another try, or end them
        failed after max_attempts. Returns how many were found. Safe to run in every worker:
        a job another worker recovered first is no longer `doing` and is skipped."""
        manager = self.app.job_manager
        await manager.prune_stalled_workers(self.stalled_s)
        found = await manager.get_stalled_jobs(queue=QUEUE, task_name=TASK, seconds_since_heartbeat=self.stalled_s)
        for job in found:
            tries = job.attempts + 1
            try:
                if tries >= self.max_attempts:
                    await manager.finish_job_by_id_async(job.id, status=Status.FAILED, delete_job=False)
                    reason = f"a worker died while processing this capture, {tries} times: it is not retried again"
                    await asyncio.to_thread(mark_failed, session_factory, job.task_kwargs["capture_pk"], reason)
                else:
                    retry_at = datetime.now(UTC) + timedelta(seconds=self.backoff.delay_s(tries))
                    await manager.retry_job(job, retry_at=retry_at)
                log.warning("job %s of capture %s: its worker died (try %d)", job.id, job.task_kwargs, tries)
            except Exception as exc:  # recovered by another worker meanwhile
                log.info("stalled job %s was taken care of elsewhere: %s", job.id, exc)
        return len(found)


def mark_failed(session_factory: sessionmaker[Session], capture_pk: str, reason: str) -> None:
    """The visible end of a capture that was tried too often (a settled result is kept)."""
    with session_factory() as session:
        session.execute(
            update(Capture)
            .where(Capture.id == capture_pk, Capture.status != "done")
            .values(status="failed", error_code="gave_up", error_message=reason, updated_at=datetime.now(UTC))
        )
        session.commit()


def _process_capture(context: JobContext, capture_pk: str, after: int = 0) -> str:
    """The job: one run of Processor.process, or nothing if an earlier run already settled it."""
    processor: Processor = context.additional_context["processor"]
    queue: CaptureQueue = context.additional_context["queue"]
    tries = context.job.attempts + 1
    factory = processor.session_factory
    with factory() as session:
        if session.get(Capture, capture_pk) is None:
            return "gone"  # deleted meanwhile: nothing to do
        if settled_after(session, capture_pk, after):
            return "settled"
        # This job holds the capture's lock, so no other run of it is in progress: a
        # "processing" left behind is a dead worker's, and ours to take over.
        session.execute(
            update(Capture).where(Capture.id == capture_pk, Capture.status == "processing").values(status="queued")
        )
        session.commit()
    try:
        status = processor.process(capture_pk)
    except Exception as exc:  # the database or the store failed outside the pipeline's own handling
        reason = f"{type(exc).__name__}: {exc}"
        _after_failure(factory, queue, capture_pk, tries, reason)
        raise RetryLater(reason) from exc
    if status == "done":
        return status
    with factory() as session:
        capture = session.get(Capture, capture_pk)
        code, message = capture.error_code, capture.error_message
    if code not in RETRYABLE:
        return status
    _after_failure(factory, queue, capture_pk, tries, f"{code}: {message}")
    raise RetryLater(f"{code}: {message}")


def _after_failure(factory, queue: CaptureQueue, capture_pk: str, tries: int, reason: str) -> None:
    if tries >= queue.max_attempts:
        mark_failed(factory, capture_pk, f"failed {tries} times, the last with {reason}: it is not retried again")
        raise GaveUp(reason)
    # Waiting for the next try: queued, not failed, so a reader knows more is coming.
    with factory() as session:
        session.execute(update(Capture).where(Capture.id == capture_pk).values(status="queued"))
        session.commit()


def job_counts(session: Session) -> dict[str, int]:
    """Jobs of the capture queue by status (for the bench and the tests)."""
    rows = session.execute(
        text("SELECT status::text AS status, count(*) AS n FROM procrastinate_jobs WHERE queue_name = :q GROUP BY 1"),
        {"q": QUEUE},
    ).all()
    return {r.status: r.n for r in rows}
