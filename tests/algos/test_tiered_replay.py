"""The tiered AHP replay of DS-AHP-SAC (SPEC 4.2): classification, r30, EMAs, weights, sampling."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from algos.common.ahp import ahp_weights
from algos.common.tiered_replay import (
    TIER_NAMES,
    RewardWindow,
    TieredReplay,
    classify_tier,
    criteria_scores,
    effective_td_ema,
    importance_weights,
    renormalise,
    tier_weights,
)
from algos.ds_ahp_sac import SPEC_COMPARISON_MATRIX
from suite.types import Transition

A, B, C, D = range(4)
U1 = ahp_weights(SPEC_COMPARISON_MATRIX).weights


def _transition(reward: float, cost: float, marker: float = 0.0) -> Transition:
    """A transition whose observation carries ``marker``, to tell rows apart."""
    obs = np.full(2, marker, dtype=np.float32)
    return Transition(obs, np.zeros(1, np.float32), reward, cost, obs, False, False)


def _replay(**overrides) -> TieredReplay:
    settings = {"safety_urgency": U1, "tier_capacity": 100, "reward_window": 2000}
    return TieredReplay(2, 1, **{**settings, **overrides})


def _fill(replay: TieredReplay, counts: dict[int, int]) -> None:
    """Add ``counts[tier]`` transitions straight into each tier's buffer (no classification).

    Each one's observation carries its tier index as the marker.
    """
    reward_cost = {A: (1.0, 0.0), B: (-1.0, 0.0), C: (1.0, 0.5), D: (-1.0, 1.0)}
    for tier, count in counts.items():
        for _ in range(count):
            replay.buffers[tier].add(_transition(*reward_cost[tier], marker=tier))


# -- classification and r30 ----------------------------------------------------------------


def test_classification_at_the_boundaries():
    r30 = 0.25
    assert classify_tier(0.25, 0.0, r30) == A  # r exactly r30 counts as efficient
    assert classify_tier(np.nextafter(0.25, -1.0), 0.0, r30) == B
    assert classify_tier(0.25, 1e-12, r30) == C  # any c > 0 is not safe
    assert classify_tier(np.nextafter(0.25, -1.0), 1e-12, r30) == D
    assert classify_tier(10.0, 0.0, r30) == A and classify_tier(10.0, 1.0, r30) == C
    assert classify_tier(-10.0, 0.0, r30) == B and classify_tier(-10.0, 1.0, r30) == D


def test_r30_is_the_linear_30th_percentile_including_the_incoming_transition():
    replay = _replay()
    # The first transition is its own window: r30 = r, so it is "efficient".
    assert replay.add(_transition(-5.0, 0.0)) == A and replay.r30 == -5.0
    replay = _replay()
    for reward in range(10):  # rewards 0..9
        replay.add(_transition(float(reward), 0.0))
    # The incoming 3.0 joins the window first: sorted 0,1,2,3,3,4,...,9, h = 0.3 * 10 = 3 -> 3.0.
    assert replay.add(_transition(3.0, 0.0)) == A
    assert replay.r30 == 3.0 == np.percentile([*range(10), 3.0], 30)
    # 2.9 joins: sorted 0,1,2,2.9,3,3,...: h = 0.3 * 11 = 3.3 -> 2.9 + 0.3 * 0.1 = 2.93 > 2.9.
    assert replay.add(_transition(2.9, 0.0)) == B
    assert replay.r30 == pytest.approx(2.93)
    # 2.5 with a cost: sorted 0,1,2,2.5,2.9,3,...: h = 0.3 * 12 = 3.6 -> 2.5 + 0.6 * 0.4 = 2.74.
    assert replay.add(_transition(2.5, 0.2)) == D
    assert replay.r30 == pytest.approx(2.74)


def test_the_window_holds_only_the_most_recent_rewards():
    window = RewardWindow(size=5, percentile=30.0)
    for reward in [100.0, 100.0, 100.0, 0.0, 1.0, 2.0, 3.0, 4.0]:
        window.add(reward)
    assert len(window) == 5
    assert sorted(window.values()) == [0.0, 1.0, 2.0, 3.0, 4.0]  # the 100s dropped out
    assert window.value() == pytest.approx(1.2)  # h = 0.3 * 4 = 1.2

    replay = _replay(reward_window=2000)
    for _ in range(2000):
        replay.add(_transition(10.0, 0.0))
    assert replay.add(_transition(0.0, 0.0)) == B  # 1999 tens and one 0: r30 = 10
    for _ in range(2000):
        replay.add(_transition(-10.0, 0.0))  # the tens are all pushed out
    assert replay.r30 == -10.0
    assert replay.add(_transition(0.0, 0.0)) == A


def test_the_window_percentile_matches_numpy_exactly():
    rng = np.random.default_rng(0)
    for size, percentile in [(1, 30.0), (7, 30.0), (50, 30.0), (13, 0.0), (13, 100.0), (20, 62.5)]:
        window, history = RewardWindow(size, percentile), []
        for _ in range(3 * size + 5):
            # Ties (rounded rewards) exercise the removal of the oldest among equals.
            reward = float(np.round(rng.normal(), 1))
            window.add(reward)
            history.append(reward)
            assert window.value() == np.percentile(history[-size:], percentile)
            np.testing.assert_array_equal(window.values(), history[-size:])  # oldest first


def test_each_tier_is_fifo():
    replay = _replay(tier_capacity=3)
    for marker in range(5):
        replay.add(_transition(5.0, 0.0, marker=float(marker)))  # all tier A (r = r30)
    assert list(replay.sizes) == [3, 0, 0, 0]
    stored = sorted(replay.buffers[A].obs[:3, 0].tolist())
    assert stored == [2.0, 3.0, 4.0]  # 0 and 1, the oldest, were overwritten


# -- criteria and W ---------------------------------------------------------------------


def test_u2_defaults_for_unsampled_tiers():
    sampled = np.array([False, False, False, False])
    np.testing.assert_array_equal(effective_td_ema(np.zeros(4), sampled), [1.0, 1.0, 1.0, 1.0])
    sampled = np.array([True, False, True, False])
    ema = np.array([0.2, 99.0, 0.6, 99.0])  # the unsampled entries are ignored
    np.testing.assert_allclose(effective_td_ema(ema, sampled), [0.2, 0.4, 0.6, 0.4])

    replay = _replay()
    _fill(replay, {A: 5, B: 5, C: 5, D: 5})
    replay.update_td_errors(np.array([A, A, C]), np.array([1.0, -3.0, 0.5]))  # |.| is taken
    np.testing.assert_allclose(replay.effective_td_ema(), [2.0, 1.25, 0.5, 1.25])
    replay.update_td_errors(np.array([A, D]), np.array([4.0, 1.0]))
    # A moves by 0.05 towards 4; D's first sample sets it; B takes the mean of A, C, D.
    expected_a = 2.0 + 0.05 * (4.0 - 2.0)
    np.testing.assert_allclose(
        replay.effective_td_ema(), [expected_a, (expected_a + 0.5 + 1.0) / 3, 0.5, 1.0]
    )


def test_criteria_by_hand_and_empty_tiers_get_weight_zero():
    sizes = np.array([10, 0, 40, 50])
    ema = np.array([1.0, 0.0, 3.0, 0.0])
    sampled = np.array([True, False, True, False])
    u1, u2, u3 = criteria_scores(U1, ema, sampled, sizes)
    np.testing.assert_allclose(u1, [U1[0], 0.0, U1[2], U1[3]] / (1.0 - U1[1]))
    np.testing.assert_allclose(u2, [1.0, 0.0, 3.0, 2.0] / np.float64(6.0))  # D defaults to 2
    inverse = np.array([1 / 10, 0.0, 1 / 40, 1 / 50])
    np.testing.assert_allclose(u3, inverse / inverse.sum())
    betas = (0.5, 0.3, 0.2)
    weights = tier_weights(u1, u2, u3, betas, sizes > 0)
    np.testing.assert_allclose(weights, 0.5 * u1 + 0.3 * u2 + 0.2 * u3)
    assert weights[1] == 0.0 and weights.sum() == pytest.approx(1.0)

    assert list(renormalise(np.zeros(4), np.array([True, False, True, True]))) == [
        1 / 3,
        0,
        1 / 3,
        1 / 3,
    ]
    assert list(renormalise(np.ones(4), np.zeros(4, dtype=bool))) == [0.0] * 4


def test_weights_follow_the_beta_schedule_over_progress():
    replay = _replay(weight_interval=1)
    _fill(replay, {A: 10, B: 20, C: 30, D: 40})
    u1, u2, u3 = replay.criteria()
    rng = np.random.default_rng(0)
    for p in (0.0, 0.5, 1.0):
        replay.sample(8, rng, progress=p)
        beta1 = 0.6 + p * (0.2 - 0.6)
        beta3 = 0.1 + p * (0.3 - 0.1)
        assert replay.betas == pytest.approx((beta1, 1 - beta1 - beta3, beta3))
        np.testing.assert_allclose(
            replay.weights, beta1 * u1 + (1 - beta1 - beta3) * u2 + beta3 * u3
        )


def test_w_is_recomputed_every_interval_draws_and_held_in_between():
    replay = _replay(weight_interval=100)
    _fill(replay, {A: 10, B: 10, C: 10, D: 10})
    rng = np.random.default_rng(0)
    replay.sample(4, rng, progress=0.0)  # draw 1 computes W
    first = replay.weights.copy()
    _fill(replay, {D: 60})  # u3 and u1 shift once W is recomputed
    replay.update_td_errors(np.array([D]), np.array([50.0]))
    for _ in range(99):  # draws 2..100 keep it, whatever the progress
        replay.sample(4, rng, progress=1.0)
        np.testing.assert_array_equal(replay.weights, first)
    replay.sample(4, rng, progress=1.0)  # draw 101 recomputes
    expected, _ = replay.compute_weights(1.0)
    np.testing.assert_array_equal(replay.weights, expected)
    assert not np.allclose(replay.weights, first)


def test_static_criteria_freeze_the_betas_at_p0():
    dynamic, static = _replay(weight_interval=1), _replay(weight_interval=1, static_criteria=True)
    for replay in (dynamic, static):
        _fill(replay, {A: 10, B: 20, C: 30, D: 40})
        replay.update_td_errors(np.array([A, B]), np.array([1.0, 1.0]))
    rng = np.random.default_rng(0)
    static.sample(4, rng, progress=0.0)
    at_start = static.weights.copy()
    static.sample(4, rng, progress=0.9)
    dynamic.sample(4, rng, progress=0.9)
    assert static.betas == pytest.approx((0.6, 0.3, 0.1))
    np.testing.assert_array_equal(static.weights, at_start)  # the scores did not change either
    assert not np.allclose(dynamic.weights, static.weights)
    # u2 still follows the data in static-ahp.
    static.update_td_errors(np.array([A]), np.array([30.0]))
    static.sample(4, rng, progress=0.9)
    assert static.weights[A] > at_start[A]


def test_uniform_tiers_give_equal_odds_to_each_non_empty_tier():
    replay = _replay(weighting="uniform-tiers", weight_interval=1)
    _fill(replay, {A: 1, C: 500, D: 3})
    rng = np.random.default_rng(0)
    replay.sample(4, rng, progress=0.3)
    np.testing.assert_allclose(replay.weights, [1 / 3, 0.0, 1 / 3, 1 / 3])
    tiers = np.concatenate([replay.sample(300, rng, progress=0.3).tiers for _ in range(20)])
    counts = np.bincount(tiers, minlength=4)
    assert counts[B] == 0
    assert stats.chisquare(counts[[A, C, D]]).pvalue > 1e-3


# -- sampling --------------------------------------------------------------------------


def test_batch_rows_carry_their_tier():
    replay = _replay()
    _fill(replay, {A: 7, B: 5, C: 3, D: 2})
    drawn = replay.sample(64, np.random.default_rng(1), progress=0.0)
    assert len(drawn.batch) == 64 and drawn.tiers.shape == (64,)
    # The marker in each row's observation is its tier's index.
    np.testing.assert_array_equal(drawn.batch.obs[:, 0].numpy(), drawn.tiers.astype(np.float32))
    assert drawn.weights is None


def test_sampling_proportions_match_w():
    replay = _replay(weight_interval=10_000)
    _fill(replay, {A: 50, B: 20, C: 5, D: 25})
    replay.update_td_errors(np.array([A, B]), np.array([0.3, 2.0]))
    rng = np.random.default_rng(123)
    draws, batch_size = 400, 64
    tiers = np.concatenate(
        [replay.sample(batch_size, rng, progress=0.4).tiers for _ in range(draws)]
    )
    counts = np.bincount(tiers, minlength=4)
    expected = replay.weights * draws * batch_size
    assert np.all(expected > 0)
    assert stats.chisquare(counts, expected).pvalue > 1e-3
    # And each tier within a few binomial standard deviations.
    total = draws * batch_size
    sigma = np.sqrt(total * replay.weights * (1 - replay.weights))
    assert np.all(np.abs(counts - expected) < 5 * sigma)


def test_multinomial_counts_per_batch_are_random():
    replay = _replay()
    _fill(replay, {A: 10, B: 10, C: 10, D: 10})
    rng = np.random.default_rng(0)
    counts = {
        tuple(np.bincount(replay.sample(32, rng, progress=0).tiers, minlength=4)) for _ in range(20)
    }
    assert len(counts) > 5  # not a fixed split of 32 by W


def test_empty_replay_cannot_be_sampled():
    with pytest.raises(ValueError, match="empty"):
        _replay().sample(4, np.random.default_rng(0), progress=0.0)


def test_importance_weights_when_switched_on():
    tiers = np.array([A, A, C, D])
    weights = np.array([0.5, 0.0, 0.25, 0.25])
    sizes = np.array([10, 0, 5, 85])
    total = sizes.sum()
    probability = np.array([0.5 / 10, 0.5 / 10, 0.25 / 5, 0.25 / 85])
    raw = (total * probability) ** -0.7
    np.testing.assert_allclose(importance_weights(tiers, weights, sizes, 0.7), raw / raw.max())
    # Sampling that matches uniform replay (W_k proportional to n_k) needs no correction.
    uniform = importance_weights(tiers, sizes / total, sizes, 1.0)
    np.testing.assert_allclose(uniform, np.ones(4))

    replay = _replay(use_importance_weights=True, importance_exponent=1.0)
    _fill(replay, {A: 10, B: 10, C: 10, D: 70})
    drawn = replay.sample(256, np.random.default_rng(0), progress=0.0)
    assert drawn.weights is not None and drawn.weights.shape == (256,)
    assert float(drawn.weights.max()) == pytest.approx(1.0)
    expected = importance_weights(drawn.tiers, replay.weights, replay.sizes, 1.0)
    np.testing.assert_allclose(drawn.weights.numpy(), expected, rtol=1e-6)
    # Rows of a tier sampled above its share of the data are down-weighted.
    per_tier = {
        tier: float(drawn.weights[drawn.tiers == tier][0]) for tier in np.unique(drawn.tiers)
    }
    share = replay.weights / (replay.sizes / replay.sizes.sum())
    assert (per_tier[A] < per_tier[D]) == (share[A] > share[D])


def test_diagnostics_and_state_round_trip():
    replay = _replay(weight_interval=3)
    for index in range(50):
        replay.add(_transition(float(index % 7), float(index % 3 == 0) * 0.5, marker=index))
    rng = np.random.default_rng(0)
    for _ in range(4):
        drawn = replay.sample(16, rng, progress=0.2)
        replay.update_td_errors(drawn.tiers, np.arange(16, dtype=np.float64))
    values = replay.diagnostics()
    expected_keys = {"beta1", "beta2", "beta3", "r30"} | {
        f"{prefix}_{name}" for prefix in ("W", "size", "td_ema") for name in TIER_NAMES
    }
    assert set(values) == expected_keys
    assert sum(values[f"size_{name}"] for name in TIER_NAMES) == 50

    restored = _replay(weight_interval=3)
    restored.load_state_dict(replay.state_dict())
    assert restored.diagnostics() == values
    rng_a, rng_b = np.random.default_rng(5), np.random.default_rng(5)
    for _ in range(5):
        first, second = (
            replay.sample(16, rng_a, progress=0.5),
            restored.sample(16, rng_b, progress=0.5),
        )
        np.testing.assert_array_equal(first.tiers, second.tiers)
        np.testing.assert_array_equal(first.batch.obs.numpy(), second.batch.obs.numpy())
    for name in ("r30", "draws"):
        assert getattr(replay, name) == getattr(restored, name)
    np.testing.assert_array_equal(replay.reward_window.values(), restored.reward_window.values())
