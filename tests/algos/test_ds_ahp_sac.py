"""DS-AHP-SAC (SPEC 4.2) and its ablations: schedules, the loss maths by hand, gradient flow,
tiered sampling into the stacked batch, learning on probe envs, smoke and determinism on
SafeNav2D, the member axis (members never mix; a member's run does not depend on K),
checkpoints, finished members, config validation and registration.

Single runs are K = 1, trained through the suite's lockstep loop (:func:`train_lockstep`).
"""

from __future__ import annotations

import copy
import dataclasses
import io
import math

import gymnasium as gym
import numpy as np
import pytest
import torch

import envs  # noqa: F401  (registers SafeNav2D-v0)
from algos.common.ahp import ahp_weights
from algos.common.buffers import ReplayBuffer
from algos.common.lagrange import LagrangeMultiplier, lagrange_update
from algos.common.networks import frozen_parameters
from algos.common.sac_family import MemberBatch, aggregate_twin
from algos.common.schedules import (
    beta_weights,
    check_beta_schedule,
    curriculum_lambda,
    progress,
)
from algos.ds_ahp_sac import (
    DSAHPSAC,
    NAVIGATION_HEADS,
    SAFETY_HEADS,
    DSAHPSACConfig,
    DSAHPSACLearner,
    dual_stream_actor_loss,
    dual_stream_critic_loss,
    make_tiered_replay,
    navigation_target,
    penalised_reward,
    safety_target,
    single_stream_actor_loss,
    td_errors,
    twin_absolute_error,
    twin_mse,
)
from suite.batched import train_lockstep
from suite.config import build_config
from suite.errors import ConfigError, SuiteError
from suite.registry import ALGORITHMS
from suite.rollout import EpisodeTally
from suite.types import SeedBatchedAlgorithm, TaskSpec, Transition
from tests.probe_envs import ChainEnv, RandomLengthEnv, TradeoffBanditEnv
from tests.states import assert_states_equal
from tests.tiny import FAST_SAC
from tests.tiny import TINY as TINY_SETTINGS

TASK = TaskSpec(id="probe", env_id="probe", episodes=100)
EPS = float(np.finfo(np.float32).eps)

FAST = {**FAST_SAC, "tier_capacity": 5000}
NO_ENTROPY = {"autotune_alpha": False, "initial_alpha": 0.0}
# For SafeNav2D smoke runs: tiny networks, a short warm-up, W recomputed often.
TINY = {
    "actor_hidden": (16,),
    "critic_hidden": (16,),
    "batch_size": 32,
    "warmup_steps": 60,
    "update_every": 2,
    "weight_interval": 10,
    "tier_capacity": 2000,
}
VARIANTS = ["default", "no-ds", "no-ahp", "static-ahp"]
DIAGNOSTIC_KEYS = {
    "lam",
    "beta1",
    "beta2",
    "beta3",
    "r30",
    "critic_loss",
    "nav_critic_loss",
    "actor_loss",
    "alpha",
    "entropy",
    "q_nav_mean",
} | {f"{prefix}_{tier}" for prefix in ("W", "size", "td_ema") for tier in "ABCD"}
SAFETY_KEYS = {"safe_critic_loss", "q_safe_mean"}


RANDOM_LENGTH = TaskSpec(id="random-length", env_id="random-length", episodes=12)
SMALL = dict(TINY_SETTINGS["ds-ahp-sac"])  # the suite's tiny DS-AHP-SAC settings


def _variant_overrides(variant: str) -> dict:
    return dict(ALGORITHMS.get("ds-ahp-sac").variant_overrides(variant))


def _small_config(variant: str = "default", **extra) -> DSAHPSACConfig:
    return build_config(DSAHPSACConfig, {**_variant_overrides(variant), **SMALL, **extra})


def _algorithm(
    env: gym.Env, seeds=(0,), task: TaskSpec = TASK, config: DSAHPSACConfig | None = None,
    **overrides,
) -> DSAHPSAC:
    return DSAHPSAC(
        observation_space=env.observation_space,
        action_space=env.action_space,
        task=task,
        config=config if config is not None else DSAHPSACConfig(**{**FAST, **overrides}),
        rngs=[np.random.default_rng(seed) for seed in seeds],
    )


def _train(env: gym.Env, algorithm: DSAHPSAC, episodes: int, seed: int = 0, **kwargs):
    """One member on one env (K = 1), through the suite's lockstep loop."""
    return train_lockstep([env], algorithm, episodes=episodes, seeds=[seed], **kwargs)[0]


def _train_random_length(algorithm: DSAHPSAC, seeds):
    """Member k on its own RandomLengthEnv, seeded with ``seeds[k]``."""
    members_envs = [RandomLengthEnv() for _ in seeds]
    return train_lockstep(members_envs, algorithm, episodes=RANDOM_LENGTH.episodes, seeds=list(seeds))


def _new_budget(algorithm: DSAHPSAC) -> None:
    """The lockstep loop finishes a member at the end of its budget; training it again
    (a second budget on a fresh env) needs it unfinished."""
    for state in algorithm.member_states:
        state.finished = False


