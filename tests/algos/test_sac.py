"""SAC (SPEC 4.1): the loss maths by hand, learning on probe envs, the schedule, the member
axis (members never mix), determinism and checkpoints."""

from __future__ import annotations

import dataclasses
import io
import math

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

from algos.common.buffers import ReplayBuffer
from algos.common.sac_family import (
    MemberBatch,
    actor_loss,
    bellman_target,
    soft_critic_target,
    temperature_gradient,
    temperature_loss,
    twin_critic_loss,
)
from algos.sac import SAC, SACConfig, SACLearner
from suite.batched import train_lockstep
from suite.config import build_config
from suite.errors import ConfigError, SuiteError
from suite.types import TaskSpec, Transition
from tests.algos.by_hand import seeded_transitions
from tests.probe_envs import (
    PROBE_ENVS,
    BanditEnv,
    ChainEnv,
    ContextualBanditEnv,
    OneStepEnv,
    TwoStepEnv,
    WideBanditEnv,
)
from tests.states import assert_states_equal
from tests.tiny import FAST_SAC, NO_ENTROPY

TASK = TaskSpec(id="probe", env_id="probe", episodes=100)

# Small and fast: the probe envs need few parameters, and updates at every
# step with a larger tau let the tests converge in a few hundred updates.
FAST = {**FAST_SAC}


def _sac(env: gym.Env, seeds=(0,), **overrides) -> SAC:
    return SAC(
        observation_space=env.observation_space,
        action_space=env.action_space,
        task=TASK,
        config=SACConfig(**{**FAST, **overrides}),
        rngs=[np.random.default_rng(seed) for seed in seeds],
    )


def _train(env: gym.Env, sac: SAC, episodes: int, seed: int = 0):
    """One member on one env (K = 1), through the suite's lockstep loop."""
    return train_lockstep([env], sac, episodes=episodes, seeds=[seed])[0]


def _mean_q(sac: SAC, obs: np.ndarray, member: int = 0, samples: int = 64) -> tuple[float, float]:
    """Member ``member``'s Q^1 and Q^2 at ``obs``, averaged over uniform actions."""
    generator = torch.Generator().manual_seed(0)
    k = sac.members
    obs_batch = torch.as_tensor(np.broadcast_to(obs, (k, samples, obs.shape[-1])).copy())
    actions = torch.rand((k, samples, sac.act_dim), generator=generator) * 2.0 - 1.0
    with torch.no_grad():
        q = sac.learner.critic(obs_batch, actions)  # (K, 2, samples)
    return float(q[member, 0].mean()), float(q[member, 1].mean())


def _new_budget(sac: SAC) -> None:
    """The lockstep loop finishes a member at the end of its budget; training it again
    (a second budget on a fresh env) needs it unfinished."""
    for member in sac.member_states:
        member.finished = False


def _deterministic_action(sac: SAC, obs: np.ndarray, member: int = 0) -> np.ndarray:
    sac.finish(member)
    return sac.policy(member).act(obs, deterministic=True)


# -- the loss maths, by hand ------------------------------------------------------


def test_soft_critic_target_by_hand_with_terminated_and_truncated():
    buffer = ReplayBuffer(obs_dim=1, act_dim=1, capacity=8)
    zero = np.zeros(1, dtype=np.float32)
    for reward, terminated, truncated in [
        (1.0, True, False),
        (0.5, False, True),
        (-1.0, False, False),
    ]:
        buffer.add(Transition(zero, zero, reward, 0.0, zero, terminated, truncated))
    batch = buffer.batch(np.arange(3))
    next_q1 = torch.tensor([5.0, 2.0, 4.0])
    next_q2 = torch.tensor([6.0, 3.0, 1.0])
    next_log_prob = torch.tensor([0.3, -1.0, 0.5])
    target = soft_critic_target(
        batch.reward, batch.done, next_q1, next_q2, next_log_prob, gamma=0.9, alpha=0.1
    )
    expected = [
        1.0,  # terminated: no bootstrap at all
        0.5 + 0.9 * (min(2.0, 3.0) - 0.1 * -1.0),  # truncated: bootstraps, = 2.39
        -1.0 + 0.9 * (min(4.0, 1.0) - 0.1 * 0.5),  # ordinary step, = -0.145
    ]
    np.testing.assert_allclose(target.numpy(), expected, rtol=1e-6)
    # A cost critic's target: the same Bellman backup, without the entropy term.
    cost_target = bellman_target(
        torch.tensor([0.2, 0.3, 0.0]), batch.done, torch.minimum(next_q1, next_q2), gamma=0.9
    )
    np.testing.assert_allclose(cost_target.numpy(), [0.2, 0.3 + 0.9 * 2.0, 0.9 * 1.0], rtol=1e-6)


