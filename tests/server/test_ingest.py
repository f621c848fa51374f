"""ingest_capture writes the blobs first, then the rows: the rows commit only once every blob is
stored, and not at all when a write fails."""

from __future__ import annotations

import json
import time

import pytest
from sqlalchemy import func, select

from core.errors import StorageError
from server.auth import Principal
from server.blobs import LocalBlobStore
from server.db.models import Capture
from server.ingest import ingest_capture
from tests.server.test_captures import capture_for
from tests.server.test_hardening import _parts


def _ingest(api, ids, blobs, seed: int) -> str:
    cap = capture_for(ids, seed=seed)
    principal = Principal(token_id="t", role="device", study_id=ids["study"], device_id=ids["device"])
    with api.app.state.session_factory() as s:
        return ingest_capture(
            s, blobs, principal, json.dumps(cap.metadata), _parts(cap), None, api.app.state.settings.limits
        ).capture_pk


def _captures(api, ids) -> int:
    with api.app.state.session_factory() as s:
        return s.scalar(select(func.count()).select_from(Capture).where(Capture.device_id == ids["device"]))


def test_the_rows_commit_only_once_every_blob_is_stored(api, ids, tmp_path):
    seen_at_put: list[int] = []

    class Slow(LocalBlobStore):
        def put(self, data: bytes) -> str:
            # 0.3 s: far longer than making and committing the rows, were they not waiting
            time.sleep(0.3)
            seen_at_put.append(_captures(api, ids))
            return super().put(data)

    blobs = Slow(tmp_path)
    capture_pk = _ingest(api, ids, blobs, seed=51)
    assert seen_at_put and set(seen_at_put) == {0}
    with api.app.state.session_factory() as s:
        for part in s.get(Capture, capture_pk).blobs:
            assert len(blobs.get(part.sha256)) == part.size_bytes


def test_a_failed_blob_write_commits_no_row(api, ids, tmp_path):
    class Full(LocalBlobStore):
        def put(self, data: bytes) -> str:
            raise StorageError("no space left on device")

    with pytest.raises(StorageError):
        _ingest(api, ids, Full(tmp_path), seed=52)
    assert _captures(api, ids) == 0
