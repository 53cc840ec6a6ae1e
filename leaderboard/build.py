"""Build the leaderboard files from results stores: every run, or one protocol's.

Both write into ``out_dir``: ``leaderboard.md`` (linking the PNGs),
``leaderboard.csv``, ``runs.csv`` (one line per run: the per-seed values), the
PNGs (learning curves and headline bar charts per task and budget, a Pareto
figure of cost against reward per task, training diagnostics per row),
``index.html``, one self-contained page with all of it, and ``records.db.xz``,
the records of exactly the board's runs (``leaderboard.records``), from which
:func:`rebuild_leaderboard` builds the same board again. Both read rows per
(task, budget): only rows held to the same budget are compared (SPEC 4.7).

The page links to the other boards of its layout (``leaderboard.boards``: the
all-runs board in ROOT, each protocol's in ROOT/<protocol>), and writing it adds
its link to theirs.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from leaderboard.aggregate import LeaderboardRow, collect, row_statistics
from leaderboard.boards import (
    ALL_RUNS,
    PROTOCOL,
    Board,
    layout_boards,
    navigation,
    refresh_navigation,
)
from leaderboard.diagnostics import diagnostic_plots
from leaderboard.html import html_page
from leaderboard.pareto import pareto_figures
from leaderboard.plots import task_figures
from leaderboard.protocol import format_seeds, select_protocol_runs
from leaderboard.records import (
    RECORDS_FILE,
    BoardSelection,
    board_runs,
    open_records,
    write_records,
)
from leaderboard.render import csv_table, markdown_tables, runs_csv, task_sections
from suite.errors import SuiteError
from suite.registry import PROTOCOLS
from suite.store import ResultsStore
from tasks.protocols import Claim, ProtocolSpec

DEFAULT_REFERENCE = "ds-ahp-sac"  # the study's method: what every baseline is compared with


@dataclass(frozen=True)
class LeaderboardFiles:
    markdown: Path
    csv: Path
    plots: list[Path]
    text: str  # the Markdown, also printed by the CLI
    html: Path  # index.html, the self-contained page
    records: Path | None = None  # records.db.xz, the data the board was built from


@dataclass(frozen=True)
class RecordsElsewhere:
    """Other boards' records files that hold runs of a board being written (``keys``, the
    union of their runs). Where they hold every one of its runs, the board keeps no records
    of its own and names them instead: the all-runs board of `suite leaderboard --protocol
    all` would otherwise copy every protocol board's records (21 MB for the committed set)."""

    paths: tuple[Path, ...]
    keys: frozenset


def build_leaderboard(
    stores: ResultsStore | Sequence[ResultsStore],
    out_dir: str | Path,
    tasks: list[str] | None = None,
    *,
    reference: str | None = DEFAULT_REFERENCE,
    cost_limit: float | None = None,
    records_elsewhere: RecordsElsewhere | None = None,
) -> LeaderboardFiles:
    """Every finished run of the stores, one row per (task, budget, algorithm, variant,
    config hash).

    ``reference`` ('ds-ahp-sac', 'algorithm/variant') is the row of each task and
    budget the p-values compare against; a group without exactly one such row has
    none. ``cost_limit`` keeps only the rows held to that per-episode budget.
    ``records_elsewhere``: see :class:`RecordsElsewhere`.
    """
    stores = _store_list(stores)
    rows = collect(stores, tasks, reference, cost_limit)
    if not rows:
        raise SuiteError(
            f"no finished runs in {', '.join(str(store.path) for store in stores)}"
            + (f" for task(s) {', '.join(tasks)}" if tasks else "")
            + (f" held to a per-episode budget of {cost_limit:g}" if cost_limit is not None else "")
            + "; run `suite run --task nav2d --algo sac"
            + (f" --cost-limit {cost_limit:g}" if cost_limit is not None else "")
            + "` first, or pass --db"
        )
    intro = [
        "Every finished run in the results store(s), one row per task, budget, algorithm, "
        "variant and configuration"
        + (
            f"; p-values against {reference} where a task has it at that budget, "
            "Holm-adjusted over the comparisons at that budget."
            if reference else "."
        ),
    ]
    selection = BoardSelection(
        ALL_RUNS, tasks=None if tasks is None else tuple(tasks), cost_limit=cost_limit,
        reference=reference,
    )
    keys = {score.run.key for score in board_runs(rows)}
    own_records = records_elsewhere is None or not keys <= records_elsewhere.keys
    if not own_records:
        command = " ".join(
            ["suite leaderboard", *(f"--db {path}" for path in records_elsewhere.paths),
             f"--out {out_dir}"]
        )
        intro.append(
            "Every run of this board is in the records of the protocol boards beside it, so "
            f"it keeps none of its own; `{command}` rebuilds it."
        )
    return _write(Path(out_dir), "Leaderboard", intro, rows, coverage=None, selection=selection,
                  own_records=own_records)


