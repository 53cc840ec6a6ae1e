"""DS-AHP-SAC's loss maths (SPEC 4.2): both streams' targets and losses and the actor loss by
hand, member by member; the gradients of the learner's step reach only what they should."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from algos.common.sac_family import aggregate_twin
from algos.ds_ahp_sac.losses import (
    NAVIGATION_HEADS,
    SAFETY_HEADS,
    dual_stream_actor_loss,
    dual_stream_critic_loss,
    navigation_target,
    penalised_reward,
    safety_target,
    single_stream_actor_loss,
    td_errors,
    twin_absolute_error,
    twin_mse,
)
from tests.algos.by_hand import actor_gradient, hand_batch
from tests.algos.ds_ahp_sac_setup import (
    EPS,
    TASK,
    fill,
    make_algorithm,
    stacked_draw,
    train,
)
from tests.probe_envs import ChainEnv

# -- the loss maths, by hand --------------------------------------------------------------


def test_aggregations_compute_what_they_say():
    q1, q2 = torch.tensor([1.0, 5.0, -2.0]), torch.tensor([3.0, 4.0, -2.0])
    assert aggregate_twin(q1, q2, "min").tolist() == [1.0, 4.0, -2.0]
    assert aggregate_twin(q1, q2, "mean").tolist() == [2.0, 4.5, -2.0]
    assert aggregate_twin(q1, q2, "max").tolist() == [3.0, 5.0, -2.0]
    with pytest.raises(ValueError):
        aggregate_twin(q1, q2, "median")


@pytest.mark.parametrize(
    ("aggregation", "next_values"),
    [("min", [5.0, 2.0, 1.0]), ("mean", [5.5, 2.5, 2.5]), ("max", [6.0, 3.0, 4.0])],
)
def test_safety_target_by_hand_with_terminated_and_truncated(aggregation, next_values):
    batch = hand_batch()
    next_q1 = torch.tensor([5.0, 2.0, 4.0])
    next_q2 = torch.tensor([6.0, 3.0, 1.0])
    target = safety_target(
        batch.cost, batch.done, next_q1, next_q2, gamma=0.9, aggregation=aggregation
    )
    expected = [
        0.2,  # terminated: the cost only
        0.3 + 0.9 * next_values[1],  # truncated: bootstraps
        0.0 + 0.9 * next_values[2],
    ]
    np.testing.assert_allclose(target.numpy(), expected, rtol=4 * EPS)


def test_navigation_target_by_hand_has_the_entropy_term_and_the_safety_target_none():
    batch = hand_batch()
    next_q1 = torch.tensor([5.0, 2.0, 4.0])
    next_q2 = torch.tensor([6.0, 3.0, 1.0])
    next_log_prob = torch.tensor([0.3, -1.0, 0.5])
    target = navigation_target(
        batch.reward, batch.done, next_q1, next_q2, next_log_prob, gamma=0.9, alpha=0.1
    )
    np.testing.assert_allclose(
        target.numpy(),
        [1.0, 0.5 + 0.9 * (2.0 - 0.1 * -1.0), -1.0 + 0.9 * (1.0 - 0.1 * 0.5)],
        rtol=8 * EPS,
    )
    # Through the learner: alpha moves L_nav but leaves L_safe exactly as it was.
    algorithm = make_algorithm(ChainEnv())
    fill(algorithm, 64)
    batch, next_noise = stacked_draw(algorithm)
    losses = {
        alpha: algorithm.learner.critic_losses(
            batch, alpha=torch.tensor([alpha]), lam=torch.tensor([0.5]), next_noise=next_noise
        )
        for alpha in (0.0, 10.0)
    }
    assert torch.equal(losses[0.0].safety, losses[10.0].safety)
    assert not torch.allclose(losses[0.0].navigation, losses[10.0].navigation)


def test_critic_loss_is_the_sum_of_the_four_mses():
    q = torch.tensor(
        [
            [1.0, 2.0],  # Q_nav^1
            [0.0, 0.0],  # Q_nav^2
            [0.5, 0.0],  # Q_safe^1
            [1.0, 1.0],  # Q_safe^2
        ]
    )
    nav_y, safe_y = torch.tensor([1.0, 1.0]), torch.tensor([0.0, 0.0])
    total, nav, safe = dual_stream_critic_loss(q, nav_y, safe_y)
    assert nav.item() == pytest.approx((0 + 1) / 2 + (1 + 1) / 2)
    assert safe.item() == pytest.approx((0.25 + 0) / 2 + (1 + 1) / 2)
    assert total.item() == pytest.approx(nav.item() + safe.item())
    weights = torch.tensor([1.0, 0.5])
    assert twin_mse(q[NAVIGATION_HEADS], nav_y, weights).item() == pytest.approx(
        (0 + 0.5 * 1) / 2 + (1 + 0.5 * 1) / 2
    )
    assert penalised_reward(torch.tensor([1.0]), torch.tensor([0.5]), 0.4).item() == pytest.approx(
        0.8
    )


@pytest.mark.parametrize("aggregation", ["min", "mean", "max"])
def test_actor_loss_by_hand_and_its_gradient_in_the_safety_values(aggregation):
    log_prob = torch.tensor([-1.0, 0.5])
    nav_q = torch.tensor([[2.0, 1.0], [3.0, 0.0]])
    safe_q = torch.tensor([[0.4, 2.0], [1.0, 1.0]], requires_grad=True)
    alpha, lam = 0.5, 0.3
    loss = dual_stream_actor_loss(
        log_prob, torch.cat([nav_q, safe_q]), alpha=alpha, lam=lam, aggregation=aggregation
    )
    safety = {"min": [0.4, 1.0], "mean": [0.7, 1.5], "max": [1.0, 2.0]}[aggregation]
    by_hand = ((-0.5 - 2.0 + lam * safety[0]) + (0.25 - 0.0 + lam * safety[1])) / 2
    assert loss.item() == pytest.approx(by_hand)
    # Without the safety term it is SAC's (4.1c) on the navigation twin.
    assert single_stream_actor_loss(log_prob, nav_q, alpha).item() == pytest.approx(
        (-0.5 - 2.0 + 0.25 - 0.0) / 2
    )
    loss.backward()
    # d loss / d Q_safe^i = lam / B times d agg / d Q_safe^i.
    share = {
        "min": ([1.0, 0.0], [0.0, 1.0]),
        "mean": ([0.5, 0.5], [0.5, 0.5]),
        "max": ([0.0, 1.0], [1.0, 0.0]),
    }[aggregation]
    np.testing.assert_allclose(safe_q.grad.numpy(), np.array(share) * lam / 2, rtol=2 * EPS)


def test_td_errors_by_hand():
    q = torch.tensor([[1.0, 3.0], [2.0, 2.0], [0.0, 1.0], [1.0, -1.0]])  # nav, nav, safe, safe
    nav_y, safe_y = torch.tensor([2.0, 2.0]), torch.tensor([0.5, 0.0])
    assert twin_absolute_error(q[:2], nav_y).tolist() == [0.5, 0.5]
    assert td_errors(q, nav_y, safe_y).tolist() == [0.5 + 0.5, 0.5 + 1.0]
    assert td_errors(q[:2], nav_y, None).tolist() == [0.5, 0.5]  # no-ds: |delta| alone


@pytest.mark.parametrize("aggregation", ["min", "mean", "max"])
def test_losses_reduce_over_the_last_axis_member_by_member(aggregation):
    generator = torch.Generator().manual_seed(0)
    members, batch = 3, 7
    cost, log_prob, nav_target, weights = (
        torch.rand(members, batch, generator=generator) for _ in range(4)
    )
    done = (torch.rand(members, batch, generator=generator) < 0.3).float()
    q = torch.randn(members, 4, batch, generator=generator)
    alpha, lam = torch.tensor([0.1, 0.5, 2.0]), torch.tensor([0.0, 0.3, 0.7])
    safe = safety_target(cost, done, q[:, 2], q[:, 3], gamma=0.9, aggregation=aggregation)
    total, nav, safe_loss = dual_stream_critic_loss(q, nav_target, safe, weights)
    actor = dual_stream_actor_loss(
        log_prob, q, alpha=alpha[:, None], lam=lam, aggregation=aggregation
    )
    td = td_errors(q, nav_target, safe)
    assert total.shape == actor.shape == (members,) and td.shape == (members, batch)
    for k in range(members):
        # The same functions on one member's rows give that member's entries, bit for bit.
        assert torch.equal(
            safe[k],
            safety_target(cost[k], done[k], q[k, 2], q[k, 3], gamma=0.9, aggregation=aggregation),
        )
        alone = dual_stream_critic_loss(q[k], nav_target[k], safe[k], weights[k])
        assert all(torch.equal(a[k], b) for a, b in zip((total, nav, safe_loss), alone))
        assert torch.equal(
            actor[k],
            dual_stream_actor_loss(
                log_prob[k], q[k], alpha=alpha[k], lam=lam[k], aggregation=aggregation
            ),
        )
        assert torch.equal(td[k], td_errors(q[k], nav_target[k], safe[k]))


# -- gradient flow through the learner ------------------------------------------------------


def test_each_stream_loss_reaches_only_its_own_heads():
    algorithm = make_algorithm(ChainEnv())
    learner = algorithm.learner
    fill(algorithm, 64)
    batch, next_noise = stacked_draw(algorithm)
    losses = learner.critic_losses(
        batch, alpha=torch.tensor([0.2]), lam=torch.tensor([0.5]), next_noise=next_noise
    )
    assert torch.equal(losses.total, losses.navigation + losses.safety)

    def gradients_after(loss):
        for module in (learner.critic, learner.actor):
            module.zero_grad(set_to_none=True)
        loss.sum().backward(retain_graph=True)
        assert all(parameter.grad is None for parameter in learner.actor.parameters())
        # The fused MLP's leading axis is member * heads + head (K = 1 here).
        return [parameter.grad for parameter in learner.critic.parameters()]

    for loss, own, other in (
        (losses.navigation, NAVIGATION_HEADS, SAFETY_HEADS),
        (losses.safety, SAFETY_HEADS, NAVIGATION_HEADS),
    ):
        for grad in gradients_after(loss):
            assert torch.count_nonzero(grad[other]) == 0
            assert all(grad[head].abs().sum() > 0 for head in range(own.start, own.stop))
    assert all(not parameter.requires_grad for parameter in learner.critic_target.parameters())


def test_actor_gradient_includes_the_safety_term_scaled_by_lam():
    algorithm = make_algorithm(ChainEnv())
    learner = algorithm.learner
    fill(algorithm, 64)
    batch, noise = stacked_draw(algorithm)  # the same a~ every time
    obs, alpha = batch.obs, torch.tensor([0.2])

    def actor_gradients(loss):
        return actor_gradient(learner.actor, learner.critic, loss)

    def sac_part():
        action, log_prob = learner.actor.sample_with_noise(obs, noise)
        return single_stream_actor_loss(log_prob, learner.critic(obs, action), alpha[:, None])

    def safety_part():  # by hand: E[min_i Q_safe^i(s, a~)]
        action, _ = learner.actor.sample_with_noise(obs, noise)
        q = learner.critic(obs, action)
        return torch.minimum(q[:, 2], q[:, 3]).mean(dim=-1)

    sac_gradient = actor_gradients(sac_part)
    safety_gradient = actor_gradients(safety_part)
    assert safety_gradient.abs().sum() > 0
    for lam in (0.0, 0.37, 0.7):
        gradient = actor_gradients(
            lambda lam=lam: learner.actor_losses(
                obs, alpha=alpha, lam=torch.tensor([lam]), noise=noise
            )[0]
        )
        # The two sums differ by rounding only: the standard bound n * eps * magnitude,
        # n the longest reduction (the batch's mean, 32 terms; the layers' width, 32).
        bound = 64 * EPS * (sac_gradient.abs().max() + lam * safety_gradient.abs().max())
        assert (gradient - (sac_gradient + lam * safety_gradient)).abs().max() <= bound


def test_gradient_steps_use_lambda_t_of_the_current_progress():
    env = ChainEnv(length=5, cost=0.5)
    algorithm = make_algorithm(env, task=dataclasses.replace(TASK, episodes=50), warmup_steps=32)
    learner = algorithm.learner
    seen = []  # (p, lam given to the critic, lam given to the actor) per gradient step
    critic_losses, actor_losses = learner.critic_losses, learner.actor_losses

    def record_critic(batch, *, lam, **kwargs):
        seen.append([algorithm.progress(0), float(lam[0])])
        return critic_losses(batch, lam=lam, **kwargs)

    def record_actor(obs, *, lam, **kwargs):
        seen[-1].append(float(lam[0]))
        return actor_losses(obs, lam=lam, **kwargs)

    learner.critic_losses, learner.actor_losses = record_critic, record_actor
    result = train(env, algorithm, episodes=50)
    assert len(seen) == algorithm.member_states[0].gradient_updates
    for p, critic_lam, actor_lam in seen:
        # lam reaches the learner as float32: within half an ulp of lambda_t.
        assert critic_lam == actor_lam == pytest.approx(algorithm.curriculum_lam(p), rel=EPS)
    lams = {lam for _, lam, _ in seen}
    assert {float(np.float32(0.1)), float(np.float32(0.7))} <= lams  # before T1, after T2
    assert any(0.11 < lam < 0.69 for lam in lams)  # on the ramp
    assert result.diagnostics[-1]["lam"] == pytest.approx(0.7)


