"""SAC-Lagrangian (SPEC 4.3), both forms: the loss maths by hand, the multiplier, gradient flow,
learning on probe envs, smoke and determinism on SafeNav2D(-Hard), checkpoints, configs, and the
match between ``sac-lag-single`` and DS-AHP-SAC's ``no-ds`` ablation."""

from __future__ import annotations

import dataclasses
import io
import math

import gymnasium as gym
import numpy as np
import pytest
import torch

import envs  # noqa: F401  (registers SafeNav2D-v0 and SafeNav2DHard-v0)
from algos.common.buffers import ReplayBuffer
from algos.common.networks import frozen_parameters
from algos.ds_ahp_sac import DSAHPSAC, DSAHPSACConfig
from algos.sac import actor_loss
from algos.sac_lag import (
    SACLagrangian,
    SACLagrangianConfig,
    SACLagrangianSingle,
    SACLagrangianSingleConfig,
    cost_target,
    episode_cost_rate,
    lagrangian_actor_loss,
    penalised_target,
)
from suite.config import build_config
from suite.errors import ConfigError
from suite.registry import ALGORITHMS
from suite.rollout import train
from suite.types import EpisodeRecord, TaskSpec, Transition
from tests.algos.test_sac import _assert_states_equal
from tests.probe_envs import ChainEnv, OneStepEnv, TradeoffBanditEnv, constant_cost_env

TASK = TaskSpec(id="probe", env_id="probe", episodes=100)  # cost_limit 0.30 per step
SEPARATE, SINGLE = "separate-cost-critic", "penalised-reward"
FORMS = [SEPARATE, SINGLE]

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
    "buffer_capacity": 5000,
}
NO_ENTROPY = {"autotune_alpha": False, "initial_alpha": 0.0}
# For SafeNav2D smoke runs: tiny networks and a short warm-up.
TINY = {
    "actor_hidden": (16,),
    "critic_hidden": (16,),
    "batch_size": 32,
    "warmup_steps": 60,
    "update_every": 2,
    "buffer_capacity": 2000,
}
COMMON_KEYS = {"lam", "critic_loss", "actor_loss", "alpha", "entropy", "q_mean", "alpha_loss"}
COST_KEYS = {"cost_critic_loss", "q_cost_mean"}


def _agent(env: gym.Env, seed: int = 0, task: TaskSpec = TASK, **overrides) -> SACLagrangian:
    return SACLagrangian(
        observation_space=env.observation_space,
        action_space=env.action_space,
        task=task,
        config=SACLagrangianConfig(**{**FAST, **overrides}),
        rng=np.random.default_rng(seed),
    )


def _fill(agent, count: int, seed: int = 0) -> None:
    """Put ``count`` random transitions of a 1-D probe in the agent's replay (no updates)."""
    rng = np.random.default_rng(seed)
    for _ in range(count):
        transition = Transition(
            rng.uniform(-1, 1, size=agent.obs_dim).astype(np.float32),
            rng.uniform(-1, 1, size=agent.act_dim).astype(np.float32),
            float(rng.normal()),
            float(rng.uniform() < 0.4) * rng.uniform(),
            rng.uniform(-1, 1, size=agent.obs_dim).astype(np.float32),
            bool(rng.uniform() < 0.1),
            bool(rng.uniform() < 0.1),
        )
        agent.buffer.add(transition)


def _mean_q(critic, obs: np.ndarray, act_dim: int, samples: int = 64) -> float:
    """The mean of a twin critic over uniform actions at ``obs``."""
    generator = torch.Generator().manual_seed(0)
    obs_batch = torch.as_tensor(np.repeat(obs[None], samples, axis=0))
    actions = torch.rand((samples, act_dim), generator=generator) * 2.0 - 1.0
    with torch.no_grad():
        q1, q2 = critic(obs_batch, actions)
    return float(0.5 * (q1.mean() + q2.mean()))


