"""The scripted client against the real app: a retry after a dropped response
stores the capture once; transient errors are retried, client errors are not."""

from __future__ import annotations

import json
from contextlib import contextmanager

import cv2
import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select

from client_sim.client import multipart_body, post_capture
from client_sim.generate import make_capture
from server.app import create_app
from server.auth import create_token
from server.db.models import Capture, CaptureBlob, ResultArtefact
from server.settings import Settings
from tests.pg import pg_schema_url

# post_capture sets a per-request timeout, which matters for real servers; TestClient ignores it and warns.
pytestmark = pytest.mark.filterwarnings("ignore:You should not use the 'timeout' argument with the TestClient")


@contextmanager
def _database(backend: str, tmp_path):
    if backend == "sqlite":
        yield f"sqlite:///{tmp_path / 'sim.sqlite3'}"
        return
    with pg_schema_url("fv_sim") as url:
        yield url


class DropFirstResponses(httpx.BaseTransport):
    """Delivers every request to the app, but loses the first ``n`` responses on
    the way back, as a phone losing its connection after the upload."""

    def __init__(self, inner: httpx.BaseTransport, n: int = 1) -> None:
        self.inner, self.n, self.requests = inner, n, []

    def handle_request(self, request: httpx.Request) -> httpx.Response:
        self.requests.append(request)
        response = self.inner.handle_request(request)
        if len(self.requests) <= self.n:
            response.read()
            response.close()
            raise httpx.ReadError("connection reset before the response arrived", request=request)
        return response


@pytest.fixture(scope="module", params=["sqlite", "postgresql"])
def app_client(request, tmp_path_factory):
    # one app per database for the module: every test uses its own capture ids
    tmp_path = tmp_path_factory.mktemp(f"sim-{request.param}")
    with _database(request.param, tmp_path) as url:
        app = create_app(Settings(data_dir=tmp_path, database_url=url, model_path=tmp_path / "no-model.onnx"))
        with TestClient(app) as tc:
            yield app, tc
        app.state.engine.dispose()


def _count(app, capture_id: str) -> int:
    with app.state.session_factory() as session:
        return session.scalar(select(func.count()).select_from(Capture).where(Capture.capture_id == capture_id))


def test_retry_after_dropped_response_stores_one_capture(app_client):
    app, tc = app_client
    with app.state.session_factory() as session:
        token = create_token(session, "device", study_id="sim", device_id="sim-phone-1")
    capture = make_capture(np.random.default_rng(7), with_masks=True, foods=["rice", "egg"])
    transport = DropFirstResponses(tc._transport, n=2)
    sleeps = []
    with httpx.Client(transport=transport, base_url=str(tc.base_url)) as http:
        r = post_capture(http, capture, token, sleep=sleeps.append)
    assert r.status_code == 201, r.text
    assert r.json()["capture_id"] == capture.capture_id
    assert len(transport.requests) == 3  # two lost responses, then the answer
    assert len(sleeps) == 2 and sleeps[1] > sleeps[0] * 0.9  # back-off grows (jitter 0.5..1)
    assert len({req.content for req in transport.requests}) == 1  # byte-identical retries
    assert {req.headers["Idempotency-Key"] for req in transport.requests} == {capture.capture_id}
    assert _count(app, capture.capture_id) == 1


def test_sim_run_posts_captures_and_eval_scores_them(app_client, tmp_path):
    from client_sim.evaluate import collect
    from client_sim.run import run

    app, tc = app_client
    with app.state.session_factory() as session:
        token = create_token(session, "device", study_id="sim", device_id="sim-phone-1")
    out = tmp_path / "run.jsonl"
    counts = run("", token, 2, out, with_masks=True, concurrency=2, seed=5, progress=False, http=tc)
    assert counts == {"sent": 2, "ok": 2, "failed": 0}
    rows = [json.loads(line) for line in out.read_text().splitlines()]
    assert sorted(r["index"] for r in rows) == [0, 1]
    assert all(r["response"]["capture_id"] == r["truth"]["capture_id"] for r in rows)
    records, stats = collect(rows)
    assert stats["truth_items"] == sum(len(r["truth"]["items"]) for r in rows)
    assert len(records) + stats.get("missed", 0) == stats["truth_items"]
    # a second run with the same seed re-sends the same captures: answered, not stored twice
    run("", token, 2, tmp_path / "again.jsonl", with_masks=True, concurrency=1, seed=5, progress=False, http=tc)
    assert all(_count(app, r["truth"]["capture_id"]) == 1 for r in rows)


