"""The FastAPI app: routers, the error handler, the body-size limit and the lifespan that
builds the shared resources once (engine + migrations, blob store, segmenter, nutrient
repository, processor).

    create_app(settings=None, pipeline=None) -> FastAPI

`pipeline` replaces run_pipeline (CaptureInputs -> PipelineOutput), for tests and workers.
"""

from __future__ import annotations

import asyncio
import functools
import logging
import re
import time
from contextlib import asynccontextmanager, suppress

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from sqlalchemy import inspect as sa_inspect
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from core.errors import FoodvolError, TooManyRequests
from core.threads import limit_numeric_threads
from nutrient_db.bundle import ensure_loaded
from nutrient_db.repository import FoodRepository
from server.api import bowls, captures, corrections, exports, foods, health, meals, results, stereo_calibrations, tokens
from server.blob_gc import sweep_orphans
from server.blobs import BlobStore, LocalBlobStore
from server.db.session import make_engine, make_session_factory, migrate
from server.http_limits import PrintableUrlMiddleware, ReadDeadlineMiddleware
from server.pipeline.result import PipelineOutput, Quality
from server.pipeline.run import run_pipeline
from server.processing import Processor
from server.schemas import ErrorBody
from server.settings import Settings
from server.throttle import FailureThrottle
from server.ui import mount as mount_ui

log = logging.getLogger(__name__)

_HTTP_CODES = {
    400: "bad_request",
    401: "unauthorized",
    403: "forbidden",
    404: "not_found",
    405: "method_not_allowed",
    406: "not_acceptable",
    408: "request_timeout",
    409: "conflict",
    413: "payload_too_large",
    415: "unsupported_media_type",
    422: "invalid_input",
    429: "too_many_requests",
}


class BodyTooLarge(StarletteHTTPException):
    """Raised from inside receive() when the body outgrows the limit (FastAPI re-raises HTTPExceptions
    from body parsing, so it reaches the error handler as a 413)."""


def _error_response(status: int, code: str, message: str, headers: dict | None = None) -> JSONResponse:
    return JSONResponse({"error": {"code": code, "message": message}}, status_code=status, headers=headers)


class BodyLimitMiddleware:
    """413 for request bodies over max_body_bytes: by Content-Length before reading, and by
    counting bytes while reading (chunked uploads or a lying Content-Length)."""

    def __init__(self, app: ASGIApp, max_body_bytes: int) -> None:
        self.app = app
        self.max_body_bytes = max_body_bytes

    def _message(self, size: str) -> str:
        return (
            f"the request body is {size}, more than the limit of {self.max_body_bytes} bytes: send smaller "
            "images (or raise FOODVOL_MAX_BODY_BYTES on the server)"
        )

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        for name, value in scope.get("headers", ()):
            if name == b"content-length":
                try:
                    declared = int(value)
                except ValueError:
                    await _error_response(400, "bad_request", "the Content-Length header is not a number")(
                        scope, receive, send
                    )
                    return
                if declared > self.max_body_bytes:
                    await _error_response(
                        413, "payload_too_large", self._message(f"{declared} bytes"), {"Connection": "close"}
                    )(scope, receive, send)
                    return
        received = 0

        async def limited_receive() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > self.max_body_bytes:
                    raise BodyTooLarge(413, self._message(f"over {received} bytes"))
            return message

        await self.app(scope, limited_receive, send)


def _validation_message(exc: RequestValidationError) -> str:
    parts = []
    for err in exc.errors():
        loc = ".".join(str(p) for p in err.get("loc", ()))
        parts.append(f"{loc}: {err.get('msg', 'invalid')}")
    return "; ".join(parts) + ". Fix these fields and retry (see /docs for the schema)."


def _allowed_methods(request: Request) -> list[str]:
    """Every method the OpenAPI document lists for this path (Starlette's Allow header names only
    the first matching route's methods)."""
    app = request.app
    table = getattr(app.state, "allowed_methods_table", None)
    if table is None:
        table = []
        for template, operations in app.openapi().get("paths", {}).items():
            pattern = "".join(
                r"[^/]+" if part.startswith("{") else re.escape(part) for part in re.split(r"(\{[^}]+\})", template)
            )
            table.append((re.compile(f"^{pattern}$"), sorted(m.upper() for m in operations if m != "parameters")))
        app.state.allowed_methods_table = table
    methods: set[str] = set()
    for regex, ops in table:
        if regex.match(request.url.path):
            methods |= set(ops)
    return sorted(methods)


