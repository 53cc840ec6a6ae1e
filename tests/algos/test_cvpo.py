"""CVPO (SPEC 4.6) as the suite runs it: learning on probe envs (cost critic, the tradeoff
bandit's constrained optimum), smoke on both SafeNav2D tasks, determinism, members'
independence (of each other's seeds, of K, of each other's gradients), checkpoints,
finished members' policies, config and refusals. The maths: test_cvpo_e_step.py,
test_cvpo_m_step.py, test_cvpo_networks.py."""

from __future__ import annotations

import dataclasses
import io
import math

import gymnasium as gym
import numpy as np
import pytest
import torch

import envs  # noqa: F401  (registers SafeNav2D-v0 and SafeNav2DHard-v0)
from algos.cvpo import CVPO, CVPOConfig
from suite.batched import train_lockstep
from suite.config import build_config
from suite.errors import ConfigError, SuiteError
from suite.registry import ALGORITHMS
from suite.types import SeedBatchedAlgorithm, TaskSpec, Transition
from tests.algos.by_hand import seeded_transitions
from tests.algos.cvpo_setup import ACT_DIM, OBS_DIM, SMALL, TASK, unit_spaces
from tests.probe_envs import (
    ChainEnv,
    RandomLengthEnv,
    TradeoffBanditEnv,
    WideBanditEnv,
    constant_cost_env,
)
from tests.states import assert_parameters_equal, assert_states_equal
from tests.tiny import FAST_SAC, NAV2D_TINY, TINY

RANDOM_LENGTH = TaskSpec(id="cvpo-random-length-test", env_id="probe", episodes=6)
FLOAT32_EPS = torch.finfo(torch.float32).eps

# Small and fast for the probe envs: updates at every step, a larger tau (tests/tiny.py's
# FAST_SAC, with B = 64 and the cost critic's rate in place of the temperature's).
FAST = {
    **{key: value for key, value in FAST_SAC.items() if key != "alpha_lr"},
    "batch_size": 64,
    "cost_critic_lr": 3e-3,
}
# For SafeNav2D smoke runs: tiny networks, a short warm-up, few samples.
NAV_TINY = {**NAV2D_TINY, "action_samples": 8, "next_action_samples": 2, "m_step_iterations": 2}
# tests/tiny.py's CVPO, with two M-step iterations instead of five (faster).
TINY_CONFIG = {**dict(TINY["cvpo"]), "m_step_iterations": 2}

DIAGNOSTIC_KEYS = {
    "eta",
    "lam",
    "lam_at_clip",
    "dual_iterations",
    "kl_mean",
    "kl_cov",
    "alpha_mu",
    "alpha_sigma",
    "critic_loss",
    "cost_critic_loss",
    "q_mean",
    "q_cost_mean",
    "weights_entropy",
    "e_step_kl",
    "weighted_q_cost",
    "q_cost_limit",
    "actor_loss",
    "weighted_log_likelihood",
    "policy_std",
}


def _cvpo(env: gym.Env, seeds=(0,), task: TaskSpec = TASK, base=FAST, **overrides) -> CVPO:
    return CVPO(
        observation_space=env.observation_space,
        action_space=env.action_space,
        task=task,
        config=build_config(CVPOConfig, {**base, **overrides}),
        rngs=[np.random.default_rng(seed) for seed in seeds],
    )


def _train(make_env, agent: CVPO, episodes: int, seeds=None, max_episode_steps=None):
    """``agent``'s members on fresh envs from ``make_env``, env k seeded with ``seeds[k]``."""
    seeds = list(range(agent.members)) if seeds is None else list(seeds)
    envs_ = [make_env() for _ in range(agent.members)]
    return train_lockstep(
        envs_, agent, episodes=episodes, seeds=seeds, max_episode_steps=max_episode_steps
    )


# -- learning on probe envs ---------------------------------------------------------------


