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
            TextColumn("SR {task.fields[sr]:.2f} VR {task.fields[vr]:.3f}"),
            TextColumn("{task.fields[rate]:>6,.0f} st/s"),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
            console=self.console,
            refresh_per_second=4,
        )
        self._ids: dict[Job, TaskID] = {}
        self._recent: dict[Job, deque[tuple[bool, float]]] = {}
        self._totals: dict[Job, int] = {}

    def __enter__(self) -> Self:
        self._progress.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        self._progress.__exit__(*exc)

    def add(self, job: Job, episodes: int) -> None:
        self._ids[job] = self._progress.add_task(job.label, total=episodes, sr=0.0, vr=0.0, rate=0.0)
        self._recent[job] = deque(maxlen=RECENT_EPISODES)
        self._totals[job] = episodes

    def episode(self, job: Job, record: EpisodeRecord, rate: float) -> None:
        recent = self._recent[job]
        recent.append((record.success, record.violation_steps / max(record.length, 1)))
        done, total = record.episode + 1, self._totals[job]
        success_rate = sum(success for success, _ in recent) / len(recent)
        violation_rate = sum(violation for _, violation in recent) / len(recent)
        self._progress.update(
            self._ids[job], completed=done, sr=success_rate, vr=violation_rate, rate=rate
        )
        if not self.console.is_terminal and done % max(1, total // PLAIN_LINES) == 0:
            # No live display into a log file or a pipe: a plain line every tenth instead.
            self.console.print(
                f"{job.label}: {done}/{total} episodes, recent SR {success_rate:.2f} "
                f"VR {violation_rate:.3f}, {rate:,.0f} steps/s"
            )

    def message(self, text: str) -> None:
        self._progress.console.print(text)
