"""Rows of non-learners (random, the planners) stand beside the learners as yardsticks:
no p-value against the reference, no claim, no Conv. Eps."""

import math

from leaderboard.aggregate import collect, row_statistics
from leaderboard.findings import claim_comparisons
from leaderboard.render import summary_cell
from suite.runner import Job, resolve, task_to_dict
from suite.store import ResultsStore
from tasks.protocols import Claim
from tests.leaderboard.stores import write_run


def test_a_planner_row_is_never_compared_and_never_converges(tmp_path):
    with ResultsStore.open(tmp_path / "r.db") as store:
        for algorithm, offset in (("ds-ahp-sac", 0), ("sac", 2), ("dwa", 4)):
            for seed in range(3):
                resolved = resolve(Job("nav2d", algorithm, seed, episodes=30))
                successes = [True] * 30
                violations = [offset + seed % 2] * 30
                write_run(store, resolved.key, task_to_dict(resolved.task), successes, violations)
        rows = collect(store, reference="ds-ahp-sac")
    by_name = {row.key.algorithm: row for row in rows}
    assert by_name["dwa"].planner and not by_name["sac"].planner
    statistics = row_statistics(rows)
    assert math.isnan(statistics[by_name["dwa"].key]["cost"].p_value)
    assert not math.isnan(statistics[by_name["sac"].key]["cost"].p_value)
    claim = Claim("cost", "lower", "spends less")
    assert [comparison.other for comparison in claim_comparisons(claim, rows)] == ["sac"]
    assert summary_cell(by_name["dwa"], "conv_eps") == "n/a"
    assert summary_cell(by_name["sac"], "conv_eps") != "n/a"  # a learner's is shown
