"""The leaderboard as one self-contained HTML page.

Everything is inside the file: the CSS inline, every PNG as a base64 data
URI, not one external resource or script, so the page can be mailed,
attached to CI artefacts or opened offline and shows the same thing. All
text is HTML-escaped. The tables are the same :class:`~leaderboard.render.Table`
cells as the Markdown.
"""

from __future__ import annotations

import base64
from collections.abc import Mapping, Sequence
from html import escape
from pathlib import Path

from leaderboard.render import FINDINGS_HEADING, Table, TaskSection

STYLE = """
body { font-family: system-ui, sans-serif; margin: 2rem auto; max-width: 1200px;
       padding: 0 1rem; color: #1a1a1a; line-height: 1.45; }
h1 { margin-bottom: 0.3rem; }
.coverage { font-weight: 600; }
table { border-collapse: collapse; margin: 0.6rem 0 1.4rem; font-size: 0.88rem; }
caption { caption-side: top; text-align: left; padding-bottom: 0.3rem; color: #444; }
th, td { border: 1px solid #ccc; padding: 0.25rem 0.5rem; text-align: right;
         white-space: nowrap; }
th { background: #f1f1f1; }
td:first-child, th:first-child { text-align: left; }
tr.reference td { background: #fff6d8; font-weight: 600; }
.table-scroll { overflow-x: auto; }
.footnote { font-size: 0.85rem; color: #444; }
figure { margin: 1rem 0; }
img { max-width: 100%; height: auto; border: 1px solid #e3e3e3; }
figcaption { font-size: 0.8rem; color: #666; }
"""


def html_page(
    *,
    title: str,
    intro: Sequence[str],
    sections: Sequence[TaskSection],
    figures: Mapping[str, Sequence[Path]],
    appendix: Sequence[tuple[str, Sequence[Path]]] = (),
    coverage: str | None = None,
) -> str:
    """The page: title, intro paragraphs, the coverage line, per section (a task at one
    budget) its notes, tables, footnotes and ``figures[section.key]``, then each
    (heading, PNGs) of ``appendix``."""
    body = [f"<h1>{escape(title)}</h1>"]
    body += [f"<p>{escape(paragraph)}</p>" for paragraph in intro]
    if coverage is not None:
        body.append(f'<p class="coverage">{escape(coverage)}</p>')
    for section in sections:
        body.append(f'<section id="task-{escape(section.key)}">')
        body.append(f"<h2>{escape(section.heading)}</h2>")
        body += [f"<p>{escape(note)}</p>" for note in section.notes]
        body += [html_table(table) for table in section.tables]
        body += [f'<p class="footnote">{escape(note)}</p>' for note in section.footnotes]
        if section.findings:
            body.append(f"<h3>{FINDINGS_HEADING}</h3>")
            body += [f'<p class="finding">{escape(text)}</p>' for text in section.findings]
        body += [_figure(path) for path in figures.get(section.key, ())]
        body.append("</section>")
    for heading, paths in appendix:
        if paths:
            body.append(f"<section><h2>{escape(heading)}</h2>")
            body += [_figure(path) for path in paths]
            body.append("</section>")
    return (
        "<!DOCTYPE html>\n"
        '<html lang="en">\n<head>\n<meta charset="utf-8">\n'
        '<meta name="viewport" content="width=device-width, initial-scale=1">\n'
        # An empty inline icon: without it the browser asks for /favicon.ico.
        '<link rel="icon" href="data:,">\n'
        f"<title>{escape(title)}</title>\n<style>{STYLE}</style>\n</head>\n<body>\n"
        + "\n".join(body)
        + "\n</body>\n</html>\n"
    )


def html_table(table: Table) -> str:
    lines = [f'<div class="table-scroll"><table id="{escape(table.id)}">']
    if table.caption:
        lines.append(f"<caption>{escape(table.caption)}</caption>")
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


def _figure(path: Path) -> str:
    data = base64.b64encode(path.read_bytes()).decode("ascii")
    return (
        f'<figure><img src="data:image/png;base64,{data}" alt="{escape(path.stem)}">'
        f"<figcaption>{escape(path.name)}</figcaption></figure>"
    )
