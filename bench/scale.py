"""Scale benchmark on the PostgreSQL of this machine: the job queue and the results pages.

    python -m bench.scale [--n 60] [--workers 1,2,4] [--stand-in] [--items 10000,1000000] [--skip-queue] [--skip-pages]

Queue: for each worker count, a fresh schema; n captures posted through the API in this process
(the 320x240 synthetic box capture of the server tests, masks supplied) as a backlog; then that
many `foodvol worker` processes (one job at a time each, the real pipeline; --stand-in: the
stand-in pipeline, which counts the queue's and the storage's own costs). Reported: the rate the
backlog drains at (first job started to last result stored) and a job's run time; then 10
captures one at a time into the idle queue: the pickup latency (capture stored -> job started;
LISTEN/NOTIFY wakes a worker) and stored -> result. On 2 cores more workers cannot be faster:
the ratio shows the overhead of running more of them.

Results pages: a fresh schema filled with generate_series (one item per done capture, 20
studies, 300 items a participant, 600 a device, a minute apart), ANALYZE, then the first and a deep
keyset page of /v1/results' own query (server.results.fetch_page, 50 rows) for a researcher's
study, one participant, a device, and a time window; median of repeated runs. A page must not
grow with the table.
"""

from __future__ import annotations

import argparse
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
import uuid
from datetime import UTC, datetime, timedelta
from pathlib import Path

from sqlalchemy import create_engine, text

from bench.machine import describe
from bench.results_doc import records

ROOT = Path(__file__).resolve().parents[1]
PG_URL = os.environ.get("FOODVOL_TEST_PG_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test")
T0 = datetime(2026, 1, 1, tzinfo=UTC)


def new_schema(prefix: str) -> tuple[str, str]:
    schema = f"{prefix}_{uuid.uuid4().hex[:10]}"
    engine = create_engine(PG_URL)
    with engine.begin() as conn:
        conn.execute(text(f'CREATE SCHEMA "{schema}"'))
    engine.dispose()
    return schema, f"{PG_URL}?options=-csearch_path%3D{schema}"


def drop_schema(schema: str) -> None:
    engine = create_engine(PG_URL)
    with engine.begin() as conn:
        conn.execute(text(f'DROP SCHEMA "{schema}" CASCADE'))
    engine.dispose()


