"""The HTML page in a real headless Chromium: it loads, shows its tables and draws every plot.

Needs Debian's chromium and chromium-driver (CI installs them; `apt install
chromium chromium-driver`); skipped where /usr/bin/chromedriver is absent.
"""

from pathlib import Path

import pytest

CHROMEDRIVER = Path("/usr/bin/chromedriver")
CHROMIUM = "/usr/bin/chromium"

pytestmark = pytest.mark.skipif(
    not CHROMEDRIVER.exists(),
    reason=f"{CHROMEDRIVER} is absent: install chromium and chromium-driver (apt) to run it",
)


@pytest.fixture
def browser(tmp_path):
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for argument in (
        "--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
        "--disable-background-networking", "--disable-component-update", "--disable-sync",
        "--no-first-run", f"--user-data-dir={tmp_path / 'chromium-profile'}",
    ):
        options.add_argument(argument)
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(service=Service(str(CHROMEDRIVER)), options=options)
    driver.set_page_load_timeout(15)
    try:
        yield driver
    finally:
        driver.quit()


def test_page_loads_shows_every_table_and_renders_every_plot(browser, protocol_board):
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    browser.get(protocol_board.html.resolve().as_uri())
    WebDriverWait(browser, 10).until(
        lambda driver: driver.execute_script("return document.readyState") == "complete"
    )
    assert browser.title == "Protocol tiny"
    for table_id in ("summary-nav2d", "headline-nav2d"):
        table = browser.find_element(By.ID, table_id)
        assert table.is_displayed(), table_id
        assert len(table.find_elements(By.CSS_SELECTOR, "tbody tr")) == 3
    images = browser.execute_script(
        "return Array.from(document.images, image =>"
        " [image.alt, image.complete, image.naturalWidth, image.naturalHeight]);"
    )
    assert len(images) == len(protocol_board.plots) == 4
    for alt, complete, width, height in images:
        assert complete and width > 0 and height > 0, (alt, complete, width, height)
    severe = [entry for entry in browser.get_log("browser") if entry["level"] == "SEVERE"]
    assert severe == []
