"""A protocol's table (SPEC 5): exactly its runs, taken from the stores, scored its way.

The protocol's jobs are resolved to run keys as ``suite run`` resolves them,
so a run counts for a protocol exactly when it is one of the protocol's jobs
(same task budget, same config): a shorter smoke run of the same algorithm,
or a run with other overrides, is never mixed into its table. A protocol
only partly run still gets its table, saying which runs are missing.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

from leaderboard.aggregate import GroupKey, LeaderboardRow, score_run, task_from_dict
from suite.runner import resolve
from suite.store import ResultsStore, RunKey, RunRow
from suite.types import TaskSpec
from tasks.protocols import Entry, ProtocolSpec


@dataclass(frozen=True)
class MissingRuns:
    """The seeds of one (task, entry) with no finished run in any store."""

    task: str
    entry: Entry
    seeds: tuple[int, ...]


@dataclass
class ProtocolRuns:
    protocol: ProtocolSpec
    rows: list[LeaderboardRow]  # one per (task, entry), in protocol order; some may be empty
    finished: int
    total: int
    missing: list[MissingRuns]

    def coverage(self) -> str:
        """'12 of 35 runs finished; missing: cvpo seeds 3,4; sac seed 0'."""
        text = f"{self.finished} of {self.total} runs finished"
        if not self.missing:
            return text
        several_tasks = len(self.protocol.tasks) > 1
        parts = [
            (f"{missing.task} " if several_tasks else "")
            + f"{missing.entry.label} seed{'s' if len(missing.seeds) > 1 else ''} "
            + format_seeds(missing.seeds)
            for missing in self.missing
        ]
        return f"{text}; missing: " + "; ".join(parts)


def select_protocol_runs(
    stores: ResultsStore | Sequence[ResultsStore], protocol: ProtocolSpec
) -> ProtocolRuns:
    """The protocol's finished runs, one row per (task, entry) in protocol order.

    A key done in several stores is taken from the first. With the protocol's
    ``metric_range`` set, every run is scored over that range (the stored task
    spec with the range replaced) instead of its task's window.
    """
    stores = [stores] if isinstance(stores, ResultsStore) else list(stores)
    rows: dict[tuple[str, Entry], LeaderboardRow] = {}
    missing: dict[tuple[str, Entry], list[int]] = {}
    finished = 0
    jobs = protocol.jobs()
    for job in jobs:
        resolved = resolve(job)
        entry = Entry(job.algorithm, job.variant)
        group = (job.task, entry)
        if group not in rows:
            key = GroupKey(job.task, job.algorithm, job.variant, resolved.key.config_hash)
            rows[group] = LeaderboardRow(
                key, _scored_task(resolved.task, protocol), reference=entry == protocol.reference
            )
        found = _first_done(stores, resolved.key)
        if found is None:
            missing.setdefault(group, []).append(job.seed)
            continue
        store, run = found
        task = _scored_task(task_from_dict(run.task_spec), protocol)
        rows[group].task = task  # the spec the runs were made under, as collect() uses
        rows[group].runs.append(score_run(store, run, task))
        finished += 1
    return ProtocolRuns(
        protocol,
        list(rows.values()),
        finished,
        len(jobs),
        [MissingRuns(task, entry, tuple(seeds)) for (task, entry), seeds in missing.items()],
    )


def format_seeds(seeds: Sequence[int]) -> str:
    """'3,4', '0-4', '0-2,7': three or more consecutive seeds as a range, as --seeds reads them."""
    parts: list[str] = []
    ordered = sorted(seeds)
    start = 0
    for index in range(1, len(ordered) + 1):
        if index < len(ordered) and ordered[index] == ordered[index - 1] + 1:
            continue
        run = ordered[start:index]
        parts.append(f"{run[0]}-{run[-1]}" if len(run) >= 3 else ",".join(map(str, run)))
        start = index
    return ",".join(parts)


def _scored_task(task: TaskSpec, protocol: ProtocolSpec) -> TaskSpec:
    if protocol.metric_range is None:
        return task
    return dataclasses.replace(task, metric_range=protocol.metric_range)


def _first_done(stores: list[ResultsStore], key: RunKey) -> tuple[ResultsStore, RunRow] | None:
    for store in stores:
        run = store.find(key)
        if run is not None and run.status == "done":
            return store, run
    return None
