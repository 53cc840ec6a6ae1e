"""Table cells: a table as text (:class:`Table`) and how each number is written in it.

Shared by the renderers (``leaderboard.render``, ``leaderboard.budget_tables``)
so that the Markdown, the CSV's headers and the HTML page name and round a
metric alike.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

from leaderboard.aggregate import GroupKey, MetricStatistics, Summary

METRIC_TITLES = {
    "sr": "SR",
    "vr": "VR",
    "conv_eps": "Conv. Eps.",
    "return": "Return",
    "cost": "Cost/ep",
    "cost_rate": "Cost rate",
    "collisions": "Collisions/ep",
    "cost_over_budget": "Cost/budget",
    "training_cost": "Training cost",
    "training_violation": "Training violation",
    "feasible": "Feasible",
    "episode_budget": "Budget/ep",
    "lam_max": "λ max",
    "lam_final": "λ final",
    "lam_clip_fraction": "λ at clip",
    "eval_sr": "Eval SR",
    "eval_vr": "Eval VR",
    "eval_return": "Eval return",
    "eval_cost_rate": "Eval cost rate",
}
METRIC_DIGITS = {
    "sr": 2, "vr": 3, "conv_eps": 0, "return": 1, "cost": 1, "cost_rate": 3, "collisions": 2,
    "cost_over_budget": 2, "training_cost": 0, "training_violation": 0, "feasible": 2,
    "episode_budget": 1, "lam_max": 3, "lam_final": 3, "lam_clip_fraction": 2,
    "eval_sr": 2, "eval_vr": 3, "eval_return": 1, "eval_cost_rate": 3,
}
NO_RUNS = "—"  # a protocol's row with no finished run yet

Statistics = Mapping[GroupKey, Mapping[str, MetricStatistics]]


@dataclass(frozen=True)
class Table:
    """A table as text cells, written out as Markdown or as an HTML <table> alike."""

    id: str  # 'summary-nav2d', 'headline-nav2d': the HTML element's id
    caption: str  # the sentence above the table; '' where the task's notes say it
    header: tuple[str, ...]
    body: list[tuple[str, ...]]
    reference_row: int | None = None  # index into body, highlighted in HTML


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


def format_interval(metric: str, statistics: MetricStatistics) -> str:
    """'0.98 [0.96, 1.00]': the IQM and its 95% CI."""
    if math.isnan(statistics.iqm):
        return "n/a"
    digits = METRIC_DIGITS[metric]
    return (
        f"{statistics.iqm:.{digits}f} "
        f"[{statistics.ci_low:.{digits}f}, {statistics.ci_high:.{digits}f}]"
    )


def format_p_value(p_value: float, reference: bool) -> str:
    if reference:
        return "ref"
    if math.isnan(p_value):
        return "n/a"
    return "<0.001" if p_value < 0.001 else f"{p_value:.3f}"


def markdown_table(table: Table) -> str:
    lines = [
        "| " + " | ".join(table.header) + " |",
        "|" + "---|" * len(table.header),
        *("| " + " | ".join(cell.replace("|", "\\|") for cell in row) + " |" for row in table.body),
    ]
    return "\n".join(lines)
