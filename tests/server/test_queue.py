"""The PostgreSQL job queue (server/queue.py) against the real PostgreSQL of this machine, with
the real pipeline on small synthetic captures (masks supplied, no segmenter model): a capture
and its job commit together or not at all; a worker SIGKILLed mid-job; two worker processes and
200 captures; a poison capture; an API process killed mid-upload; the jobs of dead workers."""

from __future__ import annotations

import asyncio
import functools
import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select, text

from server.app import create_app
from server.auth import Principal, create_token
from server.blob_gc import sweep_orphans
from server.blobs import sha256_hex, strip_metadata
from server.db.models import Capture, CaptureBlob, Result, ResultArtefact
from server.ingest import ingest_capture
from server.pipeline.decode import Limits
from server.queue import QUEUE, job_counts
from server.settings import Settings
from tests.pg import pg_schema_url
from tests.server.synthetic import make_box_capture

ROOT = Path(__file__).resolve().parents[2]
MAX_ATTEMPTS = 3
# Fast heartbeats and recovery so a dead worker is noticed within seconds, not the default 30 s.
QUEUE_ENV = {
    "FOODVOL_JOB_QUEUE": "true",
    "FOODVOL_JOB_MAX_ATTEMPTS": str(MAX_ATTEMPTS),
    "FOODVOL_JOB_RETRY_BASE_S": "0.2",
    "FOODVOL_WORKER_HEARTBEAT_S": "0.5",
    "FOODVOL_WORKER_STALLED_S": "2",
    "FOODVOL_WORKER_RECOVERY_S": "0.5",
}


@functools.cache
def _base_capture(seed: int):
    return make_box_capture(seed, device_id=f"dev-{seed}")


class Stack:
    """An API app (in process) on a fresh PostgreSQL schema with the queue on, and worker
    processes (`foodvol worker`) started on the same database and data dir."""

    def __init__(self, url: str, tmp: Path) -> None:
        self.url, self.tmp = url, tmp
        self.env = {
            **os.environ,
            **QUEUE_ENV,
            "FOODVOL_DATABASE_URL": url,
            "FOODVOL_DATA_DIR": str(tmp),
            "FOODVOL_MODEL_PATH": str(tmp / "no-model.onnx"),
            "PYTHONPATH": os.environ.get("PYTHONPATH", str(ROOT)),
        }
        self.settings = Settings(
            data_dir=tmp,
            database_url=url,
            model_path=tmp / "no-model.onnx",
            job_queue=True,
            job_max_attempts=MAX_ATTEMPTS,
            job_retry_base_s=0.2,
            worker_heartbeat_s=0.5,
            worker_stalled_s=2,
            worker_recovery_s=0.5,
        )
        self.app = create_app(self.settings)
        self.workers: list[subprocess.Popen] = []

    def __enter__(self) -> Stack:
        self.client = TestClient(self.app).__enter__()
        with self.app.state.session_factory() as session:
            self.headers = {"Authorization": f"Bearer {create_token(session, 'admin')}"}
        return self

    def stop_workers(self) -> None:
        for w in self.workers:
            if w.poll() is None:
                w.send_signal(signal.SIGTERM)
        for w in self.workers:
            try:
                w.wait(timeout=20)
            except subprocess.TimeoutExpired:
                w.kill()
        self.workers = []

    def __exit__(self, *exc) -> None:
        self.stop_workers()
        self.client.__exit__(*exc)
        self.app.state.engine.dispose()

    def session(self):
        return self.app.state.session_factory()

    def post(self, seed: int, capture_id: str | None = None) -> str:
        """A new capture; with capture_id, one of ten images under a new id (same parts)."""
        if capture_id is None:
            files = make_box_capture(seed, device_id=f"dev-{seed % 7}").multipart()
        else:
            cap = _base_capture(seed % 10)
            files = {
                **cap.multipart(),
                "metadata": (None, json.dumps({**cap.metadata, "capture_id": capture_id}), "application/json"),
            }
        r = self.client.post("/v1/captures", files=files, headers=self.headers)
        assert r.status_code == 202, r.text
        return r.json()["id"]

    def worker(self, name: str, *args: str) -> subprocess.Popen:
        log = open(self.tmp / f"{name}.log", "wb")  # noqa: SIM115 (closed with the process)
        proc = subprocess.Popen(
            [sys.executable, "-m", "server.cli", "-v", "worker", *args],
            cwd=ROOT,
            env=self.env,
            stdout=log,
            stderr=subprocess.STDOUT,
        )
        self.workers.append(proc)
        return proc

    def log(self, name: str) -> str:
        return (self.tmp / f"{name}.log").read_text(errors="replace")

    def statuses(self, pks: list[str]) -> dict[str, str]:
        with self.session() as s:
            return dict(s.execute(select(Capture.id, Capture.status).where(Capture.id.in_(pks))).all())

    def wait_settled(self, pks: list[str], timeout_s: float) -> dict[str, str]:
        deadline = time.monotonic() + timeout_s
        while True:
            statuses = self.statuses(pks)
            if all(v in ("done", "failed") for v in statuses.values()) and len(statuses) == len(pks):
                return statuses
            for w in self.workers:
                assert w.poll() is None or w.returncode in (0, -signal.SIGKILL), f"a worker exited {w.returncode}"
            if time.monotonic() > deadline:
                pytest.fail(f"not settled after {timeout_s} s: {sorted(set(statuses.values()))}")
            time.sleep(0.1)

    def versions(self, pk: str) -> list[tuple[int, str]]:
        with self.session() as s:
            return s.execute(
                select(Result.version, Result.status).where(Result.capture_pk == pk).order_by(Result.version)
            ).all()

    def jobs(self, pks: list[str]) -> list[dict]:
        """The jobs of these captures, oldest first."""
        with self.session() as s:
            rows = s.execute(
                text(
                    "SELECT j.id, j.status::text AS status, j.attempts, j.args, "
                    "(SELECT count(*) FROM procrastinate_events e WHERE e.job_id = j.id AND e.type = 'started') AS starts "
                    "FROM procrastinate_jobs j WHERE j.queue_name = :q AND j.args->>'capture_pk' = ANY(:pks) ORDER BY j.id"
                ),
                {"q": QUEUE, "pks": list(pks)},
            ).mappings()
            return [dict(r) for r in rows]

    def count_jobs(self) -> int:
        with self.session() as s:
            return s.execute(text("SELECT count(*) FROM procrastinate_jobs")).scalar()


