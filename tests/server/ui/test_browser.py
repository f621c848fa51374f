"""The researchers' pages in a real browser (headless Chromium): sign-in, filters, a capture,
a correction seen in the page and in /v1/results, a meal, intake and a CSV export; another
study's researcher sees none of it; no session means the sign-in page; forged posts are
refused. The server is a real uvicorn process fed through the real API (tests/server/ui/live.py)."""

from __future__ import annotations

import csv
import io
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import httpx
import pytest
from selenium.webdriver.common.action_chains import ActionChains
from selenium.webdriver.common.by import By
from selenium.webdriver.common.keys import Keys
from selenium.webdriver.support.ui import WebDriverWait

from tests.server.ui.live import free_port

WAIT_S = 20
# One live server and one browser for the whole module: under `pytest -n 2 --dist loadgroup`
# (make test) its tests stay on one worker instead of each worker starting its own.
pytestmark = pytest.mark.xdist_group("ui-browser")


def wait_for(driver, condition, what: str):
    return WebDriverWait(driver, WAIT_S).until(lambda d: condition(d), message=f"waiting for {what}")


def css(driver, selector: str):
    return driver.find_elements(By.CSS_SELECTOR, selector)


def sign_in(driver, server, token: str, path: str = "/ui/captures") -> None:
    driver.delete_all_cookies()
    driver.get(server.url + path)
    wait_for(driver, lambda d: "/ui/signin" in d.current_url, "the sign-in page")
    # Keyboard only: the token field has the focus; Enter submits.
    active = driver.switch_to.active_element
    assert active.get_attribute("id") == "token"
    active.send_keys(token + Keys.ENTER)
    wait_for(driver, lambda d: "/ui/signin" not in d.current_url, "leaving the sign-in page")


def images_loaded(driver, selector: str, in_view: bool = False) -> bool:
    """Every image of `selector` has loaded (in_view: those in the window; lazy ones below
    it load only when scrolled to)."""
    return driver.execute_script(
        "let els = [...document.querySelectorAll(arguments[0])];"
        "if (arguments[1]) els = els.filter(i => i.getBoundingClientRect().top < window.innerHeight);"
        "return els.length > 0 && els.every(i => i.complete && i.naturalWidth > 0);",
        selector,
        in_view,
    )


def assert_every_control_labelled(driver) -> None:
    unlabelled = driver.execute_script(
        "return [...document.querySelectorAll('input, select, textarea, button')]"
        ".filter(e => e.type !== 'hidden')"
        ".filter(e => !(e.labels && e.labels.length) && !e.getAttribute('aria-label')"
        "             && !(e.tagName === 'BUTTON' && e.textContent.trim()))"
        ".map(e => e.outerHTML);"
    )
    assert unlabelled == [], unlabelled


def row_texts(driver, selector: str) -> list[str]:
    return [r.text for r in css(driver, selector)]


def shoot(driver, shots, name: str, max_height: int = 2000) -> None:
    """The whole page (up to max_height px): the window grows to the page's height for it."""
    width, height = driver.get_window_size()["width"], driver.get_window_size()["height"]
    page_height = driver.execute_script("return document.documentElement.scrollHeight")
    driver.set_window_size(width, min(max(page_height + 140, height), max_height))
    path = shots / f"{name}.png"
    try:
        if css(driver, "main img"):
            wait_for(driver, lambda d: images_loaded(d, "main img", in_view=True), "the pictures in view")
        driver.save_screenshot(str(path))
    finally:
        driver.set_window_size(width, height)
    assert path.stat().st_size > 10_000  # a rendered page, not a blank one