def test_sim_run_registers_bowls_or_says_why_not(app_client, tmp_path):
    from client_sim.run import run

    app, tc = app_client
    with app.state.session_factory() as session:
        token = create_token(session, "device", study_id="sim", device_id="sim-phone-1")
        researcher = create_token(session, "researcher", study_id="sim")
    out = tmp_path / "bowls.jsonl"
    counts = run(
        "", token, 1, out, with_masks=True, seed=6, progress=False, http=tc, researcher_token=researcher, foods=["soup"]
    )
    (row,) = [json.loads(line) for line in out.read_text().splitlines()]
    reg = row["bowl_registration"]
    assert reg["truth"]["capacity_ml"] > row["truth"]["items"][0]["volume_ml"]
    assert reg["status_code"] == 201, reg
    assert counts["ok"] == 1  # the capture went out referencing the new bowl
    bowl = tc.get(f"/v1/bowls/{reg['bowl_id']}", headers={"Authorization": f"Bearer {token}"}).json()
    # a 12 MP ruler photo with 1.5 px clicks: the ruler fit's capacity error is a fraction of a
    # percent (bench.bowls); 3 % still catches a unit or scale mistake
    assert bowl["capacity_ml"] == pytest.approx(reg["truth"]["capacity_ml"], rel=0.03)
    # The capture measured against it: the soup's volume from the bowl's fill level, reported in
    # result.bowl and as the item's volume. ARCore-like depth, a hand-held phone: bench.bowls
    # finds median errors well under 3 % and a tail; 15 % catches a wrong template or level.
    result = row["response"]["result"]
    assert result["bowl"]["bowl_id"] == reg["bowl_id"] and 0 < result["bowl"]["fullness"] < 1
    (item,) = result["items"]
    assert item["volume_ml"] == pytest.approx(row["truth"]["items"][0]["volume_ml"], rel=0.15)
    assert item["volume_ml"] == pytest.approx(result["bowl"]["fill_volume_ml"], abs=0.01)
    assert item["volume_kind"] == "liquid"
    # The run stored the bowl's 50 mL levels; overlay.png draws them (white lines) on the photo.
    capture_id = row["response"]["id"]
    with app.state.session_factory() as session:
        kinds = set(
            session.scalars(
                select(ResultArtefact.kind)
                .join(Capture, Capture.current_result_id == ResultArtefact.result_id)
                .where(Capture.id == capture_id)
            )
        )
        rgb_sha = session.scalar(
            select(CaptureBlob.sha256).where(CaptureBlob.capture_pk == capture_id, CaptureBlob.kind == "rgb")
        )
        levels_sha = session.scalar(
            select(ResultArtefact.sha256)
            .join(Capture, Capture.current_result_id == ResultArtefact.result_id)
            .where(Capture.id == capture_id, ResultArtefact.kind == "overlay_levels")
        )
    assert {"item_labels", "overlay_levels"} <= kinds and "overlay" not in kinds  # drawn on request
    png = tc.get(f"/v1/captures/{capture_id}/overlay.png", headers={"Authorization": f"Bearer {token}"})
    assert png.status_code == 200
    overlay = cv2.imdecode(np.frombuffer(png.content, np.uint8), cv2.IMREAD_GRAYSCALE).astype(int)
    photo = cv2.imdecode(np.frombuffer(app.state.blobs.get(rgb_sha), np.uint8), cv2.IMREAD_GRAYSCALE).astype(int)
    points = np.concatenate([np.asarray(lv["points"]) for lv in json.loads(app.state.blobs.get(levels_sha))])
    x, y = np.round(points).astype(int).T
    on = (x >= 0) & (x < photo.shape[1]) & (y >= 0) & (y < photo.shape[0])
    assert on.sum() > 50 and (overlay[y[on], x[on]] - photo[y[on], x[on]]).mean() > 20  # white lines drawn


def test_client_error_is_not_retried(app_client):
    app, tc = app_client
    capture = make_capture(np.random.default_rng(8), foods=["brownie"])
    calls = []

    def spy(request):
        calls.append(request)
        return tc._transport.handle_request(request)

    with httpx.Client(transport=httpx.MockTransport(spy), base_url=str(tc.base_url)) as http:
        r = post_capture(http, capture, "not-a-token", sleep=lambda s: None)
    assert r.status_code == 401
    assert len(calls) == 1
    assert _count(app, capture.capture_id) == 0


def test_server_errors_are_retried_then_returned():
    capture = make_capture(np.random.default_rng(9), foods=["egg"])
    statuses = iter([503, 502, 201])
    calls = []

    def handler(request):
        calls.append(request)
        return httpx.Response(next(statuses), json={})

    with httpx.Client(transport=httpx.MockTransport(handler), base_url="http://sim") as http:
        assert post_capture(http, capture, "t", sleep=lambda s: None).status_code == 201
    assert len(calls) == 3

    def always_down(request):
        raise httpx.ConnectError("connection refused", request=request)

    with httpx.Client(transport=httpx.MockTransport(always_down), base_url="http://sim") as http:
        with pytest.raises(httpx.ConnectError, match="no response after 3 attempts"):
            post_capture(http, capture, "t", max_attempts=3, sleep=lambda s: None)


def test_multipart_body_carries_every_part_once():
    capture = make_capture(np.random.default_rng(10), with_masks=True, foods=["cucumber"])
    body, ctype = multipart_body(capture)
    assert ctype.startswith("multipart/form-data; boundary=")
    for name in ("metadata", "rgb", "depth", "confidence", "masks"):
        assert body.count(f'name="{name}"'.encode()) == 1
    assert multipart_body(capture) == (body, ctype)
