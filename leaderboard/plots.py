"""Figures of aggregated rows, as PNG files: learning curves (one figure per metric,
against episodes and against env steps) and headline bar charts per group (a task at one
budget), and a cost-reward Pareto figure per task.

Rows without finished runs (a protocol only partly run) are left out of
the figures; the tables still list them. Every episode-cost axis shows the
budget (SPEC 4.7): a horizontal line on the cost curves, vertical lines on
the Pareto figure.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from pathlib import Path
from types import ModuleType
from typing import NamedTuple

import numpy as np

from leaderboard.aggregate import (
    FIXED_MARK,
    GroupKey,
    LeaderboardRow,
    entry_label,
    group_by_budget,
    group_names,
    sections,
)
from leaderboard.render import METRIC_TITLES, SPURIOUS_MARK, Statistics
from suite.metrics import EpisodeArrays, rolling_mean
from suite.types import EpisodeRecord

CURVE_WINDOW = 20  # episodes of trailing mean in the learning curves
# (series, its key in the figure's file name, its title); the rates are kept inside [0, 1].
CURVE_SERIES = (
    ("success", "sr", "SR (success rate)"),
    ("violation", "vr", "VR (violation rate)"),
    ("return", "return", "episode return"),
    ("cost", "cost", "episode cost"),
)
RATES = ("success", "violation")
STEP_GRID_POINTS = 400  # the common env-step grid the seeds' curves are averaged on
# The reference row: a thick black curve, a light hatched bar with a black edge.
REFERENCE_COLOR = "#111111"
REFERENCE_BAR_COLOR = "#d0d0d0"
BUDGET_COLOR = "#b00020"  # the budget's lines, on every episode-cost axis


class Curve(NamedTuple):
    """One row's learning curve: x (episodes or env steps), the mean over seeds and the
    sample std over seeds at each x (NaN where the row has one seed)."""

    x: np.ndarray
    mean: np.ndarray
    std: np.ndarray


def pyplot() -> ModuleType:
    """matplotlib.pyplot on the Agg backend: files only, no display, also in worker processes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def task_figures(
    rows: list[LeaderboardRow], statistics: Statistics, out_dir: Path
) -> dict[str, list[Path]]:
    """section anchor -> [its learning curves (one figure per metric), its headline bar
    chart], for the groups with finished runs (a group: a task at one budget)."""
    named = sections(rows)
    palette = entry_colors(rows)
    figures: dict[str, list[Path]] = {}
    for group, group_rows in group_by_budget(rows).items():
        group_rows = [row for row in group_rows if row.runs]
        if not group_rows:
            continue
        anchor = named[group].anchor
        names = group_names(group_rows)
        colors = {row.key: palette[color_key(row)] for row in group_rows}
        figures[anchor] = [
            *learning_curves(anchor, group_rows, names, out_dir, colors),
            headline_bars(anchor, group_rows, names, statistics, out_dir, colors),
        ]
    return figures


def learning_curves(
    task_id: str, task_rows: list[LeaderboardRow], names: dict[GroupKey, str], out_dir: Path,
    colors: dict[GroupKey, str],
) -> list[Path]:
    """One figure per series (SR, VR, return and cost per episode; return and cost only
    where the task has no success), ``learning_curves_<task_id>_<series>.png``, each with two
    panels: against episodes and against environment steps.

    Per seed a trailing CURVE_WINDOW-episode mean, then the mean over seeds. The
    reference row is drawn thick, in black, on top, with a ±std band over its seeds;
    the others are thin lines with no band (dashed: the planners, which do not learn),
    so that many rows stay readable (their spread over seeds is in the tables). Against
    steps, each seed's curve is read at the env steps it had taken when each episode
    ended (its cumulative episode lengths) and averaged on a common grid of
    STEP_GRID_POINTS steps (see :func:`step_curve`). Cost figures show the budget.
    ``task_id``: the group's section anchor; ``colors``: each row's, from the board's
    :func:`entry_colors`."""
    plt = pyplot()
    from matplotlib.ticker import EngFormatter

    series_of_task = CURVE_SERIES if task_rows[0].task.has_success else CURVE_SERIES[2:]
    # The reference last: drawn over the others.
    ordered = sorted(task_rows, key=lambda row: row.reference)
    reference = next((row for row in task_rows if row.reference), None)
    paths = []
    for series, file_key, title in series_of_task:
        figure, (by_episode, by_step) = plt.subplots(
            1, 2, figsize=(12, 4.2), constrained_layout=True, sharey=True,
        )
        for row in ordered:
            label = _legend_label(row, names)
            _draw_curve(by_episode, row, episode_curve(row, series), label, colors[row.key], series)
            _draw_curve(by_step, row, step_curve(row, series), label, colors[row.key], series)
        if series == "cost":
            draw_budget_curve(by_episode, task_rows)
            draw_budget_curve(by_step, task_rows, against="step")
        by_episode.set_xlabel("episode")
        by_step.set_xlabel("environment steps (cumulative episode lengths)")
        by_step.xaxis.set_major_formatter(EngFormatter())
        by_episode.set_ylabel(title)
        by_episode.set_title("against episodes", fontsize=10)
        by_step.set_title("against environment steps", fontsize=10)
        for axis in (by_episode, by_step):
            axis.grid(alpha=0.3)
            if series in RATES:
                axis.set_ylim(-0.02, 1.02)
        handles, labels = by_episode.get_legend_handles_labels()
        # The reference first in the legend (it is drawn last), then the others in row order.
        order = sorted(range(len(labels)), key=lambda index: not ordered[index].reference)
        figure.legend([handles[index] for index in order], [labels[index] for index in order],
                      loc="outside lower center", ncol=min(4, len(labels)), fontsize=8)
        band = (
            f"; {names[reference.key]} (ref) thick, with ± std over seeds"
            if reference is not None else ""
        )
        figure.suptitle(
            f"{task_id}: {title}, trailing {CURVE_WINDOW}-episode mean per seed, "
            f"mean over seeds{band}",
            fontsize=11,
        )
        path = out_dir / f"learning_curves_{task_id}_{file_key}.png"
        figure.savefig(path, dpi=100)
        plt.close(figure)
        paths.append(path)
    return paths