@pytest.fixture(scope="module")
def shared_stack(tmp_path_factory) -> Iterator[Stack]:
    """One database and app for the module (a schema's migration and nutrient table cost
    seconds); each test works on captures of its own and stops the workers it started."""
    with pg_schema_url("fv_queue") as url, Stack(url, tmp_path_factory.mktemp("queue")) as s:
        yield s


@pytest.fixture
def stack(shared_stack) -> Iterator[Stack]:
    yield shared_stack
    shared_stack.stop_workers()


def _run_inline_worker(stack: Stack) -> None:
    """A worker in this process until the queue has nothing runnable now."""
    state = stack.app.state
    asyncio.run(state.queue.work(state.processor, once=True))


def test_post_answers_202_and_the_capture_commits_with_its_job(stack):
    pk = stack.post(1)
    jobs = stack.jobs([pk])
    assert [(j["status"], j["args"]) for j in jobs] == [("todo", {"capture_pk": pk, "after": 0})]
    assert stack.statuses([pk]) == {pk: "queued"}
    _run_inline_worker(stack)
    assert stack.statuses([pk]) == {pk: "done"} and stack.versions(pk) == [(1, "done")]
    assert stack.jobs([pk])[0]["status"] == "succeeded"
    # Reprocess goes through the queue too: 202, queued, then a second version.
    r = stack.client.post(f"/v1/captures/{pk}/reprocess", headers=stack.headers)
    assert r.status_code == 202 and r.json()["status"] == "queued"
    _run_inline_worker(stack)
    assert stack.versions(pk) == [(1, "done"), (2, "done")]
    assert [j["args"]["after"] for j in stack.jobs([pk])] == [0, 1]


