"""How a grid's pending jobs become work units: seed batches where they pay, in a good order.

Jobs that differ only in their seed, of an algorithm with a seed-batched class
(:func:`suite.batched.seed_batched_class`), train together as one
:class:`~suite.executors.SeedBatch` of at most ``max_members`` seeds: one
process and one core for K seeds, in well under K times one seed's time.
Where that would leave cores idle (fewer units than workers), the largest
batches are split until every worker has a unit. Tasks whose env cannot be
pickled (a plugin's; every built-in env pickles) are not batched while checkpoints are on (a batch checkpoints
mid-episode, so it saves its envs; see :mod:`suite.batched`). Jobs whose
checkpoint is a seed batch's (an interrupted grid) form that batch again, so
it resumes.

Units are ordered longest first (the classic longest-processing-time rule,
which keeps the last core from finishing long after the others): a unit's
cost is its members' worker time, from the store's finished runs
(:class:`suite.status.WorkRates`: of the algorithm on its task, else on the
other tasks scaled by the episode step caps) times its budget; where the
store knows the algorithm nowhere, from the registry's ``relative_cost``
hint, scaled by K^0.5 for a batch of K (measured: 5 seeds take about 2x one).

A grid of several boards (`suite run --protocol all`) runs in stages, one
board's jobs after another's, the board with the least work left first
(:func:`board_stages`): an interrupted grid then leaves whole boards, not every
board in part. Units are longest first within their stage, and the next
stage's units fill the cores the end of a stage would leave idle.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence

from suite.batched import env_snapshots_supported, seed_batched_class
from suite.executors import SeedBatch, Unit, unit_jobs
from suite.registry import ALGORITHMS
from suite.runner import Job, ResolvedJob

# A job -> the worker seconds one of its training episodes is expected to take (in a
# seed batch, a member's share of the batch's wall time), or None where nothing is known
CostLookup = Callable[[ResolvedJob], float | None]


def batch_key(job: Job) -> tuple:
    """What the jobs of one seed batch share: every field of the job but its seed (the
    task, algorithm, variant, episode budget, overrides and cost limit alike)."""
    return tuple(
        getattr(job, field.name) for field in dataclasses.fields(job) if field.name != "seed"
    )


def plan_units(
    resolved: Sequence[ResolvedJob],
    *,
    max_members: int,
    workers: int,
    checkpoints: bool,
    known_cost: CostLookup | None = None,
    saved_batch: Callable[[ResolvedJob], str | None] | None = None,
    stage: Mapping[Job, int] | None = None,
) -> tuple[list[Unit], list[str]]:
    """The units to run, longest first, and notes for the user (jobs run one seed per batch, and why).

    ``saved_batch`` names the checkpointed seed batch a job belongs to (or None).
    ``stage`` (from :func:`board_stages`) runs the jobs of a lower stage first; a
    seed batch holds the jobs of one stage only, except an interrupted one, kept whole."""
    last = max(stage.values(), default=0) + 1 if stage else 0  # jobs of no board: last

    def stage_of(job: Job) -> int:
        return stage.get(job, last) if stage else 0

    notes: list[str] = []
    groups: dict[tuple, list[ResolvedJob]] = {}
    singles: list[ResolvedJob] = []
    refused_tasks: set[str] = set()
    for item in resolved:
        job = item.job
        batchable = max_members > 1 and seed_batched_class(job.algorithm) is not None
        if batchable and checkpoints and not env_snapshots_supported(job.task):
            batchable = False
            refused_tasks.add(job.task)
        if batchable:
            groups.setdefault(batch_key(job), []).append(item)
        else:
            singles.append(item)
    for task in sorted(refused_tasks):
        notes.append(
            f"{task}: one seed per batch (the same numbers, more time), since its env "
            "cannot be pickled for a batch's checkpoints (--checkpoint-every 0 batches it, "
            "without checkpoints)"
        )

    batches: list[list[ResolvedJob]] = []
    resumed: list[list[ResolvedJob]] = []  # interrupted batches: kept whole, to resume
    for members in groups.values():
        by_batch: dict[str, list[ResolvedJob]] = {}
        for item in members:
            name = saved_batch(item) if saved_batch else None
            if name:
                by_batch.setdefault(name, []).append(item)
        resumed.extend(by_batch.values())
        taken = {id(item) for group in by_batch.values() for item in group}
        by_stage: dict[int, list[ResolvedJob]] = {}
        for item in members:
            if id(item) not in taken:
                by_stage.setdefault(stage_of(item.job), []).append(item)
        for staged in by_stage.values():
            chunks = math.ceil(len(staged) / max_members)
            size = math.ceil(len(staged) / chunks)
            batches.extend(staged[start : start + size] for start in range(0, len(staged), size))
    # Fewer units than workers: split the largest batches so no core idles.
    while len(batches) + len(resumed) + len(singles) < workers:
        largest = max(batches, key=len, default=None)
        if largest is None or len(largest) < 2:
            break
        batches.remove(largest)
        half = math.ceil(len(largest) / 2)
        batches.extend([largest[:half], largest[half:]])

    batches = resumed + batches
    units: list[tuple[int, float, int, Unit]] = []
    for order, members in enumerate(batches):
        unit: Unit = (
            SeedBatch(tuple(item.job for item in members)) if len(members) > 1 else members[0].job
        )
        first = min(stage_of(item.job) for item in members)
        units.append((first, _cost(members[0], len(members), known_cost), order, unit))
    for order, item in enumerate(singles, start=len(batches)):
        units.append((stage_of(item.job), _cost(item, 1, known_cost), order, item.job))
    units.sort(key=lambda entry: (entry[0], -entry[1], entry[2]))
    return [unit for *_, unit in units], notes


def board_stages(
    boards: Sequence[tuple[str, Sequence[Job]]],
    pending: Sequence[ResolvedJob],
    known_cost: CostLookup | None = None,
) -> tuple[dict[Job, int], list[tuple[str, float | None]]]:
    """Stages that finish the boards one at a time: each board's pending jobs (those
    of ``pending``) in one stage, the board with the least work left first (shortest
    first finishes the most boards soonest). A job two boards share runs in the first
    board's stage, and the other board's work left counts it no more. Returns each
    pending job's stage and the boards with work left, in order, each with its
    estimated worker seconds left (None where the store knows some job's algorithm
    nowhere: the order then goes by the registry's cost hints, :func:`_cost`)."""
    if not boards:
        return {}, []
    cost = {item.job: _cost(item, 1, known_cost) for item in pending}
    known = {item.job: known_cost is not None and known_cost(item) is not None
             for item in pending}
    left = {name: list(dict.fromkeys(job for job in jobs if job in cost)) for name, jobs in boards}
    stage: dict[Job, int] = {}
    order: list[tuple[str, float | None]] = []
    while True:
        unstaged = {name: [job for job in jobs if job not in stage] for name, jobs in left.items()}
        work = {name: sum(cost[job] for job in jobs) for name, jobs in unstaged.items() if jobs}
        if not work:
            return stage, order
        name = min(work, key=lambda board: (work[board], list(left).index(board)))
        for job in unstaged[name]:
            stage[job] = len(order)
        del left[name]
        order.append((name, work[name] if all(known[job] for job in unstaged[name]) else None))


def describe_board_order(order: Sequence[tuple[str, float | None]]) -> str:
    """One line: the boards in the order they finish, with their worker time left."""
    from suite.progress import format_duration

    return "boards in the order they finish (worker time left): " + ", ".join(
        name if seconds is None else f"{name} {format_duration(seconds)}"
        for name, seconds in order
    )


def _cost(item: ResolvedJob, members: int, known_cost: CostLookup | None) -> float:
    """Relative cost of a unit: its members' worker seconds where the store knows the
    algorithm, else the registry's hint (relative to SAC) times a millisecond per
    episode, so units the store can estimate go first, and among the others the heavy
    algorithms."""
    per_episode = known_cost(item) if known_cost else None
    if per_episode is not None:
        return per_episode * item.task.episodes * members
    per_episode = 1e-3 * ALGORITHMS.get(item.job.algorithm).relative_cost
    return per_episode * item.task.episodes * math.sqrt(members)


def describe(units: Sequence[Unit]) -> str:
    """One line: how many batches of how many seeds, and single jobs."""
    batches = [unit for unit in units if isinstance(unit, SeedBatch)]
    singles = len(units) - len(batches)
    seeds = sum(len(unit_jobs(unit)) for unit in batches)
    return (
        f"{len(units)} unit(s): {len(batches)} seed batch(es) of {seeds} job(s), "
        f"{singles} single job(s)"
    )


def jobs_of(units: Sequence[Unit]) -> list[Job]:
    return [job for unit in units for job in unit_jobs(unit)]
