"""Per-run metrics of SPEC 3, computed from the training episodes.

- SR: fraction of the metric window's episodes that reached the goal.
- VR: per episode, the fraction of its steps with c > 0; averaged over the window.
- Conv. Eps.: the first episode (1-based) at which the success rate over the
  last ``convergence_window`` episodes reaches ``convergence_threshold``; the
  window must be full, so it is never earlier than the window length. None
  when never reached.
- return, cost, cost rate (episode cost / length), collisions: window means.

The metric window is the last ``task.metric_window`` episodes, or the 1-based
inclusive range ``task.metric_range`` when the task sets one (the sweeps).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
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
    if task.has_success:
        converged = convergence_episode(
            arrays.success, task.convergence_window, task.convergence_threshold
        )
        metrics["sr"] = _mean(arrays.success[window].astype(float))
        metrics["vr"] = _mean(arrays.violation_fraction[window])
        metrics["conv_eps"] = math.nan if converged is None else float(converged)
    return metrics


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
