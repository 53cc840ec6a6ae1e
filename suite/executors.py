"""Executors run pure jobs and hand back their results; only the driver writes the store.

An executor's :meth:`run` takes jobs and an episode-progress callback and
yields ``(job, JobResult | BaseException)`` as jobs finish, in completion
order. The local executor is a process pool on this machine (or the calling
process itself for one worker).
"""

from __future__ import annotations

import multiprocessing
import os
import queue
import traceback
from collections.abc import Callable, Iterator
from concurrent import futures
from typing import Protocol

from suite.errors import SuiteError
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


class Executor(Protocol):
    def run(
        self, jobs: list[Job], on_episode: EpisodeProgress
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
        self, jobs: list[Job], on_episode: EpisodeProgress
    ) -> Iterator[tuple[Job, JobResult | BaseException]]:
        if not jobs:  # everything was done already
            return
        if self.workers == 1 or len(jobs) == 1:
            yield from self._run_inline(jobs, on_episode)
        else:
            yield from self._run_pool(jobs, on_episode)

    def _run_inline(
        self, jobs: list[Job], on_episode: EpisodeProgress
    ) -> Iterator[tuple[Job, JobResult | BaseException]]:
        for job in jobs:
            try:
                result: JobResult | BaseException = run_job(
                    job, self.options, lambda record, rate, job=job: on_episode(job, record, rate)
                )
            except (SuiteError, JobFailed) as error:
                result = error
            yield job, result

    def _run_pool(
        self, jobs: list[Job], on_episode: EpisodeProgress
    ) -> Iterator[tuple[Job, JobResult | BaseException]]:
        context = multiprocessing.get_context("spawn")  # no forked torch or sqlite state
        with context.Manager() as manager:
            events = manager.Queue()
            pool = futures.ProcessPoolExecutor(
                max_workers=min(self.workers, len(jobs)), mp_context=context
            )
            try:
                pending = {pool.submit(_pool_worker, job, self.options, events): job for job in jobs}
                while pending:
                    done, _ = futures.wait(pending, timeout=0.2, return_when=futures.FIRST_COMPLETED)
                    _drain(events, on_episode)
                    for future in done:
                        job = pending.pop(future)
                        try:
                            yield job, future.result()
                        except BaseException as error:  # noqa: BLE001  (reported per job)
                            yield job, error
                _drain(events, on_episode)
            except BaseException:
                # Interrupted: stop the workers now rather than finishing their jobs.
                for process in list(getattr(pool, "_processes", {}).values()):
                    process.terminate()
                pool.shutdown(wait=False, cancel_futures=True)
                raise
            pool.shutdown(wait=True)


def run_job(
    job: Job, options: RunOptions, emit: Callable[[EpisodeRecord, float], None]
) -> JobResult:
    """The job function every executor runs: :func:`suite.runner.execute`, with a bug
    in an algorithm turned into :class:`JobFailed` carrying the worker's traceback
    (a :class:`SuiteError` is a user error and passes as it is)."""
    try:
        return execute(job, lambda record, _diagnostics, rate: emit(record, rate), options)
    except SuiteError:
        raise
    except Exception as error:  # noqa: BLE001  (carried to the driver with its traceback)
        raise JobFailed(f"{type(error).__name__}: {error}", traceback.format_exc()) from None


def _pool_worker(job: Job, options: RunOptions, events: queue.Queue) -> JobResult:
    return run_job(job, options, lambda record, rate: events.put((job, record, rate)))


def _drain(events: queue.Queue, on_episode: EpisodeProgress) -> None:
    while True:
        try:
            job, record, rate = events.get_nowait()
        except queue.Empty:
            return
        on_episode(job, record, rate)
