"""`foodvol`: the console command.

    foodvol serve [--host 127.0.0.1] [--port 8000]
    foodvol token create --role device|researcher|admin [--study ID] [--device ID] [--expires-in 30d]
    foodvol token list [--all]
    foodvol token revoke ID
    foodvol worker [--once] [--concurrency N]
    foodvol migrate
    foodvol blobs gc [--grace-s S] [--dry-run]
    foodvol demo [--n 20] [--data-dir var/demo]

and the subcommands that client_sim/, nutrient_db/ and models/ register.
"""

from __future__ import annotations

import argparse
import logging
import os
import shutil
import socket
import sys
import threading
import time
from pathlib import Path

from core.threads import limit_numeric_threads

log = logging.getLogger("foodvol")


def _settings(args):
    from server.settings import Settings

    overrides = {}
    if getattr(args, "data_dir", None):
        overrides["data_dir"] = Path(args.data_dir)
    return Settings(**overrides)


def uvicorn_options(settings) -> dict:
    """The read timeouts of docs/hardening.md, as uvicorn options: the request head within
    header_timeout_s (the body's deadline is the app's ReadDeadlineMiddleware)."""
    from server.http_limits import h11_with_header_timeout

    return {"http": h11_with_header_timeout(settings.header_timeout_s), "timeout_keep_alive": 5}


def cmd_serve(args) -> int:
    import uvicorn

    from server.app import create_app

    settings = _settings(args)
    if args.workers > 1:  # each process builds its app from the environment
        if args.data_dir:
            os.environ["FOODVOL_DATA_DIR"] = args.data_dir
        cmd_migrate(args)  # once, before the processes start, so they do not race to migrate
        uvicorn.run(
            "server.app:create_app",
            factory=True,
            host=args.host,
            port=args.port,
            log_level=args.log_level,
            workers=args.workers,
            **uvicorn_options(settings),
        )
        return 0
    uvicorn.run(
        create_app(settings), host=args.host, port=args.port, log_level=args.log_level, **uvicorn_options(settings)
    )
    return 0


def _duration_s(text: str) -> float:
    """'90s', '45m', '12h', '30d' (or plain seconds) -> seconds."""
    units = {"s": 1, "m": 60, "h": 3600, "d": 86400}
    text = text.strip().lower()
    try:
        if text and text[-1] in units:
            return float(text[:-1]) * units[text[-1]]
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a duration: {text!r} (e.g. 90s, 45m, 12h, 30d)") from None


def _token_session(args):
    from server.db.session import make_engine, make_session_factory, migrate

    settings = _settings(args)
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    engine = make_engine(settings.resolved_database_url())
    migrate(engine)
    return engine, make_session_factory(engine)


def cmd_token_create(args) -> int:
    from datetime import UTC, datetime, timedelta

    from core.errors import FoodvolError
    from server.auth import create_token

    expires_at = None if args.expires_in is None else datetime.now(UTC) + timedelta(seconds=args.expires_in)
    engine, session_factory = _token_session(args)
    try:
        with session_factory() as session:
            token = create_token(session, args.role, study_id=args.study, device_id=args.device, expires_at=expires_at)
    except FoodvolError as exc:
        print(f"foodvol token create: {exc.message}", file=sys.stderr)
        return 2
    finally:
        engine.dispose()
    print(token)
    return 0


def cmd_token_list(args) -> int:
    from server.auth import list_tokens, token_state
    from server.db.models import utc

    engine, session_factory = _token_session(args)
    try:
        with session_factory() as session:
            rows = list_tokens(session, include_ended=args.all)
    finally:
        engine.dispose()
    print("id\trole\tstudy\tdevice\tcreated\texpires\tstate")
    for r in rows:
        when = [utc(t).isoformat(timespec="seconds") if t else "-" for t in (r.created_at, r.expires_at)]
        print("\t".join([r.id, r.role, r.study_id or "-", r.device_id or "-", *when, token_state(r)]))
    return 0


