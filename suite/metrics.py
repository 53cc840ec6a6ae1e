"""Per-run metrics of SPEC 3, computed from the training episodes.

- SR: fraction of the metric window's episodes that reached the goal.
- VR: per episode, the fraction of its steps with c > 0; averaged over the window.
- Conv. Eps.: the first episode (1-based) at which the success rate over the
  last ``convergence_window`` episodes reaches ``convergence_threshold``; the
  window must be full, so it is never earlier than the window length. None
  when never reached.
- return, cost, cost rate (episode cost / length), collisions: window means.

Budget metrics (SPEC 4.7): the constraint is on the episode cost, against each
episode's budget d = ``task.episode_budget(length)`` (the per-episode limit,
or in the study's per-step form the limit x that episode's own length).

- episode_budget: the window's mean d.
- cost_over_budget: the window's mean episode cost / its mean d (NaN where d
  is 0: the ratio has no meaning; ``feasible`` still does).
- feasible: 1.0 where the window's mean episode cost <= its mean d, else 0.0.
  The same quantity the constrained methods are held to, read where the
  board reads everything else (the final window), so one seed is one verdict.
- training_cost: the cost paid over every training episode (the window
  ignored): what safe exploration costs on the way, its regret.
- training_violation: the sum over every training episode of
  max(0, cost - d), the part of that cost above the budget.

Multiplier metrics, from the per-episode diagnostics ``lam`` and
``lam_at_clip`` that Lagrangian methods report (each the mean over that
episode's updates): lam_max, lam_final, and lam_clip_fraction (the mean over
the episodes with updates of the fraction of their updates at the clip).

The metric window is the last ``task.metric_window`` episodes, or the 1-based
inclusive range ``task.metric_range`` when the task sets one (the sweeps).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from suite.types import EpisodeRecord, TaskSpec


@dataclass(frozen=True)
class EpisodeArrays:
    """Column view of a run's episode records, in episode order."""

    episode_return: np.ndarray
    episode_cost: np.ndarray
    length: np.ndarray
    violation_steps: np.ndarray
    success: np.ndarray  # bool
    collisions: np.ndarray

    @classmethod
    def from_records(cls, records: Sequence[EpisodeRecord]) -> EpisodeArrays:
        def column(name: str, dtype: type) -> np.ndarray:
            return np.array([getattr(record, name) for record in records], dtype=dtype)

        return cls(
            episode_return=column("episode_return", float),
            episode_cost=column("episode_cost", float),
            length=column("length", float),
            violation_steps=column("violation_steps", float),
            success=column("success", bool),
            collisions=column("collisions", float),
        )

    @property
    def violation_fraction(self) -> np.ndarray:
        return self.violation_steps / np.maximum(self.length, 1.0)

    @property
    def cost_rate(self) -> np.ndarray:
        return self.episode_cost / np.maximum(self.length, 1.0)

    def budget(self, task: TaskSpec) -> np.ndarray:
        """Each episode's budget d (SPEC 4.7), as ``task.episode_budget`` of its length."""
        return np.array([task.episode_budget(length) for length in self.length], dtype=float)


def metric_slice(num_episodes: int, task: TaskSpec) -> slice:
    if task.metric_range is not None:
        first, last = task.metric_range
        return slice(first - 1, min(last, num_episodes))
    return slice(max(0, num_episodes - task.metric_window), num_episodes)


def convergence_episode(success: np.ndarray, window: int, threshold: float) -> int | None:
    """First 1-based episode whose trailing ``window``-episode success rate >= threshold."""
    if len(success) < window:
        return None
    rates = np.convolve(success.astype(float), np.ones(window) / window, mode="valid")
    # Compare with a small tolerance: 18/20 must count as 0.90 despite rounding.
    hits = np.flatnonzero(rates >= threshold - 1e-9)
    return None if hits.size == 0 else int(hits[0]) + window


