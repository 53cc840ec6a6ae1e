"""`suite bench`: env, update and training throughput in one run, as ratios to a baseline.

Timings on a shared machine move with its load. So every figure here is the
median over repeats, taken in one process and one run beside a **baseline**
measured in the same run, and each is also given as a ratio to it; compare
ratios across runs and machines, not absolute figures. Nothing here is
asserted on in tests.

- **baseline**: env steps per second of one unwrapped ``SafeNav2D-v0`` with
  random actions, measured at the start and again at the end of the run, 3
  repeats at least each time (its value is the median of both sets; the two
  halves are reported, so drift shows). A ratio is ``median / baseline``: for an env, its speed
  relative to the NumPy reference; for updates, updates per baseline env step
  (0.01: one update costs as much as 100 env steps); for training, the
  fraction of raw env speed that training keeps.
- **envs** (``env`` rows): every env id the suite registers (entry point in
  ``envs``), with seeded random actions drawn before timing, ``unwrapped``
  (the env's own step) and through ``gym.make`` (its wrappers, TimeLimit
  where registered); the unwrapped env is reset at the registered episode
  limit, so both do the same episodes. Resets count: each repeat spans at
  least one whole episode and resets inside the timed loop. Ids with a vector
  entry point (the NumPy ``SafeNav2DVectorEnv``) also run as a vector env at
  N worlds, in world-steps per second (one call at N worlds counts N). An id
  whose optional engine is not installed is skipped, with the reason.
- **updates** (``update`` rows): every registered learner (not the non-learners
  registered with ``learns=False``, ``random`` and the planners; not entries described
  as "test only"), built as the runner builds it on
  ``nav2d`` with its full default config. One **update** is one ``update()``
  call that learned (returned diagnostics): for the off-policy learners (SAC
  and its kin, CVPO) ``gradient_steps`` gradient steps on a batch, due every
  ``update_every`` env steps; for the on-policy learners (PPO-Lag, CPO) one
  whole rollout's learning (PPO: ``epochs`` passes of mini-batches; CPO: the
  trust-region step and the value epochs), due every ``rollout_length`` env
  steps. Only those calls are timed, while ``suite.rollout.train`` feeds the
  learner with its own actions, in episodes it truncates at 50 steps (what an
  update costs does not depend on episode length; short episodes let a
  repeat end soon after its updates); rows give updates per second and env steps
  learned per second (updates per second times the env steps per update,
  as observed), which is the figure that compares the two families.
- **train** (``train`` rows): env steps per second of ``suite.rollout.train``
  on ``nav2d``, learning included, per algorithm (the non-learners too: ``random``
  is the loop's ceiling, the planners' rows their cost per step). After a warm-up
  that lasts until the learner has learned (and, by default, learned twice, which
  gives its learning period; one episode for a non-learner), each repeat
  trains whole episodes covering at least ``train_steps`` env steps and at
  least one learning period, so an on-policy window holds a rollout update.
- **batch** (``batch`` rows): K seeds of each seed-batchable algorithm
  trained as one batched ensemble, as a multiple of one seed's time
  (:mod:`suite.bench_batch`); these are ratios already, with no baseline ratio.
- **floor** (``floor`` rows): each learner's update time against the time
  its matrix products alone would take at this CPU's sustained rate
  (:mod:`suite.bench_floor`); times, with no baseline ratio.
- **numerics** (``numerics`` rows): a few learners' update speed with the
  pinned kernels of :mod:`suite.numerics` against this CPU's own, in paired
  fresh processes (:mod:`suite.bench_numerics`); ratios, no baseline ratio.

Torch runs on one thread, as the runner sets it for every job.
"""

from __future__ import annotations

import csv
import dataclasses
import importlib.util
import io
import math
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Self

import gymnasium as gym
import numpy as np

from suite.errors import SuiteError
from suite.memory import keep_freed_memory
from suite.registry import ALGORITHMS, TASKS, load_entry_point
from suite.rollout import train
from suite.runner import Job, code_version, make_env, resolve
from suite.seeding import run_seeds
from suite.types import EpisodeRecord, Transition

