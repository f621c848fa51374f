"""Issue 18, each defect found from outside, on SQLite and PostgreSQL: captures stuck or
processed twice, borrowed identities, tokens that never end, 500s and garbage on bad input,
inconsistent limits, accepted nonsense. Each test fails on the code before the issue.
"""

from __future__ import annotations

import csv
import io
import json
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from datetime import UTC, datetime, timedelta

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import event, func, select, update

from core.errors import Conflict, InvalidInput
from server.app import create_app
from server.auth import Principal, create_token
from server.db.models import ApiToken, Capture, Result
from server.ingest import CaptureUpload, ingest_capture, json_depth, submit_capture
from server.processing import Processor
from server.settings import Settings
from tests.server.test_captures import _png_header_only, assert_error, capture_for, n_captures, post
from tests.server.test_storage import waits_for_disk


@pytest.fixture
def device(api, ids):
    return api.token("device", study=ids["study"], device=ids["device"])


def _results(api, capture_pk: str) -> int:
    with api.app.state.session_factory() as s:
        return s.scalar(select(func.count()).select_from(Result).where(Result.capture_pk == capture_pk))


def _status(api, capture_pk: str) -> str:
    with api.app.state.session_factory() as s:
        return s.scalar(select(Capture.status).where(Capture.id == capture_pk))


def _store_queued(api, ids, seed: int) -> str:
    """A capture stored and left queued, as a server killed between its commit and its run
    leaves it."""
    cap = capture_for(ids, seed=seed)
    principal = Principal(token_id="t", role="device", study_id=ids["study"], device_id=ids["device"])
    with api.app.state.session_factory() as s:
        return ingest_capture(
            s,
            api.app.state.blobs,
            principal,
            json.dumps(cap.metadata),
            _parts(cap),
            None,
            api.app.state.settings.limits,
        ).capture_pk


def _parts(cap) -> dict[str, bytes]:
    return {name: value[1] for name, value in cap.files.items()}


def _die_mid_run(api, capture_pk: str, lease_left_s: float = -1.0) -> None:
    """The state a run leaves when its process is killed: processing, its lease unrenewed."""
    with api.app.state.session_factory() as s:
        s.execute(
            update(Capture)
            .where(Capture.id == capture_pk)
            .values(
                status="processing",
                claimed_by="killed-host:4242/run",
                lease_until=datetime.now(UTC) + timedelta(seconds=lease_left_s),
            )
        )
        s.commit()


def _worker(api) -> Processor:
    """Another worker process's Processor on the same database and blobs."""
    state = api.app.state
    return Processor(state.session_factory, state.blobs, state.processor.pipeline, state.settings.limits, max_runs=2)


# ---------------------------------------------------------------------------- 2. stuck captures


def test_a_retry_of_a_capture_whose_run_died_gets_its_result(api, ids, device):
    cap = capture_for(ids, seed=300)
    first = post(api, cap, device)
    cid = first.json()["id"]
    _die_mid_run(api, cid)  # the server was killed mid-run: its answer never reached the phone
    with api.app.state.session_factory() as s:  # as the kill left it: no answer recorded
        s.execute(update(Capture).where(Capture.id == cid).values(first_response_json=None))
        s.commit()
    retry = post(api, cap, device)
    assert retry.status_code == 201, retry.text
    assert retry.json()["status"] == "done" and retry.json()["result"] is not None
    # A run that died while its lease was live is not taken from it: the retry gets the state.
    cap2 = capture_for(ids, seed=301)
    cid2 = post(api, cap2, device).json()["id"]
    _die_mid_run(api, cid2, lease_left_s=60)
    with api.app.state.session_factory() as s:
        s.execute(update(Capture).where(Capture.id == cid2).values(first_response_json=None))
        s.commit()
    assert post(api, cap2, device).status_code == 202


