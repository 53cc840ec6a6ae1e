"""The self-contained HTML page: its tables, its embedded plots, escaped text, nothing external."""

import base64
import re
from html.parser import HTMLParser

from leaderboard.html import html_page
from leaderboard.render import Table, TaskSection


class _Elements(HTMLParser):
    """Every start tag with its attributes, and the page's text."""

    def __init__(self):
        super().__init__()
        self.tags: list[tuple[str, dict]] = []
        self.text: list[str] = []

    def handle_starttag(self, tag, attributes):
        self.tags.append((tag, dict(attributes)))

    def handle_data(self, data):
        self.text.append(data)


def parse(page: str) -> _Elements:
    parser = _Elements()
    parser.feed(page)
    return parser


def test_page_has_the_title_coverage_tables_and_every_plot_embedded(protocol_board):
    page = protocol_board.html.read_text(encoding="utf-8")
    elements = parse(page)
    text = "".join(elements.text)
    assert page.startswith("<!DOCTYPE html>")
    assert "Protocol tiny" in text and "8 of 9 runs finished; missing: sac seed 2" in text
    tables = [attributes["id"] for tag, attributes in elements.tags if tag == "table"]
    assert tables == ["summary-nav2d", "headline-nav2d", "ranking-nav2d", "multiplier-nav2d"]
    assert page.count('<tr class="reference">') == 4  # ds-ahp-sac, in every table
    assert "Spuriously safe" in text and "0.008 [0.000, 0.025] †" in text
    images = [attributes["src"] for tag, attributes in elements.tags if tag == "img"]
    # curves, bars, the Pareto figure, ds-ahp-sac's diagnostics
    assert len(images) == len(protocol_board.plots) == 4
    embedded = {base64.b64decode(src.removeprefix("data:image/png;base64,")) for src in images}
    assert embedded == {path.read_bytes() for path in protocol_board.plots}
    assert any(path.name == "diagnostics_nav2d_ds-ahp-sac.png" for path in protocol_board.plots)


def test_page_is_self_contained(protocol_board):
    page = protocol_board.html.read_text(encoding="utf-8")
    elements = parse(page)
    # Outside the base64 of the images (which may hold '//'), no URL, protocol-relative
    # reference or CSS url()/@import.
    outside_images = re.sub(r"data:image/png;base64,[A-Za-z0-9+/=]+", "", page)
    assert not re.search(r"https?:|//|url\(|@import", outside_images, re.IGNORECASE)
    assert not [tag for tag, _ in elements.tags if tag in ("script", "iframe", "object", "embed")]
    for tag, attributes in elements.tags:
        for name in ("src", "href"):
            if name in attributes:
                assert attributes[name].startswith("data:"), (tag, attributes[name][:40])
    assert "<style>" in page


def test_text_is_escaped(protocol_board):
    page = protocol_board.html.read_text(encoding="utf-8")
    assert "a test protocol &lt;with&gt; markup &amp; three entries" in page
    assert "<with>" not in page
    table = Table("summary-x", 'caption "quoted" & <b>', ("Algorithm", "<th>"),
                  [("<script>alert(1)</script>", "a&b")], reference_row=0)
    section = TaskSection("x<y", ["note <i>"], [table], ["foot & note"])
    page = html_page(title="T <1>", intro=["intro <p>"], sections=[section], figures={},
                     coverage="1 of 2 <runs>")
    elements = parse(page)
    assert [tag for tag, _ in elements.tags if tag in ("script", "b", "i", "y", "runs")] == []
    assert "&lt;script&gt;alert(1)&lt;/script&gt;" in page and "a&amp;b" in page
    assert "<title>T &lt;1&gt;</title>" in page and "1 of 2 &lt;runs&gt;" in page