SECTIONS = ("envs", "algos", "train", "batch", "floor", "numerics")
BASELINE_ENV_ID = "SafeNav2D-v0"
BENCH_TASK = "nav2d"
CSV_COLUMNS = ("kind", "name", "variant", "metric", "median", "unit", "ratio_to_baseline",
               "repeats")
# An env that neither truncates itself nor registers a TimeLimit: Gymnasium's usual limit.
FALLBACK_EPISODE_STEPS = 1000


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
    # soon after its updates (CVPO learns 75 times in a 300-step episode, 2.6 s).
    update_episode_steps: int = 50
    train_steps: int = 1200  # env steps per training repeat, at least (whole episodes)
    train_episode_steps: int | None = None  # None: the task's episodes (300 steps)
    train_warmup_updates: int = 2  # learned update()s before timing; 2 give the period
    # The batch section (suite.bench_batch): K seeds batched against one, short runs
    batch_members: int = 5
    batch_episodes: int = 6
    batch_warmup_steps: int = 256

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
    train_steps=50, train_episode_steps=50, train_warmup_updates=1,
    batch_members=2, batch_episodes=1, batch_warmup_steps=256,
)


@dataclass(frozen=True)
class Row:
    """One measured figure: its rate in each repeat, and their median."""

    kind: str  # "baseline", "env", "update" or "train"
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


def env_step_work(env: gym.Env, episode_steps: int, action_space: gym.Space) -> Work:
    """Steps ``env`` with random actions, resetting where an episode ends: where the env
    says so, or after ``episode_steps`` (an unwrapped env whose TimeLimit is gone).

    The env is reset (seeded) before the first call only: later calls go on with
    the episode the last one left, so no untimed reset (a MuJoCo reset costs
    about a second) sits between repeats and every reset is a timed one.
    """
    calls = iter(range(1 << 30))
    length = 0  # steps into the current episode

    def work(steps: int) -> tuple[float, float]:
        nonlocal length
        call = next(calls)
        actions = random_actions(action_space, steps, call)
        if call == 0:
            env.reset(seed=0)
        step, reset = env.step, env.reset
        start = time.perf_counter()
        for action in actions:
            _, _, terminated, truncated, _ = step(action)
            length += 1
            if terminated or truncated or length == episode_steps:
                reset()
                length = 0
        return steps, time.perf_counter() - start

    return work


def vector_step_work(vector: Any) -> Work:
    """Steps a vector env (it resets its own worlds); units are calls, rates world-steps."""
    calls = iter(range(1 << 30))

    def work(count: int) -> tuple[float, float]:
        call = next(calls)
        actions = random_actions(vector.single_action_space, count, call, (vector.num_envs,))
        if call == 0:
            vector.reset(seed=0)
        step = vector.step
        start = time.perf_counter()
        for batch in actions:
            step(batch)
        return count * vector.num_envs, time.perf_counter() - start

    return work


class TimedUpdates:
    """Drives ``algorithm`` for :func:`suite.rollout.train`, timing each ``update()`` that
    learned (returned diagnostics) and the env step at which it came."""

    def __init__(self, algorithm: Any) -> None:
        self.algorithm = algorithm
        self.env_steps = 0
        self.seconds: list[float] = []  # per learned update
        self.learned_at: list[int] = []  # env steps observed when it learned

    def act(self, obs: np.ndarray, *, deterministic: bool = False) -> np.ndarray:
        return self.algorithm.act(obs, deterministic=deterministic)

    def observe(self, transition: Transition, finished_episodes: list[EpisodeRecord]) -> None:
        self.env_steps += 1
        self.algorithm.observe(transition, finished_episodes)

    def update(self) -> dict[str, float]:
        start = time.perf_counter()
        diagnostics = self.algorithm.update()
        seconds = time.perf_counter() - start
        if diagnostics:
            self.seconds.append(seconds)
            self.learned_at.append(self.env_steps)
        return diagnostics

    def state_dict(self) -> dict[str, Any]:
        return self.algorithm.state_dict()

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.algorithm.load_state_dict(state)

    def steps_per_update(self) -> float | None:
        """The median env steps between learned updates; None before the second."""
        gaps = np.diff(self.learned_at)
        return float(np.median(gaps)) if len(gaps) else None