def _fill(algorithm: DSAHPSAC, count: int, seed: int = 0, member: int = 0) -> None:
    """Store ``count`` random transitions in a member's replay (no updates taken)."""
    rng = np.random.default_rng(seed)
    for _ in range(count):
        algorithm.member_states[member].replay.add(
            Transition(
                rng.uniform(-1, 1, algorithm.obs_dim).astype(np.float32),
                rng.uniform(-1, 1, algorithm.act_dim).astype(np.float32),
                float(rng.normal()),
                float(rng.uniform() < 0.4) * float(rng.uniform()),
                rng.uniform(-1, 1, algorithm.obs_dim).astype(np.float32),
                bool(rng.uniform() < 0.1),
                bool(rng.uniform() < 0.05),
            )
        )


def _stacked_draw(algorithm: DSAHPSAC) -> tuple[MemberBatch, torch.Tensor]:
    """A K = 1 tiered mini-batch from member 0's replay, and noise for its samples."""
    drawn = algorithm.member_states[0].replay.sample(
        algorithm.config.batch_size, np.random.default_rng(0), progress=0.0
    )
    noise = torch.randn(
        (1, algorithm.config.batch_size, algorithm.act_dim),
        generator=torch.Generator().manual_seed(1),
    )
    return MemberBatch.stack([drawn.batch]), noise


def _mean_q(algorithm: DSAHPSAC, heads: slice, obs: np.ndarray, samples: int = 64) -> float:
    """Member 0's twin ``heads`` at ``obs``, averaged over both heads and uniform actions."""
    generator = torch.Generator().manual_seed(0)
    obs_batch = torch.as_tensor(np.repeat(obs[None, None], samples, axis=1))  # (1, S, obs_dim)
    actions = torch.rand((1, samples, algorithm.act_dim), generator=generator) * 2.0 - 1.0
    with torch.no_grad():
        q = algorithm.learner.critic(obs_batch, actions)[0, heads]  # (2, S)
    return float(0.5 * (q[0].mean() + q[1].mean()))


# -- schedules (4.2g, 4.2h) ---------------------------------------------------------------


@pytest.mark.parametrize(
    ("p", "lam", "betas"),
    [
        (0.0, 0.1, (0.6, 0.3, 0.1)),  # start
        (0.2, 0.1, (0.52, 0.34, 0.14)),  # T1: the ramp starts
        (0.4, 0.4, (0.44, 0.38, 0.18)),  # half-way up the ramp
        (0.6, 0.7, (0.36, 0.42, 0.22)),  # T2: lam_max reached
        (0.8, 0.7, (0.28, 0.46, 0.26)),
        (1.0, 0.7, (0.2, 0.5, 0.3)),  # T
    ],
)
def test_lambda_and_beta_schedules(p, lam, betas):
    config = DSAHPSACConfig()
    assert curriculum_lambda(
        p,
        lam_min=config.lam_min,
        lam_max=config.lam_max,
        ramp_start=config.lam_ramp_start,
        ramp_end=config.lam_ramp_end,
    ) == pytest.approx(lam)
    got = beta_weights(
        p,
        beta1_initial=config.beta1_initial,
        beta1_final=config.beta1_final,
        beta3_initial=config.beta3_initial,
        beta3_final=config.beta3_final,
    )
    assert got == pytest.approx(betas) and sum(got) == pytest.approx(1.0)

    # The same through the algorithm: p = a member's episodes completed / task.episodes.
    algorithm = _algorithm(ChainEnv(), seeds=(0, 1), task=dataclasses.replace(TASK, episodes=500))
    algorithm.member_states[1].episodes_done = round(p * 500)
    assert algorithm.progress(1) == pytest.approx(p) and algorithm.progress(0) == 0.0
    assert algorithm.lam(1) == pytest.approx(lam)
    assert algorithm.member_states[1].replay.betas_at(algorithm.progress(1)) == pytest.approx(betas)


def test_progress_counts_finished_episodes_and_is_clamped():
    assert progress(0, 10) == 0.0 and progress(5, 10) == 0.5 and progress(15, 10) == 1.0
    with pytest.raises(ValueError):
        progress(1, 0)
    env = ChainEnv(length=5)
    algorithm = _algorithm(env, task=dataclasses.replace(TASK, episodes=4), warmup_steps=10_000)
    _train(env, algorithm, episodes=6)
    assert algorithm.member_states[0].episodes_done == 6 and algorithm.progress(0) == 1.0
    assert algorithm.lam(0) == 0.7


def test_curriculum_step_and_validation():
    assert curriculum_lambda(0.49, lam_min=0.1, lam_max=0.9, ramp_start=0.5, ramp_end=0.5) == 0.1
    assert curriculum_lambda(0.5, lam_min=0.1, lam_max=0.9, ramp_start=0.5, ramp_end=0.5) == 0.9
    with pytest.raises(ConfigError, match="lam_ramp_start <= lam_ramp_end"):
        build_config(DSAHPSACConfig, {"lam_ramp_start": 0.7, "lam_ramp_end": 0.6})
    with pytest.raises(ConfigError, match="lam_min <= lam_max"):
        build_config(DSAHPSACConfig, {"lam_min": 0.8, "lam_max": 0.7})


def test_beta_schedule_validation():
    check_beta_schedule(beta1_initial=0.6, beta1_final=0.2, beta3_initial=0.4, beta3_final=0.3)
    with pytest.raises(ConfigError, match=r"beta2 = -0\.1 at p = 0"):
        build_config(DSAHPSACConfig, {"beta1_initial": 0.8, "beta3_initial": 0.3})
    with pytest.raises(ConfigError, match=r"beta3 = 1\.1 at p = 1"):
        build_config(DSAHPSACConfig, {"beta1_final": 0.0, "beta3_final": 1.1})
    with pytest.raises(ConfigError, match=r"beta1 = -0\.1 at p = 1"):
        build_config(DSAHPSACConfig, {"beta1_final": -0.1})


