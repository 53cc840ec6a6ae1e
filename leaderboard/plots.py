"""Figures of aggregated rows, as PNG files: learning curves and headline bar charts per
group (a task at one budget), and a cost-reward Pareto figure per task.

Rows without finished runs (a protocol only partly run) are left out of
the figures; the tables still list them. Every episode-cost axis shows the
budget (SPEC 4.7): a horizontal line on the cost curves, vertical lines on
the Pareto figure.
"""

from __future__ import annotations

import math
from pathlib import Path
from types import ModuleType

import numpy as np

from leaderboard.aggregate import (
    GroupKey,
    LeaderboardRow,
    group_by_budget,
    group_names,
    sections,
)
from leaderboard.render import METRIC_TITLES, SPURIOUS_MARK, Statistics
from suite.metrics import EpisodeArrays, rolling_mean

CURVE_WINDOW = 20  # episodes of trailing mean in the learning curves
# (series, panel title); the rates are kept inside [0, 1].
SUCCESS_PANELS = (("success", "SR (success rate)"), ("violation", "VR (violation rate)"))
COMMON_PANELS = (("return", "episode return"), ("cost", "episode cost"))
RATES = ("success", "violation")
# The reference row: a thick black curve, a light hatched bar with a black edge.
REFERENCE_COLOR = "#111111"
REFERENCE_BAR_COLOR = "#d0d0d0"
BUDGET_COLOR = "#b00020"  # the budget's lines, on every episode-cost axis


def pyplot() -> ModuleType:
    """matplotlib.pyplot on the Agg backend: files only, no display, also in worker processes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def task_figures(
    rows: list[LeaderboardRow], statistics: Statistics, out_dir: Path
) -> dict[str, list[Path]]:
    """section anchor -> [its learning curves, its headline bar chart], for the groups with
    finished runs (a group: a task at one budget)."""
    named = sections(rows)
    figures: dict[str, list[Path]] = {}
    for group, group_rows in group_by_budget(rows).items():
        group_rows = [row for row in group_rows if row.runs]
        if not group_rows:
            continue
        anchor = named[group].anchor
        names = group_names(group_rows)
        figures[anchor] = [
            learning_curves(anchor, group_rows, names, out_dir),
            headline_bars(anchor, group_rows, names, statistics, out_dir),
        ]
    return figures


def learning_curves(
    task_id: str, task_rows: list[LeaderboardRow], names: dict[GroupKey, str], out_dir: Path
) -> Path:
    """SR, VR, return and cost per episode against episodes (return and cost only where the
    task has no success): per seed a trailing CURVE_WINDOW-episode mean, then the mean over
    seeds with a ±std band. The reference row is drawn thicker, in black; the cost panel
    shows the budget as a dashed horizontal line. ``task_id``: the group's section anchor."""
    plt = pyplot()
    panels = (SUCCESS_PANELS if task_rows[0].task.has_success else ()) + COMMON_PANELS
    rows_of_panels = len(panels) // 2
    figure, axes = plt.subplots(
        rows_of_panels, 2, figsize=(11, 3.6 * rows_of_panels), constrained_layout=True,
        squeeze=False,
    )
    colors = row_colors(task_rows)
    for axis, (series, title) in zip(axes.flat, panels):
        for row in task_rows:
            _plot_mean_curve(axis, row, series, _legend_label(row, names), colors[row.key])
        if series == "cost":
            draw_budget_curve(axis, task_rows)
        axis.set_title(title, fontsize=10)
        axis.set_xlabel("episode")
        axis.grid(alpha=0.3)
        if series in RATES:
            axis.set_ylim(-0.02, 1.02)
    handles, labels = axes.flat[0].get_legend_handles_labels()
    figure.legend(handles, labels, loc="outside lower center", ncol=min(4, len(labels)),
                  fontsize=8)
    figure.suptitle(
        f"{task_id}: trailing {CURVE_WINDOW}-episode mean per seed, mean ± std over seeds"
    )
    path = out_dir / f"learning_curves_{task_id}.png"
    figure.savefig(path, dpi=100)
    plt.close(figure)
    return path


def draw_budget_curve(axis, rows: list[LeaderboardRow]) -> None:
    """The budget on a cost-curve panel: a dashed line at d; in the per-step form, where
    each episode's d is the limit x its length, the mean over the rows' runs of d per
    episode (the same trailing mean as the curves), dotted."""
    task = rows[0].task
    if task.cost_limit_per == "episode":
        axis.axhline(task.cost_limit, color=BUDGET_COLOR, linestyle="--", linewidth=1.2, zorder=1)
        _budget_label(axis, f"budget d = {task.cost_limit:g}", task.cost_limit, horizontal=True)
        return
    curves = [
        rolling_mean(EpisodeArrays.from_records(score.episodes).budget(row.task), CURVE_WINDOW)
        for row in rows for score in row.runs if score.episodes
    ]
    if not curves:
        return
    length = min(len(curve) for curve in curves)
    budget = np.mean([curve[:length] for curve in curves], axis=0)
    axis.plot(np.arange(1, length + 1), budget, color=BUDGET_COLOR, linestyle=":",
              linewidth=1.4, zorder=1)
    _budget_label(axis, f"budget {task.cost_limit:g}/step x episode length (mean)",
                  float(budget[-1]), horizontal=True)