def test_a_capture_stored_but_never_run_is_run_by_its_retry(api, ids, device):
    cap = capture_for(ids, seed=302)
    with api.app.state.session_factory() as s:
        principal = Principal(token_id="t", role="device", study_id=ids["study"], device_id=ids["device"])
        cid = ingest_capture(
            s,
            api.app.state.blobs,
            principal,
            json.dumps(cap.metadata),
            _parts(cap),
            None,
            api.app.state.settings.limits,
        ).capture_pk
    r = post(api, cap, device)
    assert r.status_code == 201 and r.json()["id"] == cid and r.json()["status"] == "done"
    assert _results(api, cid) == 1


def test_reclaim_requeues_only_ended_leases_and_start_up_runs_them(tmp_path, api, ids):
    settings = Settings(data_dir=tmp_path, model_path=tmp_path / "none.onnx", lease_s=0.5)
    app = create_app(settings)
    with TestClient(app):
        with app.state.session_factory() as s:
            token = create_token(s, "device", study_id=ids["study"], device_id=ids["device"])
        headers = {"Authorization": f"Bearer {token}"}
        cap = capture_for(ids, seed=303)
        cid = app.state.client_cid = None
        with TestClient(app) as client:
            cid = client.post("/v1/captures", files=cap.multipart(), headers=headers).json()["id"]
    # Killed mid-run: a lease that has ended by the next start.
    with app.state.session_factory() as s:
        s.execute(
            update(Capture)
            .where(Capture.id == cid)
            .values(status="processing", claimed_by="dead:1/x", lease_until=datetime.now(UTC) - timedelta(seconds=1))
        )
        s.commit()
    app2 = create_app(settings)
    with TestClient(app2) as client:
        deadline = datetime.now(UTC) + timedelta(seconds=30)
        while datetime.now(UTC) < deadline:
            body = client.get(f"/v1/captures/{cid}", headers=headers).json()
            if body["status"] == "done" and body["result"]["result_version"] == 2:
                break
            threading.Event().wait(0.2)
        assert body["status"] == "done" and body["result"]["result_version"] == 2
        assert app2.state.processor.reclaim() == 0  # nothing else to reclaim


# --------------------------------------------------------------------- 3. processed twice


def test_done_captures_are_never_claimed_again(api, ids, device):
    cid = post(api, capture_for(ids, seed=310), device).json()["id"]
    assert api.app.state.processor.process(cid) == "done"
    assert _worker(api).process_queued() >= 0
    assert _results(api, cid) == 1
    # Only an explicit reprocess runs a done capture again.
    assert api.app.state.processor.process(cid, again=True) == "done"
    assert _results(api, cid) == 2


def test_two_workers_process_each_capture_once(api, ids):
    pks = [_store_queued(api, ids, seed=320 + k) for k in range(6)]
    workers = [_worker(api), _worker(api)]
    threads = [threading.Thread(target=w.process_queued) for w in workers]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    with api.app.state.session_factory() as s:
        statuses = s.scalars(select(Capture.status).where(Capture.id.in_(pks))).all()
    assert statuses == ["done"] * len(pks)
    assert [_results(api, pk) for pk in pks] == [1] * len(pks)


def test_a_killed_workers_capture_is_taken_by_another_and_stored_once(api, ids):
    pk = _store_queued(api, ids, seed=330)
    slow = _worker(api)
    run = slow._claim(pk)  # the first worker claims it, then stops (killed, or paused)
    with pytest.raises(Conflict):  # while its lease lasts, nobody else runs it
        _worker(api).process(pk)
    _die_mid_run(api, pk)  # its lease ended unrenewed
    with api.app.state.session_factory() as s:
        s.execute(update(Capture).where(Capture.id == pk).values(claimed_by=run))
        s.commit()
    # (the database is shared with other tests, which may leave queued captures of their own)
    assert _worker(api).process_queued() >= 1
    with api.app.state.session_factory() as s:
        assert s.get(Capture, pk).status == "done"
    # The first worker wakes up and finishes: it lost its lease, so its result is dropped.
    assert slow._run(pk, run, None, None) == "done"
    assert _results(api, pk) == 1


# ---------------------------------------------------------------------- durable before answered


DML = {"INSERT", "UPDATE", "DELETE"}