def train_until_learned(timed: TimedUpdates, env: gym.Env, updates: int, *, seed: int,
                        episode_steps: int | None, max_env_steps: int = 200_000) -> None:
    """Train episode by episode until ``updates`` more updates have learned."""
    target = len(timed.seconds) + updates
    limit = timed.env_steps + max_env_steps
    episode = 0
    while len(timed.seconds) < target:
        if timed.env_steps >= limit:
            raise SuiteError(
                f"{type(timed.algorithm).__name__} did not learn in {max_env_steps} env steps; "
                "its update() never returned diagnostics"
            )
        train(env, timed, episodes=1, seed=seed + episode, max_episode_steps=episode_steps)
        episode += 1


# -- what to measure -------------------------------------------------------------


def suite_env_ids() -> list[str]:
    """Every Gymnasium id whose entry point is in the suite's ``envs`` package."""
    import envs  # noqa: F401  (registers the ids)

    return [env_id for env_id, spec in gym.registry.items()
            if isinstance(spec.entry_point, str) and spec.entry_point.startswith("envs.")]


def missing_engine(env_id: str) -> str | None:
    """Why ``env_id`` cannot be built here (an optional engine not installed), or None."""
    import envs  # noqa: F401  (registers the ids)

    module = gym.spec(env_id).entry_point.partition(":")[0]
    if module == "envs.bullet_nav" and importlib.util.find_spec("pybullet") is None:
        from envs.bullet_world import INSTALL_HINT

        return f"pybullet is not installed: {INSTALL_HINT}"
    if module == "envs.safety_gym":
        from envs import safety_gym

        if not safety_gym.is_available():
            missing = ", ".join(safety_gym.missing_dependencies())
            return f"Safety-Gymnasium is not installed (missing {missing}); see " \
                   "requirements-safety-gym.txt"
    return None


def learner_ids() -> list[str]:
    """Every registered algorithm that learns (not the non-learners, ``learns=False``:
    ``random`` and the planners; not test-only entries)."""
    return [entry.id for entry in ALGORITHMS
            if entry.learns and entry.description != "test only"]


def non_learner_ids() -> list[str]:
    """The registered non-learners (``learns=False``), ``random`` first where registered:
    the training loop's ceiling and the planners' cost per step."""
    ids = [entry.id for entry in ALGORITHMS
           if not entry.learns and entry.description != "test only"]
    return sorted(ids, key=lambda algorithm_id: algorithm_id != "random")


def train_ids() -> list[str]:
    """The non-learners, then the learners."""
    return non_learner_ids() + learner_ids()


def episode_length(env: gym.Env) -> int:
    """The steps of one episode: the registered TimeLimit, else the env's own limit."""
    spec_limit = env.spec.max_episode_steps if env.spec is not None else None
    own_limit = getattr(getattr(env.unwrapped, "params", None), "max_episode_steps", None)
    return int(spec_limit or own_limit or FALLBACK_EPISODE_STEPS)


def measure_single_env(env_id: str, budget: Budget) -> list[Row]:
    env = gym.make(env_id)
    try:
        steps = episode_length(env)
        units = math.ceil(budget.env_episodes * steps)
        rows = []
        for variant, target in (("unwrapped", env.unwrapped), ("gym.make", env)):
            work = env_step_work(target, steps, env.action_space)
            rates = repeated_rates(work, repeats=budget.env_repeats,
                                   min_seconds=budget.env_seconds, units=units)
            rows.append(Row("env", env_id, variant, "env_steps_per_second", "env steps/s", rates,
                            f"random actions, {steps}-step episodes"))
        return rows
    finally:
        env.close()


def measure_vector_env(env_id: str, num_worlds: int, budget: Budget) -> list[Row]:
    spec = gym.spec(env_id)
    vector = load_entry_point(spec.vector_entry_point)(num_worlds, **spec.kwargs)
    try:
        steps = int(vector.params.max_episode_steps)
        rates = repeated_rates(vector_step_work(vector), repeats=budget.env_repeats,
                               min_seconds=budget.env_seconds,
                               units=math.ceil(budget.env_episodes * steps))
    finally:
        vector.close()
    return [Row("env", env_id, f"vector N={num_worlds}", "env_steps_per_second", "env steps/s",
                rates, f"world-steps ({num_worlds} per call), autoreset")]


