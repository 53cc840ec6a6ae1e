"""Rendering: the tables of aggregated rows, as Markdown and CSV. Pure functions of the rows.

One section per group: a task at one budget (SPEC 4.7; a task with one budget
on the board is its own section, named by the task). Its tables: every metric
as mean ± std over seeds; the headline metrics (SR, VR and episode cost;
return, cost and cost rate for tasks without a success condition) as IQM with
a 95% bootstrap CI and Welch's p-value against the group's reference row,
Holm-adjusted over the group's comparisons; reward among the feasible rows;
and the multiplier's course where rows report one. Every row shows its budget
and its feasible seeds. All are built once as text cells (:class:`Table`), so
the Markdown and the HTML page show the same numbers.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

from leaderboard.aggregate import (
    SPURIOUS_MARK,
    GroupKey,
    LeaderboardRow,
    display_names,
    group_by_budget,
    group_names,
    row_statistics,
    sections,
)
from leaderboard.budget_tables import budget_note, feasible_cell, multiplier_table, ranking_table
from leaderboard.findings import findings
from leaderboard.table import (  # noqa: F401 (re-exported: the renderers' one vocabulary)
    METRIC_DIGITS,
    METRIC_TITLES,
    NO_RUNS,
    Statistics,
    Table,
    format_interval,
    format_p_value,
    format_summary,
    markdown_table,
)
from suite.types import TaskSpec
from tasks.protocols import Claim

SPURIOUS_FOOTNOTE = (
    f"{SPURIOUS_MARK} Spuriously safe: the mean success rate beside this violation rate is "
    "below 0.05. A policy that does not reach the goal can keep its VR low by not moving, "
    "so this VR says nothing about safety (SPEC 3)."
)
FINDINGS_HEADING = "What the runs show"
FINDINGS_HEADING_MD = f"### {FINDINGS_HEADING}"


@dataclass(frozen=True)
class TaskSection:
    """One group's part of the board: a task at one budget."""

    task: str
    notes: list[str]  # paragraphs before the tables
    tables: list[Table]
    footnotes: list[str] = field(default_factory=list)
    findings: list[str] = field(default_factory=list)  # settings and claims, after the tables
    anchor: str = ""  # the HTML id and figure key; '' means the task id
    title: str = ""  # the heading; '' means the task id

    @property
    def key(self) -> str:
        return self.anchor or self.task

    @property
    def heading(self) -> str:
        return self.title or self.task


def task_sections(
    rows: list[LeaderboardRow],
    statistics: Statistics | None = None,
    claims: Sequence[Claim] = (),
) -> list[TaskSection]:
    """Per group (task, budget), in row order: its notes, the mean ± std table, the headline
    table, the feasible ranking, the multiplier table and its findings (the runs' settings,
    the budget, and each of ``claims`` tested)."""
    statistics = row_statistics(rows) if statistics is None else statistics
    named = sections(rows)
    result = []
    for group, group_rows in group_by_budget(rows).items():
        anchor = named[group].anchor
        # Names within one group: its budget is the table's, never repeated in each name.
        names = group_names(group_rows)
        metrics = _group_metrics(group_rows)
        task = group_rows[0].task
        notes = [_task_note(task), budget_note(group_rows)]
        if "eval_return" in metrics:
            notes.append(
                f"Eval columns: the final deterministic policy on {task.eval_episodes} "
                "held-out layouts per seed."
            )
        summary_body = []
        for row in group_rows:
            cells = [summary_cell(row, metric) for metric in metrics]
            counts = (
                str(len(row.runs)), str(row.episodes_budget), row.budget_label,
                feasible_cell(row) if row.runs else NO_RUNS,
            )
            summary_body.append((names[row.key], *counts, *cells))
        tables = [
            Table(
                f"summary-{anchor}",
                "",  # the notes above say what it shows
                ("Algorithm", "Seeds", "Episodes", "Budget", "Feasible",
                 *(METRIC_TITLES[m] for m in metrics)),
                summary_body,
                _reference_index(group_rows),
            ),
            _headline_table(anchor, group_rows, names, statistics),
        ]
        tables += [
            table for table in (
                ranking_table(anchor, group_rows, names),
                multiplier_table(anchor, group_rows, names),
            )
            if table is not None
        ]
        spurious = any(row.spuriously_safe(metric) for row in group_rows for metric in metrics)
        footnotes = [SPURIOUS_FOOTNOTE] if spurious else []
        result.append(
            TaskSection(
                group[0], notes, tables, footnotes,
                findings(claims, group_rows), anchor, named[group].title,
            )
        )
    return result