def test_without_a_session_a_page_redirects_to_sign_in_and_back(live, chrome, shots):
    server, a, _ = live
    capture = a.captures["before-0"]
    chrome.delete_all_cookies()
    chrome.get(f"{server.url}/ui/captures/{capture}")
    wait_for(chrome, lambda d: "/ui/signin?next=" in d.current_url, "the redirect to sign-in")
    assert_every_control_labelled(chrome)
    shoot(chrome, shots, "signin")

    chrome.find_element(By.ID, "token").send_keys("fv_not-a-token" + Keys.ENTER)
    wait_for(chrome, lambda d: css(d, "#signin-error"), "the error")
    assert "refused" in chrome.find_element(By.ID, "signin-error").text
    device = server.token("device", a.study_id, "another-phone")
    chrome.find_element(By.ID, "token").send_keys(device + Keys.ENTER)
    wait_for(chrome, lambda d: "device token cannot sign in" in d.page_source, "the device token refused")
    assert chrome.get_cookie("fv_ui_session") is None

    chrome.find_element(By.ID, "token").send_keys(a.researcher + Keys.ENTER)
    wait_for(chrome, lambda d: d.current_url.endswith(f"/ui/captures/{capture}"), "the capture page after sign-in")
    cookie = chrome.get_cookie("fv_ui_session")
    assert cookie["httpOnly"] and cookie["sameSite"] == "Strict" and cookie["path"] == "/ui"
    assert a.researcher not in cookie["value"]  # the session names the token row, not the token
    assert chrome.execute_script("return document.cookie") == ""  # scripts cannot read it

    chrome.find_element(By.CSS_SELECTOR, "form[action='/ui/signout'] button").click()
    wait_for(chrome, lambda d: "/ui/signin" in d.current_url, "signed out")
    chrome.get(f"{server.url}/ui/captures")
    wait_for(chrome, lambda d: "/ui/signin" in d.current_url, "signed out stays signed out")


def test_captures_newest_first_with_attention_first_and_filters(live, chrome, shots):
    server, a, _ = live
    sign_in(chrome, server, a.researcher)
    rows = css(chrome, "#captures tbody tr")
    assert {r.get_attribute("data-capture") for r in rows} == set(a.captures.values())
    times = [r.find_element(By.CSS_SELECTOR, "time").get_attribute("datetime") for r in rows]
    assert times == sorted(times, reverse=True)
    # Times are shown in the study's zone (Europe/Berlin): 11:30 UTC on 7 December is 12:30 CET.
    assert "2026-12-07 12:30 CET" in chrome.page_source
    failed = chrome.find_element(By.CSS_SELECTOR, f"tr[data-capture='{a.captures['failed']}']")
    assert "attention" in failed.get_attribute("class")
    assert failed.find_element(By.CSS_SELECTOR, ".flag-failed").text.startswith(
        "failed: the depth map has no valid pixel"
    )
    wait_for(chrome, lambda d: images_loaded(d, "#captures img"), "the thumbnails")
    assert_every_control_labelled(chrome)
    shoot(chrome, shots, "captures")

    # Keyboard: the first Tab reaches the skip link, Enter moves the focus to the content.
    ActionChains(chrome).send_keys(Keys.TAB).perform()
    assert chrome.switch_to.active_element.text == "Skip to content"
    chrome.switch_to.active_element.send_keys(Keys.ENTER)
    assert chrome.switch_to.active_element.get_attribute("id") == "main"

    participant = chrome.find_element(By.ID, "f-participant")
    participant.send_keys("ben")
    chrome.find_element(By.CSS_SELECTOR, "#f-status option[value='attention']").click()
    chrome.find_element(By.CSS_SELECTOR, "form.filters button[type=submit]").click()
    wait_for(chrome, lambda d: "status=attention" in d.current_url, "the filtered list")
    assert [r.get_attribute("data-capture") for r in css(chrome, "#captures tbody tr")] == [a.captures["failed"]]

    chrome.get(f"{server.url}/ui/captures?day=2026-12-07")
    got = {r.get_attribute("data-capture") for r in css(chrome, "#captures tbody tr")}
    assert got == {a.captures["before-0"], a.captures["after-0"]}
    chrome.get(f"{server.url}/ui/captures?participant_id=nobody")
    assert chrome.find_element(By.ID, "no-captures").is_displayed()


