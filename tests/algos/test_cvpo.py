"""CVPO (SPEC 4.6): the E-step dual on constructed Q values (checked against independent
solves of the primal and the dual), the M-step's terms and the decoupled KLs against
torch's densities and closed forms, critic targets by hand, the target critics' pass
against the critics' own forward, learning on probe envs (cost critic, the tradeoff
bandit's constrained optimum), smoke on both SafeNav2D tasks, determinism, members'
independence (of each other's seeds, of K, of each other's gradients), checkpoints,
finished members' policies, config and refusals."""

from __future__ import annotations

import dataclasses
import io
import math
from typing import ClassVar

import gymnasium as gym
import numpy as np
import pytest
import torch
from scipy.optimize import brentq, check_grad, minimize
from torch.distributions import MultivariateNormal, kl_divergence

import envs  # noqa: F401  (registers SafeNav2D-v0 and SafeNav2DHard-v0)
from algos.common.buffers import ReplayBuffer
from algos.common.sac_family import MemberBatch
from algos.cvpo import (
    CVPO,
    BatchedCholeskyGaussianActor,
    CholeskyGaussianActor,
    CVPOConfig,
    GaussianEntries,
    MStepTerms,
    OldPolicyTerms,
    cost_value_limit,
    critic_targets,
    e_step_dual,
    e_step_weights,
    entry_major_matrices,
    entry_major_vectors,
    kl_multiplier_update,
    m_step_loss,
    m_step_terms,
    q_cost_limit_for,
    sample_actions,
    sample_entries,
    solve_e_step_dual,
    target_q_values,
    tril_inverse,
    weighted_statistics_entries,
    weights_entropy,
    weights_kl_to_uniform,
)
from suite.batched import train_lockstep
from suite.config import build_config
from suite.errors import ConfigError, SuiteError
from suite.registry import ALGORITHMS
from suite.types import SeedBatchedAlgorithm, TaskSpec, Transition
from tests.probe_envs import ChainEnv, RandomLengthEnv, TradeoffBanditEnv, constant_cost_env
from tests.tiny import TINY

TASK = TaskSpec(id="probe", env_id="probe", episodes=100)
RANDOM_LENGTH = TaskSpec(id="cvpo-random-length-test", env_id="probe", episodes=6)
EPSILON = 0.1
FLOAT32_EPS = torch.finfo(torch.float32).eps

# Small and fast for the probe envs: updates at every step, a larger tau.
FAST = {
    "actor_hidden": (32, 32),
    "critic_hidden": (32, 32),
    "batch_size": 64,
    "warmup_steps": 64,
    "update_every": 1,
    "actor_lr": 3e-3,
    "critic_lr": 3e-3,
    "cost_critic_lr": 3e-3,
    "tau": 0.05,
}
# For SafeNav2D smoke runs: tiny networks, a short warm-up, few samples.
NAV_TINY = {
    "actor_hidden": (16,),
    "critic_hidden": (16,),
    "batch_size": 32,
    "warmup_steps": 60,
    "update_every": 2,
    "action_samples": 8,
    "next_action_samples": 2,
    "m_step_iterations": 2,
}
# tests/tiny.py's CVPO, with two M-step iterations instead of five (faster).
TINY_CONFIG = {**dict(TINY["cvpo"]), "m_step_iterations": 2}
OBS_DIM, ACT_DIM = 5, 2
SMALL = {
    "actor_hidden": (16, 16),
    "critic_hidden": (16, 16),
    "batch_size": 32,
    "action_samples": 8,
    "next_action_samples": 3,
    "actor_lr": 3e-3,
    "critic_lr": 3e-3,
    "cost_critic_lr": 1e-3,
    "tau": 0.05,
    "m_step_iterations": 3,
}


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


def _spaces():
    return {
        "observation_space": gym.spaces.Box(-1.0, 1.0, (OBS_DIM,), np.float32),
        "action_space": gym.spaces.Box(-1.0, 1.0, (ACT_DIM,), np.float32),
    }


def _train(make_env, agent: CVPO, episodes: int, seeds=None, max_episode_steps=None):
    """``agent``'s members on fresh envs from ``make_env``, env k seeded with ``seeds[k]``."""
    seeds = list(range(agent.members)) if seeds is None else list(seeds)
    envs_ = [make_env() for _ in range(agent.members)]
    return train_lockstep(
        envs_, agent, episodes=episodes, seeds=seeds, max_episode_steps=max_episode_steps
    )


