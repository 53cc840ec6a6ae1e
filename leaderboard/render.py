"""Rendering: Markdown and CSV tables, learning-curve plots. Pure functions of aggregated rows."""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path

import numpy as np

from leaderboard.aggregate import LeaderboardRow, Summary, display_names
from suite.metrics import EpisodeArrays, rolling_mean

METRIC_TITLES = {
    "sr": "SR",
    "vr": "VR",
    "conv_eps": "Conv. Eps.",
    "return": "Return",
    "cost": "Cost/ep",
    "cost_rate": "Cost rate",
    "collisions": "Collisions/ep",
    "eval_sr": "Eval SR",
    "eval_vr": "Eval VR",
    "eval_return": "Eval return",
    "eval_cost_rate": "Eval cost rate",
}
METRIC_DIGITS = {
    "sr": 2, "vr": 3, "conv_eps": 0, "return": 1, "cost": 1, "cost_rate": 3, "collisions": 2,
    "eval_sr": 2, "eval_vr": 3, "eval_return": 1, "eval_cost_rate": 3,
}
CURVE_WINDOW = 20  # episodes of trailing mean in the learning curves


def format_summary(metric: str, summary: Summary) -> str:
    digits = METRIC_DIGITS[metric]
    if metric == "conv_eps":
        if summary.count == 0:
            return f"never (0/{summary.total})"
        text = f"{summary.mean:.0f}" + ("" if math.isnan(summary.std) else f" ± {summary.std:.0f}")
        return text + f" ({summary.count}/{summary.total})"
    if math.isnan(summary.mean):
        return "n/a"
    text = f"{summary.mean:.{digits}f}"
    return text if math.isnan(summary.std) else f"{text} ± {summary.std:.{digits}f}"


def markdown_tables(rows: list[LeaderboardRow]) -> str:
    """One Markdown table per task: mean ± std over seeds of each metric."""
    names = display_names(rows)
    sections = []
    for task_id in dict.fromkeys(row.key.task for row in rows):
        task_rows = [row for row in rows if row.key.task == task_id]
        task = task_rows[0].task
        metrics = task_rows[0].metric_names()
        window = (
            f"episodes {task.metric_range[0]}-{task.metric_range[1]}"
            if task.metric_range
            else f"last {task.metric_window} episodes"
        )
        lines = [
            f"## {task_id}",
            "",
            f"{task.description}. Metrics over the {window} of training, "
            f"mean ± std over seeds; Conv. Eps.: first episode with a {task.convergence_window}-episode "
            f"success rate ≥ {task.convergence_threshold:.2f}, mean over the seeds that reached it "
            "(count in brackets)."
            if task.has_success
            else f"{task.description}. Metrics over the {window} of training, mean ± std over seeds.",
            "",
            *(
                [
                    (f"Eval columns: the final deterministic policy on {task.eval_episodes} "
                     "held-out layouts per seed."),
                    "",
                ]
                if "eval_return" in metrics
                else []
            ),
            "| Algorithm | Seeds | Episodes | " + " | ".join(METRIC_TITLES[m] for m in metrics) + " |",
            "|---|---|---|" + "---|" * len(metrics),
        ]
        for row in task_rows:
            cells = [format_summary(metric, row.summary(metric)) for metric in metrics]
            lines.append(
                f"| {names[row.key]} | {len(row.runs)} | {row.episodes_budget} | "
                + " | ".join(cells)
                + " |"
            )
        sections.append("\n".join(lines))
    return "\n\n".join(sections) + "\n"


CSV_METRICS = tuple(METRIC_TITLES)


def csv_table(rows: list[LeaderboardRow]) -> str:
    names = display_names(rows)
    buffer = io.StringIO()
    writer = csv.writer(buffer)
    header = ["task", "algorithm", "variant", "config_hash", "name", "seeds", "episodes"]
    for metric in CSV_METRICS:
        header += [f"{metric}_mean", f"{metric}_std", f"{metric}_n"]
    writer.writerow(header)
    for row in rows:
        line: list[object] = [
            row.key.task,
            row.key.algorithm,
            row.key.variant,
            row.key.config_hash,
            names[row.key],
            " ".join(map(str, row.seeds)),
            row.episodes_budget,
        ]
        for metric in CSV_METRICS:
            if metric in row.metric_names():
                summary = row.summary(metric)
                line += [_number(summary.mean), _number(summary.std), summary.count]
            else:
                line += ["", "", ""]
        writer.writerow(line)
    return buffer.getvalue()


def _number(value: float) -> str:
    return "" if math.isnan(value) else f"{value:.10g}"


def learning_curves(rows: list[LeaderboardRow], out_dir: Path) -> list[Path]:
    """Per task, SR and VR (trailing mean over CURVE_WINDOW episodes) against episodes;
    mean over seeds with a ±std band. Tasks without success plot return and cost rate."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = display_names(rows)
    paths = []
    for task_id in dict.fromkeys(row.key.task for row in rows):
        task_rows = [row for row in rows if row.key.task == task_id]
        has_success = task_rows[0].task.has_success
        panels = (
            [("success", "SR (success rate)"), ("violation", "VR (violation rate)")]
            if has_success
            else [("return", "episode return"), ("cost_rate", "cost rate")]
        )
        figure, axes = plt.subplots(1, 2, figsize=(11, 4), constrained_layout=True)
        for axis, (series, title) in zip(axes, panels):
            for row in task_rows:
                curves = [_curve(score.episodes, series) for score in row.runs]
                length = min(len(curve) for curve in curves)
                stacked = np.stack([curve[:length] for curve in curves])
                episodes = np.arange(1, length + 1)
                mean = stacked.mean(axis=0)
                (line,) = axis.plot(episodes, mean, label=f"{names[row.key]} (n={len(curves)})")
                if len(curves) > 1:
                    std = stacked.std(axis=0, ddof=1)
                    low, high = mean - std, mean + std
                    if series in ("success", "violation"):  # rates: keep the band inside [0, 1]
                        low, high = np.clip(low, 0, 1), np.clip(high, 0, 1)
                    axis.fill_between(episodes, low, high, alpha=0.2, color=line.get_color())
            axis.set_title(f"{task_id}: {title}, trailing {CURVE_WINDOW}-episode mean")
            axis.set_xlabel("episode")
            axis.grid(alpha=0.3)
            if series in ("success", "violation"):
                axis.set_ylim(-0.02, 1.02)
        axes[0].legend(fontsize=8)
        path = out_dir / f"learning_curves_{task_id}.png"
        figure.savefig(path, dpi=110)
        plt.close(figure)
        paths.append(path)
    return paths


def _curve(episodes, series: str) -> np.ndarray:
    arrays = EpisodeArrays.from_records(episodes)
    values = {
        "success": arrays.success.astype(float),
        "violation": arrays.violation_fraction,
        "return": arrays.episode_return,
        "cost_rate": arrays.cost_rate,
    }[series]
    return rolling_mean(values, CURVE_WINDOW)