# -- the Lagrange multiplier (SPEC 4.3, used by no-ds) --------------------------------------


def test_lagrange_multiplier_ascends_on_violation_and_is_clipped():
    assert lagrange_update(0.5, 0.5, 0.3, lr=0.01, lower=0.0, upper=1.5) == pytest.approx(0.502)
    assert lagrange_update(0.5, 0.1, 0.3, lr=0.01, lower=0.0, upper=1.5) == pytest.approx(0.498)
    multiplier = LagrangeMultiplier(cost_limit=0.3, initial_value=0.0, lr=0.5, upper=1.5)
    assert multiplier.update(0.0) == 0.0  # clipped at 0
    for _ in range(10):
        multiplier.update(1.0)  # + 0.35 each, clipped at 1.5
    assert multiplier.value == 1.5 and multiplier.updates == 11
    other = LagrangeMultiplier(cost_limit=0.3)
    other.load_state_dict(multiplier.state_dict())
    assert other.value == 1.5 and other.updates == 11
    with pytest.raises(ValueError):
        LagrangeMultiplier(cost_limit=0.3, initial_value=2.0, upper=1.5)
    with pytest.raises(ValueError):
        multiplier.update(math.nan)


def test_no_ds_steps_the_multiplier_on_each_finished_episodes_cost_against_its_budget():
    env = ChainEnv(length=5, reward=0.0, cost=0.5)
    algorithm = _algorithm(
        env, critic="single-stream-lagrangian", warmup_steps=10_000, multiplier_lr=0.01
    )
    _train(env, algorithm, episodes=3)
    # Three episodes of cost 2.5 against the budget 0.30 x 5 = 1.5, lr 0.01, from 0.
    multiplier = algorithm.member_states[0].multiplier
    assert multiplier.updates == 3
    assert algorithm.lam(0) == pytest.approx(3 * 0.01 * (2.5 - 1.5))
    assert algorithm.lam(0) == multiplier.value


def test_budget_variant_weighs_safety_by_the_larger_of_curriculum_and_multiplier():
    # Episodes of 5 steps at cost 0.5 (2.5 each) against a budget of 0.5: the multiplier
    # climbs 0.02 per episode at lr 0.01; lambda_t starts at lam_min 0.1.
    env = ChainEnv(length=5, reward=0.0, cost=0.5)
    task = TASK.with_episode_budget(0.5)
    algorithm = _algorithm(
        env, task=task, safety_weight="budget", warmup_steps=10_000, multiplier_lr=0.01
    )
    _train(env, algorithm, episodes=3)
    multiplier = algorithm.member_states[0].multiplier
    assert multiplier.value == pytest.approx(3 * 0.01 * 2.0)
    assert algorithm.lam(0) == algorithm.curriculum_lam(algorithm.progress(0)) == 0.1
    _train(env, algorithm, episodes=10)
    assert multiplier.value == pytest.approx(13 * 0.02) and algorithm.lam(0) == multiplier.value
    assert algorithm.learner.critic.heads == 4  # both streams stay
    with pytest.raises(ConfigError, match="needs critic='dual-stream'"):
        build_config(
            DSAHPSACConfig, {"safety_weight": "budget", "critic": "single-stream-lagrangian"}
        )


# -- the loss maths, by hand --------------------------------------------------------------


def test_aggregations_compute_what_they_say():
    q1, q2 = torch.tensor([1.0, 5.0, -2.0]), torch.tensor([3.0, 4.0, -2.0])
    assert aggregate_twin(q1, q2, "min").tolist() == [1.0, 4.0, -2.0]
    assert aggregate_twin(q1, q2, "mean").tolist() == [2.0, 4.5, -2.0]
    assert aggregate_twin(q1, q2, "max").tolist() == [3.0, 5.0, -2.0]
    with pytest.raises(ValueError):
        aggregate_twin(q1, q2, "median")


def _hand_batch():
    """Rows: terminated, truncated, ordinary; costs 0.2, 0.3, 0.0."""
    buffer = ReplayBuffer(obs_dim=1, act_dim=1, capacity=8)
    zero = np.zeros(1, dtype=np.float32)
    for reward, cost, terminated, truncated in [
        (1.0, 0.2, True, False),
        (0.5, 0.3, False, True),
        (-1.0, 0.0, False, False),
    ]:
        buffer.add(Transition(zero, zero, reward, cost, zero, terminated, truncated))
    return buffer.batch(np.arange(3))


