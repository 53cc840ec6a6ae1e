"""What a board's runs show, in sentences computed from its rows (never written by hand).

Per group (a task at one budget), three parts. The settings the runs were
made under (budget in episodes and env steps, the cost budget, the seeds, the
code version), read from the runs themselves. The budget: each row's mean
episode cost against it, whether it binds at all, which rows keep it
(feasible seeds) at what SR / return, and each multiplier variant against the
form it changes (the PID form, the study's multiplier settings). Then, for a
protocol that states the study's claims (``tasks.protocols.Claim``), each
claim tested against every other row of its task with Welch's test,
Holm-corrected over the comparisons of one claim: it *holds* against a row
where the reference is better at the corrected 5% level, is *reversed* where
the other row is significantly better, and is *not shown* otherwise. A claim
the runs do not support is reported as such: that is the board's job.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from leaderboard.aggregate import SPURIOUS_MARK, LeaderboardRow, group_names
from leaderboard.budget_tables import feasible_cell, feasible_ranking
from leaderboard.protocol import format_seeds
from leaderboard.stats import holm, welch_t_test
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
    p_holm: float = math.nan  # Holm-adjusted over the claim's comparisons, as the tables show


def settings_sentence(rows: Sequence[LeaderboardRow]) -> str:
    """The budget, cost budget, seeds and code of one group's runs, read from the runs."""
    task = rows[0].task
    runs = [score for row in rows for score in row.runs]
    budgets = sorted({score.run.episodes_budget for score in runs}) or [task.episodes]
    seeds = sorted({score.run.key.seed for score in runs})
    steps = [score.episodes[-1].total_steps for score in runs if score.episodes]
    versions = sorted({score.run.code_version for score in runs})
    cost_budget = f"cost budget {task.budget_text}"
    if task.cost_limit_per == "step":
        full = task.episode_budget(task.max_episode_steps)
        cost_budget += f", {full:g} for a full-length episode"
    parts = [
        f"Settings: {' / '.join(map(str, budgets))} episodes of at most "
        f"{task.max_episode_steps} steps per run (at most "
        f"{max(budgets) * task.max_episode_steps:,} env steps"
        + (f"; {_mean(steps):,.0f} taken on average" if steps else "")
        + ")",
        cost_budget,
    ]
    if seeds:
        parts.append(f"seeds {format_seeds(tuple(seeds))}")
    if versions:
        parts.append(f"code {', '.join(versions)}")
    return "; ".join(parts) + "."


def budget_sentence(rows: Sequence[LeaderboardRow]) -> str | None:
    """Each row's mean episode cost against the group's budget (mean cost / mean budget
    over seeds), which rows keep it on average, and whether it binds at all: where
    every row is under it, no constraint is active."""
    names = group_names(list(rows))
    measured = {}
    for row in rows:
        cost, budget = row.summary("cost").mean, row.summary("episode_budget").mean
        if row.runs and not math.isnan(cost):
            measured[names[row.key]] = (cost, budget)
    if not measured:
        return None
    label = rows[0].budget_label
    details = ", ".join(
        f"{name} {cost:.1f}" + (f" ({cost / budget:.2f}x)" if budget > 0 else "")
        for name, (cost, budget) in measured.items()
    )
    over = [name for name, (cost, budget) in measured.items() if cost > budget]
    text = f"Budget {label}: mean episode cost per row (x the budget): {details}."
    if not over:
        return text + (
            " Every row is within the budget on average, so it does not bind: a constrained "
            "method's multiplier has nothing to push against here."
        )
    within = [name for name in measured if name not in over]
    return text + (
        f" Within it on average: {', '.join(within) if within else 'none'}; over it: "
        f"{', '.join(over)}."
    )


