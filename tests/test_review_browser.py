"""The review page in a real headless Chromium: click accept / reject, save, read the decisions file back.

Needs Debian's ``chromium`` and ``chromium-driver`` (skipped, with the reason, when they are absent) and the
``selenium`` package of the ``dev`` extra (imported plainly: a missing package is a broken install, not a skip).
"""

from __future__ import annotations

import shutil
import sys
import threading
from pathlib import Path

import pytest
from selenium import webdriver
from selenium.webdriver.chrome.service import Service
from selenium.webdriver.common.by import By
from selenium.webdriver.support import expected_conditions as ec
from selenium.webdriver.support.ui import WebDriverWait

sys.path.insert(0, str(Path(__file__).parent))
from test_validation import build_scene  # noqa: E402  (the synthetic scene builder lives there)

from histscene.review import accepted_ids  # noqa: E402
from histscene.review import decisions as dec  # noqa: E402
from histscene.review.server import make_server  # noqa: E402
from histscene.review.validation import ValidateConfig, validate_poses  # noqa: E402

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMEDRIVER = shutil.which("chromedriver")
pytestmark = pytest.mark.skipif(
    not (CHROMIUM and CHROMEDRIVER),
    reason="chromium / chromedriver absent (apt-get install -y chromium chromium-driver)",
)


@pytest.fixture
def browser(tmp_path):
    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                "--disable-component-update", "--disable-sync", "--no-first-run", "--disable-dev-shm-usage",
                f"--user-data-dir={tmp_path / 'chromium-profile'}", "--window-size=1200,900"):  # fmt: skip
        opts.add_argument(arg)
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=opts)
    driver.set_page_load_timeout(30)
    try:
        yield driver
    finally:
        driver.quit()


@pytest.fixture
def served(tmp_path):
    layout = build_scene(tmp_path / "root")
    validate_poses(layout, config=ValidateConfig(modern_sample=2))
    server = make_server(layout, port=0)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield layout, f"http://127.0.0.1:{server.server_address[1]}/"
    finally:
        server.shutdown()
        server.server_close()


def _click(browser, css: str) -> None:
    """Scroll the element to the middle of the window (clear of the sticky header) and click it."""
    el = browser.find_element(By.CSS_SELECTOR, css)
    browser.execute_script("arguments[0].scrollIntoView({block: 'center'})", el)
    el.click()


def test_click_save_and_read_back(browser, served):
    layout, url = served
    before = dec.load(layout)["decisions"]
    assert before["demo-h001"]["by"] == "prescreen"
    browser.get(url)
    wait = WebDriverWait(browser, 15)
    wait.until(ec.presence_of_element_located((By.ID, "card-demo-h000")))
    # the overlays load through the server
    img = browser.find_element(By.CSS_SELECTOR, "#card-demo-h000 img")
    wait.until(lambda d: d.execute_script("return arguments[0].complete && arguments[0].naturalWidth", img))
    _click(browser, '#card-demo-h000 button[data-decision="reject"]')
    _click(browser, '#card-demo-h003 button[data-decision="accept"]')
    assert "reject" in browser.find_element(By.ID, "card-demo-h000").get_attribute("class")
    _click(browser, "#save")
    wait.until(ec.text_to_be_present_in_element((By.ID, "status"), "saved 2 decision(s)"))

    after = dec.load(layout)["decisions"]
    assert after["demo-h000"]["decision"] == "reject" and after["demo-h000"]["by"] == "person"
    assert after["demo-h003"]["decision"] == "accept" and after["demo-h003"]["by"] == "person"
    assert after["demo-h001"] == before["demo-h001"]  # untouched decisions are kept as they were
    acc = accepted_ids(layout)
    assert "demo-h003" in acc and "demo-h000" not in acc
    assert accepted_ids(layout, require_person=True) == ["demo-h003"]

    # a reload shows the saved state
    browser.refresh()
    wait.until(ec.presence_of_element_located((By.ID, "card-demo-h003")))
    assert "accept by person" in browser.find_element(By.CSS_SELECTOR, "#card-demo-h003 .decision-text").text

    # a decisions file broken by hand: the page says so and the file is kept byte for byte
    broken = layout.decisions.read_text().replace('"person"', '"someone"', 1)
    layout.decisions.write_text(broken)
    _click(browser, '#card-demo-h001 button[data-decision="reject"]')
    _click(browser, "#save")
    wait.until(ec.text_to_be_present_in_element((By.ID, "status"), "not saved"))
    assert "someone" in browser.find_element(By.ID, "status").text
    assert layout.decisions.read_text() == broken