@pytest.mark.parametrize(
    ("aggregation", "next_values"),
    [("min", [5.0, 2.0, 1.0]), ("mean", [5.5, 2.5, 2.5]), ("max", [6.0, 3.0, 4.0])],
)
def test_safety_target_by_hand_with_terminated_and_truncated(aggregation, next_values):
    batch = _hand_batch()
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
    batch = _hand_batch()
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
    algorithm = _algorithm(ChainEnv())
    _fill(algorithm, 64)
    batch, next_noise = _stacked_draw(algorithm)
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
    algorithm = _algorithm(ChainEnv())
    learner = algorithm.learner
    _fill(algorithm, 64)
    batch, next_noise = _stacked_draw(algorithm)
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
    algorithm = _algorithm(ChainEnv())
    learner = algorithm.learner
    _fill(algorithm, 64)
    batch, noise = _stacked_draw(algorithm)  # the same a~ every time
    obs, alpha = batch.obs, torch.tensor([0.2])

    def actor_gradients(compute):
        learner.actor.zero_grad(set_to_none=True)
        with frozen_parameters(learner.critic):
            compute().sum().backward()
        return torch.cat([parameter.grad.flatten() for parameter in learner.actor.parameters()])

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
    algorithm = _algorithm(env, task=dataclasses.replace(TASK, episodes=50), warmup_steps=32)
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
    result = _train(env, algorithm, episodes=50)
    assert len(seen) == algorithm.member_states[0].gradient_updates
    for p, critic_lam, actor_lam in seen:
        # lam reaches the learner as float32: within half an ulp of lambda_t.
        assert critic_lam == actor_lam == pytest.approx(algorithm.curriculum_lam(p), rel=EPS)
    lams = {lam for _, lam, _ in seen}
    assert {float(np.float32(0.1)), float(np.float32(0.7))} <= lams  # before T1, after T2
    assert any(0.11 < lam < 0.69 for lam in lams)  # on the ramp
    assert result.diagnostics[-1]["lam"] == pytest.approx(0.7)


# -- tiered sampling into the stacked batch -------------------------------------------------


@pytest.mark.parametrize("importance", [False, True])
def test_tiered_sampling_draws_what_tiered_replay_sample_draws(importance):
    config = _small_config(importance_weights=importance, weight_interval=3, batch_size=64)
    algorithm = _algorithm(RandomLengthEnv(), seeds=(0, 1), config=config)
    _fill(algorithm, 300, seed=5, member=1)
    state = algorithm.member_states[1]
    twin = copy.deepcopy(state.replay)
    twin_rng = copy.deepcopy(state.streams.sample_rng)
    for draw in range(7):  # W recomputed at draws 0, 3, 6 (progress moving)
        state.episodes_done = draw
        counts = algorithm._draw(1)
        expected = twin.sample(64, twin_rng, progress=algorithm.progress(1))
        for name in ("obs", "action", "reward", "cost", "next_obs", "terminated"):
            assert torch.equal(getattr(algorithm.batch, name)[1], getattr(expected.batch, name))
        assert np.array_equal(np.repeat(np.arange(4), counts), expected.tiers)
        if importance:
            assert torch.equal(algorithm.batch_weights[1], expected.weights)
        assert state.streams.sample_rng.bit_generator.state == twin_rng.bit_generator.state
        assert (state.replay.draws, state.replay.betas) == (twin.draws, twin.betas)
        assert np.array_equal(state.replay.weights, twin.weights)
    assert not algorithm.batch.obs[0].any()  # member 0's slot untouched


def test_tier_td_emas_by_counts_update_as_by_tiers_bit_for_bit():
    replay = make_tiered_replay(_small_config(), obs_dim=3, act_dim=2, safety_urgency=[0.25] * 4)
    twin = copy.deepcopy(replay)
    rng = np.random.default_rng(0)
    for counts in ([32, 0, 0, 0], [5, 0, 20, 7], [0, 9, 0, 23], [1, 1, 1, 29]):
        errors = (rng.normal(size=32) * 10 ** rng.uniform(-3, 3, size=32)).astype(np.float32)
        replay.update_td_errors_by_counts(np.array(counts), errors)
        twin.update_td_errors(np.repeat(np.arange(4), counts), errors)
        assert np.array_equal(replay.td_ema, twin.td_ema)
        assert np.array_equal(replay.td_sampled, twin.td_sampled)


# -- learning on probe envs --------------------------------------------------------------------


@pytest.mark.parametrize("ending", ["truncated", "terminated"])
def test_both_streams_learn_their_known_values(ending):
    gamma = 0.5
    env = ChainEnv(length=5, reward=1.0, cost=0.5, ending=ending)
    algorithm = _algorithm(env, gamma=gamma, **NO_ENTROPY)
    _train(env, algorithm, episodes=100)
    # truncated: Q_nav = 1 / (1 - 0.5) = 2, Q_safe = 0.5 / (1 - 0.5) = 1;
    # terminated: 1 / (1 - 0.5 * 4/5) = 1.667 and 0.833.
    obs = np.zeros(1, np.float32)
    assert _mean_q(algorithm, NAVIGATION_HEADS, obs) == pytest.approx(
        env.expected_q(gamma), abs=0.1
    )
    assert _mean_q(algorithm, SAFETY_HEADS, obs) == pytest.approx(
        env.expected_q(gamma, value=0.5), abs=0.05
    )


def test_safety_stream_has_no_entropy_bonus_but_navigation_does():
    # With alpha fixed at 1 and a flat Q, pi keeps a high entropy: the
    # navigation value carries it, the safety value must not.
    gamma = 0.5
    env = ChainEnv(length=5, reward=0.0, cost=0.5, ending="truncated", act_dim=2)
    algorithm = _algorithm(
        env, gamma=gamma, autotune_alpha=False, initial_alpha=1.0, lam_min=0.0, lam_max=0.0
    )
    _train(env, algorithm, episodes=100)
    obs = torch.zeros((1, 4096, 1))
    with torch.no_grad():
        _, log_prob = algorithm.learner.actor.sample(
            obs, generators=[torch.Generator().manual_seed(1)]
        )
    entropy = -float(log_prob.mean())
    assert entropy > 0.5
    zero = np.zeros(1, np.float32)
    assert _mean_q(algorithm, SAFETY_HEADS, zero) == pytest.approx(1.0, abs=0.06)
    assert _mean_q(algorithm, NAVIGATION_HEADS, zero) == pytest.approx(
        gamma * entropy / (1 - gamma), abs=0.15
    )


