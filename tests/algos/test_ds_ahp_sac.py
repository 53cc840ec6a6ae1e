"""DS-AHP-SAC (SPEC 4.2) and its ablations: schedules, the loss maths by hand, gradient flow,
learning on probe envs, smoke and determinism on SafeNav2D, checkpoints, config validation."""

from __future__ import annotations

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
from algos.common.schedules import (
    beta_weights,
    check_beta_schedule,
    curriculum_lambda,
    progress,
)
from algos.ds_ahp_sac import (
    DSAHPSAC,
    DSAHPSACConfig,
    aggregate_twin,
    dual_stream_actor_loss,
    dual_stream_critic_loss,
    navigation_target,
    penalised_reward,
    safety_target,
    twin_mse,
)
from algos.sac import actor_loss
from suite.config import build_config
from suite.errors import ConfigError
from suite.registry import ALGORITHMS
from suite.rollout import train
from suite.types import TaskSpec, Transition
from tests.algos.test_sac import _assert_states_equal
from tests.probe_envs import ChainEnv, TradeoffBanditEnv

TASK = TaskSpec(id="probe", env_id="probe", episodes=100)

FAST = {
    "actor_hidden": (32, 32),
    "critic_hidden": (32, 32),
    "batch_size": 32,
    "warmup_steps": 64,
    "update_every": 1,
    "actor_lr": 3e-3,
    "critic_lr": 3e-3,
    "alpha_lr": 3e-3,
    "tau": 0.05,
    "tier_capacity": 5000,
}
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


def _agent(env: gym.Env, seed: int = 0, task: TaskSpec = TASK, **overrides) -> DSAHPSAC:
    return DSAHPSAC(
        observation_space=env.observation_space,
        action_space=env.action_space,
        task=task,
        config=DSAHPSACConfig(**{**FAST, **overrides}),
        rng=np.random.default_rng(seed),
    )


def _variant_overrides(variant: str) -> dict:
    return dict(ALGORITHMS.get("ds-ahp-sac").variant_overrides(variant))


def _fill(agent: DSAHPSAC, count: int, seed: int = 0) -> None:
    """Observe ``count`` random transitions of a 1-D probe (no updates taken)."""
    rng = np.random.default_rng(seed)
    for _ in range(count):
        obs = rng.uniform(-1, 1, size=agent.obs_dim).astype(np.float32)
        action = rng.uniform(-1, 1, size=agent.act_dim).astype(np.float32)
        transition = Transition(
            obs,
            action,
            float(rng.normal()),
            float(rng.uniform() < 0.4) * rng.uniform(),
            rng.uniform(-1, 1, size=agent.obs_dim).astype(np.float32),
            bool(rng.uniform() < 0.1),
            False,
        )
        agent.replay.add(transition)


def _mean_q(critic, obs: np.ndarray, act_dim: int, samples: int = 64) -> float:
    generator = torch.Generator().manual_seed(0)
    obs_batch = torch.as_tensor(np.repeat(obs[None], samples, axis=0))
    actions = torch.rand((samples, act_dim), generator=generator) * 2.0 - 1.0
    with torch.no_grad():
        q1, q2 = critic(obs_batch, actions)
    return float(0.5 * (q1.mean() + q2.mean()))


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

    # The same through the algorithm: p = episodes completed / task.episodes.
    env = ChainEnv()
    agent = _agent(env, task=dataclasses.replace(TASK, episodes=500))
    agent.episodes_done = round(p * 500)
    assert agent.progress == pytest.approx(p)
    assert agent.lam == pytest.approx(lam)
    assert agent.replay.betas_at(agent.progress) == pytest.approx(betas)


def test_progress_counts_finished_episodes_and_is_clamped():
    assert progress(0, 10) == 0.0 and progress(5, 10) == 0.5 and progress(15, 10) == 1.0
    with pytest.raises(ValueError):
        progress(1, 0)
    env = ChainEnv(length=5)
    agent = _agent(env, task=dataclasses.replace(TASK, episodes=4), warmup_steps=10_000)
    train(env, agent, episodes=6, seed=0)
    assert agent.episodes_done == 6 and agent.progress == 1.0
    assert agent.lam == 0.7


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