def test_a_capture_page_and_correcting_an_item(live, chrome, shots):
    server, a, _ = live
    sign_in(chrome, server, a.researcher)
    capture = a.captures["before-0"]
    chrome.find_element(By.CSS_SELECTOR, f"tr[data-capture='{capture}'] time").click()
    wait_for(chrome, lambda d: d.current_url.endswith(f"/ui/captures/{capture}"), "the capture page")
    wait_for(chrome, lambda d: images_loaded(d, "#overlay, #depth"), "the overlay and the depth picture")
    table = chrome.find_element(By.ID, "item-table").text
    assert "Rice, white, long-grain, regular, enriched, cooked" in table
    assert " ± " in table and "mL" in table and "kcal" in table and "g/mL" in table
    assert_every_control_labelled(chrome)
    shoot(chrome, shots, "capture")

    rice_row = next(r for r in css(chrome, "#item-table tbody tr") if r.text.startswith("rice"))
    item_id = rice_row.get_attribute("data-item")
    rice_row.find_element(By.LINK_TEXT, "Correct").click()
    wait_for(chrome, lambda d: css(d, "#correction"), "the correction form")
    search = chrome.find_element(By.ID, "q")
    search.send_keys("chickpeas mature boiled")  # the script fetches the choices as one types
    wait_for(chrome, lambda d: "Chickpeas" in d.find_element(By.ID, "food-slot").text, "the food choices")
    assert chrome.find_element(By.ID, "kind-food").is_selected()
    choice = chrome.find_element(By.CSS_SELECTOR, "#food-choices input[name=food]")
    chosen = chrome.find_element(By.CSS_SELECTOR, f"label[for='{choice.get_attribute('id')}']").text.split(" kcal")[0]
    choice.click()
    chrome.find_element(By.ID, "reason").send_keys("the participant's note says chickpeas")
    assert_every_control_labelled(chrome)
    shoot(chrome, shots, "correct")
    chrome.find_element(By.CSS_SELECTOR, "#correction button[type=submit]").click()
    wait_for(chrome, lambda d: css(d, "#saved"), "the saved message")
    row = chrome.find_element(By.CSS_SELECTOR, f"tr[data-item='{item_id}']")
    description = chosen.rsplit(" ", 1)[0] if chosen[-1].isdigit() else chosen
    assert "Chickpeas" in row.text and "corrected" in row.text

    # The same correction, read through the API.
    r = httpx.get(
        f"{server.url}/v1/results",
        params={"participant_id": a.participant},
        headers={"Authorization": f"Bearer {a.researcher}"},
    )
    api_row = next(x for x in r.json()["items"] if x["item_id"] == item_id)
    assert api_row["food_source"] == "corrected" and api_row["food_description"].startswith("Chickpeas")
    assert api_row["food_description"] in row.text and description.startswith("Chickpeas")

    # A typed volume: the page and /v1/results show it, with the mass derived from it.
    row.find_element(By.LINK_TEXT, "Correct").click()
    wait_for(chrome, lambda d: css(d, "#correction"), "the correction form")
    chrome.find_element(By.ID, "kind-volume").click()
    chrome.find_element(By.ID, "volume_ml").send_keys("150")
    chrome.find_element(By.ID, "reason").send_keys("levelled in a measuring cup")
    chrome.find_element(By.CSS_SELECTOR, "#correction button[type=submit]").click()
    wait_for(chrome, lambda d: css(d, "#saved"), "the saved message")
    r = httpx.get(
        f"{server.url}/v1/results",
        params={"participant_id": a.participant},
        headers={"Authorization": f"Bearer {a.researcher}"},
    )
    api_row = next(x for x in r.json()["items"] if x["item_id"] == item_id)
    assert api_row["volume_ml"] == 150.0 and api_row["volume_source"] == "corrected"
    sd = api_row["volume_ml_sd"]
    volume = chrome.find_element(By.CSS_SELECTOR, f"tr[data-item='{item_id}'] td.volume").text
    assert volume.startswith("150" + (f" ± {sd:,.0f}" if sd is not None else "") + " mL"), volume
    mass = chrome.find_element(By.CSS_SELECTOR, f"tr[data-item='{item_id}'] td.mass").text
    assert mass.startswith(f"{api_row['mass_g']:,.0f}")
    history = chrome.find_element(By.CSS_SELECTOR, "ol.history").text
    assert "levelled in a measuring cup" in history and "the participant's note says chickpeas" in history

    # An empty reason is refused by the form itself (required), and by the server.
    row = chrome.find_element(By.CSS_SELECTOR, f"tr[data-item='{item_id}']")
    row.find_element(By.LINK_TEXT, "Correct").click()
    wait_for(chrome, lambda d: css(d, "#correction"), "the correction form")
    chrome.find_element(By.ID, "kind-mass").click()
    chrome.find_element(By.CSS_SELECTOR, "#correction button[type=submit]").click()
    assert css(chrome, "#correction") and not css(chrome, "#form-error")  # the browser held it back


