"""Jobs: (task, algorithm, variant, seed) -> records. Pure, so any executor can run them.

A :class:`Job` names what to run; :func:`resolve` turns it into the task spec
and config (raising a one-line error for anything unknown); :func:`execute`
builds the env and the algorithm, trains through :func:`suite.rollout.train`
and returns a :class:`JobResult`. Workers never touch the results store.
"""

from __future__ import annotations

import dataclasses
import math
import subprocess
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym

from suite.config import build_config, config_hash, config_to_dict
from suite.errors import ConfigError, SuiteError
from suite.registry import ALGORITHMS, DEFAULT_VARIANT, TASKS
from suite.rollout import EpisodeCallback, TrainState, evaluate, train
from suite.seeding import run_seeds
from suite.store import RunKey
from suite.types import EpisodeRecord, TaskSpec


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


@dataclass(frozen=True)
class ResolvedJob:
    job: Job
    task: TaskSpec
    algorithm_class: type
    config: Any
    key: RunKey


@dataclass
class JobResult:
    job: Job
    episodes: list[EpisodeRecord] = field(default_factory=list)
    diagnostics: list[dict[str, float]] = field(default_factory=list)
    wall_seconds: float = 0.0
    env_steps: int = 0
    evals: list[EpisodeRecord] = field(default_factory=list)  # held-out, deterministic policy
    # How it ran: "single" (one seed) or "seed-batch of K" (suite.batched).
    execution: str = "single"
    # sha256 of the final policy's parameters (state_checksum): what the golden runs pin.
    final_checksum: str = ""


def resolve(job: Job) -> ResolvedJob:
    """Look up everything a job names; unknown ids and keys raise one-line errors."""
    task = TASKS.get(job.task)
    if job.episodes is not None:
        if job.episodes < 1:
            raise ConfigError(f"--episodes must be at least 1, got {job.episodes}")
        task = dataclasses.replace(task, episodes=job.episodes)
    if job.cost_limit is not None:
        task = task.with_episode_budget(check_cost_limit(job.cost_limit))
    entry = ALGORITHMS.get(job.algorithm)
    overrides = {**entry.variant_overrides(job.variant), **dict(job.overrides)}
    algorithm_class = entry.load()
    config = build_config(entry.load_config(), overrides)
    fingerprint = config_hash({"config": config_to_dict(config), "task": task_to_dict(task)})
    key = RunKey(job.task, job.algorithm, job.variant, fingerprint, job.seed)
    return ResolvedJob(job, task, algorithm_class, config, key)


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
    return config_to_dict(task)


def make_env(task: TaskSpec) -> gym.Env:
    import envs  # noqa: F401  (registers the suite's env ids)

    return gym.make(task.env_id, **dict(task.env_kwargs))


@dataclass(frozen=True)
class RunOptions:
    """How a job is executed; never part of what it computes (nor of its run key)."""

    checkpoint_dir: str | None = None  # where long runs save themselves; None: nowhere
    checkpoint_every: int = 0  # episodes between checkpoints; 0: never
    code_version: str = ""  # a checkpoint of another version is not resumed