def test_critic_and_actor_losses_by_hand():
    q = torch.tensor([[1.0, 2.0], [0.0, 0.0]])  # (H=2, B=2)
    loss = twin_critic_loss(q, torch.tensor([1.0, 1.0]))
    assert loss.item() == pytest.approx((0.0 + 1.0) / 2 + (1.0 + 1.0) / 2)
    min_q = torch.minimum(torch.tensor([2.0, 1.0]), torch.tensor([3.0, 0.0]))
    loss = actor_loss(torch.tensor([-1.0, 0.5]), min_q, alpha=0.5)
    # mean(alpha * log_prob - min(q1, q2)) = mean(-0.5 - 2, 0.25 - 0)
    assert loss.item() == pytest.approx((-2.5 + 0.25) / 2)


def test_losses_reduce_over_the_last_axis_member_by_member():
    generator = torch.Generator().manual_seed(0)
    members, batch = 3, 11
    reward, next_log_prob, log_prob = (
        torch.randn(members, batch, generator=generator) for _ in range(3)
    )
    done = (torch.rand(members, batch, generator=generator) < 0.3).float()
    next_q = torch.randn(members, 2, batch, generator=generator)
    q = torch.randn(members, 2, batch, generator=generator)
    alpha = torch.tensor([0.1, 0.5, 2.0])
    target = soft_critic_target(
        reward, done, next_q[:, 0], next_q[:, 1], next_log_prob, gamma=0.9, alpha=alpha[:, None]
    )
    critic = twin_critic_loss(q, target)
    actor = actor_loss(log_prob, torch.minimum(q[:, 0], q[:, 1]), alpha[:, None])
    temperature = temperature_loss(alpha.log(), log_prob, -2.0)
    assert critic.shape == actor.shape == temperature.shape == (members,)
    for k in range(members):
        # The same functions on one member's (B,) rows give that member's entry, bit for bit.
        alone = soft_critic_target(
            reward[k], done[k], next_q[k, 0], next_q[k, 1], next_log_prob[k], gamma=0.9,
            alpha=alpha[k],
        )
        assert torch.equal(target[k], alone)
        assert torch.equal(critic[k], twin_critic_loss(q[k], target[k]))
        assert torch.equal(
            actor[k], actor_loss(log_prob[k], torch.minimum(q[k, 0], q[k, 1]), alpha[k])
        )
        assert torch.equal(temperature[k], temperature_loss(alpha.log()[k], log_prob[k], -2.0))


@pytest.mark.parametrize(
    ("log_prob", "direction"),
    [(-3.0, -1), (2.0, +1)],  # entropy 3 > target -1: alpha falls; entropy -2 < -1: alpha rises
)
def test_temperature_gradient_moves_alpha_towards_the_target_entropy(log_prob, direction):
    target_entropy = -1.0
    log_alpha = torch.tensor([0.0], requires_grad=True)
    log_probs = torch.full((1, 16), log_prob)
    temperature_loss(log_alpha, log_probs, target_entropy).sum().backward()
    # d/d log_alpha = -(E[log pi] + H_target) = entropy - H_target, by autograd and closed form
    expected = -(log_prob + target_entropy)
    assert log_alpha.grad.item() == pytest.approx(expected)
    assert temperature_gradient(log_probs, target_entropy).item() == pytest.approx(expected)
    # Descent moves log_alpha against the gradient: down when entropy is above the target.
    assert math.copysign(1.0, -expected) == direction


# -- config ----------------------------------------------------------------------


