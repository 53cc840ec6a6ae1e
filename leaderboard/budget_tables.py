"""The board's budget tables (SPEC 4.7), per group (task, budget): reward among the
feasible, and the Lagrange multiplier's course.

A reward is only worth comparing between methods that keep the budget: a
method that spends twice the budget can always earn more. So the ranking
orders by mean return only the rows whose seeds mostly keep it, and lists
the others after them, marked infeasible, never interleaved.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from leaderboard.aggregate import (
    FEASIBLE_FRACTION,
    MULTIPLIER_METRICS,
    SPURIOUS_SUCCESS_RATE,
    LeaderboardRow,
)
from leaderboard.table import METRIC_TITLES, Table, format_summary

FEASIBLE_RULE = (
    "Feasible: a seed whose final-window mean episode cost is at most its final-window mean "
    "budget (per step: the limit x each episode's length); rows show feasible seeds / seeds."
)
INFEASIBLE = "infeasible"


IDLE_NOTE = (
    f"Idle: feasible seeds whose SR is below {SPURIOUS_SUCCESS_RATE:g}, which keep the budget "
    "by not reaching the goal."
)


def feasible_cell(row: LeaderboardRow) -> str:
    """'7/10': the row's feasible seeds out of its seeds; '7/10 (4 idle)' where some of
    them keep the budget without reaching the goal."""
    feasible, seeds = row.feasible_count()
    idle = row.idle_feasible_count()
    return f"{feasible}/{seeds}" + (f" ({idle} idle)" if idle else "")


def is_feasible(row: LeaderboardRow) -> bool:
    """At least FEASIBLE_FRACTION of the row's seeds keep the budget."""
    feasible, seeds = row.feasible_count()
    return seeds > 0 and feasible / seeds >= FEASIBLE_FRACTION


def feasible_ranking(rows: Sequence[LeaderboardRow]) -> list[tuple[LeaderboardRow, int | None]]:
    """(row, rank) for the rows with runs: the feasible ones by mean return, best first
    (rank 1, 2, ...), then the infeasible ones (rank None) in the same order."""
    with_runs = [row for row in rows if row.runs]

    def by_return(row: LeaderboardRow) -> float:
        mean = row.summary("return").mean
        return -math.inf if math.isnan(mean) else mean

    feasible = sorted((row for row in with_runs if is_feasible(row)), key=by_return, reverse=True)
    infeasible = sorted(
        (row for row in with_runs if not is_feasible(row)), key=by_return, reverse=True
    )
    return [(row, rank) for rank, row in enumerate(feasible, 1)] + [
        (row, None) for row in infeasible
    ]


def ranking_table(anchor: str, rows: Sequence[LeaderboardRow], names: dict) -> Table | None:
    """Reward among the feasible rows of one group; None where no row has runs."""
    ranking = feasible_ranking(rows)
    if not ranking:
        return None
    has_success = rows[0].task.has_success
    metrics = ("return",) + (("sr",) if has_success else ()) + ("cost", "cost_over_budget")
    caption = (
        f"Reward among the feasible: the rows with at least {FEASIBLE_FRACTION:.0%} of their "
        "seeds feasible, ranked by mean return"
        + (" (SR beside it)" if has_success else "")
        + f"; the others follow, marked {INFEASIBLE}, as their return is bought with cost over "
        "the budget. Mean ± std over seeds."
    )
    header = ("Rank", "Algorithm", "Budget", "Feasible", *(METRIC_TITLES[m] for m in metrics))
    body = [
        (
            INFEASIBLE if rank is None else str(rank),
            names[row.key],
            row.budget_label,
            feasible_cell(row),
            *(format_summary(metric, row.summary(metric)) for metric in metrics),
        )
        for row, rank in ranking
    ]
    reference = next(
        (index for index, (row, _) in enumerate(ranking) if row.reference), None
    )
    return Table(f"ranking-{anchor}", caption, header, body, reference)


def multiplier_table(anchor: str, rows: Sequence[LeaderboardRow], names: dict) -> Table | None:
    """λ's maximum, final value and time at its clip per row that reports it; None if none."""
    with_multiplier = [row for row in rows if row.has_multiplier]
    if not with_multiplier:
        return None
    caption = (
        "Multiplier λ (the diagnostics lam and lam_at_clip, per episode the mean over its "
        "updates), mean ± std over seeds: its maximum and final value in training, and the "
        "fraction of training with λ at its upper clip (n/a: not reported). A λ pinned at "
        "the clip cannot push harder: the budget asks more than its settings allow."
    )
    header = ("Algorithm", "Seeds", "Budget", *(METRIC_TITLES[m] for m in MULTIPLIER_METRICS))
    body = [
        (
            names[row.key],
            str(len(row.runs)),
            row.budget_label,
            *(format_summary(metric, row.summary(metric)) for metric in MULTIPLIER_METRICS),
        )
        for row in with_multiplier
    ]
    reference = next((index for index, row in enumerate(with_multiplier) if row.reference), None)
    return Table(f"multiplier-{anchor}", caption, header, body, reference)


def budget_note(rows: Sequence[LeaderboardRow]) -> str:
    """The group's constraint in words, how feasibility is read, and what a fixed row is."""
    task = rows[0].task
    if task.cost_limit_per == "episode":
        constraint = f"episode cost ≤ d = {task.cost_limit:g} per episode"
    else:
        constraint = (
            f"episode cost ≤ {task.cost_limit:g} x that episode's length (the study's per-step "
            f"form: {task.cost_limit:g} per step)"
        )
    text = (
        f"Budget: {constraint}. {FEASIBLE_RULE} Cost/budget: final-window mean episode cost / "
        "mean budget. Training cost: the cost summed over all training episodes; training "
        "violation: the cost above each episode's budget, summed."
    )
    if any(row.idle_feasible_count() for row in rows):
        text += " " + IDLE_NOTE
    if any(row.fixed for row in rows):
        text += (
            " (fixed): run once, not held to this budget (an unconstrained or fixed-penalty "
            "method), and scored against it."
        )
    return text
