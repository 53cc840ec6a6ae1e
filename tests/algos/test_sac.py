"""SAC (SPEC 4.1): the loss maths by hand, learning on probe envs, smoke, determinism, checkpoints."""

from __future__ import annotations

import dataclasses
import io
import math
from typing import ClassVar

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

from algos.common.buffers import ReplayBuffer
from algos.sac import (
    SAC,
    SACConfig,
    Temperature,
    actor_loss,
    bellman_target,
    critic_loss,
    soft_critic_target,
    temperature_loss,
)
from suite.config import build_config
from suite.errors import ConfigError, SuiteError
from suite.rollout import train
from suite.types import TaskSpec, Transition
from tests.probe_envs import (
    PROBE_ENVS,
    BanditEnv,
    ChainEnv,
    ContextualBanditEnv,
    OneStepEnv,
    TwoStepEnv,
)

TASK = TaskSpec(id="probe", env_id="probe", episodes=100)

# Small and fast: the probe envs need few parameters, and updates at every
# step with a larger tau let the tests converge in a few hundred updates.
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
}
NO_ENTROPY = {"autotune_alpha": False, "initial_alpha": 0.0}


def _sac(env: gym.Env, seed: int = 0, **overrides) -> SAC:
    config = SACConfig(**{**FAST, **overrides})
    return SAC(
        observation_space=env.observation_space,
        action_space=env.action_space,
        task=TASK,
        config=config,
        rng=np.random.default_rng(seed),
    )


def _mean_q(sac: SAC, obs: np.ndarray, samples: int = 64) -> tuple[float, float]:
    """Q^1 and Q^2 at ``obs``, averaged over uniform actions."""
    generator = torch.Generator().manual_seed(0)
    obs_batch = torch.as_tensor(np.repeat(obs[None], samples, axis=0))
    actions = torch.rand((samples, sac.act_dim), generator=generator) * 2.0 - 1.0
    with torch.no_grad():
        q1, q2 = sac.critic(obs_batch, actions)
    return float(q1.mean()), float(q2.mean())


