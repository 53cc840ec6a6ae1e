"""SPEC 3 metrics against hand-computed values."""

import dataclasses
import math

import numpy as np
import pytest

from suite.metrics import convergence_episode, rolling_mean, run_metrics
from suite.types import EpisodeRecord, TaskSpec

TASK = TaskSpec(id="t", env_id="E", metric_window=4, convergence_window=2, convergence_threshold=0.9)


def record(index, *, success, length=10, violations=0, cost=0.0, ret=0.0, collisions=0):
    return EpisodeRecord(index, ret, cost, length, violations, success, collisions, 10 * (index + 1))


def test_sr_vr_and_means_use_the_last_window_only():
    records = [record(0, success=False, length=10, violations=10, cost=9.0, ret=-50.0)]  # outside
    records += [
        record(1, success=True, length=10, violations=5, cost=2.0, ret=10.0, collisions=1),
        record(2, success=False, length=20, violations=2, cost=1.0, ret=0.0),
        record(3, success=True, length=5, violations=0, cost=0.0, ret=20.0),
        record(4, success=True, length=10, violations=1, cost=0.5, ret=30.0, collisions=3),
    ]
    metrics = run_metrics(records, TASK)
    assert metrics["sr"] == pytest.approx(3 / 4)
    assert metrics["vr"] == pytest.approx((0.5 + 0.1 + 0.0 + 0.1) / 4)  # per-episode fractions
    assert metrics["return"] == pytest.approx(15.0)
    assert metrics["cost"] == pytest.approx(3.5 / 4)
    assert metrics["cost_rate"] == pytest.approx((0.2 + 0.05 + 0.0 + 0.05) / 4)
    assert metrics["collisions"] == pytest.approx(1.0)


def test_metric_range_overrides_the_window():
    task = dataclasses.replace(TASK, metric_range=(2, 3))
    records = [record(i, success=s) for i, s in enumerate([False, True, True, False])]
    assert run_metrics(records, task)["sr"] == pytest.approx(1.0)


def test_convergence_episode_needs_a_full_window():
    success = np.array([1, 0, 1, 1, 1], dtype=bool)
    # window 2: rates over episodes (1,2)=0.5 (2,3)=0.5 (3,4)=1.0 -> first at episode 4
    assert convergence_episode(success, 2, 0.9) == 4
    assert convergence_episode(np.array([1], dtype=bool), 2, 0.9) is None
    assert convergence_episode(np.zeros(50, dtype=bool), 20, 0.9) is None


def test_convergence_counts_exactly_ninety_percent():
    success = np.array([0, 0] + [1] * 18, dtype=bool)  # 18/20 = 0.9 at episode 20
    assert convergence_episode(success, 20, 0.9) == 20


def test_never_converged_is_nan_and_tasks_without_success_have_no_sr():
    records = [record(i, success=False) for i in range(5)]
    assert math.isnan(run_metrics(records, TASK)["conv_eps"])
    no_success = dataclasses.replace(TASK, has_success=False)
    assert "sr" not in run_metrics(records, no_success)
    assert "vr" not in run_metrics(records, no_success)


def test_rolling_mean_is_trailing_and_shorter_at_the_start():
    np.testing.assert_allclose(rolling_mean(np.array([1.0, 0.0, 1.0, 1.0]), 2), [1.0, 0.5, 0.5, 1.0])
