"""Executors run pure jobs and hand back their results; only the driver writes the store.

An executor's :meth:`run` takes work units and an episode-progress callback
and yields ``(job, JobResult | BaseException)`` as jobs finish, in completion
order. A unit is a :class:`Job` or a :class:`SeedBatch` (several seeds of one
job trained together by :func:`suite.batched.train_seed_batched`, one process,
one core), whose jobs are yielded together when it finishes. The local
executor is a process pool on this machine (or the calling process itself
for one worker).
"""

from __future__ import annotations

import multiprocessing
import os
import queue
import traceback
from collections.abc import Callable, Iterator
from concurrent import futures
from dataclasses import dataclass
from typing import Any, Protocol

from suite.errors import SuiteError, user_errors
from suite.registry import install_registrations, runtime_registrations
from suite.runner import Job, JobResult, RunOptions, execute
from suite.types import EpisodeRecord

# (job, the episode just finished, env steps per second of the job so far)
EpisodeProgress = Callable[[Job, EpisodeRecord, float], None]


class JobFailed(Exception):
    """A job raised in a worker; carries the worker's traceback text."""

    def __init__(self, message: str, worker_traceback: str) -> None:
        super().__init__(message, worker_traceback)  # both in args, so it pickles

    @property
    def worker_traceback(self) -> str:
        return self.args[1]

    def __str__(self) -> str:
        return self.args[0]


@dataclass(frozen=True)
class SeedBatch:
    """Jobs that differ only in their seed, trained as one batched ensemble."""

    jobs: tuple[Job, ...]

    @property
    def label(self) -> str:
        from suite.batched import batch_label

        return batch_label(self.jobs)


Unit = Job | SeedBatch


def unit_jobs(unit: Unit) -> tuple[Job, ...]:
    return unit.jobs if isinstance(unit, SeedBatch) else (unit,)


class Executor(Protocol):
    workers: int

    def run(
        self, units: list[Unit], on_episode: EpisodeProgress
    ) -> Iterator[tuple[Job, JobResult | BaseException]]: ...


def default_workers() -> int:
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1)


class LocalExecutor:
    """Jobs in a pool of spawned processes, one job per core by default."""

    def __init__(self, workers: int | None = None, options: RunOptions | None = None) -> None:
        workers = default_workers() if workers is None else workers
        if workers < 1:
            raise SuiteError(f"--workers must be at least 1, got {workers}")
        self.workers = workers
        self.options = options or RunOptions()

    def run(
        self, units: list[Unit], on_episode: EpisodeProgress
    ) -> Iterator[tuple[Job, JobResult | BaseException]]:
        if not units:  # everything was done already
            return
        if self.workers == 1 or len(units) == 1:
            yield from self._run_inline(units, on_episode)
        else:
            yield from self._run_pool(units, on_episode)

    def _run_inline(
        self, units: list[Unit], on_episode: EpisodeProgress
    ) -> Iterator[tuple[Job, JobResult | BaseException]]:
        for unit in units:
            try:
                results: list[JobResult] | BaseException = run_unit(unit, self.options, on_episode)
            except (*user_errors(), JobFailed) as error:
                results = error
            yield from unit_outcomes(unit, results)

    def _run_pool(
        self, units: list[Unit], on_episode: EpisodeProgress
    ) -> Iterator[tuple[Job, JobResult | BaseException]]:
        context = multiprocessing.get_context("spawn")  # no forked torch or sqlite state
        with _start_manager(context) as manager:
            events = manager.Queue()
            # Spawned workers start with the registries of a fresh process: what this one
            # registered at run time (a program using the suite as a library) goes with them.
            registrations = runtime_registrations(job for unit in units for job in unit_jobs(unit))
            pool = futures.ProcessPoolExecutor(
                max_workers=min(self.workers, len(units)), mp_context=context,
                initializer=install_registrations, initargs=(registrations,),
            )
            try:
                pending = {
                    pool.submit(_pool_worker, unit, self.options, events): unit for unit in units
                }
                while pending:
                    done, _ = futures.wait(pending, timeout=0.2, return_when=futures.FIRST_COMPLETED)
                    _drain(events, on_episode)
                    for future in done:
                        unit = pending.pop(future)
                        try:
                            results: list[JobResult] | BaseException = future.result()
                        except BaseException as error:  # noqa: BLE001  (reported per job)
                            results = error
                        yield from unit_outcomes(unit, results)
                _drain(events, on_episode)
            except BaseException:
                # Interrupted: stop the workers now rather than finishing their jobs.
                for process in list(getattr(pool, "_processes", {}).values()):
                    process.terminate()
                pool.shutdown(wait=False, cancel_futures=True)
                raise
            pool.shutdown(wait=True)


def _start_manager(context: Any) -> Any:
    """The pool's event queue server, or one line saying why no process could start."""
    try:
        return context.Manager()
    except (EOFError, OSError) as error:
        raise SuiteError(
            f"the worker processes did not start ({type(error).__name__}): a script that runs "
            "the suite must call it under `if __name__ == \"__main__\":` (spawned workers "
            "import the script again), or pass --workers 1"
        ) from None


def run_job(
    job: Job, options: RunOptions, emit: Callable[[EpisodeRecord, float], None]
) -> JobResult:
    """The job function every executor runs: :func:`suite.runner.execute`, with a bug
    in an algorithm turned into :class:`JobFailed` carrying the worker's traceback
    (a user error, :func:`suite.errors.user_errors`, passes as it is)."""
    try:
        return execute(job, lambda record, _diagnostics, rate: emit(record, rate), options)
    except user_errors():
        raise
    except Exception as error:  # noqa: BLE001  (carried to the driver with its traceback)
        raise JobFailed(f"{type(error).__name__}: {error}", traceback.format_exc()) from None


def run_batch(
    batch: SeedBatch, options: RunOptions, emit: EpisodeProgress
) -> list[JobResult]:
    """A seed batch's job function: :func:`suite.batched.train_seed_batched`, errors
    handled as :func:`run_job` handles them."""
    from suite.batched import train_seed_batched

    try:
        return train_seed_batched(
            batch.jobs,
            lambda job, record, _diagnostics, rate: emit(job, record, rate),
            options,
        )
    except user_errors():
        raise
    except Exception as error:  # noqa: BLE001  (carried to the driver with its traceback)
        raise JobFailed(f"{type(error).__name__}: {error}", traceback.format_exc()) from None


def run_unit(unit: Unit, options: RunOptions, emit: EpisodeProgress) -> list[JobResult]:
    """What every executor runs for a unit: its jobs' results, in the unit's order."""
    if isinstance(unit, SeedBatch):
        return run_batch(unit, options, emit)
    return [run_job(unit, options, lambda record, rate: emit(unit, record, rate))]


def unit_outcomes(
    unit: Unit, results: list[JobResult] | BaseException
) -> Iterator[tuple[Job, JobResult | BaseException]]:
    """(job, its result) for each job of a finished unit; a failed unit fails every job."""
    jobs = unit_jobs(unit)
    if isinstance(results, BaseException):
        for job in jobs:
            yield job, results
    else:
        yield from zip(jobs, results)


def _pool_worker(unit: Unit, options: RunOptions, events: queue.Queue) -> list[JobResult]:
    return run_unit(unit, options, lambda job, record, rate: events.put((job, record, rate)))


def _drain(events: queue.Queue, on_episode: EpisodeProgress) -> None:
    while True:
        try:
            job, record, rate = events.get_nowait()
        except queue.Empty:
            return
        on_episode(job, record, rate)
