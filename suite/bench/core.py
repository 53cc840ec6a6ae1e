"""What every bench section shares: the budget of a run, a measured row, the report, and the
timing loop that turns a piece of work into rates.

Nothing here measures anything on its own; the sections (:mod:`suite.bench.envs`,
:mod:`suite.bench.learners`, :mod:`suite.bench.batch`, :mod:`suite.bench.floor`,
:mod:`suite.bench.numerics`) build on it, and :mod:`suite.bench.report` writes it out.
"""

from __future__ import annotations

import dataclasses
import math
import statistics
from collections.abc import Callable
from dataclasses import dataclass, field

import gymnasium as gym
import numpy as np

BASELINE_ENV_ID = "SafeNav2D-v0"
BENCH_TASK = "nav2d"


@dataclass(frozen=True)
class Budget:
    """How long each measurement runs. Repeats of one measurement are equal in work."""

    name: str = "default"
    env_repeats: int = 5
    update_repeats: int = 5
    train_repeats: int = 3
    env_seconds: float = 0.2  # each env repeat lasts at least this long ...
    env_episodes: float = 1.0  # ... and spans at least this many episodes (so resets count)
    vector_sizes: tuple[int, ...] = (1, 8, 64, 256)
    update_seconds: float = 0.3  # timed update() seconds per repeat, at least
    # train() truncates the update section's episodes here, so that a repeat can end
    # soon after its updates (CVPO learns 75 times in a 300-step episode).
    update_episode_steps: int = 50
    # The floor section: learned updates timed per row (None: update_repeats x 10), and
    # how long each repeat of the matrix-product rates lasts.
    floor_updates: int | None = None
    matmul_seconds: float = 0.2
    matmul_repeats: int = 5
    train_steps: int = 1200  # env steps per training repeat, at least (whole episodes)
    train_episode_steps: int | None = None  # None: the task's episodes (300 steps)
    train_warmup_updates: int = 2  # learned update()s before timing; 2 give the period
    # The batch section (suite.bench.batch): K seeds batched against one, short runs
    batch_members: int = 5
    batch_episodes: int = 6
    batch_warmup_steps: int = 256

    @property
    def floor_update_count(self) -> int:
        return self.floor_updates or max(1, self.update_repeats * 10)

    def with_repeats(self, repeats: int) -> Budget:
        return dataclasses.replace(
            self, env_repeats=repeats, update_repeats=repeats, train_repeats=repeats
        )


DEFAULT_BUDGET = Budget()
# For tests and smoke runs: every row, no meaningful figures.
QUICK_BUDGET = Budget(
    name="quick (figures not meaningful)",
    env_repeats=1, update_repeats=1, train_repeats=1,
    env_seconds=0.0, env_episodes=0.1,
    update_seconds=0.0,
    # One timed update: an on-policy update is a whole rollout of env steps.
    floor_updates=1, matmul_seconds=0.0, matmul_repeats=1,
    train_steps=50, train_episode_steps=50, train_warmup_updates=1,
    batch_members=2, batch_episodes=1, batch_warmup_steps=256,
)


@dataclass(frozen=True)
class Row:
    """One measured figure: its rate in each repeat, and their median."""

    kind: str  # "baseline", "env", "update", "train", "batch", "floor" or "numerics"
    name: str  # env id or algorithm id
    variant: str  # "unwrapped", "gym.make", "vector N=64", an algorithm variant
    metric: str
    unit: str
    rates: tuple[float, ...]  # one per repeat
    note: str = ""
    relative: bool = True  # a rate, so given as a ratio to the baseline too (not a ratio itself)

    @property
    def median(self) -> float:
        return statistics.median(self.rates)


@dataclass
class BenchReport:
    """What one `suite bench` run measured, and on what."""

    rows: list[Row] = field(default_factory=list)
    skipped: list[tuple[str, str]] = field(default_factory=list)  # (what, why)
    baseline_start: tuple[float, ...] = ()
    baseline_end: tuple[float, ...] = ()
    load_start: float = 0.0  # 1-minute load averages
    load_end: float = 0.0
    torch_version: str = ""
    torch_threads: int = 0
    code_version: str = ""
    started: str = ""
    seconds: float = 0.0
    budget: Budget = DEFAULT_BUDGET

    @property
    def baseline(self) -> float:
        return statistics.median(self.baseline_start + self.baseline_end)

    def ratio(self, row: Row) -> float:
        return row.median / self.baseline if row.relative else math.nan

    def baseline_row(self) -> Row:
        return Row("baseline", BASELINE_ENV_ID, "unwrapped", "env_steps_per_second",
                   "env steps/s", self.baseline_start + self.baseline_end,
                   f"random actions; {len(self.baseline_start)} repeats at the start, "
                   f"{len(self.baseline_end)} at the end")


# -- timing -----------------------------------------------------------------------

# Asked for a number of units of work, does at least that many and returns
# (units done, seconds timed).
Work = Callable[[int], tuple[float, float]]


def repeated_rates(work: Work, *, repeats: int, min_seconds: float, units: int) -> tuple[float, ...]:
    """Units per second of ``repeats`` equal calls of ``work``, each lasting ``min_seconds``.

    Warm-up calls come first and are discarded (first-call costs: imports,
    allocators, caches); they double the units until one call lasts
    ``min_seconds``, and the repeats then use that many, as ``timeit`` does.
    ``min_seconds=0`` skips the warm-up (``--quick``: rows, not figures).
    """
    units = max(1, units)
    while min_seconds > 0:
        _, seconds = work(units)
        if seconds >= min_seconds:
            break
        units *= 2
    rates = []
    for _ in range(repeats):
        done, seconds = work(units)
        rates.append(done / max(seconds, 1e-9))
    return tuple(rates)


def random_actions(space: gym.Space, count: int, seed: int, leading: tuple[int, ...] = ()):
    """(count, *leading, *space.shape) uniform float32 actions of a Box space."""
    rng = np.random.default_rng(seed)
    return rng.uniform(space.low, space.high, (count, *leading, *space.shape)).astype(np.float32)