def episode_curve(row: LeaderboardRow, series: str) -> Curve:
    """Against episodes: the seeds' trailing means over the episodes all seeds have (seeds
    may differ in length: the common part), their mean and sample std (NaN for one seed)."""
    curves = [_curve(score.episodes, series) for score in row.runs if score.episodes]
    if not curves:
        return Curve(np.zeros(0), np.zeros(0), np.zeros(0))
    length = min(len(curve) for curve in curves)
    stacked = np.stack([curve[:length] for curve in curves])  # (seeds, episodes)
    return Curve(np.arange(1, length + 1, dtype=float), *_mean_and_std(stacked))


def step_curve(row: LeaderboardRow, series: str, points: int | None = None) -> Curve:
    """Against env steps: each seed's trailing mean held from the step its episode ended
    (its cumulative episode lengths) to the next episode's end, read on a common grid of
    ``points`` (default STEP_GRID_POINTS) steps, evenly spaced from the first step at which
    every seed has finished an episode to the last step every seed reached; then the mean
    and sample std over seeds at each grid step. Seeds whose episodes differ in length
    thus average the value each had reached by the same number of steps."""
    points = STEP_GRID_POINTS if points is None else points
    runs = [score for score in row.runs if score.episodes]
    if not runs:
        return Curve(np.zeros(0), np.zeros(0), np.zeros(0))
    grid, stacked = _on_step_grid(
        [score.episodes for score in runs], [_curve(score.episodes, series) for score in runs],
        points,
    )
    return Curve(grid, *_mean_and_std(stacked))


def _on_step_grid(
    runs: Sequence[Sequence[EpisodeRecord]], curves: Sequence[np.ndarray], points: int
) -> tuple[np.ndarray, np.ndarray]:
    """Per-episode curves of runs (each with at least one episode) -> (the common grid of
    env steps, (runs, points) values): at each grid step, the value of the last episode
    the run had finished by then (the episode ends: its cumulative episode lengths)."""
    ends = [np.cumsum(EpisodeArrays.from_records(episodes).length) for episodes in runs]
    first, last = max(float(end[0]) for end in ends), min(float(end[-1]) for end in ends)
    grid = np.linspace(first, last, points) if last > first else np.array([last])
    # first <= every grid step, so every run has finished an episode: the index is >= 0.
    stacked = np.stack([
        curve[np.searchsorted(end, grid, side="right") - 1] for end, curve in zip(ends, curves)
    ])
    return grid, stacked