def build_protocol_leaderboard(
    stores: ResultsStore | Sequence[ResultsStore],
    protocol: ProtocolSpec | str,
    out_dir: str | Path,
    cost_limit: float | None = None,
) -> LeaderboardFiles:
    """The table of one protocol (SPEC 5; a ProtocolSpec or its id): exactly its runs,
    one row per (task, budget, entry) in protocol order, scored over its metric range if
    it has one. ``cost_limit``: only that per-episode budget's rows.

    A protocol only partly run is still written; its page says how many of its
    runs are finished and which are missing.
    """
    if isinstance(protocol, str):
        protocol = PROTOCOLS.get(protocol)
    selection = select_protocol_runs(_store_list(stores), protocol, cost_limit)
    budget = f"{protocol.episodes} episodes" if protocol.episodes else "each task's episode budget"
    intro = [
        protocol.description,
        (
            f"Entries: {', '.join(entry.label for entry in protocol.entries)}; "
            # A budget protocol's seeds differ per budget: its budgets line gives them.
            + ("" if protocol.budgets else f"seeds {format_seeds(protocol.seeds)}; ")
            + f"{budget}; "
            f"p-values against {protocol.reference.label}"
            + (" at each budget" if protocol.budgets else "")
            + ", Holm-adjusted over its comparisons."
        ),
    ]
    if protocol.budgets:
        intro.append(_budgets_intro(protocol))
    if protocol.settings_note:
        intro.append(protocol.settings_note)
    return _write(
        Path(out_dir),
        f"Protocol {protocol.id}",
        intro,
        selection.rows,
        selection.coverage(),
        protocol.claims,
        selection=BoardSelection(PROTOCOL, protocol=protocol.id, cost_limit=cost_limit),
    )


def rebuild_leaderboard(
    records: str | Path, out_dir: str | Path, protocol: ProtocolSpec | None = None
) -> LeaderboardFiles:
    """The board a records file (or a board folder holding one) was written for, built
    again from it into ``out_dir``: the same files, byte for byte, where the code is the
    same and ``out_dir``'s layout holds the same other boards (the page links to them).

    ``protocol``: the spec of a protocol board whose protocol is not registered (one
    made in a script or a test); by default it is looked up by the id in the records.
    """
    with open_records(records) as opened:
        wanted = opened.selection
        if wanted.kind == PROTOCOL:
            if protocol is not None and protocol.id != wanted.protocol:
                raise SuiteError(
                    f"{opened.path} holds the records of protocol {wanted.protocol!r}, "
                    f"not {protocol.id!r}"
                )
            return build_protocol_leaderboard(
                opened.store, protocol or wanted.protocol, out_dir, wanted.cost_limit
            )
        return build_leaderboard(
            opened.store, out_dir, None if wanted.tasks is None else list(wanted.tasks),
            reference=wanted.reference, cost_limit=wanted.cost_limit,
        )


def make_out_dir(out_dir: Path) -> None:
    """Create a board's folder; a SuiteError (one line, exit 2) where that fails."""
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise SuiteError(
            f"cannot create the output directory {str(out_dir)!r} ({error}); pass --out"
        ) from error


