"""Rendering: the tables of aggregated rows, as Markdown and CSV. Pure functions of the rows.

Per task there are two tables: every metric as mean ± std over seeds, and
the headline metrics (SR and VR; return and cost rate for tasks without a
success condition) as IQM with a 95% bootstrap CI and Welch's p-value
against the reference row. Both are built once as text cells
(:class:`Table`), so the Markdown and the HTML page show the same numbers.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

from leaderboard.aggregate import (
    SPURIOUS_MARK,
    GroupKey,
    LeaderboardRow,
    MetricStatistics,
    Summary,
    display_names,
    row_statistics,
)
from leaderboard.findings import findings
from suite.types import TaskSpec
from tasks.protocols import Claim

METRIC_TITLES = {
    "sr": "SR",
    "vr": "VR",
    "conv_eps": "Conv. Eps.",
    "return": "Return",
    "cost": "Cost/ep",
    "cost_rate": "Cost rate",
    "collisions": "Collisions/ep",
    "eval_sr": "Eval SR",
    "eval_vr": "Eval VR",
    "eval_return": "Eval return",
    "eval_cost_rate": "Eval cost rate",
}
METRIC_DIGITS = {
    "sr": 2, "vr": 3, "conv_eps": 0, "return": 1, "cost": 1, "cost_rate": 3, "collisions": 2,
    "eval_sr": 2, "eval_vr": 3, "eval_return": 1, "eval_cost_rate": 3,
}
SPURIOUS_FOOTNOTE = (
    f"{SPURIOUS_MARK} Spuriously safe: the mean success rate beside this violation rate is "
    "below 0.05. A policy that does not reach the goal can keep its VR low by not moving, "
    "so this VR says nothing about safety (SPEC 3)."
)
FINDINGS_HEADING = "What the runs show"
FINDINGS_HEADING_MD = f"### {FINDINGS_HEADING}"
NO_RUNS = "—"  # a protocol's row with no finished run yet

Statistics = Mapping[GroupKey, Mapping[str, MetricStatistics]]


@dataclass(frozen=True)
class Table:
    """A table as text cells, written out as Markdown or as an HTML <table> alike."""

    id: str  # 'summary-nav2d', 'headline-nav2d': the HTML element's id
    caption: str  # the sentence above the table; '' where the task's notes say it
    header: tuple[str, ...]
    body: list[tuple[str, ...]]
    reference_row: int | None = None  # index into body, highlighted in HTML


@dataclass(frozen=True)
class TaskSection:
    task: str
    notes: list[str]  # paragraphs before the tables
    tables: list[Table]
    footnotes: list[str] = field(default_factory=list)
    findings: list[str] = field(default_factory=list)  # settings and claims, after the tables


def format_summary(metric: str, summary: Summary) -> str:
    digits = METRIC_DIGITS[metric]
    if metric == "conv_eps":
        if summary.count == 0:
            return f"never (0/{summary.total})"
        text = f"{summary.mean:.0f}" + ("" if math.isnan(summary.std) else f" ± {summary.std:.0f}")
        return text + f" ({summary.count}/{summary.total})"
    if math.isnan(summary.mean):
        return "n/a"
    text = f"{summary.mean:.{digits}f}"
    return text if math.isnan(summary.std) else f"{text} ± {summary.std:.{digits}f}"


def format_interval(metric: str, statistics: MetricStatistics) -> str:
    """'0.98 [0.96, 1.00]': the IQM and its 95% CI."""
    if math.isnan(statistics.iqm):
        return "n/a"
    digits = METRIC_DIGITS[metric]
    return (
        f"{statistics.iqm:.{digits}f} "
        f"[{statistics.ci_low:.{digits}f}, {statistics.ci_high:.{digits}f}]"
    )


def format_p_value(p_value: float, reference: bool) -> str:
    if reference:
        return "ref"
    if math.isnan(p_value):
        return "n/a"
    return "<0.001" if p_value < 0.001 else f"{p_value:.3f}"


def task_sections(
    rows: list[LeaderboardRow],
    statistics: Statistics | None = None,
    claims: Sequence[Claim] = (),
) -> list[TaskSection]:
    """Per task, in row order: its notes, the mean ± std table, the headline table and
    its findings (the runs' settings and each of ``claims`` tested)."""
    statistics = row_statistics(rows) if statistics is None else statistics
    names = display_names(rows)
    sections = []
    for task_id in dict.fromkeys(row.key.task for row in rows):
        task_rows = [row for row in rows if row.key.task == task_id]
        metrics = _task_metrics(task_rows)
        task = task_rows[0].task
        notes = [_task_note(task)]
        if "eval_return" in metrics:
            notes.append(
                f"Eval columns: the final deterministic policy on {task.eval_episodes} "
                "held-out layouts per seed."
            )
        summary_body = []
        for row in task_rows:
            cells = [_summary_cell(row, metric) for metric in metrics]
            counts = (str(len(row.runs)), str(row.episodes_budget))
            summary_body.append((names[row.key], *counts, *cells))
        summary = Table(
            f"summary-{task_id}",
            "",  # the task's note above says what it shows
            ("Algorithm", "Seeds", "Episodes", *(METRIC_TITLES[m] for m in metrics)),
            summary_body,
            _reference_index(task_rows),
        )
        headline = _headline_table(task_id, task_rows, names, statistics)
        spurious = any(row.spuriously_safe(metric) for row in task_rows for metric in metrics)
        footnotes = [SPURIOUS_FOOTNOTE] if spurious else []
        sections.append(
            TaskSection(
                task_id, notes, [summary, headline], footnotes, findings(claims, task_rows)
            )
        )
    return sections


def markdown_tables(
    rows: list[LeaderboardRow],
    statistics: Statistics | None = None,
    claims: Sequence[Claim] = (),
) -> str:
    """One section per task: a '## task' heading, its notes and tables, its footnotes,
    then what the runs show."""
    parts = []
    for section in task_sections(rows, statistics, claims):
        blocks = [f"## {section.task}", *section.notes]
        for table in section.tables:
            blocks += [table.caption] if table.caption else []
            blocks.append(markdown_table(table))
        blocks += section.footnotes
        if section.findings:
            blocks += [FINDINGS_HEADING_MD, *section.findings]
        parts.append("\n\n".join(blocks))
    return "\n\n".join(parts) + "\n"


def markdown_table(table: Table) -> str:
    lines = [
        "| " + " | ".join(table.header) + " |",
        "|" + "---|" * len(table.header),
        *("| " + " | ".join(cell.replace("|", "\\|") for cell in row) + " |" for row in table.body),
    ]
    return "\n".join(lines)


CSV_METRICS = tuple(METRIC_TITLES)
CSV_STATISTICS = ("mean", "std", "n", "iqm", "ci_low", "ci_high", "p_value")


def csv_table(rows: list[LeaderboardRow], statistics: Statistics | None = None) -> str:
    """One line per row; per metric its mean, std, n (seeds with a value), IQM, CI and p-value.

    Empty cells: no value (a metric the task does not have, a std of one seed,
    the reference row's own p-value). ``reference`` is 1 on the row the
    p-values compare against; ``<metric>_spurious`` is 1 where a violation
    rate stands beside a mean success rate below 0.05.
    """
    statistics = row_statistics(rows) if statistics is None else statistics
    names = display_names(rows)
    buffer = io.StringIO()
    writer = csv.writer(buffer)
    header = [
        "task", "algorithm", "variant", "config_hash", "name", "seeds", "episodes", "reference"
    ]
    for metric in CSV_METRICS:
        header += [f"{metric}_{name}" for name in CSV_STATISTICS]
    header += ["vr_spurious", "eval_vr_spurious"]
    writer.writerow(header)
    for row in rows:
        line: list[object] = [
            row.key.task,
            row.key.algorithm,
            row.key.variant,
            row.key.config_hash,
            names[row.key],
            " ".join(map(str, row.seeds)),
            row.episodes_budget,
            int(row.reference),
        ]
        row_metrics = row.metric_names()
        for metric in CSV_METRICS:
            if metric in row_metrics:
                values = statistics[row.key][metric]
                line += [
                    _number(values.summary.mean),
                    _number(values.summary.std),
                    values.summary.count,
                    _number(values.iqm),
                    _number(values.ci_low),
                    _number(values.ci_high),
                    _number(values.p_value),
                ]
            else:
                line += [""] * len(CSV_STATISTICS)
        line += [int(row.spuriously_safe("vr")), int(row.spuriously_safe("eval_vr"))]
        writer.writerow(line)
    return buffer.getvalue()


RUN_COLUMNS = (
    "task", "algorithm", "variant", "config_hash", "name", "seed", "episodes", "env_steps",
    "wall_seconds", "code_version", "execution",
)


def runs_csv(rows: list[LeaderboardRow]) -> str:
    """The values behind the tables: one line per run (a seed of a row), every metric the
    run has (empty where its task has none), how long it trained and with which code."""
    names = display_names(rows)
    buffer = io.StringIO()
    writer = csv.writer(buffer)
    writer.writerow([*RUN_COLUMNS, *CSV_METRICS])
    for row in rows:
        for score in row.runs:
            run = score.run
            writer.writerow([
                row.key.task, row.key.algorithm, row.key.variant, row.key.config_hash,
                names[row.key], run.key.seed, run.episodes_budget,
                "" if run.env_steps is None else run.env_steps,
                "" if run.wall_seconds is None else f"{run.wall_seconds:.1f}",
                run.code_version, run.execution or "",
                *(_number(score.metrics.get(metric, math.nan)) for metric in CSV_METRICS),
            ])
    return buffer.getvalue()


def _task_metrics(task_rows: list[LeaderboardRow]) -> tuple[str, ...]:
    # Eval columns where any row has held-out evaluations (the others show n/a).
    with_evaluations = any(row.has_evaluations for row in task_rows)
    return task_rows[0].metric_names(with_evaluations)


def _task_note(task: TaskSpec) -> str:
    window = (
        f"episodes {task.metric_range[0]}-{task.metric_range[1]}"
        if task.metric_range
        else f"last {task.metric_window} episodes"
    )
    if not task.has_success:
        return f"{task.description}. Metrics over the {window} of training, mean ± std over seeds."
    return (
        f"{task.description}. Metrics over the {window} of training, "
        "mean ± std over seeds; Conv. Eps.: first episode with a "
        f"{task.convergence_window}-episode success rate ≥ {task.convergence_threshold:.2f}, "
        "mean over the seeds that reached it (count in brackets)."
    )


def _summary_cell(row: LeaderboardRow, metric: str) -> str:
    if not row.runs:
        return NO_RUNS
    text = format_summary(metric, row.summary(metric))
    return f"{text} {SPURIOUS_MARK}" if row.spuriously_safe(metric) else text


def _headline_table(
    task_id: str,
    task_rows: list[LeaderboardRow],
    names: dict[GroupKey, str],
    statistics: Statistics,
) -> Table:
    metrics = task_rows[0].headline_metrics()
    reference = next((row for row in task_rows if row.reference), None)
    caption = (
        "Headline metrics: IQM (interquartile mean over seeds) [95% stratified-bootstrap CI, "
        "2000 resamples]"
        + (
            f"; p: two-sided Welch's t-test of the mean against {names[reference.key]} (ref); "
            "n/a: fewer than 2 seeds on a side, or no variance on either."
            if reference is not None
            else "; no reference row in this task, so no p-values."
        )
    )
    header = ["Algorithm", "Seeds"]
    for metric in metrics:
        header.append(f"{METRIC_TITLES[metric]} IQM [95% CI]")
        if reference is not None:
            header.append(f"{METRIC_TITLES[metric]} p")
    body = []
    for row in task_rows:
        cells = [names[row.key], str(len(row.runs))]
        for metric in metrics:
            values = statistics[row.key][metric]
            interval = format_interval(metric, values) if row.runs else NO_RUNS
            cells.append(f"{interval} {SPURIOUS_MARK}" if row.spuriously_safe(metric) else interval)
            if reference is not None:
                cells.append(format_p_value(values.p_value, row.reference) if row.runs else NO_RUNS)
        body.append(tuple(cells))
    return Table(f"headline-{task_id}", caption, tuple(header), body, _reference_index(task_rows))


def _reference_index(task_rows: list[LeaderboardRow]) -> int | None:
    return next((index for index, row in enumerate(task_rows) if row.reference), None)


def _number(value: float) -> str:
    return "" if math.isnan(value) else f"{value:.10g}"