def cmd_token_revoke(args) -> int:
    from core.errors import FoodvolError
    from server.auth import revoke_token

    engine, session_factory = _token_session(args)
    try:
        with session_factory() as session:
            revoke_token(session, args.id)
    except FoodvolError as exc:
        print(f"foodvol token revoke: {exc.message}", file=sys.stderr)
        return 2
    finally:
        engine.dispose()
    print(f"revoked {args.id}")
    return 0


def cmd_worker(args) -> int:
    """Process queued captures until interrupted: the PostgreSQL job queue's worker when
    FOODVOL_JOB_QUEUE is on, else a poll of the captures table (FOODVOL_PROCESS_INLINE=false)."""
    import asyncio

    from server.app import create_app

    settings = _settings(args)
    app = create_app(settings)
    if settings.job_queue:

        async def work() -> int:
            async with app.router.lifespan_context(app):
                await app.state.queue.work(
                    app.state.processor, concurrency=args.concurrency, once=args.once, alive_file=args.alive_file
                )
            return 0

        return asyncio.run(work())

    async def run() -> int:
        async with app.router.lifespan_context(app):
            processor, settings = app.state.processor, app.state.settings
            reclaimed_at = 0.0
            while True:
                if time.monotonic() - reclaimed_at >= settings.reclaim_interval_s:
                    await asyncio.to_thread(processor.reclaim)  # runs of workers that died
                    reclaimed_at = time.monotonic()
                taken = await asyncio.to_thread(processor.process_queued)
                if taken:
                    log.info("processed %d queued captures", taken)
                if args.once:
                    return 0
                if not taken:
                    await asyncio.sleep(args.poll_s)

    try:
        return asyncio.run(run())
    except KeyboardInterrupt:
        return 0


def cmd_migrate(args) -> int:
    """Bring the database to the newest schema and load the bundled nutrient table (the compose
    stack's one-shot service, so API and worker replicas start on a ready database)."""
    from nutrient_db.bundle import ensure_loaded
    from server.db.session import make_engine, migrate

    settings = _settings(args)
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    engine = make_engine(settings.resolved_database_url())
    try:
        migrate(engine)
        ensure_loaded(engine)
    finally:
        engine.dispose()
    print("database is at the newest revision")
    return 0


def cmd_blobs_gc(args) -> int:
    from server.app import make_blob_store
    from server.blob_gc import sweep_orphans
    from server.db.session import make_engine, make_session_factory

    settings = _settings(args)
    engine = make_engine(settings.resolved_database_url())
    try:
        grace = settings.blob_gc_grace_s if args.grace_s is None else args.grace_s
        report = sweep_orphans(make_session_factory(engine), make_blob_store(settings), grace, dry_run=args.dry_run)
    finally:
        engine.dispose()
    print(
        f"{report.scanned} blobs, {report.referenced} referenced, {report.young} too young to judge, "
        f"{report.deleted} orphans {'found' if args.dry_run else 'deleted'}"
    )
    return 0


class _ServerThread:
    """uvicorn in a background thread on a free loopback port."""

    def __init__(self, app, host: str = "127.0.0.1", port: int = 0) -> None:
        import uvicorn

        if port == 0:
            with socket.socket() as s:
                s.bind((host, 0))
                port = s.getsockname()[1]
        self.url = f"http://{host}:{port}"
        options = uvicorn_options(app.state.settings) if hasattr(app.state, "settings") else {}
        self.server = uvicorn.Server(uvicorn.Config(app, host=host, port=port, log_level="warning", **options))
        self.thread = threading.Thread(target=self.server.run, daemon=True)

    def __enter__(self) -> _ServerThread:
        self.thread.start()
        deadline = time.monotonic() + 120
        while not self.server.started:
            if not self.thread.is_alive() or time.monotonic() > deadline:
                raise RuntimeError("the server did not start; see the log above")
            time.sleep(0.05)
        return self

    def __exit__(self, *exc) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=30)