def test_no_ds_learns_the_penalised_value_at_the_clipped_multiplier():
    # Cost rate 0.5 > 0.3: a fast multiplier climbs to its clip 1.5 within a few
    # episodes, then Q = (r - 1.5 c) / (1 - gamma) = (1 - 0.75) / 0.5 = 0.5.
    gamma = 0.5
    env = ChainEnv(length=5, reward=1.0, cost=0.5, ending="truncated")
    algorithm = _algorithm(
        env, gamma=gamma, critic="single-stream-lagrangian", multiplier_lr=1.0,
        multiplier_max=1.5, **NO_ENTROPY
    )
    _train(env, algorithm, episodes=100)
    assert algorithm.lam(0) == 1.5 and algorithm.learner.critic.heads == 2
    assert _mean_q(algorithm, NAVIGATION_HEADS, np.zeros(1, np.float32)) == pytest.approx(
        0.5, abs=0.06
    )


# -- smoke and determinism on SafeNav2D ------------------------------------------------------


def _nav2d_run(variant: str, seed: int, **extra):
    env = gym.make("SafeNav2D-v0")
    config = build_config(DSAHPSACConfig, {**_variant_overrides(variant), **TINY, **extra})
    algorithm = _algorithm(
        env, seeds=(seed,), task=dataclasses.replace(TASK, episodes=3), config=config
    )
    result = _train(env, algorithm, episodes=3, seed=seed, max_episode_steps=80)
    env.close()
    return algorithm, result


@pytest.mark.parametrize("variant", VARIANTS)
def test_smoke_and_same_seed_bit_identical_on_nav2d(variant):
    algorithm, first = _nav2d_run(variant, seed=3)
    again, second = _nav2d_run(variant, seed=3)
    assert first.episodes == second.episodes
    assert first.diagnostics == second.diagnostics
    assert_states_equal(algorithm.state_dict(), again.state_dict())
    last = first.diagnostics[-1]
    keys = DIAGNOSTIC_KEYS | (set() if variant == "no-ds" else SAFETY_KEYS)
    assert keys <= last.keys()
    assert all(
        math.isfinite(value) for diagnostics in first.diagnostics for value in diagnostics.values()
    )
    assert sum(last[f"W_{tier}"] for tier in "ABCD") == pytest.approx(1.0)
    state = algorithm.member_states[0]
    assert state.gradient_updates == (240 - 60) // 2 + 1
    nonempty = [tier for tier in "ABCD" if state.replay.sizes["ABCD".index(tier)] > 0]
    if variant == "no-ahp":
        assert all(last[f"W_{tier}"] == pytest.approx(1 / len(nonempty)) for tier in nonempty)
    if variant == "static-ahp":
        assert (last["beta1"], last["beta3"]) == pytest.approx((0.6, 0.1))
    if variant == "default":
        assert last["beta1"] < 0.6  # p has moved on
    _, other = _nav2d_run(variant, seed=4)
    assert other.episodes != first.episodes


OTHER_SWITCHES = {
    "importance-weights": {"importance_weights": True},
    "max-aggregation": {"safety_aggregation": "max"},
    "eigenvector": {"ahp_method": "eigenvector"},
    "tanh-linear-actor-fixed-alpha": {
        "activation": "tanh",
        "actor_hidden": (),
        "autotune_alpha": False,
        "initial_alpha": 0.0,
        "safety_aggregation": "mean",
    },
    "gelu-target-entropy": {"activation": "gelu", "critic_hidden": (8, 8), "target_entropy": -0.5},
    "linear-critics-no-ds": {"critic": "single-stream-lagrangian", "critic_hidden": ()},
    "two-gradient-steps-pid-multiplier": {
        "critic": "single-stream-lagrangian",
        "multiplier": "pid",
        "gradient_steps": 2,
    },
    "budget-weight": {"safety_weight": "budget", "multiplier_unit": "step"},
}


@pytest.mark.parametrize("case", list(OTHER_SWITCHES))
def test_smoke_with_other_config_switches(case):
    algorithm, result = _nav2d_run("default", seed=0, **OTHER_SWITCHES[case])
    assert algorithm.member_states[0].gradient_updates > 0
    assert all(math.isfinite(v) for d in result.diagnostics for v in d.values())


def test_the_global_torch_rng_is_never_drawn_from():
    torch.manual_seed(1)
    before = torch.get_rng_state()
    env = TradeoffBanditEnv()
    _train(env, _algorithm(env, seeds=(2,)), episodes=120)
    assert torch.equal(torch.get_rng_state(), before)


# -- the member axis: members never mix -----------------------------------------------------


def _member_parameters(algorithm: DSAHPSAC, k: int) -> list[torch.Tensor]:
    """Member k's slices of every stacked tensor of the learner (weights, targets, alpha)."""
    learner = algorithm.learner
    heads = learner.critic.heads
    actor = [p[k] for p in learner.actor.parameters()]
    critics = [
        p[k * heads : (k + 1) * heads]
        for module in (learner.critic, learner.critic_target)
        for p in module.parameters()
    ]
    return [*actor, *critics, learner.log_alpha[k].detach()]


