"""PPO-Lagrangian (SPEC 4.4): the loss maths by hand, the multiplier in both forms, value
learning on probe envs with known answers, smoke on SafeNav2D, determinism, checkpoints."""

from __future__ import annotations

import io
import math

import gymnasium as gym
import numpy as np
import pytest
import torch

import envs  # noqa: F401  (registers SafeNav2D-v0)
from algos.common.lagrange import LagrangeMultiplier
from algos.common.pid_lagrange import PIDLagrangeMultiplier
from algos.ppo_lag import (
    PPOLagConfig,
    PPOLagrangian,
    approximate_kl,
    clip_fraction,
    clipped_surrogate_loss,
    combined_advantage,
    value_loss,
)
from suite.config import build_config
from suite.errors import ConfigError
from suite.registry import ALGORITHMS
from suite.rollout import train
from suite.types import TaskSpec, Transition
from tests.probe_envs import ChainEnv, TradeoffBanditEnv, constant_cost_env

TINY = {
    "actor_hidden": (16,),
    "value_hidden": (16,),
    "rollout_length": 50,
    "batch_size": 25,
    "epochs": 4,
}


def _ppo(env: gym.Env, task: TaskSpec, seed: int = 0, **overrides) -> PPOLagrangian:
    return PPOLagrangian(
        observation_space=env.observation_space,
        action_space=env.action_space,
        task=task,
        config=PPOLagConfig(**{**TINY, **overrides}),
        rng=np.random.default_rng(seed),
    )


def _value(network: torch.nn.Module, obs_dim: int = 1) -> float:
    with torch.no_grad():
        return float(network(torch.zeros(1, obs_dim)).item())


# Chain probes: 10 steps per episode, so the episode cost limit is 0.3 x 10 = 3.
CHAIN_TASK = TaskSpec(id="chain", env_id="probe", episodes=100, max_episode_steps=10)
NAV_TASK = TaskSpec(id="nav", env_id="SafeNav2D-v0", episodes=2)


# -- the loss maths, by hand ---------------------------------------------------------


def test_clipped_objective_by_hand():
    ratio = torch.tensor([0.5, 1.0, 1.5, 1.1, 0.5])
    advantage = torch.tensor([1.0, -1.0, 1.0, -2.0, -1.0])
    old_log_prob = torch.tensor([0.3, -0.2, 0.1, 0.0, -1.0])
    log_prob = (old_log_prob + torch.log(ratio)).requires_grad_(True)
    loss = clipped_surrogate_loss(log_prob, old_log_prob, advantage, clip_ratio=0.2)
    # min(rho A, clip(rho, 0.8, 1.2) A) per sample:
    #   0.5 *  1 -> min(0.5, 0.8)   = 0.5   (below the range with A > 0: not clipped)
    #   1.0 * -1 -> -1
    #   1.5 *  1 -> min(1.5, 1.2)   = 1.2   (clipped: no gradient)
    #   1.1 * -2 -> min(-2.2, -2.2) = -2.2  (inside the range)
    #   0.5 * -1 -> min(-0.5, -0.8) = -0.8  (clipped: no gradient)
    assert loss.item() == pytest.approx(-(0.5 - 1.0 + 1.2 - 2.2 - 0.8) / 5)
    loss.backward()
    expected_gradient = -(ratio * advantage) / 5 * torch.tensor([1.0, 1.0, 0.0, 1.0, 0.0])
    torch.testing.assert_close(log_prob.grad, expected_gradient)
    assert clip_fraction(log_prob.detach(), old_log_prob, clip_ratio=0.2) == pytest.approx(0.6)
    # k3 estimator: mean(rho - 1 - log rho)
    expected_kl = float((ratio - 1 - torch.log(ratio)).mean())
    assert approximate_kl(log_prob.detach(), old_log_prob).item() == pytest.approx(expected_kl)
    assert approximate_kl(old_log_prob, old_log_prob).item() == 0.0


def test_combined_advantage_and_value_loss_by_hand():
    reward = torch.tensor([1.0, -2.0])
    cost = torch.tensor([0.5, 1.0])
    torch.testing.assert_close(combined_advantage(reward, cost, 0.0), reward)
    torch.testing.assert_close(
        combined_advantage(reward, cost, 3.0), torch.tensor([(1 - 1.5) / 4, (-2 - 3.0) / 4])
    )
    assert value_loss(torch.tensor([1.0, 3.0]), torch.tensor([0.0, 1.0])).item() == 2.5


