"""The self-contained HTML page: its tables in their frames, its contents list, its links to
the other boards, its embedded plots, escaped text, nothing external."""

import base64
import re
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest

from leaderboard.aggregate import collect
from leaderboard.boards import (
    ALL_RUNS,
    NAV_END,
    NAV_START,
    PROTOCOL,
    Board,
    layout_boards,
    navigation,
    read_board,
    refresh_navigation,
)
from leaderboard.html import SORT_SCRIPT, html_page
from leaderboard.plots import episode_curve, step_curve
from leaderboard.render import Table, TaskSection
from suite.runner import resolve, task_to_dict
from suite.store import ResultsStore, RunKey
from suite.types import EpisodeRecord
from tests.leaderboard.stores import TINY_PROTOCOL

CURVE_FILES = [f"learning_curves_nav2d_{series}.png" for series in ("sr", "vr", "return", "cost")]


class _Elements(HTMLParser):
    """Every start tag with its attributes, the page's text, and each script's text."""

    def __init__(self):
        super().__init__()
        self.tags: list[tuple[str, dict]] = []
        self.text: list[str] = []
        self.scripts: list[str] = []
        self._in_script = False

    def handle_starttag(self, tag, attributes):
        self.tags.append((tag, dict(attributes)))
        self._in_script = tag == "script"

    def handle_endtag(self, tag):
        self._in_script = False

    def handle_data(self, data):
        (self.scripts if self._in_script else self.text).append(data)


def parse(page: str) -> _Elements:
    parser = _Elements()
    parser.feed(page)
    return parser


def ids(elements: _Elements) -> list[str]:
    return [attributes["id"] for _, attributes in elements.tags if "id" in attributes]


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
    # four learning curves, the bars, the Pareto figure, ds-ahp-sac's diagnostics
    assert len(images) == len(protocol_board.plots) == 7
    embedded = {base64.b64decode(src.removeprefix("data:image/png;base64,")) for src in images}
    assert embedded == {path.read_bytes() for path in protocol_board.plots}
    assert any(path.name == "diagnostics_nav2d_ds-ahp-sac.png" for path in protocol_board.plots)


def test_page_is_self_contained(protocol_board):
    page = protocol_board.html.read_text(encoding="utf-8")
    elements = parse(page)
    # Outside the base64 of the images (which may hold '//'), no URL, protocol-relative
    # reference or CSS url()/@import; the script included.
    outside_images = re.sub(r"data:image/png;base64,[A-Za-z0-9+/=]+", "", page)
    assert not re.search(r"https?:|//|url\(|@import|fetch\(|XMLHttpRequest", outside_images,
                         re.IGNORECASE)
    assert not [tag for tag, _ in elements.tags if tag in ("iframe", "object", "embed")]
    # One script, inline: the table sorter.
    scripts = [attributes for tag, attributes in elements.tags if tag == "script"]
    assert scripts == [{}] and elements.scripts == [SORT_SCRIPT]
    for tag, attributes in elements.tags:
        if "src" in attributes:
            assert attributes["src"].startswith("data:"), (tag, attributes["src"][:40])
        if "href" in attributes:
            href = attributes["href"]
            # data: (the icon), a part of the page, or another board's page beside it.
            assert href.startswith(("data:", "#")) or _relative_page(href), (tag, href)
    assert "<style>" in page


def _relative_page(href: str) -> bool:
    return not re.match(r"[a-z]+:|/", href) and href.endswith("index.html")


def test_every_table_is_in_a_frame_with_its_caption_above(protocol_board):
    page = protocol_board.html.read_text(encoding="utf-8")
    elements = parse(page)
    frames = [attributes for tag, attributes in elements.tags
              if attributes.get("class") == "table-scroll"]
    tables = [attributes["id"] for tag, attributes in elements.tags if tag == "table"]
    assert len(frames) == len(tables) == 4
    for frame in frames:
        # A region that can be scrolled by keyboard, named by the caption above it.
        assert frame["role"] == "region" and frame["tabindex"] == "0"
        assert frame.get("aria-labelledby", "").startswith("caption-") or frame.get("aria-label")
    for table_id in tables:
        assert re.search(rf'<div class="table-scroll"[^>]*><table id="{table_id}">', page)
    # The caption is outside the table: it wraps at the page's width, not the table's.
    assert "<caption>" not in page
    assert '<p class="table-caption" id="caption-headline-nav2d">Headline metrics' in page
    # The first column is pinned and opaque; the frame scrolls.
    style = page.split("<style>")[1].split("</style>")[0]
    assert re.search(r"\.table-scroll \{[^}]*overflow-x: auto", style)
    pinned = re.search(r"th:first-child, td:first-child \{([^}]*)\}", style).group(1)
    assert "position: sticky" in pinned and "left: 0" in pinned
    assert re.search(r"th, td \{[^}]*background: #fff", style)