def _mean_critic(ensemble, obs_dim: int) -> float:
    """Member 0's twin averaged over 64 uniform actions at the zero state."""
    obs = torch.zeros(1, 64, obs_dim)
    actions = torch.rand((1, 64, 1), generator=torch.Generator().manual_seed(0)) * 2.0 - 1.0
    with torch.no_grad():
        return float(ensemble(obs, actions).mean())


def test_cost_critic_learns_the_constant_cost_value_through_truncation():
    gamma, cost = 0.5, 0.5
    agent = _cvpo(
        constant_cost_env(cost=cost, length=10),
        gamma=gamma,
        m_step_iterations=1,
        action_samples=8,
        next_action_samples=2,
    )
    _train(lambda: constant_cost_env(cost=cost, length=10), agent, episodes=30)
    # bootstrapped through every truncation: cost / (1 - gamma) = 1.0 (stopping there: 0.67)
    assert _mean_critic(agent.learner.cost_critic, 1) == pytest.approx(
        cost / (1.0 - gamma), abs=0.05
    )
    assert _mean_critic(agent.learner.critic, 1) == pytest.approx(0.0, abs=0.05)


def test_critics_stop_at_termination():
    gamma = 0.5

    def make():
        return ChainEnv(length=5, reward=1.0, cost=0.4, ending="terminated")

    env = make()
    agent = _cvpo(env, gamma=gamma, m_step_iterations=1, action_samples=8, next_action_samples=2)
    _train(make, agent, episodes=60)
    assert _mean_critic(agent.learner.critic, 1) == pytest.approx(env.expected_q(gamma), abs=0.1)
    assert _mean_critic(agent.learner.cost_critic, 1) == pytest.approx(
        env.expected_q(gamma, value=0.4), abs=0.05
    )


def test_tradeoff_bandit_reaches_the_constrained_optimum():
    # reward a, cost (a + 1) / 2, limit 0.3 (one step: q_c_limit = 0.3): a* = -0.4, lam* = 2.
    task = TaskSpec(id="tradeoff", env_id="probe", episodes=300, max_episode_steps=1)
    agent = _cvpo(TradeoffBanditEnv(), task=task)
    assert agent.q_cost_limit == pytest.approx(0.3)
    (result,) = _train(TradeoffBanditEnv, agent, episodes=300)
    last = result.diagnostics[-1]
    assert last["lam"] == pytest.approx(2.0, abs=0.15)
    assert last["weighted_q_cost"] == pytest.approx(0.3, abs=0.01)
    mean_cost = np.mean([record.episode_cost for record in result.episodes[-100:]])
    assert mean_cost == pytest.approx(0.3, abs=0.04)
    # The mean action sits a little below a* = -0.4: the constraint is on E[cost(clip(a))]
    # with a wide Gaussian, and clipping at -1 lifts the expected action above the mean.
    optimum = TradeoffBanditEnv.constrained_optimum(0.3)
    action = agent.policy(0).act(np.zeros(1, np.float32), deterministic=True)
    assert action[0] == pytest.approx(optimum, abs=0.1)


# -- smoke, schedule and action bounds ------------------------------------------------------


def _nav2d_run(env_id: str, seeds=(0,), episodes: int = 2):
    agent = CVPO(
        observation_space=gym.make(env_id).observation_space,
        action_space=gym.make(env_id).action_space,
        task=TaskSpec(id="nav", env_id=env_id, episodes=episodes),
        config=build_config(CVPOConfig, NAV_TINY),
        rngs=[np.random.default_rng(seed) for seed in seeds],
    )
    results = _train(
        lambda: gym.make(env_id), agent, episodes=episodes, seeds=seeds, max_episode_steps=80
    )
    return agent, results