def test_no_ds_steps_the_multiplier_on_each_finished_episodes_cost_rate():
    env = ChainEnv(length=5, reward=0.0, cost=0.5)
    agent = _agent(env, critic="single-stream-lagrangian", warmup_steps=10_000)
    train(env, agent, episodes=3, seed=0)
    # Three episodes of cost rate 0.5 against the limit 0.30, lr 0.01, from 0.
    assert agent.multiplier.updates == 3
    assert agent.lam == pytest.approx(3 * 0.01 * (0.5 - 0.3))
    assert agent.lam == agent.multiplier.value

    batch_agent = _agent(env, critic="single-stream-lagrangian", multiplier_cost="batch")
    train(env, batch_agent, episodes=20, seed=0)  # 100 steps: 37 gradient steps
    assert batch_agent.multiplier.updates == batch_agent.gradient_updates == 100 - 64 + 1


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
    np.testing.assert_allclose(target.numpy(), expected, rtol=1e-6)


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
        rtol=1e-6,
    )
    # Through the algorithm: alpha moves L_nav but leaves L_safe exactly as it was.
    env = ChainEnv()
    agent = _agent(env)
    _fill(agent, 64)
    drawn = agent.replay.sample(32, np.random.default_rng(0), progress=0.0)
    state = agent._update_generator.get_state()
    losses = {}
    for alpha in (0.0, 10.0):
        agent._update_generator.set_state(state)
        losses[alpha] = agent.critic_losses(drawn.batch, alpha=alpha, lam=0.5)
    assert torch.equal(losses[0.0].safety, losses[10.0].safety)
    assert not torch.allclose(losses[0.0].navigation, losses[10.0].navigation)


def test_critic_loss_is_the_sum_of_the_four_mses():
    nav_q1, nav_q2, nav_y = (
        torch.tensor([1.0, 2.0]),
        torch.tensor([0.0, 0.0]),
        torch.tensor([1.0, 1.0]),
    )
    safe_q1, safe_q2, safe_y = (
        torch.tensor([0.5, 0.0]),
        torch.tensor([1.0, 1.0]),
        torch.tensor([0.0, 0.0]),
    )
    total, nav, safe = dual_stream_critic_loss(nav_q1, nav_q2, nav_y, safe_q1, safe_q2, safe_y)
    assert nav.item() == pytest.approx((0 + 1) / 2 + (1 + 1) / 2)
    assert safe.item() == pytest.approx((0.25 + 0) / 2 + (1 + 1) / 2)
    assert total.item() == pytest.approx(nav.item() + safe.item())
    weights = torch.tensor([1.0, 0.5])
    assert twin_mse(nav_q1, nav_q2, nav_y, weights).item() == pytest.approx(
        (0 + 0.5 * 1) / 2 + (1 + 0.5 * 1) / 2
    )
    assert penalised_reward(torch.tensor([1.0]), torch.tensor([0.5]), 0.4).item() == pytest.approx(
        0.8
    )


@pytest.mark.parametrize("aggregation", ["min", "mean", "max"])
def test_actor_loss_by_hand_and_its_gradient_in_the_safety_values(aggregation):
    log_prob = torch.tensor([-1.0, 0.5])
    nav_q1, nav_q2 = torch.tensor([2.0, 1.0]), torch.tensor([3.0, 0.0])
    safe_q1 = torch.tensor([0.4, 2.0], requires_grad=True)
    safe_q2 = torch.tensor([1.0, 1.0], requires_grad=True)
    alpha, lam = 0.5, 0.3
    loss = dual_stream_actor_loss(
        log_prob, nav_q1, nav_q2, safe_q1, safe_q2, alpha=alpha, lam=lam, aggregation=aggregation
    )
    safety = {"min": [0.4, 1.0], "mean": [0.7, 1.5], "max": [1.0, 2.0]}[aggregation]
    by_hand = ((-0.5 - 2.0 + lam * safety[0]) + (0.25 - 0.0 + lam * safety[1])) / 2
    assert loss.item() == pytest.approx(by_hand)
    loss.backward()
    # d loss / d Q_safe^i = lam / B times d agg / d Q_safe^i.
    share = {
        "min": ([1.0, 0.0], [0.0, 1.0]),
        "mean": ([0.5, 0.5], [0.5, 0.5]),
        "max": ([0.0, 1.0], [1.0, 0.0]),
    }[aggregation]
    np.testing.assert_allclose(safe_q1.grad.numpy(), np.array(share[0]) * lam / 2, rtol=1e-6)
    np.testing.assert_allclose(safe_q2.grad.numpy(), np.array(share[1]) * lam / 2, rtol=1e-6)