def _attacker_page(target: str) -> ThreadingHTTPServer:
    """Another site whose page posts a correction form to foodvol as soon as it loads."""
    html = (
        f'<html><body><form id="f" method="post" action="{target}">'
        '<input name="kind" value="not_food"><input name="reason" value="forged"><input name="csrf" value="guess">'
        '</form><script>document.getElementById("f").submit()</script></body></html>'
    ).encode()

    class Handler(BaseHTTPRequestHandler):
        def do_GET(self):
            self.send_response(200)
            self.send_header("Content-Type", "text/html")
            self.end_headers()
            self.wfile.write(html)

        def log_message(self, *args):
            pass

    httpd = ThreadingHTTPServer(("127.0.0.1", free_port()), Handler)
    threading.Thread(target=httpd.serve_forever, daemon=True).start()
    return httpd


def test_forged_form_posts_are_refused(live, chrome):
    server, a, _ = live
    capture = a.captures["before-1"]
    headers = {"Authorization": f"Bearer {a.researcher}"}
    item = httpx.get(f"{server.url}/v1/captures/{capture}", headers=headers).json()["result"]["items"][0]

    def events() -> int:
        return len(httpx.get(f"{server.url}/v1/captures/{capture}/history", headers=headers).json()["events"])

    sign_in(chrome, server, a.researcher, f"/ui/captures/{capture}/items/{item['item_id']}")
    chrome.find_element(By.ID, "kind-not_food").click()
    chrome.find_element(By.ID, "reason").send_keys("tampered")
    chrome.execute_script("document.querySelector('#correction input[name=csrf]').value = 'forged';")
    chrome.find_element(By.CSS_SELECTOR, "#correction button[type=submit]").click()
    wait_for(chrome, lambda d: css(d, "[data-code=csrf_failed]"), "the refusal")
    assert "Not allowed" in chrome.find_element(By.TAG_NAME, "h1").text
    assert events() == 0

    # A page of another site (localhost is not the same site as 127.0.0.1) posting while this
    # browser is signed in: the SameSite=Strict cookie is not sent, so it lands on sign-in.
    attacker = _attacker_page(f"{server.url}/ui/captures/{capture}/items/{item['item_id']}")
    try:
        chrome.get(f"http://localhost:{attacker.server_port}/")
        wait_for(chrome, lambda d: "/ui/signin" in d.current_url, "the forged post landing on sign-in")
    finally:
        attacker.shutdown()
    assert events() == 0
    chrome.get(f"{server.url}/ui/captures")
    assert "/ui/signin" not in chrome.current_url  # the session itself is intact


def test_a_meal_shows_both_photos_and_what_was_eaten(live, chrome, shots):
    server, a, _ = live
    sign_in(chrome, server, a.researcher, f"/ui/captures/{a.captures['after-1']}")
    chrome.find_element(By.PARTIAL_LINK_TEXT, a.meals[1]).click()
    wait_for(chrome, lambda d: css(d, "#meal-table"), "the meal page")
    wait_for(chrome, lambda d: images_loaded(d, "#before-photo, .after-photo"), "both photos")
    before, after = css(chrome, ".side-by-side figure")
    assert before.location["y"] == after.location["y"] and before.location["x"] < after.location["x"]  # side by side
    table = chrome.find_element(By.ID, "meal-table").text
    assert "rice" in table and "brownie" in table and "%" in table
    meal = httpx.get(f"{server.url}/v1/meals/{a.meals[1]}", headers={"Authorization": f"Bearer {a.researcher}"}).json()
    assert f"{meal['totals']['energy_kcal']:,.0f} ± {meal['totals']['energy_kcal_sd']:,.0f} kcal" in (
        chrome.find_element(By.ID, "meal-energy").text
    )
    shoot(chrome, shots, "meal")