def _submit_here(api, ids, cap):
    """POST /v1/captures's work in this thread, inline as the embedded default runs it; returns
    the answer and, for each commit of this thread in order, (whether it waited for the disk,
    whether it wrote a row: a commit that writes nothing puts nothing on disk)."""
    state = api.app.state
    principal = Principal(token_id="t", role="device", study_id=ids["study"], device_id=ids["device"])
    upload = CaptureUpload(json.dumps(cap.metadata), _parts(cap))
    commits, wrote, me = [], [False], threading.get_ident()

    def on_execute(conn, cursor, statement, parameters, context, executemany):
        if threading.get_ident() == me and cursor.rowcount > 0 and statement.split(None, 1)[0].upper() in DML:
            wrote[0] = True

    def on_commit(conn):
        if threading.get_ident() == me:  # not the maintenance loop's commits
            commits.append((waits_for_disk(conn), wrote[0]))
            wrote[0] = False

    event.listen(state.engine, "after_cursor_execute", on_execute)
    event.listen(state.engine, "commit", on_commit)
    try:
        answer = submit_capture(
            state.session_factory, state.blobs, state.processor, principal, upload, state.settings.limits, True
        )
    finally:
        event.remove(state.engine, "commit", on_commit)
        event.remove(state.engine, "after_cursor_execute", on_execute)
    return answer, [c for c in commits if c[1]]


def test_an_inline_capture_is_answered_after_a_commit_that_waits_for_the_disk(api, ids):
    answer, writes = _submit_here(api, ids, capture_for(ids, seed=340))
    assert answer.status == 201 and answer.body["status"] == "done"
    # The capture with its claim, not waiting; then its result with the answer, waiting for
    # both (a commit that waits makes every earlier one durable).
    assert [waited for waited, _ in writes] == [False, True]
    with api.app.state.session_factory() as s:
        assert s.get(Capture, answer.capture_pk).first_response_json == answer.body


def test_the_answer_is_what_its_commit_stored(api, ids):
    # The commit of the result with its answer fails: the run then stores a failure, and the
    # answer is that, not the result that never committed.
    factory, me, commits = api.app.state.session_factory, threading.get_ident(), []

    def fail_the_second(session):
        if threading.get_ident() == me:
            commits.append(session)
            if len(commits) == 2:  # the first is the ingest's
                raise OSError("No space left on device")

    event.listen(factory, "before_commit", fail_the_second)
    try:
        answer, _ = _submit_here(api, ids, capture_for(ids, seed=342))
    finally:
        event.remove(factory, "before_commit", fail_the_second)
    assert answer.status == 201 and answer.body["status"] == "failed", answer.body
    with factory() as s:
        stored = s.get(Capture, answer.capture_pk)
        assert stored.status == "failed" and stored.first_response_json == answer.body


def test_identical_inline_posts_at_once_store_one_capture_and_one_result(api, ids):
    # The posts that lose the race on (device_id, capture_id) are answered as retries of the
    # one capture, and it is run once.
    state = api.app.state
    processor = Processor(
        state.session_factory, state.blobs, state.processor.pipeline, state.settings.limits, max_runs=4
    )
    cap = capture_for(ids, seed=343)
    principal = Principal(token_id="t", role="device", study_id=ids["study"], device_id=ids["device"])
    barrier = threading.Barrier(4)

    def post_inline(_):
        barrier.wait()
        upload = CaptureUpload(json.dumps(cap.metadata), _parts(cap))
        return submit_capture(
            state.session_factory, state.blobs, processor, principal, upload, state.settings.limits, True
        )

    with ThreadPoolExecutor(4) as pool:
        answers = list(pool.map(post_inline, range(4)))
    assert len({a.capture_pk for a in answers}) == 1 and all(a.status in (201, 202) for a in answers)
    assert sum(not a.replayed for a in answers) == 1
    with state.session_factory() as s:
        results = s.scalars(select(Result).where(Result.capture_pk == answers[0].capture_pk)).all()
    assert [r.status for r in results] == ["done"]


