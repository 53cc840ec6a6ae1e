"""Where the jobs of a grid stand in a results store: `suite status` and `--dry-run`.

A job is
- ``done``: its records are in the store (never run again);
- ``failed``: it raised; the store keeps the traceback; the next run retries it;
- ``running``: a live `suite run` is on it (heartbeat within ``STALE_SECONDS``, and
  its driver process alive when it is on this host);
- ``queued``: a live `suite run` holds it, no episode finished yet;
- ``interrupted``: its `suite run` stopped; the next run resumes it from its
  checkpoint, or restarts it;
- ``missing``: never started.

The summary line gives the worker time the done jobs took: a run's wall time, and for
seeds trained together in a batch each one's wall time over the batch size. A batch
runs until its longest member ends, so where its members end at different times this
undercounts it (by a tenth in the budget grid's SAC-Lag batches): a lower bound of what
the grid cost one worker (divide by the workers for wall time). It then estimates the
worker time the jobs not done still need: the episodes each has left at the worker
seconds per episode of the done runs of its task, algorithm and variant (or of its task
and algorithm; on a task with none, of the algorithm elsewhere, scaled by the tasks'
episode step caps), a rough guide where budgets and seeds change episode lengths.
"""

from __future__ import annotations

import os
import socket
import time
from collections import Counter
from dataclasses import dataclass

from suite.checkpoints import CheckpointDir
from suite.progress import format_duration
from suite.runner import Job, ResolvedJob
from suite.store import ResultsStore, RunRow

STALE_SECONDS = 120.0  # heartbeats come every few seconds while any job of a grid ends episodes
STATES = ("done", "failed", "running", "queued", "interrupted", "missing")


@dataclass(frozen=True)
class JobStatus:
    job: Job
    state: str
    episodes_budget: int
    episodes_done: int | None = None  # of a running job
    checkpoint_episodes: int | None = None  # where an interrupted job would resume
    error: str | None = None  # the last line of a failed job's traceback
    worker_seconds: float | None = None  # of a done job (see worker_seconds())
    estimate_seconds: float | None = None  # worker time a job not done still needs


def job_statuses(
    resolved: list[ResolvedJob],
    store: ResultsStore,
    checkpoint_dir: str | None = None,
    now: float | None = None,
    rates: WorkRates | None = None,
) -> list[JobStatus]:
    """``rates``: the store's WorkRates, where a caller asks for several grids of one
    store (read from the store when not given)."""
    now = time.time() if now is None else now
    checkpoints = CheckpointDir(checkpoint_dir) if checkpoint_dir else None
    rates = WorkRates(store.runs(status="done")) if rates is None else rates
    statuses = []
    for item in resolved:
        row = store.find(item.key)
        state = run_state(row, now)
        resume_at = None
        if checkpoints is not None and state in ("interrupted", "running", "queued", "missing"):
            resume_at = checkpoints.episodes(item.key)
        estimate = None
        if state != "done":
            reached = (row.episodes_done if state == "running" else resume_at) or 0
            estimate = rates.estimate(item, max(item.task.episodes - reached, 0))
        statuses.append(
            JobStatus(
                job=item.job,
                state=state,
                episodes_budget=item.task.episodes,
                episodes_done=row.episodes_done if row is not None else None,
                checkpoint_episodes=resume_at,
                error=_last_line(row.error) if row is not None and row.error else None,
                worker_seconds=worker_seconds(row) if state == "done" else None,
                estimate_seconds=estimate,
            )
        )
    return statuses


def run_state(row: RunRow | None, now: float | None = None) -> str:
    """One of STATES for a stored run (``missing`` where there is none)."""
    now = time.time() if now is None else now
    if row is None:
        return "missing"
    if row.status in ("done", "failed"):
        return row.status
    stale = row.heartbeat_at is None or now - row.heartbeat_at > STALE_SECONDS
    if stale or _driver_gone(row.driver):
        return "interrupted"
    return "queued" if row.episodes_done is None else "running"


def worker_seconds(row: RunRow) -> float | None:
    """A finished run's worker time: its wall time, or in a seed batch its wall time (the
    batch's until this member ended) over the batch size."""
    if row.wall_seconds is None:
        return None
    prefix = "seed-batch of "
    members = row.execution[len(prefix):] if (row.execution or "").startswith(prefix) else "1"
    return row.wall_seconds / int(members)


