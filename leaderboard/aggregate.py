"""Aggregation: finished runs in the store -> one row per (task, algorithm, variant, config).

Reads only the store. Each run is scored with the task spec it was run
under (kept in the store), so a later change to a task never rescores old
runs silently. Seeds of the same configuration are summarised as
mean +- sample std (ddof = 1; no std for a single seed).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from suite.metrics import evaluation_metrics, run_metrics
from suite.store import ResultsStore, RunRow
from suite.types import EpisodeRecord, TaskSpec

# Metrics of every task, then those only of tasks with a success condition (SPEC 3).
COMMON_METRICS = ("return", "cost", "cost_rate", "collisions")
SUCCESS_METRICS = ("sr", "vr", "conv_eps")
# The final deterministic policy on held-out layouts (shown when the runs have them).
EVAL_METRICS = ("eval_return", "eval_cost_rate")
SUCCESS_EVAL_METRICS = ("eval_sr", "eval_vr")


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


@dataclass
class LeaderboardRow:
    key: GroupKey
    task: TaskSpec
    runs: list[RunScore] = field(default_factory=list)

    @property
    def seeds(self) -> list[int]:
        return [score.run.key.seed for score in self.runs]

    @property
    def episodes_budget(self) -> int:
        return self.runs[0].run.episodes_budget

    def metric_names(self) -> tuple[str, ...]:
        names = (SUCCESS_METRICS if self.task.has_success else ()) + COMMON_METRICS
        if all("eval_return" in score.metrics for score in self.runs):
            names += (SUCCESS_EVAL_METRICS if self.task.has_success else ()) + EVAL_METRICS
        return names

    def summary(self, metric: str) -> Summary:
        values = np.array([score.metrics[metric] for score in self.runs], dtype=float)
        finite = values[np.isfinite(values)]
        mean = float(finite.mean()) if finite.size else math.nan
        std = float(finite.std(ddof=1)) if finite.size > 1 else math.nan
        return Summary(mean, std, int(finite.size), int(values.size))


def task_from_dict(values: dict) -> TaskSpec:
    """Rebuild the TaskSpec stored with a run (JSON turned tuples into lists)."""
    values = dict(values)
    values["seeds"] = tuple(values.get("seeds", ()))
    if values.get("metric_range") is not None:
        values["metric_range"] = tuple(values["metric_range"])
    return TaskSpec(**values)


def collect(
    stores: ResultsStore | Sequence[ResultsStore], tasks: list[str] | None = None
) -> list[LeaderboardRow]:
    """Every finished run of one or several stores, scored and grouped, in a stable order.

    A run found in several stores (the same key) counts once, from the first.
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
            episodes = store.episodes(run.run_id)
            metrics = run_metrics(episodes, task) | evaluation_metrics(store.evals(run.run_id), task)
            row = rows.setdefault(key, LeaderboardRow(key, task))
            row.runs.append(RunScore(run, episodes, metrics, store.diagnostics(run.run_id)))
    return [rows[key] for key in sorted(rows, key=_order)]


def _order(key: GroupKey) -> tuple:
    return (key.task, key.algorithm, key.variant != "default", key.variant, key.config_hash)


def display_names(rows: list[LeaderboardRow]) -> dict[GroupKey, str]:
    """'sac', 'ds-ahp-sac/no-ahp'; the config hash is added only where needed to tell rows apart."""
    base = {
        row.key: row.key.algorithm + ("" if row.key.variant == "default" else f"/{row.key.variant}")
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