def execute(
    job: Job, on_episode: EpisodeCallback | None = None, options: RunOptions = RunOptions()
) -> JobResult:
    """Run one job to completion in this process and return its records.

    With ``options.checkpoint_dir`` the run saves itself every
    ``options.checkpoint_every`` episodes and, started again, resumes from its
    last checkpoint to the result it would have reached uninterrupted.
    """
    if ALGORITHMS.get(job.algorithm).batched:
        # Off-policy algorithms have one implementation, with a member axis: one
        # seed is a batch of one, trained by the one lockstep loop.
        from suite.batched import train_seed_batched

        relay = None if on_episode is None else (
            lambda _job, record, diagnostics, rate: on_episode(record, diagnostics, rate)
        )
        return train_seed_batched([job], relay, options)[0]
    import torch

    from suite.checkpoints import CheckpointDir

    require_pinned_numerics()
    # One thread per job: jobs run in parallel across cores, and CPU runs with
    # the same seed are bit-identical.
    torch.set_num_threads(1)
    resolved = resolve(job)
    seeds = run_seeds(job.seed)
    checkpoints = (
        CheckpointDir(options.checkpoint_dir)
        if options.checkpoint_dir and options.checkpoint_every > 0
        else None
    )
    resume = checkpoints.load(resolved.key, options.code_version) if checkpoints else None
    env = make_env(resolved.task)
    try:
        algorithm = resolved.algorithm_class(
            observation_space=env.observation_space,
            action_space=env.action_space,
            task=resolved.task,
            config=resolved.config,
            rng=seeds.algorithm,
        )
        if resume is not None:
            algorithm.load_state_dict(resume.algorithm_state)

        def save(state: TrainState) -> None:
            assert checkpoints is not None
            checkpoints.save(resolved.key, options.code_version, algorithm.state_dict(), state)

        result = train(
            env,
            algorithm,
            episodes=resolved.task.episodes,
            seed=seeds.env,
            max_episode_steps=resolved.task.max_episode_steps,
            on_episode=on_episode,
            checkpoint_every=options.checkpoint_every if checkpoints else 0,
            on_checkpoint=save,
            resume=None if resume is None else resume.train_state,
        )
    finally:
        env.close()
    evals = []
    if resolved.task.eval_episodes > 0:
        # A fresh env seeded from the run's evaluation stream: layouts never met in
        # training, the same for every algorithm with this seed.
        eval_env = make_env(resolved.task)
        try:
            evals = evaluate(
                eval_env,
                algorithm,
                episodes=resolved.task.eval_episodes,
                seed=seeds.evaluation,
                max_episode_steps=resolved.task.max_episode_steps,
            )
        finally:
            eval_env.close()
    return JobResult(
        job, result.episodes, result.diagnostics, result.wall_seconds, result.total_steps, evals,
        final_checksum=state_checksum(algorithm.state_dict()),
    )


def state_checksum(state: Any) -> str:
    """sha256 of a (nested) state dict: every tensor's dtype, shape and bytes, and every
    plain value's repr, in order. Equal checksums: bit-equal states."""
    import hashlib

    import numpy as np
    import torch

    digest = hashlib.sha256()

    def visit(value: Any) -> None:
        if isinstance(value, torch.Tensor):
            value = value.detach().contiguous().numpy()
        if isinstance(value, np.ndarray):
            digest.update(f"{value.dtype}{value.shape}".encode())
            digest.update(np.ascontiguousarray(value).tobytes())
        elif isinstance(value, dict):
            for key in value:
                digest.update(repr(key).encode())
                visit(value[key])
        elif isinstance(value, (list, tuple)):
            for item in value:
                visit(item)
        else:
            digest.update(repr(value).encode())

    visit(state)
    return digest.hexdigest()


def require_pinned_numerics() -> None:
    """Refuse to train where this process does not compute with the pinned kernels
    (suite.numerics): its numbers would depend on the CPU, not on the run key."""
    from suite.numerics import check_pinned

    problem = check_pinned()
    if problem:
        raise SuiteError(
            f"this process does not compute with the suite's pinned numerics: {problem}. "
            "Import suite before numpy and torch (or start Python with the variables of "
            "suite.numerics.PINNED_ENVIRONMENT set), or set SUITE_NUMERICS=native to train "
            "with this CPU's own kernels (numbers then depend on the CPU)"
        )


def code_version() -> str:
    """The git commit of the suite (with +dirty), or the package version outside git;
    with +native-numerics where numerics are not pinned (suite.numerics)."""
    from suite.numerics import numerics_tag

    return _source_version() + numerics_tag()


# What the suite writes into its own tree (the committed boards and bench): outputs,
# not code, so rebuilding a board does not mark the next runs "+dirty".
OUTPUT_PATHS = ("leaderboard/results", "leaderboard/bench")


SOURCE_ROOT = Path(__file__).resolve().parent.parent


def _source_version(root: Path = SOURCE_ROOT) -> str:
    try:
        commit = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "--short", "HEAD"],
            capture_output=True, text=True, check=True, timeout=5,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no", "--",
             ".", *(f":(exclude){path}" for path in OUTPUT_PATHS)],
            capture_output=True, text=True, check=True, timeout=5,
        ).stdout.strip()
        return commit + ("+dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        from importlib.metadata import PackageNotFoundError, version

        try:
            return version("safe-rl-suite")
        except PackageNotFoundError:
            return "unknown"