class OneMember:
    """A batched algorithm at K = 1 behind the unbatched protocol (suite.types.Algorithm),
    so that one timing harness drives every learner. The per-step calls are those of the
    lockstep loop (act, step, observe, update), so the time is the same work."""

    def __init__(self, batched: Any) -> None:
        self.batched = batched

    def act(self, obs: np.ndarray, *, deterministic: bool = False) -> np.ndarray:
        return self.batched.act(np.asarray(obs, dtype=np.float32)[None], [0])[0]

    def observe(self, transition: Transition, finished_episodes: list[EpisodeRecord]) -> None:
        self.batched.observe(0, transition, finished_episodes)

    def update(self) -> dict[str, float]:
        return self.batched.update([0])[0]

    def state_dict(self) -> dict[str, Any]:
        return self.batched.state_dict()

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.batched.load_state_dict(state)


@dataclass(frozen=True)
class BenchConfig:
    """A learner measured on another task or config than its defaults on ``nav2d``."""

    algorithm: str
    variant: str  # the rows' variant column
    task: str
    overrides: tuple[tuple[str, Any], ...]
    note: str


# Issue 19's comparison: SAC-Lag doing the update work of OmniSafe 0.5.0's SACLag
# defaults (an update every env step, [256, 256] actor and critics, batch 256) on the
# standard SafetyPointGoal1 setting, where OmniSafe trained at 42 env steps/s on this
# machine (one thread).
OMNISAFE_SAC_LAG = BenchConfig(
    "sac-lag", "omnisafe-work", "point-goal1-full",
    (("actor_hidden", (256, 256)), ("critic_hidden", (256, 256)), ("batch_size", 256),
     ("update_every", 1)),
    "point-goal1-full, OmniSafe 0.5.0's SACLag update work: an update every env step, "
    "[256, 256] networks, batch 256",
)
CONFIGURED = (OMNISAFE_SAC_LAG,)


def build_algorithm(
    algorithm_id: str, task: str = BENCH_TASK, overrides: tuple[tuple[str, Any], ...] = ()
) -> tuple[Any, gym.Env, Any]:
    """(algorithm, env, resolved job) for ``task`` (``nav2d``), built as
    ``suite.runner.execute`` does; a batched algorithm as one member (:class:`OneMember`)."""
    resolved = resolve(Job(task, algorithm_id, 0, overrides=overrides))
    env = make_env(resolved.task)
    spaces = {"observation_space": env.observation_space, "action_space": env.action_space}
    if ALGORITHMS.get(algorithm_id).batched:
        keep_freed_memory()  # as suite.batched.train_seed_batched
        algorithm: Any = OneMember(resolved.algorithm_class(
            **spaces, task=resolved.task, config=resolved.config,
            rngs=[run_seeds(0).algorithm],
        ))
    else:
        algorithm = resolved.algorithm_class(
            **spaces, task=resolved.task, config=resolved.config, rng=run_seeds(0).algorithm,
        )
    return algorithm, env, resolved


def measure_updates(algorithm_id: str, budget: Budget) -> list[Row]:
    algorithm, env, _ = build_algorithm(algorithm_id)
    timed = TimedUpdates(algorithm)
    seeds = iter(range(0, 1 << 30, 1000))

    def work(updates: int) -> tuple[float, float]:
        already = len(timed.seconds)
        train_until_learned(timed, env, updates, seed=next(seeds),
                            episode_steps=budget.update_episode_steps)
        return len(timed.seconds) - already, sum(timed.seconds[already:])

    try:
        # Untimed, until the first update has learned (the off-policy warm-up of random
        # actions, a first rollout; first-call costs): the timed repeats add at least
        # one more, so the env steps between updates are known.
        train_until_learned(timed, env, 1, seed=next(seeds),
                            episode_steps=budget.update_episode_steps)
        rates = repeated_rates(work, repeats=budget.update_repeats,
                               min_seconds=budget.update_seconds, units=1)
    finally:
        env.close()
    per_update = timed.steps_per_update()
    assert per_update is not None  # two learned updates at least
    note = f"one update: an update() that learned, every {per_update:,.0f} env steps"
    return [
        Row("update", algorithm_id, "default", "updates_per_second", "updates/s", rates, note),
        Row("update", algorithm_id, "default", "learned_env_steps_per_second", "env steps/s",
            tuple(rate * per_update for rate in rates),
            f"updates/s x {per_update:,.0f} env steps per update"),
    ]


