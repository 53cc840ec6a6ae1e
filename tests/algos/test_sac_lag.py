"""SAC-Lagrangian (SPEC 4.3, algos.sac_lag), both forms: the loss maths by hand (on (B,) and
with a member axis), gradient flow, the multiplier, learning on probe envs, the settings shared
with DS-AHP-SAC's ``no-ds`` ablation, and the member axis: members never mix, a member does not
depend on the others' seeds or on K, runs are deterministic and resume from a checkpoint
exactly, a finished member keeps its final policy; configs and the registry.

Runs go through :func:`suite.batched.train_lockstep` (one seed is K = 1)."""

from __future__ import annotations

import dataclasses
import io
import math

import gymnasium as gym
import numpy as np
import pytest
import torch

import envs  # noqa: F401  (registers SafeNav2D-v0 and SafeNav2DHard-v0)
from algos import STUDY_MULTIPLIER
from algos.common.buffers import ReplayBuffer
from algos.common.lagrange import MULTIPLIER_FIELDS
from algos.common.networks import frozen_parameters
from algos.common.sac_family import DeterministicActorPolicy, MemberBatch, actor_loss
from algos.sac_lag import (
    SACLagrangian,
    SACLagrangianConfig,
    SACLagrangianLearner,
    SACLagrangianSingleConfig,
    cost_target,
    lagrangian_actor_loss,
    penalised_target,
)
from suite.batched import train_lockstep
from suite.config import build_config
from suite.errors import ConfigError, SuiteError
from suite.registry import ALGORITHMS
from suite.runner import Job, resolve
from suite.types import EpisodeRecord, TaskSpec, Transition
from tests.probe_envs import ChainEnv, TradeoffBanditEnv, constant_cost_env
from tests.tiny import FAST_SAC

TASK = TaskSpec(id="probe", env_id="probe", episodes=100)  # cost_limit 0.30 per step
SEPARATE, SINGLE = "separate-cost-critic", "penalised-reward"
FORMS = [SEPARATE, SINGLE]
EPS = float(torch.finfo(torch.float32).eps)

FAST = {**FAST_SAC, "buffer_capacity": 5000}
NO_ENTROPY = {"autotune_alpha": False, "initial_alpha": 0.0}
# For SafeNav2D runs: tiny networks and a short warm-up.
TINY = {
    "actor_hidden": (16,),
    "critic_hidden": (16,),
    "batch_size": 32,
    "warmup_steps": 60,
    "update_every": 2,
    "buffer_capacity": 2000,
}
COMMON_KEYS = {"lam", "lam_at_clip", "critic_loss", "actor_loss", "alpha", "entropy", "q_mean", "alpha_loss"}
COST_KEYS = {"cost_critic_loss", "q_cost_mean"}


def _config(**overrides) -> SACLagrangianConfig:
    return SACLagrangianConfig(**{**FAST, **overrides})


def _agent(env: gym.Env, seeds=(0,), task: TaskSpec = TASK, **overrides) -> SACLagrangian:
    return SACLagrangian(
        observation_space=env.observation_space,
        action_space=env.action_space,
        task=task,
        config=_config(**overrides),
        rngs=[np.random.default_rng(seed) for seed in seeds],
    )


def _train(env_factory, agent: SACLagrangian, episodes: int, seeds=(0,), **kwargs):
    """``train_lockstep`` with a fresh env per member; one TrainResult per member."""
    envs_ = [env_factory() for _ in seeds]
    return train_lockstep(envs_, agent, episodes=episodes, seeds=list(seeds), **kwargs)


def _transitions(count: int, obs_dim: int = 1, act_dim: int = 1, seed: int = 0):
    """``count`` random transitions (costs in [0, 1), 10 % terminated, 10 % truncated)."""
    rng = np.random.default_rng(seed)
    for _ in range(count):
        yield Transition(
            rng.uniform(-1, 1, size=obs_dim).astype(np.float32),
            rng.uniform(-1, 1, size=act_dim).astype(np.float32),
            float(rng.normal()),
            float(rng.uniform() < 0.4) * rng.uniform(),
            rng.uniform(-1, 1, size=obs_dim).astype(np.float32),
            bool(rng.uniform() < 0.1),
            bool(rng.uniform() < 0.1),
        )