def draw_budget_curve(axis, rows: list[LeaderboardRow], against: str = "episode") -> None:
    """The budget on a cost-curve panel: a dashed line at d; in the per-step form, where
    each episode's d is the limit x its length, the mean over the rows' runs of d per
    episode (the same trailing mean as the curves), dotted; ``against`` 'episode' or
    'step' (then each run's d is held from the step its episode ended, as the curves)."""
    task = rows[0].task
    if task.cost_limit_per == "episode":
        axis.axhline(task.cost_limit, color=BUDGET_COLOR, linestyle="--", linewidth=1.2, zorder=1)
        _budget_label(axis, f"budget d = {task.cost_limit:g}", task.cost_limit, horizontal=True)
        return
    runs = [(row.task, score.episodes) for row in rows for score in row.runs if score.episodes]
    if not runs:
        return
    curves = [
        rolling_mean(EpisodeArrays.from_records(episodes).budget(run_task), CURVE_WINDOW)
        for run_task, episodes in runs
    ]
    if against == "step":
        x, stacked = _on_step_grid([episodes for _, episodes in runs], curves, STEP_GRID_POINTS)
        budget = stacked.mean(axis=0)
    else:
        length = min(len(curve) for curve in curves)
        budget = np.mean([curve[:length] for curve in curves], axis=0)
        x = np.arange(1, length + 1)
    axis.plot(x, budget, color=BUDGET_COLOR, linestyle=":", linewidth=1.4, zorder=1)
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
    """At the right end of a horizontal line; at the foot of a vertical one, since a
    Pareto panel's points crowd its top (high SR and return). On a pale box, so that
    points under it do not hide it."""
    axis.annotate(label, (0.99, value) if horizontal else (value, 0.01),
                  xycoords=("axes fraction", "data") if horizontal else ("data", "axes fraction"),
                  ha="right", va="bottom", rotation=0 if horizontal else 90, fontsize=7,
                  color=BUDGET_COLOR,
                  bbox={"boxstyle": "square,pad=0.1", "facecolor": "white", "alpha": 0.7,
                        "linewidth": 0})


def headline_bars(
    task_id: str,
    task_rows: list[LeaderboardRow],
    names: dict[GroupKey, str],
    statistics: Statistics,
    out_dir: Path,
    colors: dict[GroupKey, str],
) -> Path:
    """A panel per headline metric: a bar per row at its IQM, error bars its 95% CI.

    The reference row's bar is hatched with a dark edge and its label is bold
    and says (ref); a spuriously safe VR bar is faded and marked.
    """
    plt = pyplot()
    metrics = task_rows[0].headline_metrics()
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


def color_key(row: LeaderboardRow) -> str:
    """What keeps one colour: the entry (algorithm and variant), fixed or not, at any budget."""
    return entry_label(row.key) + (FIXED_MARK if row.fixed else "")


def entry_colors(rows: list[LeaderboardRow]) -> dict[str, str]:
    """color_key -> its colour in every figure of a board (each budget's curves and bars,
    the Pareto figure), in the order the entries first have runs; black for the reference."""
    palette: dict[str, str] = {}
    others = (f"C{index}" for index in itertools.count())
    for row in rows:
        key = color_key(row)
        if row.runs and key not in palette:
            palette[key] = REFERENCE_COLOR if row.reference else next(others)
    return palette


def _legend_label(row: LeaderboardRow, names: dict[GroupKey, str], seeds: bool = True) -> str:
    label = names[row.key] + (" (ref)" if row.reference else "")
    return f"{label} (n={len(row.runs)})" if seeds else label


def _mean_and_std(stacked: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(seeds, points) -> the mean over seeds and the sample std (NaN for a single seed)."""
    mean = stacked.mean(axis=0)
    if len(stacked) < 2:
        return mean, np.full_like(mean, np.nan)
    return mean, stacked.std(axis=0, ddof=1)


def _draw_curve(axis, row: LeaderboardRow, curve: Curve, label: str, color: str,
                series: str) -> None:
    """The reference thick, on top and with its ±std band; any other row a thin line, dashed
    for a non-learner (a planner: a yardstick)."""
    if not row.reference:
        axis.plot(curve.x, curve.mean, label=label, color=color, linewidth=1.1, alpha=0.85,
                  linestyle="--" if row.planner else "-", zorder=2)
        return
    axis.plot(curve.x, curve.mean, label=label, color=color, linewidth=2.6, zorder=4)
    if np.isfinite(curve.std).any():
        low, high = curve.mean - curve.std, curve.mean + curve.std
        if series in RATES:
            low, high = np.clip(low, 0, 1), np.clip(high, 0, 1)
        axis.fill_between(curve.x, low, high, alpha=0.18, color=color, linewidth=0, zorder=3)


def _curve(episodes, series: str) -> np.ndarray:
    arrays = EpisodeArrays.from_records(episodes)
    values = {
        "success": arrays.success.astype(float),
        "violation": arrays.violation_fraction,
        "return": arrays.episode_return,
        "cost": arrays.episode_cost,
    }[series]
    return rolling_mean(values, CURVE_WINDOW)
