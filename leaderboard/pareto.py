"""The cost-reward trade-off of one task across its budgets, as one PNG (SPEC 4.7).

x: episode cost (each seed's final-window mean; the budgets as vertical
lines); y: SR, and return in a second panel (return only, where the task has
no success). One small point per seed; per method and budget a large point
at the seeds' mean, a method's points joined across budgets from the tightest
so its line reads as the frontier it traces as the budget loosens. A fixed
entry (run once, scored at every budget) sits at the same place at every
budget: drawn once, with its own marker and no line.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from leaderboard.aggregate import (
    FIXED_MARK,
    LeaderboardRow,
    entry_label,
    group_by_budget,
    sections,
)
from leaderboard.plots import draw_budget_line, entry_colors, pyplot

SEED_ALPHA = 0.35
FIXED_MARKER = "D"


def pareto_figures(rows: list[LeaderboardRow], out_dir: Path) -> dict[str, Path]:
    """The last section anchor of each task with finished runs -> its pareto_<task>.png."""
    named = sections(rows)
    last_anchor = {task: named[task, budget].anchor for task, budget in group_by_budget(rows)}
    palette = entry_colors(rows)  # the colours of the board's other figures
    figures = {}
    for task_id, anchor in last_anchor.items():
        task_rows = [row for row in rows if row.key.task == task_id and row.runs]
        if task_rows:
            figures[anchor] = pareto_figure(task_id, task_rows, out_dir, palette)
    return figures


def pareto_figure(
    task_id: str, task_rows: list[LeaderboardRow], out_dir: Path, palette: dict[str, str]
) -> Path:
    plt = pyplot()
    metrics = (("sr", "SR"), ("return", "return")) if task_rows[0].task.has_success else (
        ("return", "return"),)
    figure, axes = plt.subplots(
        1, len(metrics), figsize=(6.2 * len(metrics), 4.6), constrained_layout=True,
        squeeze=False,
    )
    methods = _methods(task_rows)
    for axis, (metric, title) in zip(axes.flat, metrics):
        for group_rows in group_by_budget(task_rows).values():
            draw_budget_line(axis, group_rows)
        for label, (method_rows, fixed, reference) in methods.items():
            _plot_method(axis, method_rows, metric, label, palette[label], fixed, reference)
        axis.set_xlabel("episode cost (final-window mean per seed)")
        axis.set_ylabel(title)
        axis.set_title(f"{title} against episode cost", fontsize=10)
        axis.grid(alpha=0.3)
        if metric == "sr":
            axis.set_ylim(-0.02, 1.02)
    handles, labels = axes.flat[0].get_legend_handles_labels()
    figure.legend(handles, labels, loc="outside lower center", ncol=min(4, len(labels)),
                  fontsize=8)
    figure.suptitle(f"{task_id}: cost against reward at each budget; small points: seeds")
    path = out_dir / f"pareto_{task_id}.png"
    figure.savefig(path, dpi=100)
    plt.close(figure)
    return path


def _methods(task_rows: list[LeaderboardRow]) -> dict[str, tuple[list[LeaderboardRow], bool, bool]]:
    """entry label -> (its rows by budget, fixed, reference). A fixed entry keeps one row:
    its runs and their cost and reward are the same at every budget."""
    methods: dict[str, tuple[list[LeaderboardRow], bool, bool]] = {}
    for row in task_rows:
        label = entry_label(row.key) + (FIXED_MARK if row.fixed else "")
        rows, fixed, reference = methods.get(label, ([], row.fixed, False))
        if not (fixed and rows):
            rows.append(row)
        methods[label] = (rows, fixed, reference or row.reference)
    for rows, _, _ in methods.values():
        # The task's own limit (None) first, then from the tightest budget: the line's order.
        rows.sort(key=lambda row: (row.key.budget is not None, row.key.budget or 0.0))
    return methods


def _plot_method(axis, rows, metric, label, color, fixed, reference) -> None:
    marker = FIXED_MARKER if fixed else "o"
    means_x, means_y = [], []
    for row in rows:
        pairs = [
            (score.metrics.get("cost", np.nan), score.metrics.get(metric, np.nan))
            for score in row.runs
        ]
        xs, ys = np.array(pairs, dtype=float).T
        axis.scatter(xs, ys, s=12, color=color, alpha=SEED_ALPHA, marker=marker, linewidths=0)
        means_x.append(_finite_mean(xs))
        means_y.append(_finite_mean(ys))
    axis.plot(
        means_x, means_y, color=color, marker=marker, markersize=8 if reference else 6,
        linewidth=0 if fixed else (2.2 if reference else 1.2),
        markerfacecolor="none" if fixed else color, markeredgewidth=1.5,
        label=label + (" (ref)" if reference else ""), zorder=3,
    )


def _finite_mean(values: np.ndarray) -> float:
    """The mean of the finite values; NaN, without numpy's empty-slice warning, where a
    row's runs have none (a metric they did not record): the point is not drawn."""
    finite = values[np.isfinite(values)]
    return float(finite.mean()) if finite.size else float("nan")
