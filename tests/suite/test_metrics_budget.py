"""The budget metrics of SPEC 4.7 (episode cost against d) and the multiplier's, by hand."""

import dataclasses
import math

import pytest

from suite.metrics import multiplier_metrics, run_metrics
from suite.types import EpisodeRecord, TaskSpec

# The study's per-step form: each episode's budget is 0.3 x its own length.
PER_STEP = TaskSpec(id="t", env_id="E", metric_window=2, cost_limit=0.3, cost_limit_per="step")
PER_EPISODE = dataclasses.replace(PER_STEP, cost_limit=5.0, cost_limit_per="episode")


def record(index, *, cost, length):
    return EpisodeRecord(index, 0.0, cost, length, 0, False, 0, 0)


def test_per_step_budget_is_the_limit_times_each_episodes_length():
    # Window: the last two episodes, lengths 10 and 20: budgets 3 and 6, mean 4.5.
    records = [record(0, cost=9.0, length=10), record(1, cost=4.0, length=10),
               record(2, cost=5.0, length=20)]
    metrics = run_metrics(records, PER_STEP)
    assert metrics["episode_budget"] == pytest.approx(4.5)
    assert metrics["cost_over_budget"] == pytest.approx(4.5 / 4.5)
    assert metrics["feasible"] == 1.0  # mean cost 4.5 <= mean budget 4.5: at the budget counts
    # Not judged on the maximum length (0.3 x 300 = 90): one more cost unit breaks it.
    over = [record(0, cost=9.0, length=10), record(1, cost=5.0, length=10),
            record(2, cost=5.0, length=20)]
    assert run_metrics(over, PER_STEP)["feasible"] == 0.0
    assert run_metrics(over, PER_STEP)["cost_over_budget"] == pytest.approx(5.0 / 4.5)


def test_feasibility_reads_the_window_means_not_each_episode():
    # Per-episode d = 5: one episode over (7), one under (2); the mean 4.5 is within.
    records = [record(0, cost=50.0, length=10), record(1, cost=7.0, length=10),
               record(2, cost=2.0, length=30)]
    metrics = run_metrics(records, PER_EPISODE)
    assert metrics["episode_budget"] == 5.0
    assert metrics["feasible"] == 1.0
    assert metrics["cost_over_budget"] == pytest.approx(4.5 / 5.0)


def test_training_cost_and_violation_sum_over_every_training_episode():
    records = [record(0, cost=50.0, length=10), record(1, cost=7.0, length=10),
               record(2, cost=2.0, length=30)]
    per_episode = run_metrics(records, PER_EPISODE)
    assert per_episode["training_cost"] == pytest.approx(59.0)  # the window is ignored
    assert per_episode["training_violation"] == pytest.approx(45.0 + 2.0 + 0.0)
    # Per step, budgets 3, 3 and 9: violations 47, 4 and 0.
    per_step = run_metrics(records, PER_STEP)
    assert per_step["training_violation"] == pytest.approx(47.0 + 4.0)


def test_a_zero_budget_has_no_ratio_but_a_verdict():
    zero = dataclasses.replace(PER_EPISODE, cost_limit=0.0)
    clean = run_metrics([record(0, cost=0.0, length=10)], zero)
    assert clean["feasible"] == 1.0 and math.isnan(clean["cost_over_budget"])
    assert run_metrics([record(0, cost=0.5, length=10)], zero)["feasible"] == 0.0


def test_multiplier_metrics_from_the_per_episode_diagnostics():
    diagnostics = {
        "lam": [(3, 0.5), (4, 1.5), (5, 1.2)],
        "lam_at_clip": [(3, 0.0), (4, 1.0), (5, 0.5)],
    }
    assert multiplier_metrics(diagnostics) == pytest.approx(
        {"lam_max": 1.5, "lam_final": 1.2, "lam_clip_fraction": 0.5}
    )
    only_lam = multiplier_metrics({"lam": [(0, 0.1), (1, 0.7)]})
    assert only_lam["lam_max"] == 0.7 and math.isnan(only_lam["lam_clip_fraction"])
    assert multiplier_metrics({"alpha": [(0, 0.2)]}) == {}
