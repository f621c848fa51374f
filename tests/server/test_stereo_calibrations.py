"""POST/GET /v1/stereo/calibrations on SQLite and PostgreSQL, and raw stereo captures that name a
calibration: the server rectifies them (the real chessboard pairs' corners then share rows),
and a calibration that does not fit the images, or is unknown, is a 422."""

from __future__ import annotations

import glob
import json
import uuid

import cv2
import numpy as np
import pytest

from server.pipeline.result import PipelineOutput, Quality
from server.pipeline.stereo_calibration import calibrate_stereo, find_corners
from tests.pipeline.test_stereo_calibration import BOARD, DATA, SQUARE_M
from tests.server.test_captures import assert_error


@pytest.fixture(scope="module")
def calibration():
    lefts = [cv2.imread(p, cv2.IMREAD_GRAYSCALE) for p in sorted(glob.glob(str(DATA / "left*.jpg")))]
    rights = [cv2.imread(p, cv2.IMREAD_GRAYSCALE) for p in sorted(glob.glob(str(DATA / "right*.jpg")))]
    cal, found = calibrate_stereo(lefts, rights, BOARD, SQUARE_M)
    assert all(found)
    return cal, lefts, rights


@pytest.fixture
def researcher(api, ids):
    return api.token("researcher", study=ids["study"])


def _register(api, doc, headers, **params):
    return api.client.post("/v1/stereo/calibrations", content=json.dumps(doc), params=params,
                           headers={**headers, "Content-Type": "application/json"})  # fmt: skip