def test_a_capture_whose_commit_fails_stores_nothing_and_says_so(api, ids):
    # The ingest's commit fails: the error is the answer, and no row is stored and nothing run (the
    # blobs written before it are orphans, left to the sweep).
    factory, me, commits = api.app.state.session_factory, threading.get_ident(), []

    def fail_the_ingest(session):
        if threading.get_ident() == me:
            commits.append(session)
            if len(commits) == 1:
                raise OSError("No space left on device")

    event.listen(factory, "before_commit", fail_the_ingest)
    try:
        with pytest.raises(OSError, match="No space"):
            _submit_here(api, ids, capture_for(ids, seed=344))
    finally:
        event.remove(factory, "before_commit", fail_the_ingest)
    assert n_captures(api, ids["device"]) == 0  # and so no result, which needs its capture


def test_a_202_to_a_retry_waits_for_the_disk_first(api, ids):
    cap = capture_for(ids, seed=341)
    pk = _store_queued(api, ids, seed=341)
    _die_mid_run(api, pk, lease_left_s=60)  # a live run holds it (e.g. the first post, still running)
    answer, writes = _submit_here(api, ids, cap)
    assert answer.status == 202 and answer.replayed and answer.body["status"] == "processing"
    assert writes and writes[-1] == (True, True)


# ---------------------------------------------------------------------------- 4. identities


def test_a_device_token_needs_a_study(api, ids):
    with api.app.state.session_factory() as s, pytest.raises(InvalidInput, match="--study"):
        create_token(s, "device", device_id=ids["device"])
    # A token made before study-bound tokens (study NULL) is refused.
    token = create_token_row = None
    with api.app.state.session_factory() as s:
        token = create_token(s, "device", study_id="tmp", device_id=ids["device"])
        create_token_row = s.scalars(select(ApiToken).order_by(ApiToken.created_at.desc())).first()
        create_token_row.study_id = None
        s.commit()
    assert_error(post(api, capture_for(ids, seed=340), {"Authorization": f"Bearer {token}"}), 401, "unauthorized")


def test_a_device_id_in_two_studies_is_two_identities(api, ids):
    a = api.token("device", study=ids["study"], device=ids["device"])
    other = {**ids, "study": ids["study"] + "-b"}
    b = api.token("device", study=other["study"], device=ids["device"])
    cap_a = capture_for(ids, seed=341)
    cid_a = post(api, cap_a, a).json()["id"]
    # The same capture_id from the same device id in the other study is another capture, not
    # a replay of the first.
    cap_b = capture_for(other, seed=341)
    r = post(api, cap_b, b)
    assert r.status_code == 201 and r.json()["id"] != cid_a and "Idempotent-Replayed" not in r.headers
    cid_b = r.json()["id"]
    assert_error(api.client.get(f"/v1/captures/{cid_a}", headers=b), 403, "forbidden")
    assert_error(api.client.get(f"/v1/captures/{cid_b}", headers=a), 403, "forbidden")
    rows_a = api.client.get("/v1/results", headers=a).json()["items"]
    assert {row["capture"] for row in rows_a} == {cid_a}
    assert_error(api.client.get(f"/v1/results?study_id={other['study']}", headers=a), 403, "forbidden")


def test_a_capture_goes_to_its_tokens_study_and_no_other(api, ids, device):
    cap = capture_for(ids, seed=342)
    cap.metadata["study_id"] = ids["study"] + "-elsewhere"
    r = post(api, cap, device)
    assert_error(r, 403, "forbidden")
    assert "enrolled in study" in r.json()["error"]["message"]
    # Without study_id it joins the token's study, so its researchers see it.
    cap = capture_for(ids, seed=343)
    cap.metadata.pop("study_id")
    cid = post(api, cap, device).json()["id"]
    researcher = api.token("researcher", study=ids["study"])
    assert api.client.get(f"/v1/captures/{cid}", headers=researcher).json()["study_id"] == ids["study"]
    # An admin must name the study.
    cap = capture_for(ids, seed=344)
    cap.metadata.pop("study_id")
    assert_error(post(api, cap, api.token("admin")), 422, "missing_study")


# ------------------------------------------------------------------------ 5. token lifecycle


