"""The ``batch`` section: K seeds trained as one batched ensemble against one seed.

For every algorithm with a seed-batched class, each repeat trains one seed
alone (:func:`suite.runner.execute`, a batch of one) and then K seeds (the first of them
that one) as one seed batch (:func:`suite.batched.train_seed_batched`), the
same jobs each time, and takes the ratio of the batch's time to the single
seed's: wall time, and this process's CPU time (both one thread; the CPU
ratio is the steadier one on a shared machine). The row's figure is the
median of the paired ratios; a ratio below K is time saved, 1 would be K seeds
for the price of one.

The jobs are short runs of ``nav2d`` (``Budget.batch_episodes`` episodes,
learning from ``Budget.batch_warmup_steps`` env steps on, no held-out
evaluation), so the repeats measure the learning phase, which is what full
runs spend their time in. At full budget members reach the goal and finish
at different steps; the batch then runs until its slowest member, so full
runs can take a little more than this ratio says.
"""

from __future__ import annotations

import dataclasses
import statistics
import time

from suite.batched import train_seed_batched
from suite.bench.core import BENCH_TASK, Budget, Row
from suite.registry import ALGORITHMS, TASKS, register_task
from suite.runner import Job, execute

BATCH_TASK = "nav2d-bench-batch"  # nav2d without the held-out evaluation


def batch_ids() -> list[str]:
    """The algorithms with a seed-batched class, in registry order."""
    return [
        entry_id
        for entry_id in ALGORITHMS.ids()
        if ALGORITHMS.get(entry_id).batched
    ]


def _bench_task() -> str:
    if BATCH_TASK not in TASKS.ids():
        register_task(
            dataclasses.replace(
                TASKS.get(BENCH_TASK), id=BATCH_TASK, eval_episodes=0,
                description="suite bench only",
            )
        )
    return BATCH_TASK


def _timed(run) -> tuple[float, float]:
    wall, cpu = time.perf_counter(), time.process_time()
    run()
    return time.perf_counter() - wall, time.process_time() - cpu


def measure_seed_batch(algorithm_id: str, budget: Budget) -> list[Row]:
    task = _bench_task()
    members = budget.batch_members
    overrides = (("warmup_steps", budget.batch_warmup_steps),)
    jobs = [
        Job(task, algorithm_id, 100 + k, episodes=budget.batch_episodes, overrides=overrides)
        for k in range(members)
    ]
    singles, batches = [], []
    for _ in range(budget.train_repeats):
        singles.append(_timed(lambda: execute(jobs[0])))
        batches.append(_timed(lambda: train_seed_batched(jobs)))
    wall = tuple(batch[0] / single[0] for single, batch in zip(singles, batches))
    cpu = tuple(batch[1] / single[1] for single, batch in zip(singles, batches))
    note = (
        f"{budget.batch_episodes} episodes per seed on nav2d, learning from step "
        f"{budget.batch_warmup_steps}; paired repeats; one seed "
        f"{statistics.median([s[0] for s in singles]):.1f} s wall, the batch "
        f"{statistics.median([b[0] for b in batches]):.1f} s"
    )
    variant = f"K={members} vs 1 seed"
    return [
        Row("batch", algorithm_id, variant, "wall_time_ratio", "x one seed", wall, note,
            relative=False),
        Row("batch", algorithm_id, variant, "cpu_time_ratio", "x one seed", cpu, note,
            relative=False),
    ]
