"""POST/GET /v1/captures, reprocess, depth.png, overlay.png: success and every failure path,
on SQLite and PostgreSQL (the `api` fixture is parametrised over both)."""

from __future__ import annotations

import functools
import io
import json
import struct
import threading
import zlib
from datetime import UTC

import cv2
import numpy as np
import pytest
from PIL import Image
from sqlalchemy import func, select

from core.errors import DegenerateGeometry
from server.auth import Principal
from server.db.models import Capture, CaptureBlob, ResultArtefact
from server.ingest import ingest_capture
from server.pipeline.decode import Limits
from tests.server.synthetic import BOX_VOLUME_ML, DEPTH, make_box_capture


def post(api, capture, headers, **kw):
    return api.client.post("/v1/captures", files=capture.multipart(), headers=headers, **kw)


def n_captures(api, device_id: str) -> int:
    with api.app.state.session_factory() as s:
        return s.scalar(select(func.count()).select_from(Capture).where(Capture.device_id == device_id))


def assert_error(response, status: int, code: str | None = None):
    assert response.status_code == status, response.text
    body = response.json()
    assert set(body) == {"error"} and set(body["error"]) == {"code", "message"}, body
    assert len(body["error"]["message"]) > 10  # a sentence that says what to fix, not a bare code
    if code is not None:
        assert body["error"]["code"] == code, body


@pytest.fixture
def device(api, ids):
    return api.token("device", study=ids["study"], device=ids["device"])


def capture_for(ids, seed=0, **kw):
    return make_box_capture(
        seed, device_id=ids["device"], study_id=ids["study"], participant_id=ids["participant"], **kw
    )


def test_post_measures_the_box_end_to_end(api, ids, device):
    r = post(api, capture_for(ids), device)
    assert r.status_code == 201, r.text
    body = r.json()
    assert body["status"] == "done" and body["error"] is None
    (item,) = body["result"]["items"]
    assert item["mask_index"] == 1 and item["label"] == "brownie"
    # The synthetic box is exact; the volume stage sees it through 160x90 depth with 1 mm
    # quantisation and an edge band of mixed pixels, which can cost a few percent: 10 % bounds
    # that without hiding a wrong unit or a missing item (those are off by 10x or 100 %).
    assert item["volume_ml"] == pytest.approx(BOX_VOLUME_ML, rel=0.10)
    assert body["result"]["result_version"] == 1
    assert body["result"]["pipeline_version"]
    stages = {"decode", "segment", "depth", "support", "items", "nutrition", "artefacts", "store"}
    assert set(body["result"]["timings_ms"]) >= stages
    assert "bowl" not in body["result"]  # present for bowl captures only
    got = api.client.get(f"/v1/captures/{body['id']}", headers=device)
    assert got.status_code == 200 and got.json() == body


@pytest.mark.parametrize("encoding", ["raw_u16le_mm", "raw_depth16", "raw_f32le_m"])
def test_every_depth_encoding_is_accepted(api, ids, device, encoding):
    r = post(api, capture_for(ids, seed=3, encoding=encoding), device)
    assert r.status_code == 201, r.text
    # Same scene, same tolerance reasoning as the png16_mm test above.
    assert r.json()["result"]["items"][0]["volume_ml"] == pytest.approx(BOX_VOLUME_ML, rel=0.10)


def test_retry_after_lost_response_returns_the_stored_capture(api, ids, device):
    cap = capture_for(ids, seed=1)
    first = post(api, cap, device)  # pretend this response never reached the phone
    again = post(api, cap, device)
    assert first.status_code == again.status_code == 201
    assert again.json()["id"] == first.json()["id"]
    assert again.headers.get("Idempotent-Replayed") == "true"
    assert n_captures(api, ids["device"]) == 1