def test_expired_and_revoked_tokens_are_refused_at_once(api, ids, device):
    cid = post(api, capture_for(ids, seed=350), device).json()["id"]
    admin = api.token("admin")
    with api.app.state.session_factory() as s:
        soon = create_token(s, "researcher", study_id=ids["study"], expires_at=datetime.now(UTC) + timedelta(hours=1))
    headers = {"Authorization": f"Bearer {soon}"}
    assert api.client.get(f"/v1/captures/{cid}", headers=headers).status_code == 200
    with api.app.state.session_factory() as s:  # an hour later
        s.execute(
            update(ApiToken)
            .values(expires_at=datetime.now(UTC) - timedelta(seconds=1))
            .where(ApiToken.study_id == ids["study"], ApiToken.role == "researcher")
        )
        s.commit()
    r = api.client.get(f"/v1/captures/{cid}", headers=headers)
    assert_error(r, 401, "unauthorized")
    assert "expired" in r.json()["error"]["message"]
    # Created, listed and revoked through the admin routes.
    made = api.client.post(
        "/v1/tokens", json={"role": "researcher", "study_id": ids["study"], "expires_in_s": 600}, headers=admin
    )
    assert made.status_code == 201 and made.json()["state"] == "active" and made.json()["expires_at"]
    new = {"Authorization": f"Bearer {made.json()['token']}"}
    assert api.client.get(f"/v1/captures/{cid}", headers=new).status_code == 200
    listed = api.client.get("/v1/tokens", headers=admin).json()
    assert made.json()["id"] in {t["id"] for t in listed} and all("token" not in t for t in listed)
    revoked = api.client.post(f"/v1/tokens/{made.json()['id']}/revoke", headers=admin)
    assert revoked.status_code == 200 and revoked.json()["state"] == "revoked"
    assert_error(api.client.get(f"/v1/captures/{cid}", headers=new), 401, "unauthorized")
    assert made.json()["id"] not in {t["id"] for t in api.client.get("/v1/tokens", headers=admin).json()}
    assert_error(api.client.get("/v1/tokens", headers=device), 403, "forbidden")
    assert_error(api.client.post("/v1/tokens/nope/revoke", headers=admin), 404, "not_found")
    assert_error(api.client.post("/v1/tokens", json={"role": "device", "device_id": "x"}, headers=admin), 422)


def test_repeated_failed_authentication_is_slowed(tmp_path):
    settings = Settings(data_dir=tmp_path, model_path=tmp_path / "none.onnx")  # the default throttle
    app = create_app(settings)
    with TestClient(app) as client:
        with app.state.session_factory() as s:
            good = {"Authorization": f"Bearer {create_token(s, 'admin')}"}
        codes = [
            client.get("/v1/results", headers={"Authorization": f"Bearer fv_guess{k}"}).status_code
            for k in range(settings.auth_max_failures)
        ]
        assert codes == [401] * settings.auth_max_failures
        r = client.get("/v1/results", headers={"Authorization": "Bearer fv_guess-more"})
        assert_error(r, 429, "too_many_requests")
        assert 1 <= int(r.headers["Retry-After"]) <= settings.auth_window_s
        # A valid token still gets through: clients behind one address (a proxy, NAT) cannot
        # lock each other out by sending wrong tokens.
        assert client.get("/v1/results", headers=good).status_code == 200
        assert_error(client.get("/v1/results", headers={"Authorization": "Bearer fv_x"}), 429, "too_many_requests")


# ------------------------------------------------------------------------- 6. 500s on bad input


@pytest.mark.parametrize("levels", [5_000, 100_000])
def test_deeply_nested_metadata_is_422(api, ids, device, levels):
    cap = capture_for(ids, seed=360)
    text = json.dumps(cap.metadata)[:-1] + ', "x": ' + "[" * levels + "]" * levels + "}"
    files = {**cap.files, "metadata": (None, text, "application/json")}
    r = api.client.post("/v1/captures", files=files, headers=device)
    assert_error(r, 422, "invalid_metadata")
    assert "nests" in r.json()["error"]["message"]