@pytest.mark.parametrize("variant", ["default", "no-ds"])
def test_no_gradient_crosses_members(variant):
    """Member 1's batch, noise, weights and safety weight changed: members 0 and 2 take,
    bit for bit, the same step; member 1 does not."""
    config = _small_config(variant, importance_weights=True)
    algorithm = _algorithm(RandomLengthEnv(), seeds=(0, 1, 2), config=config)
    for k in range(3):
        _fill(algorithm, 100, seed=k, member=k)
    algorithm.gradient_step([0, 1, 2])  # fill the batch, noise and weights once
    twin = copy.deepcopy(algorithm)
    with torch.no_grad():
        twin.batch.obs[1].mul_(-1.5)
        twin.batch.reward[1].add_(3.0)
        twin.batch.cost[1].add_(1.0)
        twin.noise[1].mul_(2.0)
        twin.batch_weights[1].mul_(0.5)
    results = []
    for run in (algorithm, twin):
        lam = torch.tensor([0.1, 0.9 if run is twin else 0.1, 0.1])
        results.append(
            run.learner.gradient_step(
                run.batch, lam=lam, next_noise=run.next_noise, noise=run.noise,
                weights=run.batch_weights,
            )
        )
    for k in (0, 2):
        for a, b in zip(_member_parameters(algorithm, k), _member_parameters(twin, k), strict=True):
            assert torch.equal(a, b)
        for key, value in results[0][0].items():
            assert torch.equal(value[k], results[1][0][key][k]), key
        assert torch.equal(results[0][1][k], results[1][1][k])
    assert not all(
        torch.equal(a, b)
        for a, b in zip(_member_parameters(algorithm, 1), _member_parameters(twin, 1))
    )


def test_a_member_does_not_depend_on_the_other_members_seeds_or_on_k():
    """Seed 3 alone (K = 1), beside seeds 1, 2 and beside 1, 9 (K = 3): bit for bit the
    same run, though the members finish their budgets at different steps."""
    config = _small_config("no-ds")
    runs = {}
    for seeds in ((1, 2, 3), (1, 9, 3), (3,)):
        algorithm = _algorithm(RandomLengthEnv(), seeds=seeds, config=config)
        runs[seeds] = (algorithm, _train_random_length(algorithm, seeds))
    first, other, alone = runs[(1, 2, 3)], runs[(1, 9, 3)], runs[(3,)]
    assert len({result.total_steps for result in first[1]}) == 3  # finished at different steps
    for mine, theirs, k in ((first, other, 0), (first, other, 2), (first, alone, 2)):
        j = 0 if theirs is alone else k
        assert mine[1][k].episodes == theirs[1][j].episodes
        assert mine[1][k].diagnostics == theirs[1][j].diagnostics
        for a, b in zip(
            mine[0].policy(k).actor.parameters(), theirs[0].policy(j).actor.parameters(),
            strict=True,
        ):
            assert torch.equal(a, b)
        assert_states_equal(
            mine[0].state_dict()["members"][k], theirs[0].state_dict()["members"][j]
        )
    assert first[1][1].episodes != other[1][1].episodes


# -- checkpoints and finished members ------------------------------------------------------


class _Lockstep:
    """K RandomLengthEnvs stepped together as the suite's lockstep loop steps them, which
    can stop between two lockstep steps (for a checkpoint) and go on."""

    def __init__(self, algorithm: DSAHPSAC, seeds) -> None:
        self.algorithm = algorithm
        self.envs = [RandomLengthEnv() for _ in seeds]
        self.obs = [env.reset(seed=seed)[0] for env, seed in zip(self.envs, seeds)]
        self.records = [[] for _ in seeds]
        self.diagnostics = [[] for _ in seeds]
        self.tallies = [EpisodeTally() for _ in seeds]
        self.sums = [{} for _ in seeds]
        self.counts = [{} for _ in seeds]
        self.done = [False for _ in seeds]
        self.env_steps = [0 for _ in seeds]

    def run(self, max_steps: int | None = None) -> None:
        """Until every member has finished its budget (or ``max_steps`` lockstep steps)."""
        algorithm, steps = self.algorithm, 0
        while not all(self.done) and (max_steps is None or steps < max_steps):
            active = [k for k, done in enumerate(self.done) if not done]
            obs = np.zeros((algorithm.members, algorithm.obs_dim), dtype=np.float32)
            for k in active:
                obs[k] = self.obs[k]
            actions = algorithm.act(obs, active)
            ended = []
            for k in active:
                action = np.asarray(actions[k], dtype=np.float32)
                next_obs, reward, terminated, truncated, info = self.envs[k].step(action)
                self.tallies[k].add(reward, info["cost"], info)
                self.env_steps[k] += 1
                finished = []
                if terminated or truncated:
                    record = self.tallies[k].record(len(self.records[k]), self.env_steps[k])
                    finished.append(record)
                    ended.append((k, record))
                transition = Transition(
                    self.obs[k], action, float(reward), info["cost"], next_obs, terminated,
                    truncated,
                )
                algorithm.observe(k, transition, finished)
                self.obs[k] = next_obs
            for k, report in enumerate(algorithm.update(active)):
                for key, value in report.items():
                    self.sums[k][key] = self.sums[k].get(key, 0.0) + value
                    self.counts[k][key] = self.counts[k].get(key, 0) + 1
            for k, record in ended:
                self.records[k].append(record)
                self.diagnostics[k].append(
                    {key: self.sums[k][key] / self.counts[k][key] for key in self.sums[k]}
                )
                self.tallies[k], self.sums[k], self.counts[k] = EpisodeTally(), {}, {}
                if len(self.records[k]) < RANDOM_LENGTH.episodes:
                    self.obs[k], _ = self.envs[k].reset()
                else:
                    self.done[k] = True
                    algorithm.finish(k)
            steps += 1