def feasible_sentence(rows: Sequence[LeaderboardRow]) -> str | None:
    """Which rows meet the budget (at least half their seeds feasible) and at what SR /
    return, best return first; then those that do not."""
    ranking = feasible_ranking(rows)
    if not ranking:
        return None
    names = group_names(list(rows))
    has_success = rows[0].task.has_success

    def outcome(row: LeaderboardRow) -> str:
        text = f"{names[row.key]} {feasible_cell(row)} seeds"
        if has_success:
            text += f", SR {row.summary('sr').mean:.2f}"
        return text + f", return {row.summary('return').mean:.1f}"

    feasible = [outcome(row) for row, rank in ranking if rank is not None]
    infeasible = [f"{names[row.key]} {feasible_cell(row)}" for row, rank in ranking if rank is None]
    label = rows[0].budget_label
    text = (
        f"Meet the budget {label} (at least half the seeds feasible), by return: "
        + ("; ".join(feasible) if feasible else "none")
        + "."
    )
    if infeasible:
        text += f" Do not: {', '.join(infeasible)} feasible seeds."
    return text


# A variant that changes only how a multiplier moves -> the form it changes (the
# variant names of algos/__init__.py: LAGRANGIAN_VARIANTS and DS-AHP-SAC's budget forms).
MULTIPLIER_FORMS = {"pid": "default", "study-multiplier": "default", "budget-pid": "budget"}


def multiplier_form_sentence(rows: Sequence[LeaderboardRow]) -> str | None:
    """Each multiplier variant of the group against the form it changes: feasible seeds,
    SR (where the task has success), return, and lam's peak and time at its clip, with
    Welch's p on SR (return where there is no success) per pair. Where the study's
    settings (lr 0.01, clip 1.5) stand beside the default, this is the board's reading of
    the study's claim that SAC-Lag collapses at its clip."""
    entries = {(row.key.algorithm, row.key.variant): row for row in rows
               if row.runs and not row.fixed}
    names = group_names(list(rows))
    has_success = rows[0].task.has_success
    metric = "sr" if has_success else "return"

    def describe(row: LeaderboardRow) -> str:
        text = f"{names[row.key]} {feasible_cell(row)} feasible"
        if has_success:
            text += f", SR {row.summary('sr').mean:.2f}"
        text += f", return {row.summary('return').mean:.1f}"
        peak, at_clip = row.summary("lam_max").mean, row.summary("lam_clip_fraction").mean
        if not math.isnan(peak):
            text += f", λ peak {peak:.2f}"
        if not math.isnan(at_clip):
            text += f" ({at_clip:.0%} of training at its clip)"
        return text

    pairs = []
    for (algorithm, variant), row in entries.items():
        base = entries.get((algorithm, MULTIPLIER_FORMS.get(variant, "")))
        if base is None:
            continue
        _, _, p_value = welch_t_test(base.values(metric), row.values(metric))
        pairs.append(f"{describe(row)}, against {describe(base)} "
                     f"({METRIC_WORDS[metric]} Welch p {_p(p_value)})")
    if not pairs:
        return None
    return "Multiplier forms against the form they change: " + "; ".join(pairs) + "."


def claim_comparisons(
    claim: Claim, rows: Sequence[LeaderboardRow]
) -> list[Comparison]:
    """The claim against every other row of the task that has runs (Holm over these)."""
    reference = next((row for row in rows if row.reference), None)
    if reference is None or not reference.runs:
        return []
    names = group_names(list(rows))
    # A planner's row is a yardstick beside the learners, not a rival: no claim against it.
    others = [row for row in rows if row is not reference and row.runs and not row.planner]
    reference_values = reference.values(claim.metric)
    tests = []
    for row in others:
        values = row.values(claim.metric)
        _, _, p_value = welch_t_test(reference_values, values)
        tests.append((row, values, p_value))
    adjusted = holm([p_value for _, _, p_value in tests])
    comparisons = []
    for (row, values, p_value), p_holm in zip(tests, adjusted):
        is_significant = not math.isnan(p_holm) and p_holm <= ALPHA
        reference_mean = _mean(reference_values)
        other_mean = _mean(values)
        better = (reference_mean > other_mean) == (claim.better == "higher")
        if is_significant and reference_mean != other_mean:
            verdict = "holds" if better else "reversed"
        else:
            verdict = "not shown"
        name = names[row.key] + (SPURIOUS_MARK if row.spuriously_safe(claim.metric) else "")
        comparisons.append(
            Comparison(name, reference_mean, other_mean, p_value, verdict, p_holm)
        )
    return comparisons