def cmd_demo(args) -> int:
    """Serve the embedded default in process and drive it as phones would (client_sim.run),
    then print the first captures' items, the per-food accuracy tables (client_sim.evaluate)
    and write the plots and one overlay picture."""
    import json

    import httpx

    from client_sim.evaluate import collect, format_items, format_report, plot
    from client_sim.run import run as sim_run
    from server.app import create_app
    from server.auth import create_token
    from server.settings import Settings

    data_dir = Path(args.data_dir)
    marker = data_dir / ".foodvol-demo"
    if marker.exists():  # a previous demo's data: start afresh (never touches other directories)
        shutil.rmtree(data_dir)
    fresh = not data_dir.exists() or not any(data_dir.iterdir())
    data_dir.mkdir(parents=True, exist_ok=True)
    if fresh:
        marker.write_text("created by 'foodvol demo'; the next demo run deletes this directory\n")
    settings = Settings(data_dir=data_dir, database_url=None)
    app = create_app(settings)
    device_id, study_id = "demo-phone-1", "demo-study"
    run_path = settings.data_dir / "run.jsonl"
    with _ServerThread(app) as server:
        with app.state.session_factory() as session:
            device = create_token(session, "device", study_id=study_id, device_id=device_id)
            researcher = create_token(session, "researcher", study_id=study_id)
        with_masks = args.masks or app.state.segmenter is None
        print(
            f"foodvol demo: server {server.url}, data in {settings.data_dir}, "
            + (
                ("masks supplied" + ("" if args.masks else " (no segmenter model found)"))
                if with_masks
                else "segmenter " + app.state.segmenter.model_version
            )
        )
        # Plate meals only: this build has no bowl module, so bowl foods cannot be measured.
        counts = sim_run(
            server.url,
            device,
            args.n,
            run_path,
            profile=args.profile,
            concurrency=2,
            with_masks=with_masks,
            seed=args.seed,
            device_id=device_id,
            study_id=study_id,
            plate_meals_only=True,
        )
        rows = [json.loads(line) for line in run_path.read_text().splitlines()]
        rows.sort(key=lambda r: r["index"])
        print(format_items(rows[:3]))
        records, eval_counts = collect(rows)
        print(format_report(records, eval_counts))
        for p in plot(records, settings.data_dir / "plots"):
            print(f"plot: {p.resolve()}")
        done = [r for r in rows if (r.get("response") or {}).get("status") == "done"]
        if done:
            capture_id = done[0]["response"]["id"]
            with httpx.Client(base_url=server.url, timeout=60) as http:
                png = http.get(
                    f"/v1/captures/{capture_id}/overlay.png", headers={"Authorization": f"Bearer {researcher}"}
                )
            out = settings.data_dir / "overlay.png"
            out.write_bytes(png.content)
            print(f"overlay of capture {capture_id}: {out.resolve()}")
    print(f"{counts['ok']} of {counts['sent']} captures accepted; truth and responses in {run_path.resolve()}")
    return 0 if done else 1