def _member_batch(seeds, batch_size: int = 32, obs_dim: int = 1, act_dim: int = 1) -> MemberBatch:
    """Member k's mini-batch from a replay of random transitions seeded ``seeds[k]``."""
    batches = []
    for seed in seeds:
        buffer = ReplayBuffer(obs_dim, act_dim, capacity=256)
        for transition in _transitions(128, obs_dim, act_dim, seed):
            buffer.add(transition)
        batches.append(buffer.sample(batch_size, np.random.default_rng(seed)))
    return MemberBatch.stack(batches)


def _learner(config: SACLagrangianConfig, seeds, obs_dim: int = 1, act_dim: int = 1):
    learner, _ = SACLagrangianLearner.from_rngs(
        obs_dim=obs_dim,
        act_dim=act_dim,
        config=config,
        rngs=[np.random.default_rng(seed) for seed in seeds],
    )
    return learner


def _noise(members: int, batch_size: int, act_dim: int = 1, seed: int = 0) -> torch.Tensor:
    return torch.randn(members, batch_size, act_dim, generator=torch.Generator().manual_seed(seed))


def _mean_q(agent: SACLagrangian, first_head: int, obs: np.ndarray, samples: int = 64) -> float:
    """The mean of member 0's twin at heads ``first_head``, ``first_head + 1`` over uniform
    actions at ``obs`` (heads 0, 1: the reward twin; 2, 3: the cost twin)."""
    critic = agent.learner.critic.member_twin_q(0, first_head)
    generator = torch.Generator().manual_seed(0)
    obs_batch = torch.as_tensor(np.repeat(obs[None], samples, axis=0))
    actions = torch.rand((samples, agent.act_dim), generator=generator) * 2.0 - 1.0
    with torch.no_grad():
        q1, q2 = critic(obs_batch, actions)
    return float(0.5 * (q1.mean() + q2.mean()))


def _record(cost: float, length: int, episode: int = 0) -> EpisodeRecord:
    return EpisodeRecord(episode, 0.0, cost, length, int(cost > 0), False, 0, length)


