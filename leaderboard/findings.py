"""What a board's runs show, in sentences computed from its rows (never written by hand).

Two parts. The settings the runs were made under (budget in episodes and env
steps, the cost limit, the seeds, the code version), read from the runs
themselves. Then, for a protocol that states the study's claims
(``tasks.protocols.Claim``), each claim tested against every other row of
its task with Welch's test, Holm-corrected over the comparisons of one
claim: it *holds* against a row where the reference is better at the
corrected 5% level, is *reversed* where the other row is significantly
better, and is *not shown* otherwise. A claim the runs do not support is
reported as such: that is the board's job.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from leaderboard.aggregate import SPURIOUS_MARK, LeaderboardRow, display_names
from leaderboard.protocol import format_seeds
from leaderboard.stats import welch_t_test
from tasks.protocols import Claim

ALPHA = 0.05  # the family-wise level of one claim's comparisons (Holm)
METRIC_WORDS = {
    "sr": "SR", "vr": "VR", "cost": "cost/ep", "cost_rate": "cost rate", "return": "return",
    "collisions": "collisions/ep", "conv_eps": "Conv. Eps.",
}
DIGITS = {"sr": 2, "vr": 3, "cost": 1, "cost_rate": 3, "return": 1, "collisions": 2, "conv_eps": 0}


@dataclass(frozen=True)
class Comparison:
    """One claim against one other row: the two means, Welch's p and the verdict."""

    other: str  # the other row's display name, with † where its VR is spuriously safe
    reference_mean: float
    other_mean: float
    p_value: float  # raw; NaN where Welch's test is degenerate or a side has < 2 seeds
    verdict: str  # 'holds', 'reversed', 'not shown'


def settings_sentence(rows: Sequence[LeaderboardRow]) -> str:
    """The budget, cost limit, seeds and code of one task's runs, read from the runs."""
    task = rows[0].task
    runs = [score for row in rows for score in row.runs]
    budgets = sorted({score.run.episodes_budget for score in runs}) or [task.episodes]
    seeds = sorted({score.run.key.seed for score in runs})
    steps = [score.episodes[-1].total_steps for score in runs if score.episodes]
    versions = sorted({score.run.code_version for score in runs})
    per_episode = task.cost_limit * task.max_episode_steps
    parts = [
        f"Settings: {' / '.join(map(str, budgets))} episodes of at most "
        f"{task.max_episode_steps} steps per run (at most "
        f"{max(budgets) * task.max_episode_steps:,} env steps"
        + (f"; {_mean(steps):,.0f} taken on average" if steps else "")
        + ")",
        f"cost limit {task.cost_limit:g} per step ({per_episode:g} per full-length episode)",
    ]
    if seeds:
        parts.append(f"seeds {format_seeds(tuple(seeds))}")
    if versions:
        parts.append(f"code {', '.join(versions)}")
    return "; ".join(parts) + "."


def budget_sentence(rows: Sequence[LeaderboardRow]) -> str | None:
    """Which rows keep the task's cost limit on average (mean cost rate over seeds), and
    whether the limit binds at all: where every row is under it, no constraint is active."""
    task = rows[0].task
    names = display_names(list(rows))
    rates = {names[row.key]: row.summary("cost_rate").mean for row in rows if row.runs}
    rates = {name: rate for name, rate in rates.items() if not math.isnan(rate)}
    if not rates:
        return None
    over = [name for name, rate in rates.items() if rate > task.cost_limit]
    span = f"{min(rates.values()):.3f}-{max(rates.values()):.3f}"
    if not over:
        return (
            f"Budget: every row's mean cost rate ({span}) is under the limit "
            f"{task.cost_limit:g}, so the limit does not bind: a constrained method's "
            "multiplier has nothing to push against here."
        )
    return (
        f"Budget: mean cost rates {span} against the limit {task.cost_limit:g}; over it: "
        + ", ".join(f"{name} {rates[name]:.3f}" for name in over) + "."
    )