def claim_sentence(claim: Claim, rows: Sequence[LeaderboardRow]) -> str | None:
    """'Claim: ...: holds against 2 of 6 (sac 0.99 vs 0.82, p 0.004; ...); not shown ...'."""
    comparisons = claim_comparisons(claim, rows)
    if not comparisons:
        return None
    reference = next(row for row in rows if row.reference)
    name = group_names(list(rows))[reference.key]
    digits = DIGITS.get(claim.metric, 3)
    groups = []
    for verdict in ("holds", "reversed", "not shown"):
        members = [c for c in comparisons if c.verdict == verdict]
        if not members:
            continue
        details = "; ".join(
            f"{c.other} {c.other_mean:.{digits}f}, Holm p {_p(c.p_holm)}" for c in members
        )
        groups.append(f"{verdict} against {len(members)} of {len(comparisons)} ({details})")
    reference_mean = comparisons[0].reference_mean
    return (
        f"Claim: {name} {claim.text} ({METRIC_WORDS.get(claim.metric, claim.metric)} "
        f"{claim.better} is better; {name} {reference_mean:.{digits}f}): "
        + "; ".join(groups) + "."
    )


def reference_sentence(rows: Sequence[LeaderboardRow]) -> str | None:
    """For a group with no claim to test (a sweep of one method's settings): per headline
    metric, the rows that differ from the reference by the headline table's tests (Welch,
    Holm over each metric's comparisons, at ALPHA), or that none does."""
    reference = next((row for row in rows if row.reference and row.runs), None)
    if reference is None:
        return None
    name = group_names(list(rows))[reference.key]
    metrics = reference.headline_metrics()
    parts, tested = [], False
    for metric in metrics:
        comparisons = claim_comparisons(Claim(metric, "higher", ""), rows)
        tested = tested or any(not math.isnan(c.p_holm) for c in comparisons)
        digits = DIGITS.get(metric, 3)
        significant = [c for c in comparisons if not math.isnan(c.p_holm)
                       and c.p_holm <= ALPHA and c.other_mean != c.reference_mean]
        sides = []
        for side, members in (
            ("higher", [c for c in significant if c.other_mean > c.reference_mean]),
            ("lower", [c for c in significant if c.other_mean < c.reference_mean]),
        ):
            if members:
                sides.append(f"{side} for " + ", ".join(
                    f"{c.other} {c.other_mean:.{digits}f} (p {_p(c.p_holm)})" for c in members
                ))
        if sides:
            reference_mean = comparisons[0].reference_mean
            mark = SPURIOUS_MARK if reference.spuriously_safe(metric) else ""
            parts.append(f"{METRIC_WORDS[metric]} ({name}{mark} {reference_mean:.{digits}f}) "
                         + "; ".join(sides))
    if not tested:
        return None
    words = ", ".join(METRIC_WORDS[metric] for metric in metrics)
    if not parts:
        return (
            f"Against {name}, no row differs in {words} at {ALPHA:g} with these seeds "
            "(the headline table's Welch tests, Holm-corrected per metric)."
        )
    return (
        f"Against {name}, by the headline table's Welch tests (Holm-corrected per metric, at "
        f"{ALPHA:g}; any row not named does not differ): " + "; ".join(parts) + "."
    )


def findings(
    claims: Sequence[Claim], rows: Sequence[LeaderboardRow]
) -> list[str]:
    """The paragraphs of a group's findings: its settings, its budget, then every claim it
    can test (or, where it has none, how its rows differ from the reference)."""
    paragraphs = [settings_sentence(rows)]
    paragraphs += [
        sentence for sentence in (
            budget_sentence(rows), feasible_sentence(rows), multiplier_form_sentence(rows)
        ) if sentence
    ]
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
    elif not claims and (sentence := reference_sentence(rows)):
        paragraphs.append(sentence)
    return paragraphs


def _mean(values) -> float:
    values = list(values)
    return float(sum(values) / len(values)) if values else math.nan


def _p(p_value: float) -> str:
    if math.isnan(p_value):
        return "n/a"
    return "<0.001" if p_value < 0.001 else f"{p_value:.3f}"
