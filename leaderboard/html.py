"""The leaderboard as one self-contained HTML page.

Everything is inside the file: the CSS and the one short script inline, every
PNG as a base64 data URI, not one external resource, so the page can be mailed,
attached to CI artefacts or opened offline and shows the same thing. Its only
links are to its own parts (the contents list) and to the other boards of its
layout (``leaderboard.boards``). All text is HTML-escaped. The tables are the
same :class:`~leaderboard.render.Table` cells as the Markdown.

Each table sits in its own frame: where it is wider than the page, the frame
scrolls sideways and the page does not, and its first column (the row's name)
stays in view. A click on a column's header sorts the rows by it (the inline
script, :data:`SORT_SCRIPT`); without scripts the page is the same, unsorted.
"""

from __future__ import annotations

import base64
import re
from collections.abc import Mapping, Sequence
from html import escape
from pathlib import Path

from leaderboard.boards import meta_tag
from leaderboard.plots import CURVE_SERIES
from leaderboard.render import FINDINGS_HEADING, Table, TaskSection

STYLE = r"""
body { font-family: system-ui, sans-serif; margin: 1.5rem auto; max-width: 1280px;
       padding: 0 1rem; color: #1a1a1a; line-height: 1.45; }
h1 { margin: 0.8rem 0 0.3rem; }
h3 { margin-top: 1.6rem; }
section { margin-top: 2.2rem; }
.coverage { font-weight: 600; }
nav ul { display: inline; margin: 0; padding: 0; list-style: none; }
nav ul li { display: inline; }
nav ul li + li::before { content: " \00b7  "; color: #888; }
nav.boards { font-size: 0.9rem; padding: 0.35rem 0.6rem; background: #f3f5f7;
             border: 1px solid #dde2e7; border-radius: 4px; }
nav.contents { font-size: 0.92rem; margin: 1rem 0; padding: 0.5rem 0.9rem;
               border-left: 3px solid #dde2e7; }
nav.contents h2 { font-size: 1rem; margin: 0; }
nav.contents ol { margin: 0.3rem 0 0; padding-left: 1.3rem; }
nav.contents ol ul { font-size: 0.86rem; }
nav.contents ol ul::before { content: ": "; }
.table-caption { font-size: 0.88rem; color: #444; margin: 0.9rem 0 0.25rem; }
.table-scroll { overflow-x: auto; width: fit-content; max-width: 100%;
                margin: 0.4rem 0 1.3rem; border: 1px solid #c8c8c8; }
table { border-collapse: separate; border-spacing: 0; font-size: 0.88rem; }
th, td { padding: 0.25rem 0.5rem; text-align: right; white-space: nowrap; background: #fff;
         border-right: 1px solid #ddd; border-bottom: 1px solid #ddd; }
th { background: #f1f1f1; vertical-align: bottom; white-space: normal; min-width: 3.5em;
     max-width: 9em; }
tr > :last-child { border-right: 0; }
tbody tr:last-child > * { border-bottom: 0; }
th:first-child, td:first-child { position: sticky; left: 0; z-index: 1; text-align: left;
                                 border-right: 1px solid #999; }
th:first-child { z-index: 2; }
tr.reference td { background: #fff6d8; font-weight: 600; }
th button { font: inherit; font-weight: 600; color: inherit; background: none; border: 0;
            padding: 0; cursor: pointer; text-align: inherit; }
th button::after { content: "\00a0\2195"; color: #999; font-weight: 400; }
th[aria-sort="ascending"] button::after { content: "\00a0\25b2"; color: #1a1a1a; }
th[aria-sort="descending"] button::after { content: "\00a0\25bc"; color: #1a1a1a; }
th button:focus-visible, .table-scroll:focus-visible { outline: 2px solid #3a6ea5; }
.footnote { font-size: 0.85rem; color: #444; }
figure { margin: 1rem 0; }
img { max-width: 100%; height: auto; border: 1px solid #e3e3e3; }
figcaption { font-size: 0.8rem; color: #666; }
"""

