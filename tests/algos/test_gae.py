"""GAE (algos.common.gae) by hand, and the rollout buffer and collector built on it."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch import nn

from algos.common.gae import compute_gae, episode_ends, gae_advantages, next_state_values
from algos.common.networks import ActionScale
from algos.common.policies import GaussianPolicy
from algos.common.rollout_buffer import (
    RolloutBuffer,
    RolloutCollector,
    center,
    minibatch_indices,
    normalize,
)
from algos.common.seeding import torch_generator
from suite.types import EpisodeRecord, Transition

NAN = math.nan

# One rollout of six steps, three episodes (gamma = lambda = 0.5):
#   t0, t1  an episode that terminates at t1 (its bootstrap, NaN, must be ignored)
#   t2, t3  an episode truncated at t3, bootstrapped with V(s_T) = 4
#   t4, t5  an episode the rollout cuts at t5, bootstrapped with V(next_obs) = 2
REWARDS = np.array([1.0, 2.0, 0.0, 1.0, 3.0, 1.0])
VALUES = np.array([0.5, 1.0, 2.0, 1.0, 0.0, 2.0])
BOOTSTRAP = np.array([NAN, NAN, NAN, 4.0, NAN, 2.0])
TERMINATED = np.array([False, True, False, False, False, False])
TRUNCATED = np.array([False, False, False, True, False, False])


def test_gae_by_hand_with_a_termination_a_truncation_and_a_cut():
    # deltas: t0 1 + .5 * 1 - .5 = 1     t1 2 + 0 - 1 = 1 (terminated: no bootstrap)
    #         t2 0 + .5 * 1 - 2 = -1.5   t3 1 + .5 * 4 - 1 = 2 (truncated: V(s_T) = 4)
    #         t4 3 + .5 * 2 - 0 = 4      t5 1 + .5 * 2 - 2 = 0 (cut: V(next_obs) = 2)
    # advantages, backwards with gamma * lambda = 0.25 and no carry across an end:
    #         t5 0, t4 4 + .25 * 0 = 4, t3 2, t2 -1.5 + .25 * 2 = -1, t1 1, t0 1 + .25 * 1 = 1.25
    advantages, returns = compute_gae(
        REWARDS, VALUES, BOOTSTRAP, TERMINATED, TRUNCATED, gamma=0.5, gae_lambda=0.5
    )
    np.testing.assert_allclose(advantages, [1.25, 1.0, -1.0, 2.0, 4.0, 0.0])
    np.testing.assert_allclose(returns, [1.75, 2.0, 1.0, 3.0, 4.0, 2.0])  # A + V


def test_lambda_one_gives_bootstrapped_monte_carlo_returns_and_lambda_zero_td_targets():
    _, returns = compute_gae(
        REWARDS, VALUES, BOOTSTRAP, TERMINATED, TRUNCATED, gamma=0.5, gae_lambda=1.0
    )
    expected = [
        1.0 + 0.5 * 2.0,  # the episode terminates after t1
        2.0,
        0.0 + 0.5 * (1.0 + 0.5 * 4.0),  # truncated: bootstraps with V(s_T) = 4
        1.0 + 0.5 * 4.0,
        3.0 + 0.5 * (1.0 + 0.5 * 2.0),  # cut: bootstraps with V(next_obs) = 2
        1.0 + 0.5 * 2.0,
    ]
    np.testing.assert_allclose(returns, expected)
    _, td_targets = compute_gae(
        REWARDS, VALUES, BOOTSTRAP, TERMINATED, TRUNCATED, gamma=0.5, gae_lambda=0.0
    )
    np.testing.assert_allclose(td_targets, [1.5, 2.0, 0.5, 3.0, 4.0, 2.0])  # r + gamma V(s')


def test_the_helpers_mark_ends_and_next_values():
    ends = episode_ends(TERMINATED, TRUNCATED)
    assert ends.tolist() == [False, True, False, True, False, True]  # the last step is the cut
    next_values = next_state_values(VALUES, BOOTSTRAP, TERMINATED, TRUNCATED)
    np.testing.assert_allclose(next_values, [1.0, 0.0, 1.0, 4.0, 2.0, 2.0])
    advantages = gae_advantages(
        REWARDS, VALUES, next_values, TERMINATED, ends, gamma=0.5, gae_lambda=0.5
    )
    np.testing.assert_allclose(advantages, [1.25, 1.0, -1.0, 2.0, 4.0, 0.0])


def test_a_missing_bootstrap_is_an_error_not_a_zero():
    for missing_at in (3, 5):  # the truncation and the cut need one
        bootstrap = BOOTSTRAP.copy()
        bootstrap[missing_at] = NAN
        with pytest.raises(ValueError, match=f"step\\(s\\) \\[{missing_at}\\]"):
            compute_gae(
                REWARDS, VALUES, bootstrap, TERMINATED, TRUNCATED, gamma=0.5, gae_lambda=0.5
            )
    # A terminated last step needs none.
    advantages, _ = compute_gae([1.0], [0.25], [NAN], [True], [False], gamma=0.9, gae_lambda=0.95)
    np.testing.assert_allclose(advantages, [0.75])


def test_truncation_bootstraps_but_termination_does_not():
    # The same one-step episode, ended two ways, with V(s_T) = 10.
    truncated, _ = compute_gae([1.0], [0.0], [10.0], [False], [True], gamma=0.9, gae_lambda=0.95)
    terminated, _ = compute_gae([1.0], [0.0], [10.0], [True], [False], gamma=0.9, gae_lambda=0.95)
    assert truncated[0] == pytest.approx(1.0 + 0.9 * 10.0) and terminated[0] == pytest.approx(1.0)


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="gamma"):
        compute_gae([1.0], [0.0], [0.0], [True], [False], gamma=1.5, gae_lambda=0.9)
    with pytest.raises(ValueError, match="gae_lambda"):
        compute_gae([1.0], [0.0], [0.0], [True], [False], gamma=0.9, gae_lambda=-0.1)
    with pytest.raises(ValueError, match="shape"):
        episode_ends(np.zeros(3, bool), np.zeros(2, bool))


# -- the rollout buffer -------------------------------------------------------------


def _filled_buffer() -> RolloutBuffer:
    buffer = RolloutBuffer(capacity=6, obs_dim=1, act_dim=1)
    for t in range(6):
        buffer.add(
            obs=np.array([t], np.float32),
            action=np.array([0.1 * t], np.float32),
            reward=REWARDS[t],
            cost=0.5 * REWARDS[t],
            log_prob=-float(t),
            terminated=bool(TERMINATED[t]),
            truncated=bool(TRUNCATED[t]),
            next_obs=np.array([t + 1], np.float32),
        )
    return buffer


def test_buffer_computes_gae_for_reward_and_cost():
    buffer = _filled_buffer()
    assert buffer.full and len(buffer) == 6
    with pytest.raises(ValueError, match="set_values"):
        buffer.compute(gamma=0.5, gae_lambda=0.5)
    buffer.set_values(
        value_reward=VALUES,
        value_cost=0.5 * VALUES,
        bootstrap_value_reward=np.nan_to_num(BOOTSTRAP, nan=123.0),  # ignored where not needed
        bootstrap_value_cost=0.5 * np.nan_to_num(BOOTSTRAP, nan=123.0),
    )
    data = buffer.compute(gamma=0.5, gae_lambda=0.5)
    np.testing.assert_allclose(data.advantage_reward.numpy(), [1.25, 1.0, -1.0, 2.0, 4.0, 0.0])
    np.testing.assert_allclose(data.return_reward.numpy(), [1.75, 2.0, 1.0, 3.0, 4.0, 2.0])
    # Everything halved is GAE of the halved signal.
    np.testing.assert_allclose(data.advantage_cost.numpy(), 0.5 * data.advantage_reward.numpy())
    assert data.obs.shape == (6, 1) and data.action.shape == (6, 1) and len(data) == 6
    assert data.log_prob.dtype == torch.float32
    with pytest.raises(RuntimeError, match="full"):
        buffer.add(
            obs=np.zeros(1),
            action=np.zeros(1),
            reward=0.0,
            cost=0.0,
            log_prob=0.0,
            terminated=False,
            truncated=False,
            next_obs=np.zeros(1),
        )
    buffer.reset()
    assert len(buffer) == 0 and np.isnan(buffer.value_reward).all()


def test_buffer_state_round_trip():
    buffer = _filled_buffer()
    other = RolloutBuffer(capacity=6, obs_dim=1, act_dim=1)
    other.load_state_dict(buffer.state_dict())
    assert len(other) == 6
    for name in ("obs", "action", "reward", "cost", "log_prob", "terminated", "truncated"):
        np.testing.assert_array_equal(getattr(other, name), getattr(buffer, name))
    with pytest.raises(ValueError, match="capacity"):
        RolloutBuffer(capacity=7, obs_dim=1, act_dim=1).load_state_dict(buffer.state_dict())


class _ObsValue(nn.Module):
    """V(s) = 10 * s_0: makes every value traceable to its observation."""

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return 10.0 * obs[:, 0]


def _collector(policy: GaussianPolicy) -> RolloutCollector:
    """A 4-step collector on a 1-D box whose value networks are V(obs) = 10 obs."""
    return RolloutCollector(
        policy=policy,
        value_reward=_ObsValue(),
        value_cost=_ObsValue(),
        action_scale=ActionScale(np.array([-1.0], np.float32), np.array([1.0], np.float32)),
        obs_dim=1,
        rollout_length=4,
        generator=torch_generator(0),
    )


def test_collector_bootstraps_with_the_value_of_next_obs_at_truncation_and_at_the_cut():
    policy = GaussianPolicy(1, 1, hidden=(4,))
    collector = _collector(policy)
    # obs 0.1 -> 0.2 (truncated, next_obs 0.7), then 0.3 -> 0.4 -> 0.5 (cut, next_obs 0.6)
    steps = [(0.1, 0.7, True), (0.3, 0.4, False), (0.4, 0.5, False), (0.5, 0.6, False)]
    for index, (obs, next_obs, truncated) in enumerate(steps):
        obs_array = np.array([obs], np.float32)
        action = collector.act(obs_array)
        assert action.shape == (1,) and -1.0 <= action[0] <= 1.0
        record = EpisodeRecord(0, 1.0, 2.5, 1, 1, False, 0, index + 1)
        collector.observe(
            Transition(
                obs_array, action, 1.0, 0.0, np.array([next_obs], np.float32), False, truncated
            ),
            [record] if truncated else [],
        )
    assert collector.ready and collector.mean_episode_cost() == 2.5
    data = collector.finish(gamma=0.5, gae_lambda=1.0)
    # V = 10 obs; returns with lambda = 1 and the bootstraps V(0.7) = 7 and V(0.6) = 6:
    np.testing.assert_allclose(
        data.return_reward.numpy(),
        [1 + 0.5 * 7, 1 + 0.5 * (1 + 0.5 * (1 + 0.5 * 6)), 1 + 0.5 * (1 + 0.5 * 6), 1 + 0.5 * 6],
        rtol=1e-6,
    )
    np.testing.assert_allclose(data.value_reward.numpy(), [1.0, 3.0, 4.0, 5.0], rtol=1e-6)
    # The stored action is the unclipped sample, and its log-prob the Gaussian's.
    with torch.no_grad():
        log_prob = policy.log_prob(data.obs, data.action)
    np.testing.assert_allclose(data.log_prob.numpy(), log_prob.numpy(), rtol=1e-5)
    collector.reset()
    assert not collector.ready and collector.mean_episode_cost() is None


def test_collector_refuses_an_observe_that_does_not_follow_its_act():
    collector = _collector(GaussianPolicy(1, 1, hidden=(4,)))
    zero = np.zeros(1, np.float32)
    with pytest.raises(RuntimeError, match="act"):
        collector.observe(Transition(zero, zero, 0.0, 0.0, zero, False, False), [])
    collector.act(zero)
    with pytest.raises(RuntimeError, match="observation"):
        collector.observe(Transition(zero + 1, zero, 0.0, 0.0, zero, False, False), [])


# -- advantage transforms and mini-batches -------------------------------------------


def test_normalize_and_center():
    values = torch.tensor([1.0, 2.0, 3.0, 6.0])
    normalized = normalize(values)
    assert normalized.mean().item() == pytest.approx(0.0, abs=1e-6)
    assert normalized.std().item() == pytest.approx(1.0, abs=1e-6)
    np.testing.assert_allclose(center(values).numpy(), [-2.0, -1.0, 0.0, 3.0])
    assert normalize(torch.tensor([5.0])).item() == 0.0


def test_minibatches_cover_every_index_once_in_a_reproducible_order():
    batches = list(minibatch_indices(10, 4, np.random.default_rng(0)))
    assert [len(batch) for batch in batches] == [4, 4, 2]
    assert sorted(np.concatenate(batches).tolist()) == list(range(10))
    again = list(minibatch_indices(10, 4, np.random.default_rng(0)))
    assert all(np.array_equal(a, b) for a, b in zip(batches, again, strict=True))
    assert [len(batch) for batch in minibatch_indices(3, 8, np.random.default_rng(0))] == [3]