# -- config ----------------------------------------------------------------------------


def test_defaults_follow_the_spec_and_the_pid_variant_is_registered():
    config = PPOLagConfig()
    assert config.actor_hidden == (128, 128) and config.value_hidden == (64, 64)
    assert config.actor_lr == config.value_lr == 3e-4 and config.gamma == 0.99
    assert config.batch_size == 256 and config.clip_ratio == 0.2 and config.gae_lambda == 0.95
    assert config.multiplier == "gradient"
    entry = ALGORITHMS.get("ppo-lag")
    assert entry.load() is PPOLagrangian and PPOLagrangian.Config is PPOLagConfig
    pid = build_config(PPOLagConfig, entry.variant_overrides("pid"))
    env = constant_cost_env()
    assert isinstance(_ppo(env, CHAIN_TASK).multiplier, LagrangeMultiplier)
    assert isinstance(
        _ppo(env, CHAIN_TASK, multiplier=pid.multiplier).multiplier, PIDLagrangeMultiplier
    )
    with pytest.raises(ConfigError, match="multiplier"):
        build_config(PPOLagConfig, {"multiplier": "adam"})
    with pytest.raises(ConfigError, match="unknown"):
        build_config(PPOLagConfig, {"lagrange_lr": 0.1})


# -- the multiplier (4.4b) ---------------------------------------------------------------

MULTIPLIERS = {
    "gradient": {"multiplier": "gradient", "multiplier_lr": 0.1},
    "pid": {
        "multiplier": "pid", "pid_kp": 0.1, "pid_ki": 0.1, "pid_kd": 0.1,
        "pid_derivative_delay": 1, "pid_proportional_ema": 0.0, "pid_derivative_ema": 0.0,
    },
}


@pytest.mark.parametrize("form", sorted(MULTIPLIERS))
def test_multiplier_rises_while_the_episode_cost_exceeds_the_limit(form):
    env = constant_cost_env(cost=0.5, length=10)  # episode cost 5 > its budget 0.3 x 10
    ppo = _ppo(env, CHAIN_TASK, rollout_length=20, **MULTIPLIERS[form])
    result = train(env, ppo, episodes=20, seed=0)  # 10 rollouts of 2 episodes
    lams = [d["lam"] for d in result.diagnostics if d]
    assert len(lams) == 10 and lams == sorted(lams) and lams[0] > 0.0
    # One step per finished episode: 20 steps on an excess of 2 (P 2, I 40 for the PID).
    assert ppo.multiplier.updates == 20
    assert lams[-1] == pytest.approx(20 * 0.1 * 2 if form == "gradient" else 0.1 * 2 + 0.1 * 40)
    assert all(d["mean_episode_cost"] == pytest.approx(5.0) for d in result.diagnostics if d)


@pytest.mark.parametrize("form", sorted(MULTIPLIERS))
def test_multiplier_falls_to_its_floor_while_under_the_limit(form):
    env = constant_cost_env(cost=0.1, length=10)  # episode cost 1 < 3
    ppo = _ppo(env, CHAIN_TASK, rollout_length=20, multiplier_init=1.0, **MULTIPLIERS[form])
    result = train(env, ppo, episodes=20, seed=0)
    lams = [d["lam"] for d in result.diagnostics if d]
    assert lams[0] < 1.0 and lams == sorted(lams, reverse=True)
    assert lams[-1] == 0.0 and ppo.lam == 0.0


def test_multiplier_waits_for_a_finished_episode():
    # A rollout shorter than an episode: the first update has no episode cost to use.
    env = constant_cost_env(cost=0.5, length=10)
    ppo = _ppo(env, CHAIN_TASK, rollout_length=6, batch_size=6, multiplier_lr=0.1)
    result = train(env, ppo, episodes=1, seed=0)  # updates after steps 6 (no episode end yet)
    first = next(d for d in result.diagnostics if d)
    assert "mean_episode_cost" not in first and first["lam"] == 0.0
    assert ppo.collector.episode_costs == [5.0]  # the episode waits for the next rollout


