"""The Ray executor: the suite's pure jobs on a Ray cluster, for grids beyond one machine.

:class:`RayExecutor` implements the same protocol as
:class:`suite.executors.LocalExecutor` and runs the same job functions,
:func:`suite.executors.run_unit`, as one Ray task per unit (a job or a seed
batch) with one CPU each.
Results come back in completion order; workers never touch the results store.
Workers push each finished episode to a small progress actor, which the driver
drains while it waits, so progress shows while the jobs run. Each job trains on
one thread (:func:`suite.runner.execute` sets torch's; Ray sets
``OMP_NUM_THREADS`` to the task's one CPU), which keeps CPU runs bit-identical
to the local executor's.

Local instance or cluster:

- ``RayExecutor()`` starts a private Ray instance on this machine with one CPU
  per core (or ``num_cpus``) and shuts it down on :meth:`RayExecutor.close`
  (or at exit). The editable install makes the project importable in its
  workers.
- ``RayExecutor(address="ray://head:10001")`` (Ray Client) or
  ``address="auto"`` (on a node of the cluster) connects to a running cluster,
  which it leaves running. Ray workers import the job function by name, so the
  suite must be installed, at the same code version, on every node
  (``pip install -c constraints.txt -e '.[ray]'``), or shipped with the job via
  ``runtime_env={"working_dir": "/path/to/the/checkout"}`` (then its
  dependencies must be on the nodes, or listed under ``"pip"``).
- Where Ray is already initialised in this process, that instance is used as
  it is (``address``, ``num_cpus`` and ``runtime_env`` are then not applied) and
  is never shut down by the executor.

Ray is imported inside the executor, so ``import suite.ray_executor`` works
without it; constructing a :class:`RayExecutor` without it is a one-line
:class:`~suite.errors.SuiteError`.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from typing import Any, Self

from suite.errors import SuiteError, user_errors
from suite.executors import (
    EpisodeProgress,
    JobFailed,
    Unit,
    default_workers,
    run_unit,
    unit_jobs,
    unit_outcomes,
)
from suite.registry import Registrations, install_registrations, runtime_registrations
from suite.runner import Job, JobResult, RunOptions
from suite.types import EpisodeRecord

# Seconds the driver waits for a job to finish before it relays progress again.
_POLL_SECONDS = 0.2

_INSTALL_HINT = "pip install -c constraints.txt -e '.[ray]' (or `make setup`)"


def _with_pinned_numerics(runtime_env: dict[str, Any] | None) -> dict[str, Any]:
    from suite.numerics import pinned_environment

    settings = dict(runtime_env or {})
    settings["env_vars"] = {**pinned_environment(), **settings.get("env_vars", {})}
    return settings


class RayExecutor:
    """Jobs as Ray tasks, one CPU each, on a local Ray instance or a Ray cluster."""

    def __init__(
        self,
        address: str | None = None,
        options: RunOptions | None = None,
        num_cpus: int | None = None,
        runtime_env: dict[str, Any] | None = None,
    ) -> None:
        """Connect to Ray now, so that a missing Ray or an unreachable cluster fails
        before the driver starts any run.

        ``address``: a cluster ("ray://host:10001", "auto", "host:6379"); None starts
        a local instance. ``num_cpus``: the local instance's CPUs (default: the
        cores this process may use); not allowed with ``address``, since a cluster
        has its own. ``runtime_env``: passed to ``ray.init`` (a ``working_dir`` to
        ship the suite to the nodes, a ``worker_process_setup_hook``, ...).
        """
        try:
            import ray
        except ImportError:
            raise SuiteError(f"the Ray backend needs Ray: {_INSTALL_HINT}") from None
        if address is not None and num_cpus is not None:
            raise SuiteError(
                f"num_cpus sizes a local Ray instance; the cluster at {address!r} has its own CPUs"
            )
        if num_cpus is not None and num_cpus < 1:
            raise SuiteError(f"num_cpus must be at least 1, got {num_cpus}")
        self.options = options or RunOptions()
        self._started_ray = False
        self._progress_inbox: Any = None  # a Ray actor, started by the first run
        self._runs = 0
        if ray.is_initialized():
            return
        settings: dict[str, Any] = {
            # Quiet: Ray's start-up lines and the workers' output stay out of the
            # progress display (a failed job's traceback comes back with its JobFailed).
            "logging_level": logging.ERROR,
            "log_to_driver": False,
            # Workers start with the driver's pinned numerics (suite.numerics): they
            # import NumPy before any suite code could set them.
            "runtime_env": _with_pinned_numerics(runtime_env),
        }
        if address is None:
            # "local" rather than None: a RAY_ADDRESS in the environment must not turn
            # a local run into a cluster one.
            settings.update(
                address="local",
                num_cpus=num_cpus or default_workers(),
                include_dashboard=False,
            )
        else:
            settings["address"] = address
        try:
            ray.init(**settings)
        except ConnectionError as error:
            raise SuiteError(f"cannot connect to the Ray cluster at {address!r}: {error}") from None
        self._started_ray = True

    def close(self) -> None:
        """Shut down the Ray instance this executor started (if any); a cluster it
        connected to keeps running, and only this driver disconnects."""
        import ray

        if self._progress_inbox is not None and ray.is_initialized():
            ray.kill(self._progress_inbox)
        self._progress_inbox = None
        if self._started_ray and ray.is_initialized():
            ray.shutdown()
        self._started_ray = False

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    @property
    def workers(self) -> int:
        """The CPUs of the Ray instance or cluster (each unit takes one)."""
        import ray

        return max(1, int(ray.cluster_resources().get("CPU", 1)))

    def run(
        self, units: list[Unit], on_episode: EpisodeProgress
    ) -> Iterator[tuple[Job, JobResult | BaseException]]:
        """Submit every unit (a job or a seed batch) at once (Ray queues what the CPUs
        cannot take yet) and yield ``(job, result or exception)`` as each finishes, relaying episode
        progress to ``on_episode`` meanwhile. A failed job never stops the others; an
        exception in this loop (Ctrl-C included) cancels every unfinished job."""
        import ray

        if not units:
            return
        inbox = self._inbox(ray)
        self._runs += 1
        run_id = self._runs  # tells this run's events from those of an interrupted one
        # max_retries=0: a crashed worker is far more often a real fault (out of memory,
        # a segfault) than a lost node, and the driver records it as failed; the next
        # `suite run` restarts failed runs.
        task = ray.remote(num_cpus=1, max_retries=0)(_ray_worker)
        # What this process registered at run time (suite.registry), which Ray's workers,
        # started without it, install before they resolve their jobs.
        registrations = ray.put(
            runtime_registrations(job for unit in units for job in unit_jobs(unit)))
        pending = {
            task.remote(unit, self.options, inbox, run_id, registrations): unit for unit in units
        }
        try:
            while pending:
                done, _ = ray.wait(list(pending), num_returns=1, timeout=_POLL_SECONDS)
                # Before the results, so that a job's episodes always come first.
                for job, record, rate in ray.get(inbox.take.remote(run_id)):
                    on_episode(job, record, rate)
                for ref in done:
                    unit = pending.pop(ref)
                    yield from unit_outcomes(unit, _outcome(ray, ref, unit))
        except BaseException:
            # Interrupted, or the consumer stopped: free the CPUs now rather than
            # finishing jobs whose results nobody will store.
            for ref in pending:
                ray.cancel(ref, force=True)
            raise

    def _inbox(self, ray: Any) -> Any:
        # One inbox for the executor's life: an actor is a process of its own, and
        # starting one per run would cost a worker start each time.
        if self._progress_inbox is None:
            # num_cpus=0: the inbox must never take a CPU a job could use.
            self._progress_inbox = ray.remote(num_cpus=0)(_ProgressInbox).remote()
        return self._progress_inbox


class _ProgressInbox:
    """A small Ray actor between the workers and the driver: workers push episode
    events without waiting, the driver takes a run's events in one call."""

    def __init__(self) -> None:
        self._events: list[tuple[int, Job, EpisodeRecord, float]] = []

    def push(self, run_id: int, job: Job, record: EpisodeRecord, rate: float) -> None:
        self._events.append((run_id, job, record, rate))

    def take(self, run_id: int) -> list[tuple[Job, EpisodeRecord, float]]:
        """This run's events so far; those of earlier runs (cancelled jobs that were
        still pushing) are dropped."""
        events = [event[1:] for event in self._events if event[0] == run_id]
        self._events = [event for event in self._events if event[0] > run_id]
        return events