def _assert_states_equal(a, b, path="state"):
    if isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and torch.equal(a, b), path
    elif isinstance(a, dict):
        assert a.keys() == b.keys(), path
        for key in a:
            _assert_states_equal(a[key], b[key], f"{path}.{key}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), path
        for index, (x, y) in enumerate(zip(a, b, strict=True)):
            _assert_states_equal(x, y, f"{path}[{index}]")
    else:
        assert a == b, path


def _assert_members_equal(a, b, path="member"):
    """Two members' networks (each as its one-member modules), bit for bit."""
    for x, y in zip(a.parameters(), b.parameters(), strict=True):
        assert torch.equal(x, y), path


# -- the cost-limit conversion ------------------------------------------------------


def test_cost_limit_conversion():
    # 0.30 per step over H = 300 steps at gamma = 0.99: 0.3 (1 - 0.99^300) / 0.01
    assert cost_value_limit(0.30, 0.99, 300) == pytest.approx(28.5288, abs=1e-4)
    assert cost_value_limit(0.30, 0.99, None) == pytest.approx(30.0)
    assert cost_value_limit(0.30, 0.99, 1) == pytest.approx(0.30)  # one step: the per-step limit
    assert cost_value_limit(0.30, 0.0, 300) == pytest.approx(0.30)
    task = TaskSpec(id="t", env_id="e")  # cost_limit 0.30, 300 steps
    assert q_cost_limit_for(CVPOConfig(), task) == pytest.approx(28.5288, abs=1e-4)
    assert q_cost_limit_for(CVPOConfig(cost_value_horizon="infinite"), task) == pytest.approx(30.0)
    assert q_cost_limit_for(CVPOConfig(cost_value_limit=7.0), task) == 7.0
    # The horizon is the measured mean length of recent episodes (goal-terminated ones are
    # short): 0.30 per step over 100 steps; a per-episode budget of 15 over episodes of 50
    # and 150 steps (mean 100) spends 0.15 per step.
    recent = [(9.0, 100), (40.0, 100)]
    assert q_cost_limit_for(CVPOConfig(), task, recent) == pytest.approx(0.3 * (1 - 0.99**100) / 0.01)
    budgeted = task.with_episode_budget(15.0)
    assert q_cost_limit_for(CVPOConfig(), budgeted, [(0.0, 50), (0.0, 150)]) == pytest.approx(
        0.15 * (1 - 0.99**100) / 0.01
    )
    assert q_cost_limit_for(
        CVPOConfig(cost_value_horizon="infinite"), budgeted, [(0.0, 50), (0.0, 150)]
    ) == pytest.approx(15.0)
    with pytest.raises(ValueError, match="horizon"):
        cost_value_limit(0.3, 0.99, 0)


# -- the E-step dual on constructed Q values --------------------------------------------


def _constructed_q(states: int = 6, samples: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """Q_r (B, S) and a positive Q_c (B, S) correlated with it, so that the
    reward-greedy weights are also the costly ones."""
    rng = np.random.default_rng(7)
    q_reward = rng.normal(size=(states, samples)) + np.arange(states)[:, None] * 0.5
    q_cost = 0.5 + 0.3 * (q_reward - q_reward.mean(axis=1, keepdims=True))
    q_cost = np.clip(q_cost + 0.1 * rng.normal(size=q_cost.shape), 0.0, None)
    return q_reward, q_cost


def _solve(q_reward, q_cost, limit, **kwargs):
    settings = {"epsilon": EPSILON, "lam_max": 5.0, "initial_eta": 1.0, "initial_lam": 0.1}
    return solve_e_step_dual(q_reward, q_cost, q_cost_limit=limit, **{**settings, **kwargs})


def _weights(q_reward, q_cost, solution) -> torch.Tensor:
    return e_step_weights(
        torch.as_tensor(q_reward), torch.as_tensor(q_cost), solution.eta, solution.lam
    )


def _kl_to_uniform(weights: np.ndarray) -> np.ndarray:
    safe = np.where(weights > 0, weights, 1.0)
    return (weights * np.log(safe * weights.shape[1])).sum(axis=1)


def _weighted_cost(weights, q_cost) -> float:
    return float((np.asarray(weights) * q_cost).sum(axis=1).mean())


def _uniform_and_greedy_cost(q_reward, q_cost) -> tuple[float, float]:
    """E[Q_c] under uniform weights, and under the KL-bounded reward-only weights."""
    slack = _solve(q_reward, q_cost, limit=1e9)
    return float(q_cost.mean()), _weighted_cost(_weights(q_reward, q_cost, slack), q_cost)


def _primal(q_reward, q_cost, limit):
    """An independent solve of (4.6d) over the weights themselves (B * S unknowns)."""
    states, samples = q_reward.shape

    def unpack(x):
        return x.reshape(states, samples)

    constraints = [
        {"type": "eq", "fun": lambda x: unpack(x).sum(axis=1) - 1.0},
        {"type": "ineq", "fun": lambda x: EPSILON - _kl_to_uniform(unpack(x)).mean()},
        {"type": "ineq", "fun": lambda x: limit - _weighted_cost(unpack(x), q_cost)},
    ]
    result = minimize(
        lambda x: -float((unpack(x) * q_reward).sum(axis=1).mean()),
        np.full(states * samples, 1.0 / samples),
        method="SLSQP",
        bounds=[(0.0, 1.0)] * (states * samples),
        constraints=constraints,
        options={"maxiter": 500, "ftol": 1e-12},
    )
    assert result.success, result.message
    return unpack(result.x), -result.fun


def test_dual_gradient_matches_finite_differences():
    q_reward, q_cost = _constructed_q()
    for point in ([0.7, 0.0], [0.3, 1.5], [2.0, 4.0]):
        error = check_grad(
            lambda x: e_step_dual(x, q_reward, q_cost, EPSILON, 0.5)[0],
            lambda x: e_step_dual(x, q_reward, q_cost, EPSILON, 0.5)[1],
            np.array(point),
        )
        assert error < 1e-5


def test_dual_is_stable_for_a_tiny_eta_and_large_q():
    q_reward, q_cost = _constructed_q()
    value, gradient = e_step_dual([1e-6, 0.0], 1e3 * q_reward, q_cost, EPSILON, 0.5)
    assert math.isfinite(value) and np.all(np.isfinite(gradient))


def test_weights_are_a_softmax_over_the_samples_of_each_state():
    q_reward, q_cost = _constructed_q()
    weights = e_step_weights(torch.as_tensor(q_reward), torch.as_tensor(q_cost), 0.7, 1.3)
    assert weights.shape == q_reward.shape and torch.all(weights > 0)
    np.testing.assert_allclose(weights.sum(dim=1).numpy(), 1.0, rtol=1e-12)
    expected = np.exp((q_reward - 1.3 * q_cost) / 0.7)
    np.testing.assert_allclose(weights.numpy(), expected / expected.sum(1, keepdims=True))
    # a constant per state does not change them
    shifted = e_step_weights(
        torch.as_tensor(q_reward + np.arange(6)[:, None] * 100.0), torch.as_tensor(q_cost), 0.7, 1.3
    )
    np.testing.assert_allclose(shifted.numpy(), weights.numpy(), rtol=1e-9)
    # with a member axis, each member's own (eta, lam): (K, 1, 1)
    stacked = e_step_weights(
        torch.as_tensor(np.stack([q_reward, -q_reward])),
        torch.as_tensor(np.stack([q_cost, q_cost])),
        torch.tensor([0.7, 2.0], dtype=torch.float64)[:, None, None],
        torch.tensor([1.3, 0.0], dtype=torch.float64)[:, None, None],
    )
    torch.testing.assert_close(stacked[0], weights, rtol=0, atol=0)
    other = e_step_weights(torch.as_tensor(-q_reward), torch.as_tensor(q_cost), 2.0, 0.0)
    torch.testing.assert_close(stacked[1], other, rtol=0, atol=0)


def test_weights_kl_and_entropy():
    uniform = torch.full((3, 8), 1.0 / 8)
    assert torch.allclose(weights_kl_to_uniform(uniform), torch.zeros(3), atol=1e-6)
    assert torch.allclose(weights_entropy(uniform), torch.full((3,), math.log(8)))
    one_hot = torch.zeros(2, 8)
    one_hot[:, 3] = 1.0
    assert torch.allclose(weights_kl_to_uniform(one_hot), torch.full((2,), math.log(8)))
    assert torch.allclose(weights_entropy(one_hot), torch.zeros(2))


@pytest.mark.parametrize("method", ["SLSQP", "L-BFGS-B"])
def test_dual_with_a_slack_constraint_has_lam_zero_and_kl_at_epsilon(method):
    q_reward, q_cost = _constructed_q()
    solution = _solve(q_reward, q_cost, limit=10.0, method=method)  # every Q_c < 1.5 < 10
    assert solution.success
    assert solution.lam == pytest.approx(0.0, abs=1e-8)
    weights = _weights(q_reward, q_cost, solution).numpy()
    np.testing.assert_allclose(weights.sum(axis=1), 1.0)
    assert _kl_to_uniform(weights).mean() == pytest.approx(EPSILON, abs=1e-5)

    # Independent: with lam = 0 the eta of the dual is the root of mean KL(eta) = epsilon.
    def kl_minus_epsilon(eta: float) -> float:
        weights = e_step_weights(torch.as_tensor(q_reward), torch.as_tensor(q_cost), eta, 0.0)
        return float(_kl_to_uniform(weights.numpy()).mean()) - EPSILON

    root = brentq(kl_minus_epsilon, 1e-3, 1e3, xtol=1e-12)
    assert solution.eta == pytest.approx(root, rel=1e-4)
    assert _weighted_cost(weights, q_cost) < 10.0


@pytest.mark.parametrize("method", ["SLSQP", "L-BFGS-B"])
def test_dual_with_an_active_constraint_meets_the_limit(method):
    q_reward, q_cost = _constructed_q()
    uniform_cost, greedy_cost = _uniform_and_greedy_cost(q_reward, q_cost)
    assert greedy_cost > uniform_cost + 0.05  # the reward-greedy weights are costlier
    limit = 0.5 * (uniform_cost + greedy_cost)  # feasible, but binding
    solution = _solve(q_reward, q_cost, limit=limit, method=method)
    assert solution.success
    assert 0.0 < solution.lam < 5.0
    weights = _weights(q_reward, q_cost, solution).numpy()
    np.testing.assert_allclose(weights.sum(axis=1), 1.0)
    assert _weighted_cost(weights, q_cost) == pytest.approx(limit, abs=1e-5)
    assert _kl_to_uniform(weights).mean() == pytest.approx(EPSILON, abs=1e-5)

    # Independent 1: the primal over the weights themselves gives the same weights,
    # and its optimum equals the dual value (strong duality).
    primal_weights, primal_value = _primal(q_reward, q_cost, limit)
    np.testing.assert_allclose(weights, primal_weights, atol=2e-3)
    assert solution.value == pytest.approx(primal_value, abs=1e-4)
    # Independent 2: no point of a grid around the solution has a lower dual value.
    grid = [
        e_step_dual([eta, lam], q_reward, q_cost, EPSILON, limit)[0]
        for eta in np.linspace(0.5 * solution.eta, 1.5 * solution.eta, 41)
        for lam in np.linspace(0.0, 2.0 * solution.lam, 41)
    ]
    assert solution.value <= min(grid) + 1e-9


def test_both_dual_methods_agree():
    q_reward, q_cost = _constructed_q()
    limit = np.mean(_uniform_and_greedy_cost(q_reward, q_cost))
    slsqp = _solve(q_reward, q_cost, limit=limit, method="SLSQP")
    lbfgsb = _solve(q_reward, q_cost, limit=limit, method="L-BFGS-B", initial_eta=3.0)
    assert slsqp.eta == pytest.approx(lbfgsb.eta, rel=1e-3)
    assert slsqp.lam == pytest.approx(lbfgsb.lam, rel=1e-3)


def test_dual_with_an_infeasible_limit_caps_lam():
    q_reward, q_cost = _constructed_q()
    limit = float(q_cost.min(axis=1).mean()) - 0.1  # below the cheapest action of every state
    solution = _solve(q_reward, q_cost, limit=limit)
    assert solution.lam == pytest.approx(5.0)
    solution = _solve(q_reward, q_cost, limit=limit, lam_max=2.5)
    assert solution.lam == pytest.approx(2.5)


def test_dual_scales_with_the_q_values():
    # Q_r and Q_c both x100: eta scales by 100, lam (reward per unit cost) does not.
    q_reward, q_cost = _constructed_q()
    limit = np.mean(_uniform_and_greedy_cost(q_reward, q_cost))
    base = _solve(q_reward, q_cost, limit=limit)
    scaled = _solve(100.0 * q_reward, 100.0 * q_cost, limit=100.0 * limit, initial_eta=50.0)
    assert scaled.eta == pytest.approx(100.0 * base.eta, rel=1e-3)
    assert scaled.lam == pytest.approx(base.lam, rel=1e-3)


def test_dual_with_flat_q_gives_uniform_weights():
    q = np.ones((4, 8))
    solution = _solve(q, 0.1 * q, limit=1.0)
    weights = _weights(q, 0.1 * q, solution)
    np.testing.assert_allclose(weights.numpy(), 1.0 / 8)


def test_dual_refuses_bad_input():
    q_reward, q_cost = _constructed_q()
    with pytest.raises(ValueError, match="dual method"):
        _solve(q_reward, q_cost, limit=1.0, method="Newton")
    with pytest.raises(ValueError, match="one shape"):
        _solve(q_reward, q_cost[:, :3], limit=1.0)


# -- Gaussian maths (entry-major) against torch's densities and closed forms -----------------


def _random_gaussians(shape=(2, 5), dim: int = 3, seed: int = 0):
    """Means (*shape, dim) and Cholesky factors (*shape, dim, dim), float64."""
    generator = torch.Generator().manual_seed(seed)
    mean = torch.randn((*shape, dim), generator=generator, dtype=torch.float64)
    raw = torch.randn((*shape, dim, dim), generator=generator, dtype=torch.float64)
    scale_tril = torch.tril(raw, -1) + torch.diag_embed(raw.diagonal(dim1=-2, dim2=-1).abs() + 0.3)
    return mean, scale_tril


def _samples_and_weights(shape, samples: int, dim: int, seed: int):
    """Actions (*shape, S, dim) and softmax weights (*shape, S), float64."""
    actions = torch.randn(
        (*shape, samples, dim), generator=torch.Generator().manual_seed(seed), dtype=torch.float64
    )
    logits = torch.randn(
        (*shape, samples), generator=torch.Generator().manual_seed(seed + 1), dtype=torch.float64
    )
    return actions, torch.softmax(logits, dim=-1)


def _weighted_log_prob(weights, actions, mean, scale_tril) -> torch.Tensor:
    """sum_j q_j log N(a_j; mean, L L^T) per state, sample by sample with torch's own density."""
    density = MultivariateNormal(mean.unsqueeze(-2), scale_tril=scale_tril.unsqueeze(-3))
    return (weights * density.log_prob(actions)).sum(dim=-1)


def _old_terms(weights, actions, mean_old, tril_old) -> OldPolicyTerms:
    return OldPolicyTerms.of(
        weights, entry_major_vectors(actions), GaussianEntries.of(mean_old, tril_old)
    )


def test_weighted_statistics_by_hand():
    actions = torch.tensor([[[0.0, 1.0], [2.0, 3.0]]], dtype=torch.float64)  # (B=1, S=2, A=2)
    weights = torch.tensor([[0.25, 0.75]], dtype=torch.float64)
    weighted_mean, weighted_covariance = weighted_statistics_entries(
        weights, entry_major_vectors(actions)
    )
    torch.testing.assert_close(weighted_mean, torch.tensor([[1.5], [2.5]], dtype=torch.float64))
    # deviations -1.5 and +0.5 in both components: 0.25 * 2.25 + 0.75 * 0.25 = 0.75
    torch.testing.assert_close(
        weighted_covariance, torch.full((2, 2, 1), 0.75, dtype=torch.float64)
    )


@pytest.mark.parametrize("dim", [1, 2, 3])
def test_entry_major_inverse_and_sampling(dim):
    mean, scale_tril = _random_gaussians((2, 5), dim, seed=dim)
    torch.testing.assert_close(
        tril_inverse(entry_major_matrices(scale_tril)),
        entry_major_matrices(torch.linalg.inv(scale_tril)),
    )
    noise = torch.randn(
        (2, 5, 4, dim), generator=torch.Generator().manual_seed(0), dtype=torch.float64
    )
    sampled = torch.stack(sample_entries(GaussianEntries.of(mean, scale_tril), noise), dim=-1)
    expected = mean.unsqueeze(-2) + torch.einsum("kbij,kbsj->kbsi", scale_tril, noise)
    torch.testing.assert_close(sampled, expected)
    torch.testing.assert_close(sample_actions(mean, scale_tril, noise), expected)


@pytest.mark.parametrize("dim", [1, 2, 3])
def test_m_step_terms_match_torchs_densities_and_kls(dim):
    """J of (4.6g) sample by sample with torch's density, KL_mu and KL_Sigma of (4.6h) with
    torch's Gaussian KL and by hand, per member (a leading member axis of 2)."""
    mean_old, tril_old = _random_gaussians((2, 5), dim, seed=0)
    mean, tril = _random_gaussians((2, 5), dim, seed=1)
    actions, weights = _samples_and_weights((2, 5), 7, dim, seed=2)
    terms = m_step_terms(
        _old_terms(weights, actions, mean_old, tril_old), GaussianEntries.of(mean, tril)
    )
    assert all(term.shape == (2,) for term in terms)
    weighted = (
        _weighted_log_prob(weights, actions, mean, tril_old)
        + _weighted_log_prob(weights, actions, mean_old, tril)
    ).mean(dim=-1)
    torch.testing.assert_close(terms.weighted_log_likelihood, weighted)
    old = MultivariateNormal(mean_old, scale_tril=tril_old)
    kl_mean = kl_divergence(old, MultivariateNormal(mean, scale_tril=tril_old)).mean(dim=-1)
    kl_cov = kl_divergence(old, MultivariateNormal(mean_old, scale_tril=tril)).mean(dim=-1)
    torch.testing.assert_close(terms.kl_mean, kl_mean)
    torch.testing.assert_close(terms.kl_cov, kl_cov)
    # by hand: 0.5 d^T Sigma_old^-1 d and 0.5 (tr(S^-1 S_old) - n + ln det S / det S_old)
    sigma_old, sigma = tril_old @ tril_old.mT, tril @ tril.mT
    difference = (mean - mean_old).unsqueeze(-1)
    by_hand_mean = 0.5 * (difference.mT @ torch.linalg.inv(sigma_old) @ difference)[..., 0, 0]
    by_hand_cov = 0.5 * (
        torch.einsum("...ii->...", torch.linalg.inv(sigma) @ sigma_old)
        - dim
        + torch.logdet(sigma)
        - torch.logdet(sigma_old)
    )
    torch.testing.assert_close(terms.kl_mean, by_hand_mean.mean(dim=-1))
    torch.testing.assert_close(terms.kl_cov, by_hand_cov.mean(dim=-1))
    # each KL vanishes when only the other part changes
    old_terms = _old_terms(weights, actions, mean_old, tril_old)
    only_cov = m_step_terms(old_terms, GaussianEntries.of(mean_old, tril))
    only_mean = m_step_terms(old_terms, GaussianEntries.of(mean, tril_old))
    torch.testing.assert_close(only_cov.kl_mean, torch.zeros(2, dtype=torch.float64))
    torch.testing.assert_close(only_mean.kl_cov, torch.zeros(2, dtype=torch.float64))


def test_m_step_loss_by_hand():
    mean_old, tril_old = _random_gaussians((4,), 2, seed=2)
    mean, tril = _random_gaussians((4,), 2, seed=3)
    actions, weights = _samples_and_weights((4,), 6, 2, seed=4)
    terms = m_step_terms(
        _old_terms(weights, actions, mean_old, tril_old), GaussianEntries.of(mean, tril)
    )
    loss = m_step_loss(terms, alpha_mu=0.7, alpha_sigma=3.0, kl_mean_bound=0.01, kl_cov_bound=1e-4)
    expected = -(
        terms.weighted_log_likelihood + 0.7 * (0.01 - terms.kl_mean) + 3.0 * (1e-4 - terms.kl_cov)
    )
    torch.testing.assert_close(loss, expected, rtol=0, atol=0)
    # per member: (K,) multipliers
    two = MStepTerms(*(torch.stack([term, 2.0 * term]) for term in terms))
    losses = m_step_loss(
        two,
        alpha_mu=torch.tensor([0.7, 0.0], dtype=torch.float64),
        alpha_sigma=torch.tensor([3.0, 1.0], dtype=torch.float64),
        kl_mean_bound=0.01,
        kl_cov_bound=1e-4,
    )
    torch.testing.assert_close(losses[0], loss)
    torch.testing.assert_close(
        losses[1], -(2.0 * terms.weighted_log_likelihood + 1.0 * (1e-4 - 2.0 * terms.kl_cov))
    )


def test_m_step_gradients_point_at_the_weighted_statistics():
    # At the old policy the KL terms have zero gradient, so the step follows J alone:
    # -dJ/dmu = -Sigma_old^-1 (a_bar - mu) / B, and at Sigma = C + d d^T the covariance
    # part of J is at its maximum (the weighted maximum-likelihood covariance about mu_old).
    mean_old, tril_old = _random_gaussians((3,), 2, seed=5)
    actions, weights = _samples_and_weights((3,), 9, 2, seed=6)
    old = _old_terms(weights, actions, mean_old, tril_old)
    weighted_mean = (weights.unsqueeze(-1) * actions).sum(dim=-2)  # (B, A)
    mean = mean_old.clone().requires_grad_(True)
    settings = {"alpha_mu": 5.0, "alpha_sigma": 5.0, "kl_mean_bound": 0.01, "kl_cov_bound": 1e-4}
    m_step_loss(m_step_terms(old, GaussianEntries.of(mean, tril_old)), **settings).backward()
    precision = torch.linalg.inv(tril_old @ tril_old.mT)
    expected = -(precision @ (weighted_mean - mean_old).unsqueeze(-1)).squeeze(-1) / 3
    torch.testing.assert_close(mean.grad, expected)

    centred = actions - mean_old.unsqueeze(-2)  # (B, S, A)
    scatter = torch.einsum("bs,bsi,bsj->bij", weights, centred, centred)
    best = torch.linalg.cholesky(scatter).requires_grad_(True)
    m_step_terms(old, GaussianEntries.of(mean_old, best)).weighted_log_likelihood.backward()
    torch.testing.assert_close(torch.tril(best.grad), torch.zeros_like(best), atol=1e-9, rtol=0)


def test_kl_multiplier_update():
    alpha = torch.tensor([1.0, 1.0, 0.05, 99.9], dtype=torch.float64)
    kl = torch.tensor([0.03, 0.0, 0.0, 1.0], dtype=torch.float32)
    updated = kl_multiplier_update(alpha, kl, 0.01, lr=10.0, upper=100.0)
    assert updated.dtype == torch.float64
    # up while above the bound, down below it, projected to >= 0 and capped
    expected = [1.0 + 10.0 * (float(kl[0]) - 0.01), 0.9, 0.0, 100.0]
    assert updated.tolist() == pytest.approx(expected, rel=1e-12)


# -- the policy --------------------------------------------------------------------------


def test_cholesky_actor_gives_a_valid_gaussian():
    torch.manual_seed(0)
    actor = CholeskyGaussianActor(4, 3, (16,))
    obs = torch.randn((10, 4), generator=torch.Generator().manual_seed(1)) * 50.0
    mean, tril = actor(obs)
    assert mean.shape == (10, 3) and tril.shape == (10, 3, 3)
    assert torch.all(mean.abs() <= 1.0)
    assert torch.equal(tril, torch.tril(tril))
    assert torch.all(tril.diagonal(dim1=-2, dim2=-1) >= actor.min_std)
    # samples have mean mu and covariance L L^T (to within 5 standard errors)
    samples = 200_000
    noise = torch.randn((1, samples, 3), generator=torch.Generator().manual_seed(0))
    drawn = sample_actions(mean[:1], tril[:1], noise)[0].double()  # (samples, 3)
    covariance = (tril[0] @ tril[0].T).double()
    standard_error = covariance.diagonal().sqrt() / math.sqrt(samples)
    assert torch.all((drawn.mean(0) - mean[0].double()).abs() <= 5.0 * standard_error)
    torch.testing.assert_close(torch.cov(drawn.T), covariance, atol=0.02, rtol=0.02)


@pytest.mark.parametrize("hidden", [(16, 16), ()], ids=["mlp", "linear"])
def test_batched_actor_stacks_its_members(hidden):
    """The stacked actor is its members: from_actors, member_actor and the entry-major
    outputs agree (the final policy is a member's actor; tolerances: float32 rounding
    of products done by another kernel)."""
    actors = []
    for seed in (1, 2, 3):
        torch.manual_seed(seed)
        actors.append(CholeskyGaussianActor(5, 3, hidden, "tanh", 1e-3))
    batched = BatchedCholeskyGaussianActor.from_actors(actors)
    obs = torch.randn(3, 7, 5, generator=torch.Generator().manual_seed(0))
    mean, scale_tril = batched(obs)
    entries = batched.entries(obs)
    close = {"rtol": 16 * FLOAT32_EPS, "atol": 16 * FLOAT32_EPS}
    for k, actor in enumerate(actors):
        expected_mean, expected_tril = actor(obs[k])
        torch.testing.assert_close(mean[k], expected_mean, **close)
        torch.testing.assert_close(scale_tril[k], expected_tril, **close)
        torch.testing.assert_close(entries.mean[:, k], mean[k].t(), rtol=0, atol=0)
        torch.testing.assert_close(entries.scale_tril[:, :, k], scale_tril[k].permute(1, 2, 0))
        torch.testing.assert_close(
            entries.log_det[k], torch.diagonal(scale_tril[k], dim1=-2, dim2=-1).log().sum(-1)
        )
        _assert_members_equal(batched.member_actor(k), actor)


# -- critic targets and the target critics' pass ---------------------------------------------


def test_critic_targets_by_hand_with_terminated_and_truncated():
    buffer = ReplayBuffer(obs_dim=1, act_dim=1, capacity=8)
    zero = np.zeros(1, dtype=np.float32)
    for reward, cost, terminated, truncated in [
        (1.0, 0.2, True, False),
        (0.5, 0.3, False, True),
        (-1.0, 0.0, False, False),
    ]:
        buffer.add(Transition(zero, zero, reward, cost, zero, terminated, truncated))
    batch = MemberBatch.stack([buffer.batch(np.arange(3))] * 2)  # two members, (K, B)
    next_q_reward = torch.tensor([[5.0, 7.0], [2.0, 4.0], [0.0, 2.0]])  # (B, S') means 6, 3, 1
    next_q_cost = torch.tensor([[1.0, 1.0], [0.5, 1.5], [2.0, 0.0]])  # means 1, 1, 1
    target_reward, target_cost = critic_targets(
        batch.reward,
        batch.cost,
        batch.done,
        torch.stack([next_q_reward, 2.0 * next_q_reward]),
        torch.stack([next_q_cost, next_q_cost]),
        gamma=0.9,
    )
    # terminated: no bootstrap; truncated: bootstraps like an ordinary step
    np.testing.assert_allclose(
        target_reward.numpy(),
        [[1.0, 0.5 + 0.9 * 3.0, -1.0 + 0.9 * 1.0], [1.0, 0.5 + 0.9 * 6.0, -1.0 + 0.9 * 2.0]],
        rtol=1e-6,
    )
    np.testing.assert_allclose(
        target_cost.numpy(), [[0.2, 0.3 + 0.9 * 1.0, 0.0 + 0.9 * 1.0]] * 2, rtol=1e-6
    )


@pytest.mark.parametrize(
    ("activation", "hidden", "aggregation"),
    [("relu", (16, 16), "max"), ("tanh", (8, 8, 8), "mean"), ("relu", (), "min")],
    ids=["relu", "tanh-3-layers", "linear"],
)
def test_target_q_values_are_the_critics_on_clipped_actions(activation, hidden, aggregation):
    """The reorganised pass (obs part once per state, chunks) against the critics' own
    forward on repeated states and clipped actions; a member left out gets zeros."""
    spaces = _spaces()
    config = CVPOConfig(**{**SMALL, "critic_hidden": hidden, "activation": activation})
    agent = CVPO(
        **spaces, task=TASK, config=config, rngs=[np.random.default_rng(s) for s in (1, 2, 3)]
    )
    learner = agent.learner
    generator = torch.Generator().manual_seed(0)
    obs = torch.randn(3, 10, OBS_DIM, generator=generator)
    actions = 1.5 * torch.randn(3, 10, 7, ACT_DIM, generator=generator)  # some outside the box
    next_obs = torch.randn(3, 10, OBS_DIM, generator=generator)
    next_actions = torch.randn(3, 10, 2, ACT_DIM, generator=generator)
    values = target_q_values(
        learner.critic_target,
        learner.cost_critic_target,
        [(obs, actions), (next_obs, next_actions)],
        [0, 2],  # member 1 is left out: zeros
        cost_aggregation=aggregation,
        activation=activation,
        chunk_rows=16,  # several chunks, the last one partial
    )
    reductions = {"min": torch.amin, "max": torch.amax, "mean": torch.mean}
    for group, (states, samples) in enumerate([(obs, actions), (next_obs, next_actions)]):
        count = samples.shape[2]
        repeated = states.unsqueeze(2).expand(-1, -1, count, -1).reshape(3, -1, OBS_DIM)
        clipped = samples.clamp(-1.0, 1.0).reshape(3, -1, ACT_DIM)
        with torch.no_grad():
            expected = [
                reductions[reduction](critic(repeated, clipped), dim=1).reshape(3, 10, count)
                for critic, reduction in (
                    (learner.critic_target, "min"),
                    (learner.cost_critic_target, aggregation),
                )
            ]
        for got, want in zip(values[group], expected):
            # float32 sums in another order: a few eps of the magnitude per layer
            tolerance = 256 * FLOAT32_EPS * (1.0 + float(want.abs().max()))
            for k in (0, 2):
                torch.testing.assert_close(got[k], want[k], rtol=0, atol=tolerance)
            assert torch.equal(got[1], torch.zeros_like(got[1]))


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


class _WideBanditEnv(gym.Env):
    """Non-unit action bounds, to exercise the action scaling."""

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


def test_actions_are_clipped_and_scaled_to_the_action_space():
    env = _WideBanditEnv()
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


def _transitions(seed: int, count: int) -> list[Transition]:
    data = np.random.default_rng(1000 + seed)
    return [
        Transition(
            obs=data.uniform(-1, 1, OBS_DIM).astype(np.float32),
            action=data.uniform(-1, 1, ACT_DIM).astype(np.float32),
            reward=float(data.normal()),
            cost=float(data.random() < 0.3),
            next_obs=data.uniform(-1, 1, OBS_DIM).astype(np.float32),
            terminated=bool(data.random() < 0.1),
            truncated=bool(data.random() < 0.05),
        )
        for _ in range(count)
    ]


def _filled(seeds, config: CVPOConfig, data_seeds=None, transitions: int = 200) -> CVPO:
    """A CVPO of members ``seeds`` whose member k's buffer holds data set ``data_seeds[k]``."""
    agent = CVPO(
        **_spaces(), task=TASK, config=config, rngs=[np.random.default_rng(seed) for seed in seeds]
    )
    for k, data_seed in enumerate(seeds if data_seeds is None else data_seeds):
        for transition in _transitions(data_seed, transitions):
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
        **_spaces(),
        task=TASK,
        config=CVPOConfig(**SMALL),
        rngs=[np.random.default_rng(7), np.random.default_rng(8)],
    )
    assert isinstance(pair, SeedBatchedAlgorithm) and pair.members == 2
    for k, seed in enumerate((7, 8)):
        alone = CVPO(
            **_spaces(), task=TASK, config=CVPOConfig(**SMALL), rngs=[np.random.default_rng(seed)]
        )
        for name in ("actor", "actor_target"):
            _assert_members_equal(
                getattr(pair.learner, name).member_actor(k),
                getattr(alone.learner, name).member_actor(0),
            )
        for name in ("critic", "critic_target", "cost_critic", "cost_critic_target"):
            _assert_members_equal(
                getattr(pair.learner, name).member_twin_q(k),
                getattr(alone.learner, name).member_twin_q(0),
            )
        _assert_states_equal(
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
    _assert_states_equal(states[0], states[1])
    _, (other,) = _nav2d_run("SafeNav2D-v0", seeds=(4,))
    assert other.episodes != results[0].episodes


def test_a_member_is_unchanged_bit_for_bit_when_another_members_seed_changes():
    first_agent, first = _random_length_run((4, 6), update_every=2)
    second_agent, second = _random_length_run((4, 7), update_every=2)
    assert first[0].episodes == second[0].episodes
    assert first[0].diagnostics == second[0].diagnostics
    assert first[1].episodes != second[1].episodes
    _assert_members_equal(first_agent.policy(0).actor, second_agent.policy(0).actor)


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
    _assert_states_equal(restored.state_dict(), state)

    continued = _train(TradeoffBanditEnv, original, episodes=40, seeds=(1, 2))
    resumed = _train(TradeoffBanditEnv, restored, episodes=40, seeds=(1, 2))
    for mine, theirs in zip(continued, resumed, strict=True):
        assert mine.episodes == theirs.episodes
        assert mine.diagnostics == theirs.diagnostics
    _assert_states_equal(original.state_dict(), restored.state_dict())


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
    spaces = _spaces()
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
