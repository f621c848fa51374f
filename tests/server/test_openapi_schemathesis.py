"""schemathesis against the app's own /openapi.json: for generated requests to every route,
no 5xx and no response that breaks the documented schema (status codes, content types,
bodies). Runs on the embedded default (SQLite) with an admin token, so every route is
reached past authentication; the 401/403 paths are covered by the route tests.

The positive-data check is left out for the reason given in the test.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import schemathesis
from hypothesis import HealthCheck, settings
from schemathesis.specs.openapi.checks import positive_data_acceptance

from server.app import create_app
from server.auth import create_token
from server.db.session import make_engine, make_session_factory, migrate
from server.settings import Settings

_DATA = Path(tempfile.mkdtemp(prefix="foodvol-schemathesis-"))
# Its negative cases send wrong tokens on purpose: the failed-authentication throttle (tested in
# test_hardening.py) would soon answer every request 429 and hide the routes from the run.
_SETTINGS = Settings(
    data_dir=_DATA, model_path=_DATA / "no-model.onnx", max_body_bytes=2 * 1024 * 1024, auth_max_failures=1_000_000
)


def _admin_token() -> str:
    _DATA.mkdir(parents=True, exist_ok=True)
    engine = make_engine(_SETTINGS.resolved_database_url())
    migrate(engine)
    with make_session_factory(engine)() as session:
        token = create_token(session, "admin")
    engine.dispose()
    return token


AUTH = {"Authorization": f"Bearer {_admin_token()}"}
app = create_app(_SETTINGS)
schema = schemathesis.openapi.from_asgi("/openapi.json", app)
# The token is configured, not generated: a negative case whose only real mutation would be the
# Authorization header (which call_and_validate replaces) is then never counted as accepted.
schema.config.update(headers=AUTH)


@schema.parametrize()
# 20 examples per operation keeps the whole run near 20 s on 2 cores; seeded via hypothesis'
# derandomize so a failure reproduces.
@settings(
    max_examples=20,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much, HealthCheck.function_scoped_fixture],
)
def test_api_conforms_to_its_schema(case):
    # positive_data_acceptance is left out: a capture is valid only when its images agree with
    # its metadata (sizes, byte lengths, encodings), which no OpenAPI schema can express, so
    # schema-valid random parts are rightly refused with 4xx. Every other check runs.
    case.call_and_validate(headers=AUTH, excluded_checks=[positive_data_acceptance])