class WorkRates:
    """Worker seconds per training episode of the done runs, by (task, algorithm, variant)
    and (task, algorithm); on a task with none, the algorithm's (and variant's) seconds
    per episode step cap on other tasks of the same env (so of its engine), else on any
    task, times this task's cap (costs go with steps)."""

    def __init__(self, done: list[RunRow]) -> None:
        self._totals: dict[tuple, list[float]] = {}
        for row in done:
            seconds = worker_seconds(row)
            cap = row.task_spec.get("max_episode_steps")
            if seconds is None or row.episodes_budget <= 0 or not cap:
                continue
            key, env = row.key, row.task_spec.get("env_id")
            for group, units in (
                ((key.task, key.algorithm, key.variant), row.episodes_budget),
                ((key.task, key.algorithm), row.episodes_budget),
                ((("env", env), key.algorithm, key.variant), row.episodes_budget * cap),
                ((("env", env), key.algorithm), row.episodes_budget * cap),
                (("any task", key.algorithm, key.variant), row.episodes_budget * cap),
                (("any task", key.algorithm), row.episodes_budget * cap),
            ):
                total = self._totals.setdefault(group, [0.0, 0.0])
                total[0] += seconds
                total[1] += units

    def _rate(self, group: tuple) -> float | None:
        total = self._totals.get(group)
        return None if total is None else total[0] / total[1]

    def per_episode(self, item: ResolvedJob) -> float | None:
        """Worker seconds a training episode of ``item`` is expected to take."""
        return self.estimate(item, 1)

    def estimate(self, item: ResolvedJob, episodes_left: int) -> float | None:
        key = item.key
        for group in ((key.task, key.algorithm, key.variant), (key.task, key.algorithm)):
            if (rate := self._rate(group)) is not None:
                return rate * episodes_left
        env = ("env", item.task.env_id)
        for group in ((env, key.algorithm, key.variant), (env, key.algorithm),
                      ("any task", key.algorithm, key.variant), ("any task", key.algorithm)):
            if (rate := self._rate(group)) is not None:
                return rate * episodes_left * item.task.max_episode_steps
        return None


def _driver_gone(driver: str | None) -> bool:
    """True when the run's `suite run` was on this host and its process is gone."""
    host, _, pid = (driver or "").rpartition(":")
    if host != socket.gethostname() or not pid.isdigit():
        return False  # another machine's driver: only its heartbeat tells
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return True
    except PermissionError:
        return False
    return False


def _last_line(text: str) -> str:
    lines = [line for line in text.strip().splitlines() if line.strip()]
    return lines[-1].strip() if lines else text


def render_statuses(statuses: list[JobStatus], title: str, *, workers: int = 1) -> str:
    """A summary line, then one line per job that is not done. With ``workers`` > 1 the
    time left is also given as wall time on that many workers (at best: it assumes they
    stay busy to the end)."""
    counts = Counter(status.state for status in statuses)
    timed = [status.worker_seconds for status in statuses if status.worker_seconds is not None]
    took = {"done": f" ({format_duration(sum(timed))} of worker time)"} if timed else {}
    summary = ", ".join(f"{counts[state]} {state}{took.get(state, '')}"
                        for state in STATES if counts[state])
    left = [status for status in statuses if status.state != "done"]
    if left and any(status.estimate_seconds is not None for status in left):
        unknown = sum(status.estimate_seconds is None for status in left)
        estimate = sum(status.estimate_seconds or 0.0 for status in left)
        summary += (f"; about {format_duration(estimate)} of worker time left at the done "
                    "runs' rates" + (f" ({unknown} job(s) with none to go by)" if unknown else ""))
        if workers > 1:
            summary += f", at best {format_duration(estimate / workers)} on {workers} workers"
    lines = [f"{title}: {len(statuses)} job(s): {summary or 'none'}"]
    for status in statuses:
        if status.state == "done":
            continue
        detail = ""
        if status.state == "running" and status.episodes_done is not None:
            detail = f" ({status.episodes_done}/{status.episodes_budget} episodes)"
        elif status.state == "failed" and status.error:
            detail = f": {status.error}"
        if status.checkpoint_episodes:
            detail += (
                f" [checkpoint at episode {status.checkpoint_episodes}/{status.episodes_budget}]"
            )
        lines.append(f"  {status.state:<11} {status.job.label}{detail}")
    return "\n".join(lines)
