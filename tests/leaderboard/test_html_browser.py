"""The HTML page in a real headless Chromium: it loads, shows its tables and draws every plot;
at 1400 px the page does not overflow, a wide table scrolls in its frame with its first column
in view, a click on a header sorts the rows, and the links to the other boards resolve.

Needs Debian's chromium and chromium-driver (CI installs them; `apt install
chromium chromium-driver`); skipped where /usr/bin/chromedriver is absent.
"""

import re
from pathlib import Path
from urllib.parse import unquote, urlparse

import pytest

CHROMEDRIVER = Path("/usr/bin/chromedriver")
CHROMIUM = "/usr/bin/chromium"
WIDTH = 1400  # the window width the issue reported the board overflowing at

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
        f"--window-size={WIDTH},1000",
    ):
        options.add_argument(argument)
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(service=Service(str(CHROMEDRIVER)), options=options)
    driver.set_page_load_timeout(15)
    driver.set_window_size(WIDTH, 1000)
    try:
        yield driver
    finally:
        driver.quit()


def load(browser, path: Path) -> None:
    from selenium.webdriver.support.ui import WebDriverWait

    browser.get(path.resolve().as_uri())
    WebDriverWait(browser, 10).until(
        lambda driver: driver.execute_script("return document.readyState") == "complete"
    )


def no_severe_messages(browser) -> bool:
    severe = [entry for entry in browser.get_log("browser") if entry["level"] == "SEVERE"]
    return severe == []


def test_page_loads_shows_every_table_and_renders_every_plot(browser, protocol_board):
    from selenium.webdriver.common.by import By

    load(browser, protocol_board.html)
    assert browser.title == "Protocol tiny"
    for table_id in ("summary-nav2d", "headline-nav2d"):
        table = browser.find_element(By.ID, table_id)
        assert table.is_displayed(), table_id
        assert len(table.find_elements(By.CSS_SELECTOR, "tbody tr")) == 3
    images = browser.execute_script(
        "return Array.from(document.images, image =>"
        " [image.alt, image.complete, image.naturalWidth, image.naturalHeight]);"
    )
    assert len(images) == len(protocol_board.plots) == 7
    for alt, complete, width, height in images:
        assert complete and width > 0 and height > 0, (alt, complete, width, height)
    assert no_severe_messages(browser)


def test_at_1400_px_the_page_fits_and_a_wide_table_scrolls_in_its_frame(browser, protocol_board):
    load(browser, protocol_board.html)
    assert browser.execute_script("return window.innerWidth") == WIDTH
    page = browser.execute_script(
        "const root = document.documentElement;"
        " return [root.scrollWidth, root.clientWidth, document.body.scrollWidth];"
    )
    assert page[0] <= page[1], f"the page overflows sideways: {page}"
    # The summary table (15 columns) is wider than the page: its frame scrolls, not the page.
    frame = browser.execute_script(
        "const frame = document.getElementById('summary-nav2d').parentElement;"
        " frame.scrollIntoView();"
        " const before = frame.scrollLeft; frame.scrollLeft = frame.scrollWidth;"
        " return {cls: frame.className, overflow: getComputedStyle(frame).overflowX,"
        " client: frame.clientWidth, scroll: frame.scrollWidth, before: before,"
        " after: frame.scrollLeft, right: frame.getBoundingClientRect().right};"
    )
    assert frame["cls"] == "table-scroll" and frame["overflow"] == "auto"
    assert frame["scroll"] > frame["client"], frame
    assert frame["before"] == 0 and frame["after"] > 0, frame
    assert frame["right"] <= page[1]
    # Every other frame stays within the page too.
    rights = browser.execute_script(
        "return Array.from(document.querySelectorAll('.table-scroll'),"
        " frame => frame.getBoundingClientRect().right);"
    )
    assert max(rights) <= page[1]
    # Scrolled to its end, the first column is still where it was, on top and opaque.
    cells = browser.execute_script(
        "const table = document.getElementById('summary-nav2d');"
        " const frame = table.parentElement.getBoundingClientRect();"
        " return Array.from(table.rows, row => {"
        "   const cell = row.cells[0], box = cell.getBoundingClientRect();"
        "   const top = document.elementFromPoint(box.left + box.width / 2,"
        "                                         box.top + box.height / 2);"
        "   return {text: cell.textContent, left: box.left - frame.left,"
        "           onTop: cell === top || cell.contains(top),"
        "           position: getComputedStyle(cell).position,"
        "           background: getComputedStyle(cell).backgroundColor};"
        " });"
    )
    assert [cell["text"].rstrip() for cell in cells][:2] == ["Algorithm", "ds-ahp-sac"]
    for cell in cells:
        assert cell["position"] == "sticky" and 0 <= cell["left"] <= 2, cell
        assert cell["onTop"], cell
        assert cell["background"] not in ("rgba(0, 0, 0, 0)", "transparent"), cell
    assert no_severe_messages(browser)


def leading_number(text: str) -> float | None:
    match = re.match(r"<?\s*(-?\d+(?:\.\d+)?)", text)
    return float(match.group(1)) if match else None