def test_a_failure_between_the_job_and_the_commit_stores_neither(stack):
    queue, blobs = stack.app.state.queue, stack.app.state.blobs
    cap = make_box_capture(2)
    parts = {name: f[1] for name, f in cap.files.items()}
    jobs_before = stack.count_jobs()

    def defer_then_fail(session, capture_pk):
        queue.defer(session, capture_pk)
        in_tx = session.execute(text("SELECT count(*) FROM procrastinate_jobs")).scalar()
        assert in_tx == jobs_before + 1  # deferred, not committed
        raise ConnectionError("the process dies between the job and the commit")

    with stack.session() as session, pytest.raises(ConnectionError):
        ingest_capture(
            session,
            blobs,
            Principal("t", "admin"),
            json.dumps(cap.metadata),
            parts,
            None,
            Limits(),
            enqueue=defer_then_fail,
        )
    mine = Capture.capture_id == cap.metadata["capture_id"]
    with stack.session() as session:
        assert session.scalar(select(func.count()).select_from(Capture).where(mine)) == 0
    assert stack.count_jobs() == jobs_before
    # The job failing to insert rolls the capture back the same way.
    with stack.session() as session, pytest.raises(Exception, match="boom"):

        def failing_defer(session, capture_pk):
            raise RuntimeError("boom")

        ingest_capture(
            session,
            blobs,
            Principal("t", "admin"),
            json.dumps(cap.metadata),
            parts,
            None,
            Limits(),
            enqueue=failing_defer,
        )
    with stack.session() as session:
        assert session.scalar(select(func.count()).select_from(Capture).where(mine)) == 0
    assert stack.count_jobs() == jobs_before
    # What is left is bytes without a row: the sweep takes them; a committed capture's stay.
    pk = stack.post(3)
    with stack.session() as session:
        kept = set(session.scalars(select(CaptureBlob.sha256))) | set(session.scalars(select(ResultArtefact.sha256)))
    orphans = {sha256_hex(strip_metadata(data)) for data in parts.values()} - kept
    assert orphans, "the uncommitted capture's own rgb image"
    report = sweep_orphans(stack.app.state.session_factory, blobs, grace_s=0)
    assert report.deleted >= len(orphans) and report.referenced == len(kept)
    assert all(blobs.modified_at(sha) is None for sha in orphans) and all(blobs.get(sha) for sha in kept)
    _run_inline_worker(stack)
    assert stack.statuses([pk]) == {pk: "done"}


def test_a_worker_killed_mid_job_loses_nothing_and_adds_no_second_result(stack):
    pks = [stack.post(10 + i) for i in range(6)]
    victim = stack.worker("victim")
    deadline = time.monotonic() + 90
    while True:  # SIGKILL the moment a job is running
        with stack.session() as s:
            running = (
                s.execute(
                    text(
                        "SELECT args FROM procrastinate_jobs WHERE status = 'doing' AND args->>'capture_pk' = ANY(:p)"
                    ),
                    {"p": pks},
                )
                .scalars()
                .all()
            )
        if running:
            victim.send_signal(signal.SIGKILL)
            victim.wait()
            break
        assert victim.poll() is None and time.monotonic() < deadline, stack.log("victim")
        time.sleep(0.005)
    # The victim was the only worker: what is still `doing` now is what it was killed in.
    killed = [j["args"]["capture_pk"] for j in stack.jobs(pks) if j["status"] == "doing"]
    assert len(killed) == 1, "the kill landed inside a job"
    stack.worker("rescuer")
    statuses = stack.wait_settled(pks, timeout_s=90)
    assert set(statuses.values()) == {"done"}
    for pk in pks:
        assert stack.versions(pk) == [(1, "done")], pk
    job = next(j for j in stack.jobs(pks) if j["args"]["capture_pk"] == killed[0])
    assert job["status"] == "succeeded" and job["starts"] == 2 and job["attempts"] >= 1
    assert all(j["status"] == "succeeded" for j in stack.jobs(pks))


