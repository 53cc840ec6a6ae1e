"""SAC-Lagrangian's loss maths (SPEC 4.3), both forms: the targets and the actor loss by hand,
on (B,) and with a member axis, and the gradient flow through the learner's step."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from algos.common.sac_family import actor_loss
from algos.sac_lag import (
    SACLagrangianConfig,
    cost_target,
    lagrangian_actor_loss,
    penalised_target,
)
from tests.algos.by_hand import actor_gradient, hand_batch
from tests.algos.sac_lag_setup import (
    EPS,
    SEPARATE,
    SINGLE,
    make_learner,
    member_batch,
    sac_lag_config,
)


def _noise(members: int, batch_size: int, act_dim: int = 1, seed: int = 0) -> torch.Tensor:
    return torch.randn(members, batch_size, act_dim, generator=torch.Generator().manual_seed(seed))


# -- the loss maths, by hand ----------------------------------------------------------------------


NEXT_Q1 = torch.tensor([5.0, 2.0, 4.0])
NEXT_Q2 = torch.tensor([6.0, 3.0, 1.0])


@pytest.mark.parametrize(
    ("aggregation", "next_values"),
    [("max", [6.0, 3.0, 4.0]), ("min", [5.0, 2.0, 1.0]), ("mean", [5.5, 2.5, 2.5])],
)
def test_cost_target_by_hand_terminated_truncated_and_no_entropy(aggregation, next_values):
    batch = hand_batch()
    target = cost_target(
        batch.cost, batch.done, NEXT_Q1, NEXT_Q2, gamma=0.9, aggregation=aggregation
    )
    expected = [
        0.2,  # terminated: the cost only, no bootstrap
        0.3 + 0.9 * next_values[1],  # truncated: bootstraps through the time limit
        0.0 + 0.9 * next_values[2],
    ]
    np.testing.assert_allclose(target.numpy(), expected, rtol=4 * EPS)
    # The default is the max (SACLagrangianConfig.cost_aggregation), and the
    # function takes no alpha or log pi at all: there is no entropy term to add.
    default = cost_target(batch.cost, batch.done, NEXT_Q1, NEXT_Q2, gamma=0.9)
    np.testing.assert_allclose(default.numpy(), [0.2, 0.3 + 2.7, 3.6], rtol=4 * EPS)
    assert SACLagrangianConfig().cost_aggregation == "max"


def test_penalised_target_by_hand():
    batch = hand_batch()
    next_log_prob = torch.tensor([0.3, -1.0, 0.5])
    gamma, alpha, lam = 0.9, 0.1, 1.2

    def target(lam: float) -> torch.Tensor:
        return penalised_target(
            batch.reward,
            batch.cost,
            batch.done,
            NEXT_Q1,
            NEXT_Q2,
            next_log_prob,
            gamma=gamma,
            alpha=alpha,
            lam=lam,
        )

    expected = [
        1.0 - lam * 0.2,  # terminated: the penalised reward only
        (0.5 - lam * 0.3) + gamma * (2.0 - alpha * -1.0),  # truncated: min 2, entropy bonus
        (-1.0 - lam * 0.0) + gamma * (1.0 - alpha * 0.5),
    ]
    np.testing.assert_allclose(target(lam).numpy(), expected, rtol=8 * EPS)
    # lam = 0 is SAC's target (4.1a) on the reward alone.
    np.testing.assert_allclose(
        target(0.0).numpy(), [1.0, 0.5 + 1.89, -1.0 + 0.855], rtol=8 * EPS
    )


@pytest.mark.parametrize("aggregation", ["max", "min", "mean"])
def test_actor_loss_and_its_gradient_by_hand(aggregation):
    log_prob = torch.tensor([-1.0, 0.5], requires_grad=True)
    q1 = torch.tensor([2.0, 1.0], requires_grad=True)
    q2 = torch.tensor([3.0, 0.0], requires_grad=True)
    cost_q1 = torch.tensor([0.4, 2.0], requires_grad=True)
    cost_q2 = torch.tensor([1.0, 1.0], requires_grad=True)
    alpha, lam = 0.5, 0.3
    loss = lagrangian_actor_loss(
        log_prob, q1, q2, cost_q1, cost_q2, alpha=alpha, lam=lam, aggregation=aggregation
    )
    cost_value = {"max": [1.0, 2.0], "min": [0.4, 1.0], "mean": [0.7, 1.5]}[aggregation]
    # Row 1: 0.5 * -1 - min(2, 3) + 0.3 * agg; row 2: 0.5 * 0.5 - min(1, 0) + 0.3 * agg.
    by_hand = ((-0.5 - 2.0 + lam * cost_value[0]) + (0.25 - 0.0 + lam * cost_value[1])) / 2
    assert loss.item() == pytest.approx(by_hand, rel=8 * EPS)
    loss.backward()
    batch = 2
    # d/d log pi = alpha / B; d/d Q_r^i = -1 / B where Q_r^i is the min of its row.
    np.testing.assert_allclose(log_prob.grad.numpy(), [alpha / batch] * 2)
    np.testing.assert_allclose(q1.grad.numpy(), [-1 / batch, 0.0])
    np.testing.assert_allclose(q2.grad.numpy(), [0.0, -1 / batch])
    # d/d Q_c^i = lam / B times d agg / d Q_c^i.
    share = {
        "max": ([0.0, 1.0], [1.0, 0.0]),
        "min": ([1.0, 0.0], [0.0, 1.0]),
        "mean": ([0.5, 0.5], [0.5, 0.5]),
    }[aggregation]
    np.testing.assert_allclose(cost_q1.grad.numpy(), np.array(share[0]) * lam / batch, rtol=4 * EPS)
    np.testing.assert_allclose(cost_q2.grad.numpy(), np.array(share[1]) * lam / batch, rtol=4 * EPS)
    # lam = 0 is SAC's actor loss (4.1c).
    zero = lagrangian_actor_loss(log_prob, q1, q2, cost_q1, cost_q2, alpha=alpha, lam=0.0)
    assert torch.equal(zero, actor_loss(log_prob, torch.minimum(q1, q2), alpha))


def test_the_loss_functions_take_a_leading_member_axis():
    """(K, B) inputs with alpha (K, 1) and lam (K, 1) or (K,) give, row k, what (B,) inputs
    with member k's alpha and lam give: the targets are elementwise (bit for bit); the actor
    loss is a mean over B (its rounding bound: B ulps of the largest term)."""
    generator = torch.Generator().manual_seed(0)
    members, batch = 3, 9
    reward, cost, next_log_prob, log_prob = torch.randn(4, members, batch, generator=generator)
    done = (torch.rand(members, batch, generator=generator) < 0.3).float()
    q = torch.randn(members, 4, batch, generator=generator)
    alpha, lam = torch.tensor([0.1, 1.0, 2.0]), torch.tensor([0.0, 0.7, 1.5])
    for aggregation in ("min", "mean", "max"):
        targets = cost_target(cost, done, q[:, 2], q[:, 3], gamma=0.9, aggregation=aggregation)
        penalised = penalised_target(
            reward, cost, done, q[:, 0], q[:, 1], next_log_prob,
            gamma=0.9, alpha=alpha[:, None], lam=lam[:, None],
        )  # fmt: skip
        losses = lagrangian_actor_loss(
            log_prob, q[:, 0], q[:, 1], q[:, 2], q[:, 3],
            alpha=alpha[:, None], lam=lam, aggregation=aggregation,
        )  # fmt: skip
        assert targets.shape == penalised.shape == (members, batch) and losses.shape == (members,)
        for k in range(members):
            assert torch.equal(
                targets[k], cost_target(cost[k], done[k], q[k, 2], q[k, 3], gamma=0.9,
                                        aggregation=aggregation),
            )  # fmt: skip
            assert torch.equal(
                penalised[k],
                penalised_target(
                    reward[k], cost[k], done[k], q[k, 0], q[k, 1], next_log_prob[k],
                    gamma=0.9, alpha=alpha[k], lam=lam[k],
                ),
            )  # fmt: skip
            expected = lagrangian_actor_loss(
                log_prob[k], q[k, 0], q[k, 1], q[k, 2], q[k, 3],
                alpha=alpha[k], lam=lam[k], aggregation=aggregation,
            )  # fmt: skip
            scale = float((alpha[k] * log_prob[k]).abs().max() + q[k].abs().max() * (1 + lam[k]))
            assert abs(float(losses[k] - expected)) <= batch * EPS * scale


# -- the learner's losses: gradient flow --------------------------------------------------------


def test_actor_gradient_is_sac_plus_lam_times_the_cost_value():
    learner = make_learner(sac_lag_config(), (0,))
    batch = member_batch((0,))
    noise = _noise(1, 32)
    alpha = torch.tensor([0.2])

    def actor_gradients(loss):
        return actor_gradient(learner.actor, learner.critic, loss)

    def sac_part():
        action, log_prob = learner.actor.sample_with_noise(batch.obs, noise)
        q = learner.critic(batch.obs, action)  # (1, 4, B)
        return actor_loss(log_prob, torch.minimum(q[:, 0], q[:, 1]), alpha[:, None])

    def cost_part():  # by hand: E[max_i Q_c^i(s, a~)]
        action, _ = learner.actor.sample_with_noise(batch.obs, noise)
        q = learner.critic(batch.obs, action)
        return torch.maximum(q[:, 2], q[:, 3]).mean(dim=-1)

    sac_gradient = actor_gradients(sac_part)
    cost_gradient = actor_gradients(cost_part)
    assert cost_gradient.abs().sum() > 0
    for lam in (0.0, 0.37, 1.5):
        gradient = actor_gradients(
            lambda lam=lam: learner.actor_losses(batch.obs, noise, alpha, torch.tensor([lam]))[0]
        )
        # The two parts are summed per sample before the backward sums over the batch:
        # rounding within a few ulps of the batch's summed magnitude.
        scale = float((sac_gradient.abs() + lam * cost_gradient.abs()).max())
        torch.testing.assert_close(
            gradient, sac_gradient + lam * cost_gradient, rtol=0, atol=2 * 32 * EPS * scale
        )


def test_each_critic_loss_reaches_only_its_own_heads():
    members, heads = 2, 4
    learner = make_learner(sac_lag_config(), (0, 1))
    losses = learner.critic_losses(
        member_batch((0, 1)),
        _noise(members, 32),
        torch.tensor([0.2, 0.5]),
        torch.tensor([1.0, 0.3]),
    )
    parameters = list(
        learner.critic.parameters()
    )  # each (K * H, ...): member k's head h at k H + h

    def head_gradients(loss):
        for parameter in [*parameters, *learner.actor.parameters()]:
            parameter.grad = None
        loss.sum().backward(retain_graph=True)
        assert all(parameter.grad is None for parameter in learner.actor.parameters())
        return [parameter.grad.view(members, heads, -1) for parameter in parameters]

    for loss, own in ((losses.reward, slice(0, 2)), (losses.cost, slice(2, 4))):
        other = slice(2, 4) if own.start == 0 else slice(0, 2)
        for grad in head_gradients(loss):
            assert (grad[:, own].abs().sum(dim=-1) > 0).all()
            assert torch.count_nonzero(grad[:, other]) == 0
    assert all(not parameter.requires_grad for parameter in learner.critic_target.parameters())


def test_the_separate_form_reward_critic_ignores_lam_and_the_single_form_uses_it():
    batch, noise, alpha = member_batch((0,)), _noise(1, 32), torch.tensor([0.2])
    for critic, lam_matters in ((SEPARATE, False), (SINGLE, True)):
        learner = make_learner(sac_lag_config(critic=critic), (0,))
        losses = {
            lam: learner.critic_losses(batch, noise, alpha, torch.tensor([lam]))
            for lam in (0.0, 1.5)
        }
        assert torch.equal(losses[0.0].reward, losses[1.5].reward) is not lam_matters
        if critic == SEPARATE:
            assert torch.equal(losses[0.0].cost, losses[1.5].cost)
        else:
            assert losses[0.0].cost is None and learner.critic.heads == 2


