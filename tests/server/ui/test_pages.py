"""/ui/ in-process (SQLite and PostgreSQL): sessions, CSRF, scoping and the failure paths of
every page, without a browser. The browser tests (test_browser.py) cover what a user sees."""

from __future__ import annotations

import re
from datetime import timedelta

import pytest
from sqlalchemy import update

from server.db.models import ApiToken, utcnow
from server.ui.session import COOKIE, SessionSigner
from tests.server.plates import Placed, post_meal_capture

PLATE = [Placed("rice", 200.0, 40.0, 0.0, volume_ml_sd=16.0), Placed("brownie", 90.0, -40.0, 0.0, volume_ml_sd=7.0)]
PAGES = ("/ui/captures", "/ui/participants", "/ui/participants/p", "/ui/meals/m", "/ui/captures/x", "/ui/foods?q=rice")


def _csrf(html: str) -> str:
    return re.search(r'name="csrf" value="([^"]+)"', html).group(1)


def _bearer(headers: dict) -> str:
    return headers["Authorization"].removeprefix("Bearer ")


@pytest.fixture
def browser(api):
    """The app's TestClient with no cookies before and after."""
    api.client.cookies.clear()
    yield api.client
    api.client.cookies.clear()


def sign_in(client, token: str, next_path: str = "/ui/captures"):
    form = client.get("/ui/signin")
    return client.post(
        "/ui/signin", data={"token": token, "csrf": _csrf(form.text), "next": next_path}, follow_redirects=False
    )


@pytest.fixture
def study(api, ids):
    device = api.token("device", study=ids["study"], device=ids["device"])
    capture = post_meal_capture(
        api, ids, device, PLATE, seed=0, meal_id=f"m-{ids['study']}", phase="before", captured_at="2026-12-05T12:00:00Z"
    )
    return {"capture": capture, "researcher": api.token("researcher", study=ids["study"]), **ids}


@pytest.mark.parametrize("path", PAGES)
def test_every_page_without_a_session_redirects_to_sign_in(browser, path):
    r = browser.get(path, follow_redirects=False)
    assert r.status_code == 303 and r.headers["location"].startswith("/ui/signin?next=/ui/")


def test_a_forged_expired_or_revoked_session_is_no_session(api, browser, study):
    assert sign_in(browser, _bearer(study["researcher"])).status_code == 303
    good = browser.cookies.get(COOKIE)
    assert browser.get("/ui/captures").status_code == 200
    payload, mac = good.split(".")
    signer: SessionSigner = api.app.state.ui_signer
    forged = {
        "tampered mac": f"{payload}.{mac[:-2]}xx",
        "other key": SessionSigner(b"k" * 32, 3600).issue(signer.read(good).token_id),
        "expired": signer.issue(signer.read(good).token_id, now=0.0),
        "garbage": "not-a-cookie",
    }
    for why, value in forged.items():
        browser.cookies.set(COOKIE, value, path="/ui")
        r = browser.get("/ui/captures", follow_redirects=False)
        assert r.status_code == 303, why
    browser.cookies.set(COOKIE, good, path="/ui")
    with api.app.state.session_factory() as s:
        s.execute(update(ApiToken).where(ApiToken.id == signer.read(good).token_id).values(revoked_at=utcnow()))
        s.commit()
    assert browser.get("/ui/captures", follow_redirects=False).status_code == 303  # revoking ends the session


def test_a_session_ends_when_its_token_expires(api, browser, study):
    assert sign_in(browser, _bearer(study["researcher"])).status_code == 303
    token_id = api.app.state.ui_signer.read(browser.cookies.get(COOKIE)).token_id
    assert browser.get("/ui/captures").status_code == 200
    with api.app.state.session_factory() as s:
        s.execute(update(ApiToken).where(ApiToken.id == token_id).values(expires_at=utcnow() - timedelta(seconds=1)))
        s.commit()
    assert browser.get("/ui/captures", follow_redirects=False).status_code == 303


def test_sign_in_refuses_a_forged_form_other_roles_and_foreign_redirects(api, browser, study, ids):
    r = browser.post("/ui/signin", data={"token": _bearer(study["researcher"]), "csrf": "x"}, follow_redirects=False)
    assert r.status_code == 403 and COOKIE not in browser.cookies
    device = api.token("device", study=ids["study"], device=ids["device"])
    r = sign_in(browser, _bearer(device))
    assert r.status_code == 403 and "cannot sign in here" in r.text and COOKIE not in browser.cookies
    assert sign_in(browser, "fv_wrong").status_code == 401
    r = sign_in(browser, _bearer(study["researcher"]), next_path="//evil.example/ui")
    assert r.status_code == 303 and r.headers["location"] == "/ui/captures"
    cookie = r.headers["set-cookie"]
    assert "HttpOnly" in cookie and "SameSite=strict" in cookie and "Path=/ui" in cookie