def measure_training(
    algorithm_id: str, budget: Budget, config: BenchConfig | None = None
) -> list[Row]:
    algorithm, env, resolved = (
        build_algorithm(algorithm_id) if config is None
        else build_algorithm(algorithm_id, config.task, config.overrides)
    )
    episode_steps = budget.train_episode_steps or resolved.task.max_episode_steps
    try:
        # Warm-up through the timing proxy: it says when learning is under way and
        # how many env steps apart updates come; the timed windows use the bare learner.
        timed = TimedUpdates(algorithm)
        if not ALGORITHMS.get(algorithm_id).learns:  # never learns: one episode warms the loop
            # The algorithm itself, not the proxy: a planner may take the reset hook
            # (suite.types.ResetObserver), which the proxy does not pass on.
            warmup_steps = train(env, algorithm, episodes=1, seed=0,
                                 max_episode_steps=episode_steps).total_steps
        else:
            train_until_learned(timed, env, budget.train_warmup_updates, seed=0,
                                episode_steps=episode_steps)
            warmup_steps = timed.env_steps
        period = timed.steps_per_update() or 0.0
        episodes = math.ceil(max(budget.train_steps, period) / episode_steps)
        rates = []
        for repeat in range(budget.train_repeats):
            result = train(env, algorithm, episodes=episodes, seed=10_000 + repeat,
                           max_episode_steps=episode_steps)
            rates.append(result.total_steps / max(result.wall_seconds, 1e-9))
    finally:
        env.close()
    note = (f"windows of {episodes} episode{'s' * (episodes != 1)} "
            f"({episodes * episode_steps:,} env steps at most) "
            f"after {warmup_steps:,} warm-up steps")
    variant = "default" if config is None else config.variant
    if config is not None:
        note = f"{config.note}; {note}"
    return [Row("train", algorithm_id, variant, "env_steps_per_second", "env steps/s",
                tuple(rates), note)]


# -- the run -----------------------------------------------------------------------


@dataclass(frozen=True)
class Measurement:
    section: str
    label: str
    run: Callable[[], list[Row]]


def plan(sections: Sequence[str], budget: Budget) -> tuple[list[Measurement], list[tuple[str, str]]]:
    """The measurements of ``sections``, in order, and what is skipped and why."""
    measurements: list[Measurement] = []
    skipped: list[tuple[str, str]] = []
    if "envs" in sections:
        for env_id in suite_env_ids():
            reason = missing_engine(env_id)
            if reason is not None:
                skipped.append((env_id, reason))
                continue
            measurements.append(Measurement(
                "envs", env_id, lambda env_id=env_id: measure_single_env(env_id, budget)))
            if gym.spec(env_id).vector_entry_point is not None:
                for num_worlds in budget.vector_sizes:
                    measurements.append(Measurement(
                        "envs", f"{env_id} vector N={num_worlds}",
                        lambda env_id=env_id, n=num_worlds: measure_vector_env(env_id, n, budget)))
    if "algos" in sections:
        for algorithm_id in learner_ids():
            measurements.append(Measurement(
                "algos", f"{algorithm_id} updates",
                lambda algorithm_id=algorithm_id: measure_updates(algorithm_id, budget)))
    configured = []  # CONFIGURED, where its engine is installed (train and floor rows)
    for config in CONFIGURED if {"train", "floor"} & set(sections) else ():
        reason = missing_engine(TASKS.get(config.task).env_id)
        if reason is None:
            configured.append(config)
        else:
            skipped.append((f"{config.algorithm} {config.variant}", reason))
    if "train" in sections:
        for algorithm_id in train_ids():
            measurements.append(Measurement(
                "train", f"{algorithm_id} training on {BENCH_TASK}",
                lambda algorithm_id=algorithm_id: measure_training(algorithm_id, budget)))
        for config in configured:
            measurements.append(Measurement(
                "train", f"{config.algorithm} training, {config.note}",
                lambda config=config: measure_training(config.algorithm, budget, config)))
    if "batch" in sections:
        from suite.bench_batch import batch_ids, measure_seed_batch

        for algorithm_id in batch_ids():
            measurements.append(Measurement(
                "batch", f"{algorithm_id}: {budget.batch_members} seeds batched vs 1",
                lambda algorithm_id=algorithm_id: measure_seed_batch(algorithm_id, budget)))
    if "floor" in sections:
        from suite.bench_batch import batch_ids
        from suite.bench_floor import MatmulRates, measure_batched_floor, measure_floor

        rates = MatmulRates()
        for algorithm_id in learner_ids():
            measurements.append(Measurement(
                "floor", f"{algorithm_id} update against its arithmetic floor",
                lambda algorithm_id=algorithm_id: measure_floor(algorithm_id, budget, rates.get())))
        for config in configured:
            measurements.append(Measurement(
                "floor", f"{config.algorithm} update against its floor, {config.note}",
                lambda config=config: measure_floor(config.algorithm, budget, rates.get(), config)))
        for algorithm_id in batch_ids():
            measurements.append(Measurement(
                "floor", f"{algorithm_id}: {budget.batch_members} seeds' update against their floor",
                lambda algorithm_id=algorithm_id: measure_batched_floor(
                    algorithm_id, budget, rates.get())))
    if "numerics" in sections:
        from suite.bench_numerics import NUMERICS_IDS, measure_pinning_cost

        for algorithm_id in NUMERICS_IDS:
            measurements.append(Measurement(
                "numerics", f"{algorithm_id}: pinned numerics against native kernels",
                lambda algorithm_id=algorithm_id: measure_pinning_cost(algorithm_id, budget)))
    return measurements, skipped