def test_defaults_are_the_spec_shared_defaults():
    config = SACConfig()
    assert config.actor_hidden == (128, 128) and config.critic_hidden == (64, 64)
    assert config.actor_lr == config.critic_lr == config.alpha_lr == 3e-4
    assert (config.gamma, config.batch_size, config.tau) == (0.99, 256, 0.005)
    assert (config.warmup_steps, config.update_every, config.gradient_steps) == (1000, 4, 1)
    assert config.autotune_alpha and config.target_entropy is None  # -> -|A|
    assert config.buffer_capacity == 500_000
    assert SAC.Config is SACConfig


def test_config_overrides_are_checked():
    config = build_config(SACConfig, {"batch_size": "64", "actor_hidden": "[32, 32]"})
    assert config.batch_size == 64 and config.actor_hidden == (32, 32)
    with pytest.raises(ConfigError, match="unknown"):
        build_config(SACConfig, {"learning_rate": 1e-3})
    with pytest.raises(ConfigError, match="gamma"):
        build_config(SACConfig, {"gamma": 1.5})
    with pytest.raises(ConfigError, match="buffer_capacity"):
        build_config(SACConfig, {"buffer_capacity": 10, "batch_size": 32})


def test_config_is_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        SACConfig().gamma = 0.5  # type: ignore[misc]


def test_refuses_a_discrete_action_space():
    with pytest.raises(SuiteError, match="Box"):
        SAC(
            observation_space=gym.spaces.Box(-1, 1, (2,)),
            action_space=gym.spaces.Discrete(3),
            task=TASK,
            config=SACConfig(),
            rngs=[np.random.default_rng(0)],
        )


def test_refuses_a_learner_without_members():
    with pytest.raises(SuiteError, match="one network seed"):
        SACLearner(obs_dim=1, act_dim=1, config=SACConfig(), network_seeds=[], update_generators=[])


# -- probe envs --------------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(PROBE_ENVS))
def test_probe_envs_follow_the_suite_contract(name):
    env = PROBE_ENVS[name]()
    check_env(env, skip_render_check=True)
    assert env.action_space == gym.spaces.Box(-1.0, 1.0, env.action_space.shape, np.float32)
    env.reset(seed=0)
    for _ in range(20):
        _, _, terminated, truncated, info = env.step(env.action_space.sample())
        assert isinstance(info["cost"], float) and info["cost"] >= 0.0
        if terminated or truncated:
            env.reset()


# -- learning: these fail if the maths is wrong --------------------------------------


def test_q_learns_the_reward_of_a_terminal_step():
    env = OneStepEnv(reward=1.0)
    sac = _sac(env, **NO_ENTROPY)
    _train(env, sac, episodes=300)
    q1, q2 = _mean_q(sac, np.zeros(1, np.float32))
    assert q1 == pytest.approx(1.0, abs=0.05) and q2 == pytest.approx(1.0, abs=0.05)


def test_q_learns_one_plus_gamma_on_the_two_step_env():
    env = TwoStepEnv(reward=1.0)
    sac = _sac(env, gamma=0.99, **NO_ENTROPY)
    _train(env, sac, episodes=300)
    expected_first, expected_second = env.expected_q(0.99)  # 1.99, 1.0
    for value in _mean_q(sac, TwoStepEnv.first_obs):
        assert value == pytest.approx(expected_first, abs=0.06)
    for value in _mean_q(sac, TwoStepEnv.second_obs):
        assert value == pytest.approx(expected_second, abs=0.06)


def test_soft_q_includes_the_entropy_bonus_of_the_next_state():
    # With a fixed alpha, Q(s0) = r + gamma * (r + alpha * H(pi(.|s1))); H ~ 1.4 here,
    # so a target without (or with the wrong sign of) the entropy term misses by > 1.
    alpha, gamma = 1.0, 0.99
    env = TwoStepEnv(reward=1.0, act_dim=2)
    sac = _sac(env, gamma=gamma, autotune_alpha=False, initial_alpha=alpha)
    _train(env, sac, episodes=300)
    obs = torch.as_tensor(np.repeat(TwoStepEnv.second_obs[None, None], 4096, axis=1))
    with torch.no_grad():
        _, log_prob = sac.learner.actor.sample(
            obs, generators=[torch.Generator().manual_seed(1)]
        )
    entropy = -float(log_prob.mean())
    assert entropy > 0.5  # the actor maximises entropy where Q is flat
    expected = 1.0 + gamma * (1.0 + alpha * entropy)
    q1, q2 = _mean_q(sac, TwoStepEnv.first_obs)
    assert 0.5 * (q1 + q2) == pytest.approx(expected, abs=0.1)