def test_a_correction_needs_the_session_csrf_and_a_valid_form(api, browser, study):
    capture = study["capture"]
    rice = next(i for i in capture["result"]["items"] if i["label"] == "rice")
    sign_in(browser, _bearer(study["researcher"]))
    url = f"/ui/captures/{capture['id']}/items/{rice['item_id']}"
    page = browser.get(url)
    assert page.status_code == 200
    csrf = _csrf(page.text)
    form = {"kind": "volume", "volume_ml": "150", "reason": "measured"}
    r = browser.post(url, data=form, follow_redirects=False)
    assert r.status_code == 403 and "csrf_failed" in r.text
    r = browser.post(url, data={**form, "csrf": "wrong"}, follow_redirects=False)
    assert r.status_code == 403
    for bad, message in (
        ({"volume_ml": "lots"}, "must be a number"),
        ({"volume_ml": "-5"}, "greater than or equal to 0"),
        ({"reason": "  "}, "at least 1 character"),
        ({"kind": "food"}, "pick the food"),
        ({"kind": "dance"}, "choose what is wrong"),
    ):
        r = browser.post(url, data={**form, "csrf": csrf, **bad}, follow_redirects=False)
        assert r.status_code == 422 and message in r.text, (bad, r.text[-600:])
    history = api.client.get(f"/v1/captures/{capture['id']}/history", headers=study["researcher"]).json()
    assert history["events"] == []
    r = browser.post(url, data={**form, "csrf": csrf}, follow_redirects=False)
    assert r.status_code == 303 and r.headers["location"].endswith("?saved=1#items")
    got = api.client.get(f"/v1/captures/{capture['id']}", headers=study["researcher"]).json()
    assert next(i for i in got["result"]["items"] if i["item_id"] == rice["item_id"])["volume_ml"] == 150.0
    assert browser.get(f"/ui/captures/{capture['id']}/items/no-such-item").status_code == 404
    assert browser.post("/ui/signout", data={"csrf": "wrong"}).status_code == 403


def test_scoping_of_pages_pictures_and_exports(api, browser, study, ids):
    other = api.token("researcher", study=f"other-{ids['study']}")
    sign_in(browser, _bearer(other))
    capture = study["capture"]["id"]
    for path in (f"/ui/captures/{capture}", f"/ui/captures/{capture}/overlay.png", f"/ui/captures/{capture}/thumb.jpg"):
        assert browser.get(path).status_code == 403, path
    assert browser.get(f"/ui/meals/m-{ids['study']}").status_code == 404
    assert capture not in browser.get(f"/ui/captures?study_id={ids['study']}").text  # held to its own study
    r = browser.get(f"/ui/export/results.csv?participant_id={ids['participant']}")
    assert r.status_code == 200 and r.text.strip().count("\n") == 0
    assert browser.get("/ui/export/intake.fhir.json").status_code == 422
    assert browser.get("/ui/export/passwords.txt").status_code == 404
    assert browser.get("/ui/captures?status=sleeping").status_code == 422
    assert browser.get("/ui/captures?day=yesterday").status_code == 422
    assert browser.get("/ui/captures/no-such-capture").status_code == 404


def test_an_admin_sees_every_study_and_may_pick_one(api, browser, study, ids):
    sign_in(browser, _bearer(api.token("admin")))
    capture = study["capture"]["id"]
    assert capture in browser.get(f"/ui/captures?study_id={ids['study']}").text
    assert capture not in browser.get("/ui/captures?study_id=no-such-study").text
    assert browser.get(f"/ui/captures/{capture}").status_code == 200
    meal = browser.get(f"/ui/meals/m-{ids['study']}?study_id={ids['study']}")
    assert meal.status_code == 200 and "everything served counts as eaten" in meal.text
    r = browser.get(f"/ui/export/intake.fhir.json?participant_id={ids['participant']}&study_id={ids['study']}")
    assert r.status_code == 200 and r.json()["resourceType"] == "Bundle" and len(r.json()["entry"]) == 1
    r = browser.get(f"/ui/export/results.parquet?participant_id={ids['participant']}")
    assert r.status_code == 200 and r.content[:4] == b"PAR1"


def test_the_pages_are_not_part_of_the_api_contract(api):
    assert not [p for p in api.app.openapi()["paths"] if p.startswith("/ui")]