def test_two_workers_and_200_captures_none_lost_none_twice(stack):
    """The real pipeline takes ~0.3 s a capture on this shared machine: 200 of them would make
    this test minutes long. Here the workers run the stand-in pipeline
    (FOODVOL_TEST_STAND_IN_PIPELINE: each capture's blobs are read and decoded, nothing is
    measured, the result is stored as usual); every other test here runs the real one."""
    pks = [stack.post(i, capture_id=f"many-{i}") for i in range(200)]
    assert len(set(pks)) == 200
    stack.env["FOODVOL_TEST_STAND_IN_PIPELINE"] = "true"
    try:
        stack.worker("w1")
        stack.worker("w2", "--concurrency", "2")  # two jobs at once in this one
    finally:
        del stack.env["FOODVOL_TEST_STAND_IN_PIPELINE"]
    statuses = stack.wait_settled(pks, timeout_s=150)
    assert set(statuses.values()) == {"done"}
    with stack.session() as s:
        per_capture = dict(
            s.execute(
                select(Result.capture_pk, func.count()).where(Result.capture_pk.in_(pks)).group_by(Result.capture_pk)
            ).all()
        )
    assert per_capture == {pk: 1 for pk in pks}
    jobs = stack.jobs(pks)
    assert len(jobs) == 200 and all(j["status"] == "succeeded" and j["starts"] == 1 for j in jobs)
    done_by = {name: set() for name in ("w1", "w2")}
    for name in done_by:
        for line in stack.log(name).splitlines():
            if line.startswith("INFO server.processing: capture ") and " done:" in line:
                done_by[name].add(line.split()[3])
    assert done_by["w1"] and done_by["w2"], "both workers took jobs"
    assert not done_by["w1"] & done_by["w2"] and done_by["w1"] | done_by["w2"] == set(pks)


def test_a_poison_capture_ends_failed_after_n_tries_without_blocking_the_others(stack):
    poison = stack.post(50)
    with stack.session() as s:
        sha = s.scalar(select(CaptureBlob.sha256).where(CaptureBlob.capture_pk == poison, CaptureBlob.kind == "rgb"))
    path = stack.app.state.blobs.path(sha)
    path.write_bytes(path.read_bytes()[:-10] + b"0123456789")  # the stored image rots: every try fails
    others = [stack.post(51 + i) for i in range(4)]
    stack.worker("w")
    statuses = stack.wait_settled([poison, *others], timeout_s=60)
    assert statuses == {poison: "failed", **{pk: "done" for pk in others}}
    r = stack.client.get(f"/v1/captures/{poison}", headers=stack.headers).json()
    assert r["status"] == "failed" and r["error"]["code"] == "gave_up"
    assert f"failed {MAX_ATTEMPTS} times" in r["error"]["message"] and "blob_corrupt" in r["error"]["message"]
    job = next(j for j in stack.jobs([poison]) if j["args"]["capture_pk"] == poison)
    assert job["status"] == "failed" and job["starts"] == MAX_ATTEMPTS
    assert [s for _, s in stack.versions(poison)] == ["failed"] * MAX_ATTEMPTS
    assert sorted(j["status"] for j in stack.jobs([poison, *others])) == ["failed"] + ["succeeded"] * 4
    with stack.session() as s:
        assert job_counts(s)["failed"] >= 1


def _as_if_a_worker_died_in(stack: Stack, pk: str, attempts: int) -> None:
    """The capture's job `doing` in a worker whose heartbeat stopped an hour ago."""
    with stack.session() as s:
        worker_id = s.execute(text("SELECT procrastinate_register_worker_v1()")).scalar()
        s.execute(
            text("UPDATE procrastinate_jobs SET status = 'doing', worker_id = :w, attempts = :a WHERE id = :j"),
            {"w": worker_id, "a": attempts, "j": stack.jobs([pk])[0]["id"]},
        )
        s.execute(
            text("UPDATE procrastinate_workers SET last_heartbeat = now() - interval '1 hour' WHERE id = :w"),
            {"w": worker_id},
        )
        s.commit()


def _recover(stack: Stack) -> int:
    queue = stack.app.state.queue

    async def recover():
        async with queue.app.open_async():
            return await queue.recover_stalled(stack.app.state.session_factory)

    return asyncio.run(recover())


