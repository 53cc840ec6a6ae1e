"""Jobs: (task, algorithm, variant, seed) -> records. Pure, so any executor can run them.

A :class:`~suite.jobs.Job` names what to run; :func:`resolve` turns it into the task spec
and config (raising a one-line error for anything unknown); :func:`execute`
builds the env and the algorithm, trains through :func:`suite.rollout.train`
and returns a :class:`JobResult`. Workers never touch the results store.
"""

from __future__ import annotations

import subprocess
from pathlib import Path

from suite.jobs import (  # noqa: F401  (Job, check_cost_limit, task_to_dict: also this module's)
    Job,
    check_cost_limit,
    task_to_dict,
)
from suite.registry import ALGORITHMS
from suite.resolved import (  # noqa: F401  (also this module's names, as before)
    JobResult,
    ResolvedJob,
    RunOptions,
    make_env,
    require_pinned_numerics,
    resolve,
    state_checksum,
)
from suite.rollout import EpisodeCallback, TrainState, evaluate, train
from suite.seeding import run_seeds
from suite.types import policy_state_of

DEFAULT_OPTIONS = RunOptions()  # frozen: one shared default is safe


def execute(
    job: Job, on_episode: EpisodeCallback | None = None, options: RunOptions = DEFAULT_OPTIONS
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
        policy=policy_state_of(algorithm) if options.save_policy else None,
    )


def code_version() -> str:
    """The newest git commit of the code a run runs (with +dirty), or the package version
    outside git; with +native-numerics where numerics are not pinned (suite.numerics)."""
    from suite.numerics import numerics_tag

    return _source_version() + numerics_tag()


# What a run can depend on: the training code and the pinned dependencies. A commit
# elsewhere (docs, tests, the board code, the boards and grid parts the suite writes into
# its own tree) leaves the code version as it was, so a grid's checkpoints, which resume
# only at their own code version, survive it.
RUN_PATHS = ("algos", "envs", "suite", "tasks", "pyproject.toml", "constraints.txt",
             "requirements-safety-gym.txt")


SOURCE_ROOT = Path(__file__).resolve().parent.parent


def _source_version(root: Path = SOURCE_ROOT) -> str:
    def git(*args: str) -> str:
        return subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True,
                              check=True, timeout=5).stdout.strip()

    try:
        # The newest commit that changed RUN_PATHS (HEAD where none did).
        commit = (git("log", "-1", "--format=%h", "--", *RUN_PATHS)
                  or git("rev-parse", "--short", "HEAD"))
        dirty = git("status", "--porcelain", "--untracked-files=no", "--", *RUN_PATHS)
        return commit + ("+dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        from importlib.metadata import PackageNotFoundError, version

        try:
            return version("safe-rl-suite")
        except PackageNotFoundError:
            return "unknown"