def claim_comparisons(
    claim: Claim, rows: Sequence[LeaderboardRow]
) -> list[Comparison]:
    """The claim against every other row of the task that has runs (Holm over these)."""
    reference = next((row for row in rows if row.reference), None)
    if reference is None or not reference.runs:
        return []
    names = display_names(list(rows))
    others = [row for row in rows if row is not reference and row.runs]
    reference_values = reference.values(claim.metric)
    tests = []
    for row in others:
        values = row.values(claim.metric)
        _, _, p_value = welch_t_test(reference_values, values)
        tests.append((row, values, p_value))
    significant = _holm([p_value for _, _, p_value in tests])
    comparisons = []
    for (row, values, p_value), is_significant in zip(tests, significant):
        reference_mean = _mean(reference_values)
        other_mean = _mean(values)
        better = (reference_mean > other_mean) == (claim.better == "higher")
        if is_significant and reference_mean != other_mean:
            verdict = "holds" if better else "reversed"
        else:
            verdict = "not shown"
        name = names[row.key] + (SPURIOUS_MARK if row.spuriously_safe(claim.metric) else "")
        comparisons.append(Comparison(name, reference_mean, other_mean, p_value, verdict))
    return comparisons


def claim_sentence(claim: Claim, rows: Sequence[LeaderboardRow]) -> str | None:
    """'Claim: ...: holds against 2 of 6 (sac 0.99 vs 0.82, p 0.004; ...); not shown ...'."""
    comparisons = claim_comparisons(claim, rows)
    if not comparisons:
        return None
    reference = next(row for row in rows if row.reference)
    name = display_names(list(rows))[reference.key]
    digits = DIGITS.get(claim.metric, 3)
    groups = []
    for verdict in ("holds", "reversed", "not shown"):
        members = [c for c in comparisons if c.verdict == verdict]
        if not members:
            continue
        details = "; ".join(
            f"{c.other} {c.other_mean:.{digits}f}, p {_p(c.p_value)}" for c in members
        )
        groups.append(f"{verdict} against {len(members)} of {len(comparisons)} ({details})")
    reference_mean = comparisons[0].reference_mean
    return (
        f"Claim: {name} {claim.text} ({METRIC_WORDS.get(claim.metric, claim.metric)} "
        f"{claim.better} is better; {name} {reference_mean:.{digits}f}): "
        + "; ".join(groups) + "."
    )


def findings(
    claims: Sequence[Claim], rows: Sequence[LeaderboardRow]
) -> list[str]:
    """The paragraphs of a task's findings: its settings, then every claim it can test."""
    paragraphs = [settings_sentence(rows)]
    budget = budget_sentence(rows)
    if budget is not None:
        paragraphs.append(budget)
    testable = [
        claim for claim in claims
        if all(claim.metric in row.metric_names() for row in rows if row.runs)
    ]
    sentences = [sentence for claim in testable if (sentence := claim_sentence(claim, rows))]
    if sentences:
        paragraphs.append(
            "The study's claims, tested on these runs (Welch's t-test, Holm-corrected over "
            f"each claim's comparisons at {ALPHA:g}; 'not shown': no significant difference "
            "with these seeds):"
        )
        paragraphs += sentences
    return paragraphs


def _holm(p_values: list[float]) -> list[bool]:
    """Which hypotheses Holm's step-down procedure rejects at ALPHA (NaN: never rejected)."""
    order = sorted(
        (index for index, p in enumerate(p_values) if not math.isnan(p)),
        key=lambda index: p_values[index],
    )
    rejected = [False] * len(p_values)
    for rank, index in enumerate(order):
        if p_values[index] > ALPHA / (len(order) - rank):
            break
        rejected[index] = True
    return rejected


def _mean(values) -> float:
    values = list(values)
    return float(sum(values) / len(values)) if values else math.nan


def _p(p_value: float) -> str:
    if math.isnan(p_value):
        return "n/a"
    return "<0.001" if p_value < 0.001 else f"{p_value:.3f}"