# -- gradient flow through the algorithm -----------------------------------------------------


def test_each_stream_loss_reaches_only_its_own_parameters():
    env = ChainEnv()
    agent = _agent(env)
    _fill(agent, 64)
    drawn = agent.replay.sample(32, np.random.default_rng(0), progress=0.0)
    losses = agent.critic_losses(drawn.batch, alpha=0.2, lam=0.5)
    assert torch.equal(losses.total, losses.navigation + losses.safety)

    def gradients_after(loss):
        for module in (agent.nav_critic, agent.safe_critic, agent.actor):
            module.zero_grad(set_to_none=True)
        loss.backward(retain_graph=True)
        return {
            name: [parameter.grad for parameter in module.parameters()]
            for name, module in (
                ("nav", agent.nav_critic),
                ("safe", agent.safe_critic),
                ("actor", agent.actor),
            )
        }

    nav = gradients_after(losses.navigation)
    assert all(grad is not None and grad.abs().sum() > 0 for grad in nav["nav"])
    assert all(grad is None for grad in nav["safe"] + nav["actor"])
    safe = gradients_after(losses.safety)
    assert all(grad is not None and grad.abs().sum() > 0 for grad in safe["safe"])
    assert all(grad is None for grad in safe["nav"] + safe["actor"])
    for target in (agent.nav_critic_target, agent.safe_critic_target):
        assert all(not parameter.requires_grad for parameter in target.parameters())


def test_actor_gradient_includes_the_safety_term_scaled_by_lam():
    env = ChainEnv()
    agent = _agent(env)
    _fill(agent, 64)
    obs = agent.replay.sample(32, np.random.default_rng(0), progress=0.0).batch.obs
    state = agent._update_generator.get_state()
    alpha = 0.2

    def actor_gradients(compute):
        agent._update_generator.set_state(state)  # the same a~ every time
        agent.actor.zero_grad(set_to_none=True)
        with frozen_parameters(agent.nav_critic, agent.safe_critic):
            compute().backward()
        return torch.cat([parameter.grad.flatten() for parameter in agent.actor.parameters()])

    def sac_part():
        action, log_prob = agent.actor.sample(obs, generator=agent._update_generator)
        return actor_loss(log_prob, *agent.nav_critic(obs, action), alpha)

    def safety_part():  # by hand: E[min_i Q_safe^i(s, a~)]
        action, _ = agent.actor.sample(obs, generator=agent._update_generator)
        q1, q2 = agent.safe_critic(obs, action)
        return torch.minimum(q1, q2).mean()

    sac_gradient = actor_gradients(sac_part)
    safety_gradient = actor_gradients(safety_part)
    assert safety_gradient.abs().sum() > 0
    for lam in (0.0, 0.37, 0.7):
        gradient = actor_gradients(lambda lam=lam: agent.policy_loss(obs, alpha=alpha, lam=lam)[0])
        torch.testing.assert_close(
            gradient, sac_gradient + lam * safety_gradient, rtol=1e-5, atol=1e-6
        )


def test_gradient_steps_use_lambda_t_of_the_current_progress():
    env = ChainEnv(length=5, cost=0.5)
    agent = _agent(env, task=dataclasses.replace(TASK, episodes=50), warmup_steps=32)
    seen = []  # (p, lam given to the critic, lam given to the actor) per gradient step
    critic_losses, policy_loss = agent.critic_losses, agent.policy_loss

    def record_critic(batch, *, alpha, lam, weights=None):
        seen.append([agent.progress, lam])
        return critic_losses(batch, alpha=alpha, lam=lam, weights=weights)

    def record_actor(obs, *, alpha, lam):
        seen[-1].append(lam)
        return policy_loss(obs, alpha=alpha, lam=lam)

    agent.critic_losses, agent.policy_loss = record_critic, record_actor
    result = train(env, agent, episodes=50, seed=0)
    assert len(seen) == agent.gradient_updates
    for p, critic_lam, actor_lam in seen:
        assert critic_lam == actor_lam == agent.curriculum_lam(p)
    assert {0.1, 0.7} <= {lam for _, lam, _ in seen}  # before T1, after T2
    assert any(0.1 < lam < 0.7 for _, lam, _ in seen)  # on the ramp
    assert result.diagnostics[-1]["lam"] == pytest.approx(0.7)