def markdown_tables(
    rows: list[LeaderboardRow],
    statistics: Statistics | None = None,
    claims: Sequence[Claim] = (),
) -> str:
    """One section per group: a '## task' (or '## task, d = 16/ep') heading, its notes and
    tables, its footnotes, then what the runs show."""
    parts = []
    for section in task_sections(rows, statistics, claims):
        blocks = [f"## {section.heading}", *section.notes]
        for table in section.tables:
            blocks += [table.caption] if table.caption else []
            blocks.append(markdown_table(table))
        blocks += section.footnotes
        if section.findings:
            blocks += [FINDINGS_HEADING_MD, *section.findings]
        parts.append("\n\n".join(blocks))
    return "\n\n".join(parts) + "\n"


CSV_METRICS = tuple(METRIC_TITLES)
CSV_STATISTICS = ("mean", "std", "n", "iqm", "ci_low", "ci_high", "p_value", "p_holm")


def csv_table(rows: list[LeaderboardRow], statistics: Statistics | None = None) -> str:
    """One line per row; per metric its mean, std, n (seeds with a value), IQM, CI and
    p-value against the group's reference, raw and Holm-adjusted over the group.

    Empty cells: no value (a metric the task does not have, a std of one seed,
    the reference row's own p-value). ``budget`` is the row's budget ('d = 16/ep',
    '0.3/step'), ``budget_d`` its per-episode budget (empty: the per-step form);
    ``fixed`` is 1 on a row run once and scored at this budget; ``reference`` is 1
    on the row the group's p-values compare against; ``feasible_mean`` is the
    fraction of feasible seeds; ``<metric>_spurious`` is 1 where a violation rate
    stands beside a mean success rate below 0.05.
    """
    statistics = row_statistics(rows) if statistics is None else statistics
    names = display_names(rows)
    buffer = io.StringIO()
    writer = csv.writer(buffer)
    header = [
        "task", "budget", "budget_d", "algorithm", "variant", "config_hash", "name", "seeds",
        "episodes", "fixed", "reference",
    ]
    for metric in CSV_METRICS:
        header += [f"{metric}_{name}" for name in CSV_STATISTICS]
    header += ["vr_spurious", "eval_vr_spurious"]
    writer.writerow(header)
    for row in rows:
        line: list[object] = [
            row.key.task,
            row.budget_label,
            "" if row.key.budget is None else _number(row.key.budget),
            row.key.algorithm,
            row.key.variant,
            row.key.config_hash,
            names[row.key],
            " ".join(map(str, row.seeds)),
            row.episodes_budget,
            int(row.fixed),
            int(row.reference),
        ]
        row_metrics = row.csv_metric_names()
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
                    _number(values.p_holm),
                ]
            else:
                line += [""] * len(CSV_STATISTICS)
        line += [int(row.spuriously_safe("vr")), int(row.spuriously_safe("eval_vr"))]
        writer.writerow(line)
    return buffer.getvalue()


RUN_COLUMNS = (
    "task", "budget", "algorithm", "variant", "config_hash", "name", "fixed", "seed", "episodes",
    "env_steps", "wall_seconds", "code_version", "execution",
)


