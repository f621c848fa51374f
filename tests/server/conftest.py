"""Fixtures for the storage and API tests: one app per database backend (SQLite file in a temp
dir; PostgreSQL on 127.0.0.1:5432 database `test` in a fresh schema dropped afterwards), tokens,
and a way to swap the pipeline function."""

from __future__ import annotations

import uuid
from collections.abc import Iterator
from contextlib import contextmanager

import pytest
from fastapi.testclient import TestClient

from server.api.deps import get_processor
from server.app import create_app
from server.auth import create_token
from server.processing import Processor
from server.settings import Settings
from tests.pg import pg_schema_url


@contextmanager
def database_url(backend: str, tmp_dir) -> Iterator[str]:
    if backend == "sqlite":
        yield f"sqlite:///{tmp_dir / 'foodvol.sqlite3'}"
    else:
        with pg_schema_url("fv_test") as url:
            yield url


@pytest.fixture(scope="session", params=["sqlite", "postgresql"])
def backend(request) -> str:
    return request.param


class Api:
    """A running app (lifespan entered) and helpers to mint tokens."""

    def __init__(self, app, client: TestClient, backend: str) -> None:
        self.app, self.client, self.backend = app, client, backend

    def token(self, role: str, study: str | None = None, device: str | None = None) -> dict:
        with self.app.state.session_factory() as session:
            return {"Authorization": f"Bearer {create_token(session, role, study_id=study, device_id=device)}"}

    @contextmanager
    def pipeline(self, fn):
        """Run captures through `fn` instead of the real pipeline while inside the block: the
        routes get a Processor around `fn` through app.dependency_overrides."""
        state = self.app.state
        swapped = Processor(state.session_factory, state.blobs, fn, state.settings.limits)
        self.app.dependency_overrides[get_processor] = lambda: swapped
        try:
            yield
        finally:
            del self.app.dependency_overrides[get_processor]


@pytest.fixture(scope="session")
def api(backend, tmp_path_factory) -> Iterator[Api]:
    tmp = tmp_path_factory.mktemp(f"foodvol-{backend}")
    with database_url(backend, tmp) as url:
        # A 2 MB body limit keeps the 413 tests small; the synthetic captures are ~60 kB. Every
        # test client shares one address, so the failed-authentication throttle (tested with
        # its defaults in test_hardening.py) is set beyond what the 401 tests add up to.
        settings = Settings(
            data_dir=tmp,
            database_url=url,
            model_path=tmp / "no-model.onnx",
            max_body_bytes=2 * 1024 * 1024,
            auth_max_failures=10_000,
        )
        app = create_app(settings)
        with TestClient(app) as client:
            yield Api(app, client, backend)
        app.state.engine.dispose()


@pytest.fixture
def ids() -> dict:
    """Fresh device/study/participant ids, so tests sharing one database never see each other."""
    u = uuid.uuid4().hex[:8]
    return {"device": f"dev-{u}", "study": f"s-{u}", "participant": f"p-{u}"}