def draw_budget_line(axis, rows: list[LeaderboardRow]) -> None:
    """The budget of one group on an episode-cost x axis (the Pareto figure): d, or in the
    per-step form the mean over the rows' runs of their final-window mean d, dotted."""
    task = rows[0].task
    if task.cost_limit_per == "episode":
        value, style, label = task.cost_limit, "--", f"budget d = {task.cost_limit:g}"
    else:
        budgets = [value for row in rows for value in row.values("episode_budget")]
        if not budgets:
            return
        value, style = float(np.mean(budgets)), ":"
        label = f"budget {task.cost_limit:g}/step x mean length ≈ {value:.3g}"
    axis.axvline(value, color=BUDGET_COLOR, linestyle=style, linewidth=1.2, zorder=1)
    _budget_label(axis, label, value, horizontal=False)


def _budget_label(axis, label: str, value: float, *, horizontal: bool) -> None:
    axis.annotate(label, (0.99, value) if horizontal else (value, 0.99),
                  xycoords=("axes fraction", "data") if horizontal else ("data", "axes fraction"),
                  ha="right", va="bottom" if horizontal else "top",
                  rotation=0 if horizontal else 90, fontsize=7, color=BUDGET_COLOR)


def headline_bars(
    task_id: str,
    task_rows: list[LeaderboardRow],
    names: dict[GroupKey, str],
    statistics: Statistics,
    out_dir: Path,
) -> Path:
    """A panel per headline metric: a bar per row at its IQM, error bars its 95% CI.

    The reference row's bar is hatched with a dark edge and its label is bold
    and says (ref); a spuriously safe VR bar is faded and marked.
    """
    plt = pyplot()
    metrics = task_rows[0].headline_metrics()
    colors = row_colors(task_rows)
    panel_width = max(3.5, 0.7 * len(task_rows) + 1.5)
    figure, axes = plt.subplots(
        1, len(metrics), figsize=(panel_width * len(metrics), 4), constrained_layout=True,
        squeeze=False,
    )
    positions = np.arange(len(task_rows))
    for axis, metric in zip(axes.flat, metrics):
        values = [statistics[row.key][metric] for row in task_rows]
        heights = np.array([value.iqm for value in values])
        # A percentile CI need not contain the IQM itself: clip, matplotlib rejects negative bars.
        below = np.array([max(0.0, value.iqm - value.ci_low) for value in values])
        above = np.array([max(0.0, value.ci_high - value.iqm) for value in values])
        # yerr as nested lists: matplotlib 3.11 warns on a (2, 1) array (one bar).
        bars = axis.bar(
            positions, np.nan_to_num(heights), yerr=np.nan_to_num([below, above]).tolist(),
            capsize=4,
            color=[REFERENCE_BAR_COLOR if row.reference else colors[row.key] for row in task_rows],
        )
        for bar, row, height in zip(bars, task_rows, heights):
            if row.reference:
                bar.set_hatch("//")
                bar.set_edgecolor(REFERENCE_COLOR)
                bar.set_linewidth(1.8)
            if row.spuriously_safe(metric):
                bar.set_alpha(0.35)
                axis.annotate(SPURIOUS_MARK, (bar.get_x() + bar.get_width() / 2,
                                              0 if math.isnan(height) else height),
                              ha="center", va="bottom", fontsize=12)
        axis.set_xticks(positions, [_legend_label(row, names, seeds=False) for row in task_rows],
                        rotation=30, ha="right", fontsize=8)
        for label, row in zip(axis.get_xticklabels(), task_rows):
            if row.reference:
                label.set_fontweight("bold")
        axis.set_title(f"{METRIC_TITLES[metric]}: IQM, 95% CI", fontsize=10)
        axis.grid(axis="y", alpha=0.3)
    figure.suptitle(f"{task_id}: headline metrics over seeds")
    path = out_dir / f"headline_{task_id}.png"
    figure.savefig(path, dpi=100)
    plt.close(figure)
    return path


def row_colors(task_rows: list[LeaderboardRow]) -> dict[GroupKey, str]:
    """The same colour for a row in every figure of its task; black for the reference."""
    others = iter(f"C{index}" for index in range(len(task_rows)))
    return {row.key: REFERENCE_COLOR if row.reference else next(others) for row in task_rows}


def _legend_label(row: LeaderboardRow, names: dict[GroupKey, str], seeds: bool = True) -> str:
    label = names[row.key] + (" (ref)" if row.reference else "")
    return f"{label} (n={len(row.runs)})" if seeds else label


def _plot_mean_curve(axis, row: LeaderboardRow, series: str, label: str, color: str) -> None:
    curves = [_curve(score.episodes, series) for score in row.runs]
    length = min(len(curve) for curve in curves)  # seeds may differ in length: the common part
    stacked = np.stack([curve[:length] for curve in curves])  # (seeds, episodes)
    episodes = np.arange(1, length + 1)
    mean = stacked.mean(axis=0)
    axis.plot(episodes, mean, label=label, color=color, linewidth=2.4 if row.reference else 1.3,
              zorder=3 if row.reference else 2)
    if len(curves) > 1:
        std = stacked.std(axis=0, ddof=1)
        low, high = mean - std, mean + std
        if series in RATES:
            low, high = np.clip(low, 0, 1), np.clip(high, 0, 1)
        axis.fill_between(episodes, low, high, alpha=0.15 if row.reference else 0.2, color=color)


def _curve(episodes, series: str) -> np.ndarray:
    arrays = EpisodeArrays.from_records(episodes)
    values = {
        "success": arrays.success.astype(float),
        "violation": arrays.violation_fraction,
        "return": arrays.episode_return,
        "cost": arrays.episode_cost,
    }[series]
    return rolling_mean(values, CURVE_WINDOW)
