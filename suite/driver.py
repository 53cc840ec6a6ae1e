"""The driver: resolves jobs, skips finished ones, runs the rest, writes the store.

It is the only writer of the results store. Each finished job is written at
once, so an interruption loses at most the work of the jobs in flight since
their last checkpoint; their rows stay ``running`` and the next `suite run`
resumes them from their checkpoints (or restarts them cleanly without one).
While jobs run, the driver writes heartbeats (each job's episodes done) and
its host:pid, so `suite status` tells a running job from an interrupted one.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field

from suite.checkpoints import CheckpointDir
from suite.config import config_to_dict
from suite.executors import Executor, JobFailed
from suite.metrics import run_metrics
from suite.planning import board_stages, describe, describe_board_order, plan_units
from suite.progress import RunProgress
from suite.runner import Job, ResolvedJob, code_version, task_to_dict
from suite.status import WorkRates
from suite.store import ResultsStore
from suite.types import EpisodeRecord

HEARTBEAT_SECONDS = 5.0  # at most one heartbeat write (every unfinished job at once) this often


@dataclass
class RunSummary:
    finished: list[Job] = field(default_factory=list)
    skipped: list[Job] = field(default_factory=list)
    failed: list[tuple[Job, str]] = field(default_factory=list)


def run_jobs(
    resolved: list[ResolvedJob],
    store: ResultsStore,
    executor: Executor,
    progress: RunProgress,
    *,
    checkpoint_dir: str | None = None,
    version: str | None = None,
    seed_batch: int = 1,
    policy_dir: str | None = None,
    boards: Sequence[tuple[str, Sequence[Job]]] = (),
) -> RunSummary:
    """Run what is not yet done. Resolve jobs first (:func:`suite.runner.resolve`), so
    every bad id or key fails before the store is touched. ``checkpoint_dir`` is
    where the executor's jobs checkpoint; a run's file goes once it is stored.
    ``seed_batch`` > 1 trains up to that many seeds of one job together
    (:mod:`suite.planning`); 1 runs every job alone. With ``policy_dir`` each finished
    run's final policy (``JobResult.policy``, which the executor's
    ``RunOptions.save_policy`` asks for) is saved there (:mod:`suite.policies`) before
    the run is marked done; a run whose algorithm cannot give one is one line. ``boards``
    (name, jobs) finish one at a time, the one with the least work left first
    (:func:`suite.planning.board_stages`), and the order is said."""
    summary = RunSummary()
    pending: dict[Job, tuple[ResolvedJob, int]] = {}
    version = code_version() if version is None else version
    checkpoints = CheckpointDir(checkpoint_dir) if checkpoint_dir else None
    unsaved: set[str] = set()  # algorithms whose runs keep no policy (said once each)
    for item in resolved:
        existing = store.find(item.key)
        if existing is not None and existing.status == "done":
            summary.skipped.append(item.job)
            if checkpoints is not None:  # one a kill left between storing and removing it
                checkpoints.discard(item.key)
            continue
        run_id = store.start_run(
            item.key,
            episodes_budget=item.task.episodes,
            config=config_to_dict(item.config),
            task_spec=task_to_dict(item.task),
            code_version=version,
            overrides=item.overrides,
        )
        pending[item.job] = (item, run_id)
    if summary.skipped:
        progress.message(
            f"{len(summary.skipped)} run(s) already in {store.path} are done; not running them again"
        )
    rates = WorkRates(store.runs(status="done"))  # the ETA's and the unit order's costs
    for item, _ in pending.values():
        progress.add(item.job, item.task.episodes, has_success=item.task.has_success,
                     seconds_per_episode=rates.per_episode(item))
    # Heartbeats of every unfinished job of this grid (queued ones too, with no
    # episodes yet), so `suite status` tells a live grid from an interrupted one.
    episodes_done: dict[Job, int | None] = {job: None for job in pending}
    last_beat = 0.0

    def on_episode(job: Job, record: EpisodeRecord, rate: float) -> None:
        nonlocal last_beat
        progress.episode(job, record, rate)
        episodes_done[job] = record.episode + 1
        now = time.monotonic()
        if now - last_beat >= HEARTBEAT_SECONDS:
            last_beat = now
            store.heartbeat({pending[job][1]: done for job, done in episodes_done.items()})

    stage, order = board_stages(boards, [item for item, _ in pending.values()],
                                rates.per_episode)
    if len(order) > 1:
        progress.message(describe_board_order(order))
    # Each board's runs still to finish, to say when one is complete.
    waiting = {name: {job for job in jobs if job in stage} for name, jobs in boards}
    units, notes = plan_units(
        [item for item, _ in pending.values()],
        max_members=seed_batch,
        workers=getattr(executor, "workers", 1),
        checkpoints=_checkpointing(executor),
        known_cost=rates.per_episode,
        saved_batch=(lambda item: checkpoints.batch_of(item.key)) if checkpoints else None,
        stage=stage,
    ) if pending else ([], [])
    for note in notes:
        progress.message(note)
    if seed_batch > 1 and units:
        progress.message(describe(units))
    for job, result in executor.run(units, on_episode):
        item, run_id = pending[job]
        episodes_done.pop(job, None)
        if isinstance(result, BaseException):
            message = str(result) or type(result).__name__
            detail = result.worker_traceback if isinstance(result, JobFailed) else message
            store.fail_run(run_id, detail)
            summary.failed.append((job, message))
            progress.message(f"[red]failed[/red] {job.label}: {message}")
            progress.finish(job, failed=True)
            continue
        if policy_dir is not None:
            _save_policy(policy_dir, item, version, result.policy, progress, unsaved)
        store.finish_run(
            run_id,
            result.episodes,
            result.diagnostics,
            wall_seconds=result.wall_seconds,
            env_steps=result.env_steps,
            evals=result.evals,
            execution=result.execution,
        )
        if checkpoints is not None:
            checkpoints.discard(item.key)  # only after the run is committed
        summary.finished.append(job)
        metrics = run_metrics(result.episodes, item.task)
        shown = (
            f"SR {metrics['sr']:.2f} VR {metrics['vr']:.3f}"
            if "sr" in metrics
            else f"return {metrics['return']:.1f} cost rate {metrics['cost_rate']:.3f}"
        )
        progress.message(
            f"[green]done[/green] {job.label}: {shown} "
            f"({result.env_steps:,} steps in {result.wall_seconds:.0f} s)"
        )
        progress.finish(job)
        for name, jobs in waiting.items():
            if job in jobs:
                jobs.discard(job)
                if not jobs:
                    progress.message(f"[green]board complete[/green] {name}: every run done")
    return summary


def _save_policy(
    policy_dir: str,
    item: ResolvedJob,
    version: str,
    state: dict | None,
    progress: RunProgress,
    unsaved: set[str],
) -> None:
    """Save a finished run's policy; where there is none, or it cannot be written, one line
    (once per algorithm for the first) and the run is stored all the same."""
    from suite.policies import save_policy, unsaved_reason

    algorithm = item.job.algorithm
    if state is None:
        if algorithm not in unsaved:
            unsaved.add(algorithm)
            progress.message(
                f"[yellow]no policy saved[/yellow] for the runs of {algorithm}: "
                f"{unsaved_reason(algorithm)}"
            )
        return
    try:
        save_policy(policy_dir, item.key, version, state)
    except OSError as error:
        progress.message(
            f"[yellow]no policy saved[/yellow] for {item.job.label}: cannot write {policy_dir} "
            f"({error})"
        )


def _checkpointing(executor: Executor) -> bool:
    """Whether the executor's runs save checkpoints (then a batch must be able to)."""
    options = getattr(executor, "options", None)
    return bool(options and options.checkpoint_dir and options.checkpoint_every > 0)
