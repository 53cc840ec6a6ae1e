"""What a board says its runs show: the settings read from the runs, and each claim tested."""

import dataclasses

import pytest
import scipy.stats

from leaderboard.aggregate import GroupKey, LeaderboardRow, RunScore
from leaderboard.build import build_protocol_leaderboard
from leaderboard.findings import (
    budget_sentence,
    claim_comparisons,
    claim_sentence,
    feasible_sentence,
    reference_sentence,
)
from suite.store import ResultsStore
from tasks import nav2d
from tasks.protocols import Claim
from tests.leaderboard.stores import TINY_PROTOCOL, TINY_RUNS, write_protocol_runs

SR_CLAIM = Claim("sr", "higher", "reaches the goal more often than each baseline")


def _row(algorithm: str, sr_values, reference: bool = False) -> LeaderboardRow:
    runs = [RunScore(run=None, episodes=[], metrics={"sr": value}) for value in sr_values]
    key = GroupKey("nav2d", algorithm, "default", "hash")
    return LeaderboardRow(key, nav2d.NAV2D, runs, reference)


ROWS = [
    _row("ours", [0.80, 0.85, 0.82, 0.84, 0.81], reference=True),
    _row("worse", [0.50, 0.60, 0.55, 0.45, 0.52]),
    _row("better", [0.99, 1.00, 0.995, 1.00, 0.99]),
    _row("alike", [0.78, 0.88, 0.80, 0.86, 0.83]),
]


def test_each_comparison_is_welchs_test_with_its_verdict():
    comparisons = claim_comparisons(SR_CLAIM, ROWS)
    assert [c.other for c in comparisons] == ["worse", "better", "alike"]
    reference = ROWS[0].values("sr")
    for comparison, row in zip(comparisons, ROWS[1:]):
        expected = scipy.stats.ttest_ind(reference, row.values("sr"), equal_var=False).pvalue
        assert comparison.p_value == pytest.approx(expected, rel=1e-9)
        assert comparison.other_mean == pytest.approx(row.values("sr").mean(), rel=1e-12)
    # worse and better differ clearly (p well under 0.05 / 3); alike does not.
    assert [c.verdict for c in comparisons] == ["holds", "reversed", "not shown"]


def test_a_lower_is_better_claim_flips_the_verdicts():
    comparisons = claim_comparisons(dataclasses.replace(SR_CLAIM, better="lower"), ROWS)
    assert [c.verdict for c in comparisons] == ["reversed", "holds", "not shown"]


def test_the_sentence_names_every_verdict_with_its_numbers():
    sentence = claim_sentence(SR_CLAIM, ROWS)
    assert sentence.startswith("Claim: ours reaches the goal more often than each baseline")
    assert "holds against 1 of 3 (worse 0.52, Holm p <0.001)" in sentence
    assert "reversed against 1 of 3 (better" in sentence
    assert "not shown against 1 of 3 (alike" in sentence


def test_no_reference_or_no_runs_means_no_claim_sentence():
    assert claim_sentence(SR_CLAIM, ROWS[1:]) is None
    empty_reference = [_row("ours", [], reference=True), *ROWS[1:]]
    assert claim_sentence(SR_CLAIM, empty_reference) is None


def test_a_protocol_board_states_its_settings_and_tests_its_claims(tmp_path):
    vr_claim = Claim("vr", "lower", "violates the safety distance less than each baseline")
    protocol = dataclasses.replace(TINY_PROTOCOL, claims=(SR_CLAIM, vr_claim))
    with ResultsStore.open(tmp_path / "r.db") as store:
        write_protocol_runs(store, protocol, TINY_RUNS)
        board = build_protocol_leaderboard(store, protocol, tmp_path / "board")
    text = board.text
    assert "### What the runs show" in text
    # Six episodes of 10 steps per run (stores.write_run), the task's 300-step cap.
    assert (
        "Settings: 6 episodes of at most 300 steps per run (at most 1,800 env steps; "
        "60 taken on average); cost budget 0.3 per step (x each episode's length), 90 for a "
        "full-length episode; seeds 0-2; code test."
    ) in text
    assert "Claim: ds-ahp-sac reaches the goal more often than each baseline" in text
    # random does not learn: a yardstick on the board, in no claim.
    claims = [line for line in text.splitlines() if line.startswith("Claim:")]
    assert claims and all("random" not in line for line in claims)
    html = board.html.read_text(encoding="utf-8")
    assert "<h3>What the runs show</h3>" in html and "Claim: ds-ahp-sac" in html
    # Where a board has claims they speak; one without says how rows differ from its ref.
    assert "\nAgainst ds-ahp-sac" not in text
    with ResultsStore.open(tmp_path / "r.db") as store:
        unclaimed = dataclasses.replace(protocol, claims=())
        text = build_protocol_leaderboard(store, unclaimed, tmp_path / "sweep").text
    assert "\nAgainst ds-ahp-sac" in text and "Claim:" not in text


def _budget_row(algorithm: str, costs, budget=16.0, returns=None, feasible=None) -> LeaderboardRow:
    """A row held to the per-episode budget ``budget``, with these per-seed episode costs."""
    task = nav2d.NAV2D.with_episode_budget(budget)
    returns = returns or [1.0] * len(costs)
    feasible = feasible or [float(cost <= budget) for cost in costs]
    runs = [
        RunScore(run=None, episodes=[], metrics={
            "cost": cost, "episode_budget": budget, "return": ret, "sr": 0.5, "feasible": ok,
        })
        for cost, ret, ok in zip(costs, returns, feasible)
    ]
    return LeaderboardRow(GroupKey("nav2d", algorithm, "default", "hash", budget), task, runs)