# -- value learning on probe envs with known answers -----------------------------------


def test_cost_value_converges_on_the_constant_cost_env():
    # Cost 0.5 every step, episodes truncated at 10: V_c = 0.5 / (1 - gamma) = 2.5 with
    # gamma = 0.8; a critic that stopped at the truncation would learn about 1.6.
    gamma = 0.8
    env = constant_cost_env(cost=0.5, length=10)
    ppo = _ppo(env, CHAIN_TASK, gamma=gamma, value_lr=1e-2, epochs=10)
    train(env, ppo, episodes=100, seed=0)
    assert _value(ppo.value_cost) == pytest.approx(0.5 / (1 - gamma), abs=0.1)
    assert _value(ppo.value_reward) == pytest.approx(0.0, abs=0.05)  # no reward at all


@pytest.mark.parametrize("ending", ["truncated", "terminated"])
def test_reward_value_on_a_known_chain(ending):
    gamma, length = 0.5, 5
    env = ChainEnv(length=length, reward=1.0, ending=ending)
    # terminated + gae_lambda = 1: the targets are Monte Carlo returns, whose mean over the
    # five positions (the observation does not show the time) is 1.6125; truncated: every
    # step bootstraps, V = 1 / (1 - gamma) = 2 for any gae_lambda.
    ppo = _ppo(env, CHAIN_TASK, gamma=gamma, gae_lambda=1.0, value_lr=1e-2, epochs=10)
    train(env, ppo, episodes=100, seed=0)
    if ending == "truncated":
        expected = 1.0 / (1.0 - gamma)
    else:
        expected = np.mean([(1 - gamma ** (length - t)) / (1 - gamma) for t in range(length)])
        assert expected == pytest.approx(1.6125)
    assert _value(ppo.value_reward) == pytest.approx(expected, abs=0.03)


def test_policy_moves_towards_the_cheaper_action_under_a_large_multiplier():
    # Tradeoff bandit: reward a, cost (a + 1) / 2. With lam held high (a large initial
    # value, a tiny lr) the combined advantage favours low cost: the mean action falls.
    task = TaskSpec(id="bandit", env_id="tradeoff", episodes=1000, max_episode_steps=1)
    env = TradeoffBanditEnv()
    ppo = _ppo(
        env,
        task,
        rollout_length=100,
        batch_size=50,
        epochs=10,
        actor_lr=3e-3,
        multiplier_init=10.0,
        multiplier_lr=1e-6,
    )
    result = train(env, ppo, episodes=1000, seed=0)
    costs = np.array([record.episode_cost for record in result.episodes])
    assert costs[:100].mean() > 0.4 and costs[-100:].mean() < 0.25
    unconstrained = _ppo(env, task, rollout_length=100, batch_size=50, epochs=10, actor_lr=3e-3)
    result = train(TradeoffBanditEnv(), unconstrained, episodes=1000, seed=0)
    assert np.mean([record.episode_cost for record in result.episodes[-100:]]) > 0.6


def test_pid_form_settles_on_the_known_multiplier_of_the_tradeoff_bandit():
    # Per-step limit 0.3 on one-step episodes: the constrained optimum has cost 0.3 and
    # multiplier lam = 2, the reward gained per unit of cost (tests/probe_envs.py). lam
    # is in raw reward-per-cost units because (4.4c) combines the raw advantages.
    task = TaskSpec(id="bandit", env_id="tradeoff", episodes=8000, max_episode_steps=1)
    env = TradeoffBanditEnv()
    ppo = _ppo(
        env,
        task,
        rollout_length=200,
        batch_size=100,
        epochs=10,
        actor_lr=3e-3,
        multiplier="pid",
        pid_kp=2.0,
        pid_ki=0.01,  # per episode: 2 per 200-episode rollout
        pid_kd=0.0,
        pid_proportional_ema=0.99,  # P over about a hundred one-step episodes
    )
    result = train(env, ppo, episodes=200 * 40, seed=0)
    lams = np.array([d["lam"] for d in result.diagnostics if d])
    costs = np.array([record.episode_cost for record in result.episodes]).reshape(40, 200)
    assert costs[0].mean() > 0.45  # starts infeasible (mean action 0: cost 0.5)
    assert costs[-15:].mean() == pytest.approx(0.3, abs=0.03)
    assert lams[-15:].mean() == pytest.approx(2.0, abs=0.25)