def participants(n: int) -> int:
    return max(1, n // 300)  # 300 items each, whatever the table holds


def devices(n: int) -> int:
    return max(1, n // 600)


def fill_results(conn, n: int) -> None:
    """n done captures with one result and one item each, in the tables' real shape, by SQL
    (foreign-key triggers off for the load: the rows are consistent by construction): 20
    studies, 300 items a participant, 600 a device, one a minute."""
    conn.execute(text("SET session_replication_role = replica"))
    p, d = participants(n), devices(n)
    series = "(SELECT i, CAST(:t0 AS timestamptz) + i * interval '1 minute' AS t FROM generate_series(1, :n) i) g"
    for statement in (
        f"""INSERT INTO captures (id, capture_id, device_id, participant_id, study_id, captured_at, received_at,
                                  sort_at, request_sha256, metadata_json, status, updated_at, current_result_id)
            SELECT 'c' || i, 'c' || i, 'dev-' || (i % {d}), 'p-' || (i % {p}), 's-' || (i % 20), t, t, t,
                   md5(i::text), '{{}}', 'done', t, i FROM {series}""",
        f"""INSERT INTO results (id, capture_pk, version, created_at, status, pipeline_version, body)
            SELECT i, 'c' || i, 1, t, 'done', 'bench', '{{}}' FROM {series}""",
        f"""INSERT INTO result_items (id, result_id, capture_pk, item_id, position, study_id, participant_id,
                                      device_id, sort_at, body)
            SELECT i, i, 'c' || i, md5(i::text), 0, 's-' || (i % 20), 'p-' || (i % {p}), 'dev-' || (i % {d}), t,
                   json_build_object('label', 'rice', 'volume_ml', i % 400, 'mask_index', 1) FROM {series}""",
    ):
        conn.execute(text(statement), {"n": n, "t0": T0})
    conn.execute(text("SET session_replication_role = DEFAULT"))
    for table in ("captures", "results", "result_items"):
        conn.execute(text(f"ANALYZE {table}"))


def page_cases(n: int):
    """(name, principal, filters kwargs): the results filters of /v1/results."""
    from server.auth import Principal

    researcher = Principal("bench", "researcher", study_id="s-3")
    admin = Principal("bench", "admin")
    window = (T0 + timedelta(minutes=n // 3), T0 + timedelta(minutes=n // 3 + 20_000))
    return [
        ("study (researcher)", researcher, {}),
        ("participant", admin, {"participant_id": f"p-{participants(n) // 2}"}),
        ("device", admin, {"device_id": f"dev-{devices(n) // 3}"}),
        ("time window", admin, {"since": window[0], "until": window[1]}),
        ("everything (admin)", admin, {}),
    ]


def make_filters(principal, kw):
    from server.results import Filters

    return Filters(principal, kw.get("study_id"), kw.get("participant_id"), kw.get("since"), kw.get("until"))


def device_filters(principal, kw):
    """A device token sees its own rows: the device filter of /v1/results."""
    from server.auth import Principal

    return make_filters(Principal("bench", "device", device_id=kw["device_id"]), {})


def bench_pages(n: int, repeats: int = 15) -> list[str]:
    from server.db.session import make_engine, make_session_factory, migrate
    from server.results import fetch_page

    schema, url = new_schema("fv_bench_pages")
    lines = []
    try:
        engine = make_engine(url)
        migrate(engine)
        t = time.perf_counter()
        with engine.begin() as conn:
            fill_results(conn, n)
        lines.append(f"  {n:,} items stored in {time.perf_counter() - t:.0f} s (generate_series)")
        factory = make_session_factory(engine)
        for name, principal, kw in page_cases(n):
            filters = device_filters(principal, kw) if "device_id" in kw else make_filters(principal, kw)
            with factory() as session:
                first, _ = fetch_page(session, filters, 50, None)
                # a deep page: the keyset position of a row half-way down this filter's rows
                middle = session.execute(filters.statement().offset(min(n // 40, 20_000)).limit(1)).first()
            after = (middle[0].sort_at, middle[0].id) if middle else None
            times = {"first": [], "deep": []}
            for _ in range(repeats):
                for which, position in (("first", None), ("deep", after)):
                    with factory() as session:
                        t = time.perf_counter()
                        rows, _ = fetch_page(session, filters, 50, position)
                        times[which].append((time.perf_counter() - t) * 1000)
            lines.append(
                f"  {name:<20} first page {statistics.median(times['first']):6.1f} ms, deep page "
                f"{statistics.median(times['deep']):6.1f} ms ({len(first)} rows a page)"
            )
        engine.dispose()
    finally:
        drop_schema(schema)
    return lines


def _percentile(values: list[float], q: float) -> float:
    values = sorted(values)
    return values[min(len(values) - 1, int(round(q / 100 * (len(values) - 1))))]


def bench_queue(n: int, workers: int, stand_in: bool, idle_n: int = 10) -> str:
    from fastapi.testclient import TestClient

    from server.app import create_app
    from server.auth import create_token
    from server.settings import Settings
    from tests.server.synthetic import make_box_capture

    schema, url = new_schema("fv_bench_queue")
    tmp = Path(tempfile.mkdtemp(prefix="fv-bench-scale-"))
    env = {
        **os.environ,
        "FOODVOL_JOB_QUEUE": "true",
        "FOODVOL_DATABASE_URL": url,
        "FOODVOL_DATA_DIR": str(tmp),
        "FOODVOL_MODEL_PATH": str(tmp / "no-model.onnx"),
        "FOODVOL_TEST_STAND_IN_PIPELINE": "true" if stand_in else "false",
        "PYTHONPATH": os.environ.get("PYTHONPATH", str(ROOT)),
    }
    settings = Settings(data_dir=tmp, database_url=url, model_path=tmp / "no-model.onnx", job_queue=True)
    app = create_app(settings)
    procs = []
    captures = [make_box_capture(i, device_id=f"dev-{i % 5}") for i in range(n)]
    try:
        with TestClient(app) as client:
            with app.state.session_factory() as session:
                headers = {"Authorization": f"Bearer {create_token(session, 'admin')}"}
            # The backlog first, then the workers: the drain rate is the workers' own.
            pks = _post(client, headers, captures)
            for _ in range(workers):
                procs.append(
                    subprocess.Popen(
                        [sys.executable, "-m", "server.cli", "worker"],
                        cwd=ROOT,
                        env=env,
                        stdout=subprocess.DEVNULL,
                        stderr=subprocess.DEVNULL,
                    )
                )
            rows = _wait(app, pks, procs)
            # Idle pickup: one capture at a time into the empty queue, each waited for.
            idle = []
            for cap in [make_box_capture(10_000 + i, device_id="idle") for i in range(idle_n)]:
                idle += _wait(app, _post(client, headers, [cap]), procs)
    finally:
        for p in procs:
            p.send_signal(signal.SIGTERM)
        for p in procs:
            p.wait(timeout=60)
        app.state.engine.dispose()
        drop_schema(schema)
    done = sum(1 for r in rows if r.status == "done")
    span = (max(r.stored_at for r in rows) - min(r.started_at for r in rows)).total_seconds()

    def ms(rs, start, end, q):
        return _percentile([(getattr(r, end) - getattr(r, start)).total_seconds() * 1000 for r in rs], q)

    return (
        f"  {workers} worker{'s' if workers > 1 else ' '}: backlog of {n} drained at {n / span:5.2f} captures/s "
        f"({done} done in {span:5.1f} s, job started -> result p50 {ms(rows, 'started_at', 'stored_at', 50):4.0f} ms); "
        f"idle queue ({len(idle)} one at a time): stored -> started p50 {ms(idle, 'received_at', 'started_at', 50):4.0f} ms "
        f"p95 {ms(idle, 'received_at', 'started_at', 95):4.0f} ms, -> result p50 {ms(idle, 'received_at', 'stored_at', 50):4.0f} ms"
    )


def _post(client, headers, captures) -> list[str]:
    pks = []
    for cap in captures:
        r = client.post("/v1/captures", files=cap.multipart(), headers=headers)
        assert r.status_code == 202, r.text
        pks.append(r.json()["id"])
    return pks


def _wait(app, pks: list[str], procs) -> list:
    """Wait until every capture is settled; each one's stored, job started and result stored times."""
    deadline = time.monotonic() + 120 + 5 * len(pks)
    while True:
        with app.state.session_factory() as s:
            left = s.execute(
                text("SELECT count(*) FROM captures WHERE id = ANY(:p) AND status NOT IN ('done', 'failed')"),
                {"p": pks},
            ).scalar()
        if left == 0:
            break
        if time.monotonic() > deadline or any(p.poll() is not None for p in procs):
            raise SystemExit(f"{left} captures still not done (or a worker exited)")
        time.sleep(0.02)
    with app.state.session_factory() as s:
        return s.execute(
            text(
                """
            SELECT c.received_at, r.created_at AS stored_at, c.status,
                   (SELECT min(e.at) FROM procrastinate_jobs j JOIN procrastinate_events e ON e.job_id = j.id
                     WHERE j.args->>'capture_pk' = c.id AND e.type = 'started') AS started_at
              FROM captures c JOIN results r ON r.capture_pk = c.id WHERE c.id = ANY(:p)
            """
            ),
            {"p": pks},
        ).all()


@records("scale")
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.scale", description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=60, help="captures per worker count")
    parser.add_argument("--workers", default="1,2,4")
    parser.add_argument("--stand-in", action="store_true", help="the stand-in pipeline (queue and storage costs)")
    parser.add_argument("--items", default="10000,1000000", help="stored items for the results-page timings")
    parser.add_argument("--skip-queue", action="store_true")
    parser.add_argument("--skip-pages", action="store_true")
    args = parser.parse_args(argv)
    print(f"bench.scale on {describe()}; PostgreSQL at {PG_URL.rsplit('@', 1)[-1]}")
    if not args.skip_queue:
        pipeline = "stand-in pipeline" if args.stand_in else "real pipeline, masks supplied"
        print(f"queue: a backlog of {args.n} synthetic 320x240 captures, {pipeline}, one job per worker at a time")
        for w in (int(x) for x in args.workers.split(",")):
            print(bench_queue(args.n, w, args.stand_in), flush=True)
    if not args.skip_pages:
        print("results pages: server.results.fetch_page, 50 rows, median of 15 runs")
        for n in (int(x) for x in args.items.split(",")):
            for line in bench_pages(n):
                print(line, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
