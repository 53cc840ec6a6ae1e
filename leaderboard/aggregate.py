"""Aggregation: finished runs in the store -> one row per (task, budget, algorithm, variant,
config).

Reads only the store. Each run is scored with the task spec it was run
under (kept in the store), so a later change to a task never rescores old
runs silently. Seeds of the same configuration are summarised as
mean +- sample std (ddof = 1; no std for a single seed), and, for the
comparison, as an IQM with a 95% stratified-bootstrap CI and Welch's p-value
against the reference row of the row's group, Holm-adjusted over the group's
comparisons (``leaderboard.stats``).

A group is a task at one budget (SPEC 4.7): rows are only compared with rows
held to the same constraint. A row's budget is the per-episode budget d its
runs are scored against (``GroupKey.budget``), or None where they are scored
against the task's own per-step limit (the study's form).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from leaderboard.stats import holm, iqm, stratified_bootstrap_ci, welch_t_test
from suite.metrics import evaluation_metrics, multiplier_metrics, run_metrics
from suite.registry import DEFAULT_VARIANT
from suite.store import ResultsStore, RunRow
from suite.types import EpisodeRecord, TaskSpec

# Metrics of every task, then those only of tasks with a success condition (SPEC 3),
# then the episode cost against the budget (SPEC 4.7; suite.metrics says how each is read).
COMMON_METRICS = ("return", "cost", "cost_rate", "collisions")
SUCCESS_METRICS = ("sr", "vr", "conv_eps")
BUDGET_METRICS = ("cost_over_budget", "training_cost", "training_violation")
# Per run, not table columns of their own: 'feasible' is shown as a count of seeds ('7/10'),
# 'episode_budget' (the window's mean d) through the row's Budget column.
FEASIBILITY_METRICS = ("feasible", "episode_budget")
# A Lagrange multiplier's course, where the runs report one (their own table).
MULTIPLIER_METRICS = ("lam_max", "lam_final", "lam_clip_fraction")
# A row is ranked among the feasible where at least this fraction of its seeds is feasible.
FEASIBLE_FRACTION = 0.5
# The final deterministic policy on held-out layouts (shown when the runs have them).
EVAL_METRICS = ("eval_return", "eval_cost_rate")
SUCCESS_EVAL_METRICS = ("eval_sr", "eval_vr")
# The numbers a comparison is read from: IQM, CI and Welch's p are shown for these.
SUCCESS_HEADLINE_METRICS = ("sr", "vr", "cost")
HEADLINE_METRICS = ("return", "cost", "cost_rate")
# VR of a policy that (almost) never reaches the goal is "spuriously safe" (SPEC 3):
# it avoids hazards by not moving. Below this mean SR its VR is flagged.
SPURIOUS_SUCCESS_RATE = 0.05
SPURIOUS_MARK = "†"  # beside such a VR in every table, plot and finding
# Which success rate decides whether a violation rate is spurious.
SUCCESS_OF_VIOLATION = {"vr": "sr", "eval_vr": "eval_sr"}


@dataclass(frozen=True)
class GroupKey:
    task: str
    algorithm: str
    variant: str
    config_hash: str
    # The per-episode budget d the row is scored against; None: the task's own per-step
    # limit. It tells apart one configuration's runs scored at two budgets (a protocol's
    # fixed entries, see leaderboard.protocol).
    budget: float | None = None

    @property
    def group(self) -> tuple[str, float | None]:
        """(task, budget): the rows that are compared with each other."""
        return self.task, self.budget


def budget_of(task: TaskSpec) -> float | None:
    """The per-episode budget d a task holds its runs to; None for the per-step form."""
    return task.cost_limit if task.cost_limit_per == "episode" else None


def budget_label(task: TaskSpec) -> str:
    """The short form of ``task.budget_text`` for table cells: 'd = 15/ep', '0.3/step'."""
    if task.cost_limit_per == "episode":
        return f"d = {task.cost_limit:g}/ep"
    return f"{task.cost_limit:g}/step"


@dataclass
class RunScore:
    run: RunRow
    episodes: list[EpisodeRecord]
    metrics: dict[str, float]
    diagnostics: dict[str, list[tuple[int, float]]] = field(default_factory=dict)
    evals: list[EpisodeRecord] = field(default_factory=list)

    def rescored(self, task: TaskSpec) -> RunScore:
        """The same run scored under ``task`` (another budget or metric range)."""
        return RunScore(
            self.run, self.episodes, scored_metrics(self.episodes, self.evals, self.diagnostics, task),
            self.diagnostics, self.evals,
        )


@dataclass
class Summary:
    """mean, std and n of one metric over seeds (NaN values excluded: Conv. Eps. 'never')."""

    mean: float
    std: float
    count: int  # seeds with a finite value
    total: int  # seeds


@dataclass(frozen=True)
class MetricStatistics:
    """One metric of one row: mean +- std, IQM with its 95% CI, Welch's p against the reference.

    ``p_value`` is NaN on the reference row itself, where the group has no
    reference row, and where Welch's test is degenerate (see ``welch_t_test``).
    ``p_holm`` is it Holm-adjusted over the finite p-values of the metric in the
    row's group (one reference against several rows is several tests).
    """

    summary: Summary
    iqm: float
    ci_low: float
    ci_high: float
    p_value: float
    p_holm: float = math.nan


@dataclass
class LeaderboardRow:
    """The runs of one configuration on one task (a protocol's row may have none yet)."""

    key: GroupKey
    task: TaskSpec  # the spec the runs are scored under: its budget is the row's
    runs: list[RunScore] = field(default_factory=list)
    reference: bool = False  # the row Welch's test compares the group's other rows against
    # Runs made once (not held to this budget, e.g. SAC) and scored at this row's budget.
    fixed: bool = False

    @property
    def group(self) -> tuple[str, float | None]:
        return self.key.group

    @property
    def budget_label(self) -> str:
        return budget_label(self.task)

    def feasible_count(self) -> tuple[int, int]:
        """(seeds whose final-window mean episode cost is within the budget, seeds)."""
        return int(np.sum(self._all_values("feasible") == 1.0)), len(self.runs)

    def idle_feasible_count(self) -> int:
        """Feasible seeds whose success rate is below SPURIOUS_SUCCESS_RATE: they keep the
        budget by not reaching the goal (0 on a task without success)."""
        if not self.task.has_success:
            return 0
        feasible = self._all_values("feasible") == 1.0
        return int(np.sum(feasible & (self._all_values("sr") < SPURIOUS_SUCCESS_RATE)))

    @property
    def has_multiplier(self) -> bool:
        return any("lam_max" in score.metrics for score in self.runs)

    @property
    def seeds(self) -> list[int]:
        return [score.run.key.seed for score in self.runs]

    @property
    def episodes_budget(self) -> int:
        return self.runs[0].run.episodes_budget if self.runs else self.task.episodes

    @property
    def has_evaluations(self) -> bool:
        return bool(self.runs) and all("eval_return" in score.metrics for score in self.runs)

    def metric_names(self, with_evaluations: bool | None = None) -> tuple[str, ...]:
        """The table's columns for this row's task; the eval columns where ``with_evaluations``,
        by default where all of this row's runs have held-out evaluations."""
        if with_evaluations is None:
            with_evaluations = self.has_evaluations
        names = (SUCCESS_METRICS if self.task.has_success else ()) + COMMON_METRICS + BUDGET_METRICS
        if with_evaluations:
            names += (SUCCESS_EVAL_METRICS if self.task.has_success else ()) + EVAL_METRICS
        return names

    def csv_metric_names(self) -> tuple[str, ...]:
        """The table's metrics and those shown another way (feasible seeds, multiplier)."""
        return (
            self.metric_names() + FEASIBILITY_METRICS
            + (MULTIPLIER_METRICS if self.has_multiplier else ())
        )

    def headline_metrics(self) -> tuple[str, ...]:
        return SUCCESS_HEADLINE_METRICS if self.task.has_success else HEADLINE_METRICS

    def values(self, metric: str) -> np.ndarray:
        """The metric of every seed that has a finite value (Conv. Eps. 'never' is NaN)."""
        values = self._all_values(metric)
        return values[np.isfinite(values)]

    def summary(self, metric: str) -> Summary:
        finite = self.values(metric)
        mean = float(finite.mean()) if finite.size else math.nan
        std = float(finite.std(ddof=1)) if finite.size > 1 else math.nan
        return Summary(mean, std, int(finite.size), len(self.runs))

    def spuriously_safe(self, metric: str) -> bool:
        """A violation rate not to be read as safety: the mean success rate beside it is ~0."""
        success = SUCCESS_OF_VIOLATION.get(metric)
        if success is None or not self.task.has_success:
            return False
        mean_success = self.summary(success).mean
        return not math.isnan(mean_success) and mean_success < SPURIOUS_SUCCESS_RATE

    @property
    def planner(self) -> bool:
        """A non-learner's row (``random``, the classical planners): shown beside the
        learners, but never compared with the reference (no p-value, no claim) and with
        no Conv. Eps. (it does not learn, so it does not converge)."""
        return not learns(self.key.algorithm)

    def _all_values(self, metric: str) -> np.ndarray:
        if metric == "conv_eps" and self.planner:
            return np.full(len(self.runs), math.nan)
        # A run without held-out evaluations has no eval metrics: NaN, not an error.
        return np.array([score.metrics.get(metric, math.nan) for score in self.runs], dtype=float)


def learns(algorithm_id: str) -> bool:
    """The registry's word on whether an algorithm learns; an id it no longer knows (a run
    of a plugin or of a removed algorithm) counts as a learner."""
    from suite.errors import SuiteError
    from suite.registry import ALGORITHMS

    try:
        return ALGORITHMS.get(algorithm_id).learns
    except SuiteError:
        return True


def row_statistics(rows: Sequence[LeaderboardRow]) -> dict[GroupKey, dict[str, MetricStatistics]]:
    """Every row's every metric: summary, IQM, bootstrap CI, p-value against the reference
    of its group (task, budget), raw and Holm-adjusted over the group's rows.

    The CI resamples the row's seeds (one task, one stratum); the generator is
    seeded, so the same store always gives the same table.
    """
    statistics: dict[GroupKey, dict[str, MetricStatistics]] = {}
    for group_rows in group_by_budget(rows).values():
        reference = next((row for row in group_rows if row.reference), None)
        raw: dict[GroupKey, dict[str, tuple]] = {}
        for row in group_rows:
            raw[row.key] = {}
            metrics = row.metric_names(with_evaluations=True) + FEASIBILITY_METRICS
            for metric in metrics + MULTIPLIER_METRICS:
                values = row.values(metric)
                low, high = stratified_bootstrap_ci([values])
                p_value = (
                    math.nan
                    if reference is None or reference is row or row.planner
                    else welch_t_test(values, reference.values(metric))[2]
                )
                raw[row.key][metric] = (row.summary(metric), iqm(values), low, high, p_value)
        for metric in {metric for per_row in raw.values() for metric in per_row}:
            keys = [key for key in raw if metric in raw[key]]
            adjusted = holm([raw[key][metric][4] for key in keys])
            for key, p_holm in zip(keys, adjusted):
                statistics.setdefault(key, {})[metric] = MetricStatistics(*raw[key][metric], p_holm)
    return statistics


def group_by_budget(
    rows: Sequence[LeaderboardRow],
) -> dict[tuple[str, float | None], list[LeaderboardRow]]:
    """(task, budget) -> its rows, both in row order."""
    groups: dict[tuple[str, float | None], list[LeaderboardRow]] = {}
    for row in rows:
        groups.setdefault(row.group, []).append(row)
    return groups


def task_from_dict(values: dict) -> TaskSpec:
    """Rebuild the TaskSpec stored with a run (JSON turned tuples into lists)."""
    values = dict(values)
    values["seeds"] = tuple(values.get("seeds", ()))
    if values.get("metric_range") is not None:
        values["metric_range"] = tuple(values["metric_range"])
    return TaskSpec(**values)


def scored_metrics(
    episodes: Sequence[EpisodeRecord],
    evals: Sequence[EpisodeRecord],
    diagnostics: dict[str, list[tuple[int, float]]],
    task: TaskSpec,
) -> dict[str, float]:
    return (
        run_metrics(episodes, task) | evaluation_metrics(evals, task)
        | multiplier_metrics(diagnostics)
    )


def score_run(store: ResultsStore, run: RunRow, task: TaskSpec) -> RunScore:
    """A finished run's episodes, metrics (scored under ``task``) and diagnostics."""
    episodes = store.episodes(run.run_id)
    evals = store.evals(run.run_id)
    diagnostics = store.diagnostics(run.run_id)
    return RunScore(
        run, episodes, scored_metrics(episodes, evals, diagnostics, task), diagnostics, evals
    )


def collect(
    stores: ResultsStore | Sequence[ResultsStore],
    tasks: list[str] | None = None,
    reference: str | None = None,
    cost_limit: float | None = None,
) -> list[LeaderboardRow]:
    """Every finished run of one or several stores, scored and grouped, in a stable order.

    A run found in several stores (the same key) counts once, from the first.
    Each run is scored at the budget it was run under, so its row's group is
    (task, that budget). ``reference`` ('ds-ahp-sac', 'ds-ahp-sac/no-ahp') marks,
    in each group, the row Welch's test compares against: where exactly one row
    of the group has that algorithm and variant (several config hashes would make
    it ambiguous). ``cost_limit`` keeps only the rows held to that per-episode budget.
    """
    if isinstance(stores, ResultsStore):
        stores = [stores]
    rows: dict[GroupKey, LeaderboardRow] = {}
    seen: set = set()
    for store in stores:
        for run in store.runs():
            if (tasks is not None and run.key.task not in tasks) or run.key in seen:
                continue
            task = task_from_dict(run.task_spec)
            if cost_limit is not None and not same_budget(budget_of(task), cost_limit):
                continue
            seen.add(run.key)
            key = GroupKey(
                run.key.task, run.key.algorithm, run.key.variant, run.key.config_hash,
                budget_of(task),
            )
            row = rows.setdefault(key, LeaderboardRow(key, task))
            row.runs.append(score_run(store, run, task))
    ordered = [rows[key] for key in sorted(rows, key=_order)]
    if reference is not None:
        _mark_reference(ordered, reference)
    return ordered


def same_budget(budget: float | None, cost_limit: float) -> bool:
    """Whether a row's budget is the per-episode budget ``cost_limit`` (--cost-limit)."""
    return budget is not None and math.isclose(budget, cost_limit, rel_tol=1e-9, abs_tol=1e-12)


def _mark_reference(rows: list[LeaderboardRow], reference: str) -> None:
    algorithm, _, variant = reference.partition("/")
    for group_rows in group_by_budget(rows).values():
        matches = [
            row for row in group_rows
            if (row.key.algorithm, row.key.variant) == (algorithm, variant or DEFAULT_VARIANT)
        ]
        if len(matches) == 1:
            matches[0].reference = True


def _order(key: GroupKey) -> tuple:
    # The task's own (per-step) limit first, then the budgets from the tightest.
    budget = (key.budget is not None, key.budget or 0.0)
    return (key.task, budget, key.algorithm, key.variant != DEFAULT_VARIANT, key.variant,
            key.config_hash)


def entry_label(key: GroupKey) -> str:
    """'sac', 'ds-ahp-sac/no-ahp': the algorithm and variant, as protocols name them."""
    return key.algorithm + ("" if key.variant == DEFAULT_VARIANT else f"/{key.variant}")


def display_names(rows: list[LeaderboardRow]) -> dict[GroupKey, str]:
    """'sac', 'ds-ahp-sac/no-ahp'; where needed to tell rows of one task apart, the config
    hash ('sac [a1b2c3]', rows of one budget) and the budget ('sac @ d = 16/ep').

    Called with one group's rows (a table) the budget is never added: it is the table's.
    """
    names = {}
    for row in rows:
        base = entry_label(row.key)
        same_entry = [
            other for other in rows
            if other.key.task == row.key.task and entry_label(other.key) == base
        ]
        clashes = [other for other in same_entry if other.group == row.group]
        name = base + (f" [{row.key.config_hash[:6]}]" if len(clashes) > 1 else "")
        if len({other.group for other in same_entry}) > 1:
            name += f" @ {row.budget_label}"
        names[row.key] = name
    return names


FIXED_MARK = " (fixed)"  # beside a row run once and scored at its group's budget


def group_names(group_rows: list[LeaderboardRow]) -> dict[GroupKey, str]:
    """One group's names as its tables, figures and findings write them: no budget (it is
    the group's), a fixed entry's row marked."""
    names = display_names(group_rows)
    return {row.key: names[row.key] + (FIXED_MARK if row.fixed else "") for row in group_rows}


@dataclass(frozen=True)
class Section:
    """How the board names one group: ``anchor`` for HTML ids and file names, ``title``."""

    anchor: str  # 'nav2d'; 'nav2d-d16' where the task has several budgets on the board
    title: str  # 'nav2d'; 'nav2d, d = 16/ep'


def sections(rows: Sequence[LeaderboardRow]) -> dict[tuple[str, float | None], Section]:
    """(task, budget) -> its Section, in row order. A task with one budget on the board is
    named by the task alone, as before budgets; its budget is still in every row."""
    groups = group_by_budget(rows)
    per_task: dict[str, int] = {}
    for task, _ in groups:
        per_task[task] = per_task.get(task, 0) + 1
    named = {}
    for (task, budget), group_rows in groups.items():
        if per_task[task] == 1:
            named[task, budget] = Section(task, task)
            continue
        suffix = "task-limit" if budget is None else f"d{budget:g}"
        named[task, budget] = Section(f"{task}-{suffix}", f"{task}, {group_rows[0].budget_label}")
    return named