# -- learning on probe envs --------------------------------------------------------------------


@pytest.mark.parametrize("ending", ["truncated", "terminated"])
def test_both_streams_learn_their_known_values(ending):
    gamma = 0.5
    env = ChainEnv(length=5, reward=1.0, cost=0.5, ending=ending)
    agent = _agent(env, gamma=gamma, **NO_ENTROPY)
    train(env, agent, episodes=100, seed=0)
    # truncated: Q_nav = 1 / (1 - 0.5) = 2, Q_safe = 0.5 / (1 - 0.5) = 1;
    # terminated: 1 / (1 - 0.5 * 4/5) = 1.667 and 0.833.
    obs = np.zeros(1, np.float32)
    assert _mean_q(agent.nav_critic, obs, 1) == pytest.approx(env.expected_q(gamma), abs=0.1)
    assert _mean_q(agent.safe_critic, obs, 1) == pytest.approx(
        env.expected_q(gamma, value=0.5), abs=0.05
    )


def test_safety_stream_has_no_entropy_bonus_but_navigation_does():
    # With alpha fixed at 1 and a flat Q, pi keeps a high entropy: the
    # navigation value carries it, the safety value must not.
    gamma = 0.5
    env = ChainEnv(length=5, reward=0.0, cost=0.5, ending="truncated", act_dim=2)
    agent = _agent(
        env, gamma=gamma, autotune_alpha=False, initial_alpha=1.0, lam_min=0.0, lam_max=0.0
    )
    train(env, agent, episodes=100, seed=0)
    obs = torch.zeros((4096, 1))
    with torch.no_grad():
        _, log_prob = agent.actor.sample(obs, generator=torch.Generator().manual_seed(1))
    entropy = -float(log_prob.mean())
    assert entropy > 0.5
    zero = np.zeros(1, np.float32)
    assert _mean_q(agent.safe_critic, zero, 2) == pytest.approx(1.0, abs=0.06)
    assert _mean_q(agent.nav_critic, zero, 2) == pytest.approx(
        gamma * entropy / (1 - gamma), abs=0.15
    )


def test_no_ds_learns_the_penalised_value_at_the_clipped_multiplier():
    # Cost rate 0.5 > 0.3: a fast multiplier climbs to its clip 1.5 within a few
    # episodes, then Q = (r - 1.5 c) / (1 - gamma) = (1 - 0.75) / 0.5 = 0.5.
    gamma = 0.5
    env = ChainEnv(length=5, reward=1.0, cost=0.5, ending="truncated")
    agent = _agent(
        env, gamma=gamma, critic="single-stream-lagrangian", multiplier_lr=1.0, **NO_ENTROPY
    )
    train(env, agent, episodes=100, seed=0)
    assert agent.lam == 1.5 and agent.safe_critic is None
    assert _mean_q(agent.nav_critic, np.zeros(1, np.float32), 1) == pytest.approx(0.5, abs=0.06)


# -- smoke, determinism, checkpoints -------------------------------------------------------------


def _nav2d_run(variant: str, seed: int, **extra):
    env = gym.make("SafeNav2D-v0")
    config = build_config(DSAHPSACConfig, {**_variant_overrides(variant), **TINY, **extra})
    agent = DSAHPSAC(
        observation_space=env.observation_space,
        action_space=env.action_space,
        task=dataclasses.replace(TASK, episodes=3),
        config=config,
        rng=np.random.default_rng(seed),
    )
    result = train(env, agent, episodes=3, seed=seed, max_episode_steps=80)
    env.close()
    return agent, result


