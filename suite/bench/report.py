"""A bench run's report as files and text: ``bench.csv`` (``#`` context lines, then one
line per row), ``bench.md`` (the same as tables) and the progress display of a run."""

from __future__ import annotations

import csv
import io
import os
import platform
import statistics
import sys
import time
from pathlib import Path
from typing import Any, Self

from suite.bench.core import BASELINE_ENV_ID, BENCH_TASK, BenchReport, Row
from suite.errors import SuiteError

CSV_COLUMNS = ("kind", "name", "variant", "metric", "median", "unit", "ratio_to_baseline",
               "repeats")


def context_lines(report: BenchReport) -> list[str]:
    """What the figures were measured on, in sentences (the CSV's comments, the table's header)."""
    budget = report.budget
    baseline = (
        f"baseline: {BASELINE_ENV_ID} single env, unwrapped, random actions: "
        f"{report.baseline:,.0f} env steps/s (median of {len(report.baseline_start)} repeats "
        f"at the start, {statistics.median(report.baseline_start):,.0f}, and "
        f"{len(report.baseline_end)} at the end, {statistics.median(report.baseline_end):,.0f}); "
        "ratio_to_baseline = median / baseline"
    )
    machine = (
        f"machine: {os.cpu_count()} CPUs, 1-minute load average {report.load_start:.2f} at the "
        f"start, {report.load_end:.2f} at the end; torch {report.torch_version} on "
        f"{report.torch_threads} thread(s); Python {platform.python_version()}"
    )
    run = (
        f"run: {report.started}, code {report.code_version}, {report.seconds:.0f} s, "
        f"{budget.name} budget (repeats: envs {budget.env_repeats}, updates "
        f"{budget.update_repeats}, train {budget.train_repeats}); medians over repeats"
    )
    return [
        baseline,
        machine,
        run,
        *(f"skipped {what}: {why}" for what, why in report.skipped),
    ]


def all_rows(report: BenchReport) -> list[Row]:
    return [report.baseline_row(), *report.rows]


def csv_text(report: BenchReport) -> str:
    """``# `` comment lines (baseline, machine, run), then a header and one line per row
    (figures to 6 significant digits: the noise is in the second)."""
    buffer = io.StringIO()
    buffer.writelines(f"# {line}\n" for line in context_lines(report))
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(CSV_COLUMNS)
    for row in all_rows(report):
        writer.writerow([row.kind, row.name, row.variant, row.metric, f"{row.median:.6g}",
                         row.unit, f"{report.ratio(row):.6g}", len(row.rates)])
    return buffer.getvalue()


SECTION_TITLES = {
    "baseline": "Baseline",
    "env": "Envs: env steps per second, random actions",
    "update": f"Updates: learning update() calls per second on {BENCH_TASK} (full default configs)",
    "train": f"Training: env steps per second of suite.rollout.train on {BENCH_TASK}, learning included",
    "batch": "Seed batches: time of K seeds trained as one batched ensemble / time of one seed",
    "floor": "Floors: one learned update against the time of its matrix products at this CPU's rate",
    "numerics": "Numerics: updates/s with the pinned kernels (suite.numerics) / with this CPU's own",
}


def format_number(value: float) -> str:
    return f"{value:,.0f}" if abs(value) >= 100 else f"{value:.3g}"


def markdown(report: BenchReport) -> str:
    """The report as Markdown: the context, then one table per kind of row."""
    lines = ["# suite bench", "", *(f"- {line}" for line in context_lines(report))]
    rows = all_rows(report)
    for kind, title in SECTION_TITLES.items():
        of_kind = [row for row in rows if row.kind == kind]
        if not of_kind:
            continue
        lines += ["", f"## {title}", "",
                  "| name | variant | metric | median | unit | x baseline | repeats | note |",
                  "|---|---|---|---:|---|---:|---:|---|"]
        lines += [f"| {row.name} | {row.variant} | {row.metric} | {format_number(row.median)} | "
                  f"{row.unit} | {_ratio_text(report, row)} | {len(row.rates)} | {row.note} |"
                  for row in of_kind]
    return "\n".join(lines) + "\n"


def _ratio_text(report: BenchReport, row: Row) -> str:
    return f"{report.ratio(row):.3g}" if row.relative else "-"


def check_writable(out_dir: str | Path) -> None:
    """Refuse an ``--out`` that cannot be written before minutes are spent measuring."""
    path = Path(out_dir).resolve()
    existing = next(parent for parent in (path, *path.parents) if parent.exists())
    if not existing.is_dir() or not os.access(existing, os.W_OK | os.X_OK):
        raise SuiteError(f"cannot write the bench files into {str(out_dir)!r} ({existing} is not "
                         "a writable directory); pass a writable --out DIR")


def write_report(report: BenchReport, out_dir: str | Path) -> tuple[Path, Path]:
    """Write ``bench.csv`` and ``bench.md`` into ``out_dir``; their paths."""
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
        csv_path, markdown_path = out / "bench.csv", out / "bench.md"
        csv_path.write_text(csv_text(report), encoding="utf-8")
        markdown_path.write_text(markdown(report), encoding="utf-8")
    except OSError as error:
        raise SuiteError(f"cannot write the bench files into {str(out)!r} ({error.strerror}); "
                         "pass a writable --out DIR") from None
    return csv_path, markdown_path


def read_csv_rows(path: str | Path) -> list[dict[str, str]]:
    """The data rows of a ``bench.csv`` (its ``#`` comment lines skipped)."""
    lines = Path(path).read_text(encoding="utf-8").splitlines()
    return list(csv.DictReader(line for line in lines if not line.startswith("#")))


class BenchProgress:
    """Context manager and ``run_bench`` progress callback: a bar on a terminal (stderr),
    one plain line per measurement otherwise (a log file, a pipe, a test)."""

    def __init__(self, console: Any = None) -> None:
        from rich.console import Console
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
        )

        self.console = console or Console(stderr=True)
        self.start = time.monotonic()
        self._bar = Progress(
            TextColumn("bench"), BarColumn(bar_width=24), MofNCompleteColumn(),
            TimeElapsedColumn(), TextColumn("{task.description}"),
            console=self.console, disable=not self.console.is_terminal,
        )
        self._task = self._bar.add_task("", total=None)

    def __enter__(self) -> Self:
        self._bar.start()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self._bar.stop()

    def __call__(self, done: int, total: int, label: str) -> None:
        if self.console.is_terminal:
            self._bar.update(self._task, completed=done, total=total, description=label)
        else:
            print(f"bench [{done}/{total}] {time.monotonic() - self.start:4.0f} s  {label}",
                  file=sys.stderr, flush=True)
