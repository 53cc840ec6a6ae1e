"""CVPO's networks (SPEC 4.6): the Cholesky-Gaussian actor, one member's and K stacked;
the critic targets by hand and the target critics' pass against the critics' own forward."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from algos.common.sac_family import MemberBatch
from algos.cvpo import CVPO, CholeskyGaussianActor, CVPOConfig
from algos.cvpo.critics import critic_targets, target_q_values
from algos.cvpo.policy import BatchedCholeskyGaussianActor, sample_actions
from tests.algos.by_hand import hand_batch
from tests.algos.cvpo_setup import ACT_DIM, OBS_DIM, SMALL, TASK, unit_spaces
from tests.states import assert_parameters_equal

FLOAT32_EPS = torch.finfo(torch.float32).eps

# -- the policy --------------------------------------------------------------------------


def test_cholesky_actor_gives_a_valid_gaussian():
    torch.manual_seed(0)
    actor = CholeskyGaussianActor(4, 3, (16,))
    obs = torch.randn((10, 4), generator=torch.Generator().manual_seed(1)) * 50.0
    mean, tril = actor(obs)
    assert mean.shape == (10, 3) and tril.shape == (10, 3, 3)
    assert torch.all(mean.abs() <= 1.0)
    assert torch.equal(tril, torch.tril(tril))
    assert torch.all(tril.diagonal(dim1=-2, dim2=-1) >= actor.min_std)
    # samples have mean mu and covariance L L^T (to within 5 standard errors)
    samples = 200_000
    noise = torch.randn((1, samples, 3), generator=torch.Generator().manual_seed(0))
    drawn = sample_actions(mean[:1], tril[:1], noise)[0].double()  # (samples, 3)
    covariance = (tril[0] @ tril[0].T).double()
    standard_error = covariance.diagonal().sqrt() / math.sqrt(samples)
    assert torch.all((drawn.mean(0) - mean[0].double()).abs() <= 5.0 * standard_error)
    torch.testing.assert_close(torch.cov(drawn.T), covariance, atol=0.02, rtol=0.02)


@pytest.mark.parametrize("hidden", [(16, 16), ()], ids=["mlp", "linear"])
def test_batched_actor_stacks_its_members(hidden):
    """The stacked actor is its members: from_actors, member_actor and the entry-major
    outputs agree (the final policy is a member's actor; tolerances: float32 rounding
    of products done by another kernel)."""
    actors = []
    for seed in (1, 2, 3):
        torch.manual_seed(seed)
        actors.append(CholeskyGaussianActor(5, 3, hidden, "tanh", 1e-3))
    batched = BatchedCholeskyGaussianActor.from_actors(actors)
    obs = torch.randn(3, 7, 5, generator=torch.Generator().manual_seed(0))
    mean, scale_tril = batched(obs)
    entries = batched.entries(obs)
    close = {"rtol": 16 * FLOAT32_EPS, "atol": 16 * FLOAT32_EPS}
    for k, actor in enumerate(actors):
        expected_mean, expected_tril = actor(obs[k])
        torch.testing.assert_close(mean[k], expected_mean, **close)
        torch.testing.assert_close(scale_tril[k], expected_tril, **close)
        torch.testing.assert_close(entries.mean[:, k], mean[k].t(), rtol=0, atol=0)
        torch.testing.assert_close(entries.scale_tril[:, :, k], scale_tril[k].permute(1, 2, 0))
        torch.testing.assert_close(
            entries.log_det[k], torch.diagonal(scale_tril[k], dim1=-2, dim2=-1).log().sum(-1)
        )
        assert_parameters_equal(batched.member_actor(k), actor)


# -- critic targets and the target critics' pass ---------------------------------------------


def test_critic_targets_by_hand_with_terminated_and_truncated():
    batch = MemberBatch.stack([hand_batch()] * 2)  # two members, (K, B)
    next_q_reward = torch.tensor([[5.0, 7.0], [2.0, 4.0], [0.0, 2.0]])  # (B, S') means 6, 3, 1
    next_q_cost = torch.tensor([[1.0, 1.0], [0.5, 1.5], [2.0, 0.0]])  # means 1, 1, 1
    target_reward, target_cost = critic_targets(
        batch.reward,
        batch.cost,
        batch.done,
        torch.stack([next_q_reward, 2.0 * next_q_reward]),
        torch.stack([next_q_cost, next_q_cost]),
        gamma=0.9,
    )
    # terminated: no bootstrap; truncated: bootstraps like an ordinary step
    np.testing.assert_allclose(
        target_reward.numpy(),
        [[1.0, 0.5 + 0.9 * 3.0, -1.0 + 0.9 * 1.0], [1.0, 0.5 + 0.9 * 6.0, -1.0 + 0.9 * 2.0]],
        rtol=1e-6,
    )
    np.testing.assert_allclose(
        target_cost.numpy(), [[0.2, 0.3 + 0.9 * 1.0, 0.0 + 0.9 * 1.0]] * 2, rtol=1e-6
    )


@pytest.mark.parametrize(
    ("activation", "hidden", "aggregation"),
    [("relu", (16, 16), "max"), ("tanh", (8, 8, 8), "mean"), ("relu", (), "min")],
    ids=["relu", "tanh-3-layers", "linear"],
)
def test_target_q_values_are_the_critics_on_clipped_actions(activation, hidden, aggregation):
    """The reorganised pass (obs part once per state, chunks) against the critics' own
    forward on repeated states and clipped actions; a member left out gets zeros."""
    spaces = unit_spaces()
    config = CVPOConfig(**{**SMALL, "critic_hidden": hidden, "activation": activation})
    agent = CVPO(
        **spaces, task=TASK, config=config, rngs=[np.random.default_rng(s) for s in (1, 2, 3)]
    )
    learner = agent.learner
    generator = torch.Generator().manual_seed(0)
    obs = torch.randn(3, 10, OBS_DIM, generator=generator)
    actions = 1.5 * torch.randn(3, 10, 7, ACT_DIM, generator=generator)  # some outside the box
    next_obs = torch.randn(3, 10, OBS_DIM, generator=generator)
    next_actions = torch.randn(3, 10, 2, ACT_DIM, generator=generator)
    values = target_q_values(
        learner.critic_target,
        learner.cost_critic_target,
        [(obs, actions), (next_obs, next_actions)],
        [0, 2],  # member 1 is left out: zeros
        cost_aggregation=aggregation,
        activation=activation,
        chunk_rows=16,  # several chunks, the last one partial
    )
    reductions = {"min": torch.amin, "max": torch.amax, "mean": torch.mean}
    for group, (states, samples) in enumerate([(obs, actions), (next_obs, next_actions)]):
        count = samples.shape[2]
        repeated = states.unsqueeze(2).expand(-1, -1, count, -1).reshape(3, -1, OBS_DIM)
        clipped = samples.clamp(-1.0, 1.0).reshape(3, -1, ACT_DIM)
        with torch.no_grad():
            expected = [
                reductions[reduction](critic(repeated, clipped), dim=1).reshape(3, 10, count)
                for critic, reduction in (
                    (learner.critic_target, "min"),
                    (learner.cost_critic_target, aggregation),
                )
            ]
        for got, want in zip(values[group], expected):
            # float32 sums in another order: a few eps of the magnitude per layer
            tolerance = 256 * FLOAT32_EPS * (1.0 + float(want.abs().max()))
            for k in (0, 2):
                torch.testing.assert_close(got[k], want[k], rtol=0, atol=tolerance)
            assert torch.equal(got[1], torch.zeros_like(got[1]))