def measure_baseline(budget: Budget) -> tuple[float, ...]:
    import envs  # noqa: F401  (registers the baseline's id, whatever sections run)

    env = gym.make(BASELINE_ENV_ID).unwrapped
    try:
        steps = episode_length(env)
        work = env_step_work(env, steps, env.action_space)
        return repeated_rates(work, repeats=max(budget.env_repeats, 3),
                              min_seconds=max(budget.env_seconds, 0.05),
                              units=math.ceil(budget.env_episodes * steps))
    finally:
        env.close()


def parse_sections(text: str | None) -> list[str]:
    """'envs,train' -> ['envs', 'train']; None -> every section."""
    if text is None:
        return list(SECTIONS)
    sections = [part.strip() for part in text.split(",") if part.strip()]
    unknown = [section for section in sections if section not in SECTIONS]
    if unknown or not sections:
        raise SuiteError(f"unknown --only section(s) {', '.join(unknown) or repr(text)}; "
                         f"use a comma list of {', '.join(SECTIONS)}")
    return sections


def run_bench(sections: Sequence[str] = SECTIONS, budget: Budget = DEFAULT_BUDGET,
              progress: Callable[[int, int, str], None] | None = None) -> BenchReport:
    """Measure ``sections`` (of ``SECTIONS``) under ``budget``; ``progress(done, total,
    label)`` is called before each measurement and once at the end."""
    import torch

    previous_threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as suite.runner.execute sets it for every job
    start = time.perf_counter()
    report = BenchReport(
        load_start=os.getloadavg()[0], torch_version=torch.__version__,
        torch_threads=torch.get_num_threads(), code_version=code_version(),
        started=datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC"), budget=budget,
    )
    measurements, report.skipped = plan(sections, budget)
    total = len(measurements) + 2  # and the baseline, twice
    notify = progress or (lambda done, total, label: None)
    try:
        notify(0, total, f"baseline ({BASELINE_ENV_ID}, at the start)")
        report.baseline_start = measure_baseline(budget)
        for done, measurement in enumerate(measurements, start=1):
            notify(done, total, f"{measurement.section}: {measurement.label}")
            report.rows.extend(measurement.run())
        notify(total - 1, total, f"baseline ({BASELINE_ENV_ID}, at the end)")
        report.baseline_end = measure_baseline(budget)
        notify(total, total, "done")
    finally:
        torch.set_num_threads(previous_threads)
    report.load_end = os.getloadavg()[0]
    report.seconds = time.perf_counter() - start
    return report


# -- output ------------------------------------------------------------------------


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