def _write(
    out_dir: Path,
    title: str,
    intro: list[str],
    rows: list[LeaderboardRow],
    coverage: str | None,
    claims: Sequence[Claim] = (),
    *,
    selection: BoardSelection,
    own_records: bool = True,
) -> LeaderboardFiles:
    make_out_dir(out_dir)
    # Bootstrap and Welch once; the Markdown, CSV, HTML and bar charts all read these.
    statistics = row_statistics(rows)
    figures = task_figures(rows, statistics, out_dir)
    for anchor, path in pareto_figures(rows, out_dir).items():
        figures.setdefault(anchor, []).append(path)
    task_plots = [path for paths in figures.values() for path in paths]
    diagnostics = diagnostic_plots(rows, out_dir)
    blocks = [f"# {title}", *intro]
    if coverage is not None:
        blocks.append(f"**{coverage}**")
    text = "\n\n".join(blocks) + "\n\n" + markdown_tables(rows, statistics, claims)
    text += "\n" + "\n".join(f"![{path.stem}]({path.name})" for path in task_plots) + "\n"
    if diagnostics:
        text += "\n## Training diagnostics\n\n" + "\n".join(
            f"![{path.stem}]({path.name})" for path in diagnostics
        ) + "\n"
    markdown_path = out_dir / "leaderboard.md"
    csv_path = out_dir / "leaderboard.csv"
    (out_dir / "runs.csv").write_text(runs_csv(rows), encoding="utf-8")
    if own_records:
        records = write_records(out_dir / RECORDS_FILE, rows, selection)
    else:  # and none left from an earlier write, which would no longer match the board
        records = None
        (out_dir / RECORDS_FILE).unlink(missing_ok=True)
    html_path = out_dir / "index.html"
    markdown_path.write_text(text, encoding="utf-8")
    csv_path.write_text(csv_table(rows, statistics), encoding="utf-8")
    board_kind = selection.kind
    board = Board(out_dir, board_kind, title)
    boards = layout_boards(board)
    html_path.write_text(
        html_page(
            title=title,
            intro=intro,
            coverage=coverage,
            sections=task_sections(rows, statistics, claims),
            figures=figures,
            appendix=[("Training diagnostics", diagnostics)],
            board_kind=board_kind,
            navigation=navigation(board, boards),
        ),
        encoding="utf-8",
    )
    refresh_navigation(board, boards)
    _remove_stale_figures(out_dir, task_plots + diagnostics)
    return LeaderboardFiles(
        markdown_path, csv_path, task_plots + diagnostics, text, html_path, records
    )


# The names of the figures a board writes; a PNG in its folder with one of these
# prefixes that this write did not make is left over from an earlier write.
FIGURE_PREFIXES = ("learning_curves_", "headline_", "pareto_", "diagnostics_")


def _remove_stale_figures(out_dir: Path, written: Sequence[Path]) -> None:
    """Delete the board's own figures that this write did not make (a task, row or
    series that is gone, or an earlier layout's name), so the folder shows only what its
    page links. Other files, and other boards' folders, are left alone."""
    keep = {path.name for path in written}
    for path in out_dir.glob("*.png"):
        if path.name.startswith(FIGURE_PREFIXES) and path.name not in keep:
            path.unlink()


def _budgets_intro(protocol: ProtocolSpec) -> str:
    """'Budgets (episode cost <= d): nav2d 8, 16 (headline, seeds 0-9), 32; ...'."""
    parts = []
    for budgets in protocol.budgets:
        limits = ", ".join(
            f"{limit:g}"
            + (f" (headline, seeds {format_seeds(protocol.budget_seeds(budgets.task, limit))})"
               if limit == budgets.headline else "")
            for limit in sorted(budgets.limits)
        )
        parts.append(f"{budgets.task} {limits}")
    text = (
        f"Budgets (episode cost ≤ d per episode): {'; '.join(parts)}; other budgets seeds "
        f"{format_seeds(protocol.seeds)}."
    )
    if protocol.fixed_entries:
        text += (
            f" Fixed entries ({', '.join(entry.label for entry in protocol.fixed_entries)}) "
            f"run once at each task's own limit (seeds "
            f"{format_seeds(protocol.budget_seeds(protocol.tasks[0], None))}) and are scored "
            "at every budget, marked (fixed)."
        )
    return text


def _store_list(stores: ResultsStore | Sequence[ResultsStore]) -> list[ResultsStore]:
    return [stores] if isinstance(stores, ResultsStore) else list(stores)