def test_retry_after_a_reprocess_returns_the_first_response_byte_for_byte(api, ids, device):
    cap = capture_for(ids, seed=11)
    first = post(api, cap, device)
    cid = first.json()["id"]
    admin = api.token("admin")
    assert api.client.post(f"/v1/captures/{cid}/reprocess", headers=admin).json()["result"]["result_version"] == 2
    again = post(api, cap, device)  # the phone never saw the first answer and retries
    assert again.status_code == first.status_code == 201
    assert again.content == first.content  # API.md: "returns the first response again"
    assert again.json()["result"]["result_version"] == 1
    assert again.headers.get("Idempotent-Replayed") == "true"
    assert api.client.get(f"/v1/captures/{cid}", headers=device).json()["result"]["result_version"] == 2


def test_same_key_different_body_is_a_conflict(api, ids, device):
    cap = capture_for(ids, seed=2)
    assert post(api, cap, device).status_code == 201
    cap.metadata["participant_id"] = "someone-else"
    assert_error(post(api, cap, device), 422, "idempotency_conflict")
    assert n_captures(api, ids["device"]) == 1


def test_idempotency_key_header_dedupes_without_capture_id(api, ids, device):
    cap = capture_for(ids, seed=4)
    del cap.metadata["capture_id"]
    key = {**device, "Idempotency-Key": f"key-{ids['device']}"}
    a, b = post(api, cap, key), post(api, cap, key)
    assert a.json()["id"] == b.json()["id"] and a.json()["capture_id"] == key["Idempotency-Key"]
    assert n_captures(api, ids["device"]) == 1
    other = capture_for(ids, seed=5)
    assert_error(post(api, other, {**device, "Idempotency-Key": "not-the-capture-id"}), 422, "idempotency_key_mismatch")


