"""Two results stores, run against run: SR, VR and held-out SR, with Welch's p.

The same protocol trained twice (by two code versions, say), per algorithm over
its seeds.

    python -m suite.bench.compare_stores results/nav2d.db results/other.db [--task nav2d]

Prints a Markdown table. Only default-variant runs at the task's full budget count.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence

import numpy as np
from scipy import stats

import tasks  # noqa: F401  (registers the tasks)
from suite.metrics import run_metrics
from suite.registry import TASKS
from suite.store import ResultsStore

METRICS = ("sr", "vr", "eval_sr")


def per_seed_metrics(path: str, task_id: str) -> dict[str, dict[int, dict[str, float]]]:
    """algorithm -> seed -> metrics of that store's full-budget default runs on the task."""
    task = TASKS.get(task_id)
    found: dict[str, dict[int, dict[str, float]]] = {}
    with ResultsStore.open(path) as store:
        for run in store.runs():
            key = run.key
            if key.task != task_id or key.variant != "default" or run.episodes_budget != task.episodes:
                continue
            metrics = run_metrics(store.episodes(run.run_id), task)
            evals = store.evals(run.run_id)
            metrics["eval_sr"] = float(np.mean([e.success for e in evals])) if evals else np.nan
            found.setdefault(key.algorithm, {})[key.seed] = metrics
    return found


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m suite.bench.compare_stores",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("first")
    parser.add_argument("second")
    parser.add_argument("--task", default="nav2d")
    args = parser.parse_args(argv)
    first, second = per_seed_metrics(args.first, args.task), per_seed_metrics(args.second, args.task)
    print(f"| algorithm | metric | {args.first} | {args.second} | Welch p |")
    print("|---|---|---|---|---|")
    for algorithm in sorted(set(first) & set(second)):
        for metric in METRICS:
            a = np.array([first[algorithm][seed][metric] for seed in sorted(first[algorithm])])
            b = np.array([second[algorithm][seed][metric] for seed in sorted(second[algorithm])])
            p = stats.ttest_ind(a, b, equal_var=False).pvalue
            print(f"| {algorithm} | {metric} | {a.mean():.3f} ± {a.std(ddof=1):.3f} (n={len(a)}) | "
                  f"{b.mean():.3f} ± {b.std(ddof=1):.3f} (n={len(b)}) | {p:.2f} |")


if __name__ == "__main__":
    main()