def test_contents_list_links_every_part_of_the_page(protocol_board):
    page = protocol_board.html.read_text(encoding="utf-8")
    elements = parse(page)
    contents = page.split('<nav class="contents"')[1].split("</nav>")[0]
    targets = re.findall(r'href="#([^"]+)"', contents)
    assert targets == [
        "task-nav2d", "summary-nav2d", "headline-nav2d", "ranking-nav2d", "multiplier-nav2d",
        "findings-nav2d", "curves-nav2d", "bars-nav2d", "pareto-nav2d", "training-diagnostics",
    ]
    page_ids = ids(elements)
    assert len(page_ids) == len(set(page_ids))  # no id twice
    assert set(targets) <= set(page_ids)
    # Every link into the page reaches an element.
    for tag, attributes in elements.tags:
        if attributes.get("href", "").startswith("#"):
            assert attributes["href"][1:] in page_ids, attributes["href"]
    # The contents come before the first section.
    assert page.index('<nav class="contents"') < page.index('<section id="task-nav2d">')


def test_figures_one_per_metric_grouped_under_their_headings(protocol_board):
    folder = protocol_board.html.parent
    for name in CURVE_FILES:
        path = folder / name
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 10_000
    assert not (folder / "learning_curves_nav2d.png").exists()  # no crowded four-panel figure
    page = protocol_board.html.read_text(encoding="utf-8")
    section = page.split('<section id="task-nav2d">')[1].split("</section>")[0]
    curves = section.split('<h3 id="curves-nav2d">Learning curves</h3>')[1].split("<h3")[0]
    assert re.findall(r'<figure id="figure-([^"]+)">', curves) == [
        name.removesuffix(".png") for name in CURVE_FILES
    ]
    assert "SR (success rate): against episodes (left) and environment steps (right)." in curves
    assert '<figure id="figure-headline_nav2d">' in section.split('id="bars-nav2d"')[1]
    assert '<figure id="figure-pareto_nav2d">' in section.split('id="pareto-nav2d"')[1]


def test_step_curve_averages_seeds_on_a_common_step_grid(tmp_path):
    spec = task_to_dict(resolve(TINY_PROTOCOL.jobs()[0]).task)
    with ResultsStore.open(tmp_path / "r.db") as store:
        # seed 0: episodes of 10, 10, 10 steps; seed 1: 20, 5, 5. Both end at step 30.
        for seed, lengths, successes in [(0, (10, 10, 10), (0, 1, 1)), (1, (20, 5, 5), (1, 0, 1))]:
            key = RunKey("nav2d", "sac", "default", "hash01", seed)
            run_id = store.start_run(key, episodes_budget=3, config={}, task_spec=spec,
                                     code_version="test")
            episodes = [
                EpisodeRecord(index, 0.0, 0.0, length, 0, bool(success), 0,
                              int(np.sum(lengths[:index + 1])))
                for index, (length, success) in enumerate(zip(lengths, successes))
            ]
            store.finish_run(run_id, episodes, [{}] * 3, wall_seconds=1.0, env_steps=30)
        (row,) = collect(store)
    # Trailing means (20-episode window: here the running mean): seed 0 0, 1/2, 2/3 at steps
    # 10, 20, 30; seed 1 1, 1/2, 2/3 at steps 20, 25, 30. The grid starts where both have
    # finished an episode (step 20) and ends where both stop (30); each seed's value is that
    # of the last episode it had finished by then.
    curve = step_curve(row, "success", points=3)
    assert curve.x.tolist() == [20.0, 25.0, 30.0]
    assert curve.mean.tolist() == pytest.approx([0.75, 0.5, 2 / 3])
    assert curve.std.tolist() == pytest.approx([np.std([0.5, 1], ddof=1), 0.0, 0.0])
    by_episode = episode_curve(row, "success")
    assert by_episode.x.tolist() == [1.0, 2.0, 3.0]
    assert by_episode.mean.tolist() == pytest.approx([0.5, 0.5, 2 / 3])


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
    assert [tag for tag, _ in elements.tags if tag in ("b", "i", "y", "runs")] == []
    assert [tag for tag, _ in elements.tags if tag == "script"] == ["script"]  # the sorter only
    assert "&lt;script&gt;alert(1)&lt;/script&gt;" in page and "a&amp;b" in page
    assert "<title>T &lt;1&gt;</title>" in page and "1 of 2 &lt;runs&gt;" in page