def _assert_states_equal(a, b, path="state"):
    if isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and torch.equal(a, b), path
    elif isinstance(a, dict):
        assert a.keys() == b.keys(), path
        for key in a:
            _assert_states_equal(a[key], b[key], f"{path}.{key}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), path
        for index, (x, y) in enumerate(zip(a, b)):
            _assert_states_equal(x, y, f"{path}[{index}]")
    else:
        assert a == b, path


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
    loss = critic_loss(torch.tensor([1.0, 2.0]), torch.tensor([0.0, 0.0]), torch.tensor([1.0, 1.0]))
    assert loss.item() == pytest.approx((0.0 + 1.0) / 2 + (1.0 + 1.0) / 2)
    loss = actor_loss(
        torch.tensor([-1.0, 0.5]), torch.tensor([2.0, 1.0]), torch.tensor([3.0, 0.0]), alpha=0.5
    )
    # mean(alpha * log_prob - min(q1, q2)) = mean(-0.5 - 2, 0.25 - 0)
    assert loss.item() == pytest.approx((-2.5 + 0.25) / 2)


@pytest.mark.parametrize(
    ("log_prob", "direction"),
    [(-3.0, -1), (2.0, +1)],  # entropy 3 > target -1: alpha falls; entropy -2 < -1: alpha rises
)
def test_temperature_moves_towards_the_target_entropy(log_prob, direction):
    target_entropy = -1.0
    log_alpha = torch.tensor(0.0, requires_grad=True)
    log_probs = torch.full((16,), log_prob)
    temperature_loss(log_alpha, log_probs, target_entropy).backward()
    # d/d log_alpha = -(E[log pi] + H_target) = entropy - H_target
    assert log_alpha.grad.item() == pytest.approx(-(log_prob + target_entropy))
    temperature = Temperature(
        initial_alpha=1.0, target_entropy=target_entropy, lr=0.1, autotune=True
    )
    for _ in range(3):
        temperature.update(log_probs)
    assert math.copysign(1.0, temperature.alpha.item() - 1.0) == direction


def test_fixed_temperature_does_not_move():
    temperature = Temperature(initial_alpha=0.2, target_entropy=-1.0, lr=0.1, autotune=False)
    assert temperature.update(torch.full((4,), 5.0)) is None
    assert temperature.alpha.item() == pytest.approx(0.2)
    assert Temperature(initial_alpha=0.0, target_entropy=-1.0, lr=0.1, autotune=False).alpha == 0.0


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


def test_refuses_a_discrete_action_space():
    with pytest.raises(SuiteError, match="Box"):
        SAC(
            observation_space=gym.spaces.Box(-1, 1, (2,)),
            action_space=gym.spaces.Discrete(3),
            task=TASK,
            config=SACConfig(),
            rng=np.random.default_rng(0),
        )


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
    train(env, sac, episodes=300, seed=0)
    q1, q2 = _mean_q(sac, np.zeros(1, np.float32))
    assert q1 == pytest.approx(1.0, abs=0.05) and q2 == pytest.approx(1.0, abs=0.05)


def test_q_learns_one_plus_gamma_on_the_two_step_env():
    env = TwoStepEnv(reward=1.0)
    sac = _sac(env, gamma=0.99, **NO_ENTROPY)
    train(env, sac, episodes=300, seed=0)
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
    train(env, sac, episodes=300, seed=0)
    obs = torch.as_tensor(np.repeat(TwoStepEnv.second_obs[None], 4096, axis=0))
    with torch.no_grad():
        _, log_prob = sac.actor.sample(obs, generator=torch.Generator().manual_seed(1))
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
    train(env, sac, episodes=100, seed=0)
    expected = env.expected_q(gamma)  # truncated 2.0; terminated 1.667
    if ending == "truncated":
        assert abs(expected - env.wrong_q(gamma)) > 0.3  # the test can tell them apart
    q1, q2 = _mean_q(sac, np.zeros(1, np.float32))
    assert 0.5 * (q1 + q2) == pytest.approx(expected, abs=0.1)


def test_bandit_deterministic_action_converges_to_the_optimum():
    env = BanditEnv(target=0.5)
    sac = _sac(env)
    result = train(env, sac, episodes=500, seed=0)
    action = sac.act(np.zeros(1, np.float32), deterministic=True)
    assert action.shape == (1,) and action[0] == pytest.approx(0.5, abs=0.1)
    # Auto-tuning: the entropy started above the target (-1), so alpha fell from 1.
    assert result.diagnostics[-1]["alpha"] < 0.5


def test_contextual_bandit_actor_uses_the_observation():
    env = ContextualBanditEnv(contexts=(-0.5, 0.5))
    sac = _sac(env, seed=0)
    train(env, sac, episodes=600, seed=0)
    for context in (-0.5, 0.5):
        action = sac.act(np.array([context], np.float32), deterministic=True)
        assert action[0] == pytest.approx(context, abs=0.1)


# -- smoke and schedule ---------------------------------------------------------------


def test_smoke_update_schedule_and_finite_diagnostics():
    env = TwoStepEnv(act_dim=2)
    sac = _sac(env, warmup_steps=100, update_every=4, actor_hidden=(8,), critic_hidden=(8,))
    result = train(env, sac, episodes=200, seed=0)  # 400 steps
    # Updates at steps 100, 104, ..., 400 (after each step's observe).
    assert sac.gradient_updates == (400 - 100) // 4 + 1
    assert result.total_steps == sac.env_steps == 400 and sac.episodes_done == 200
    assert result.diagnostics[0] == {}  # warm-up: nothing learned
    last = result.diagnostics[-1]
    assert {"critic_loss", "actor_loss", "alpha", "alpha_loss", "entropy", "q_mean"} <= last.keys()
    assert all(
        math.isfinite(value) for diagnostics in result.diagnostics for value in diagnostics.values()
    )


def test_update_is_empty_before_warmup_and_not_repeated_without_new_steps():
    env = OneStepEnv()
    sac = _sac(env, warmup_steps=40, batch_size=8)
    zero = np.zeros(1, np.float32)
    for step in range(39):
        action = sac.act(zero)
        sac.observe(Transition(zero, action, 1.0, 0.0, zero, True, False), [])
        assert sac.update() == {}
    sac.observe(Transition(zero, sac.act(zero), 1.0, 0.0, zero, True, False), [])
    assert sac.update() != {}
    assert sac.update() == {}
    assert sac.gradient_updates == 1


def test_warmup_actions_are_uniform_from_the_rng():
    env = OneStepEnv(act_dim=2)
    sac = _sac(env, warmup_steps=1000)
    actions = np.array([sac.act(np.zeros(1, np.float32)) for _ in range(2000)])
    assert actions.dtype == np.float32 and np.all(np.abs(actions) <= 1.0)
    assert abs(actions.mean()) < 0.05 and actions.std() == pytest.approx(1 / math.sqrt(3), abs=0.03)


class _WideBanditEnv(gym.Env):
    """A bandit with non-unit action bounds, to exercise the action scaling."""

    metadata: ClassVar[dict] = {"render_modes": []}

    def __init__(self):
        self.observation_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.action_space = gym.spaces.Box(
            np.array([0.0, -2.0], np.float32), np.array([2.0, 2.0], np.float32)
        )
        self.actions = []

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(1, np.float32), {}

    def step(self, action):
        self.actions.append(np.array(action))
        return np.zeros(1, np.float32), -float((action[0] - 1.5) ** 2), True, False, {"cost": 0.0}


def test_actions_are_scaled_to_the_action_space():
    env = _WideBanditEnv()
    sac = _sac(env, warmup_steps=32)
    train(env, sac, episodes=80, seed=0)
    actions = np.array(env.actions)
    assert np.all(actions >= env.action_space.low) and np.all(actions <= env.action_space.high)
    assert actions[:, 0].max() > 1.0 and actions[:, 1].min() < -1.0  # the whole range is used
    stored = sac.buffer.action[: len(sac.buffer)]
    assert np.all(np.abs(stored) <= 1.0)
    np.testing.assert_allclose(sac.action_scale.to_env(stored), actions, atol=1e-5)
    assert env.action_space.contains(sac.act(np.zeros(1, np.float32), deterministic=True))


# -- determinism and checkpoints --------------------------------------------------------


def test_same_seed_gives_bit_identical_runs_whatever_the_global_torch_seed():
    results, states = [], []
    for global_seed in (1, 2):
        torch.manual_seed(global_seed)
        before = torch.get_rng_state()
        env = BanditEnv()
        sac = _sac(env, seed=3)
        results.append(train(env, sac, episodes=150, seed=3))
        states.append(sac.state_dict())
        assert torch.equal(torch.get_rng_state(), before)  # the global RNG is never drawn from
    assert results[0].episodes == results[1].episodes
    assert results[0].diagnostics == results[1].diagnostics
    _assert_states_equal(states[0], states[1])

    other = train(BanditEnv(), _sac(BanditEnv(), seed=4), episodes=150, seed=3)
    assert other.episodes != results[0].episodes


def test_deterministic_act_consumes_no_randomness():
    def run(probe: bool):
        env = BanditEnv()
        sac = _sac(env, seed=5)
        original_update = sac.update

        def update():
            if probe:
                sac.act(np.zeros(1, np.float32), deterministic=True)
            return original_update()

        sac.update = update
        return train(env, sac, episodes=100, seed=0)

    assert run(False).episodes == run(True).episodes


def test_state_dict_round_trip_continues_identically():
    env = BanditEnv()
    original = _sac(env, seed=6, update_every=2)
    train(env, original, episodes=101, seed=0)  # odd: an update is half-way due
    state = original.state_dict()

    saved = io.BytesIO()
    torch.save(state, saved)
    saved.seek(0)
    restored = _sac(env, seed=99, update_every=2)  # different initial weights and rngs
    restored.load_state_dict(torch.load(saved, weights_only=True))

    continued = train(BanditEnv(), original, episodes=60, seed=1)
    resumed = train(BanditEnv(), restored, episodes=60, seed=1)
    assert continued.episodes == resumed.episodes
    assert continued.diagnostics == resumed.diagnostics
    _assert_states_equal(original.state_dict(), restored.state_dict())


def test_state_dict_is_a_snapshot_not_a_view():
    env = BanditEnv()
    sac = _sac(env, seed=7)
    train(env, sac, episodes=80, seed=0)
    state = sac.state_dict()
    frozen = {key: value.clone() for key, value in state["actor"].items()}
    train(env, sac, episodes=40, seed=0)
    for key, value in frozen.items():
        assert torch.equal(state["actor"][key], value)
    assert state["counters"]["env_steps"] == 80


def test_config_is_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        SACConfig().gamma = 0.5  # type: ignore[misc]