@pytest.mark.parametrize("ending", ["truncated", "terminated"])
def test_q_bootstraps_through_truncation_but_not_termination(ending):
    gamma = 0.5
    env = ChainEnv(length=5, reward=1.0, ending=ending)
    sac = _sac(env, gamma=gamma, **NO_ENTROPY)
    _train(env, sac, episodes=100)
    expected = env.expected_q(gamma)  # truncated 2.0; terminated 1.667
    if ending == "truncated":
        assert abs(expected - env.wrong_q(gamma)) > 0.3  # the test can tell them apart
    q1, q2 = _mean_q(sac, np.zeros(1, np.float32))
    assert 0.5 * (q1 + q2) == pytest.approx(expected, abs=0.1)


def test_bandit_deterministic_action_converges_to_the_optimum():
    env = BanditEnv(target=0.5)
    sac = _sac(env)
    result = _train(env, sac, episodes=500)
    action = _deterministic_action(sac, np.zeros(1, np.float32))
    assert action.shape == (1,) and action[0] == pytest.approx(0.5, abs=0.1)
    # Auto-tuning: the entropy started above the target (-1), so alpha fell from 1.
    assert result.diagnostics[-1]["alpha"] < 0.5


def test_contextual_bandit_actor_uses_the_observation():
    env = ContextualBanditEnv(contexts=(-0.5, 0.5))
    sac = _sac(env)
    _train(env, sac, episodes=600)
    policy = (sac.finish(0), sac.policy(0))[1]
    for context in (-0.5, 0.5):
        action = policy.act(np.array([context], np.float32), deterministic=True)
        assert action[0] == pytest.approx(context, abs=0.1)


def test_members_learn_their_own_tasks():
    # Two members on two bandits with different optima, in one ensemble: each finds its own.
    envs = [BanditEnv(target=-0.5), BanditEnv(target=0.5)]
    sac = _sac(envs[0], seeds=(0, 1))
    train_lockstep(envs, sac, episodes=500, seeds=[0, 1])
    for member, target in enumerate((-0.5, 0.5)):
        action = sac.policy(member).act(np.zeros(1, np.float32), deterministic=True)
        assert action[0] == pytest.approx(target, abs=0.1)


# -- smoke and schedule ---------------------------------------------------------------


def test_smoke_update_schedule_and_finite_diagnostics():
    env = TwoStepEnv(act_dim=2)
    sac = _sac(env, warmup_steps=100, update_every=4, actor_hidden=(8,), critic_hidden=(8,))
    result = _train(env, sac, episodes=200)  # 400 steps
    # Updates at steps 100, 104, ..., 400 (after each step's observe).
    assert sac.learner.gradient_updates == (400 - 100) // 4 + 1
    assert result.total_steps == 400 and len(result.episodes) == 200
    assert result.diagnostics[0] == {}  # warm-up: nothing learned
    last = result.diagnostics[-1]
    assert {"critic_loss", "actor_loss", "alpha", "alpha_loss", "entropy", "q_mean"} <= last.keys()
    assert all(
        math.isfinite(value) for diagnostics in result.diagnostics for value in diagnostics.values()
    )


def test_update_is_empty_before_warmup_and_not_repeated_without_new_steps():
    env = OneStepEnv()
    sac = _sac(env, warmup_steps=40, batch_size=8)
    zero = np.zeros((1, 1), np.float32)
    for _ in range(39):
        action = sac.act(zero, [0])[0]
        sac.observe(0, Transition(zero[0], action, 1.0, 0.0, zero[0], True, False), [])
        assert sac.update([0]) == [{}]
    sac.observe(0, Transition(zero[0], sac.act(zero, [0])[0], 1.0, 0.0, zero[0], True, False), [])
    assert sac.update([0]) != [{}]
    assert sac.update([0]) == [{}]
    assert sac.learner.gradient_updates == 1