def test_boards_of_a_layout_link_each_other_whatever_the_order_written(board_layout):
    all_runs, protocol = board_layout
    root = all_runs.html.parent
    assert protocol.html.parent == root / "tiny"
    assert read_board(root) == Board(root, ALL_RUNS, "Leaderboard")
    assert read_board(root / "tiny") == Board(root / "tiny", PROTOCOL, "Protocol tiny")
    links = {}
    for path in (all_runs.html, protocol.html):
        links[path] = board_links(path)
        for href in links[path]:
            assert (path.parent / href).resolve().is_file(), (path, href)
        assert _navigation(path).count('aria-current="page"') == 1
    # The protocol board was written first: writing the all-runs board added its link.
    assert links[all_runs.html] == ["tiny/index.html"]
    assert links[protocol.html] == ["../index.html"]


def _navigation(path: Path) -> str:
    return path.read_text(encoding="utf-8").split(NAV_START)[1].split(NAV_END)[0]


def board_links(path: Path) -> list[str]:
    """The hrefs of a page's links to other boards."""
    return re.findall(r'href="([^"]+)"', _navigation(path))


def _page(directory: Path, kind: str | None, title: str) -> Path:
    """A board's page, as build writes it (navigation included), without its tables."""
    directory.mkdir(parents=True, exist_ok=True)
    board = Board(directory, kind or PROTOCOL, title)
    page = html_page(title=title, intro=[], sections=[], figures={}, board_kind=kind,
                     navigation=navigation(board, layout_boards(board)) if kind else "")
    (directory / "index.html").write_text(page, encoding="utf-8")
    return directory / "index.html"


def test_only_suite_boards_are_linked_and_rewritten(tmp_path):
    root = tmp_path / "boards"
    alone = _page(root, ALL_RUNS, "Leaderboard")
    assert "no other board beside this one" in alone.read_text(encoding="utf-8")
    # Not boards: a hand-written page, one without the suite's marker, a folder with no page.
    foreign = root / "notes" / "index.html"
    foreign.parent.mkdir(parents=True)
    foreign.write_text(f"<html>{NAV_START}mine{NAV_END}</html>", encoding="utf-8")
    _page(root / "old", None, "Protocol old")
    (root / "empty").mkdir()
    untouched = {path: path.read_text(encoding="utf-8")
                 for path in (foreign, root / "old" / "index.html")}
    # A protocol board written later: both pages link each other, nothing else is linked.
    main = _page(root / "main", PROTOCOL, "Protocol main")
    board = Board(root / "main", PROTOCOL, "Protocol main")
    boards = layout_boards(board)
    assert [entry.label for entry in boards] == ["all runs", "main"]
    assert refresh_navigation(board, boards) == [alone]
    assert refresh_navigation(board, boards) == []  # already up to date: not rewritten
    assert board_links(alone) == ["main/index.html"] and board_links(main) == ["../index.html"]
    for path, text in untouched.items():
        assert path.read_text(encoding="utf-8") == text
    # A third board: the navigation of each lists all three, the current one unlinked.
    ablation = _page(root / "ablation", PROTOCOL, "Protocol ablation")
    third = Board(root / "ablation", PROTOCOL, "Protocol ablation")
    assert sorted(refresh_navigation(third, layout_boards(third))) == sorted([alone, main])
    expected = {
        alone: ["ablation/index.html", "main/index.html"],
        main: ["../index.html", "../ablation/index.html"],
        ablation: ["../index.html", "../main/index.html"],
    }
    for path, hrefs in expected.items():
        assert board_links(path) == hrefs, path
        assert all((path.parent / href).is_file() for href in hrefs)


def test_a_board_written_to_a_relative_folder_finds_its_layout(tmp_path, monkeypatch):
    root = tmp_path / "boards"
    alone = _page(root, ALL_RUNS, "Leaderboard")
    (root / "main").mkdir()
    monkeypatch.chdir(root / "main")  # suite leaderboard --protocol main --out .
    board = Board(Path("."), PROTOCOL, "Protocol main")
    boards = layout_boards(board)
    assert [entry.label for entry in boards] == ["all runs", "main"]
    assert re.findall(r'href="([^"]+)"', navigation(board, boards)) == ["../index.html"]
    _page(Path("."), PROTOCOL, "Protocol main")
    assert refresh_navigation(board, layout_boards(board)) == [alone]
    assert board_links(alone) == ["main/index.html"]