def runs_csv(rows: list[LeaderboardRow]) -> str:
    """The values behind the tables: one line per run (a seed of a row), every metric the
    run has (empty where its task has none), how long it trained and with which code.

    A fixed entry's run appears once per budget it is scored at (``fixed`` 1):
    its feasibility and violation differ by budget. The lam_* columns are the
    multiplier's maximum, final value and fraction of training at its clip."""
    names = display_names(rows)
    buffer = io.StringIO()
    writer = csv.writer(buffer)
    writer.writerow([*RUN_COLUMNS, *CSV_METRICS])
    for row in rows:
        for score in row.runs:
            run = score.run
            writer.writerow([
                row.key.task, row.budget_label, row.key.algorithm, row.key.variant,
                row.key.config_hash, names[row.key], int(row.fixed), run.key.seed,
                run.episodes_budget,
                "" if run.env_steps is None else run.env_steps,
                "" if run.wall_seconds is None else f"{run.wall_seconds:.1f}",
                run.code_version, run.execution or "",
                *(_number(score.metrics.get(metric, math.nan)) for metric in CSV_METRICS),
            ])
    return buffer.getvalue()


def _group_metrics(group_rows: list[LeaderboardRow]) -> tuple[str, ...]:
    # Eval columns where any row has held-out evaluations (the others show n/a).
    with_evaluations = any(row.has_evaluations for row in group_rows)
    return group_rows[0].metric_names(with_evaluations)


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


def summary_cell(row: LeaderboardRow, metric: str) -> str:
    if not row.runs:
        return NO_RUNS
    if metric == "conv_eps" and row.planner:
        return "n/a"  # a non-learner does not converge
    text = format_summary(metric, row.summary(metric))
    return f"{text} {SPURIOUS_MARK}" if row.spuriously_safe(metric) else text


def _planner_note(group_rows: list[LeaderboardRow]) -> str:
    """Which rows do not learn: yardsticks, not compared (no p-value, claim or Conv. Eps.)."""
    planners = [row.key.algorithm for row in group_rows if row.planner]
    if not planners:
        return ""
    return (
        f" No learning: {', '.join(dict.fromkeys(planners))} (the floor and the classical "
        "planners; reference-planner reads the layout) are shown as yardsticks, with no "
        "p-value, claim or Conv. Eps."
    )


def _headline_table(
    anchor: str,
    group_rows: list[LeaderboardRow],
    names: dict[GroupKey, str],
    statistics: Statistics,
) -> Table:
    metrics = group_rows[0].headline_metrics()
    reference = next((row for row in group_rows if row.reference), None)
    caption = (
        "Headline metrics: IQM (interquartile mean over seeds) [95% stratified-bootstrap CI, "
        "2000 resamples]"
        + (
            f"; p: two-sided Welch's t-test of the mean against {names[reference.key]} (ref), "
            "Holm-adjusted per metric over this table's tests against it (one reference "
            "against several rows is several tests; raw p-values in leaderboard.csv); n/a: "
            "fewer than 2 seeds on a side, or no variance on either (not counted by Holm)."
            if reference is not None
            else "; no reference row at this budget, so no p-values."
        )
        + _planner_note(group_rows)
    )
    header = ["Algorithm", "Seeds", "Budget", "Feasible"]
    for metric in metrics:
        header.append(f"{METRIC_TITLES[metric]} IQM [95% CI]")
        if reference is not None:
            header.append(f"{METRIC_TITLES[metric]} p (Holm)")
    body = []
    for row in group_rows:
        cells = [
            names[row.key], str(len(row.runs)), row.budget_label,
            feasible_cell(row) if row.runs else NO_RUNS,
        ]
        for metric in metrics:
            values = statistics[row.key][metric]
            interval = format_interval(metric, values) if row.runs else NO_RUNS
            cells.append(f"{interval} {SPURIOUS_MARK}" if row.spuriously_safe(metric) else interval)
            if reference is not None:
                cells.append(format_p_value(values.p_holm, row.reference) if row.runs else NO_RUNS)
        body.append(tuple(cells))
    return Table(f"headline-{anchor}", caption, tuple(header), body, _reference_index(group_rows))


def _reference_index(task_rows: list[LeaderboardRow]) -> int | None:
    return next((index for index, row in enumerate(task_rows) if row.reference), None)


def _number(value: float) -> str:
    return "" if math.isnan(value) else f"{value:.10g}"
