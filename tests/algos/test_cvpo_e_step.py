"""CVPO's E-step (SPEC 4.6): the cost limit q_c_limit from a task's budget, and the dual on
constructed Q values, checked against independent solves of the primal and the dual."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.optimize import brentq, check_grad, minimize

from algos.cvpo import CVPOConfig
from algos.cvpo.config import cost_value_limit, q_cost_limit_for
from algos.cvpo.e_step import (
    e_step_dual,
    e_step_weights,
    solve_e_step_dual,
    weights_entropy,
    weights_kl_to_uniform,
)
from suite.types import TaskSpec

EPSILON = 0.1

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