def _png(a: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", a)
    assert ok
    return buf.tobytes()


def _raw_capture(ids, left, right, calibration_id, size=None):
    h, w = left.shape
    sw, sh = size or (w, h)
    rgb = cv2.cvtColor(left, cv2.COLOR_GRAY2BGR)  # the left camera's view stands in for the colour image
    meta = {
        "capture_id": str(uuid.uuid4()),
        "device_id": ids["device"],
        "study_id": ids["study"],
        "rgb": {"width": w, "height": h, "intrinsics": {"fx": 500.0, "fy": 500.0, "cx": w / 2, "cy": h / 2}},
        "stereo": {"width": sw, "height": sh, "calibration_id": calibration_id},
        "reference": {"type": "none"},
    }
    return {
        "metadata": (None, json.dumps(meta), "application/json"),
        "rgb": ("rgb.png", _png(rgb), "image/png"),
        "stereo_left": ("left.png", _png(left), "image/png"),
        "stereo_right": ("right.png", _png(right), "image/png"),
    }


def test_register_and_read_back(api, ids, researcher, calibration):
    cal = calibration[0]
    r = _register(api, cal.to_json(), researcher, name="rig A")
    assert r.status_code == 201, r.text
    body = r.json()
    assert r.headers["location"] == f"/v1/stereo/calibrations/{body['id']}"
    assert body["name"] == "rig A" and body["study_id"] == ids["study"]
    assert body["image_size"] == [640, 480]
    assert body["baseline_mm"] == pytest.approx(cal.baseline_m * 1000, abs=1e-4)
    assert body["rectified_intrinsics"]["fx"] == pytest.approx(cal.P1[0, 0])
    assert body["rms_reprojection_px"] == pytest.approx(cal.rms_px) and body["pairs_used"] == 9
    assert body["calibration"]["format"] == "foodvol-stereo-calibration"
    got = api.client.get(f"/v1/stereo/calibrations/{body['id']}", headers=researcher)
    assert got.status_code == 200 and got.json() == body


def test_who_may_register_and_read(api, ids, researcher, calibration):
    doc = calibration[0].to_json()
    assert_error(api.client.post("/v1/stereo/calibrations", json=doc), 401)
    device = api.token("device", study=ids["study"], device=ids["device"])
    assert_error(_register(api, doc, device), 403)
    assert_error(_register(api, doc, researcher, study_id=ids["study"] + "-x"), 403)
    cal_id = _register(api, doc, researcher).json()["id"]
    assert api.client.get(f"/v1/stereo/calibrations/{cal_id}", headers=device).status_code == 200
    other = api.token("researcher", study=ids["study"] + "-other")
    assert_error(api.client.get(f"/v1/stereo/calibrations/{cal_id}", headers=other), 403)
    assert_error(api.client.get("/v1/stereo/calibrations/nope", headers=researcher), 404)
    shared = _register(api, doc, api.token("admin")).json()
    assert shared["study_id"] is None
    assert api.client.get(f"/v1/stereo/calibrations/{shared['id']}", headers=other).status_code == 200


def test_bad_files_are_refused(api, researcher, calibration):
    doc = calibration[0].to_json()
    r = api.client.post(
        "/v1/stereo/calibrations", content=b"{not json", headers={**researcher, "Content-Type": "application/json"}
    )
    assert_error(r, 422, "invalid_stereo_calibration")
    assert_error(_register(api, {**doc, "format": "something-else"}, researcher), 422, "invalid_stereo_calibration")
    broken = json.loads(json.dumps(doc))
    broken["rectification"]["P1"] = [[1, 2], [3, 4]]
    assert_error(_register(api, broken, researcher), 422, "invalid_stereo_calibration")
    r = api.client.post(
        "/v1/stereo/calibrations", content=json.dumps(doc), headers={**researcher, "Content-Type": "text/plain"}
    )
    assert_error(r, 415)


def _recording_pipeline(seen: list):
    def fn(inputs):
        seen.append(inputs)
        return PipelineOutput(
            items=(), reference={"type": "none"}, quality=Quality(valid_depth_fraction=None, stability=None)
        )

    return fn


def test_a_raw_pair_naming_its_calibration_is_rectified(api, ids, researcher, calibration):
    cal, lefts, rights = calibration
    cal_id = _register(api, cal.to_json(), researcher).json()["id"]
    device = api.token("device", study=ids["study"], device=ids["device"])
    raw_dy = []
    rect_dy = []
    seen: list = []
    with api.pipeline(_recording_pipeline(seen)):
        for i in range(len(lefts)):
            r = api.client.post("/v1/captures", files=_raw_capture(ids, lefts[i], rights[i], cal_id), headers=device)
            assert r.status_code == 201, r.text
            pair = seen[-1].stereo
            # the pipeline gets the rectified pair: the calibration's rectified camera and baseline
            assert pair.baseline_m == pytest.approx(cal.baseline_m)
            assert pair.intrinsics.fx == pytest.approx(cal.P1[0, 0]) and pair.intrinsics.width == 640
            cl, cr = find_corners(lefts[i], BOARD), find_corners(rights[i], BOARD)
            raw_dy.append(np.median(np.abs(cl[:, 0, 1] - cr[:, 0, 1])))
            ql, qr = find_corners(pair.left, BOARD), find_corners(pair.right, BOARD)
            if ql is not None and qr is not None:  # rectification zooms in: some boards leave the frame
                rect_dy.append(np.abs(ql[:, 0, 1] - qr[:, 0, 1]))
    assert len(rect_dy) >= 5
    # rows align to a fraction of a pixel after rectification (the calibration's RMS is ~0.3 px;
    # a corner found again in a resampled image moves by a few tenths), where the raw pairs' corners differ in row by several pixels
    rect = np.concatenate(rect_dy)
    assert max(np.median(d) for d in rect_dy) < 0.5 and np.percentile(rect, 95) < 1.0, np.percentile(rect, [50, 95])
    assert min(raw_dy) > 2.0, raw_dy


def test_a_calibration_that_does_not_fit_is_a_422(api, ids, researcher, calibration):
    cal, lefts, rights = calibration
    cal_id = _register(api, cal.to_json(), researcher).json()["id"]
    device = api.token("device", study=ids["study"], device=ids["device"])
    small_l, small_r = (cv2.resize(a, (320, 240), interpolation=cv2.INTER_AREA) for a in (lefts[0], rights[0]))
    r = api.client.post("/v1/captures", files=_raw_capture(ids, small_l, small_r, cal_id), headers=device)
    assert_error(r, 422, "stereo_calibration_mismatch")
    assert "640x480" in r.json()["error"]["message"]
    r = api.client.post("/v1/captures", files=_raw_capture(ids, lefts[0], rights[0], str(uuid.uuid4())), headers=device)
    assert_error(r, 422, "unknown_stereo_calibration")
    # another study's calibration is not this capture's
    other = _register(api, cal.to_json(), api.token("researcher", study=ids["study"] + "-o")).json()["id"]
    r = api.client.post("/v1/captures", files=_raw_capture(ids, lefts[0], rights[0], other), headers=device)
    assert_error(r, 422, "unknown_stereo_calibration")
    # a raw pair without a calibration has no baseline: the metadata says what to send
    files = _raw_capture(ids, lefts[0], rights[0], cal_id)
    meta = json.loads(files["metadata"][1])
    del meta["stereo"]["calibration_id"]
    files["metadata"] = (None, json.dumps(meta), "application/json")
    r = api.client.post("/v1/captures", files=files, headers=device)
    assert r.status_code == 422 and "calibration_id" in r.text
