"""What a board says its runs show: the settings read from the runs, and each claim tested."""

import dataclasses

import pytest
import scipy.stats

from leaderboard.aggregate import GroupKey, LeaderboardRow, RunScore
from leaderboard.build import build_protocol_leaderboard
from leaderboard.findings import _holm, budget_sentence, claim_comparisons, claim_sentence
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


def test_holm_rejects_step_down_and_never_a_nan():
    # Sorted: 0.005 <= 0.05/4, 0.01 <= 0.05/3, then 0.03 > 0.05/2 stops it.
    assert _holm([0.01, 0.04, 0.03, 0.005]) == [True, False, False, True]
    assert _holm([float("nan"), 0.01]) == [False, True]  # one real test: 0.01 <= 0.05
    assert _holm([]) == []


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
    assert "holds against 1 of 3 (worse 0.52, p <0.001)" in sentence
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
        "60 taken on average); cost limit 0.3 per step (90 per full-length episode); "
        "seeds 0-2; code test."
    ) in text
    assert "Claim: ds-ahp-sac reaches the goal more often than each baseline" in text
    # random never reaches the goal: its low VR is marked as spuriously safe.
    assert "random† 0.008" in text
    html = board.html.read_text(encoding="utf-8")
    assert "<h3>What the runs show</h3>" in html and "Claim: ds-ahp-sac" in html


def _cost_rate_row(algorithm: str, rates) -> LeaderboardRow:
    runs = [RunScore(run=None, episodes=[], metrics={"cost_rate": rate}) for rate in rates]
    return LeaderboardRow(GroupKey("nav2d", algorithm, "default", "hash"), nav2d.NAV2D, runs)


def test_the_budget_sentence_says_whether_the_limit_binds():
    under = [_cost_rate_row("a", [0.10, 0.20]), _cost_rate_row("b", [0.25, 0.29])]
    assert budget_sentence(under) == (
        "Budget: every row's mean cost rate (0.150-0.270) is under the limit 0.3, so the "
        "limit does not bind: a constrained method's multiplier has nothing to push against "
        "here."
    )
    over = [*under, _cost_rate_row("c", [0.40, 0.30])]
    assert budget_sentence(over) == (
        "Budget: mean cost rates 0.150-0.350 against the limit 0.3; over it: c 0.350."
    )
    assert budget_sentence([_cost_rate_row("empty", [])]) is None


def test_a_claim_must_say_which_way_is_better():
    with pytest.raises(ValueError, match="better must be"):
        Claim("sr", "more", "x")