@pytest.mark.parametrize("env_id", ["SafeNav2D-v0", "SafeNav2DHard-v0"])
def test_smoke_on_safenav2d(env_id):
    agent, (result,) = _nav2d_run(env_id)
    assert agent.member_states[0].gradient_updates == (160 - 60) // 2 + 1  # steps 60, 62, ..., 160
    last = result.diagnostics[-1]
    assert last.keys() == DIAGNOSTIC_KEYS
    for diagnostics in result.diagnostics:
        assert all(math.isfinite(value) for value in diagnostics.values())
    assert 0.0 <= last["lam"] <= 5.0 and last["eta"] > 0.0
    # The budget 0.30 per step over the run's episodes (80 steps, or fewer on a collision).
    lengths = [record.length for record in result.episodes]
    expected = 0.30 * (1 - 0.99 ** np.mean(lengths)) / 0.01
    assert last["q_cost_limit"] == pytest.approx(expected, rel=1e-9)
    buffer = agent.member_states[0].replay
    assert np.all(np.abs(buffer.action[: len(buffer)]) <= 1.0)


def test_update_is_empty_before_warmup_and_not_repeated():
    agent = _cvpo(TradeoffBanditEnv(), warmup_steps=40, batch_size=8, m_step_iterations=1)
    zero = np.zeros((1, 1), np.float32)
    for _ in range(39):
        action = agent.act(zero, [0])[0]
        agent.observe(0, Transition(zero[0], action, 0.0, 0.5, zero[0], True, False), [])
        assert agent.update([0]) == [{}]
    agent.observe(
        0, Transition(zero[0], agent.act(zero, [0])[0], 0.0, 0.5, zero[0], True, False), []
    )
    assert agent.update([0])[0].keys() == DIAGNOSTIC_KEYS
    assert agent.update([0]) == [{}]
    assert agent.member_states[0].gradient_updates == 1


def test_actions_are_clipped_and_scaled_to_the_action_space():
    env = WideBanditEnv()
    agent = _cvpo(env, warmup_steps=32, m_step_iterations=1, action_samples=8)
    train_lockstep([env], agent, episodes=80, seeds=[0])
    actions = np.array(env.actions)
    assert np.all(actions >= env.action_space.low) and np.all(actions <= env.action_space.high)
    buffer = agent.member_states[0].replay
    stored = buffer.action[: len(buffer)]
    assert np.all(np.abs(stored) <= 1.0)
    np.testing.assert_allclose(agent.action_scale.to_env(stored), actions, atol=1e-5)
    final = agent.policy(0).act(np.zeros(1, np.float32), deterministic=True)
    assert env.action_space.contains(final)


# -- determinism and independence of the members -------------------------------------------------


def _filled(seeds, config: CVPOConfig, data_seeds=None, transitions: int = 200) -> CVPO:
    """A CVPO of members ``seeds`` whose member k's buffer holds data set ``data_seeds[k]``."""
    agent = CVPO(
        **unit_spaces(),
        task=TASK,
        config=config,
        rngs=[np.random.default_rng(seed) for seed in seeds],
    )
    for k, data_seed in enumerate(seeds if data_seeds is None else data_seeds):
        data = seeded_transitions(data_seed, transitions, OBS_DIM, ACT_DIM, cost_rate=0.3)
        for transition in data:
            agent.member_states[k].replay.add(transition)
    return agent


def _update(agent: CVPO, active) -> torch.Tensor:
    return agent.learner.update_step(agent.stacked_batch.draw(agent.member_states, active), active)


def _random_length_run(seeds, episodes: int = 6, **overrides):
    agent = _cvpo(RandomLengthEnv(), seeds, task=RANDOM_LENGTH, base=TINY_CONFIG, **overrides)
    return agent, _train(RandomLengthEnv, agent, episodes=episodes, seeds=seeds)


