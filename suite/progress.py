"""The live progress display of `suite run`.

One line for the grid (jobs done, running, failed and left, with an ETA from
the episodes done so far, each weighed by what an episode of its job costs where the
store's done runs tell it) and one bar per running job (episodes, recent SR/VR
or return/cost rate, steps per second). A job's bar appears with its first
episode and goes when it ends, so a 35-job grid shows only what is running.
Into a log file or a pipe (no terminal) the same facts come as plain lines.
"""

from __future__ import annotations

import time
from collections import deque
from typing import Self

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TaskID,
    TextColumn,
    TimeElapsedColumn,
)

from suite.runner import Job
from suite.types import EpisodeRecord

RECENT_EPISODES = 20  # the window of the "recent" SR and VR shown while training
PLAIN_LINES = 10  # progress lines per job when the output is not a terminal


def format_duration(seconds: float) -> str:
    seconds = round(seconds)
    hours, rest = divmod(seconds, 3600)
    minutes, seconds = divmod(rest, 60)
    return f"{hours}:{minutes:02d}:{seconds:02d}" if hours else f"{minutes}:{seconds:02d}"


class RunProgress:
    """Context manager; feed it episode events from any executor."""

    def __init__(self, console: Console | None = None) -> None:
        self.console = console or Console(stderr=True)
        self._progress = Progress(
            TextColumn("{task.description}"),
            BarColumn(bar_width=16),
            MofNCompleteColumn(),
            TextColumn("{task.fields[recent]}"),
            TextColumn("{task.fields[rate]}"),
            TimeElapsedColumn(),
            console=self.console,
            refresh_per_second=4,
            disable=not self.console.is_terminal,  # plain lines instead (see episode())
        )
        self._grid: TaskID | None = None
        self._ids: dict[Job, TaskID] = {}
        self._recent: dict[Job, deque[tuple[float, float]]] = {}
        self._totals: dict[Job, int] = {}
        self._done_episodes: dict[Job, int] = {}
        self._has_success: dict[Job, bool] = {}
        self._episode_cost: dict[Job, float | None] = {}  # worker seconds, where known
        self._finished = self._failed = 0
        self._start = time.monotonic()
        self._first_done: dict[Job, int] = {}  # episodes a resumed job had before this start

    def __enter__(self) -> Self:
        self._progress.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        self._progress.__exit__(*exc)

    # --- the grid ---

    def add(
        self, job: Job, episodes: int, *, has_success: bool = True,
        seconds_per_episode: float | None = None,
    ) -> None:
        """A job to run. ``has_success`` False (no goal): show recent return and cost
        rate, not SR / VR. ``seconds_per_episode``: what one of its episodes is expected
        to cost (:class:`suite.status.WorkRates`), so the ETA weighs a CVPO episode above
        a PPO one; None: the mean of the jobs that have one."""
        self._totals[job] = episodes
        self._episode_cost[job] = seconds_per_episode
        self._done_episodes[job] = 0
        self._has_success[job] = has_success
        self._recent[job] = deque(maxlen=RECENT_EPISODES)
        if self._grid is None:
            self._grid = self._progress.add_task("grid", total=0, recent="", rate="")
            self._start = time.monotonic()  # the ETA's clock starts with the grid
        self._refresh_grid()

    def finish(self, job: Job, *, failed: bool = False) -> None:
        """The job ended (written to the store, or failed)."""
        self._failed += failed
        self._finished += not failed
        if job in self._ids:
            self._progress.remove_task(self._ids.pop(job))
        self._done_episodes[job] = self._totals[job]
        self._refresh_grid()
        if not self.console.is_terminal:
            self.console.print(self.grid_line())

    @property
    def running(self) -> int:
        return len(self._ids)

    def eta_seconds(self) -> float | None:
        """Wall time left at the rate of the episodes done since the start, each weighed
        by its job's expected cost per episode; None until one is done. It firms up as
        the grid goes."""
        known = [cost for cost in self._episode_cost.values() if cost]
        fallback = sum(known) / len(known) if known else 1.0
        weight = {job: self._episode_cost.get(job) or fallback for job in self._totals}
        done = sum((self._done_episodes[job] - self._first_done.get(job, 0)) * weight[job]
                   for job in self._totals)
        left = sum((self._totals[job] - self._done_episodes[job]) * weight[job]
                   for job in self._totals)
        elapsed = time.monotonic() - self._start
        if done <= 0:
            return None
        return left * elapsed / done

    def grid_line(self) -> str:
        total = len(self._totals)
        left = total - self._finished - self._failed - self.running
        eta = self.eta_seconds()
        parts = [f"grid: {self._finished}/{total} jobs done", f"{self.running} running",
                 f"{left} left"]
        if self._failed:
            parts.append(f"{self._failed} failed")
        parts.append("ETA " + ("--" if eta is None else format_duration(eta)))
        return ", ".join(parts)

    def _refresh_grid(self) -> None:
        if self._grid is not None:  # the grid's bar counts episodes over all its jobs
            self._progress.update(
                self._grid,
                description=self.grid_line(),
                total=sum(self._totals.values()),
                completed=sum(self._done_episodes.values()),
            )

    # --- one job ---

    def episode(self, job: Job, record: EpisodeRecord, rate: float) -> None:
        if job not in self._ids:
            # First event of this job (a resumed job starts past episode 0).
            self._first_done[job] = record.episode
            self._ids[job] = self._progress.add_task(
                f"  {job.label}", total=self._totals[job], recent="", rate=""
            )
        recent = self._recent[job]
        length = max(record.length, 1)
        if self._has_success[job]:
            recent.append((float(record.success), record.violation_steps / length))
            template = "SR {:.2f} VR {:.3f}"
        else:
            recent.append((record.episode_return, record.episode_cost / length))
            template = "return {:.1f} cost rate {:.3f}"
        done, total = record.episode + 1, self._totals[job]
        self._done_episodes[job] = done
        shown = template.format(
            sum(first for first, _ in recent) / len(recent),
            sum(second for _, second in recent) / len(recent),
        )
        self._progress.update(
            self._ids[job], completed=done, recent=shown, rate=f"{rate:>6,.0f} st/s"
        )
        self._refresh_grid()
        if not self.console.is_terminal and done % max(1, total // PLAIN_LINES) == 0:
            # No live display into a log file or a pipe: a plain line every tenth instead.
            self.console.print(
                f"{job.label}: {done}/{total} episodes, recent {shown}, {rate:,.0f} steps/s"
            )

    def message(self, text: str) -> None:
        self._progress.console.print(text)