def test_warmup_actions_are_uniform_from_the_rng():
    env = OneStepEnv(act_dim=2)
    sac = _sac(env, warmup_steps=1000)
    zero = np.zeros((1, 1), np.float32)
    actions = np.array([sac.act(zero, [0])[0] for _ in range(2000)])
    assert np.all(np.abs(actions) <= 1.0)
    assert abs(actions.mean()) < 0.05 and actions.std() == pytest.approx(1 / math.sqrt(3), abs=0.03)


def test_actions_are_scaled_to_the_action_space():
    env = WideBanditEnv()
    sac = _sac(env, warmup_steps=32)
    _train(env, sac, episodes=80)
    actions = np.array(env.actions)
    assert np.all(actions >= env.action_space.low) and np.all(actions <= env.action_space.high)
    assert actions[:, 0].max() > 1.0 and actions[:, 1].min() < -1.0  # the whole range is used
    buffer = sac.member_states[0].replay
    stored = buffer.action[: len(buffer)]
    assert np.all(np.abs(stored) <= 1.0)
    np.testing.assert_allclose(sac.action_scale.to_env(stored), actions, atol=1e-5)
    assert env.action_space.contains(_deterministic_action(sac, np.zeros(1, np.float32)))


# -- the member axis: members never mix --------------------------------------------------


def _filled_learner(seeds, config, obs_dim=5, act_dim=2):
    """A learner for ``seeds`` and one fixed mini-batch per member (drawn from its seed)."""
    learner, _ = SACLearner.from_rngs(
        obs_dim=obs_dim, act_dim=act_dim, config=config,
        rngs=[np.random.default_rng(seed) for seed in seeds],
    )
    batches = []
    for seed in seeds:
        buffer = ReplayBuffer(obs_dim, act_dim, 64)
        for transition in seeded_transitions(seed, 64, obs_dim, act_dim, cost_rate=0.1):
            buffer.add(transition)
        batches.append(buffer.batch(np.arange(config.batch_size)))
    return learner, batches


def _member_parameters(learner: SACLearner, member: int) -> list[torch.Tensor]:
    return [
        *learner.actor.member_actor(member).parameters(),
        *learner.critic.member_twin_q(member).parameters(),
        *learner.critic_target.member_twin_q(member).parameters(),
        learner.log_alpha[member].detach(),
    ]


def test_a_member_takes_the_same_steps_whatever_shares_its_batch():
    # Member seed 5 alone (K = 1), beside one other seed, and beside three: bit-equal,
    # so how the planner cuts seeds into batches changes no number.
    config = SACConfig(**{**FAST, "actor_hidden": (16, 16), "critic_hidden": (16, 16)})
    runs = []
    for seeds in ((5,), (5, 6), (9, 5, 7, 8)):
        learner, batches = _filled_learner(seeds, config)
        member = seeds.index(5)
        for _ in range(4):
            learner.gradient_step(MemberBatch.stack(batches))
        runs.append(_member_parameters(learner, member))
    for other in runs[1:]:
        for a, b in zip(runs[0], other, strict=True):
            assert torch.equal(a, b)


def test_no_gradient_crosses_members():
    config = SACConfig(**{**FAST, "actor_hidden": (16,), "critic_hidden": (16,)})
    learner, batches = _filled_learner((1, 2), config)
    before = _member_parameters(learner, 1)
    # Member 0's loss alone: member 1's parameters get exactly zero gradient.
    obs = MemberBatch.stack(batches).obs
    q = learner.critic(obs, torch.zeros(2, obs.shape[1], 2))  # (K, 2, B)
    q[0].sum().backward()
    heads = learner.critic.heads  # the fused MLP's leading axis is member * heads + head
    for parameter in learner.critic.parameters():
        assert torch.count_nonzero(parameter.grad[heads:]) == 0
        assert torch.count_nonzero(parameter.grad[:heads]) > 0
    for a, b in zip(before, _member_parameters(learner, 1), strict=True):
        assert torch.equal(a, b)


def test_learner_never_draws_from_the_global_rng():
    config = SACConfig(**{**FAST, "actor_hidden": (16,), "critic_hidden": (16,)})
    state = torch.random.get_rng_state()
    learner, batches = _filled_learner((1, 2), config)
    learner.gradient_step(MemberBatch.stack(batches))
    assert torch.equal(torch.random.get_rng_state(), state)


