"""Fixtures of the browser tests: one live server seeded with two studies, and a headless
Chromium (Debian's chromium and chromedriver, driven by Selenium; nothing is downloaded).

Screenshots go to $FOODVOL_SCREENSHOTS_DIR when set (docs/screenshots/ is made that way,
docs/UI.md says how), else to a temp dir.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.server.ui.live import LiveServer, Study, seed, utc

CHROMIUM = "/usr/bin/chromium"
CHROMEDRIVER = "/usr/bin/chromedriver"


@pytest.fixture(scope="session")
def live(tmp_path_factory) -> Iterator[tuple[LiveServer, Study, Study]]:
    server = LiveServer(tmp_path_factory.mktemp("ui-live"))
    server.start()
    try:
        a = seed(server, Study("study-a", "anna", "ben"), 1, [utc(2026, 12, 7, 11, 30), utc(2026, 12, 8, 17, 45)])
        b = seed(server, Study("study-b", "carl", "dora"), 2, [utc(2026, 12, 8, 12, 0)], extras=False)
        yield server, a, b
    finally:
        server.stop()


@pytest.fixture(scope="session")
def downloads(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("ui-downloads")


@pytest.fixture(scope="session")
def shots(tmp_path_factory) -> Path:
    path = Path(os.environ.get("FOODVOL_SCREENSHOTS_DIR") or tmp_path_factory.mktemp("ui-screenshots"))
    path.mkdir(parents=True, exist_ok=True)
    return path


@pytest.fixture(scope="session")
def chrome(downloads) -> Iterator:
    for tool in (CHROMIUM, CHROMEDRIVER):
        # .ci/run installs both (apt-get install chromium chromium-driver): a missing one is a
        # broken machine, not a reason to skip.
        assert shutil.which(tool), f"{tool} is missing: apt-get install -y chromium chromium-driver"
    os.environ["SE_OFFLINE"] = "true"  # Selenium Manager must not fetch a browser or a driver
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for arg in (
        "--headless=new",
        "--no-sandbox",
        "--disable-dev-shm-usage",
        "--disable-gpu",
        "--window-size=1280,1000",
    ):
        options.add_argument(arg)
    options.add_argument("--lang=en-GB")
    options.add_experimental_option(
        "prefs", {"download.default_directory": str(downloads), "download.prompt_for_download": False}
    )
    driver = webdriver.Chrome(options=options, service=Service(executable_path=CHROMEDRIVER))
    driver.implicitly_wait(0)
    try:
        yield driver
    finally:
        driver.quit()