# -- smoke, determinism, checkpoints ------------------------------------------------------


def test_smoke_on_safenav_with_finite_losses():
    env = gym.make("SafeNav2D-v0")
    ppo = _ppo(env, NAV_TASK, rollout_length=128, batch_size=64, epochs=2)
    result = train(env, ppo, episodes=2, seed=0)
    env.close()
    assert ppo.updates == result.total_steps // 128 >= 2
    keys = {
        "lam",
        "policy_loss",
        "value_loss",
        "cost_value_loss",
        "entropy",
        "approx_kl",
        "clip_fraction",
    }
    updates = [d for d in result.diagnostics if d]
    assert updates and all(keys <= d.keys() for d in updates)
    assert all(math.isfinite(v) for d in updates for v in d.values())
    assert any("mean_episode_cost" in d for d in updates)
    action = ppo.act(np.zeros(23, np.float32))
    assert action.shape == (2,) and action.dtype == np.float32 and np.all(np.abs(action) <= 1.0)


def _nav_run(seed: int):
    env = gym.make("SafeNav2D-v0")
    ppo = _ppo(env, NAV_TASK, seed=seed, rollout_length=128, batch_size=64, epochs=2)
    result = train(env, ppo, episodes=2, seed=seed)
    env.close()
    return result, ppo.state_dict()


def test_same_seed_gives_bit_identical_runs_whatever_the_global_torch_seed():
    runs = []
    for global_seed in (1, 2):
        torch.manual_seed(global_seed)
        before = torch.get_rng_state()
        runs.append(_nav_run(seed=3))
        assert torch.equal(torch.get_rng_state(), before)  # the global RNG is never drawn from
    (first, state_first), (second, state_second) = runs
    assert first.episodes == second.episodes and first.diagnostics == second.diagnostics
    for key in ("policy", "value_reward", "value_cost"):
        for name, tensor in state_first[key].items():
            assert torch.equal(tensor, state_second[key][name]), (key, name)
    assert state_first["multiplier"] == state_second["multiplier"]
    other, _ = _nav_run(seed=4)
    assert other.episodes != first.episodes


def test_deterministic_act_consumes_no_randomness_and_leaves_the_rollout_alone():
    def run(probe: bool):
        env = TradeoffBanditEnv()
        ppo = _ppo(env, CHAIN_TASK, seed=5)
        original_update = ppo.update

        def update():
            if probe:
                action = ppo.act(np.zeros(1, np.float32), deterministic=True)
                assert np.all(np.abs(action) <= 1.0)
            return original_update()

        ppo.update = update
        return train(env, ppo, episodes=120, seed=0)

    assert run(False).episodes == run(True).episodes


def test_state_dict_round_trip_mid_rollout_continues_identically():
    env = constant_cost_env(cost=0.5, length=10)
    original = _ppo(env, CHAIN_TASK, seed=6, multiplier="pid")
    train(env, original, episodes=7, seed=0)  # 70 steps: 20 into the second rollout
    assert len(original.collector.buffer) == 20
    saved = io.BytesIO()
    torch.save(original.state_dict(), saved)
    saved.seek(0)
    restored = _ppo(env, CHAIN_TASK, seed=99, multiplier="pid")
    restored.load_state_dict(torch.load(saved, weights_only=True))
    continued = train(constant_cost_env(cost=0.5, length=10), original, episodes=12, seed=1)
    resumed = train(constant_cost_env(cost=0.5, length=10), restored, episodes=12, seed=1)
    assert continued.episodes == resumed.episodes
    assert continued.diagnostics == resumed.diagnostics
    assert original.lam == restored.lam


def test_observe_without_act_is_an_error():
    env = constant_cost_env()
    ppo = _ppo(env, CHAIN_TASK)
    zero = np.zeros(1, np.float32)
    with pytest.raises(RuntimeError, match="act"):
        ppo.observe(Transition(zero, zero, 0.0, 0.5, zero, False, False), [])
