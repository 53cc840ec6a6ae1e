"""Build the leaderboard files from a results store."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from leaderboard.aggregate import collect
from leaderboard.diagnostics import diagnostic_plots
from leaderboard.render import csv_table, learning_curves, markdown_tables
from suite.errors import SuiteError
from suite.store import ResultsStore


@dataclass(frozen=True)
class LeaderboardFiles:
    markdown: Path
    csv: Path
    plots: list[Path]
    text: str  # the Markdown, also printed by the CLI


def build_leaderboard(
    stores: ResultsStore | Sequence[ResultsStore],
    out_dir: str | Path,
    tasks: list[str] | None = None,
) -> LeaderboardFiles:
    stores = [stores] if isinstance(stores, ResultsStore) else list(stores)
    rows = collect(stores, tasks)
    if not rows:
        raise SuiteError(
            f"no finished runs in {', '.join(str(store.path) for store in stores)}"
            + (f" for task(s) {', '.join(tasks)}" if tasks else "")
            + "; run `suite run --task nav2d --algo sac` first, or pass --db"
        )
    out_dir = Path(out_dir)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise SuiteError(f"cannot create the output directory {str(out_dir)!r} ({error}); pass --out") from error
    plots = learning_curves(rows, out_dir)
    diagnostics = diagnostic_plots(rows, out_dir)
    text = "# Leaderboard\n\n" + markdown_tables(rows)
    text += "\n" + "\n".join(f"![{path.stem}]({path.name})" for path in plots) + "\n"
    if diagnostics:
        text += "\n## Training diagnostics\n\n" + "\n".join(
            f"![{path.stem}]({path.name})" for path in diagnostics
        ) + "\n"
    plots = plots + diagnostics
    markdown_path = out_dir / "leaderboard.md"
    csv_path = out_dir / "leaderboard.csv"
    markdown_path.write_text(text)
    csv_path.write_text(csv_table(rows))
    return LeaderboardFiles(markdown_path, csv_path, plots, text)