def _record(cost: float, length: int, episode: int = 0) -> EpisodeRecord:
    return EpisodeRecord(episode, 0.0, cost, length, int(cost > 0), False, 0, length)


# -- the loss maths, by hand ----------------------------------------------------------------------


def _hand_batch():
    """Rows: terminated, truncated, ordinary; rewards 1, 0.5, -1; costs 0.2, 0.3, 0."""
    buffer = ReplayBuffer(obs_dim=1, act_dim=1, capacity=8)
    zero = np.zeros(1, dtype=np.float32)
    for reward, cost, terminated, truncated in [
        (1.0, 0.2, True, False),
        (0.5, 0.3, False, True),
        (-1.0, 0.0, False, False),
    ]:
        buffer.add(Transition(zero, zero, reward, cost, zero, terminated, truncated))
    return buffer.batch(np.arange(3))


NEXT_Q1 = torch.tensor([5.0, 2.0, 4.0])
NEXT_Q2 = torch.tensor([6.0, 3.0, 1.0])


@pytest.mark.parametrize(
    ("aggregation", "next_values"),
    [("max", [6.0, 3.0, 4.0]), ("min", [5.0, 2.0, 1.0]), ("mean", [5.5, 2.5, 2.5])],
)
def test_cost_target_by_hand_terminated_truncated_and_no_entropy(aggregation, next_values):
    batch = _hand_batch()
    target = cost_target(
        batch.cost, batch.done, NEXT_Q1, NEXT_Q2, gamma=0.9, aggregation=aggregation
    )
    expected = [
        0.2,  # terminated: the cost only, no bootstrap
        0.3 + 0.9 * next_values[1],  # truncated: bootstraps through the time limit
        0.0 + 0.9 * next_values[2],
    ]
    np.testing.assert_allclose(target.numpy(), expected, rtol=1e-6)
    # The default is the max (SACLagrangianConfig.cost_aggregation), and the
    # function takes no alpha or log pi at all: there is no entropy term to add.
    default = cost_target(batch.cost, batch.done, NEXT_Q1, NEXT_Q2, gamma=0.9)
    np.testing.assert_allclose(default.numpy(), [0.2, 0.3 + 2.7, 3.6], rtol=1e-6)
    assert SACLagrangianConfig().cost_aggregation == "max"