@pytest.mark.parametrize("variant", VARIANTS)
def test_smoke_and_same_seed_bit_identical_on_nav2d(variant):
    agent, first = _nav2d_run(variant, seed=3)
    _, second = _nav2d_run(variant, seed=3)
    assert first.episodes == second.episodes
    assert first.diagnostics == second.diagnostics
    last = first.diagnostics[-1]
    keys = DIAGNOSTIC_KEYS | (set() if variant == "no-ds" else SAFETY_KEYS)
    assert keys <= last.keys()
    assert all(
        math.isfinite(value) for diagnostics in first.diagnostics for value in diagnostics.values()
    )
    assert sum(last[f"W_{tier}"] for tier in "ABCD") == pytest.approx(1.0)
    assert agent.gradient_updates == (240 - 60) // 2 + 1
    nonempty = [tier for tier in "ABCD" if agent.replay.sizes["ABCD".index(tier)] > 0]
    if variant == "no-ahp":
        assert all(last[f"W_{tier}"] == pytest.approx(1 / len(nonempty)) for tier in nonempty)
    if variant == "static-ahp":
        assert (last["beta1"], last["beta3"]) == pytest.approx((0.6, 0.1))
    if variant == "default":
        assert last["beta1"] < 0.6  # p has moved on
    _, other = _nav2d_run(variant, seed=4)
    assert other.episodes != first.episodes


def test_smoke_with_importance_weights_and_other_aggregations():
    for extra in (
        {"importance_weights": True},
        {"safety_aggregation": "max"},
        {"ahp_method": "eigenvector"},
    ):
        _, result = _nav2d_run("default", seed=0, **extra)
        assert all(math.isfinite(v) for d in result.diagnostics for v in d.values())


def test_the_global_torch_rng_is_never_drawn_from():
    torch.manual_seed(1)
    before = torch.get_rng_state()
    env = TradeoffBanditEnv()
    train(env, _agent(env, seed=2), episodes=120, seed=0)
    assert torch.equal(torch.get_rng_state(), before)


@pytest.mark.parametrize("variant", VARIANTS)
def test_state_dict_round_trip_continues_identically(variant):
    overrides = {**_variant_overrides(variant), "update_every": 2, "weight_interval": 7}
    env = TradeoffBanditEnv()
    original = _agent(env, seed=6, **overrides)
    train(env, original, episodes=101, seed=0)  # odd: an update is half-way due
    saved = io.BytesIO()
    torch.save(original.state_dict(), saved)
    saved.seek(0)
    restored = _agent(env, seed=99, **overrides)  # different initial weights and rngs
    restored.load_state_dict(torch.load(saved, weights_only=True))

    continued = train(TradeoffBanditEnv(), original, episodes=60, seed=1)
    resumed = train(TradeoffBanditEnv(), restored, episodes=60, seed=1)
    assert continued.episodes == resumed.episodes
    assert continued.diagnostics == resumed.diagnostics
    _assert_states_equal(original.state_dict(), restored.state_dict())


def test_update_is_empty_before_warmup():
    env = ChainEnv()
    agent = _agent(env, warmup_steps=40)
    zero = np.zeros(1, np.float32)
    for _ in range(39):
        agent.observe(Transition(zero, agent.act(zero), 1.0, 0.0, zero, False, False), [])
        assert agent.update() == {}
    agent.observe(Transition(zero, agent.act(zero), 1.0, 0.0, zero, False, False), [])
    assert agent.update() != {}
    assert agent.update() == {} and agent.gradient_updates == 1


# -- config and registration ----------------------------------------------------------------------


def test_registered_variants_are_config_overrides():
    entry = ALGORITHMS.get("ds-ahp-sac")
    assert entry.variant_names() == [
        "default", "lam-max-0.3", "lam-max-0.5", "lam-max-0.9", "matrix-mild", "matrix-strong",
        "no-ahp", "no-ds", "static-ahp",
    ]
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
    assert entry.load() is DSAHPSAC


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
        ({"multiplier_cost": "sometimes"}, "multiplier_cost must be one of"),
        ({"gamma": 1.0}, "gamma must be in"),  # SAC's rules
        ({"tier_capacity": 0}, "tier_capacity must be at least 1"),
        ({"multiplier_init": 2.0}, "multiplier_init <= multiplier_max"),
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
    assert (config.multiplier_lr, config.multiplier_max) == (0.01, 1.5)
    assert config.importance_weights is False and config.critic == "dual-stream"
