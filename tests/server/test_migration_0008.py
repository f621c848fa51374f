"""Migration 0008 on a database that holds data: the captures table is rebuilt on SQLite (its
unique key changes), and the rows that reference captures survive it; afterwards one device
id may use one capture_id once per study."""

from __future__ import annotations

from contextlib import contextmanager

import pytest
from alembic import command
from sqlalchemy import text
from sqlalchemy.exc import IntegrityError

from server.db.session import alembic_config, make_engine
from tests.pg import pg_schema_url


@contextmanager
def _url(backend: str, tmp_path):
    if backend == "sqlite":
        yield f"sqlite:///{tmp_path / 'm.sqlite3'}"
    else:
        with pg_schema_url("fv_mig") as url:
            yield url


_CAPTURE = (
    "INSERT INTO captures (id, capture_id, device_id, study_id, received_at, sort_at, request_sha256, "
    "metadata_json, status, updated_at) VALUES (:id, :cid, 'dev', :study, :t, :t, 'x', '{}', 'done', :t)"
)


@pytest.mark.parametrize("backend", ["sqlite", "postgresql"])
def test_upgrade_keeps_the_rows_that_reference_captures(backend, tmp_path):
    with _url(backend, tmp_path) as url:
        engine = make_engine(url)
        config = alembic_config(engine)
        command.upgrade(config, "0007")
        t = "2026-12-01 12:00:00+00:00"
        with engine.begin() as c:
            c.execute(text(_CAPTURE), {"id": "c1", "cid": "k", "study": "s1", "t": t})
            c.execute(
                text(
                    "INSERT INTO capture_blobs (capture_pk, kind, sha256, size_bytes, content_type) "
                    "VALUES ('c1', 'rgb', :sha, 3, 'image/png')"
                ),
                {"sha": "a" * 64},
            )
            c.execute(
                text(
                    "INSERT INTO results (capture_pk, version, created_at, status, pipeline_version) "
                    "VALUES ('c1', 1, :t, 'done', 'p')"
                ),
                {"t": t},
            )
        command.upgrade(config, "0008")
        with engine.begin() as c:
            assert c.execute(text("SELECT count(*) FROM capture_blobs")).scalar() == 1
            assert c.execute(text("SELECT count(*) FROM results")).scalar() == 1
            assert c.execute(text("SELECT claimed_by, lease_until FROM captures")).one() == (None, None)
            c.execute(text(_CAPTURE), {"id": "c2", "cid": "k", "study": "s2", "t": t})  # another study
        with pytest.raises(IntegrityError), engine.begin() as c:
            c.execute(text(_CAPTURE), {"id": "c3", "cid": "k", "study": "s2", "t": t})
        if backend == "sqlite":
            with engine.connect() as c:
                assert c.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1
        engine.dispose()


_TOKEN = (
    "INSERT INTO api_tokens (id, token_sha256, role, study_id, device_id, created_at) "
    "VALUES (:id, :sha, 'device', NULL, :device, '2026-12-01 12:00:00+00:00')"
)


@pytest.mark.parametrize("backend", ["sqlite", "postgresql"])
def test_a_device_token_from_before_takes_the_one_study_its_captures_carry(backend, tmp_path):
    with _url(backend, tmp_path) as url:
        engine = make_engine(url)
        config = alembic_config(engine)
        command.upgrade(config, "0007")
        t = "2026-12-01 12:00:00+00:00"
        capture = _CAPTURE.replace("'dev'", ":device")
        with engine.begin() as c:
            for k, (device, study) in enumerate([("one", "s1"), ("one", "s1"), ("two", "s1"), ("two", "s2")]):
                c.execute(text(capture), {"id": f"c{k}", "cid": f"k{k}", "device": device, "study": study, "t": t})
            for device in ("one", "two", "none"):
                c.execute(text(_TOKEN), {"id": device, "sha": device.ljust(64, "0"), "device": device})
        command.upgrade(config, "0008")
        with engine.begin() as c:
            studies = dict(c.execute(text("SELECT id, study_id FROM api_tokens")).all())
        # one study: bound to it; two studies, or no capture: left for a new token
        assert studies == {"one": "s1", "two": None, "none": None}
        engine.dispose()