def test_a_worker_that_died_after_storing_the_result_leaves_one_result(stack):
    """Killed between the result's commit and the job's: the retried job finds the capture
    settled after the version it was deferred at, and stores nothing more."""
    pk = stack.post(61)
    stack.app.state.processor.process(pk)  # what the dead worker committed
    _as_if_a_worker_died_in(stack, pk, attempts=0)
    assert _recover(stack) >= 1 and stack.jobs([pk])[0]["status"] == "todo"
    time.sleep(0.3)  # the back-off before the next try
    _run_inline_worker(stack)
    assert stack.jobs([pk])[0]["status"] == "succeeded" and stack.jobs([pk])[0]["starts"] == 2  # dead run, retry
    assert stack.versions(pk) == [(1, "done")] and stack.statuses([pk]) == {pk: "done"}


def test_the_job_of_a_worker_that_died_on_its_last_try_ends_failed(stack):
    pk = stack.post(60)
    _as_if_a_worker_died_in(stack, pk, attempts=MAX_ATTEMPTS - 1)
    with stack.session() as s:
        s.execute(text("UPDATE captures SET status = 'processing' WHERE id = :pk"), {"pk": pk})
        s.commit()
    assert _recover(stack) >= 1
    assert stack.statuses([pk]) == {pk: "failed"}
    assert [j["status"] for j in stack.jobs([pk])] == ["failed"]
    with stack.session() as s:
        assert "a worker died" in s.get(Capture, pk).error_message


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_an_api_process_killed_mid_upload_leaves_no_half_capture(stack):
    port = _free_port()
    cap = make_box_capture(70)
    mine = Capture.capture_id == cap.metadata["capture_id"]
    boundary = "xxfoodvolxx"
    body = b""
    for name, (filename, data, ctype) in {
        "metadata": ("metadata.json", json.dumps(cap.metadata).encode(), "application/json"),
        **cap.files,
    }.items():
        body += (
            (
                f'--{boundary}\r\nContent-Disposition: form-data; name="{name}"; filename="{filename}"\r\n'
                f"Content-Type: {ctype}\r\n\r\n"
            ).encode()
            + data
            + b"\r\n"
        )
    body += f"--{boundary}--\r\n".encode()
    head = (
        f"POST /v1/captures HTTP/1.1\r\nHost: 127.0.0.1\r\n{stack.headers and 'Authorization: ' + stack.headers['Authorization']}\r\n"
        f"Content-Type: multipart/form-data; boundary={boundary}\r\nContent-Length: {len(body)}\r\n\r\n"
    ).encode()
    outcomes = []
    # Killed with half the body sent, then with the whole body sent and the server at work.
    for sent, wait_s in [(len(body) // 2, 0.3), (len(body), 0.0), (len(body), 0.02)]:
        server = subprocess.Popen(
            [sys.executable, "-m", "server.cli", "serve", "--port", str(port)],
            cwd=ROOT,
            env=stack.env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        try:
            deadline = time.monotonic() + 60
            while True:
                try:
                    conn = socket.create_connection(("127.0.0.1", port), timeout=1)
                    break
                except OSError:
                    assert server.poll() is None and time.monotonic() < deadline
                    time.sleep(0.05)
            conn.sendall(head + body[:sent])
            time.sleep(wait_s)
        finally:
            server.send_signal(signal.SIGKILL)
            server.wait()
            conn.close()
        with stack.session() as s:
            outcomes.append(s.scalar(select(func.count()).select_from(Capture).where(mine)))
    # Whatever the moment, a capture is whole (row, every blob row and blob, its job) or absent.
    with stack.session() as s:
        captures = s.scalars(select(Capture).where(mine)).all()
        for capture in captures:
            assert {b.kind for b in capture.blobs} == set(cap.files), "every part's row"
            for b in capture.blobs:
                stack.app.state.blobs.get(b.sha256)  # and its bytes, verified
    jobs = stack.jobs([c.id for c in captures])
    assert sorted(j["args"]["capture_pk"] for j in jobs) == sorted(c.id for c in captures)
    assert outcomes[0] == 0, "half an upload stores nothing"
    assert len(captures) <= 1  # the same capture_id each time: one capture at most