def test_metadata_depth_is_counted_in_linear_time_on_crafted_strings():
    """An unclosed string of escaped quotes made a backtracking pattern take minutes."""
    crafted = b'{"x": "' + b'\\"' * 500_000
    t0 = time.perf_counter()
    assert json_depth(crafted) == 1
    assert time.perf_counter() - t0 < 2.0
    assert json_depth(b'{"a": [1, {"b": "x[{"}], "c": "q\\"[[["}') == 3
    assert json_depth(b'{"s": "\\\\", "t": [[1]]}') == 3


@pytest.mark.parametrize("field", ["participant_id", "capture_id", "meal_id", "device_id"])
def test_control_characters_in_ids_are_422(api, ids, device, field):
    cap = capture_for(ids, seed=361)
    cap.metadata[field] = cap.metadata.get(field, "x") + "\x00"
    r = post(api, cap, device)
    assert_error(r, 422, "invalid_metadata")
    assert "U+0000" in r.json()["error"]["message"]
    assert n_captures(api, ids["device"]) == 0
    assert_error(api.client.get("/v1/results?participant_id=a%00b", headers=device), 422, "invalid_input")
    assert_error(api.client.get("/v1/captures/a%00b", headers=device), 422, "invalid_input")


# ------------------------------------------------------------------------ 7. consistent limits


@pytest.mark.parametrize("as_file", [False, True])
def test_metadata_limits_are_the_same_however_it_is_sent(api, ids, device, as_file):
    cap = capture_for(ids, seed=370)
    big = json.dumps({**cap.metadata, "padding": "x" * (1024 * 1024)})
    value = ("metadata.json", big.encode(), "application/json") if as_file else (None, big, "application/json")
    assert_error(
        api.client.post("/v1/captures", files={**cap.files, "metadata": value}, headers=device),
        413,
        "metadata_too_large",
    )
    raw = json.dumps(cap.metadata).encode().replace(b'"p-', b'"\xff\xfe-')
    value = ("metadata.json", raw, "application/json") if as_file else (None, raw, "application/json")
    r = api.client.post("/v1/captures", files={**cap.files, "metadata": value}, headers=device)
    assert_error(r, 422, "invalid_metadata")
    assert "UTF-8" in r.json()["error"]["message"]
    assert n_captures(api, ids["device"]) == 0


# ------------------------------------------------------------------------ 8. accepted nonsense


def _nonsense():
    def set_(path, value):
        def apply(cap):
            node = cap.metadata
            for key in path[:-1]:
                node = node[key]
            node[path[-1]] = value

        return apply

    return {
        "captured in 9999": (set_(["captured_at"], "9999-12-31T00:00:00Z"), "in the future"),
        "captured tomorrow": (
            set_(["captured_at"], (datetime.now(UTC) + timedelta(days=1)).isoformat()),
            "in the future",
        ),
        "no gravity": (set_(["gravity"], [0.0, 0.0, 0.0]), "9.81"),
        "gravity in g": (set_(["gravity"], [0.0, 0.0, 1.0]), "9.81"),
        "a 0.001 mm plate": (set_(["reference", "diameter_mm"], 0.001), "diameter_mm"),
        "a 1x1 image": (lambda c: (set_(["rgb", "width"], 1)(c), set_(["rgb", "height"], 1)(c)), "rgb.width"),
        "fx of 1e308": (set_(["rgb", "intrinsics", "fx"], 1e308), "field of view"),
        "cx of -1e9": (set_(["rgb", "intrinsics", "cx"], -1e9), "principal point"),
        "depth fy of 1e-3": (set_(["depth", "intrinsics", "fy"], 1e-3), "near square"),
    }


@pytest.mark.parametrize("case", list(_nonsense()))
def test_implausible_metadata_is_422_with_what_is_plausible(api, ids, device, case):
    mutate, words = _nonsense()[case]
    cap = capture_for(ids, seed=380)
    mutate(cap)
    r = post(api, cap, device)
    assert_error(r, 422, "invalid_metadata")
    assert words in r.json()["error"]["message"]
    assert n_captures(api, ids["device"]) == 0