# Sorts a table by the column whose header is clicked; a second click reverses it. A cell
# is read as the number it starts with ('0.85 ± 0.04' as 0.85, '7/10' and '7/10 (2 idle)'
# as 0.7, '<0.001' just below 0.001); a column with no such cell is sorted as text. Cells
# without a number ('n/a', '—', 'never (0/5)', 'ref') go last either way; ties keep the
# table's order.
# No '//' in it: the page test reads any as an external reference.
SORT_SCRIPT = r"""
(function () {
  "use strict";
  function sortKey(text) {
    var fraction = /^(\d+)\/(\d+)(?:\s|$)/.exec(text);
    if (fraction) {
      return Number(fraction[2]) > 0 ? Number(fraction[1]) / Number(fraction[2]) : null;
    }
    var number = /^(<\s*)?([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)/.exec(text);
    if (!number) {
      return null;
    }
    var value = Number(number[2]);
    return number[1] ? value - Math.abs(value) * 1e-9 : value;
  }
  function sortTable(table, column, header) {
    var body = table.tBodies[0];
    var ascending = header.getAttribute("aria-sort") !== "ascending";
    var entries = Array.prototype.map.call(body.rows, function (row) {
      var cell = row.cells[column];
      var text = cell ? cell.textContent.trim() : "";
      return {row: row, text: text, number: sortKey(text), order: Number(row.dataset.order)};
    });
    var numeric = entries.some(function (entry) { return entry.number !== null; });
    entries.forEach(function (entry) {
      entry.missing = numeric ? entry.number === null
        : entry.text === "" || entry.text === "\u2014";
    });
    var sign = ascending ? 1 : -1;
    entries.sort(function (a, b) {
      if (a.missing !== b.missing) {
        return a.missing ? 1 : -1;
      }
      var order = 0;
      if (!a.missing) {
        order = numeric ? a.number - b.number
          : a.text.localeCompare(b.text, undefined, {numeric: true});
      }
      return order !== 0 ? sign * order : a.order - b.order;
    });
    entries.forEach(function (entry) { body.appendChild(entry.row); });
    Array.prototype.forEach.call(header.parentNode.cells, function (cell) {
      cell.setAttribute("aria-sort",
        cell === header ? (ascending ? "ascending" : "descending") : "none");
    });
  }
  document.querySelectorAll(".table-scroll > table").forEach(function (table) {
    if (!table.tHead || !table.tBodies.length) {
      return;
    }
    Array.prototype.forEach.call(table.tBodies[0].rows, function (row, index) {
      row.dataset.order = String(index);
    });
    Array.prototype.forEach.call(table.tHead.rows[0].cells, function (header) {
      var button = document.createElement("button");
      button.type = "button";
      button.title = "Sort by this column";
      while (header.firstChild) {
        button.appendChild(header.firstChild);
      }
      header.appendChild(button);
      header.setAttribute("aria-sort", "none");
      button.addEventListener("click", function () {
        sortTable(table, header.cellIndex, header);
      });
    });
  });
})();
"""

# How the contents list names a table, by its id's prefix (Table.id is 'summary-nav2d').
TABLE_NAMES = {
    "summary": "mean ± std",
    "headline": "headline (IQM, CI, p)",
    "ranking": "feasible ranking",
    "multiplier": "multiplier λ",
}
# A section's figures, by their file name's prefix: (prefix, id prefix, heading, the
# contents list's name).
FIGURE_KINDS = (
    ("learning_curves_", "curves", "Learning curves", "learning curves"),
    ("headline_", "bars", "Headline metrics, as bars", "headline bars"),
    ("pareto_", "pareto", "Cost against reward", "cost against reward"),
)
OTHER_FIGURES = ("", "figures", "Figures", "figures")
FIGURE_CAPTIONS = {
    "bars": "Per headline metric, each row's IQM over seeds with its 95% bootstrap CI; "
            "the reference hatched.",
    "pareto": "Each seed's final-window episode cost against SR and return, and each row's "
              "mean, across the task's budgets (vertical lines).",
}
CURVE_TITLES = {file_key: title for _, file_key, title in CURVE_SERIES}
CONTENTS_HEADING = "Contents"


def html_page(
    *,
    title: str,
    intro: Sequence[str],
    sections: Sequence[TaskSection],
    figures: Mapping[str, Sequence[Path]],
    appendix: Sequence[tuple[str, Sequence[Path]]] = (),
    coverage: str | None = None,
    board_kind: str | None = None,
    navigation: str = "",
) -> str:
    """The page: the links to the other boards (``navigation``, from
    ``leaderboard.boards``), title, intro paragraphs, the coverage line, the contents, per
    section (a task at one budget) its notes, tables, footnotes, findings and
    ``figures[section.key]`` grouped by kind, then each (heading, PNGs) of ``appendix``.
    ``board_kind`` ('all-runs', 'protocol', 'cross-engine') marks the page as a board of a
    layout."""
    appendix = [(heading, paths) for heading, paths in appendix if paths]
    body = [navigation] if navigation else []
    body.append(f"<h1>{escape(title)}</h1>")
    body += [f"<p>{escape(paragraph)}</p>" for paragraph in intro]
    if coverage is not None:
        body.append(f'<p class="coverage">{escape(coverage)}</p>')
    body.append(contents(sections, figures, appendix))
    for section in sections:
        key = section.key
        body.append(f'<section id="task-{escape(key)}">')
        body.append(f"<h2>{escape(section.heading)}</h2>")
        body += [f"<p>{escape(note)}</p>" for note in section.notes]
        body += [html_table(table, f"{section.heading}: {_table_name(table, key)}")
                 for table in section.tables]
        body += [f'<p class="footnote">{escape(note)}</p>' for note in section.footnotes]
        if section.findings:
            body.append(f'<div class="findings" id="findings-{escape(key)}">'
                        f"<h3>{FINDINGS_HEADING}</h3>")
            body += [f'<p class="finding">{escape(text)}</p>' for text in section.findings]
            body.append("</div>")
        for (_, id_prefix, heading, _), paths in figure_groups(figures.get(key, ())):
            body.append(f'<h3 id="{id_prefix}-{escape(key)}">{escape(heading)}</h3>')
            body += [_figure(path, id_prefix) for path in paths]
        body.append("</section>")
    for heading, paths in appendix:
        body.append(f'<section id="{_slug(heading)}"><h2>{escape(heading)}</h2>')
        body += [_figure(path, "") for path in paths]
        body.append("</section>")
    head = [
        '<meta charset="utf-8">',
        '<meta name="viewport" content="width=device-width, initial-scale=1">',
        *([meta_tag(board_kind)] if board_kind else []),
        # An empty inline icon: without it the browser asks for /favicon.ico.
        '<link rel="icon" href="data:,">',
        f"<title>{escape(title)}</title>",
        f"<style>{STYLE}</style>",
    ]
    return (
        '<!DOCTYPE html>\n<html lang="en">\n<head>\n' + "\n".join(head) + "\n</head>\n<body>\n"
        + "\n".join(body)
        + f"\n<script>{SORT_SCRIPT}</script>\n</body>\n</html>\n"
    )