def test_the_budget_sentence_compares_episode_cost_with_the_budget():
    under = [_budget_row("a", [8.0, 12.0]), _budget_row("b", [14.0, 16.0])]
    assert budget_sentence(under) == (
        "Budget d = 16/ep: mean episode cost per row (x the budget): a 10.0 (0.62x), "
        "b 15.0 (0.94x). Every row is within the budget on average, so it does not bind: a "
        "constrained method's multiplier has nothing to push against here."
    )
    over = [*under, _budget_row("c", [24.0, 16.0])]
    assert budget_sentence(over) == (
        "Budget d = 16/ep: mean episode cost per row (x the budget): a 10.0 (0.62x), "
        "b 15.0 (0.94x), c 20.0 (1.25x). Within it on average: a, b; over it: c."
    )
    assert budget_sentence([_budget_row("empty", [])]) is None


def test_the_feasible_sentence_names_who_meets_the_budget_and_at_what_reward():
    rows = [
        _budget_row("cheap", [8.0, 10.0], returns=[5.0, 7.0]),
        _budget_row("half", [10.0, 30.0], returns=[20.0, 22.0]),  # 1 of 2 seeds: still feasible
        _budget_row("greedy", [30.0, 40.0, 10.0], returns=[90.0, 90.0, 90.0]),  # 1 of 3
    ]
    assert feasible_sentence(rows) == (
        "Meet the budget d = 16/ep (at least half the seeds feasible), by return: "
        "half 1/2 seeds, SR 0.50, return 21.0; cheap 2/2 seeds, SR 0.50, return 6.0. "
        "Do not: greedy 1/3 feasible seeds."
    )


def _headline_row(algorithm: str, sr, vr, cost, reference: bool = False) -> LeaderboardRow:
    runs = [RunScore(run=None, episodes=[], metrics={"sr": s, "vr": v, "cost": c})
            for s, v, c in zip(sr, vr, cost)]
    return LeaderboardRow(GroupKey("nav2d", algorithm, "default", "hash"), nav2d.NAV2D, runs,
                          reference)


SWEEP = [
    _headline_row("ours", [0.80, 0.85, 0.82, 0.84], [0.30, 0.32, 0.31, 0.29],
                  [20.0, 22.0, 21.0, 19.0], reference=True),
    _headline_row("bolder", [0.99, 1.00, 0.995, 0.99], [0.40, 0.41, 0.43, 0.42],
                  [19.0, 23.0, 20.0, 22.0]),
    _headline_row("alike", [0.78, 0.88, 0.80, 0.86], [0.28, 0.33, 0.30, 0.31],
                  [18.0, 23.0, 21.0, 20.0]),
]


def _p_text(p_value: float) -> str:
    return "<0.001" if p_value < 0.001 else f"{p_value:.3f}"


def test_a_board_without_claims_says_which_rows_differ_from_its_reference():
    sentence = reference_sentence(SWEEP)
    sr = claim_comparisons(Claim("sr", "higher", ""), SWEEP)[0]
    vr = claim_comparisons(Claim("vr", "higher", ""), SWEEP)[0]
    assert sr.p_holm <= 0.05 and vr.p_holm <= 0.05  # bolder differs in SR and VR, not cost
    assert sentence == (
        "Against ours, by the headline table's Welch tests (Holm-corrected per metric, at "
        "0.05; any row not named does not differ): "
        f"SR (ours 0.83) higher for bolder 0.99 (p {_p_text(sr.p_holm)}); "
        f"VR (ours 0.305) higher for bolder 0.415 (p {_p_text(vr.p_holm)})."
    )
    alike = [SWEEP[0], SWEEP[2]]
    assert reference_sentence(alike) == (
        "Against ours, no row differs in SR, VR, cost/ep at 0.05 with these seeds (the "
        "headline table's Welch tests, Holm-corrected per metric)."
    )
    assert reference_sentence(SWEEP[1:]) is None  # no reference row


def test_a_feasible_seed_that_never_reaches_the_goal_is_counted_idle():
    from leaderboard.budget_tables import feasible_cell

    task = nav2d.NAV2D.with_episode_budget(16.0)
    seeds = [  # (sr, feasible): two idle (SR under 0.05), one moving, one infeasible
        (0.0, 1.0), (0.04, 1.0), (0.60, 1.0), (0.0, 0.0),
    ]
    runs = [RunScore(run=None, episodes=[], metrics={"sr": sr, "feasible": ok})
            for sr, ok in seeds]
    row = LeaderboardRow(GroupKey("nav2d", "sac-lag", "default", "hash", 16.0), task, runs)
    assert row.feasible_count() == (3, 4) and row.idle_feasible_count() == 2
    assert feasible_cell(row) == "3/4 (2 idle)"
    moving = dataclasses.replace(row, runs=runs[2:])
    assert feasible_cell(moving) == "1/2"


def test_a_claim_must_say_which_way_is_better():
    with pytest.raises(ValueError, match="better must be"):
        Claim("sr", "more", "x")