@pytest.mark.parametrize("variant", VARIANTS)
def test_state_dict_round_trip_continues_identically(variant):
    config = _small_config(variant, gradient_steps=2, update_every=3, weight_interval=7)
    seeds = [0, 1, 2]
    original = _Lockstep(_algorithm(RandomLengthEnv(), seeds=seeds, config=config), seeds)
    while not any(original.done):  # save once a member has finished and the others learn on
        original.run(max_steps=1)
    original.run(max_steps=5)
    saved = io.BytesIO()
    torch.save(original.algorithm.state_dict(), saved)
    saved.seek(0)
    restored = _algorithm(RandomLengthEnv(), seeds=(7, 8, 9), config=config)  # other weights
    restored.load_state_dict(torch.load(saved, weights_only=True))
    assert_states_equal(restored.state_dict(), original.algorithm.state_dict())
    resumed = copy.copy(original)
    resumed.__dict__.update(
        copy.deepcopy({k: v for k, v in vars(original).items() if k != "algorithm"})
    )
    resumed.algorithm = restored
    original.run()
    resumed.run()
    assert original.records == resumed.records
    assert original.diagnostics == resumed.diagnostics
    assert_states_equal(original.algorithm.state_dict(), resumed.algorithm.state_dict())


def test_a_checkpoint_of_other_members_is_refused():
    env = RandomLengthEnv()
    state = _algorithm(env, seeds=(1, 2), config=_small_config()).state_dict()
    with pytest.raises(SuiteError, match="2 members cannot restore 1"):
        _algorithm(env, seeds=(1,), config=_small_config()).load_state_dict(state)


def test_a_finished_members_policy_is_its_final_deterministic_actor():
    seeds = [0, 1, 2]
    loop = _Lockstep(_algorithm(RandomLengthEnv(), seeds=seeds, config=_small_config()), seeds)
    algorithm = loop.algorithm
    with pytest.raises(SuiteError, match="has not finished"):
        algorithm.policy(0)
    while not any(loop.done):
        loop.run(max_steps=1)
    k = loop.done.index(True)
    at_finish = algorithm.learner.actor.member_actor(k)
    loop.run()  # the others learn on; the finished slot goes on computing
    assert not all(
        torch.equal(a, b)
        for a, b in zip(algorithm.learner.actor.member_actor(k).parameters(), at_finish.parameters())
    )
    policy = algorithm.policy(k)
    assert all(torch.equal(a, b) for a, b in zip(policy.actor.parameters(), at_finish.parameters()))
    obs_rng = np.random.default_rng(1)
    for _ in range(5):
        obs = obs_rng.uniform(-1, 1, 3).astype(np.float32)
        with torch.no_grad():
            expected = at_finish.deterministic(torch.as_tensor(obs[None]))[0].numpy()
        assert np.array_equal(policy.act(obs, deterministic=True), expected)  # the unit box
    with pytest.raises(SuiteError, match="deterministically"):
        policy.act(obs)
    with pytest.raises(SuiteError, match="does not learn"):
        policy.observe(None, [])


# -- the protocol's edges -------------------------------------------------------------------


def test_update_reports_every_member_and_learns_only_when_due():
    config = _small_config()
    algorithm = _algorithm(RandomLengthEnv(), seeds=(0, 1), config=config)
    assert isinstance(algorithm, SeedBatchedAlgorithm) and algorithm.members == 2
    assert algorithm.update([0, 1]) == [{}, {}]
    zero = np.zeros(3, dtype=np.float32)
    for step in range(config.warmup_steps):
        actions = algorithm.act(np.zeros((2, 3), np.float32), [0, 1])
        for k in (0, 1):
            algorithm.observe(
                k, Transition(zero, actions[k], -1.0, 0.5 * k, zero, False, False), []
            )
        reports = algorithm.update([0, 1])
        assert reports == [{}, {}] or step == config.warmup_steps - 1
    assert all(reports) and list(reports[0]) == list(reports[1])
    assert [state.gradient_updates for state in algorithm.member_states] == [1, 1]
    assert algorithm.update([0, 1]) == [{}, {}]  # nothing new observed: nothing due
    algorithm.finish(1)
    assert algorithm.update([0]) == [{}, {}]  # none due until the next update_every


def test_registered_variants_construct_and_learn():
    zero = np.zeros(3, dtype=np.float32)
    for variant in ALGORITHMS.get("ds-ahp-sac").variant_names():
        config = _small_config(variant, warmup_steps=32)
        algorithm = _algorithm(RandomLengthEnv(), seeds=(0, 1), config=config)
        for _ in range(32):
            for k in (0, 1):
                algorithm.observe(k, Transition(zero, zero[:2], 0.0, 0.1, zero, False, False), [])
        reports = algorithm.update([0, 1])
        assert all(reports) and reports[0]["lam"] == pytest.approx(
            0.0 if variant == "no-ds" else config.lam_min
        )