def _install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(FoodvolError)
    async def foodvol_error(request: Request, exc: FoodvolError) -> JSONResponse:
        if exc.http_status >= 500:
            log.error("%s on %s %s: %s", exc.code, request.method, request.url.path, exc.message)
        headers = {"WWW-Authenticate": "Bearer"} if exc.http_status == 401 else None
        if isinstance(exc, TooManyRequests):
            headers = {"Retry-After": str(exc.retry_after_s)}
        return _error_response(exc.http_status, exc.code, exc.message, headers)

    @app.exception_handler(RequestValidationError)
    async def validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
        return _error_response(422, "invalid_input", _validation_message(exc))

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        code = _HTTP_CODES.get(exc.status_code, "error")
        message = str(exc.detail)
        if exc.status_code == 404:
            message = f"no route {request.method} {request.url.path}: see /docs for the routes of API.md"
        elif exc.status_code == 405:
            allowed = _allowed_methods(request)
            message = f"{request.method} is not allowed on {request.url.path}; use {', '.join(allowed)}"
            return _error_response(405, code, message, {"Allow": ", ".join(allowed)})
        return _error_response(exc.status_code, code, message, getattr(exc, "headers", None))

    @app.exception_handler(Exception)
    async def unexpected_error(request: Request, exc: Exception) -> JSONResponse:
        log.exception("unexpected error on %s %s", request.method, request.url.path)
        return _error_response(
            500,
            "internal_error",
            "the server failed unexpectedly; the error is logged. Retry, and report it if it persists",
        )


def _load_segmenter(settings: Settings):
    """The ONNX segmenter if the model file exists, else (None, why)."""
    if not settings.model_path.is_file():
        return None, f"no model file at {settings.model_path}: set FOODVOL_MODEL_PATH (captures need masks meanwhile)"
    from server.pipeline.segment import OnnxSegmenter

    segmenter = OnnxSegmenter(
        settings.model_path,
        score_threshold=settings.score_threshold,
        mask_threshold=settings.mask_threshold,
        min_area_px=settings.min_area_px,
        refine_iterations=settings.refine_iterations,
    )
    return segmenter, None


def _load_food_repository(engine, session_factory):
    """The nutrient repository; the bundled table is loaded on first start. None when the
    database lacks the nutrient tables (items then carry volumes and a warning, never
    invented nutrients)."""
    if not sa_inspect(engine).has_table("food"):
        log.warning(
            "the nutrient tables are not in the database (migration 0001 creates them): results will carry no nutrients"
        )
        return None
    ensure_loaded(engine)
    return FoodRepository(session_factory)


def stand_in_pipeline(inputs) -> PipelineOutput:
    """FOODVOL_TEST_STAND_IN_PIPELINE: a result that measures nothing, for tests and the bench
    that count the queue's and the storage's own costs."""
    return PipelineOutput(
        items=(),
        reference={"type": inputs.reference.type},
        quality=Quality(valid_depth_fraction=None, stability=None, warnings=("stand-in pipeline: nothing measured",)),
        pipeline_version="stand-in",
    )


def make_blob_store(settings: Settings) -> BlobStore:
    """The configured blob store: the local one in the data dir, or an S3-compatible bucket."""
    if settings.blob_backend == "s3":
        from server.s3blobs import S3BlobStore

        return S3BlobStore(
            settings.s3_bucket,
            prefix=settings.s3_prefix,
            endpoint_url=settings.s3_endpoint_url,
            region=settings.s3_region,
            access_key_id=settings.s3_access_key_id,
            secret_access_key=settings.s3_secret_access_key,
        )
    return LocalBlobStore(settings.blob_dir)


def make_queue(settings: Settings):
    """The PostgreSQL job queue when FOODVOL_JOB_QUEUE is on, else None (in-process processing)."""
    if not settings.job_queue:
        return None
    from server.queue import CaptureQueue

    return CaptureQueue.from_settings(settings)


def maintain(processor: Processor, settings: Settings, *, sweep: bool = True) -> None:
    """Reclaim the captures whose run died (lease ended), run those the embedded default
    stored but never ran (a crash between commit and run; workers take them otherwise), and,
    with sweep, delete orphan blobs."""
    processor.reclaim()
    if settings.process_inline and not settings.job_queue:
        processor.process_queued(older_than_s=settings.lease_s)
    if sweep:
        sweep_orphans(processor.session_factory, processor.blobs, settings.blob_gc_grace_s)