def test_concurrent_identical_posts_store_one_capture(api, ids):
    """Eight threads post the same capture at once, each through its own session; the
    unique (device_id, capture_id) constraint must leave exactly one row."""
    cap = capture_for(ids, seed=6)
    parts = {k: v[1] for k, v in cap.files.items()}
    principal = Principal(token_id="t", role="device", study_id=ids["study"], device_id=ids["device"])
    barrier, outcomes, errors = threading.Barrier(8), [], []

    def worker():
        with api.app.state.session_factory() as session:
            barrier.wait()
            try:
                outcomes.append(
                    ingest_capture(
                        session, api.app.state.blobs, principal, json.dumps(cap.metadata), parts, None, Limits()
                    )
                )
            except Exception as exc:  # collected and asserted below
                errors.append(exc)

    threads = [threading.Thread(target=worker) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    assert len({o.capture_pk for o in outcomes}) == 1
    assert sum(not o.replayed for o in outcomes) == 1
    assert n_captures(api, ids["device"]) == 1


def test_injected_failure_is_stored_and_reprocess_succeeds(api, ids, device):
    def broken(inputs):
        raise RuntimeError("injected fault in the volume stage")

    with api.pipeline(broken):
        r = post(api, capture_for(ids, seed=7), device)
    assert r.status_code == 201
    failed = r.json()
    assert failed["status"] == "failed" and failed["result"] is None
    assert failed["error"]["code"] == "internal_error" and "injected fault" in failed["error"]["message"]
    cid = failed["id"]
    assert api.client.get(f"/v1/captures/{cid}", headers=device).json()["status"] == "failed"
    # The depth stage's input is still served for a failed capture, exactly as uploaded.
    depth = cv2.imdecode(
        np.frombuffer(api.client.get(f"/v1/captures/{cid}/depth.png", headers=device).content, np.uint8),
        cv2.IMREAD_UNCHANGED,
    )
    assert depth.dtype == np.uint16 and depth.shape == (DEPTH.height, DEPTH.width)
    assert set(np.unique(depth)) == {370, 400}

    researcher = api.token("researcher", study=ids["study"])
    assert_error(api.client.post(f"/v1/captures/{cid}/reprocess", headers=device), 403, "forbidden")
    again = api.client.post(f"/v1/captures/{cid}/reprocess", headers=researcher)
    assert again.status_code == 200, again.text
    done = again.json()
    assert done["status"] == "done" and done["error"] is None and done["result"]["result_version"] == 2
    versions = api.client.get(f"/v1/captures/{cid}/results", headers=researcher).json()
    assert [(v["result_version"], v["status"]) for v in versions] == [(1, "failed"), (2, "done")]
    assert versions[0]["error"]["code"] == "internal_error"


def test_pipeline_error_keeps_its_code(api, ids, device):
    def degenerate(inputs):
        raise DegenerateGeometry("no support plane: the plate is not visible in the depth map")

    with api.pipeline(degenerate):
        r = post(api, capture_for(ids, seed=8), device)
    assert r.json()["status"] == "failed"
    assert r.json()["error"] == {
        "code": "degenerate_geometry",
        "message": "no support plane: the plate is not visible in the depth map",
    }


def test_reprocess_keeps_old_versions(api, ids, device):
    r = post(api, capture_for(ids, seed=9), device)
    cid = r.json()["id"]
    admin = api.token("admin")
    second = api.client.post(f"/v1/captures/{cid}/reprocess", headers=admin).json()
    assert second["result"]["result_version"] == 2
    versions = api.client.get(f"/v1/captures/{cid}/results", headers=admin).json()
    assert [v["result_version"] for v in versions] == [1, 2]
    assert versions[0]["result"]["items"][0]["item_id"] != versions[1]["result"]["items"][0]["item_id"]


def test_access_control_on_capture_routes(api, ids, device):
    cid = post(api, capture_for(ids, seed=10), device).json()["id"]
    other_device = api.token("device", study=ids["study"], device=ids["device"] + "-other")
    # The same device id enrolled in another study is another identity: it reads nothing here.
    borrowed = api.token("device", study=ids["study"] + "-other", device=ids["device"])
    other_study = api.token("researcher", study=ids["study"] + "-other")
    own_study = api.token("researcher", study=ids["study"])
    for path in ("", "/depth.png", "/overlay.png", "/results"):
        url = f"/v1/captures/{cid}{path}"
        assert_error(api.client.get(url), 401, "unauthorized")
        assert_error(api.client.get(url, headers={"Authorization": "Bearer fv_not-a-token"}), 401)
        assert_error(api.client.get(url, headers={"Authorization": "Basic abc"}), 401)
        assert_error(api.client.get(url, headers=other_device), 403, "forbidden")
        assert_error(api.client.get(url, headers=borrowed), 403, "forbidden")
        assert_error(api.client.get(url, headers=other_study), 403, "forbidden")
        assert api.client.get(url, headers=own_study).status_code == 200
        assert_error(api.client.get(f"/v1/captures/no-such-id{path}", headers=own_study), 404, "not_found")
    assert_error(api.client.post(f"/v1/captures/{cid}/reprocess", headers=other_study), 403)
    assert_error(api.client.post("/v1/captures/no-such-id/reprocess", headers=own_study), 404)


def test_posting_as_someone_else_is_forbidden(api, ids, device):
    cap = capture_for(ids, seed=11)
    cap.metadata["device_id"] = ids["device"] + "-spoofed"
    assert_error(post(api, cap, device), 403, "forbidden")
    assert_error(post(api, capture_for(ids, seed=12), api.token("researcher", study=ids["study"])), 403)
    assert_error(post(api, capture_for(ids, seed=13), {}), 401)
    assert n_captures(api, ids["device"]) == 0


def test_overlay_draws_the_item(api, ids, device):
    cap = capture_for(ids, seed=14)
    cid = post(api, cap, device).json()["id"]
    r = api.client.get(f"/v1/captures/{cid}/overlay.png", headers=device)
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    overlay = cv2.cvtColor(cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    assert overlay.shape == cap.rgb.shape
    inside = cap.masks.astype(bool)
    # Blending a colour at 45 % into the item shifts its pixels by tens of levels; the plate
    # far from the item (corners, away from captions) stays as it was.
    assert np.abs(overlay[inside].astype(int) - cap.rgb[inside].astype(int)).mean() > 10
    assert np.array_equal(overlay[-10:, -10:], cap.rgb[-10:, -10:])


def _overlay_artefacts(api, cid: str) -> list[str]:
    with api.app.state.session_factory() as s:
        return list(
            s.scalars(
                select(ResultArtefact.kind)
                .join(Capture, Capture.current_result_id == ResultArtefact.result_id)
                .where(Capture.id == cid, ResultArtefact.kind.in_(("overlay", "overlay_levels")))
            )
        )


def test_overlay_is_drawn_when_first_asked_for_then_kept(api, ids, device):
    cap = capture_for(ids, seed=18)
    cid = post(api, cap, device).json()["id"]
    assert _overlay_artefacts(api, cid) == []  # the run stores what it is drawn from, not the picture
    first = api.client.get(f"/v1/captures/{cid}/overlay.png", headers=device)
    assert first.status_code == 200
    assert _overlay_artefacts(api, cid) == ["overlay"]
    again = api.client.get(f"/v1/captures/{cid}/overlay.png", headers=device)
    assert again.content == first.content


def _picture(response) -> np.ndarray:
    assert response.status_code == 200 and response.headers["content-type"] == "image/png"
    return cv2.cvtColor(cv2.imdecode(np.frombuffer(response.content, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def test_overlay_of_a_failed_run_is_the_photo_and_an_older_version_keeps_its_own(api, ids, device):
    def broken(inputs):
        raise RuntimeError("injected fault")

    cap = capture_for(ids, seed=20)
    with api.pipeline(broken):
        cid = post(api, cap, device).json()["id"]
    assert np.array_equal(_picture(api.client.get(f"/v1/captures/{cid}/overlay.png", headers=device)), cap.rgb)
    admin = api.token("admin")
    assert api.client.post(f"/v1/captures/{cid}/reprocess", headers=admin).json()["status"] == "done"
    drawn = _picture(api.client.get(f"/v1/captures/{cid}/overlay.png", headers=device))
    assert not np.array_equal(drawn, cap.rgb)  # version 2 measured the item and draws it
    first = _picture(api.client.get(f"/v1/captures/{cid}/overlay.png?result_version=1", headers=device))
    assert np.array_equal(first, cap.rgb)  # version 1 failed: its overlay is still the photo
    assert_error(api.client.get(f"/v1/captures/{cid}/overlay.png?result_version=3", headers=device), 404)


def test_a_thumbnail_is_drawn_small_without_keeping_an_overlay(api, ids, device):
    from server.overlays import overlay_thumbnail

    cap = capture_for(ids, seed=22)
    cid = post(api, cap, device).json()["id"]
    state = api.app.state

    def thumb() -> np.ndarray:
        with state.session_factory() as s:
            capture = s.get(Capture, cid)
            return overlay_thumbnail(state.blobs, state.processor.artefact, capture, capture.current_result, 160)

    small = thumb().astype(int)
    assert _overlay_artefacts(api, cid) == []  # a list's first view draws no full-size overlay
    photo = cv2.resize(cap.rgb, small.shape[1::-1], interpolation=cv2.INTER_AREA).astype(int)
    inside = cv2.resize(cap.masks.astype(np.uint8), small.shape[1::-1], interpolation=cv2.INTER_NEAREST) > 0
    assert small.shape[1] == 160 and np.abs(small[inside] - photo[inside]).mean() > 10  # the item is tinted
    api.client.get(f"/v1/captures/{cid}/overlay.png", headers=device)
    assert _overlay_artefacts(api, cid) == ["overlay"]
    from_kept = thumb().astype(int)
    # The same picture either way, but for the captions the small one leaves out.
    assert from_kept.shape == small.shape and np.median(np.abs(from_kept - small)) <= 3


@pytest.mark.parametrize("ext", [".png", ".jpg"])
def test_a_thumbnail_of_a_finely_textured_photo_is_its_average_not_an_alias(tmp_path, ext):
    # vertical lines one pixel wide every four columns: shrunk to 1/8 bilinearly, every sample
    # falls between the lines and the picture is black; the thumbnail is the photo's average
    import types

    from server.blobs import LocalBlobStore
    from server.overlays import overlay_thumbnail

    h, w = 1200, 1600
    photo = np.zeros((h, w, 3), np.uint8)
    photo[:, ::4] = 255
    blobs = LocalBlobStore(tmp_path)
    sha = blobs.put(cv2.imencode(ext, photo, [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes())
    capture = types.SimpleNamespace(
        blobs=[types.SimpleNamespace(kind="rgb", sha256=sha)], metadata_json={"rgb": {"width": w, "height": h}}
    )
    small = overlay_thumbnail(blobs, lambda result, kind: None, capture, None, 160).astype(float)
    assert small.shape == (120, 160, 3)
    assert abs(small.mean() - 255 / 4) < 3 and small.std() < 3


def test_an_overlay_another_request_kept_first_is_not_an_error(api, ids, device):
    from server.overlays import _keep

    cid = post(api, capture_for(ids, seed=21), device).json()["id"]
    data = api.client.get(f"/v1/captures/{cid}/overlay.png", headers=device).content
    with api.app.state.session_factory() as s:
        result = s.get(Capture, cid).current_result
        _keep(s, api.app.state.blobs, result, data)  # the row exists: a unique-key conflict, not raised
        n = s.scalar(
            select(func.count()).where(ResultArtefact.result_id == result.id, ResultArtefact.kind == "overlay")
        )
    assert n == 1


def test_overlay_draws_a_bowls_stored_volume_levels(api, ids, device):
    from server.overlays import levels_json

    cap = capture_for(ids, seed=19)
    cid = post(api, cap, device).json()["id"]
    h, w = cap.rgb.shape[:2]
    row = h - 12  # a level line across the bottom of the photo, clear of the item
    line = np.array([[x, row] for x in range(20, w - 60, 4)], dtype=np.float64)
    data = levels_json(((150.0, line),))
    with api.app.state.session_factory() as s:
        result_id = s.get(Capture, cid).current_result_id
        sha = api.app.state.blobs.put(data)
        s.add(
            ResultArtefact(
                result_id=result_id,
                kind="overlay_levels",
                sha256=sha,
                size_bytes=len(data),
                content_type="application/json",
            )
        )
        s.commit()
    r = api.client.get(f"/v1/captures/{cid}/overlay.png", headers=device)
    overlay = cv2.cvtColor(cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    drawn = overlay[row, 30 : w - 80].astype(int)
    assert (drawn.min(axis=1) > 200).mean() > 0.9  # the level is a white line
    assert not np.array_equal(overlay[row, 30 : w - 80], cap.rgb[row, 30 : w - 80])


def test_depth_png_is_the_depth_used(api, ids, device):
    cid = post(api, capture_for(ids, seed=15), device).json()["id"]
    r = api.client.get(f"/v1/captures/{cid}/depth.png", headers=device)
    depth = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_UNCHANGED)
    assert depth.dtype == np.uint16 and depth.shape == (DEPTH.height, DEPTH.width)
    # Conditioning may smooth or drop edge pixels but must keep the plane at 400 mm.
    assert np.median(depth[depth > 0]) == pytest.approx(400, abs=1)


def _jpeg_with_gps(rgb: np.ndarray) -> bytes:
    exif = Image.Exif()
    exif[0x010F] = "PhoneMaker"  # Make
    gps = exif.get_ifd(0x8825)
    gps[1], gps[2], gps[3], gps[4] = "N", (51.0, 30.0, 0.0), "W", (0.0, 7.0, 0.0)
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="JPEG", exif=exif, quality=95)
    return buf.getvalue()


def test_stored_jpeg_has_no_exif_or_gps(api, ids, device):
    cap = capture_for(ids, seed=16)
    jpeg = _jpeg_with_gps(cap.rgb)
    assert Image.open(io.BytesIO(jpeg)).getexif().get_ifd(0x8825)  # the upload does carry GPS
    cap.files["rgb"] = ("rgb.jpg", jpeg, "image/jpeg")
    cid = post(api, cap, device).json()["id"]
    with api.app.state.session_factory() as s:
        sha = s.scalar(select(CaptureBlob.sha256).where(CaptureBlob.capture_pk == cid, CaptureBlob.kind == "rgb"))
    stored = api.app.state.blobs.get(sha)
    assert b"Exif" not in stored and b"PhoneMaker" not in stored
    assert len(Image.open(io.BytesIO(stored)).getexif()) == 0
    # Lossless stripping: the decoded pixels are identical.
    assert np.array_equal(np.asarray(Image.open(io.BytesIO(stored))), np.asarray(Image.open(io.BytesIO(jpeg))))


def test_corrupt_blob_is_detected_on_read(api, ids, device):
    cap = capture_for(ids, seed=17)
    cid = post(api, cap, device).json()["id"]
    first = api.client.get(f"/v1/captures/{cid}/overlay.png", headers=device)  # drawn, then kept
    assert first.status_code == 200
    with api.app.state.session_factory() as s:
        rgb = s.scalar(select(CaptureBlob.sha256).where(CaptureBlob.capture_pk == cid, CaptureBlob.kind == "rgb"))
        overlay = s.scalar(
            select(ResultArtefact.sha256)
            .join(Capture, Capture.current_result_id == ResultArtefact.result_id)
            .where(Capture.id == cid, ResultArtefact.kind == "overlay")
        )
    for sha, route in ((overlay, "overlay.png"), (rgb, "reprocess")):
        path = api.app.state.blobs.path(sha)
        original = path.read_bytes()
        try:
            path.write_bytes(original[:-1] + bytes([original[-1] ^ 0xFF]))
            if route == "reprocess":  # the stored part no longer matches its hash: the run says so
                r = api.client.post(f"/v1/captures/{cid}/reprocess", headers=api.token("admin"))
                assert r.json()["status"] == "failed" and r.json()["error"]["code"] == "blob_corrupt"
            else:
                assert_error(api.client.get(f"/v1/captures/{cid}/{route}", headers=device), 500, "blob_corrupt")
        finally:
            path.write_bytes(original)


# ----------------------------------------------------------------------------------------
# Rejected requests: each has its own status and code, and nothing is stored.


def _png_header_only(width: int, height: int) -> bytes:
    """A PNG whose header declares width x height but holds no real image data."""

    def chunk(t, p):
        return struct.pack(">I", len(p)) + t + p + struct.pack(">I", zlib.crc32(t + p))

    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0))
        + chunk(b"IDAT", zlib.compress(b"\0" * 64))
        + chunk(b"IEND", b"")
    )


def _mutations():
    def meta(path, value):
        def apply(cap):
            node = cap.metadata
            for key in path[:-1]:
                node = node[key]
            if value is KeyError:
                del node[path[-1]]
            else:
                node[path[-1]] = value

        return apply

    def part(name, data, ctype="application/octet-stream"):
        def apply(cap):
            if data is None:
                del cap.files[name]
            else:
                cap.files[name] = (name, data, ctype)

        return apply

    return {
        "missing depth intrinsics": (meta(["depth", "intrinsics"], KeyError), 422, "missing_depth_intrinsics"),
        "NaN intrinsics": (meta(["rgb", "intrinsics", "fx"], float("nan")), 422, "invalid_metadata"),
        "negative focal length": (meta(["depth", "intrinsics", "fy"], -125.0), 422, "invalid_metadata"),
        "unknown depth encoding": (meta(["depth", "encoding"], "png8_cm"), 422, "invalid_metadata"),
        "rgb size differs from metadata": (meta(["rgb", "width"], 640), 422, "size_mismatch"),
        "depth size differs from metadata": (meta(["depth", "height"], 100), 422, "size_mismatch"),
        "raw depth byte length": (
            lambda c: (meta(["depth", "encoding"], "raw_u16le_mm")(c), part("depth", b"\0" * (160 * 90 * 2 - 2))(c)),
            422,
            "depth_size_mismatch",
        ),
        "mask at depth resolution": (
            part("masks", cv2.imencode(".png", np.ones((90, 160), np.uint8))[1].tobytes(), "image/png"),
            422,
            "size_mismatch",
        ),
        "mask item without metadata": (meta(["items"], []), 422, "mask_items_mismatch"),
        "too many items": (meta(["items"], [{"label": "rice"}] * 65), 422, "too_many_items"),
        "confidence size": (part("confidence", b"\0" * 100), 422, "confidence_size_mismatch"),
        "depth declared, not sent": (part("depth", None), 422, "missing_part"),
        "missing rgb": (part("rgb", None), 422, "missing_part"),
        "rgb is a GIF": (part("rgb", b"GIF89a" + b"\0" * 100, "image/gif"), 415, "unsupported_media_type"),
        "rgb is truncated": (
            lambda c: c.files.__setitem__("rgb", ("rgb.png", c.files["rgb"][1][:200], "image/png")),
            422,
            "decode_error",
        ),
        "decompression bomb": (part("rgb", _png_header_only(12000, 12000), "image/png"), 413, "too_many_pixels"),
        "unknown part": (part("thermal", b"1234"), 422, "unknown_part"),
        "unregistered bowl": (meta(["reference"], {"type": "bowl", "bowl_id": "b-404"}), 422, "unknown_bowl"),
        "bowl without id": (meta(["reference"], {"type": "bowl"}), 422, "invalid_metadata"),
    }


@pytest.mark.parametrize("case", list(_mutations()))
def test_rejected_capture_is_not_stored(api, ids, device, case):
    mutate, status, code = _mutations()[case]
    cap = capture_for(ids, seed=20)
    mutate(cap)
    assert_error(post(api, cap, device), status, code)
    assert n_captures(api, ids["device"]) == 0


def test_metadata_that_is_not_json(api, ids, device):
    cap = capture_for(ids, seed=21)
    files = {**cap.files, "metadata": (None, "{not json", "application/json")}
    assert_error(api.client.post("/v1/captures", files=files, headers=device), 422, "invalid_metadata")


def test_non_multipart_body_is_415(api, device):
    assert_error(api.client.post("/v1/captures", json={"rgb": "x"}, headers=device), 415, "unsupported_media_type")


def test_body_over_the_limit_is_413(api, ids, device):
    cap = capture_for(ids, seed=22)
    cap.files["stereo_left"] = ("pad.bin", b"\0" * (3 * 1024 * 1024), "application/octet-stream")
    # Declared by Content-Length: refused before the body is read.
    assert_error(post(api, cap, device), 413, "payload_too_large")

    # Streamed without Content-Length (chunked): refused while counting the bytes.
    def chunks():
        for _ in range(40):
            yield b"x" * 100_000

    r = api.client.post(
        "/v1/captures", content=chunks(), headers={**device, "Content-Type": "multipart/form-data; boundary=abc"}
    )
    assert_error(r, 413, "payload_too_large")
    assert n_captures(api, ids["device"]) == 0


def test_reprocess_while_processing_is_409_until_its_lease_ends(api, ids, device):
    from datetime import datetime, timedelta

    from sqlalchemy import update

    cid = post(api, capture_for(ids, seed=30), device).json()["id"]
    admin = api.token("admin")

    def mark_processing(lease_left_s: float):
        with api.app.state.session_factory() as s:
            s.execute(
                update(Capture)
                .where(Capture.id == cid)
                .values(
                    status="processing",
                    claimed_by="another-host:1/run",
                    lease_until=datetime.now(UTC) + timedelta(seconds=lease_left_s),
                )
            )
            s.commit()

    mark_processing(60)
    assert_error(api.client.post(f"/v1/captures/{cid}/reprocess", headers=admin), 409, "conflict")
    mark_processing(-1)  # its holder stopped renewing: it died
    r = api.client.post(f"/v1/captures/{cid}/reprocess", headers=admin)
    assert r.status_code == 200 and r.json()["status"] == "done"


@functools.cache
def _simulated_capture(sensor: str):
    """Rendered once per test process and sensor (ray casting takes a second or two) and
    posted on each backend."""
    from client_sim.generate import make_capture

    return make_capture(
        np.random.default_rng(7),
        profile="ideal",
        with_masks=True,
        sensor=sensor,
        device_id=f"sim-e2e-{sensor}",
        study_id="sim-e2e",
    )


# RealSense z16 is left to the decode tests (tests/pipeline/test_decode.py): its 640x480
# depth takes seconds through the volume stage, too slow to run on both backends here.
@pytest.mark.parametrize("sensor", ["arcore", "arkit"])
def test_simulated_phone_capture_end_to_end(api, sensor):
    """A capture from the client simulator (ray-cast scene; ARCore 160x90 png16 band or ARKit
    256x192 float32 with 0/1/2 confidence; masks supplied), posted by its own client,
    measured by the real pipeline."""
    from client_sim.client import post_capture

    cap = _simulated_capture(sensor)
    token = api.token("device", study="sim-e2e", device=f"sim-e2e-{sensor}")["Authorization"].split()[1]
    r = post_capture(api.client, cap, token)
    assert r.status_code == 201, r.text
    body = r.json()
    assert body["status"] == "done", body["error"]
    truth = {t["mask_index"]: t for t in cap.truth["items"]}
    got = {i["mask_index"]: i for i in body["result"]["items"]}
    assert set(got) == set(truth)
    true_total = sum(t["volume_ml"] for t in truth.values())
    # "ideal" depth has no noise, only the 160x90 resolution and block averaging at edges;
    # issue 4 targets 8 % per food under typical noise, so 10 % on the total is a fair bound
    # that still catches a wrong scale (mm vs m) or a lost item.
    assert sum(i["volume_ml"] for i in got.values()) == pytest.approx(true_total, rel=0.10)
    assert all(i["energy_kcal"] is not None and i["energy_kcal"] > 0 for i in got.values())


def test_queued_mode_answers_202_and_the_worker_entry_point_finishes_it(tmp_path):
    """With process_inline off, the capture is stored and left queued for a worker, which calls
    the same Processor.process the embedded default uses."""
    from fastapi.testclient import TestClient

    from server.app import create_app
    from server.auth import create_token
    from server.settings import Settings

    app = create_app(Settings(data_dir=tmp_path, model_path=tmp_path / "none.onnx", process_inline=False))
    with TestClient(app) as client:
        with app.state.session_factory() as s:
            token = create_token(s, "device", device_id="dev-q", study_id="s-q")
        headers = {"Authorization": f"Bearer {token}"}
        r = client.post(
            "/v1/captures", files=make_box_capture(40, device_id="dev-q", study_id="s-q").multipart(), headers=headers
        )
        assert r.status_code == 202 and r.json()["status"] == "queued" and r.json()["result"] is None
        assert app.state.processor.process(r.json()["id"]) == "done"
        done = client.get(f"/v1/captures/{r.json()['id']}", headers=headers).json()
        assert done["status"] == "done" and done["result"]["result_version"] == 1


def test_metadata_as_a_file_part_and_duplicate_parts(api, ids, device):
    cap = capture_for(ids, seed=60)
    files = {**cap.files, "metadata": ("metadata.json", json.dumps(cap.metadata).encode(), "application/json")}
    assert api.client.post("/v1/captures", files=files, headers=device).status_code == 201
    twice = capture_for(ids, seed=61)
    multi = [("metadata", (None, json.dumps(twice.metadata), "application/json"))]
    multi += [(k, v) for k, v in twice.files.items()] + [("rgb", twice.files["rgb"])]
    assert_error(api.client.post("/v1/captures", files=multi, headers=device), 422, "duplicate_part")
    assert n_captures(api, ids["device"]) == 1


def test_an_rgb_only_capture_is_found_and_named_without_a_volume(api, ids, device):
    cap = capture_for(ids, seed=23)
    cap.metadata.pop("depth")
    cap.files.pop("depth")
    cap.files.pop("confidence", None)
    r = post(api, cap, device)
    assert r.status_code == 201, r.text
    body = r.json()
    (item,) = body["result"]["items"]
    assert item["label"] == "brownie" and item["volume_ml"] is None  # named by its mask, no depth: no volume
    assert any("no depth map" in w and "send a depth image" in w for w in body["result"]["quality"]["warnings"])