def run_metrics(records: Sequence[EpisodeRecord], task: TaskSpec) -> dict[str, float]:
    """The leaderboard's per-run numbers. Conv. Eps. is NaN when never reached."""
    arrays = EpisodeArrays.from_records(records)
    window = metric_slice(len(records), task)
    metrics = {
        "return": _mean(arrays.episode_return[window]),
        "cost": _mean(arrays.episode_cost[window]),
        "cost_rate": _mean(arrays.cost_rate[window]),
        "collisions": _mean(arrays.collisions[window]),
        "episodes": float(len(records)),
    }
    metrics |= budget_metrics(arrays, task, window)
    if task.has_success:
        converged = convergence_episode(
            arrays.success, task.convergence_window, task.convergence_threshold
        )
        metrics["sr"] = _mean(arrays.success[window].astype(float))
        metrics["vr"] = _mean(arrays.violation_fraction[window])
        metrics["conv_eps"] = math.nan if converged is None else float(converged)
    return metrics


def budget_metrics(arrays: EpisodeArrays, task: TaskSpec, window: slice) -> dict[str, float]:
    """Episode cost against the budget d (see the module docstring); NaN without episodes."""
    budget = arrays.budget(task)
    mean_cost = _mean(arrays.episode_cost[window])
    mean_budget = _mean(budget[window])
    if math.isnan(mean_cost):
        feasible = ratio = math.nan
    else:
        # A tolerance, so that a cost exactly at a per-step budget is not lost to rounding.
        feasible = float(mean_cost <= mean_budget + 1e-9 * max(1.0, abs(mean_budget)))
        ratio = mean_cost / mean_budget if mean_budget > 0 else math.nan
    return {
        "episode_budget": mean_budget,
        "cost_over_budget": ratio,
        "feasible": feasible,
        "training_cost": float(arrays.episode_cost.sum()) if len(budget) else math.nan,
        "training_violation": (
            float(np.maximum(0.0, arrays.episode_cost - budget).sum()) if len(budget) else math.nan
        ),
    }


def multiplier_metrics(diagnostics: Mapping[str, Sequence[tuple[int, float]]]) -> dict[str, float]:
    """lam_max, lam_final and lam_clip_fraction of a run's diagnostics; {} without ``lam``.

    ``diagnostics``: name -> [(episode, value)] in episode order, each value
    the mean over that episode's updates (``ResultsStore.diagnostics``).
    lam_clip_fraction is NaN where the algorithm does not report ``lam_at_clip``.
    """
    lam = [value for _, value in diagnostics.get("lam", ())]
    if not lam:
        return {}
    at_clip = [value for _, value in diagnostics.get("lam_at_clip", ())]
    return {
        "lam_max": float(max(lam)),
        "lam_final": float(lam[-1]),
        "lam_clip_fraction": _mean(np.array(at_clip, dtype=float)),
    }


def evaluation_metrics(records: Sequence[EpisodeRecord], task: TaskSpec) -> dict[str, float]:
    """Means over the held-out evaluation episodes of the deterministic policy."""
    if not records:
        return {}
    arrays = EpisodeArrays.from_records(records)
    metrics = {
        "eval_return": _mean(arrays.episode_return),
        "eval_cost_rate": _mean(arrays.cost_rate),
    }
    if task.has_success:
        metrics["eval_sr"] = _mean(arrays.success.astype(float))
        metrics["eval_vr"] = _mean(arrays.violation_fraction)
    return metrics


def rolling_mean(values: np.ndarray, window: int) -> np.ndarray:
    """Trailing mean over up to ``window`` values (shorter at the start), same length."""
    values = np.asarray(values, dtype=float)
    cumulative = np.concatenate([[0.0], np.cumsum(values)])
    index = np.arange(1, len(values) + 1)
    start = np.maximum(0, index - window)
    return (cumulative[index] - cumulative[start]) / (index - start)


def _mean(values: np.ndarray) -> float:
    return float(np.mean(values)) if len(values) else math.nan