def cmd_api_doc(args: argparse.Namespace) -> int:
    from server.api_reference import render, splice
    from server.app import create_app

    doc = args.path.read_text() if args.path.exists() else ""
    updated = splice(doc, render(create_app(_settings(None)).openapi()))
    if args.check:
        if updated != doc:
            print(f"{args.path} is out of date: run `foodvol api-doc`", file=sys.stderr)
            return 1
        return 0
    args.path.write_text(updated)
    print(f"wrote {args.path}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    from client_sim import cli as sim_cli
    from models import cli as models_cli
    from nutrient_db import cli as nutrient_cli
    from server import stereo_cli

    parser = argparse.ArgumentParser(
        prog="foodvol", description="Food volume, mass and nutrients from phone RGB-D captures."
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="log at INFO level")
    sub = parser.add_subparsers(dest="command", required=True)

    serve = sub.add_parser("serve", help="run the HTTP server (embedded default: SQLite + blobs in FOODVOL_DATA_DIR)")
    serve.add_argument("--host", default="127.0.0.1")
    serve.add_argument("--port", type=int, default=8000)
    serve.add_argument("--data-dir", help="overrides FOODVOL_DATA_DIR")
    serve.add_argument("--log-level", default="info")
    serve.add_argument(
        "--workers", type=int, default=1, help="uvicorn worker processes (settings from the environment)"
    )
    serve.set_defaults(func=cmd_serve)

    token = sub.add_parser("token", help="bearer tokens")
    token_sub = token.add_subparsers(dest="token_command", required=True)
    create = token_sub.add_parser("create", help="print a new token on stdout (only its hash is stored)")
    create.add_argument("--role", required=True, choices=("device", "researcher", "admin"))
    create.add_argument("--study", help="study id (required for device and researcher tokens)")
    create.add_argument("--device", help="device id (required for device tokens)")
    create.add_argument(
        "--expires-in", type=_duration_s, help="the token stops working after this long (90s, 45m, 12h, 30d)"
    )
    create.add_argument("--data-dir", help="overrides FOODVOL_DATA_DIR")
    create.set_defaults(func=cmd_token_create)
    listing = token_sub.add_parser("list", help="the tokens that work (ids, roles, studies; never the tokens)")
    listing.add_argument("--all", action="store_true", help="also revoked and expired tokens")
    listing.add_argument("--data-dir", help="overrides FOODVOL_DATA_DIR")
    listing.set_defaults(func=cmd_token_list)
    revoke = token_sub.add_parser("revoke", help="revoke a token by its id (from 'foodvol token list')")
    revoke.add_argument("id")
    revoke.add_argument("--data-dir", help="overrides FOODVOL_DATA_DIR")
    revoke.set_defaults(func=cmd_token_revoke)

    worker = sub.add_parser(
        "worker", help="process queued captures (when the server runs with FOODVOL_PROCESS_INLINE=false)"
    )
    worker.add_argument("--data-dir", help="overrides FOODVOL_DATA_DIR")
    worker.add_argument("--poll-s", type=float, default=1.0, help="seconds between polls when idle")
    worker.add_argument("--once", action="store_true", help="process what is queued now, then exit")
    worker.add_argument(
        "--concurrency", type=int, default=1, help="jobs one worker process runs at once (job queue only)"
    )
    worker.add_argument("--alive-file", type=Path, help="touched while the worker is healthy (job queue only)")
    worker.set_defaults(func=cmd_worker)

    mig = sub.add_parser("migrate", help="bring the database to the newest schema, load the nutrient table, exit")
    mig.add_argument("--data-dir", help="overrides FOODVOL_DATA_DIR")
    mig.set_defaults(func=cmd_migrate)

    blobs = sub.add_parser("blobs", help="the blob store")
    blobs_sub = blobs.add_subparsers(dest="blobs_command", required=True)
    gc = blobs_sub.add_parser("gc", help="delete blobs no capture or result references (uploads that never committed)")
    gc.add_argument("--grace-s", type=float, help="leave blobs younger than this (default FOODVOL_BLOB_GC_GRACE_S)")
    gc.add_argument("--dry-run", action="store_true", help="only count them")
    gc.add_argument("--data-dir", help="overrides FOODVOL_DATA_DIR")
    gc.set_defaults(func=cmd_blobs_gc)

    api_doc = sub.add_parser("api-doc", help="rewrite the generated reference of docs/API.md from /openapi.json")
    api_doc.add_argument("--path", type=Path, default=Path(__file__).resolve().parents[1] / "docs" / "API.md")
    api_doc.add_argument("--check", action="store_true", help="only say whether the file is up to date (exit 1 if not)")
    api_doc.set_defaults(func=cmd_api_doc)

    demo = sub.add_parser(
        "demo",
        help="start the server in process, drive it with the client simulator, "
        "print a results table and write an overlay PNG",
    )
    demo.add_argument("--n", type=int, default=20, help="number of simulated captures")
    demo.add_argument("--profile", default="typical", help="depth noise profile: ideal, typical, poor")
    demo.add_argument("--seed", type=int, default=0)
    demo.add_argument("--data-dir", default="var/demo")
    demo.add_argument(
        "--masks", action="store_true", help="upload the true masks (measure the geometry alone, without the segmenter)"
    )
    demo.set_defaults(func=cmd_demo)

    for module in (sim_cli, nutrient_cli, models_cli, stereo_cli):
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    limit_numeric_threads()
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