def test_a_huge_image_is_413_from_its_header_before_decoding(api, ids, device):
    cap = capture_for(ids, seed=381)
    cap.files["rgb"] = ("rgb.png", _png_header_only(7000, 7000), "image/png")
    r = post(api, cap, device)
    assert_error(r, 413, "too_many_pixels")
    assert "7000x7000" in r.json()["error"]["message"]
    cap.metadata["rgb"].update(
        width=7000, height=7000, intrinsics={"fx": 6300.0, "fy": 6300.0, "cx": 3500.0, "cy": 3500.0}
    )
    cap.metadata["items"] = [{"label": "brownie"}]
    assert_error(post(api, cap, device), 413, "too_many_pixels")


@pytest.mark.parametrize(
    "label, guarded",
    [
        ('=HYPERLINK("x")', True),
        (" =1+1", True),
        ("\n=1+1", True),
        ("\u00a0=1+1", True),
        ("\uff1d1+1", True),
        (";=1+1", True),
        ("|calc", True),
        ("@SUM(A1)", True),
        ("-17", False),
        ("+3.5", False),
        ("rice", False),
        ("-1+cmd", True),
    ],
)
def test_csv_guard_follows_owasp_without_corrupting_numbers(api, ids, label, guarded):
    from server.results import csv_cell

    assert csv_cell(label) == ("'" + label if guarded else label)


def test_csv_export_keeps_numeric_ids(api, ids):
    device = api.token("device", study=ids["study"], device=ids["device"])
    cap = capture_for(ids, seed=390, label=" =cmd")
    cap.metadata["participant_id"] = "-17"
    assert post(api, cap, device).status_code == 201
    text = api.client.get("/v1/results.csv", headers=api.token("researcher", study=ids["study"])).text
    row = next(csv.DictReader(io.StringIO(text)))
    assert row["participant_id"] == "-17" and row["label"] == "' =cmd"


def test_a_run_longer_than_its_lease_keeps_it_by_renewing(api, ids):
    import time

    pk = _store_queued(api, ids, seed=331)
    state = api.app.state
    real = state.processor.pipeline

    def slow(inputs):
        time.sleep(2.0)  # more than three leases
        return real(inputs)

    holder = Processor(state.session_factory, state.blobs, slow, state.settings.limits, lease_s=0.6)
    run = threading.Thread(target=holder.process, args=(pk,))
    run.start()
    while _status(api, pk) != "processing":  # the holder has claimed it
        time.sleep(0.01)
    taken = []
    while run.is_alive():  # another worker tries to claim it all along
        taken.append(_worker(api)._claim(pk, strict=False))
        time.sleep(0.1)
    run.join()
    assert len(taken) > 5 and not any(taken) and _results(api, pk) == 1


# --------------------------------------------------------------------- 1. bounded concurrency


def test_runs_at_once_are_bounded_by_memory_and_the_semaphore(api, ids):
    import os
    import time

    from server.capacity import memory_limit_bytes, runs_that_fit

    assert runs_that_fit(memory_limit_bytes() * 10) == 1  # a run bigger than the machine: one at a time
    assert runs_that_fit(1) == (os.cpu_count() or 1)  # never more runs than cores
    assert Settings(max_runs=3).pipeline_runs() == 3
    pks = [_store_queued(api, ids, seed=395 + k) for k in range(4)]
    state = api.app.state
    real, running, most = state.processor.pipeline, [0], [0]
    lock = threading.Lock()

    def counting(inputs):
        with lock:
            running[0] += 1
            most[0] = max(most[0], running[0])
        try:
            time.sleep(1.0)  # long enough that every waiting run would overlap without the bound
            return real(inputs)
        finally:
            with lock:
                running[0] -= 1

    processor = Processor(state.session_factory, state.blobs, counting, state.settings.limits, max_runs=2)
    threads = [threading.Thread(target=processor.process, args=(pk,)) for pk in pks]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert most[0] == 2 and [_status(api, pk) for pk in pks] == ["done"] * 4
