"""CVPO's E-step (SPEC 4.6): the paper's constrained E-step for the non-parametric
variational distribution q, solved in its convex dual form.

A mini-batch holds B states s; S actions a_j ~ pi_old(.|s) are drawn per state
(``action_samples``). With Q_r(s, a_j) = min_i Q_r_targ^i(s, clip(a_j)) and
Q_c(s, a_j) = agg_i Q_c_targ^i(s, clip(a_j)), both (B, S), and expectations
under pi_old estimated over its S samples,

    (4.6d) primal       max_q E_s E_q[Q_r]  s.t.  E_s E_q[Q_c] <= q_c_limit,
                                                  E_s KL(q(.|s) || pi_old(.|s)) <= epsilon
    (4.6e) dual         g(eta, lam) = eta epsilon + lam q_c_limit
                                      + eta mean_s log mean_j exp((Q_r - lam Q_c) / eta)
                        minimised over eta > 0, 0 <= lam <= lam_max (= 5.0, SPEC 4.6)
                        by scipy.optimize.minimize (SLSQP by default) with the
                        analytic gradient
                            dg/d eta = epsilon - mean_s KL(q_s || uniform_S)
                            dg/d lam = q_c_limit - mean_s sum_j q_sj Q_c(s, a_j)
                        so at an interior optimum the sample KL equals epsilon and
                        the q-weighted cost equals the limit; warm-started at the
                        previous (eta, lam)
    (4.6f) weights      q_sj = exp((Q_r - lam Q_c) / eta) / sum_l exp((Q_r - lam Q_c)_l / eta),
                        normalised over the S samples of each state (a softmax)

The dual is solved member by member, by scipy (:func:`solve_e_step_dual`), not
by a vectorised solver: g is flat at its minimum, so SLSQP leaves eta determined
only to about sqrt(tol), and another solver (or the same one on other iterates)
would stop elsewhere.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
import torch
from scipy.optimize import minimize

from algos.cvpo.config import DUAL_METHODS


def e_step_dual(
    eta_lam: Sequence[float],
    q_reward: np.ndarray,
    q_cost: np.ndarray,
    epsilon: float,
    q_cost_limit: float,
) -> tuple[float, np.ndarray]:
    """(4.6e) g(eta, lam) and its gradient (d/d eta, d/d lam); ``q_reward``, ``q_cost`` (B, S).

    g = eta epsilon + lam q_cost_limit + eta mean_s log mean_j exp((Q_r - lam Q_c) / eta),
    written with a log-sum-exp so that a small eta does not overflow. Convex in
    (eta, lam) on eta > 0 (a perspective of log-sum-exp plus linear terms).
    """
    eta, lam = float(eta_lam[0]), float(eta_lam[1])
    samples = q_reward.shape[1]
    scaled = (q_reward - lam * q_cost) / eta  # (B, S)
    shift = scaled.max(axis=1, keepdims=True)  # (B, 1), for a stable log-sum-exp
    exponentials = np.exp(scaled - shift)  # (B, S), in (0, 1]
    totals = exponentials.sum(axis=1)  # (B,), >= 1
    log_mean_exp = shift[:, 0] + np.log(totals) - math.log(samples)  # (B,)
    weights = exponentials / totals[:, None]  # (B, S), rows sum to 1
    value = eta * epsilon + lam * q_cost_limit + eta * float(log_mean_exp.mean())
    # KL(q_s || uniform) = E_q[scaled] - log mean exp(scaled), per state
    kl = (weights * scaled).sum(axis=1) - log_mean_exp  # (B,)
    gradient_eta = epsilon - float(kl.mean())
    gradient_lam = q_cost_limit - float((weights * q_cost).sum(axis=1).mean())
    return value, np.array([gradient_eta, gradient_lam])


class DualSolution(NamedTuple):
    eta: float
    lam: float
    value: float  # g(eta, lam)
    iterations: int
    success: bool  # the solver's own verdict (a capped iteration count is not success)


def solve_e_step_dual(
    q_reward: np.ndarray,
    q_cost: np.ndarray,
    *,
    epsilon: float,
    q_cost_limit: float,
    lam_max: float,
    initial_eta: float,
    initial_lam: float,
    eta_bounds: tuple[float, float] = (1e-6, 1e5),
    method: str = "SLSQP",
    max_iterations: int = 50,
    tolerance: float = 1e-8,
) -> DualSolution:
    """(4.6e) minimise g over eta in ``eta_bounds``, lam in [0, ``lam_max``], from a warm start.

    One member's dual: ``q_reward`` and ``q_cost`` are (B, S) float arrays
    (converted to float64). A solver that returns a non-finite point falls back
    to the start.
    """
    if method not in DUAL_METHODS:
        raise ValueError(f"unknown dual method {method!r}; choose one of {DUAL_METHODS}")
    q_reward = np.asarray(q_reward, dtype=np.float64)
    q_cost = np.asarray(q_cost, dtype=np.float64)
    if q_reward.shape != q_cost.shape or q_reward.ndim != 2:
        raise ValueError(f"need (B, S) Q values of one shape, got {q_reward.shape}, {q_cost.shape}")
    bounds = [eta_bounds, (0.0, float(lam_max))]
    start = np.array(
        [np.clip(initial_eta, *eta_bounds), np.clip(initial_lam, 0.0, lam_max)], dtype=np.float64
    )
    result = minimize(
        e_step_dual,
        start,
        args=(q_reward, q_cost, epsilon, q_cost_limit),
        jac=True,
        method=method,
        bounds=bounds,
        tol=tolerance,
        options={"maxiter": int(max_iterations)},
    )
    solution = np.asarray(result.x, dtype=np.float64)
    if not np.all(np.isfinite(solution)):
        solution = start
    # The solvers can step a hair outside their bounds; the dual needs eta > 0.
    eta = float(np.clip(solution[0], *eta_bounds))
    lam = float(np.clip(solution[1], 0.0, lam_max))
    value, _ = e_step_dual((eta, lam), q_reward, q_cost, epsilon, q_cost_limit)
    return DualSolution(eta, lam, value, int(getattr(result, "nit", 0)), bool(result.success))


def e_step_weights(
    q_reward: torch.Tensor,
    q_cost: torch.Tensor,
    eta: float | torch.Tensor,
    lam: float | torch.Tensor,
) -> torch.Tensor:
    """(4.6f) q_sj proportional to exp((Q_r - lam Q_c) / eta), normalised over j:
    (..., B, S) -> (..., B, S); ``eta``, ``lam`` floats or broadcastable ((K, 1, 1))."""
    return torch.softmax((q_reward - lam * q_cost) / eta, dim=-1)


def weights_kl_to_uniform(weights: torch.Tensor) -> torch.Tensor:
    """KL(q_s || uniform over the S samples) = sum_j q_sj log(S q_sj), per state: (..., S) -> (...).

    The sample estimate of KL(q || pi_old) that the E-step bounds by epsilon.
    """
    samples = weights.shape[-1]
    return (torch.xlogy(weights, weights).sum(dim=-1) + math.log(samples)).clamp_min(0.0)


def weights_entropy(weights: torch.Tensor) -> torch.Tensor:
    """-sum_j q_sj log q_sj per state (log S for uniform weights): (..., S) -> (...)."""
    return -torch.xlogy(weights, weights).sum(dim=-1)