async def _maintenance_loop(processor: Processor, settings: Settings) -> None:
    """maintain() at start-up and every reclaim_interval_s; the orphan sweep, which lists the
    whole store, only every blob_gc_interval_s."""
    swept_at = None
    while True:
        sweep = swept_at is None or time.monotonic() - swept_at >= settings.blob_gc_interval_s
        try:
            await asyncio.to_thread(maintain, processor, settings, sweep=sweep)
            if sweep:
                swept_at = time.monotonic()
        except Exception:  # the database may be down for a while: try again next time
            log.exception("maintenance (reclaim, orphan sweep) failed")
        await asyncio.sleep(settings.reclaim_interval_s)


def create_app(settings: Settings | None = None, *, pipeline=None) -> FastAPI:
    settings = settings or Settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        limit_numeric_threads()
        settings.data_dir.mkdir(parents=True, exist_ok=True)
        engine = make_engine(settings.resolved_database_url())
        migrate(engine)
        session_factory = make_session_factory(engine)
        blobs = make_blob_store(settings)
        segmenter, segmenter_error = _load_segmenter(settings)
        food_repository = _load_food_repository(engine, session_factory)
        fn = pipeline or functools.partial(run_pipeline, segmenter=segmenter, foods=food_repository)
        if settings.test_stand_in_pipeline and pipeline is None:
            fn = stand_in_pipeline
        app.state.settings = settings
        app.state.engine = engine
        app.state.session_factory = session_factory
        app.state.blobs = blobs
        app.state.queue = make_queue(settings)
        app.state.segmenter = segmenter
        app.state.segmenter_error = segmenter_error
        app.state.food_repository = food_repository
        processor = app.state.processor = Processor(
            session_factory,
            blobs,
            fn,
            settings.limits,
            lease_s=settings.lease_s,
            max_runs=settings.pipeline_runs(),
        )
        app.state.auth_throttle = FailureThrottle(settings.auth_max_failures, settings.auth_window_s)
        processor.reclaim()  # runs that died before this start; the loop below runs them
        log.info(
            "foodvol ready: database %s, data dir %s, %d pipeline runs at once",
            engine.url.render_as_string(hide_password=True),
            settings.data_dir,
            processor.max_runs,
        )
        task = asyncio.create_task(_maintenance_loop(processor, settings))
        try:
            yield
        finally:
            task.cancel()
            with suppress(asyncio.CancelledError):
                await task
            engine.dispose()

    app = FastAPI(
        title="foodvol",
        version="1",
        summary="Food volume, mass and nutrients from phone RGB-D captures",
        description="The HTTP contract of API.md. Every /v1 route except /v1/health needs "
        "'Authorization: Bearer <token>' (create one with 'foodvol token create').",
        lifespan=lifespan,
    )
    app.state.settings = settings  # also before start-up, for the serving options (server.cli)
    app.add_middleware(BodyLimitMiddleware, max_body_bytes=settings.max_body_bytes)
    app.add_middleware(
        ReadDeadlineMiddleware, body_timeout_s=settings.body_timeout_s, idle_timeout_s=settings.body_idle_timeout_s
    )
    app.add_middleware(PrintableUrlMiddleware)
    _install_error_handlers(app)
    for module in (captures, results, bowls, foods, health):
        app.include_router(module.router)
    app.include_router(corrections.router)
    app.include_router(meals.router)
    app.include_router(exports.router)
    app.include_router(stereo_calibrations.router)
    app.include_router(tokens.router)
    mount_ui(app)  # the researchers' pages at /ui/ (not in the OpenAPI document)
    _document_body_errors(app)
    return app


def _document_body_errors(app: FastAPI) -> None:
    """An operation with a request body can answer 400 (a body that cannot be parsed at all, e.g.
    not UTF-8) and 422, an authenticated one 429 (server.throttle); say so in the OpenAPI of
    every such operation."""
    generate = app.openapi

    def openapi() -> dict:
        if app.openapi_schema is not None:
            return app.openapi_schema
        schema = generate()
        error = {"content": {"application/json": {"schema": {"$ref": "#/components/schemas/ErrorBody"}}}}
        for operations in schema.get("paths", {}).values():
            for operation in operations.values():
                if isinstance(operation, dict) and "requestBody" in operation:
                    responses = operation.setdefault("responses", {})
                    responses.setdefault("400", {"description": "malformed request", **error})
                    responses.setdefault("422", {"description": "invalid or inconsistent input", **error})
                if isinstance(operation, dict) and "401" in operation.get("responses", {}):
                    # Every authenticated route: a client that keeps failing to authenticate.
                    operation["responses"].setdefault(
                        "429",
                        {"description": "too many failed authentications from this client (see Retry-After)", **error},
                    )
        schema.setdefault("components", {}).setdefault("schemas", {}).setdefault(
            "ErrorBody", ErrorBody.model_json_schema(ref_template="#/components/schemas/{model}")
        )
        return schema

    app.openapi = openapi
