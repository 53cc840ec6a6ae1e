"""CVPO (SPEC 4.6): the E-step dual on constructed Q values (checked against independent
solves of the primal and the dual), the decoupled KLs and the M-step against closed forms,
critic targets by hand, learning on probe envs (cost critic, the tradeoff bandit's
constrained optimum), smoke on both SafeNav2D tasks, determinism, checkpoints, config."""

from __future__ import annotations

import dataclasses
import io
import math

import gymnasium as gym
import numpy as np
import pytest
import torch
from scipy.optimize import brentq, check_grad, minimize
from torch.distributions import MultivariateNormal, kl_divergence

import envs  # noqa: F401  (registers SafeNav2D-v0 and SafeNav2DHard-v0)
from algos.common.buffers import ReplayBuffer
from algos.cvpo import (
    CVPO,
    CholeskyGaussianActor,
    CVPOConfig,
    KLMultipliers,
    aggregate_twin,
    cost_value_limit,
    critic_targets,
    decoupled_gaussian_kl,
    e_step_dual,
    e_step_weights,
    expected_log_likelihood,
    kl_multiplier_update,
    m_step_iterations,
    m_step_loss,
    m_step_terms,
    q_cost_limit_for,
    sample_actions,
    solve_e_step_dual,
    weighted_action_statistics,
    weights_entropy,
    weights_kl_to_uniform,
)
from suite.config import build_config
from suite.errors import ConfigError, SuiteError
from suite.registry import ALGORITHMS
from suite.rollout import train
from suite.types import TaskSpec, Transition
from tests.probe_envs import ChainEnv, TradeoffBanditEnv, constant_cost_env

TASK = TaskSpec(id="probe", env_id="probe", episodes=100)
EPSILON = 0.1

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
TINY = {
    "actor_hidden": (16,),
    "critic_hidden": (16,),
    "batch_size": 32,
    "warmup_steps": 60,
    "update_every": 2,
    "action_samples": 8,
    "next_action_samples": 2,
    "m_step_iterations": 2,
}
DIAGNOSTIC_KEYS = {
    "eta",
    "lam",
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
    "policy_std",
}


