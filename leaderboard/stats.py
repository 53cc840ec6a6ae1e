"""Statistics for few seeds: IQM, stratified bootstrap CIs, Welch's t-test, Holm's correction.

Pure functions of arrays of per-run scores. The IQM and the stratified
bootstrap follow rliable (Agarwal et al. 2021, ``rliable/metrics.py`` and
``rliable/library.py``): with 3-5 seeds a mean is at the mercy of one
outlier run, a median throws most runs away; the IQM is in between, and a
bootstrap CI says how much the number would move with other seeds.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence

import numpy as np
from scipy.special import stdtr

Statistic = Callable[..., np.ndarray]


def iqm(values: np.ndarray | Sequence[float], axis: int | None = None) -> np.ndarray | float:
    """Interquartile mean: the mean of the middle 50% of the scores.

    As rliable's (``scipy.stats.trim_mean(values, 0.25)``): ``int(0.25 * n)``
    scores are cut from each end of the sorted scores, so with 5 runs it is
    the mean of the middle 3, and with 2 or 3 runs nothing is cut (the plain
    mean). ``axis=None`` pools every score; an integer axis reduces along it,
    as numpy reductions do (the bootstrap calls it on a (reps, runs) array).
    NaN for no scores.
    """
    values = np.asarray(values, dtype=float)
    if axis is None:
        values, axis = values.reshape(-1), 0
    count = values.shape[axis]
    if count == 0:
        shape = np.delete(values.shape, axis)
        return math.nan if shape.size == 0 else np.full(tuple(shape), math.nan)
    cut = int(0.25 * count)
    ordered = np.sort(values, axis=axis)
    middle = np.take(ordered, np.arange(cut, count - cut), axis=axis)
    result = middle.mean(axis=axis)
    return float(result) if np.ndim(result) == 0 else result


def stratified_bootstrap_ci(
    scores_by_task: Mapping[str, Sequence[float]] | Sequence[Sequence[float]],
    statistic: Statistic = iqm,
    *,
    reps: int = 2000,
    confidence: float = 0.95,
    seed: int = 0,
) -> tuple[float, float]:
    """Percentile bootstrap CI of ``statistic`` over runs pooled across tasks.

    Each replicate resamples the runs (seeds) of every task with replacement,
    independently per task, keeping each task's run count (the strata), and
    applies ``statistic`` to the pooled resample, as rliable's
    ``StratifiedBootstrap``: a task with few runs is never drowned out or
    dropped by chance. Tasks may have different run counts; a task with no
    runs is left out, and with no runs at all the CI is (NaN, NaN).

    ``statistic`` is called once, vectorised, on a (reps, pooled runs) array as
    ``statistic(samples, axis=-1)`` and must return one value per replicate,
    as numpy reductions (``np.mean``, ``np.median``) and :func:`iqm` do.

    The generator is seeded with ``seed``, so a leaderboard built twice from
    the same store shows the same intervals.
    """
    tasks = scores_by_task.values() if isinstance(scores_by_task, Mapping) else scores_by_task
    strata = [np.asarray(scores, dtype=float).reshape(-1) for scores in tasks]
    strata = [scores for scores in strata if scores.size]
    if not strata:
        return math.nan, math.nan
    generator = np.random.default_rng(seed)
    # (reps, runs of the task) per task, then side by side: (reps, pooled runs).
    resamples = np.concatenate(
        [scores[generator.integers(0, scores.size, size=(reps, scores.size))] for scores in strata],
        axis=1,
    )
    replicates = np.asarray(statistic(resamples, axis=-1), dtype=float)  # (reps,)
    tail = (1.0 - confidence) / 2.0
    low, high = np.quantile(replicates, [tail, 1.0 - tail])
    return float(low), float(high)


def welch_t_test(
    a: Sequence[float] | np.ndarray, b: Sequence[float] | np.ndarray
) -> tuple[float, float, float]:
    """Two-sided Welch's unequal-variance t-test of mean(a) = mean(b): (t, df, p).

    t = (mean_a - mean_b) / sqrt(s_a^2 / n_a + s_b^2 / n_b) with sample
    variances (ddof = 1); df by Welch-Satterthwaite,
    (s_a^2/n_a + s_b^2/n_b)^2 / ((s_a^2/n_a)^2 / (n_a - 1) + (s_b^2/n_b)^2 / (n_b - 1));
    p = 2 * P(T_df <= -|t|).

    Degenerate inputs give (NaN, NaN, NaN), shown as "n/a": fewer than two
    values on a side (no variance to estimate) or both variances zero (the
    statistic is 0/0 or infinite, and with so few seeds identical values say
    more about the metric's resolution than about a difference).
    """
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    if a.size < 2 or b.size < 2:
        return math.nan, math.nan, math.nan
    share_a = a.var(ddof=1) / a.size  # s_a^2 / n_a
    share_b = b.var(ddof=1) / b.size
    pooled = share_a + share_b
    if pooled == 0.0:
        return math.nan, math.nan, math.nan
    t = (a.mean() - b.mean()) / math.sqrt(pooled)
    df = pooled**2 / (share_a**2 / (a.size - 1) + share_b**2 / (b.size - 1))
    p = 2.0 * stdtr(df, -abs(t))
    return float(t), float(df), float(p)


def holm(p_values: Sequence[float]) -> list[float]:
    """Holm's step-down adjusted p-values, in the order given (NaN stays NaN, uncounted).

    One reference compared with m entries is m tests: at a 5% level each, the
    chance of at least one false "significant" grows with m. Holm (1979)
    keeps that family-wise chance at the level: with the m finite p-values
    sorted, p_(1) <= ... <= p_(m), the adjusted value of the i-th is
    max over j <= i of min(1, (m - j + 1) p_(j)); rejecting where it is <= alpha
    is Holm's procedure at alpha. A NaN (a degenerate test) is not one of the m.
    """
    order = sorted(
        (index for index, p in enumerate(p_values) if not math.isnan(p)),
        key=lambda index: p_values[index],
    )
    adjusted = [math.nan] * len(p_values)
    running = 0.0
    for rank, index in enumerate(order):
        running = max(running, min(1.0, (len(order) - rank) * p_values[index]))
        adjusted[index] = running
    return adjusted
