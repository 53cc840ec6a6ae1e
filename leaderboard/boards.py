"""Links between the boards of one folder: the all-runs board and each protocol's board.

The layout (the committed boards in ``leaderboard/results/`` follow it):

    ROOT/index.html      the all-runs board   suite leaderboard --out ROOT
    ROOT/P/index.html    a protocol's board   suite leaderboard --protocol P --out ROOT/P
    ROOT/cross-engine/   the cross-engine view suite leaderboard --cross-engine --out ROOT/cross-engine

A board's page links only to boards that exist: an ``index.html`` in that place
that was written by the suite (it carries a ``<meta name="suite-board">`` saying
which kind of board it is). Pages written elsewhere, by hand or by an older suite,
are never linked and never touched. So that every board links to every other
whatever order they are written in, writing a board also rewrites the list of
links in the other boards of its layout, and nothing else in their pages: the
part between ``NAV_START`` and ``NAV_END``. A board's own folder decides its
layout: an all-runs board is the root of its folder, a protocol board's root is
its folder's parent. Links are relative (``main/index.html``, ``../index.html``,
``../ablation/index.html``), so a copied or committed layout keeps them working.
"""

from __future__ import annotations

import os
import re
from collections.abc import Sequence
from dataclasses import dataclass
from html import escape, unescape
from pathlib import Path

ALL_RUNS = "all-runs"
PROTOCOL = "protocol"
CROSS_ENGINE = "cross-engine"  # a subfolder of the root, as a protocol's board
SUBFOLDER_KINDS = (PROTOCOL, CROSS_ENGINE)
# <meta name="suite-board" content="all-runs" | "protocol" | "cross-engine">
BOARD_META = "suite-board"
NAV_START = "<!-- boards -->"
NAV_END = "<!-- /boards -->"
PAGE = "index.html"
# Enough of a page to hold its <head>: the marker and the title are near its top.
HEAD_CHARACTERS = 4096
_META = re.compile(r'<meta name="suite-board" content="([a-z-]+)">')
_TITLE = re.compile(r"<title>(.*?)</title>", re.DOTALL)


@dataclass(frozen=True)
class Board:
    """One board of a layout: its folder, its kind (ALL_RUNS, PROTOCOL or CROSS_ENGINE)
    and its title."""

    directory: Path
    kind: str
    title: str

    @property
    def page(self) -> Path:
        return self.directory / PAGE

    @property
    def root(self) -> Path:
        """The layout's root: the all-runs board's folder, a protocol board's parent (of
        the absolute path: the parent of '.' is not '.')."""
        directory = self.directory.resolve()
        return directory if self.kind == ALL_RUNS else directory.parent

    @property
    def label(self) -> str:
        """How the other boards name it: 'all runs', or a subfolder board's folder name."""
        return "all runs" if self.kind == ALL_RUNS else self.directory.resolve().name


def meta_tag(kind: str) -> str:
    return f'<meta name="{BOARD_META}" content="{escape(kind)}">'


def read_board(directory: Path) -> Board | None:
    """The board whose page is ``directory/index.html``; None where there is no page there
    or it was not written by the suite's leaderboard."""
    try:
        with (directory / PAGE).open(encoding="utf-8", errors="replace") as page:
            head = page.read(HEAD_CHARACTERS)
    except OSError:
        return None
    kind = _META.search(head)
    if kind is None or kind.group(1) not in (ALL_RUNS, *SUBFOLDER_KINDS):
        return None
    title = _TITLE.search(head)
    return Board(directory, kind.group(1), unescape(title.group(1)) if title else "")


def layout_boards(current: Board) -> list[Board]:
    """The boards of ``current``'s layout, ``current`` among them (its page may not be
    written yet): the all-runs board first, then the protocol boards by folder name."""
    root = current.root
    found: dict[Path, Board] = {current.directory.resolve(): current}
    candidates = [root, *sorted(_subdirectories(root), key=lambda path: path.name)]
    for directory in candidates:
        key = directory.resolve()
        if key in found:
            continue
        board = read_board(directory)
        # The root holds the all-runs board, its subfolders the protocol boards and the
        # cross-engine view.
        if board is not None and (
            board.kind == ALL_RUNS if directory == root else board.kind in SUBFOLDER_KINDS
        ):
            found[key] = board
    return sorted(found.values(), key=lambda board: (board.kind != ALL_RUNS, board.label))


def navigation(current: Board, boards: Sequence[Board]) -> str:
    """The list of links to the other boards, between NAV_START and NAV_END; the current
    board named, not linked."""
    items = []
    for board in boards:
        if board.directory.resolve() == current.directory.resolve():
            items.append(f'<li><strong aria-current="page">{escape(board.label)}</strong></li>')
            continue
        href = Path(os.path.relpath(board.page, current.directory)).as_posix()
        items.append(
            f'<li><a href="{escape(href)}" title="{escape(board.title)}">'
            f"{escape(board.label)}</a></li>"
        )
    others = len(boards) > 1
    text = (
        '<nav class="boards" aria-label="Boards">Boards: <ul>' + "".join(items) + "</ul>"
        + ("" if others else " (no other board beside this one)")
        + "</nav>"
    )
    return f"{NAV_START}{text}{NAV_END}"


def refresh_navigation(current: Board, boards: Sequence[Board]) -> list[Path]:
    """Rewrite the list of links in every other board of ``boards`` (its part between
    NAV_START and NAV_END, nothing else), so that each links to ``current`` too; returns
    the pages rewritten. A page that cannot be read or written is left as it is."""
    rewritten = []
    for board in boards:
        if board.directory.resolve() == current.directory.resolve():
            continue
        try:
            text = board.page.read_text(encoding="utf-8")
        except OSError:
            continue
        start, end = text.find(NAV_START), text.find(NAV_END)
        if start < 0 or end < start:
            continue
        updated = text[:start] + navigation(board, boards) + text[end + len(NAV_END):]
        if updated == text:
            continue
        try:
            board.page.write_text(updated, encoding="utf-8")
        except OSError:
            continue
        rewritten.append(board.page)
    return rewritten


def _subdirectories(root: Path) -> list[Path]:
    try:
        return [path for path in root.iterdir() if path.is_dir()]
    except OSError:
        return []