def _ray_worker(
    unit: Unit, options: RunOptions, inbox: Any, run_id: int, registrations: Registrations
) -> list[JobResult]:
    """The body of a Ray task: the unit's job function, with its episodes pushed to the inbox."""
    import ray

    install_registrations(registrations)

    pushed: list[Any] = []  # the last push only: an actor runs one caller's calls in order

    def emit(job: Job, record: EpisodeRecord, rate: float) -> None:
        pushed[:] = [inbox.push.remote(run_id, job, record, rate)]

    try:
        return run_unit(unit, options, emit)
    finally:
        # Return only once every episode is in the inbox, so that the driver relays
        # them all before it yields this job's result.
        if pushed:
            ray.get(pushed[0])


def _outcome(ray: Any, ref: Any, unit: Unit) -> list[JobResult] | BaseException:
    """A finished task's result, or the exception the job function raised (unwrapped
    from Ray's RayTaskError, so the driver sees the JobFailed or user error itself)."""
    try:
        return ray.get(ref)
    except ray.exceptions.RayTaskError as error:
        cause = error.cause
        if isinstance(cause, (JobFailed, *user_errors())):
            return cause
        # Raised outside the job function (the suite not importable on that node, an
        # unpicklable exception, ...): Ray's text carries the remote traceback.
        return JobFailed(f"{type(cause).__name__}: {cause}", str(error))
    except ray.exceptions.RayError as error:
        # The worker process or its node died (WorkerCrashedError, OutOfMemoryError,
        # NodeDiedError, ...) or the task could not run at all.
        summary = str(error).strip().splitlines()[0] if str(error).strip() else ""
        return JobFailed(
            f"the Ray worker running {unit.label} was lost ({type(error).__name__}): {summary}",
            str(error),
        )