def test_penalised_target_by_hand():
    batch = _hand_batch()
    next_log_prob = torch.tensor([0.3, -1.0, 0.5])
    gamma, alpha, lam = 0.9, 0.1, 1.2
    target = penalised_target(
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
    np.testing.assert_allclose(target.numpy(), expected, rtol=1e-6)
    # lam = 0 is SAC's target (4.1a) on the reward alone.
    plain = penalised_target(
        batch.reward,
        batch.cost,
        batch.done,
        NEXT_Q1,
        NEXT_Q2,
        next_log_prob,
        gamma=gamma,
        alpha=alpha,
        lam=0.0,
    )
    np.testing.assert_allclose(plain.numpy(), [1.0, 0.5 + 1.89, -1.0 + 0.855], rtol=1e-6)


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
    assert loss.item() == pytest.approx(by_hand)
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
    np.testing.assert_allclose(cost_q1.grad.numpy(), np.array(share[0]) * lam / batch, rtol=1e-6)
    np.testing.assert_allclose(cost_q2.grad.numpy(), np.array(share[1]) * lam / batch, rtol=1e-6)
    # lam = 0 is SAC's actor loss (4.1c).
    zero = lagrangian_actor_loss(log_prob, q1, q2, cost_q1, cost_q2, alpha=alpha, lam=0.0)
    assert zero.item() == pytest.approx(actor_loss(log_prob, q1, q2, alpha).item())


def test_actor_gradient_through_the_algorithm_is_sac_plus_lam_times_the_cost_value():
    env = ChainEnv()
    agent = _agent(env)
    _fill(agent, 64)
    obs = agent.buffer.sample(32, np.random.default_rng(0)).obs
    state = agent._update_generator.get_state()
    alpha = 0.2

    def actor_gradients(compute):
        agent._update_generator.set_state(state)  # the same a~ every time
        agent.actor.zero_grad(set_to_none=True)
        with frozen_parameters(agent.critic, agent.cost_critic):
            compute().backward()
        return torch.cat([parameter.grad.flatten() for parameter in agent.actor.parameters()])

    def sac_part():
        action, log_prob = agent.actor.sample(obs, generator=agent._update_generator)
        return actor_loss(log_prob, *agent.critic(obs, action), alpha)

    def cost_part():  # by hand: E[max_i Q_c^i(s, a~)]
        action, _ = agent.actor.sample(obs, generator=agent._update_generator)
        cost_q1, cost_q2 = agent.cost_critic(obs, action)
        return torch.maximum(cost_q1, cost_q2).mean()

    sac_gradient = actor_gradients(sac_part)
    cost_gradient = actor_gradients(cost_part)
    assert cost_gradient.abs().sum() > 0
    for lam in (0.0, 0.37, 1.5):
        gradient = actor_gradients(lambda lam=lam: agent.policy_loss(obs, alpha=alpha, lam=lam)[0])
        torch.testing.assert_close(
            gradient, sac_gradient + lam * cost_gradient, rtol=1e-5, atol=1e-6
        )


def test_each_critic_loss_reaches_only_its_own_parameters():
    env = ChainEnv()
    agent = _agent(env)
    _fill(agent, 64)
    losses = agent.critic_losses(
        agent.buffer.sample(32, np.random.default_rng(0)), alpha=0.2, lam=1.0
    )
    modules = {"reward": agent.critic, "cost": agent.cost_critic, "actor": agent.actor}

    def gradients_after(loss):
        for module in modules.values():
            module.zero_grad(set_to_none=True)
        loss.backward(retain_graph=True)
        return {name: [p.grad for p in module.parameters()] for name, module in modules.items()}

    reward = gradients_after(losses.reward)
    assert all(grad is not None and grad.abs().sum() > 0 for grad in reward["reward"])
    assert all(grad is None for grad in reward["cost"] + reward["actor"])
    cost = gradients_after(losses.cost)
    assert all(grad is not None and grad.abs().sum() > 0 for grad in cost["cost"])
    assert all(grad is None for grad in cost["reward"] + cost["actor"])
    for target in (agent.critic_target, agent.cost_critic_target):
        assert all(not parameter.requires_grad for parameter in target.parameters())


def test_the_separate_form_reward_critic_ignores_lam_and_the_single_form_uses_it():
    env = ChainEnv()
    for critic, lam_matters in ((SEPARATE, False), (SINGLE, True)):
        agent = _agent(env, critic=critic)
        _fill(agent, 64)
        batch = agent.buffer.sample(32, np.random.default_rng(0))
        state = agent._update_generator.get_state()
        losses = {}
        for lam in (0.0, 1.5):
            agent._update_generator.set_state(state)
            losses[lam] = agent.critic_losses(batch, alpha=0.2, lam=lam)
        assert torch.equal(losses[0.0].reward, losses[1.5].reward) is not lam_matters
        if critic == SEPARATE:
            assert torch.equal(losses[0.0].cost, losses[1.5].cost)
        else:
            assert losses[0.0].cost is None and agent.cost_critic is None


# -- the Lagrange multiplier (4.3g) -------------------------------------------------------------


def test_multiplier_rises_over_the_limit_clips_at_1_5_and_falls_to_0_under_it():
    # No learning (a warm-up longer than the run): only the multiplier moves,
    # one step per one-step episode of cost rate 1.0, then of 0.0, at SPEC's
    # settings (lr 0.01, clip [0, 1.5], limit 0.30 per step).
    costly, free = OneStepEnv(reward=0.0, cost=1.0), OneStepEnv(reward=0.0, cost=0.0)
    agent = _agent(costly, warmup_steps=10_000)  # FAST leaves the multiplier at SPEC's settings
    assert agent.lam == 0.0
    train(costly, agent, episodes=10, seed=0)
    assert agent.lam == pytest.approx(10 * 0.01 * (1.0 - 0.3))  # rising
    assert agent.average_cost == 1.0
    train(costly, agent, episodes=300, seed=0)  # 1.5 needs 215 episodes in all
    assert agent.lam == 1.5 and agent.multiplier.updates == 310  # clipped at the top
    train(free, agent, episodes=100, seed=0)
    assert agent.lam == pytest.approx(1.5 - 100 * 0.01 * 0.3)  # falling
    train(free, agent, episodes=500, seed=0)
    assert agent.lam == 0.0 and agent.average_cost == 0.0  # at the floor, not below
    assert agent.gradient_updates == 0


def test_episode_cost_rate_is_cost_per_step_and_the_multiplier_steps_once_per_episode():
    assert episode_cost_rate(_record(cost=30.0, length=300)) == pytest.approx(0.1)
    assert episode_cost_rate(_record(cost=0.0, length=0)) == 0.0
    env = ChainEnv(length=5, reward=0.0, cost=0.5)
    for critic in FORMS:
        agent = _agent(env, critic=critic, warmup_steps=10_000)
        train(env, agent, episodes=3, seed=0)
        assert agent.multiplier.updates == 3
        assert agent.lam == pytest.approx(3 * 0.01 * (0.5 - 0.3))


def test_batch_multiplier_steps_once_per_gradient_step_on_the_batch_cost():
    env = constant_cost_env(cost=0.5, length=10)
    agent = _agent(env, multiplier_cost="batch")
    result = train(env, agent, episodes=10, seed=0)  # 100 steps: 37 gradient steps
    assert agent.multiplier.updates == agent.gradient_updates == 100 - 64 + 1
    assert agent.lam == pytest.approx(37 * 0.01 * (0.5 - 0.3))
    assert result.diagnostics[-1]["average_cost"] == pytest.approx(0.5)


def test_gradient_steps_use_the_multiplier_value_at_their_start():
    env = ChainEnv(length=5, reward=1.0, cost=0.8)
    agent = _agent(env, critic=SINGLE, warmup_steps=32, multiplier_lr=0.1)
    seen = []  # (multiplier value, lam given to the critic, lam given to the actor) per step
    critic_losses, policy_loss = agent.critic_losses, agent.policy_loss

    def record_critic(batch, *, alpha, lam):
        seen.append([agent.multiplier.value, lam])
        return critic_losses(batch, alpha=alpha, lam=lam)

    def record_actor(obs, *, alpha, lam):
        seen[-1].append(lam)
        return policy_loss(obs, alpha=alpha, lam=lam)

    agent.critic_losses, agent.policy_loss = record_critic, record_actor
    result = train(env, agent, episodes=20, seed=0)
    assert len(seen) == agent.gradient_updates == 100 - 32 + 1
    assert all(value == critic_lam == actor_lam for value, critic_lam, actor_lam in seen)
    assert len({lam for _, lam, _ in seen}) > 10  # it moved during the run
    assert seen[-1][0] == agent.lam  # the last step came after the last episode's rise
    assert result.diagnostics[-1]["lam"] < agent.lam  # the episode's mean, mostly before it


# -- learning on probe envs ----------------------------------------------------------------------


@pytest.mark.parametrize("ending", ["truncated", "terminated"])
def test_cost_critic_learns_the_discounted_cost_without_entropy(ending):
    # Cost 0.5 per step, reward 0. With alpha held at 1 the policy stays wide:
    # the reward critic carries the entropy bonus, the cost critic must not.
    # truncated: Q_c = 0.5 / (1 - 0.8) = 2.5; terminated (1 step in 10 terminal):
    # Q_c = 0.5 / (1 - 0.8 * 0.9) = 1.786. Tolerance 0.1 (4 %) and, as the terminal
    # share of a batch varies, 0.15 (8 %) terminated; measured over seeds 0-4: within
    # 0.01 truncated, within 0.11 terminated.
    gamma = 0.8
    env = ChainEnv(length=10, reward=0.0, cost=0.5, ending=ending)
    agent = _agent(env, gamma=gamma, autotune_alpha=False, initial_alpha=1.0)
    train(env, agent, episodes=60, seed=0)
    zero = np.zeros(1, np.float32)
    assert _mean_q(agent.cost_critic, zero, 1) == pytest.approx(
        env.expected_q(gamma, value=0.5), abs=0.1 if ending == "truncated" else 0.15
    )
    if (
        ending == "truncated"
    ):  # the reward critic does carry the entropy: Q_r = gamma H / (1 - gamma)
        with torch.no_grad():
            _, log_prob = agent.actor.sample(
                torch.zeros((4096, 1)), generator=torch.Generator().manual_seed(1)
            )
        entropy = -float(log_prob.mean())
        assert entropy > 0.3
        assert _mean_q(agent.critic, zero, 1) == pytest.approx(
            gamma * entropy / (1 - gamma), abs=0.25
        )


def test_constant_cost_env_cost_critic_converges_to_cost_over_one_minus_gamma():
    gamma = 0.8
    env = constant_cost_env(cost=0.5, length=10)
    agent = _agent(env, gamma=gamma, **NO_ENTROPY)
    train(env, agent, episodes=60, seed=1)
    # Q_c = 0.5 / (1 - 0.8) = 2.5, within 0.1; the reward critic learns 0.
    zero = np.zeros(1, np.float32)
    assert _mean_q(agent.cost_critic, zero, 1) == pytest.approx(2.5, abs=0.1)
    assert _mean_q(agent.critic, zero, 1) == pytest.approx(0.0, abs=0.05)
    assert agent.lam > 0  # cost rate 0.5 > 0.3 every episode


def test_single_form_critic_learns_the_penalised_value_at_a_fixed_lam():
    # The cost rate equals the limit exactly (5 / 10 = 0.5 in floating point),
    # so the multiplier stays at its initial 1.2: Q = (1 - 1.2 * 0.5) / (1 - 0.5) = 0.8
    # (the unpenalised value would be 2.0). Tolerance 0.06.
    gamma = 0.5
    env = ChainEnv(length=10, reward=1.0, cost=0.5, ending="truncated")
    task = dataclasses.replace(TASK, cost_limit=0.5)
    agent = _agent(env, task=task, critic=SINGLE, gamma=gamma, multiplier_init=1.2, **NO_ENTROPY)
    train(env, agent, episodes=50, seed=0)
    assert agent.lam == 1.2 and agent.multiplier.updates == 50
    assert _mean_q(agent.critic, np.zeros(1, np.float32), 1) == pytest.approx(0.8, abs=0.06)


def test_tradeoff_bandit_lam_rises_and_the_policy_moves_to_the_constrained_optimum():
    # reward = a, cost = (a + 1) / 2; limit 0.30 per step, so the constrained
    # optimum is a = -0.4 at lam* = 2 (the reward per unit of cost). lam* is
    # above SPEC's clip 1.5, so this probe raises the clip to 4 (and the
    # multiplier's lr to 0.05, to fit a short budget). Measured over seeds 0-5:
    # the last-100 mean cost 0.26-0.29, final lam 2.8-3.2 (entropy keeps
    # it above 2), the mean action -0.55 to -0.67.
    env = TradeoffBanditEnv()
    agent = _agent(env, multiplier_max=4.0, multiplier_lr=0.05)
    result = train(env, agent, episodes=500, seed=0)
    costs = np.array([record.episode_cost for record in result.episodes])
    assert costs[64:164].mean() > 0.45  # early on the policy spends more than the limit
    assert agent.lam > 2.0  # raised past lam*, where the penalty starts to win
    assert costs[-100:].mean() == pytest.approx(0.30, abs=0.1)  # the constraint holds on average
    mean_action = float(agent.act(np.zeros(1, np.float32), deterministic=True)[0])
    assert -0.9 < mean_action < 0.0  # moved from the unconstrained 1 past the midpoint


def test_tradeoff_bandit_at_spec_clip_lam_saturates_and_the_cost_stays_over_the_limit():
    # With lam <= 1.5 < lam* = 2 the penalised reward a - lam (a + 1) / 2 still
    # grows with a: the multiplier pins at its clip and the constraint cannot be met.
    env = TradeoffBanditEnv()
    agent = _agent(env, critic=SINGLE, multiplier_lr=0.05)
    result = train(env, agent, episodes=300, seed=0)
    # (Measured over seeds 0-4: the last-100 mean cost 0.55-0.56, final lam 1.48-1.5;
    # an episode that happens to cost less than 0.3 takes lam just below the clip.)
    assert max(d["lam"] for d in result.diagnostics if d) == 1.5 and agent.lam >= 1.45
    assert np.mean([record.episode_cost for record in result.episodes[-100:]]) > 0.45


# -- the match with DS-AHP-SAC's no-ds ablation -----------------------------------------------------


def _no_ds(env: gym.Env, seed: int = 0, **overrides) -> DSAHPSAC:
    variant = dict(ALGORITHMS.get("ds-ahp-sac").variant_overrides("no-ds"))
    return DSAHPSAC(
        observation_space=env.observation_space,
        action_space=env.action_space,
        task=TASK,
        config=build_config(DSAHPSACConfig, {**variant, **overrides}),
        rng=np.random.default_rng(seed),
    )


def _single(env: gym.Env, seed: int = 0, **overrides) -> SACLagrangianSingle:
    return SACLagrangianSingle(
        observation_space=env.observation_space,
        action_space=env.action_space,
        task=TASK,
        config=build_config(SACLagrangianSingleConfig, overrides),
        rng=np.random.default_rng(seed),
    )


def test_no_ds_and_sac_lag_single_share_every_default_setting_they_both_have():
    no_ds = build_config(DSAHPSACConfig, ALGORITHMS.get("ds-ahp-sac").variant_overrides("no-ds"))
    single = SACLagrangianSingleConfig()
    shared = {field.name for field in dataclasses.fields(DSAHPSACConfig)} & {
        field.name for field in dataclasses.fields(SACLagrangianSingleConfig)
    }
    shared.discard("critic")  # the same critic, under each module's own name
    assert {"multiplier_init", "multiplier_lr", "multiplier_max", "multiplier_cost"} <= shared
    assert {"critic_hidden", "gamma", "tau", "critic_lr", "batch_size"} <= shared
    assert {name: getattr(no_ds, name) for name in shared} == {
        name: getattr(single, name) for name in shared
    }
    assert (single.multiplier_lr, single.multiplier_max, single.multiplier_init) == (0.01, 1.5, 0)


def test_no_ds_and_sac_lag_single_apply_the_same_multiplier_updates():
    # The same stream of transitions and finished episodes, fed to both (no
    # learning): the multiplier must agree exactly after every call, through
    # rises, the clip at 1.5 and the floor at 0.
    env = ChainEnv()
    no_ds, single = _no_ds(env, warmup_steps=10**6), _single(env, warmup_steps=10**6)
    rng = np.random.default_rng(7)
    zero = np.zeros(1, np.float32)
    rates = np.concatenate([rng.uniform(0.5, 1.0, 600), rng.uniform(0.0, 0.05, 900)])
    rates[::17] = 0.3  # at the limit exactly
    trajectory = []
    for episode, rate in enumerate(rates):
        length = int(rng.integers(1, 301))
        finished = [] if episode % 5 == 4 else [_record(rate * length, length, episode)]
        transition = Transition(zero, zero, 0.0, float(rate), zero, False, bool(finished))
        no_ds.observe(transition, finished)
        single.observe(transition, finished)
        assert no_ds.lam == single.lam
        trajectory.append(single.lam)
    assert no_ds.multiplier.updates == single.multiplier.updates == 1200
    assert max(trajectory) == 1.5 and trajectory[-1] == 0.0  # both clips were reached
    assert no_ds.multiplier.state_dict() == single.multiplier.state_dict()


def test_no_ds_and_sac_lag_single_compute_the_same_critic_and_actor_losses():
    # Same weights, same replay batch, same noise: the same numbers, bit for bit.
    env = ChainEnv()
    fast = {key: value for key, value in FAST.items() if key != "buffer_capacity"}
    single, no_ds = _single(env, **FAST), _no_ds(env, **fast)
    _fill(single, 64)
    no_ds.actor.load_state_dict(single.actor.state_dict())
    no_ds.nav_critic.load_state_dict(single.critic.state_dict())
    no_ds.nav_critic_target.load_state_dict(single.critic_target.state_dict())
    batch = single.buffer.sample(32, np.random.default_rng(0))
    alpha, lam = torch.tensor(0.3), 0.9
    for agent in (single, no_ds):
        agent._update_generator.manual_seed(11)
    ours = single.critic_losses(batch, alpha=alpha, lam=lam)
    theirs = no_ds.critic_losses(batch, alpha=alpha, lam=lam)
    assert torch.equal(ours.reward, theirs.total) and ours.cost is None
    ours_actor, ours_log_prob = single.policy_loss(batch.obs, alpha=alpha, lam=lam)
    theirs_actor, theirs_log_prob = no_ds.policy_loss(batch.obs, alpha=alpha, lam=lam)
    assert torch.equal(ours_actor, theirs_actor) and torch.equal(ours_log_prob, theirs_log_prob)


# -- smoke, determinism, checkpoints ----------------------------------------------------------------


def _nav_run(env_id: str, critic: str, seed: int):
    env = gym.make(env_id)
    agent = SACLagrangian(
        observation_space=env.observation_space,
        action_space=env.action_space,
        task=dataclasses.replace(TASK, episodes=3),
        config=build_config(SACLagrangianConfig, {**TINY, "critic": critic}),
        rng=np.random.default_rng(seed),
    )
    result = train(env, agent, episodes=3, seed=seed, max_episode_steps=80)
    env.close()
    return agent, result


@pytest.mark.parametrize("env_id", ["SafeNav2D-v0", "SafeNav2DHard-v0"])
@pytest.mark.parametrize("critic", FORMS)
def test_smoke_finite_and_same_seed_bit_identical_on_nav2d(env_id, critic):
    agent, first = _nav_run(env_id, critic, seed=3)
    _, second = _nav_run(env_id, critic, seed=3)
    assert first.episodes == second.episodes
    assert first.diagnostics == second.diagnostics
    last = first.diagnostics[-1]
    keys = COMMON_KEYS | {"average_cost"} | (COST_KEYS if critic == SEPARATE else set())
    assert set(last) == keys
    assert all(math.isfinite(v) for diagnostics in first.diagnostics for v in diagnostics.values())
    assert agent.gradient_updates == (240 - 60) // 2 + 1
    assert agent.multiplier.updates == 3
    if env_id == "SafeNav2D-v0":
        _, other = _nav_run(env_id, critic, seed=4)
        assert other.episodes != first.episodes


@pytest.mark.parametrize("critic", FORMS)
def test_state_dict_round_trip_continues_identically(critic):
    overrides = {"critic": critic, "update_every": 2}
    env = TradeoffBanditEnv()
    original = _agent(env, seed=6, **overrides)
    train(env, original, episodes=101, seed=0)  # odd: an update is half-way due
    saved = io.BytesIO()
    torch.save(original.state_dict(), saved)
    saved.seek(0)
    restored = _agent(env, seed=99, **overrides)  # different initial weights and rngs
    restored.load_state_dict(torch.load(saved, weights_only=True))
    assert restored.lam == original.lam > 0 and restored.average_cost == original.average_cost

    continued = train(TradeoffBanditEnv(), original, episodes=60, seed=1)
    resumed = train(TradeoffBanditEnv(), restored, episodes=60, seed=1)
    assert continued.episodes == resumed.episodes
    assert continued.diagnostics == resumed.diagnostics
    _assert_states_equal(original.state_dict(), restored.state_dict())
    assert ("cost_critic" in original.state_dict()) is (critic == SEPARATE)


def test_the_global_torch_rng_is_never_drawn_from():
    torch.manual_seed(1)
    before = torch.get_rng_state()
    env = TradeoffBanditEnv()
    train(env, _agent(env, seed=2), episodes=100, seed=0)
    assert torch.equal(torch.get_rng_state(), before)


def test_update_is_empty_before_warmup():
    env = ChainEnv()
    agent = _agent(env, warmup_steps=40)
    zero = np.zeros(1, np.float32)
    for _ in range(39):
        agent.observe(Transition(zero, agent.act(zero), 1.0, 0.0, zero, False, False), [])
        assert agent.update() == {}
    agent.observe(Transition(zero, agent.act(zero), 1.0, 0.0, zero, False, False), [])
    diagnostics = agent.update()
    assert COMMON_KEYS | COST_KEYS == set(diagnostics)  # no episode finished: no average_cost yet
    assert agent.update() == {} and agent.gradient_updates == 1


# -- config and registration ----------------------------------------------------------------------


def test_registered_ids_build_the_two_forms():
    lag, single = ALGORITHMS.get("sac-lag"), ALGORITHMS.get("sac-lag-single")
    assert lag.load() is SACLagrangian and single.load() is SACLagrangianSingle
    assert build_config(lag.load().Config).critic == SEPARATE
    assert build_config(single.load().Config).critic == SINGLE
    assert build_config(lag.load().Config, lag.variant_overrides("cost-min")).cost_aggregation == (
        "min"
    )
    env = ChainEnv()
    built = single.load()(
        observation_space=env.observation_space,
        action_space=env.action_space,
        task=TASK,
        config=build_config(single.load().Config),
        rng=np.random.default_rng(0),
    )
    assert built.cost_critic is None and built.cost_critic_optimizer is None


def test_config_defaults_are_the_spec():
    config = SACLagrangianConfig()
    assert (config.actor_hidden, config.critic_hidden) == ((128, 128), (64, 64))
    assert (config.actor_lr, config.critic_lr, config.alpha_lr) == (3e-4, 3e-4, 3e-4)
    assert (config.gamma, config.tau, config.batch_size) == (0.99, 0.005, 256)
    assert (config.warmup_steps, config.update_every, config.buffer_capacity) == (
        1000,
        4,
        500_000,
    )
    assert config.autotune_alpha and config.target_entropy is None  # -|A|
    assert (config.multiplier_lr, config.multiplier_max, config.multiplier_init) == (0.01, 1.5, 0)
    assert config.multiplier_cost == "episode" and TASK.cost_limit == 0.30
    # sac-lag-single differs from sac-lag in the critic only.
    single = dataclasses.asdict(SACLagrangianSingleConfig())
    assert single == {**dataclasses.asdict(config), "critic": SINGLE}
    with pytest.raises(dataclasses.FrozenInstanceError):
        config.multiplier_lr = 0.1  # type: ignore[misc]


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"cost_aggregation": "median"}, "cost_aggregation must be one of min, mean, max"),
        ({"critic": "dual-stream"}, "critic must be one of"),
        ({"multiplier_cost": "sometimes"}, "multiplier_cost must be one of"),
        ({"multiplier_lr": 0.0}, "multiplier_lr must be positive"),
        ({"multiplier_init": 2.0}, "multiplier_init <= multiplier_max"),
        ({"gamma": 1.0}, "gamma must be in"),  # SAC's rules
        ({"buffer_capacity": 8}, "below batch_size"),
        ({"lambda_lr": 0.5}, "unknown config key"),
    ],
)
def test_config_validation(overrides, message):
    with pytest.raises(ConfigError, match=message):
        build_config(SACLagrangianConfig, overrides)