def test_fixed_temperature_stays_fixed():
    config = SACConfig(**{**FAST, **NO_ENTROPY})
    learner, batches = _filled_learner((1, 2), config)
    diagnostics = learner.gradient_step(MemberBatch.stack(batches))
    assert "alpha_loss" not in diagnostics and learner.alpha_optimizer is None
    assert torch.equal(learner.alpha, torch.zeros(2))


def test_a_members_run_does_not_depend_on_the_other_members_seeds():
    results = []
    for seeds in ((3, 4), (3, 11)):
        envs = [BanditEnv(), BanditEnv()]
        results.append(train_lockstep(envs, _sac(envs[0], seeds=seeds), episodes=120, seeds=[3, 3]))
    assert results[0][0].episodes == results[1][0].episodes
    assert results[0][0].diagnostics == results[1][0].diagnostics
    assert results[0][1].episodes != results[1][1].episodes  # the other member did change


# -- determinism and checkpoints --------------------------------------------------------


def test_same_seed_gives_bit_identical_runs_whatever_the_global_torch_seed():
    results, states = [], []
    for global_seed in (1, 2):
        torch.manual_seed(global_seed)
        before = torch.get_rng_state()
        env = BanditEnv()
        sac = _sac(env, seeds=(3,))
        results.append(_train(env, sac, episodes=150, seed=3))
        states.append(sac.state_dict())
        assert torch.equal(torch.get_rng_state(), before)  # the global RNG is never drawn from
    assert results[0].episodes == results[1].episodes
    assert results[0].diagnostics == results[1].diagnostics
    assert_states_equal(states[0], states[1])

    other = _train(BanditEnv(), _sac(BanditEnv(), seeds=(4,)), episodes=150, seed=3)
    assert other.episodes != results[0].episodes


def test_a_finished_members_policy_acts_without_drawing_randomness():
    env = BanditEnv()
    sac = _sac(env, seeds=(5,))
    _train(env, sac, episodes=60)
    generators = sac.member_states[0].streams
    before = generators.act_generator.get_state()
    policy = sac.policy(0)
    first = policy.act(np.zeros(1, np.float32), deterministic=True)
    assert np.array_equal(first, policy.act(np.zeros(1, np.float32), deterministic=True))
    assert torch.equal(generators.act_generator.get_state(), before)
    with pytest.raises(SuiteError, match="deterministically"):
        policy.act(np.zeros(1, np.float32))


def test_policy_of_an_unfinished_member_is_refused():
    env = BanditEnv()
    sac = _sac(env, seeds=(1, 2))
    with pytest.raises(SuiteError, match="has not finished"):
        sac.policy(1)


def test_state_dict_round_trip_continues_identically():
    env = BanditEnv()
    original = _sac(env, seeds=(6,), update_every=2)
    _train(env, original, episodes=101)  # odd: an update is half-way due
    state = original.state_dict()

    saved = io.BytesIO()
    torch.save(state, saved)
    saved.seek(0)
    restored = _sac(env, seeds=(99,), update_every=2)  # different initial weights and rngs
    restored.load_state_dict(torch.load(saved, weights_only=True))
    for algorithm in (original, restored):
        _new_budget(algorithm)

    continued = _train(BanditEnv(), original, episodes=60, seed=1)
    resumed = _train(BanditEnv(), restored, episodes=60, seed=1)
    assert continued.episodes == resumed.episodes
    assert continued.diagnostics == resumed.diagnostics
    assert_states_equal(original.state_dict(), restored.state_dict())


def test_state_dict_is_a_snapshot_not_a_view():
    env = BanditEnv()
    sac = _sac(env, seeds=(7,))
    _train(env, sac, episodes=80)
    state = sac.state_dict()
    frozen = {key: value.clone() for key, value in state["actor"].items()}
    _new_budget(sac)
    _train(env, sac, episodes=40)
    for key, value in frozen.items():
        assert torch.equal(state["actor"][key], value)
    assert state["members"][0]["counters"]["env_steps"] == 80


def test_a_checkpoint_of_other_members_is_refused():
    env = BanditEnv()
    state = _sac(env, seeds=(1, 2)).state_dict()
    with pytest.raises(SuiteError, match="2 members cannot restore 1"):
        _sac(env, seeds=(1,)).load_state_dict(state)
