"""A job resolved: what it names, looked up; how it runs; what it returns.

Shared by the two training paths, the unbatched one (:func:`suite.runner.execute`)
and the lockstep loop of the batched algorithms (:mod:`suite.batched`), which
:func:`suite.runner.execute` dispatches to: so it is neither's.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym

from suite.config import build_config, config_hash, config_to_dict
from suite.errors import SuiteError
from suite.jobs import Job, job_task, task_to_dict
from suite.registry import ALGORITHMS
from suite.store import RunKey
from suite.types import EpisodeRecord, TaskSpec


@dataclass(frozen=True)
class ResolvedJob:
    job: Job
    task: TaskSpec
    algorithm_class: type
    config: Any
    key: RunKey
    # The config keys the job's --set overrides changed from its variant's defaults, with
    # their values (JSON-ready); {} for a plain run. Recorded in the store with the run.
    overrides: dict[str, Any] = field(default_factory=dict)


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
    # With RunOptions.save_policy: the evaluated policy's policy_state() (suite.policies),
    # which the driver saves beside the store; None when not asked or the algorithm has none.
    policy: dict[str, Any] | None = None


def resolve(job: Job) -> ResolvedJob:
    """Look up everything a job names; unknown ids and keys raise one-line errors."""
    task = job_task(job)
    entry = ALGORITHMS.get(job.algorithm)
    variant = entry.variant_overrides(job.variant)
    algorithm_class = entry.load()
    config_class = entry.load_config()
    config = build_config(config_class, {**variant, **dict(job.overrides)})
    fingerprint = config_hash({"config": config_to_dict(config), "task": task_to_dict(task)})
    key = RunKey(job.task, job.algorithm, job.variant, fingerprint, job.seed)
    overrides = {}
    if job.overrides:
        values = config_to_dict(config)
        defaults = config_to_dict(build_config(config_class, variant))
        overrides = {name: values[name] for name in sorted(values) if values[name] != defaults[name]}
    return ResolvedJob(job, task, algorithm_class, config, key, overrides)


def make_env(task: TaskSpec) -> gym.Env:
    import envs  # noqa: F401  (registers the suite's env ids)

    return gym.make(task.env_id, **dict(task.env_kwargs))


@dataclass(frozen=True)
class RunOptions:
    """How a job is executed; never part of what it computes (nor of its run key)."""

    checkpoint_dir: str | None = None  # where long runs save themselves; None: nowhere
    checkpoint_every: int = 0  # episodes between checkpoints; 0: never
    code_version: str = ""  # a checkpoint of another version is not resumed
    save_policy: bool = False  # return the final policy's state (suite.policies) with the records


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
