"""The leaderboard's statistics against independent scipy computations on fixed data."""

import math

import numpy as np
import pytest
import scipy.stats

from leaderboard.stats import holm, iqm, stratified_bootstrap_ci, welch_t_test

SCORES = np.array([0.91, 0.42, 0.77, 0.99, 0.63, 0.85, 0.12, 0.70, 0.58])


@pytest.mark.parametrize("count", [1, 2, 3, 4, 5, 7, 9])
def test_iqm_is_scipys_25_percent_trimmed_mean(count):
    values = SCORES[:count]
    assert iqm(values) == pytest.approx(scipy.stats.trim_mean(values, 0.25), abs=1e-12)


def test_iqm_pools_every_score_and_reduces_along_an_axis():
    matrix = SCORES[:8].reshape(2, 4)
    assert iqm(matrix) == pytest.approx(scipy.stats.trim_mean(matrix, 0.25, axis=None))
    assert iqm(matrix, axis=-1) == pytest.approx(scipy.stats.trim_mean(matrix, 0.25, axis=1))
    assert iqm([1.0, 2.0, 3.0, 4.0, 100.0]) == pytest.approx(3.0)  # the outlier is cut
    assert math.isnan(iqm([]))


@pytest.mark.parametrize(
    "a, b",
    [
        (SCORES[:5], SCORES[4:]),
        ([0.98, 0.97, 0.99], [0.60, 0.95, 0.72, 0.88]),
        ([1.0, 2.0], [1.5, 1.5, 1.6]),  # one side nearly constant: df near its minimum
    ],
)
def test_welch_matches_scipy_ttest_ind_unequal_variances(a, b):
    t, df, p = welch_t_test(a, b)
    expected = scipy.stats.ttest_ind(a, b, equal_var=False)
    assert t == pytest.approx(expected.statistic, rel=1e-10)
    assert df == pytest.approx(expected.df, rel=1e-10)
    assert p == pytest.approx(expected.pvalue, rel=1e-8)


@pytest.mark.parametrize(
    "a, b", [([0.5], [0.1, 0.2, 0.3]), ([0.1, 0.2], []), ([0.3, 0.3, 0.3], [0.7, 0.7])]
)
def test_welch_degenerate_inputs_give_nan(a, b):
    assert all(math.isnan(value) for value in welch_t_test(a, b))


def test_single_task_bootstrap_ci_agrees_with_scipy_percentile_bootstrap():
    # Both are Monte Carlo estimates of the same percentiles: with 20 000 resamples each
    # the two estimates of the 2.5% and 97.5% points of the IQM agree within 0.02 (the
    # scores span 0.12-0.99; the run-to-run spread of either estimate is below 0.01).
    ours = stratified_bootstrap_ci([SCORES], iqm, reps=20_000, seed=1)
    theirs = scipy.stats.bootstrap(
        (SCORES,), lambda sample, axis: scipy.stats.trim_mean(sample, 0.25, axis=axis),
        n_resamples=20_000, method="percentile", confidence_level=0.95, random_state=7,
    ).confidence_interval
    assert ours[0] == pytest.approx(theirs.low, abs=0.02)
    assert ours[1] == pytest.approx(theirs.high, abs=0.02)
    assert ours[0] < iqm(SCORES) < ours[1]


def test_bootstrap_is_deterministic_and_takes_numpy_reductions():
    assert stratified_bootstrap_ci([SCORES]) == stratified_bootstrap_ci([SCORES])
    low, high = stratified_bootstrap_ci({"task": SCORES}, np.mean, reps=500)
    assert low < SCORES.mean() < high
    assert stratified_bootstrap_ci([[0.4]]) == (0.4, 0.4)  # one run: nothing to resample
    assert all(math.isnan(bound) for bound in stratified_bootstrap_ci([[]]))


def test_every_replicate_keeps_each_tasks_run_count():
    # Task A's runs are all 0 and task B's all 1, three and two of them. Were runs pooled
    # before resampling, some replicates would hold 0, 1, 4 or 5 ones; stratified, every
    # replicate holds exactly two: its mean is always 2/5, so the CI collapses onto it.
    strata = {"a": [0.0, 0.0, 0.0], "b": [1.0, 1.0]}
    seen = []

    def record(samples, axis):
        seen.append(samples)
        return np.mean(samples, axis=axis)

    assert stratified_bootstrap_ci(strata, record, reps=300) == pytest.approx((0.4, 0.4))
    (samples,) = seen
    assert samples.shape == (300, 5)
    assert (samples.sum(axis=1) == 2).all()
    # Within a task runs are drawn with replacement: with distinct values, repeats occur.
    distinct = {"a": [0.0, 1.0, 2.0], "b": [10.0, 20.0]}
    seen.clear()
    stratified_bootstrap_ci(distinct, record, reps=300)
    task_a, task_b = seen[0][:, :3], seen[0][:, 3:]
    assert np.isin(task_a, [0.0, 1.0, 2.0]).all() and np.isin(task_b, [10.0, 20.0]).all()
    assert any(len(set(row)) < 3 for row in task_a.tolist())


def test_holm_adjusts_step_down_by_hand():
    # Sorted 0.005, 0.01, 0.03, 0.04 (m = 4): 4 x 0.005 = 0.02; 3 x 0.01 = 0.03;
    # 2 x 0.03 = 0.06; 1 x 0.04 = 0.04, raised to 0.06 (adjusted values never fall).
    assert holm([0.01, 0.04, 0.03, 0.005]) == pytest.approx([0.03, 0.06, 0.06, 0.02])
    # At 0.05 that rejects the first and the last, as Holm's procedure does.
    assert [p <= 0.05 for p in holm([0.01, 0.04, 0.03, 0.005])] == [True, False, False, True]
    # A NaN (degenerate test) is not counted: m = 2 here; products above 1 are capped.
    adjusted = holm([float("nan"), 0.4, 0.7])
    assert math.isnan(adjusted[0]) and adjusted[1:] == pytest.approx([0.8, 0.8])
    assert holm([0.6, 0.9]) == pytest.approx([1.0, 1.0])
    assert holm([0.02]) == [0.02] and holm([]) == []