def test_a_member_starts_from_its_own_seed_alone():
    """Member k of a batch starts as the one-member CVPO of its seed: networks, streams."""
    pair = CVPO(
        **unit_spaces(),
        task=TASK,
        config=CVPOConfig(**SMALL),
        rngs=[np.random.default_rng(7), np.random.default_rng(8)],
    )
    assert isinstance(pair, SeedBatchedAlgorithm) and pair.members == 2
    for k, seed in enumerate((7, 8)):
        alone = CVPO(
            **unit_spaces(),
            task=TASK,
            config=CVPOConfig(**SMALL),
            rngs=[np.random.default_rng(seed)],
        )
        for name in ("actor", "actor_target"):
            assert_parameters_equal(
                getattr(pair.learner, name).member_actor(k),
                getattr(alone.learner, name).member_actor(0),
            )
        for name in ("critic", "critic_target", "cost_critic", "cost_critic_target"):
            assert_parameters_equal(
                getattr(pair.learner, name).member_twin_q(k),
                getattr(alone.learner, name).member_twin_q(0),
            )
        assert_states_equal(
            pair.member_states[k].streams.state(pair.member_states[k].rng),
            alone.member_states[0].streams.state(alone.member_states[0].rng),
        )


def test_same_seed_gives_bit_identical_runs_whatever_the_global_torch_seed():
    results, states = [], []
    for global_seed in (1, 2):
        torch.manual_seed(global_seed)
        before = torch.get_rng_state()
        agent, result = _nav2d_run("SafeNav2D-v0", seeds=(3,))
        assert torch.equal(torch.get_rng_state(), before)  # the global RNG is never drawn from
        results.append(result[0])
        states.append(agent.state_dict())
    assert results[0].episodes == results[1].episodes
    assert results[0].diagnostics == results[1].diagnostics
    assert_states_equal(states[0], states[1])
    _, (other,) = _nav2d_run("SafeNav2D-v0", seeds=(4,))
    assert other.episodes != results[0].episodes


def test_a_member_is_unchanged_bit_for_bit_when_another_members_seed_changes():
    first_agent, first = _random_length_run((4, 6), update_every=2)
    second_agent, second = _random_length_run((4, 7), update_every=2)
    assert first[0].episodes == second[0].episodes
    assert first[0].diagnostics == second[0].diagnostics
    assert first[1].episodes != second[1].episodes
    assert_parameters_equal(first_agent.policy(0).actor, second_agent.policy(0).actor)


def test_a_members_run_does_not_depend_on_how_many_share_its_batch():
    """Seed 0 alone, seeds 0-1 and seeds 0-3: bit-equal runs of the shared members. (With
    torch's fused Adam this fails: its CPU kernel rounds its vectorised body and its scalar
    tail differently, and which entries fall in the tail depends on K.)"""
    runs = {
        members: _random_length_run(tuple(range(members)), episodes=12)[1] for members in (1, 2, 4)
    }
    for k, members in ((0, 1), (0, 2), (1, 2)):  # member k of K = members, against K = 4
        assert runs[4][k].episodes == runs[members][k].episodes
        assert runs[4][k].diagnostics == runs[members][k].diagnostics
    assert any(runs[2][0].diagnostics)  # they learned