def column(browser, table_id: str, index: int) -> list[str]:
    return browser.execute_script(
        "return Array.from(document.getElementById(arguments[0]).tBodies[0].rows,"
        " row => row.cells[arguments[1]].textContent);", table_id, index,
    )


def header_state(browser, table_id: str) -> list[tuple[str, str]]:
    """Per header cell: its aria-sort and the arrow drawn after its label."""
    return [tuple(state) for state in browser.execute_script(
        "return Array.from(document.getElementById(arguments[0]).tHead.rows[0].cells,"
        " cell => [cell.getAttribute('aria-sort'),"
        "          getComputedStyle(cell.querySelector('button'), '::after').content]);",
        table_id,
    )]


def click_header(browser, table_id: str, title: str) -> int:
    from selenium.webdriver.common.by import By

    headers = browser.find_elements(By.CSS_SELECTOR, f"#{table_id} thead th")
    index = next(i for i, header in enumerate(headers) if header.text.startswith(title))
    button = headers[index].find_element(By.TAG_NAME, "button")
    # In view, out from under the pinned first column: a real click, as a reader's.
    browser.execute_script("arguments[0].scrollIntoView({block: 'center', inline: 'center'});",
                           button)
    button.click()
    return index


def test_clicking_a_header_sorts_the_rows_and_shows_the_direction(browser, protocol_board):
    load(browser, protocol_board.html)
    table = "summary-nav2d"
    original = column(browser, table, 0)
    assert original == ["ds-ahp-sac", "sac", "random"]
    assert {state for state, _ in header_state(browser, table)} == {"none"}
    # SR '1.00 ± 0.00' style cells sort by their leading number.
    sr = click_header(browser, table, "SR")
    values = [leading_number(text) for text in column(browser, table, sr)]
    assert values == sorted(values) and column(browser, table, 0) == ["random", "sac",
                                                                      "ds-ahp-sac"]
    states = header_state(browser, table)
    assert states[sr] == ("ascending", '"\u00a0\u25b2"')
    assert all(state == "none" for i, (state, _) in enumerate(states) if i != sr)
    click_header(browser, table, "SR")
    values = [leading_number(text) for text in column(browser, table, sr)]
    assert values == sorted(values, reverse=True)
    assert header_state(browser, table)[sr] == ("descending", '"\u00a0\u25bc"')
    # Text columns sort as text.
    click_header(browser, table, "Algorithm")
    assert column(browser, table, 0) == ["ds-ahp-sac", "random", "sac"]
    # A feasible count sorts as its fraction, its '(3 idle)' aside: random's '3/3 (3 idle)'
    # ties ds-ahp-sac's '3/3' (the tie in table order) both ways; read as its leading 3,
    # it would head the descending order.
    feasible = click_header(browser, table, "Feasible")
    assert column(browser, table, feasible) == ["0/2", "3/3", "3/3 (3 idle)"]
    click_header(browser, table, "Feasible")
    assert column(browser, table, 0) == ["ds-ahp-sac", "random", "sac"]
    # Cells without a number ('ref' on the reference row, 'n/a' on a planner) go last, in
    # their table order, whichever the direction.
    headline = "headline-nav2d"
    p_column = click_header(browser, headline, "SR p")
    assert column(browser, headline, p_column)[1:] == ["ref", "n/a"]
    assert column(browser, headline, 0) == ["sac", "ds-ahp-sac", "random"]
    click_header(browser, headline, "SR p")
    assert column(browser, headline, 0) == ["sac", "ds-ahp-sac", "random"]
    # The reference row keeps its highlight wherever it goes.
    assert browser.execute_script(
        "return document.querySelector('#summary-nav2d tr.reference').cells[0].textContent"
    ) == "ds-ahp-sac"
    assert no_severe_messages(browser)


def test_links_resolve_to_existing_pages_and_parts(browser, board_layout):
    from selenium.webdriver.common.by import By

    all_runs, protocol = board_layout
    for page, other_title in ((all_runs.html, "Protocol tiny"), (protocol.html, "Leaderboard")):
        load(browser, page)
        links = browser.execute_script(
            "return Array.from(document.querySelectorAll('a[href]'),"
            " link => [link.getAttribute('href'), link.href]);"
        )
        assert links
        for href, url in links:
            if href.startswith("#"):
                assert browser.execute_script(
                    "return document.getElementById(arguments[0]) !== null;", href[1:]
                ), href
                continue
            parsed = urlparse(url)
            assert parsed.scheme == "file" and Path(unquote(parsed.path)).is_file(), url
        # The contents list and the boards' links are at the top, before any table.
        assert browser.execute_script(
            "const nav = document.querySelector('nav.contents'), table ="
            " document.querySelector('table');"
            " return !!(nav.compareDocumentPosition(table) & Node.DOCUMENT_POSITION_FOLLOWING);"
        )
        # Following the link to the other board opens it.
        board_link = browser.find_element(By.CSS_SELECTOR, "nav.boards a")
        board_link.click()
        assert browser.title == other_title
        assert no_severe_messages(browser)
