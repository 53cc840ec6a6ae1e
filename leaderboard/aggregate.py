"""Aggregation: finished runs in the store -> one row per (task, algorithm, variant, config).

Reads only the store. Each run is scored with the task spec it was run
under (kept in the store), so a later change to a task never rescores old
runs silently. Seeds of the same configuration are summarised as
mean +- sample std (ddof = 1; no std for a single seed), and, for the
comparison, as an IQM with a 95% stratified-bootstrap CI and Welch's p-value
against the task's reference row (``leaderboard.stats``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from leaderboard.stats import iqm, stratified_bootstrap_ci, welch_t_test
from suite.metrics import evaluation_metrics, run_metrics
from suite.registry import DEFAULT_VARIANT
from suite.store import ResultsStore, RunRow
from suite.types import EpisodeRecord, TaskSpec

# Metrics of every task, then those only of tasks with a success condition (SPEC 3).
COMMON_METRICS = ("return", "cost", "cost_rate", "collisions")
SUCCESS_METRICS = ("sr", "vr", "conv_eps")
# The final deterministic policy on held-out layouts (shown when the runs have them).
EVAL_METRICS = ("eval_return", "eval_cost_rate")
SUCCESS_EVAL_METRICS = ("eval_sr", "eval_vr")
# The numbers a comparison is read from: IQM, CI and Welch's p are shown for these.
SUCCESS_HEADLINE_METRICS = ("sr", "vr")
HEADLINE_METRICS = ("return", "cost_rate")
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


@dataclass
class RunScore:
    run: RunRow
    episodes: list[EpisodeRecord]
    metrics: dict[str, float]
    diagnostics: dict[str, list[tuple[int, float]]] = field(default_factory=dict)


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

    ``p_value`` is NaN on the reference row itself, where the task has no
    reference row, and where Welch's test is degenerate (see ``welch_t_test``).
    """

    summary: Summary
    iqm: float
    ci_low: float
    ci_high: float
    p_value: float


@dataclass
class LeaderboardRow:
    """The runs of one configuration on one task (a protocol's row may have none yet)."""

    key: GroupKey
    task: TaskSpec
    runs: list[RunScore] = field(default_factory=list)
    reference: bool = False  # the row Welch's test compares the task's other rows against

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
        names = (SUCCESS_METRICS if self.task.has_success else ()) + COMMON_METRICS
        if with_evaluations:
            names += (SUCCESS_EVAL_METRICS if self.task.has_success else ()) + EVAL_METRICS
        return names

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

    def _all_values(self, metric: str) -> np.ndarray:
        # A run without held-out evaluations has no eval metrics: NaN, not an error.
        return np.array([score.metrics.get(metric, math.nan) for score in self.runs], dtype=float)


def row_statistics(rows: Sequence[LeaderboardRow]) -> dict[GroupKey, dict[str, MetricStatistics]]:
    """Every row's every metric: summary, IQM, bootstrap CI, p-value against the task's reference.

    The CI resamples the row's seeds (one task, one stratum); the generator is
    seeded, so the same store always gives the same table.
    """
    references = {row.key.task: row for row in rows if row.reference}
    statistics: dict[GroupKey, dict[str, MetricStatistics]] = {}
    for row in rows:
        reference = references.get(row.key.task)
        per_metric = {}
        for metric in row.metric_names(with_evaluations=True):
            values = row.values(metric)
            low, high = stratified_bootstrap_ci([values])
            p_value = (
                math.nan
                if reference is None or reference is row
                else welch_t_test(values, reference.values(metric))[2]
            )
            per_metric[metric] = MetricStatistics(
                row.summary(metric), iqm(values), low, high, p_value
            )
        statistics[row.key] = per_metric
    return statistics


def task_from_dict(values: dict) -> TaskSpec:
    """Rebuild the TaskSpec stored with a run (JSON turned tuples into lists)."""
    values = dict(values)
    values["seeds"] = tuple(values.get("seeds", ()))
    if values.get("metric_range") is not None:
        values["metric_range"] = tuple(values["metric_range"])
    return TaskSpec(**values)


def score_run(store: ResultsStore, run: RunRow, task: TaskSpec) -> RunScore:
    """A finished run's episodes, metrics (scored under ``task``) and diagnostics."""
    episodes = store.episodes(run.run_id)
    metrics = run_metrics(episodes, task) | evaluation_metrics(store.evals(run.run_id), task)
    return RunScore(run, episodes, metrics, store.diagnostics(run.run_id))


def collect(
    stores: ResultsStore | Sequence[ResultsStore],
    tasks: list[str] | None = None,
    reference: str | None = None,
) -> list[LeaderboardRow]:
    """Every finished run of one or several stores, scored and grouped, in a stable order.

    A run found in several stores (the same key) counts once, from the first.
    ``reference`` ('ds-ahp-sac', 'ds-ahp-sac/no-ahp') marks, in each task, the
    row Welch's test compares against: where exactly one row of the task has
    that algorithm and variant (several config hashes would make it ambiguous).
    """
    if isinstance(stores, ResultsStore):
        stores = [stores]
    rows: dict[GroupKey, LeaderboardRow] = {}
    seen: set = set()
    for store in stores:
        for run in store.runs():
            if (tasks is not None and run.key.task not in tasks) or run.key in seen:
                continue
            seen.add(run.key)
            key = GroupKey(run.key.task, run.key.algorithm, run.key.variant, run.key.config_hash)
            task = task_from_dict(run.task_spec)
            row = rows.setdefault(key, LeaderboardRow(key, task))
            row.runs.append(score_run(store, run, task))
    ordered = [rows[key] for key in sorted(rows, key=_order)]
    if reference is not None:
        _mark_reference(ordered, reference)
    return ordered


def _mark_reference(rows: list[LeaderboardRow], reference: str) -> None:
    algorithm, _, variant = reference.partition("/")
    for task in dict.fromkeys(row.key.task for row in rows):
        matches = [
            row for row in rows
            if row.key.task == task
            and (row.key.algorithm, row.key.variant) == (algorithm, variant or DEFAULT_VARIANT)
        ]
        if len(matches) == 1:
            matches[0].reference = True


def _order(key: GroupKey) -> tuple:
    return (key.task, key.algorithm, key.variant != DEFAULT_VARIANT, key.variant, key.config_hash)


def display_names(rows: list[LeaderboardRow]) -> dict[GroupKey, str]:
    """'sac', 'ds-ahp-sac/no-ahp'; the config hash is added only where needed to tell rows apart."""
    base = {
        row.key: row.key.algorithm
        + ("" if row.key.variant == DEFAULT_VARIANT else f"/{row.key.variant}")
        for row in rows
    }
    names = {}
    for row in rows:
        clashes = [
            other for other in rows
            if other.key.task == row.key.task and base[other.key] == base[row.key]
        ]
        names[row.key] = base[row.key] + (f" [{row.key.config_hash[:6]}]" if len(clashes) > 1 else "")
    return names