def test_no_gradient_crosses_members():
    """Member 0 after two updates is bit for bit the same whatever member 1's data and weights."""
    config = CVPOConfig(**SMALL)
    first = _filled([1, 2], config, data_seeds=[1, 2])
    second = _filled([1, 2], config, data_seeds=[1, 3])
    with torch.no_grad():  # and member 1's weights wildly off
        for parameter in second.learner.actor.parameters():
            parameter[1].mul_(3.0)
    for agent in (first, second):
        for _ in range(2):
            _update(agent, [0, 1])
    for name in ("actor", "actor_target", "critic", "critic_target", "cost_critic"):
        for a, b in zip(
            getattr(first.learner, name).parameters(),
            getattr(second.learner, name).parameters(),
            strict=True,
        ):
            members = a.shape[0]
            member_zero = slice(0, members // 2)  # member 0's rows (K * H of them for critics)
            assert torch.equal(a[member_zero], b[member_zero]), name
            assert not torch.equal(a, b), name
    for key in ("alpha_mu", "alpha_sigma"):
        assert getattr(first.learner, key)[0] == getattr(second.learner, key)[0]
    assert first.learner.eta[0] == second.learner.eta[0]
    assert first.learner.lam[0] == second.learner.lam[0]


def test_a_non_finite_m_step_raises_for_an_active_member_only():
    """Non-finite KLs of an active member raise; a finished member's slot may go
    non-finite without stopping the others (its results are discarded)."""
    agent = _filled([1, 2], CVPOConfig(**SMALL))
    with torch.no_grad():
        agent.learner.actor.head.bias[1].fill_(float("nan"))
    with pytest.raises(FloatingPointError, match=r"members \[1\]"):
        _update(agent, [0, 1])
    agent = _filled([1, 2], CVPOConfig(**SMALL))
    with torch.no_grad():
        agent.learner.actor.head.bias[1].fill_(float("nan"))
    diagnostics = _update(agent, [0])  # member 1 finished: its slot computes NaNs, discarded
    assert torch.isfinite(diagnostics[:, 0]).all()
    assert all(torch.isfinite(parameter[0]).all() for parameter in agent.learner.actor.parameters())


# -- checkpoints and finished members -----------------------------------------------------------


def test_state_dict_round_trip_continues_identically():
    task = TaskSpec(id="tradeoff", env_id="probe", episodes=200, max_episode_steps=1)
    settings = {"update_every": 2, "m_step_iterations": 2, "action_samples": 8}
    original = _cvpo(TradeoffBanditEnv(), (6, 7), task=task, **settings)
    _train(TradeoffBanditEnv, original, episodes=101)  # odd: an update is half-way due
    state = original.state_dict()

    saved = io.BytesIO()
    torch.save(state, saved)
    saved.seek(0)
    restored = _cvpo(TradeoffBanditEnv(), (98, 99), task=task, **settings)  # other weights, streams
    restored.load_state_dict(torch.load(saved, weights_only=True))
    assert_states_equal(restored.state_dict(), state)

    continued = _train(TradeoffBanditEnv, original, episodes=40, seeds=(1, 2))
    resumed = _train(TradeoffBanditEnv, restored, episodes=40, seeds=(1, 2))
    for mine, theirs in zip(continued, resumed, strict=True):
        assert mine.episodes == theirs.episodes
        assert mine.diagnostics == theirs.diagnostics
    assert_states_equal(original.state_dict(), restored.state_dict())


def test_state_dict_is_a_snapshot_not_a_view():
    agent = _cvpo(TradeoffBanditEnv(), (7,), m_step_iterations=1, action_samples=8)
    _train(TradeoffBanditEnv, agent, episodes=80)
    state = agent.state_dict()
    frozen = {key: value.clone() for key, value in state["actor"].items()}
    duals = dict(state["members"][0]["duals"])
    _train(TradeoffBanditEnv, agent, episodes=20)
    for key, value in frozen.items():
        assert torch.equal(state["actor"][key], value)
    assert state["members"][0]["duals"] == duals
    assert state["members"][0]["counters"]["env_steps"] == 80


def test_a_finished_members_policy_is_its_actor_when_it_finished():
    agent = _cvpo(RandomLengthEnv(), (1, 2), task=RANDOM_LENGTH, base=TINY_CONFIG, update_every=2)
    with pytest.raises(SuiteError, match="has not finished"):
        agent.policy(0)
    probe = torch.as_tensor(np.random.default_rng(0).uniform(-1, 1, (2, 5, 3)).astype(np.float32))
    at_finish = {}
    finish = agent.finish

    def recording_finish(member: int) -> None:
        with torch.no_grad():
            at_finish[member] = agent.learner.actor(probe)[0][member]  # (5, A) means
        finish(member)

    agent.finish = recording_finish
    results = _train(RandomLengthEnv, agent, episodes=6, seeds=(1, 2))
    first = min((0, 1), key=lambda k: results[k].total_steps)
    assert results[first].total_steps < results[1 - first].total_steps
    for k in (0, 1):
        policy = agent.policy(k)
        for obs, mean in zip(probe[k].numpy(), at_finish[k]):
            # the mean, scaled (the unit box here): the member's actor run by another kernel
            np.testing.assert_allclose(
                policy.act(obs, deterministic=True), mean.numpy(), rtol=0, atol=16 * FLOAT32_EPS
            )
        with pytest.raises(SuiteError, match="deterministically"):
            policy.act(obs)
    # the first finisher's slot went on computing; its policy did not
    slot = agent.learner.actor.member_actor(first)
    assert not all(
        torch.equal(a, b) for a, b in zip(agent.policy(first).actor.parameters(), slot.parameters())
    )


# -- config, registry and refusals ------------------------------------------------------------------


def test_defaults_are_the_spec_shared_defaults():
    config = CVPOConfig()
    assert config.actor_hidden == (128, 128) and config.critic_hidden == (64, 64)
    assert config.actor_lr == config.critic_lr == config.cost_critic_lr == 3e-4
    assert (config.gamma, config.batch_size, config.tau) == (0.99, 256, 0.005)
    assert (config.warmup_steps, config.update_every, config.gradient_steps) == (1000, 4, 1)
    assert config.buffer_capacity == 500_000
    assert config.lam_max == 5.0  # SPEC 4.6
    assert (config.epsilon, config.kl_mean, config.kl_cov) == (0.1, 0.01, 1e-4)
    entry = ALGORITHMS.get("cvpo")
    assert entry.load() is CVPO and CVPO.Config is CVPOConfig and entry.batched


def test_config_overrides_are_checked():
    config = build_config(CVPOConfig, {"action_samples": "16", "actor_hidden": "[32, 32]"})
    assert config.action_samples == 16 and config.actor_hidden == (32, 32)
    with pytest.raises(ConfigError, match="unknown"):
        build_config(CVPOConfig, {"temperature": 1.0})
    for bad in (
        {"gamma": 1.0},
        {"epsilon": 0.0},
        {"kl_mean": -1.0},
        {"action_samples": 1},
        {"cost_aggregation": "median"},
        {"cost_value_horizon": "forever"},
        {"dual_method": "Newton"},
        {"initial_lam": 6.0},
        {"buffer_capacity": 10, "batch_size": 32},
    ):
        with pytest.raises(ConfigError):
            build_config(CVPOConfig, bad)


def test_config_is_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        CVPOConfig().epsilon = 0.5  # type: ignore[misc]


def test_refusals():
    spaces = unit_spaces()
    with pytest.raises(SuiteError, match="Box observation"):
        CVPO(
            observation_space=gym.spaces.Discrete(3),
            action_space=spaces["action_space"],
            task=TASK,
            config=CVPOConfig(),
            rngs=[np.random.default_rng(0)],
        )
    with pytest.raises(SuiteError, match="Box"):
        CVPO(
            observation_space=spaces["observation_space"],
            action_space=gym.spaces.Discrete(3),
            task=TASK,
            config=CVPOConfig(),
            rngs=[np.random.default_rng(0)],
        )
    with pytest.raises(SuiteError, match="at least one"):
        CVPO(**spaces, task=TASK, config=CVPOConfig(), rngs=[])
    two = CVPO(**spaces, task=TASK, config=CVPOConfig(**SMALL), rngs=[np.random.default_rng(0)] * 2)
    one = CVPO(**spaces, task=TASK, config=CVPOConfig(**SMALL), rngs=[np.random.default_rng(0)])
    with pytest.raises(SuiteError, match="members"):
        one.load_state_dict(two.state_dict())
    two.member_states[0].pending_updates = 1
    with pytest.raises(SuiteError, match="lockstep"):
        two.update([0, 1])

