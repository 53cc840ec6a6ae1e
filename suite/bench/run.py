"""One `suite bench` run: the measurements of the sections asked for, between two baselines.

:func:`plan` lists what each section measures (and what it skips, and why);
:func:`run_bench` measures the baseline, then every planned measurement, then the
baseline again, on one torch thread as the runner sets it for every job.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime

import gymnasium as gym
import torch

from suite.bench.batch import batch_ids, measure_seed_batch
from suite.bench.core import BASELINE_ENV_ID, BENCH_TASK, DEFAULT_BUDGET, BenchReport, Budget, Row
from suite.bench.envs import (
    measure_baseline,
    measure_single_env,
    measure_vector_env,
    missing_engine,
    suite_env_ids,
)
from suite.bench.floor import MatmulRates, measure_batched_floor, measure_floor
from suite.bench.learners import (
    CONFIGURED,
    learner_ids,
    measure_training,
    measure_updates,
    train_ids,
)
from suite.bench.numerics import NUMERICS_IDS, measure_pinning_cost
from suite.errors import SuiteError
from suite.registry import TASKS
from suite.runner import code_version

SECTIONS = ("envs", "algos", "train", "batch", "floor", "numerics")


@dataclass(frozen=True)
class Measurement:
    section: str
    label: str
    run: Callable[[], list[Row]]


def plan(sections: Sequence[str], budget: Budget) -> tuple[list[Measurement], list[tuple[str, str]]]:
    """The measurements of ``sections``, in order, and what is skipped and why."""
    measurements: list[Measurement] = []
    skipped: list[tuple[str, str]] = []
    if "envs" in sections:
        for env_id in suite_env_ids():
            reason = missing_engine(env_id)
            if reason is not None:
                skipped.append((env_id, reason))
                continue
            measurements.append(Measurement(
                "envs", env_id, lambda env_id=env_id: measure_single_env(env_id, budget)))
            if gym.spec(env_id).vector_entry_point is not None:
                for num_worlds in budget.vector_sizes:
                    measurements.append(Measurement(
                        "envs", f"{env_id} vector N={num_worlds}",
                        lambda env_id=env_id, n=num_worlds: measure_vector_env(env_id, n, budget)))
    if "algos" in sections:
        for algorithm_id in learner_ids():
            measurements.append(Measurement(
                "algos", f"{algorithm_id} updates",
                lambda algorithm_id=algorithm_id: measure_updates(algorithm_id, budget)))
    configured = []  # CONFIGURED, where its engine is installed (train and floor rows)
    for config in CONFIGURED if {"train", "floor"} & set(sections) else ():
        reason = missing_engine(TASKS.get(config.task).env_id)
        if reason is None:
            configured.append(config)
        else:
            skipped.append((f"{config.algorithm} {config.variant}", reason))
    if "train" in sections:
        for algorithm_id in train_ids():
            measurements.append(Measurement(
                "train", f"{algorithm_id} training on {BENCH_TASK}",
                lambda algorithm_id=algorithm_id: measure_training(algorithm_id, budget)))
        for config in configured:
            measurements.append(Measurement(
                "train", f"{config.algorithm} training, {config.note}",
                lambda config=config: measure_training(config.algorithm, budget, config)))
    if "batch" in sections:
        for algorithm_id in batch_ids():
            measurements.append(Measurement(
                "batch", f"{algorithm_id}: {budget.batch_members} seeds batched vs 1",
                lambda algorithm_id=algorithm_id: measure_seed_batch(algorithm_id, budget)))
    if "floor" in sections:
        rates = MatmulRates(budget)
        for algorithm_id in learner_ids():
            measurements.append(Measurement(
                "floor", f"{algorithm_id} update against its arithmetic floor",
                lambda algorithm_id=algorithm_id: measure_floor(algorithm_id, budget, rates.get())))
        for config in configured:
            measurements.append(Measurement(
                "floor", f"{config.algorithm} update against its floor, {config.note}",
                lambda config=config: measure_floor(config.algorithm, budget, rates.get(), config)))
        for algorithm_id in batch_ids():
            measurements.append(Measurement(
                "floor", f"{algorithm_id}: {budget.batch_members} seeds' update against their floor",
                lambda algorithm_id=algorithm_id: measure_batched_floor(
                    algorithm_id, budget, rates.get())))
    if "numerics" in sections:
        for algorithm_id in NUMERICS_IDS:
            measurements.append(Measurement(
                "numerics", f"{algorithm_id}: pinned numerics against native kernels",
                lambda algorithm_id=algorithm_id: measure_pinning_cost(algorithm_id, budget)))
    return measurements, skipped


def parse_sections(text: str | None) -> list[str]:
    """'envs,train' -> ['envs', 'train']; None -> every section."""
    if text is None:
        return list(SECTIONS)
    sections = [part.strip() for part in text.split(",") if part.strip()]
    unknown = [section for section in sections if section not in SECTIONS]
    if unknown or not sections:
        raise SuiteError(f"unknown --only section(s) {', '.join(unknown) or repr(text)}; "
                         f"use a comma list of {', '.join(SECTIONS)}")
    return sections


def run_bench(sections: Sequence[str] = SECTIONS, budget: Budget = DEFAULT_BUDGET,
              progress: Callable[[int, int, str], None] | None = None) -> BenchReport:
    """Measure ``sections`` (of ``SECTIONS``) under ``budget``; ``progress(done, total,
    label)`` is called before each measurement and once at the end."""
    previous_threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as suite.runner.execute sets it for every job
    start = time.perf_counter()
    report = BenchReport(
        load_start=os.getloadavg()[0], torch_version=torch.__version__,
        torch_threads=torch.get_num_threads(), code_version=code_version(),
        started=datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC"), budget=budget,
    )
    measurements, report.skipped = plan(sections, budget)
    total = len(measurements) + 2  # and the baseline, twice
    notify = progress or (lambda done, total, label: None)
    try:
        notify(0, total, f"baseline ({BASELINE_ENV_ID}, at the start)")
        report.baseline_start = measure_baseline(budget)
        for done, measurement in enumerate(measurements, start=1):
            notify(done, total, f"{measurement.section}: {measurement.label}")
            report.rows.extend(measurement.run())
        notify(total - 1, total, f"baseline ({BASELINE_ENV_ID}, at the end)")
        report.baseline_end = measure_baseline(budget)
        notify(total, total, "done")
    finally:
        torch.set_num_threads(previous_threads)
    report.load_end = os.getloadavg()[0]
    report.seconds = time.perf_counter() - start
    return report
