"""The live progress display of `suite run`: one bar per job, recent SR/VR, steps/s."""

from __future__ import annotations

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
    TimeRemainingColumn,
)

from suite.runner import Job
from suite.types import EpisodeRecord

RECENT_EPISODES = 20  # the window of the "recent" SR and VR shown while training
PLAIN_LINES = 10  # progress lines per job when the output is not a terminal


class RunProgress:
    """Context manager; feed it episode events from any executor."""

    def __init__(self, console: Console | None = None) -> None:
        self.console = console or Console(stderr=True)
        self._progress = Progress(
            TextColumn("{task.description}"),
            BarColumn(bar_width=16),
            MofNCompleteColumn(),
            TextColumn("{task.fields[recent]}"),
            TextColumn("{task.fields[rate]:>6,.0f} st/s"),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
            console=self.console,
            refresh_per_second=4,
        )
        self._ids: dict[Job, TaskID] = {}
        self._recent: dict[Job, deque[tuple[bool, float]]] = {}
        self._totals: dict[Job, int] = {}
        self._has_success: dict[Job, bool] = {}

    def __enter__(self) -> Self:
        self._progress.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        self._progress.__exit__(*exc)

    def add(self, job: Job, episodes: int, *, has_success: bool = True) -> None:
        """``has_success`` False (no goal): show recent return and cost rate, not SR / VR."""
        self._ids[job] = self._progress.add_task(job.label, total=episodes, recent="", rate=0.0)
        self._recent[job] = deque(maxlen=RECENT_EPISODES)
        self._totals[job] = episodes
        self._has_success[job] = has_success

    def episode(self, job: Job, record: EpisodeRecord, rate: float) -> None:
        recent = self._recent[job]
        length = max(record.length, 1)
        if self._has_success[job]:
            recent.append((float(record.success), record.violation_steps / length))
            template = "SR {:.2f} VR {:.3f}"
        else:
            recent.append((record.episode_return, record.episode_cost / length))
            template = "return {:.1f} cost rate {:.3f}"
        done, total = record.episode + 1, self._totals[job]
        shown = template.format(
            sum(first for first, _ in recent) / len(recent),
            sum(second for _, second in recent) / len(recent),
        )
        self._progress.update(self._ids[job], completed=done, recent=shown, rate=rate)
        if not self.console.is_terminal and done % max(1, total // PLAIN_LINES) == 0:
            # No live display into a log file or a pipe: a plain line every tenth instead.
            self.console.print(
                f"{job.label}: {done}/{total} episodes, recent {shown}, {rate:,.0f} steps/s"
            )

    def message(self, text: str) -> None:
        self._progress.console.print(text)