def contents(
    sections: Sequence[TaskSection],
    figures: Mapping[str, Sequence[Path]],
    appendix: Sequence[tuple[str, Sequence[Path]]] = (),
) -> str:
    """The contents list: per section a link to it and to each of its tables, its findings
    and its groups of figures; then the appendix's sections."""
    items = []
    for section in sections:
        key = section.key
        parts = [(table.id, _table_name(table, key)) for table in section.tables]
        if section.findings:
            parts.append((f"findings-{key}", FINDINGS_HEADING))
        parts += [
            (f"{id_prefix}-{key}", name)
            for (_, id_prefix, _, name), _ in figure_groups(figures.get(key, ()))
        ]
        links = "".join(f'<li><a href="#{escape(target)}">{escape(text)}</a></li>'
                        for target, text in parts)
        items.append(
            f'<li><a href="#task-{escape(key)}">{escape(section.heading)}</a>'
            + (f"<ul>{links}</ul>" if links else "") + "</li>"
        )
    items += [f'<li><a href="#{_slug(heading)}">{escape(heading)}</a></li>'
              for heading, paths in appendix if paths]
    return (
        '<nav class="contents" aria-labelledby="contents">'
        f'<h2 id="contents">{CONTENTS_HEADING}</h2><ol>' + "".join(items) + "</ol></nav>"
    )


def figure_groups(
    paths: Sequence[Path],
) -> list[tuple[tuple[str, str, str, str], list[Path]]]:
    """A section's figures by kind (FIGURE_KINDS, in that order, then any other), each
    kind's in the given order; kinds without figures left out."""
    groups: dict[tuple[str, str, str, str], list[Path]] = {}
    for kind in (*FIGURE_KINDS, OTHER_FIGURES):
        groups[kind] = []
    for path in paths:
        kind = next((kind for kind in FIGURE_KINDS if path.name.startswith(kind[0])),
                    OTHER_FIGURES)
        groups[kind].append(path)
    return [(kind, members) for kind, members in groups.items() if members]


def html_table(table: Table, label: str = "") -> str:
    """The table in its frame: a region that scrolls sideways where the table is wider
    than the page, named by the caption above it (or by ``label``)."""
    lines = []
    if table.caption:
        lines.append(
            f'<p class="table-caption" id="caption-{escape(table.id)}">{escape(table.caption)}</p>'
        )
        name = f'aria-labelledby="caption-{escape(table.id)}"'
    else:
        name = f'aria-label="{escape(label or table.id)}"'
    lines.append(f'<div class="table-scroll" role="region" tabindex="0" {name}>'
                 f'<table id="{escape(table.id)}">')
    lines.append(
        "<thead><tr>" + "".join(f'<th scope="col">{escape(cell)}</th>' for cell in table.header)
        + "</tr></thead>"
    )
    lines.append("<tbody>")
    for index, row in enumerate(table.body):
        attributes = ' class="reference"' if index == table.reference_row else ""
        cells = "".join(f"<td>{escape(cell)}</td>" for cell in row)
        lines.append(f"<tr{attributes}>{cells}</tr>")
    lines.append("</tbody></table></div>")
    return "\n".join(lines)


def _table_name(table: Table, key: str) -> str:
    prefix = table.id.removesuffix(f"-{key}")
    return TABLE_NAMES.get(prefix, prefix)


def _figure(path: Path, kind: str) -> str:
    data = base64.b64encode(path.read_bytes()).decode("ascii")
    caption = _caption(path, kind)
    return (
        f'<figure id="figure-{escape(path.stem)}">'
        f'<img src="data:image/png;base64,{data}" alt="{escape(caption or path.stem)}">'
        f"<figcaption>{escape(caption + ' ' if caption else '')}{escape(path.name)}"
        "</figcaption></figure>"
    )


def _caption(path: Path, kind: str) -> str:
    if kind == "curves":
        series = path.stem.rsplit("_", 1)[-1]
        title = CURVE_TITLES.get(series)
        if title is not None:
            return (f"{title[0].upper()}{title[1:]}: against episodes (left) and "
                    "environment steps (right).")
    return FIGURE_CAPTIONS.get(kind, "")


def _slug(heading: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", heading.lower()).strip("-")
