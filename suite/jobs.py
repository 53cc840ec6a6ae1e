"""What a job names, and the task spec it runs under: no algorithm, no torch, no env.

A :class:`Job` is (task, algorithm, variant, seed) plus the settings that make
it another run (episodes, config overrides, a per-episode budget).
:func:`job_task` turns its task part into the :class:`~suite.types.TaskSpec` it
runs under, from the task registry and protocol definitions alone, so that
readers of the results store (the leaderboard) can tell which stored runs are
a job's without importing any algorithm. :mod:`suite.runner` adds the
algorithm's config and the run key.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

from suite.config import config_to_dict
from suite.errors import ConfigError
from suite.registry import DEFAULT_VARIANT, TASKS
from suite.types import TaskSpec


@dataclass(frozen=True)
class Job:
    task: str
    algorithm: str
    seed: int
    variant: str = DEFAULT_VARIANT
    episodes: int | None = None  # overrides the task's budget
    overrides: tuple[tuple[str, Any], ...] = ()  # config overrides on top of the variant's
    cost_limit: float | None = None  # a per-episode budget d in place of the task's limit

    @property
    def label(self) -> str:
        variant = "" if self.variant == DEFAULT_VARIANT else f"/{self.variant}"
        budget = "" if self.cost_limit is None else f" d={self.cost_limit:g}"
        return f"{self.task}{budget} {self.algorithm}{variant} seed {self.seed}"


def job_task(job: Job) -> TaskSpec:
    """The task spec ``job`` runs under: its task's, with the job's episode budget and
    per-episode cost limit in place (one-line errors for an unknown task or a bad value)."""
    task = TASKS.get(job.task)
    if job.episodes is not None:
        if job.episodes < 1:
            raise ConfigError(f"--episodes must be at least 1, got {job.episodes}")
        task = dataclasses.replace(task, episodes=job.episodes)
    if job.cost_limit is not None:
        task = task.with_episode_budget(check_cost_limit(job.cost_limit))
    return task


def check_cost_limit(value: Any) -> float:
    """A per-episode budget d: a finite number >= 0, or a one-line error naming the fix."""
    try:
        budget = float(value)
    except (TypeError, ValueError):
        raise ConfigError(
            f"--cost-limit must be a number (a per-episode cost budget, e.g. 15), got {value!r}"
        ) from None
    if not (math.isfinite(budget) and budget >= 0):
        raise ConfigError(
            f"--cost-limit must be a finite number >= 0 (a per-episode cost budget), got {value!r}"
        )
    return budget


def task_to_dict(task: TaskSpec) -> dict[str, Any]:
    """The task spec as the results store keeps it (JSON-ready)."""
    return config_to_dict(task)