def _cvpo(env: gym.Env, seed: int = 0, task: TaskSpec = TASK, **overrides) -> CVPO:
    return CVPO(
        observation_space=env.observation_space,
        action_space=env.action_space,
        task=task,
        config=CVPOConfig(**{**FAST, **overrides}),
        rng=np.random.default_rng(seed),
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
    with pytest.raises(ValueError, match="horizon"):
        cost_value_limit(0.3, 0.99, 0)


# -- the E-step dual on constructed Q values --------------------------------------------


def _constructed_q(states: int = 6, samples: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """Q_r (B, K) and a positive Q_c (B, K) correlated with it, so that the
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
    """An independent solve of (4.6d) over the weights themselves (B * K unknowns)."""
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


# -- Gaussian maths against closed forms -----------------------------------------------


def _random_gaussians(batch: int = 5, dim: int = 3, seed: int = 0):
    generator = torch.Generator().manual_seed(seed)
    mean = torch.randn((batch, dim), generator=generator, dtype=torch.float64)
    raw = torch.randn((batch, dim, dim), generator=generator, dtype=torch.float64)
    scale_tril = torch.tril(raw, -1) + torch.diag_embed(raw.diagonal(dim1=-2, dim2=-1).abs() + 0.3)
    return mean, scale_tril


def _samples_and_weights(batch: int, samples: int, dim: int, seed: int):
    actions = torch.randn(
        (batch, samples, dim), generator=torch.Generator().manual_seed(seed), dtype=torch.float64
    )
    logits = torch.randn(
        (batch, samples), generator=torch.Generator().manual_seed(seed + 1), dtype=torch.float64
    )
    return actions, torch.softmax(logits, dim=-1)


def _weighted_log_prob(weights, actions, mean, scale_tril) -> torch.Tensor:
    """sum_k q_k log N(a_k; mean, L L^T) per state, sample by sample with torch's own density."""
    density = MultivariateNormal(mean.unsqueeze(1), scale_tril=scale_tril.unsqueeze(1))
    return (weights * density.log_prob(actions)).sum(dim=1)


def test_weighted_statistics_by_hand():
    actions = torch.tensor([[[0.0, 1.0], [2.0, 3.0]]], dtype=torch.float64)  # (1, 2, 2)
    weights = torch.tensor([[0.25, 0.75]], dtype=torch.float64)
    weighted_mean, weighted_covariance = weighted_action_statistics(weights, actions)
    torch.testing.assert_close(weighted_mean, torch.tensor([[1.5, 2.5]], dtype=torch.float64))
    # deviations -1.5 and +0.5 in both components: 0.25 * 2.25 + 0.75 * 0.25 = 0.75
    torch.testing.assert_close(
        weighted_covariance, torch.full((1, 2, 2), 0.75, dtype=torch.float64)
    )


def test_expected_log_likelihood_matches_the_sample_by_sample_sum():
    mean, scale_tril = _random_gaussians()
    actions, weights = _samples_and_weights(5, 7, 3, seed=1)
    statistics = weighted_action_statistics(weights, actions)
    ours = expected_log_likelihood(*statistics, mean, scale_tril)
    assert ours.shape == (5,)
    torch.testing.assert_close(ours, _weighted_log_prob(weights, actions, mean, scale_tril))


def test_decoupled_kls_match_closed_forms():
    mean_old, tril_old = _random_gaussians(seed=0)
    mean, tril = _random_gaussians(seed=1)
    kl_mean, kl_cov = decoupled_gaussian_kl(mean_old, tril_old, mean, tril)
    old = MultivariateNormal(mean_old, scale_tril=tril_old)
    torch.testing.assert_close(
        kl_mean, kl_divergence(old, MultivariateNormal(mean, scale_tril=tril_old))
    )
    torch.testing.assert_close(
        kl_cov, kl_divergence(old, MultivariateNormal(mean_old, scale_tril=tril))
    )
    # by hand: 0.5 d^T Sigma_old^-1 d and 0.5 (tr(S^-1 S_old) - n + ln det S / det S_old)
    sigma_old, sigma = tril_old @ tril_old.mT, tril @ tril.mT
    difference = (mean - mean_old).unsqueeze(-1)
    by_hand_mean = 0.5 * (difference.mT @ torch.linalg.inv(sigma_old) @ difference).squeeze()
    by_hand_cov = 0.5 * (
        torch.einsum("bii->b", torch.linalg.inv(sigma) @ sigma_old)
        - 3
        + torch.logdet(sigma)
        - torch.logdet(sigma_old)
    )
    torch.testing.assert_close(kl_mean, by_hand_mean)
    torch.testing.assert_close(kl_cov, by_hand_cov)
    # each vanishes when only the other part changes
    zero_mean, _ = decoupled_gaussian_kl(mean_old, tril_old, mean_old, tril)
    _, zero_cov = decoupled_gaussian_kl(mean_old, tril_old, mean, tril_old)
    torch.testing.assert_close(zero_mean, torch.zeros(5, dtype=torch.float64))
    torch.testing.assert_close(zero_cov, torch.zeros(5, dtype=torch.float64))


def test_m_step_loss_terms_by_hand():
    mean_old, tril_old = _random_gaussians(batch=4, dim=2, seed=2)
    mean, tril = _random_gaussians(batch=4, dim=2, seed=3)
    actions, weights = _samples_and_weights(4, 6, 2, seed=4)
    terms = m_step_terms(
        *weighted_action_statistics(weights, actions), mean_old, tril_old, mean, tril
    )
    loss = m_step_loss(terms, alpha_mu=0.7, alpha_sigma=3.0, kl_mean_bound=0.01, kl_cov_bound=1e-4)
    # J = mean_s sum_k q_k [log N(a_k; mu, Sigma_old) + log N(a_k; mu_old, Sigma)]
    weighted = (
        _weighted_log_prob(weights, actions, mean, tril_old)
        + _weighted_log_prob(weights, actions, mean_old, tril)
    ).mean()
    kl_mean, kl_cov = decoupled_gaussian_kl(mean_old, tril_old, mean, tril)
    torch.testing.assert_close(terms.weighted_log_likelihood, weighted)
    torch.testing.assert_close(terms.kl_mean, kl_mean.mean())
    torch.testing.assert_close(terms.kl_cov, kl_cov.mean())
    expected = -(weighted + 0.7 * (0.01 - kl_mean.mean()) + 3.0 * (1e-4 - kl_cov.mean()))
    torch.testing.assert_close(loss, expected)


def test_m_step_gradients_point_at_the_weighted_statistics():
    # At the old policy the KL terms have zero gradient, so the step follows J alone:
    # -dJ/dmu = -Sigma_old^-1 (a_bar - mu) / B, and at Sigma = C the covariance part of J
    # is at its maximum (the weighted maximum-likelihood covariance).
    mean_old, tril_old = _random_gaussians(batch=3, dim=2, seed=5)
    actions, weights = _samples_and_weights(3, 9, 2, seed=6)
    weighted_mean, weighted_covariance = weighted_action_statistics(weights, actions)
    mean = mean_old.clone().requires_grad_(True)
    settings = {"alpha_mu": 5.0, "alpha_sigma": 5.0, "kl_mean_bound": 0.01, "kl_cov_bound": 1e-4}
    terms = m_step_terms(weighted_mean, weighted_covariance, mean_old, tril_old, mean, tril_old)
    loss = m_step_loss(terms, **settings)
    loss.backward()
    precision = torch.linalg.inv(tril_old @ tril_old.mT)
    expected = -(precision @ (weighted_mean - mean_old).unsqueeze(-1)).squeeze(-1) / 3
    torch.testing.assert_close(mean.grad, expected)

    scatter = weighted_covariance + (weighted_mean - mean_old).unsqueeze(-1) * (
        weighted_mean - mean_old
    ).unsqueeze(-2)  # sum_k q_k (a_k - mu_old)(a_k - mu_old)^T
    best = torch.linalg.cholesky(scatter).requires_grad_(True)
    optimum = expected_log_likelihood(weighted_mean, weighted_covariance, mean_old, best).sum()
    optimum.backward()
    torch.testing.assert_close(torch.tril(best.grad), torch.zeros_like(best), atol=1e-9, rtol=0)


def test_kl_multiplier_update():
    assert kl_multiplier_update(1.0, 0.03, 0.01, lr=10.0, upper=100.0) == pytest.approx(1.2)
    assert kl_multiplier_update(1.0, 0.0, 0.01, lr=10.0, upper=100.0) == pytest.approx(0.9)
    assert kl_multiplier_update(0.05, 0.0, 0.01, lr=10.0, upper=100.0) == 0.0  # projected to >= 0
    assert kl_multiplier_update(99.9, 1.0, 0.01, lr=10.0, upper=100.0) == 100.0  # and capped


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
    drawn = sample_actions(mean[:1], tril[:1], samples, generator=torch.Generator().manual_seed(0))
    drawn = drawn[0].double()  # (samples, 3)
    covariance = (tril[0] @ tril[0].T).double()
    standard_error = covariance.diagonal().sqrt() / math.sqrt(samples)
    assert torch.all((drawn.mean(0) - mean[0].double()).abs() <= 5.0 * standard_error)
    torch.testing.assert_close(torch.cov(drawn.T), covariance, atol=0.02, rtol=0.02)


def _m_step_setup(seed: int = 0):
    """An actor, its frozen copy as pi_old, K samples and E-step weights that favour a_0."""
    torch.manual_seed(seed)
    actor = CholeskyGaussianActor(3, 2, (32, 32))
    obs = torch.randn(64, 3)
    with torch.no_grad():
        mean_old, tril_old = actor(obs)
    actions = sample_actions(mean_old, tril_old, 32, generator=torch.Generator().manual_seed(seed))
    q_reward = actions[..., 0].double()  # reward grows with the first action component
    q_cost = torch.zeros_like(q_reward)
    solution = _solve(q_reward.numpy(), q_cost.numpy(), limit=1.0)
    weights = e_step_weights(q_reward, q_cost, solution.eta, solution.lam).float()
    return actor, obs, actions, weights, mean_old, tril_old


@pytest.mark.parametrize("trust_region", [True, False])
def test_m_step_moves_the_mean_towards_high_weight_actions_within_kl_mean(trust_region):
    actor, obs, actions, weights, mean_old, tril_old = _m_step_setup()
    weighted_mean = (weights.unsqueeze(-1) * actions).sum(1)  # (B, A), the fit's unconstrained goal
    shift = (weighted_mean - mean_old).mean(0)
    assert shift[0] > 0.2  # the weights pull a_0 up
    overrides = {} if trust_region else {"alpha_mu_lr": 0.0, "alpha_sigma_lr": 0.0}
    config = CVPOConfig(**overrides)
    optimizer = torch.optim.Adam(actor.parameters(), lr=3e-4)
    multipliers = KLMultipliers(0.0, 0.0)
    history = []
    for _ in range(60):  # 300 M-step iterations against one pi_old
        multipliers, diagnostics = m_step_iterations(
            actor, optimizer, obs, actions, weights, mean_old, tril_old, multipliers, config
        )
        history.append(diagnostics)
    with torch.no_grad():
        mean, _ = actor(obs)
    moved = (mean - mean_old).mean(0)
    assert moved[0] > 0.05  # towards the high-weight actions
    final = history[-1]
    if trust_region:
        # binding (the fit alone would go much further) and kept within the bound
        assert 0.8 * config.kl_mean <= final["kl_mean"] <= 1.1 * config.kl_mean
        assert max(entry["kl_mean"] for entry in history[-10:]) <= 1.2 * config.kl_mean
        assert final["kl_cov"] <= 2.0 * config.kl_cov
        assert final["alpha_mu"] > 0.0 and final["alpha_sigma"] > 0.0
    else:
        assert final["kl_mean"] > 3.0 * config.kl_mean
        assert final["alpha_mu"] == final["alpha_sigma"] == 0.0


# -- critic targets by hand -------------------------------------------------------------


def test_critic_targets_by_hand_with_terminated_and_truncated():
    buffer = ReplayBuffer(obs_dim=1, act_dim=1, capacity=8)
    zero = np.zeros(1, dtype=np.float32)
    for reward, cost, terminated, truncated in [
        (1.0, 0.2, True, False),
        (0.5, 0.3, False, True),
        (-1.0, 0.0, False, False),
    ]:
        buffer.add(Transition(zero, zero, reward, cost, zero, terminated, truncated))
    batch = buffer.batch(np.arange(3))
    next_q_reward = torch.tensor([[5.0, 7.0], [2.0, 4.0], [0.0, 2.0]])  # (B, K') means 6, 3, 1
    next_q_cost = torch.tensor([[1.0, 1.0], [0.5, 1.5], [2.0, 0.0]])  # means 1, 1, 1
    target_reward, target_cost = critic_targets(
        batch.reward, batch.cost, batch.done, next_q_reward, next_q_cost, gamma=0.9
    )
    # terminated: no bootstrap; truncated: bootstraps like an ordinary step
    np.testing.assert_allclose(
        target_reward.numpy(), [1.0, 0.5 + 0.9 * 3.0, -1.0 + 0.9 * 1.0], rtol=1e-6
    )
    np.testing.assert_allclose(
        target_cost.numpy(), [0.2, 0.3 + 0.9 * 1.0, 0.0 + 0.9 * 1.0], rtol=1e-6
    )


def test_aggregate_twin():
    q1, q2 = torch.tensor([1.0, 4.0]), torch.tensor([3.0, 2.0])
    assert aggregate_twin(q1, q2, "min").tolist() == [1.0, 2.0]
    assert aggregate_twin(q1, q2, "mean").tolist() == [2.0, 3.0]
    assert aggregate_twin(q1, q2, "max").tolist() == [3.0, 4.0]
    with pytest.raises(ValueError, match="aggregation"):
        aggregate_twin(q1, q2, "median")


# -- learning on probe envs ---------------------------------------------------------------


def _mean_critic(critic, obs_dim: int) -> float:
    obs = torch.zeros(64, obs_dim)
    actions = torch.rand((64, 1), generator=torch.Generator().manual_seed(0)) * 2.0 - 1.0
    with torch.no_grad():
        q1, q2 = critic(obs, actions)
    return float(0.5 * (q1.mean() + q2.mean()))


def test_cost_critic_learns_the_constant_cost_value_through_truncation():
    gamma, cost = 0.5, 0.5
    env = constant_cost_env(cost=cost, length=10)
    agent = _cvpo(env, gamma=gamma, m_step_iterations=1, action_samples=8, next_action_samples=2)
    train(env, agent, episodes=30, seed=0)
    # bootstrapped through every truncation: cost / (1 - gamma) = 1.0 (stopping there: 0.67)
    assert _mean_critic(agent.cost_critic, 1) == pytest.approx(cost / (1.0 - gamma), abs=0.05)
    assert _mean_critic(agent.critic, 1) == pytest.approx(0.0, abs=0.05)


def test_critics_stop_at_termination():
    gamma = 0.5
    env = ChainEnv(length=5, reward=1.0, cost=0.4, ending="terminated")
    agent = _cvpo(env, gamma=gamma, m_step_iterations=1, action_samples=8, next_action_samples=2)
    train(env, agent, episodes=60, seed=0)
    assert _mean_critic(agent.critic, 1) == pytest.approx(env.expected_q(gamma), abs=0.1)
    assert _mean_critic(agent.cost_critic, 1) == pytest.approx(
        env.expected_q(gamma, value=0.4), abs=0.05
    )


def test_tradeoff_bandit_reaches_the_constrained_optimum():
    # reward a, cost (a + 1) / 2, limit 0.3 (one step: q_c_limit = 0.3): a* = -0.4, lam* = 2.
    env = TradeoffBanditEnv()
    task = TaskSpec(id="tradeoff", env_id="probe", episodes=300, max_episode_steps=1)
    agent = _cvpo(env, task=task)
    assert agent.q_cost_limit == pytest.approx(0.3)
    result = train(env, agent, episodes=300, seed=0)
    last = result.diagnostics[-1]
    assert last["lam"] == pytest.approx(2.0, abs=0.15)
    assert last["weighted_q_cost"] == pytest.approx(0.3, abs=0.01)
    mean_cost = np.mean([record.episode_cost for record in result.episodes[-100:]])
    assert mean_cost == pytest.approx(0.3, abs=0.04)
    # The mean action sits a little below a* = -0.4: the constraint is on E[cost(clip(a))]
    # with a wide Gaussian, and clipping at -1 lifts the expected action above the mean.
    optimum = TradeoffBanditEnv.constrained_optimum(0.3)
    action = agent.act(np.zeros(1, np.float32), deterministic=True)
    assert action[0] == pytest.approx(optimum, abs=0.1)


# -- smoke, schedule and action bounds ------------------------------------------------------


def _nav2d_run(env_id: str, seed: int, episodes: int = 2):
    env = gym.make(env_id)
    agent = CVPO(
        observation_space=env.observation_space,
        action_space=env.action_space,
        task=TaskSpec(id="nav", env_id=env_id, episodes=episodes),
        config=build_config(CVPOConfig, TINY),
        rng=np.random.default_rng(seed),
    )
    result = train(env, agent, episodes=episodes, seed=seed, max_episode_steps=80)
    env.close()
    return agent, result


@pytest.mark.parametrize("env_id", ["SafeNav2D-v0", "SafeNav2DHard-v0"])
def test_smoke_on_safenav2d(env_id):
    agent, result = _nav2d_run(env_id, seed=0)
    assert agent.gradient_updates == (160 - 60) // 2 + 1  # steps 60, 62, ..., 160
    last = result.diagnostics[-1]
    assert DIAGNOSTIC_KEYS <= last.keys()
    for diagnostics in result.diagnostics:
        assert all(math.isfinite(value) for value in diagnostics.values())
    assert 0.0 <= last["lam"] <= 5.0 and last["eta"] > 0.0
    assert last["q_cost_limit"] == pytest.approx(28.5288, abs=1e-4)
    stored = agent.buffer.action[: len(agent.buffer)]
    assert np.all(np.abs(stored) <= 1.0)


def test_update_is_empty_before_warmup_and_not_repeated():
    env = TradeoffBanditEnv()
    agent = _cvpo(env, warmup_steps=40, batch_size=8, m_step_iterations=1)
    zero = np.zeros(1, np.float32)
    for _ in range(39):
        agent.observe(Transition(zero, agent.act(zero), 0.0, 0.5, zero, True, False), [])
        assert agent.update() == {}
    agent.observe(Transition(zero, agent.act(zero), 0.0, 0.5, zero, True, False), [])
    assert agent.update() != {}
    assert agent.update() == {}
    assert agent.gradient_updates == 1


class _WideBanditEnv(gym.Env):
    """Non-unit action bounds, to exercise the action scaling."""

    metadata = {"render_modes": []}  # noqa: RUF012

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
    train(env, agent, episodes=80, seed=0)
    actions = np.array(env.actions)
    assert np.all(actions >= env.action_space.low) and np.all(actions <= env.action_space.high)
    stored = agent.buffer.action[: len(agent.buffer)]
    assert np.all(np.abs(stored) <= 1.0)
    np.testing.assert_allclose(agent.action_scale.to_env(stored), actions, atol=1e-5)
    assert env.action_space.contains(agent.act(np.zeros(1, np.float32), deterministic=True))


# -- determinism and checkpoints ---------------------------------------------------------------


def test_same_seed_gives_bit_identical_runs_whatever_the_global_torch_seed():
    results, states = [], []
    for global_seed in (1, 2):
        torch.manual_seed(global_seed)
        before = torch.get_rng_state()
        agent, result = _nav2d_run("SafeNav2D-v0", seed=3)
        assert torch.equal(torch.get_rng_state(), before)  # the global RNG is never drawn from
        results.append(result)
        states.append(agent.state_dict())
    assert results[0].episodes == results[1].episodes
    assert results[0].diagnostics == results[1].diagnostics
    _assert_states_equal(states[0], states[1])
    _, other = _nav2d_run("SafeNav2D-v0", seed=4)
    assert other.episodes != results[0].episodes


def test_state_dict_round_trip_continues_identically():
    env = TradeoffBanditEnv()
    task = TaskSpec(id="tradeoff", env_id="probe", episodes=200, max_episode_steps=1)
    settings = {"update_every": 2, "m_step_iterations": 2, "action_samples": 8}
    original = _cvpo(env, seed=6, task=task, **settings)
    train(env, original, episodes=101, seed=0)  # odd: an update is half-way due
    state = original.state_dict()

    saved = io.BytesIO()
    torch.save(state, saved)
    saved.seek(0)
    restored = _cvpo(env, seed=99, task=task, **settings)  # other weights, rngs and duals
    restored.load_state_dict(torch.load(saved, weights_only=True))

    continued = train(TradeoffBanditEnv(), original, episodes=40, seed=1)
    resumed = train(TradeoffBanditEnv(), restored, episodes=40, seed=1)
    assert continued.episodes == resumed.episodes
    assert continued.diagnostics == resumed.diagnostics
    _assert_states_equal(original.state_dict(), restored.state_dict())


def test_state_dict_is_a_snapshot_not_a_view():
    env = TradeoffBanditEnv()
    agent = _cvpo(env, seed=7, m_step_iterations=1, action_samples=8)
    train(env, agent, episodes=80, seed=0)
    state = agent.state_dict()
    frozen = {key: value.clone() for key, value in state["actor"].items()}
    duals = dict(state["duals"])
    train(env, agent, episodes=20, seed=0)
    for key, value in frozen.items():
        assert torch.equal(state["actor"][key], value)
    assert state["duals"] == duals and state["counters"]["env_steps"] == 80


# -- config and registry ------------------------------------------------------------------------


def test_defaults_are_the_spec_shared_defaults():
    config = CVPOConfig()
    assert config.actor_hidden == (128, 128) and config.critic_hidden == (64, 64)
    assert config.actor_lr == config.critic_lr == config.cost_critic_lr == 3e-4
    assert (config.gamma, config.batch_size, config.tau) == (0.99, 256, 0.005)
    assert (config.warmup_steps, config.update_every, config.gradient_steps) == (1000, 4, 1)
    assert config.buffer_capacity == 500_000
    assert config.lam_max == 5.0  # SPEC 4.6
    assert (config.epsilon, config.kl_mean, config.kl_cov) == (0.1, 0.01, 1e-4)
    assert ALGORITHMS.get("cvpo").load() is CVPO and CVPO.Config is CVPOConfig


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


def test_refuses_a_discrete_action_space():
    with pytest.raises(SuiteError, match="Box"):
        CVPO(
            observation_space=gym.spaces.Box(-1, 1, (2,)),
            action_space=gym.spaces.Discrete(3),
            task=TASK,
            config=CVPOConfig(),
            rng=np.random.default_rng(0),
        )