def test_intake_per_day_and_a_csv_export(live, chrome, shots, downloads):
    server, a, _ = live
    sign_in(chrome, server, a.researcher, f"/ui/participants/{a.participant}")
    bars = css(chrome, "svg.plot rect.plot-bar")
    assert len(bars) == 2  # two days with a meal each
    days = [r.find_element(By.TAG_NAME, "th").text for r in css(chrome, "#day-table tbody tr")]
    assert days == ["2026-12-07", "2026-12-08"]
    assert_every_control_labelled(chrome)
    shoot(chrome, shots, "participant")

    for old in downloads.glob("*.csv"):
        old.unlink()
    chrome.find_element(By.ID, "export-csv").click()
    deadline = time.monotonic() + WAIT_S
    while not list(downloads.glob("*.csv")) and time.monotonic() < deadline:
        time.sleep(0.2)
    (path,) = downloads.glob("*.csv")
    rows = list(csv.DictReader(io.StringIO(path.read_text())))
    expected = {a.captures[k] for k in ("before-0", "after-0", "before-1", "after-1")}
    assert {r["capture"] for r in rows} == expected
    assert {r["participant_id"] for r in rows} == {a.participant} and "volume_ml" in rows[0]


def test_a_researcher_of_another_study_sees_none_of_it(live, chrome):
    server, a, b = live
    sign_in(chrome, server, b.researcher)
    shown = {r.get_attribute("data-capture") for r in css(chrome, "#captures tbody tr")}
    assert shown == set(b.captures.values())
    assert not shown & set(a.captures.values()) and "anna" not in chrome.page_source

    chrome.get(f"{server.url}/ui/captures/{a.captures['before-0']}")
    assert "another study" in chrome.find_element(By.CSS_SELECTOR, ".error").text
    for path in (
        f"/ui/captures/{a.captures['before-0']}/overlay.png",
        f"/ui/captures/{a.captures['before-0']}/depth.png",
    ):
        status = chrome.execute_async_script(
            "fetch(arguments[0]).then(r => arguments[1](r.status));", server.url + path
        )
        assert status == 403, path
    chrome.get(f"{server.url}/ui/meals/{a.meals[0]}")
    assert "no capture of meal" in chrome.find_element(By.CSS_SELECTOR, ".error").text
    chrome.get(f"{server.url}/ui/participants/{a.participant}")
    assert css(chrome, "svg.plot rect.plot-bar") == [] and "No meals in this period" in chrome.page_source
    exported = chrome.execute_async_script(
        "fetch(arguments[0]).then(r => r.text()).then(arguments[1]);",
        f"{server.url}/ui/export/results.csv?participant_id={a.participant}",
    )
    assert exported.strip().count("\n") == 0 and exported.startswith("capture,")  # the header only
    chrome.get(f"{server.url}/ui/captures?study_id={a.study_id}")  # a researcher cannot widen its scope
    assert set(r.get_attribute("data-capture") for r in css(chrome, "#captures tbody tr")) == set(b.captures.values())


@pytest.mark.parametrize("width", [390])
def test_readable_at_phone_width(live, chrome, shots, width):
    server, a, _ = live
    sign_in(chrome, server, a.researcher)
    chrome.set_window_size(width, 900)
    try:
        for name, path in (
            ("captures-phone", "/ui/captures"),
            ("capture-phone", f"/ui/captures/{a.captures['before-0']}"),
        ):
            chrome.get(server.url + path)
            overflow = chrome.execute_script(
                "return document.documentElement.scrollWidth - document.documentElement.clientWidth"
            )
            wide = chrome.execute_script(
                "const w = document.documentElement.clientWidth;"
                "return [...document.querySelectorAll('body *')].filter(e => e.getBoundingClientRect().right > w + 1)"
                ".filter(e => !e.closest('.scroll')).slice(0, 5).map(e => e.tagName + '.' + e.className);"
            )
            assert overflow <= 0, f"{path} scrolls sideways by {overflow} px at {width} px: {wide}"
            shoot(chrome, shots, name)
    finally:
        chrome.set_window_size(1280, 1000)