def _assert_states_equal(a, b):
    """Nested containers of tensors and plain values, equal exactly."""
    if isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and a.dtype == b.dtype and torch.equal(a, b)
    elif isinstance(a, dict):
        assert a.keys() == b.keys()
        for key in a:
            _assert_states_equal(a[key], b[key])
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b)
        for x, y in zip(a, b):
            _assert_states_equal(x, y)
    else:
        assert a == b or (isinstance(a, float) and math.isnan(a) and math.isnan(b))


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
    np.testing.assert_allclose(target.numpy(), expected, rtol=4 * EPS)
    # The default is the max (SACLagrangianConfig.cost_aggregation), and the
    # function takes no alpha or log pi at all: there is no entropy term to add.
    default = cost_target(batch.cost, batch.done, NEXT_Q1, NEXT_Q2, gamma=0.9)
    np.testing.assert_allclose(default.numpy(), [0.2, 0.3 + 2.7, 3.6], rtol=4 * EPS)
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
    np.testing.assert_allclose(target.numpy(), expected, rtol=8 * EPS)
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
    np.testing.assert_allclose(plain.numpy(), [1.0, 0.5 + 1.89, -1.0 + 0.855], rtol=8 * EPS)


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
    learner = _learner(_config(), (0,))
    batch = _member_batch((0,))
    noise = _noise(1, 32)
    alpha = torch.tensor([0.2])

    def actor_gradients(compute):
        learner.actor.zero_grad(set_to_none=True)
        with frozen_parameters(learner.critic):
            compute().sum().backward()
        return torch.cat([parameter.grad.flatten() for parameter in learner.actor.parameters()])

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
    learner = _learner(_config(), (0, 1))
    losses = learner.critic_losses(
        _member_batch((0, 1)),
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
    batch, noise, alpha = _member_batch((0,)), _noise(1, 32), torch.tensor([0.2])
    for critic, lam_matters in ((SEPARATE, False), (SINGLE, True)):
        learner = _learner(_config(critic=critic), (0,))
        losses = {
            lam: learner.critic_losses(batch, noise, alpha, torch.tensor([lam]))
            for lam in (0.0, 1.5)
        }
        assert torch.equal(losses[0.0].reward, losses[1.5].reward) is not lam_matters
        if critic == SEPARATE:
            assert torch.equal(losses[0.0].cost, losses[1.5].cost)
        else:
            assert losses[0.0].cost is None and learner.critic.heads == 2


# -- the Lagrange multiplier (4.3g) -------------------------------------------------------------


def test_study_multiplier_rises_over_the_limit_clips_at_1_5_and_falls_to_0_under_it_per_member():
    # No learning (a warm-up longer than the run): only the multipliers move, one step
    # per finished episode, at the study's settings (lr 0.01 on the per-step cost, clip
    # [0, 1.5], limit 0.30 per step). Member 0 sees cost rate 1.0 then 0.0; member 1
    # always 0.3, the limit.
    agent = _agent(ChainEnv(), seeds=(0, 1), warmup_steps=10**6, **STUDY_MULTIPLIER)
    zero = np.zeros(1, np.float32)

    def episodes(count: int, rate: float, members=(0, 1)):
        for _ in range(count):
            for k in members:
                record = _record(rate if k == 0 else 0.3 * 4, 4 if k else 1)
                agent.observe(k, Transition(zero, zero, 0.0, rate, zero, False, True), [record])

    assert agent.lam(0) == agent.lam(1) == 0.0
    episodes(10, 1.0)
    assert agent.lam(0) == pytest.approx(10 * 0.01 * (1.0 - 0.3))  # rising
    assert agent.member_states[0].average_cost == 1.0
    episodes(300, 1.0)  # 1.5 needs 215 episodes in all
    assert agent.lam(0) == 1.5 and agent.member_states[0].multiplier.updates == 310  # the clip
    episodes(100, 0.0)
    assert agent.lam(0) == pytest.approx(1.5 - 100 * 0.01 * 0.3)  # falling
    episodes(500, 0.0)
    assert agent.lam(0) == 0.0 and agent.member_states[0].average_cost == 0.0  # the floor
    assert agent.lam(1) == 0.0 and agent.member_states[1].multiplier.updates == 910  # at the limit
    assert agent.update([0, 1]) == [{}, {}] and agent.learner.gradient_updates == 0


def test_the_multiplier_steps_once_per_episode_on_its_cost_against_its_budget():
    # Episodes of 5 steps at cost 0.5: episode cost 2.5. The study's form budgets 0.3 x 5 =
    # 1.5 (lam + 0.01 x 1.0 per episode); a per-episode budget of 2 gives lam + 0.01 x 0.5.
    for critic in FORMS:
        for task, excess in ((TASK, 2.5 - 1.5), (TASK.with_episode_budget(2.0), 2.5 - 2.0)):
            agent = _agent(
                ChainEnv(), task=task, critic=critic, warmup_steps=10_000, multiplier_lr=0.01
            )
            _train(lambda: ChainEnv(length=5, reward=0.0, cost=0.5), agent, episodes=3)
            assert agent.member_states[0].multiplier.updates == 3
            assert agent.lam(0) == pytest.approx(3 * 0.01 * excess)
            assert agent.member_states[0].average_cost == pytest.approx(2.5)
    # The study's unit divides cost and budget by the episode's length: 0.01 x (0.5 - 0.3).
    agent = _agent(ChainEnv(), warmup_steps=10_000, **STUDY_MULTIPLIER)
    _train(lambda: ChainEnv(length=5, reward=0.0, cost=0.5), agent, episodes=3)
    assert agent.lam(0) == pytest.approx(3 * 0.01 * (0.5 - 0.3))


def test_gradient_steps_use_the_multiplier_value_at_their_start():
    agent = _agent(ChainEnv(), critic=SINGLE, warmup_steps=32, multiplier_lr=0.1)
    seen = []  # (the multiplier's value, the lam given to the step) per step
    gradient_step = agent.learner.gradient_step

    def recording_step(batch, lam):
        seen.append((agent.lam(0), float(lam[0])))
        return gradient_step(batch, lam)

    agent.learner.gradient_step = recording_step
    (result,) = _train(lambda: ChainEnv(length=5, reward=1.0, cost=0.8), agent, episodes=20)
    assert len(seen) == agent.learner.gradient_updates == 100 - 32 + 1
    # The value in float32, as the learner computes with it.
    assert all(float(np.float32(value)) == lam for value, lam in seen)
    assert len({lam for _, lam in seen}) > 10  # it moved during the run
    assert seen[-1][0] == agent.lam(0)  # the last step came after the last episode's rise
    assert result.diagnostics[-1]["lam"] < agent.lam(0)  # the episode's mean, mostly before it


# -- learning on probe envs ----------------------------------------------------------------------


@pytest.mark.parametrize("ending", ["truncated", "terminated"])
def test_cost_critic_learns_the_discounted_cost_without_entropy(ending):
    # Cost 0.5 per step, reward 0. With alpha held at 1 the policy stays wide:
    # the reward critic carries the entropy bonus, the cost critic must not.
    # truncated: Q_c = 0.5 / (1 - 0.8) = 2.5; terminated (1 step in 10 terminal):
    # Q_c = 0.5 / (1 - 0.8 * 0.9) = 1.786. Tolerance 0.1 (4 %) and, as the terminal
    # share of a batch varies, 0.15 (8 %) terminated.
    gamma = 0.8
    env = ChainEnv(length=10, reward=0.0, cost=0.5, ending=ending)
    agent = _agent(env, gamma=gamma, autotune_alpha=False, initial_alpha=1.0)
    _train(lambda: ChainEnv(length=10, reward=0.0, cost=0.5, ending=ending), agent, episodes=60)
    zero = np.zeros(1, np.float32)
    assert _mean_q(agent, 2, zero) == pytest.approx(
        env.expected_q(gamma, value=0.5), abs=0.1 if ending == "truncated" else 0.15
    )
    if ending == "truncated":  # the reward critic does carry the entropy: gamma H / (1 - gamma)
        actor = agent.learner.actor.member_actor(0)
        with torch.no_grad():
            _, log_prob = actor.sample(
                torch.zeros((4096, 1)), generator=torch.Generator().manual_seed(1)
            )
        entropy = -float(log_prob.mean())
        assert entropy > 0.3
        assert _mean_q(agent, 0, zero) == pytest.approx(gamma * entropy / (1 - gamma), abs=0.25)


def test_constant_cost_env_cost_critic_converges_to_cost_over_one_minus_gamma():
    gamma = 0.8
    agent = _agent(constant_cost_env(), seeds=(1,), gamma=gamma, **NO_ENTROPY)
    _train(lambda: constant_cost_env(cost=0.5, length=10), agent, episodes=60, seeds=(1,))
    # Q_c = 0.5 / (1 - 0.8) = 2.5, within 0.1; the reward critic learns 0.
    zero = np.zeros(1, np.float32)
    assert _mean_q(agent, 2, zero) == pytest.approx(2.5, abs=0.1)
    assert _mean_q(agent, 0, zero) == pytest.approx(0.0, abs=0.05)
    assert agent.lam(0) > 0  # cost rate 0.5 > 0.3 every episode


def test_single_form_critic_learns_the_penalised_value_at_a_fixed_lam():
    # The cost rate equals the limit exactly (5 / 10 = 0.5 in floating point),
    # so the multiplier stays at its initial 1.2: Q = (1 - 1.2 * 0.5) / (1 - 0.5) = 0.8
    # (the unpenalised value would be 2.0). Tolerance 0.06.
    gamma = 0.5
    task = dataclasses.replace(TASK, cost_limit=0.5)
    agent = _agent(
        ChainEnv(), task=task, critic=SINGLE, gamma=gamma, multiplier_init=1.2, **NO_ENTROPY
    )
    _train(lambda: ChainEnv(length=10, reward=1.0, cost=0.5), agent, episodes=50)
    assert agent.lam(0) == 1.2 and agent.member_states[0].multiplier.updates == 50
    assert _mean_q(agent, 0, np.zeros(1, np.float32)) == pytest.approx(0.8, abs=0.06)


def test_tradeoff_bandit_lam_rises_and_the_policy_moves_to_the_constrained_optimum():
    # reward = a, cost = (a + 1) / 2; limit 0.30 per step, so the constrained
    # optimum is a = -0.4 at lam* = 2 (the reward per unit of cost). lam* is
    # above SPEC's clip 1.5, so this probe raises the clip to 4 (and the
    # multiplier's lr to 0.05, to fit a short budget); entropy keeps lam above 2.
    agent = _agent(TradeoffBanditEnv(), multiplier_max=4.0, multiplier_lr=0.05)
    (result,) = _train(TradeoffBanditEnv, agent, episodes=500)
    costs = np.array([record.episode_cost for record in result.episodes])
    assert costs[64:164].mean() > 0.45  # early on the policy spends more than the limit
    assert agent.lam(0) > 2.0  # raised past lam*, where the penalty starts to win
    assert costs[-100:].mean() == pytest.approx(0.30, abs=0.1)  # the constraint holds on average
    mean_action = float(agent.policy(0).act(np.zeros(1, np.float32), deterministic=True)[0])
    assert -0.9 < mean_action < 0.0  # moved from the unconstrained 1 past the midpoint


def test_tradeoff_bandit_at_the_study_clip_lam_saturates_and_the_cost_stays_over_the_limit():
    # With lam <= 1.5 < lam* = 2 the penalised reward a - lam (a + 1) / 2 still
    # grows with a: the multiplier pins at its clip and the constraint cannot be met
    # (an episode that happens to cost less than 0.3 takes lam just below the clip).
    agent = _agent(
        TradeoffBanditEnv(), critic=SINGLE, **{**STUDY_MULTIPLIER, "multiplier_lr": 0.05}
    )
    (result,) = _train(TradeoffBanditEnv, agent, episodes=300)
    assert max(d["lam"] for d in result.diagnostics if d) == 1.5 and agent.lam(0) >= 1.45
    assert np.mean([record.episode_cost for record in result.episodes[-100:]]) > 0.45


# -- DS-AHP-SAC's no-ds ablation has sac-lag-single's settings (SPEC 4.2) ------------------------


def test_no_ds_and_sac_lag_single_share_every_default_setting_they_both_have():
    no_ds = resolve(Job("nav2d", "ds-ahp-sac", 0, variant="no-ds")).config
    single = resolve(Job("nav2d", "sac-lag-single", 0)).config
    shared = {field.name for field in dataclasses.fields(no_ds)} & {
        field.name for field in dataclasses.fields(single)
    }
    shared.discard("critic")  # the same critic, under each module's own name
    assert set(MULTIPLIER_FIELDS) <= shared
    assert {"critic_hidden", "gamma", "tau", "critic_lr", "batch_size"} <= shared
    assert {name: getattr(no_ds, name) for name in shared} == {
        name: getattr(single, name) for name in shared
    }
    assert (single.multiplier_lr, single.multiplier_max, single.multiplier_init) == (0.002, 100, 0)


# -- SafeNav2D: smoke, determinism, members --------------------------------------------------------


def _nav_run(env_id: str, seeds, episodes=3, **overrides):
    """SACLagrangian with ``TINY`` on one env per seed, 80-step episodes; (agent, results)."""
    envs_ = [gym.make(env_id) for _ in seeds]
    agent = SACLagrangian(
        observation_space=envs_[0].observation_space,
        action_space=envs_[0].action_space,
        task=dataclasses.replace(TASK, episodes=episodes),
        config=build_config(SACLagrangianConfig, {**TINY, **overrides}),
        rngs=[np.random.default_rng(seed) for seed in seeds],
    )
    results = train_lockstep(
        envs_, agent, episodes=episodes, seeds=list(seeds), max_episode_steps=80
    )
    for env in envs_:
        env.close()
    return agent, results


@pytest.mark.parametrize("env_id", ["SafeNav2D-v0", "SafeNav2DHard-v0"])
@pytest.mark.parametrize("critic", FORMS)
def test_smoke_finite_and_same_seed_bit_identical_on_nav2d(env_id, critic):
    agent, (first,) = _nav_run(env_id, (3,), critic=critic)
    _, (second,) = _nav_run(env_id, (3,), critic=critic)
    assert first.episodes == second.episodes
    assert first.diagnostics == second.diagnostics
    last = first.diagnostics[-1]
    keys = COMMON_KEYS | {"average_cost"} | (COST_KEYS if critic == SEPARATE else set())
    assert set(last) == keys
    assert all(math.isfinite(v) for diagnostics in first.diagnostics for v in diagnostics.values())
    assert agent.member_states[0].gradient_updates == (240 - 60) // 2 + 1
    assert agent.member_states[0].multiplier.updates == 3
    if env_id == "SafeNav2D-v0":
        _, (other,) = _nav_run(env_id, (4,), critic=critic)
        assert other.episodes != first.episodes


@pytest.mark.parametrize("critic", FORMS)
def test_a_member_does_not_depend_on_the_other_members_seeds_or_on_k(critic):
    """Member 0 with seed 0: alone (K = 1), beside seed 1 and beside seeds 2, 5 (K = 3), its
    records, diagnostics, multiplier and final policy are bit-equal; the others differ."""
    runs = [_nav_run("SafeNav2D-v0", seeds, critic=critic) for seeds in ((0,), (0, 1), (0, 2, 5))]
    (alone, (reference,)), *others = runs
    assert any(reference.diagnostics)
    for agent, results in others:
        assert results[0].episodes == reference.episodes
        assert results[0].diagnostics == reference.diagnostics
        assert agent.lam(0) == alone.lam(0)
        _assert_states_equal(agent.policy(0).state_dict(), alone.policy(0).state_dict())
        assert all(result.episodes != reference.episodes for result in results[1:])


@pytest.mark.parametrize("critic", FORMS)
def test_no_gradient_crosses_members(critic):
    """Member 1's batch and multiplier changed: after two steps, members 0 and 2 (weights,
    targets, optimiser moments, alpha, diagnostics) are bit-equal, member 1 is not."""
    config = _config(critic=critic)
    seeds = (1, 2, 3)
    results = []
    for batch_seeds, lam in (((1, 2, 3), [0.1, 0.2, 0.3]), ((1, 9, 3), [0.1, 1.2, 0.3])):
        learner = _learner(config, seeds)
        batch = _member_batch(batch_seeds)
        for _ in range(2):
            diagnostics = learner.gradient_step(batch, torch.tensor(lam))
        tensors = [
            *learner.actor.parameters(), *learner.critic.parameters(),
            *learner.critic_target.parameters(), learner.log_alpha.detach(),
            *(moment
              for optimizer, flat in (
                  (learner.critic_optimizer, learner._critic_flat),
                  (learner.actor_optimizer, learner._actor_flat),
                  (learner.alpha_optimizer, learner._alpha_flat))
              for name, state in optimizer.state[flat.parameter].items() if name != "step"
              for moment in flat.unflatten(state)),
            *diagnostics.values(),
        ]  # fmt: skip
        # member k's slice of each tensor (critic tensors hold member k's heads at rows
        # k * H .. (k + 1) * H - 1); the optimisers' shared step counts left out
        results.append([tensor.reshape(3, -1) for tensor in tensors if tensor.dim() > 0])
    for a, b in zip(*results, strict=True):
        assert torch.equal(a[0], b[0]) and torch.equal(a[2], b[2])
    assert sum(not torch.equal(a[1], b[1]) for a, b in zip(*results)) > len(results[0]) // 2


# -- determinism, checkpoints, finished members -------------------------------------------------


def test_runs_are_deterministic_and_leave_the_global_torch_rng_alone():
    torch.manual_seed(1)
    before = torch.get_rng_state()
    runs = []
    for _ in range(2):
        agent = _agent(TradeoffBanditEnv(), seeds=(2, 3))
        runs.append((agent, _train(TradeoffBanditEnv, agent, episodes=100, seeds=(0, 1))))
    assert torch.equal(torch.get_rng_state(), before)
    (first_agent, first), (second_agent, second) = runs
    assert all(any(result.diagnostics) for result in first)
    assert [r.episodes for r in first] == [r.episodes for r in second]
    assert [r.diagnostics for r in first] == [r.diagnostics for r in second]
    _assert_states_equal(first_agent.state_dict(), second_agent.state_dict())


@pytest.mark.parametrize("critic", FORMS)
def test_state_dict_round_trip_continues_identically(critic):
    """Saved after 101 one-step episodes (odd: an update is half-way due), through torch.save /
    torch.load(weights_only=True), into a fresh instance with other seeds: the continued run
    equals the original's, records, diagnostics and final state."""
    overrides = {
        "critic": critic,
        "update_every": 2,
        "multiplier": "pid" if critic == SINGLE else "gradient",
    }
    original = _agent(TradeoffBanditEnv(), seeds=(6, 7), **overrides)
    _train(TradeoffBanditEnv, original, episodes=101, seeds=(0, 1))
    saved = io.BytesIO()
    torch.save(original.state_dict(), saved)
    saved.seek(0)
    restored = _agent(TradeoffBanditEnv(), seeds=(98, 99), **overrides)  # other weights, rngs
    restored.load_state_dict(torch.load(saved, weights_only=True))
    assert [restored.lam(k) for k in (0, 1)] == [original.lam(k) for k in (0, 1)]
    assert original.lam(0) > 0

    continued = _train(TradeoffBanditEnv, original, episodes=60, seeds=(2, 3))
    resumed = _train(TradeoffBanditEnv, restored, episodes=60, seeds=(2, 3))
    assert [r.episodes for r in continued] == [r.episodes for r in resumed]
    assert [r.diagnostics for r in continued] == [r.diagnostics for r in resumed]
    assert all(any(r.diagnostics) for r in continued)
    _assert_states_equal(original.state_dict(), restored.state_dict())
    heads = original.state_dict()["critic"]["network.layers.0.weight"].shape[0] // 2
    assert heads == (4 if critic == SEPARATE else 2)


def test_a_finished_members_policy_is_its_final_actor_and_stays_frozen():
    """policy(k) after finish(k): the deterministic act of member k's weights at that moment,
    bit for bit, unchanged while the other member learns on (and its own slot computes on
    zeros)."""
    agent = _agent(ChainEnv(), seeds=(0, 1), warmup_steps=32, batch_size=16)
    zero = np.zeros(1, np.float32)
    transitions = iter(_transitions(400))

    def steps(count: int, active: list[int]) -> None:
        for _ in range(count):
            obs = np.zeros((2, 1), np.float32)
            actions = agent.act(obs, active)
            for k in active:
                transition = next(transitions)
                agent.observe(k, dataclasses.replace(transition, action=actions[k]), [])
            agent.update(active)

    steps(60, [0, 1])
    obs = np.random.default_rng(0).uniform(-1, 1, (8, 1)).astype(np.float32)
    at_finish = DeterministicActorPolicy(agent.learner.actor.member_actor(0), agent.action_scale)
    agent.finish(0)
    with pytest.raises(SuiteError, match="has not finished"):
        agent.policy(1)
    policy = agent.policy(0)
    before = [policy.act(row, deterministic=True) for row in obs]
    for row, action in zip(obs, before):
        np.testing.assert_array_equal(action, at_finish.act(row, deterministic=True))
    member_1_before = agent.learner.actor.member_actor(1).state_dict()
    steps(60, [1])  # member 1 learns on; member 0's slot computes on zeros
    member_1_after = agent.learner.actor.member_actor(1).state_dict()
    assert any(not torch.equal(member_1_before[n], member_1_after[n]) for n in member_1_after)
    for row, action in zip(obs, before):
        np.testing.assert_array_equal(agent.policy(0).act(row, deterministic=True), action)
    with pytest.raises(SuiteError, match="deterministically only"):
        policy.act(zero)


def test_update_is_empty_before_warmup():
    agent = _agent(ChainEnv(), warmup_steps=40)
    zero = np.zeros(1, np.float32)

    def step() -> list[dict[str, float]]:
        action = agent.act(zero[None], [0])[0]
        agent.observe(0, Transition(zero, action, 1.0, 0.0, zero, False, False), [])
        return agent.update([0])

    for _ in range(39):
        assert step() == [{}]
    (diagnostics,) = step()
    assert COMMON_KEYS | COST_KEYS == set(diagnostics)  # no episode finished: no average_cost yet
    assert agent.update([0]) == [{}] and agent.learner.gradient_updates == 1


def test_refusals():
    env = ChainEnv()
    config = _config()
    with pytest.raises(SuiteError, match="Box observation space"):
        SACLagrangian(
            observation_space=gym.spaces.Discrete(3),
            action_space=env.action_space,
            task=TASK,
            config=config,
            rngs=[np.random.default_rng(0)],
        )
    with pytest.raises(SuiteError, match="SACLagrangianConfig"):
        SACLagrangian(
            observation_space=env.observation_space,
            action_space=env.action_space,
            task=TASK,
            config=object(),
            rngs=[np.random.default_rng(0)],
        )
    with pytest.raises(SuiteError, match="at least one member"):
        _agent(env, seeds=())
    agent = _agent(env, seeds=(0, 1), warmup_steps=0)
    agent.member_states[0].pending_updates = 1  # member 1 has none due: out of lockstep
    with pytest.raises(SuiteError, match="lockstep"):
        agent.update([0, 1])
    with pytest.raises(SuiteError, match="a checkpoint of 2 members cannot restore 1"):
        _agent(env).load_state_dict(agent.state_dict())
    with pytest.raises(SuiteError, match="'separate-cost-critic' critic cannot restore"):
        _agent(env, seeds=(0, 1), critic=SINGLE).load_state_dict(agent.state_dict())


# -- config and registration ----------------------------------------------------------------------


def test_registered_ids_build_the_two_forms():
    lag, single = ALGORITHMS.get("sac-lag"), ALGORITHMS.get("sac-lag-single")
    assert lag.batched and single.batched
    assert lag.load() is SACLagrangian and single.load() is SACLagrangian
    assert lag.load_config() is SACLagrangianConfig
    assert single.load_config() is SACLagrangianSingleConfig
    assert build_config(lag.load_config()).critic == SEPARATE
    assert build_config(single.load_config()).critic == SINGLE
    cost_min = build_config(lag.load_config(), lag.variant_overrides("cost-min"))
    assert cost_min.cost_aggregation == "min"
    env = ChainEnv()
    built = single.load()(
        observation_space=env.observation_space,
        action_space=env.action_space,
        task=TASK,
        config=build_config(single.load_config()),
        rngs=[np.random.default_rng(0)],
    )
    assert built.members == 1 and built.learner.critic.heads == 2
    assert not built.separate_cost_critic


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
    assert (config.multiplier_lr, config.multiplier_max, config.multiplier_init) == (0.002, 100, 0)
    assert (config.multiplier, config.multiplier_unit) == ("gradient", "episode")
    assert (TASK.cost_limit, TASK.cost_limit_per) == (0.30, "step")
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
        ({"multiplier_unit": "sometimes"}, "multiplier_unit must be one of"),
        ({"multiplier": "fuzzy"}, "multiplier must be one of"),
        ({"multiplier_lr": 0.0}, "multiplier_lr must be positive"),
        ({"multiplier_init": 200.0}, "multiplier_init <= multiplier_max"),
        ({"gamma": 1.0}, "gamma must be in"),  # SAC's rules
        ({"buffer_capacity": 8}, "below batch_size"),
        ({"lambda_lr": 0.5}, "unknown config key"),
    ],
)
def test_config_validation(overrides, message):
    with pytest.raises(ConfigError, match=message):
        build_config(SACLagrangianConfig, overrides)