def test_bad_input_is_refused():
    env = RandomLengthEnv()
    with pytest.raises(SuiteError, match="tier_capacity"):
        _algorithm(env, seeds=(0, 1), config=_small_config(tier_capacity=16))
    with pytest.raises(SuiteError, match="at least one member"):
        _algorithm(env, seeds=(), config=_small_config())
    with pytest.raises(SuiteError, match="at least one member"):
        DSAHPSACLearner(obs_dim=3, act_dim=2, config=_small_config(), network_seeds=[])
    with pytest.raises(SuiteError, match="Box observation space"):
        DSAHPSAC(
            observation_space=gym.spaces.Discrete(3),
            action_space=env.action_space,
            task=TASK,
            config=_small_config(),
            rngs=[np.random.default_rng(0)],
        )


# -- config and registration ----------------------------------------------------------------------


def test_registered_variants_are_config_overrides():
    entry = ALGORITHMS.get("ds-ahp-sac")
    assert entry.variant_names() == [
        "default", "budget", "budget-pid", "lam-max-0.3", "lam-max-0.5", "lam-max-0.9",
        "matrix-mild", "matrix-strong", "no-ahp", "no-ds", "static-ahp",
    ]
    assert build_config(DSAHPSACConfig, entry.variant_overrides("budget")).has_multiplier
    assert build_config(DSAHPSACConfig, entry.variant_overrides("lam-max-0.3")).lam_max == 0.3
    assert (
        build_config(DSAHPSACConfig, entry.variant_overrides("no-ds")).critic
        == "single-stream-lagrangian"
    )
    assert (
        build_config(DSAHPSACConfig, entry.variant_overrides("no-ahp")).replay_weighting
        == "uniform-tiers"
    )
    assert (
        build_config(DSAHPSACConfig, entry.variant_overrides("static-ahp")).static_criteria is True
    )
    assert entry.load() is DSAHPSAC and entry.batched and DSAHPSAC.Config is DSAHPSACConfig


def test_matrix_variants_keep_the_ordering_and_are_consistent():
    """The `matrix` protocol's judgements: SPEC's tier ordering D > C > A > B, CR < 0.1
    (the config refuses worse), one milder and one stronger than SPEC's A_u1."""
    entry = ALGORITHMS.get("ds-ahp-sac")
    weights = {}
    for variant in ("matrix-mild", "default", "matrix-strong"):
        config = build_config(DSAHPSACConfig, entry.variant_overrides(variant))
        result = ahp_weights(config.comparison_matrix)
        assert result.cr < 0.1
        assert list(np.argsort(-result.weights)) == [3, 2, 0, 1]  # D, C, A, B
        weights[variant] = result.weights
    assert weights["matrix-mild"][3] < weights["default"][3] < weights["matrix-strong"][3]


def test_config_refuses_bad_matrices_with_the_cr():
    circular = [[1, 9, 1 / 9, 1], [1 / 9, 1, 9, 1], [9, 1 / 9, 1, 1], [1, 1, 1, 1]]
    with pytest.raises(ConfigError, match=r"too inconsistent: CR = \d+\.\d+ >= 0\.1"):
        build_config(DSAHPSACConfig, {"comparison_matrix": circular})
    with pytest.raises(ConfigError, match="not reciprocal.*CR is"):
        DSAHPSACConfig(comparison_matrix=((1, 3, 1, 1), (1, 1, 1, 1), (1, 1, 1, 1), (1, 1, 1, 1)))
    with pytest.raises(ConfigError, match="4 x 4"):
        build_config(DSAHPSACConfig, {"comparison_matrix": [[1, 2], [0.5, 1]]})


def test_config_accepts_a_matrix_from_the_command_line():
    text = "[[1, 2, 0.25, 0.1666667], [0.5, 1, 0.1666667, 0.125], [4, 6, 1, 0.5], [6, 8, 2, 1]]"
    config = build_config(DSAHPSACConfig, {"comparison_matrix": text})
    assert config.comparison_matrix[0] == (1.0, 2.0, 0.25, 0.1666667)
    assert isinstance(config.comparison_matrix, tuple) and hash(config)


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"safety_aggregation": "median"}, "safety_aggregation must be one of min, mean, max"),
        ({"critic": "triple"}, "critic must be one of"),
        ({"replay_weighting": "prioritised"}, "replay_weighting must be one of"),
        ({"multiplier_unit": "sometimes"}, "multiplier_unit must be one of"),
        ({"safety_weight": "sometimes"}, "safety_weight must be one of"),
        ({"gamma": 1.0}, "gamma must be in"),  # SAC's rules
        ({"tier_capacity": 0}, "tier_capacity must be at least 1"),
        ({"multiplier_init": 200.0}, "multiplier_init <= multiplier_max"),
        ({"reward_percentile": 130.0}, "reward_percentile"),
        ({"ahp_method": "mode"}, "unknown AHP method"),
        ({"lambda_max": 0.5}, "unknown config key"),
    ],
)
def test_config_validation(overrides, message):
    with pytest.raises(ConfigError, match=message):
        build_config(DSAHPSACConfig, overrides)


def test_config_is_frozen_and_defaults_are_the_spec():
    config = DSAHPSACConfig()
    with pytest.raises(dataclasses.FrozenInstanceError):
        config.lam_max = 0.5  # type: ignore[misc]
    assert (config.lam_min, config.lam_max, config.safety_aggregation) == (0.1, 0.7, "min")
    assert (config.tier_capacity, config.reward_window, config.weight_interval) == (
        250_000,
        2000,
        100,
    )
    assert (config.multiplier_lr, config.multiplier_max) == (0.002, 100)
    assert config.importance_weights is False and config.critic == "dual-stream"
    assert config.safety_weight == "curriculum" and not config.has_multiplier
