"""A protocol's table (SPEC 5): exactly its runs, taken from the stores, scored its way.

The board reads records and protocol definitions only: no algorithm is
imported and no run key recomputed. A stored run counts for one of the
protocol's jobs when its record says it was made as that job: the same task,
algorithm, variant and seed, the task spec the job runs under (its episode
budget, cost limit and windows, from the task registry and the protocol), and
no config overrides beyond its variant's (``runs.overrides``, which `suite run`
records; a run stored before it did is taken as having none). So a shorter smoke
run of the same algorithm, or a run with ``--set`` overrides, is never mixed
into its table. A protocol only partly run still gets its table, saying which
runs are missing.

Which defaults the algorithm had when a run was made is not checked: the board
cannot know the current ones without importing the algorithm, and a board
rebuilt from a store should not change because the code's defaults moved on.
A row is one configuration, though: where a job's runs are stored under
several (the defaults changed and the protocol was run again), the row takes
the configuration of its most recently finished run, and seeds not run under
it count as missing. `suite run` and `suite status` do compare with the current
defaults: a run made under older ones is missing to them and is run again,
after which the board moves to the new configuration. Each run's code version
is on the board (runs.csv, and the settings under *What the runs show*).

A protocol with budgets (SPEC 4.7) has one row per (task, budget, entry): its
entries' runs are each held to one budget d, and its fixed entries' runs
(made once, at the task's own limit) are scored at every budget d of the task,
their task spec's limit replaced by d, and shown in every budget's table.
The reference is marked, and compared with, within each (task, budget).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

from leaderboard.aggregate import (
    GroupKey,
    LeaderboardRow,
    RunScore,
    budget_of,
    group_by_budget,
    same_budget,
    score_run,
    task_from_dict,
)
from suite.errors import SuiteError
from suite.jobs import Job, job_task, task_to_dict
from suite.store import ResultsStore, RunRow
from suite.types import TaskSpec
from tasks.protocols import Entry, ProtocolSpec


@dataclass(frozen=True)
class MissingRuns:
    """The seeds of one (task, entry) with no finished run in any store; ``budget``: the
    per-episode budget the runs are held to (None: the task's own limit, a fixed entry's)."""

    task: str
    entry: Entry
    seeds: tuple[int, ...]
    budget: float | None = None


@dataclass
class ProtocolRuns:
    protocol: ProtocolSpec
    rows: list[LeaderboardRow]  # one per (task, budget, entry), in protocol order; some empty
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
            + f"{missing.entry.label}"
            + ("" if missing.budget is None else f" d={missing.budget:g}")
            + f" seed{'s' if len(missing.seeds) > 1 else ''} "
            + format_seeds(missing.seeds)
            for missing in self.missing
        ]
        return f"{text}; missing: " + "; ".join(parts)


def select_protocol_runs(
    stores: ResultsStore | Sequence[ResultsStore],
    protocol: ProtocolSpec,
    cost_limit: float | None = None,
) -> ProtocolRuns:
    """The protocol's finished runs, one row per (task, budget, entry) in protocol order
    (in a budget protocol: per task, budgets from the tightest, entries then fixed entries).

    A key done in several stores is taken from the first. With the protocol's
    ``metric_range`` set, every run is scored over that range (the stored task
    spec with the range replaced) instead of its task's window. ``cost_limit``
    keeps only the rows held to that per-episode budget (and the jobs behind
    them); a protocol with no such budget is an error naming the ones it has.
    """
    stores = [stores] if isinstance(stores, ResultsStore) else list(stores)
    rows: dict[tuple[str, float | None, Entry], LeaderboardRow] = {}
    missing: dict[tuple[str, float | None, Entry], list[int]] = {}
    finished = 0
    grouped = [
        ([budget for budget in group if cost_limit is None or same_budget(budget, cost_limit)],
         job)
        for group, job in _grouped_jobs(protocol)
    ]
    grouped = [(budgets, job) for budgets, job in grouped if budgets]
    jobs = [job for _, job in grouped]
    found = _recorded_runs(stores, jobs)
    configurations = _configurations(found)
    for budgets, job in grouped:
        task_spec = job_task(job)
        entry = Entry(job.algorithm, job.variant)
        configuration = configurations.get(_job_group(job), "")
        fixed = job.cost_limit is None and protocol.task_budgets(job.task) is not None
        for budget in budgets:
            if (job.task, budget, entry) not in rows:
                key = GroupKey(job.task, job.algorithm, job.variant, configuration, budget)
                rows[job.task, budget, entry] = LeaderboardRow(
                    key, _scored_task(task_spec, protocol, budget if fixed else None),
                    reference=entry == protocol.reference, fixed=fixed,
                )
        # The first store's run of the row's configuration (a key is unique in a store).
        run_of_row = [(store, run) for store, run in found[job]
                      if run.key.config_hash == configuration]
        if not run_of_row:
            missing.setdefault((job.task, job.cost_limit, entry), []).append(job.seed)
            continue
        store, run = run_of_row[0]
        stored = task_from_dict(run.task_spec)
        score: RunScore | None = None
        for budget in budgets:
            task = _scored_task(stored, protocol, budget if fixed else None)
            # Read the run once; a fixed entry's other budgets rescore what was read.
            score = score_run(store, run, task) if score is None else score.rescored(task)
            row = rows[job.task, budget, entry]
            # The spec the runs were made under (a fixed entry's with the budget in place
            # of its limit), as collect() scores them.
            row.task = task
            row.runs.append(score)
        finished += 1
    if cost_limit is not None and not jobs:
        raise SuiteError(
            f"protocol {protocol.id!r} holds no rows to a per-episode budget of {cost_limit:g}; "
            + _budgets_text(protocol)
        )
    return ProtocolRuns(
        protocol,
        # Each group's rows together (a fixed entry's rows were made for every budget at once).
        [row for group in group_by_budget(list(rows.values())).values() for row in group],
        finished,
        len(jobs),
        [
            MissingRuns(task, entry, tuple(seeds), budget)
            for (task, budget, entry), seeds in missing.items()
        ],
    )


def _grouped_jobs(protocol: ProtocolSpec) -> list[tuple[tuple[float | None, ...], Job]]:
    """(the budgets of the rows a job's run counts for, the job), in table order.

    An entry's job counts at its own budget; a fixed entry's at each of its
    task's budgets; outside a budget protocol, at the task's own one.
    """
    jobs = protocol.jobs()
    grouped = []
    for task in protocol.tasks:
        task_jobs = [job for job in jobs if job.task == task]
        budgets = protocol.task_budgets(task)
        if budgets is None:
            own = budget_of(job_task(task_jobs[0])) if task_jobs else None
            grouped += [((own,), job) for job in task_jobs]
            continue
        limits = sorted(budgets.limits)
        for limit in limits:
            grouped += [((limit,), job) for job in task_jobs if job.cost_limit == limit]
        grouped += [(tuple(limits), job) for job in task_jobs if job.cost_limit is None]
    return grouped


def _job_group(job: Job) -> tuple:
    """The jobs of one row's runs: a job but for its seed."""
    return job.task, job.algorithm, job.variant, job.episodes, job.cost_limit


def _recorded_runs(
    stores: list[ResultsStore], jobs: list[Job]
) -> dict[Job, list[tuple[ResultsStore, RunRow]]]:
    """job -> the finished runs whose records say they were made as that job (see the
    module doc), in store order; several where they were made under several configs."""
    plain: dict[tuple, list[tuple[ResultsStore, RunRow]]] = {}
    for store in stores:
        for run in store.runs():
            if run.overrides:  # made with --set: another configuration than the protocol's
                continue
            key = run.key
            plain.setdefault((key.task, key.algorithm, key.variant, key.seed), []).append(
                (store, run))
    found = {}
    specs: dict[tuple, dict] = {}
    for job in jobs:
        group = _job_group(job)
        if group not in specs:
            specs[group] = task_to_dict(job_task(job))
        found[job] = [
            (store, run)
            for store, run in plain.get((job.task, job.algorithm, job.variant, job.seed), [])
            if run.task_spec == specs[group]
        ]
    return found


def _configurations(found: dict[Job, list[tuple[ResultsStore, RunRow]]]) -> dict[tuple, str]:
    """Per job group (one row's runs), the config hash of its most recently finished run:
    the configuration its row shows."""
    newest: dict[tuple, tuple[float, str]] = {}
    for job, runs in found.items():
        for _, run in runs:
            finished = run.finished_at or run.started_at or 0.0
            group = _job_group(job)
            if group not in newest or finished > newest[group][0]:
                newest[group] = (finished, run.key.config_hash)
    return {group: config_hash for group, (_, config_hash) in newest.items()}


def _budgets_text(protocol: ProtocolSpec) -> str:
    if not protocol.budgets:
        return "it runs at each task's own limit (" + ", ".join(protocol.tasks) + "); drop --cost-limit"
    listed = "; ".join(
        f"{budgets.task} {', '.join(f'{limit:g}' for limit in sorted(budgets.limits))}"
        for budgets in protocol.budgets
    )
    return f"its budgets: {listed}"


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


def _scored_task(task: TaskSpec, protocol: ProtocolSpec, budget: float | None) -> TaskSpec:
    """The spec a run is scored under: the protocol's metric range, and for a fixed
    entry's run the budget ``budget`` in place of the limit it was run at."""
    if budget is not None:
        task = task.with_episode_budget(budget)
    if protocol.metric_range is None:
        return task
    return dataclasses.replace(task, metric_range=protocol.metric_range)
