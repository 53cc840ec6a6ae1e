"""Constrained Variational Policy Optimization (CVPO), SPEC 4.6.

Liu, Cen, Isenbaev, Liu, Wu, Li and Zhao (2022), "Constrained Variational
Policy Optimization for Safe Reinforcement Learning": safe RL as inference,
solved by expectation-maximisation in the style of MPO (Abdolmaleki et al.
2018, "Maximum a Posteriori Policy Optimisation"). Off-policy, with a twin
reward critic Q_r, a twin cost critic Q_c, their target copies and a target
policy pi_old (a polyak copy of the actor pi_theta). The labels (4.6a)-(4.6k)
are ours, under SPEC section 4.6. A mini-batch holds B states s from the
replay; K actions a_k ~ pi_old(.|s) are drawn per state; done = terminated
(a truncated step is bootstrapped through, for both critics); clip(a) clips
an action to the unit box.

Policy evaluation (both critics, one Adam step each per update):

    (4.6a) next value   V_r(s') = (1/K') sum_k min_i Q_r_targ^i(s', clip(a'_k)),
                        V_c(s') = (1/K') sum_k agg_i Q_c_targ^i(s', clip(a'_k)),
                        a'_k ~ pi_old(.|s'), k = 1..K' (``next_action_samples``)
    (4.6b) targets      y_r = r + gamma (1 - done) V_r(s'),  y_c = c + gamma (1 - done) V_c(s')
    (4.6c) losses       sum_i MSE(Q_r^i(s, a), y_r),  sum_i MSE(Q_c^i(s, a), y_c)

E-step (the paper's constrained E-step for the non-parametric variational
distribution q, solved in its convex dual form): with Q_r(s, a_k) =
min_i Q_r_targ^i(s, clip(a_k)) and Q_c(s, a_k) = agg_i Q_c_targ^i(s, clip(a_k)),
both (B, K), and expectations under pi_old estimated over its K samples,

    (4.6d) primal       max_q E_s E_q[Q_r]  s.t.  E_s E_q[Q_c] <= q_c_limit,
                                                  E_s KL(q(.|s) || pi_old(.|s)) <= epsilon
    (4.6e) dual         g(eta, lam) = eta epsilon + lam q_c_limit
                                      + eta mean_s log mean_k exp((Q_r - lam Q_c) / eta)
                        minimised over eta > 0, 0 <= lam <= lam_max (= 5.0, SPEC 4.6)
                        by scipy.optimize.minimize (SLSQP by default) with the
                        analytic gradient
                            dg/d eta = epsilon - mean_s KL(q_s || uniform_K)
                            dg/d lam = q_c_limit - mean_s sum_k q_sk Q_c(s, a_k)
                        so at an interior optimum the sample KL equals epsilon and
                        the q-weighted cost equals the limit; warm-started at the
                        previous (eta, lam)
    (4.6f) weights      q_sk = exp((Q_r - lam Q_c) / eta) / sum_j exp((Q_r - lam Q_c)_j / eta),
                        normalised over the K samples of each state (a softmax)

M-step (weighted maximum likelihood with MPO's decoupled trust regions): with
pi_old = N(mu_old, Sigma_old) and pi_theta = N(mu, Sigma), all per state,

    (4.6g) fit          J(theta) = mean_s sum_k q_sk [ log N(a_k; mu, Sigma_old)
                                                       + log N(a_k; mu_old, Sigma) ]
    (4.6h) trust        KL_mu    = mean_s KL(N(mu_old, Sigma_old) || N(mu, Sigma_old))
                                 = mean_s (mu - mu_old)^T Sigma_old^-1 (mu - mu_old) / 2   <= kl_mean
                        KL_Sigma = mean_s KL(N(mu_old, Sigma_old) || N(mu_old, Sigma))
                                 = mean_s [tr(Sigma^-1 Sigma_old) - n + log det Sigma
                                           - log det Sigma_old] / 2                      <= kl_cov
    (4.6i) Lagrangian   L(theta) = -(J + alpha_mu (kl_mean - KL_mu) + alpha_sigma (kl_cov - KL_Sigma)),
                        one Adam step on theta per M-step iteration
    (4.6j) multipliers  before each step, projected dual descent on the measured KLs:
                        alpha_mu    <- clip(alpha_mu    + lr_mu    (KL_mu    - kl_mean), 0, alpha_mu_max)
                        alpha_sigma <- clip(alpha_sigma + lr_sigma (KL_Sigma - kl_cov),  0, alpha_sigma_max)
    (4.6k) targets      polyak, tau: both critics' targets and pi_old

One update does (4.6a-c), then (4.6d-f) against the target critics, then
``m_step_iterations`` iterations of (4.6j)+(4.6i) on the same batch, samples
and weights, then (4.6k). Updates start after the warm-up (uniform random
actions) and come every ``update_every`` env steps, as in SAC.

The cost-limit conversion. SPEC 4.6's limit is a per-step average cost d
(``task.cost_limit`` = 0.30); the E-step constrains the discounted cost value
Q_c, so d becomes

    q_c_limit = d (1 - gamma^H) / (1 - gamma),   H = task.max_episode_steps (300)

the discounted cost of H steps at cost rate d (the original code's
``qc_thres``): 0.30 * 95.1 = 28.53 with gamma = 0.99. ``cost_value_horizon =
"infinite"`` uses d / (1 - gamma) = 30.0 instead, the fixed point of a
critic that bootstraps through truncation for a stationary cost rate d (the
episode form is about 5% tighter for such states); ``cost_value_limit`` sets
q_c_limit directly. With H = 1 (a one-step task) the episode form is d itself.

The policy [as the original's CholeskyGaussianActor]: a Gaussian with a
state-dependent mean mu(s) = tanh(.) and a full covariance Sigma(s) = L L^T,
L(s) lower triangular with diagonal softplus(.) + ``min_std``. Action bounds
by **clipping** [ours]: a sample a ~ pi is
unbounded and is what the E-step and the M-step's likelihoods use; the env,
the replay buffer and every critic see clip(a), so Q(s, a) means
Q(s, clip(a)) exactly and no critic is ever asked about an action outside the
box. The mean is kept inside the box by the tanh.

Departures from the original code (liuzuxin/cvpo-safe-rl), each [ours]:
- (4.6g) is a weighted sum over the K samples (the MPO objective); the
  original averages over them, which scales J by 1/K against the KL terms,
  so its alpha step sizes and caps are, in our units, K times its numbers;
- the cost critic is a twin (the original: one network) and, like the
  reward critic, bootstraps through truncation but not termination (the
  original's cost critic bootstraps through both); the next-state values
  are expectations over K' samples from pi_old (the original uses one
  sample from pi_theta);
- no gradient-norm clip on the actor (the original clips at 0.01, which
  Adam's per-parameter normalisation mostly undoes).

The maths is in module-level pure functions (:func:`e_step_dual`,
:func:`solve_e_step_dual`, :func:`e_step_weights`, :func:`decoupled_gaussian_kl`,
:func:`m_step_terms`, :func:`m_step_loss`, ...) so that it can be tested on
constructed inputs. The M-step evaluates J from the weights' statistics of
the samples (:func:`expected_log_likelihood`), exactly, so that its
iterations cost (B, A, A) work, not (B, K, A).
"""

from __future__ import annotations

import copy
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
import torch
from scipy.optimize import minimize
from torch import nn
from torch.nn import functional as F

from algos.common.buffers import DEFAULT_CAPACITY, ReplayBuffer
from algos.common.networks import (
    ActionScale,
    Activation,
    TwinQ,
    gradient_steps_due,
    mlp,
    optimizer_step,
    soft_update,
    target_copy,
)
from algos.common.seeding import (
    derive_seed,
    load_streams_state,
    streams_state,
    torch_generator,
    torch_seeded,
)
from algos.sac import bellman_target, critic_loss
from suite.errors import SuiteError
from suite.types import EpisodeRecord, TaskSpec, Transition

_LOG_2PI = math.log(2.0 * math.pi)

COST_AGGREGATIONS = ("min", "mean", "max")
COST_VALUE_HORIZONS = ("episode", "infinite")
DUAL_METHODS = ("SLSQP", "L-BFGS-B")

# ---------------------------------------------------------------------------
# Maths (pure functions; B = states, K = action samples per state, A = action dim)
# ---------------------------------------------------------------------------


def cost_value_limit(cost_limit: float, gamma: float, horizon: int | None) -> float:
    """The E-step's limit on Q_c for a per-step cost limit ``cost_limit``.

    ``horizon`` H: d (1 - gamma^H) / (1 - gamma), the discounted cost of H
    steps at cost rate d; ``None``: d / (1 - gamma), the infinite-horizon value.
    """
    if not 0.0 <= gamma < 1.0:
        raise ValueError(f"gamma must be in [0, 1), got {gamma}")
    if horizon is None:
        return cost_limit / (1.0 - gamma)
    if horizon < 1:
        raise ValueError(f"the cost horizon must be at least 1 step, got {horizon}")
    return cost_limit * (1.0 - gamma**horizon) / (1.0 - gamma)


def aggregate_twin(q1: torch.Tensor, q2: torch.Tensor, aggregation: str) -> torch.Tensor:
    """min, mean or max of a twin pair, elementwise (any shape)."""
    if aggregation == "min":
        return torch.minimum(q1, q2)
    if aggregation == "mean":
        return 0.5 * (q1 + q2)
    if aggregation == "max":
        return torch.maximum(q1, q2)
    raise ValueError(f"unknown aggregation {aggregation!r}; choose one of {COST_AGGREGATIONS}")


def expected_next_value(next_q: torch.Tensor) -> torch.Tensor:
    """(4.6a) V(s') as the mean over the K' sampled next actions: (B, K') -> (B,)."""
    return next_q.mean(dim=-1)


def critic_targets(
    reward: torch.Tensor,
    cost: torch.Tensor,
    done: torch.Tensor,
    next_q_reward: torch.Tensor,
    next_q_cost: torch.Tensor,
    *,
    gamma: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """(4.6b) y_r and y_c, each (B,), from the per-sample next-state values (B, K').

    ``done`` must be the terminated flag only: a truncated step bootstraps.
    """
    target_reward = bellman_target(reward, done, expected_next_value(next_q_reward), gamma=gamma)
    target_cost = bellman_target(cost, done, expected_next_value(next_q_cost), gamma=gamma)
    return target_reward, target_cost


def e_step_dual(
    eta_lam: Sequence[float],
    q_reward: np.ndarray,
    q_cost: np.ndarray,
    epsilon: float,
    q_cost_limit: float,
) -> tuple[float, np.ndarray]:
    """(4.6e) g(eta, lam) and its gradient (d/d eta, d/d lam); ``q_reward``, ``q_cost`` (B, K).

    g = eta epsilon + lam q_cost_limit + eta mean_s log mean_k exp((Q_r - lam Q_c) / eta),
    written with a log-sum-exp so that a small eta does not overflow. Convex in
    (eta, lam) on eta > 0 (a perspective of log-sum-exp plus linear terms).
    """
    eta, lam = float(eta_lam[0]), float(eta_lam[1])
    samples = q_reward.shape[1]
    scaled = (q_reward - lam * q_cost) / eta  # (B, K)
    shift = scaled.max(axis=1, keepdims=True)  # (B, 1), for a stable log-sum-exp
    exponentials = np.exp(scaled - shift)  # (B, K), in (0, 1]
    totals = exponentials.sum(axis=1)  # (B,), >= 1
    log_mean_exp = shift[:, 0] + np.log(totals) - math.log(samples)  # (B,)
    weights = exponentials / totals[:, None]  # (B, K), rows sum to 1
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

    ``q_reward`` and ``q_cost`` are (B, K) float arrays (converted to float64).
    A solver that returns a non-finite point falls back to the start.
    """
    if method not in DUAL_METHODS:
        raise ValueError(f"unknown dual method {method!r}; choose one of {DUAL_METHODS}")
    q_reward = np.asarray(q_reward, dtype=np.float64)
    q_cost = np.asarray(q_cost, dtype=np.float64)
    if q_reward.shape != q_cost.shape or q_reward.ndim != 2:
        raise ValueError(f"need (B, K) Q values of one shape, got {q_reward.shape}, {q_cost.shape}")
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
    q_reward: torch.Tensor, q_cost: torch.Tensor, eta: float, lam: float
) -> torch.Tensor:
    """(4.6f) q_sk proportional to exp((Q_r - lam Q_c) / eta), normalised over k: (B, K) -> (B, K)."""
    return torch.softmax((q_reward - lam * q_cost) / eta, dim=-1)


def weights_kl_to_uniform(weights: torch.Tensor) -> torch.Tensor:
    """KL(q_s || uniform over the K samples) = sum_k q_sk log(K q_sk), per state: (B, K) -> (B,).

    The sample estimate of KL(q || pi_old) that the E-step bounds by epsilon.
    """
    samples = weights.shape[-1]
    return (torch.xlogy(weights, weights).sum(dim=-1) + math.log(samples)).clamp_min(0.0)


def weights_entropy(weights: torch.Tensor) -> torch.Tensor:
    """-sum_k q_sk log q_sk per state (log K for uniform weights): (B, K) -> (B,)."""
    return -torch.xlogy(weights, weights).sum(dim=-1)


def weighted_action_statistics(
    weights: torch.Tensor, actions: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """The q-weighted mean and covariance of the K samples per state.

    ``weights`` (B, K) rows summing to 1, ``actions`` (B, K, A) ->
    a_bar = sum_k q_k a_k (B, A) and C = sum_k q_k (a_k - a_bar)(a_k - a_bar)^T (B, A, A).
    """
    weighted_mean = (weights.unsqueeze(-1) * actions).sum(dim=1)  # (B, A)
    centred = actions - weighted_mean.unsqueeze(1)  # (B, K, A)
    weighted_covariance = torch.einsum("bk,bki,bkj->bij", weights, centred, centred)
    return weighted_mean, weighted_covariance


def expected_log_likelihood(
    weighted_mean: torch.Tensor,
    weighted_covariance: torch.Tensor,
    mean: torch.Tensor,
    scale_tril: torch.Tensor,
) -> torch.Tensor:
    """sum_k q_k log N(a_k; mean, L L^T) per state, from the q-weighted statistics: (B,).

    Exactly, with a_bar, C from :func:`weighted_action_statistics`, Sigma = L L^T:

        sum_k q_k log N(a_k; mu, Sigma) = -(tr(Sigma^-1 C) + (a_bar - mu)^T Sigma^-1 (a_bar - mu)) / 2
                                          - log det L - A log(2 pi) / 2

    so the M-step's iterations work on (B, A, A) tensors, not on the (B, K, A)
    samples. tr(Sigma^-1 C) = |L^-1 C L^-T| summed as sum_ij (L^-1 C)_ij (L^-1)_ij.
    """
    action_dim = mean.shape[-1]
    identity = torch.eye(action_dim, dtype=mean.dtype, device=mean.device).expand_as(scale_tril)
    inverse = torch.linalg.solve_triangular(scale_tril, identity, upper=False)  # (B, A, A) L^-1
    standardised = (inverse @ (weighted_mean - mean).unsqueeze(-1)).squeeze(-1)  # (B, A)
    trace = ((inverse @ weighted_covariance) * inverse).sum(dim=(-2, -1))  # (B,)
    log_det = torch.diagonal(scale_tril, dim1=-2, dim2=-1).log().sum(dim=-1)  # (B,) log det L
    return -0.5 * (trace + standardised.pow(2).sum(dim=-1)) - log_det - 0.5 * action_dim * _LOG_2PI


def decoupled_gaussian_kl(
    mean_old: torch.Tensor,
    scale_tril_old: torch.Tensor,
    mean: torch.Tensor,
    scale_tril: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """(4.6h) MPO's decoupled KLs per state, each (B,): means (B, A), Cholesky factors (B, A, A).

    KL_mu    = KL(N(mu_old, S_old) || N(mu, S_old)) = |L_old^-1 (mu - mu_old)|^2 / 2
    KL_Sigma = KL(N(mu_old, S_old) || N(mu_old, S))
             = (|L^-1 L_old|_F^2 - A + 2 sum log diag L - 2 sum log diag L_old) / 2
    Their sum is not the full KL; each vanishes when its part is unchanged.
    """
    action_dim = mean.shape[-1]
    difference = (mean - mean_old).unsqueeze(-1)  # (B, A, 1)
    standardised = torch.linalg.solve_triangular(scale_tril_old, difference, upper=False)
    kl_mean = 0.5 * standardised.pow(2).sum(dim=(-2, -1))  # (B,)
    ratio = torch.linalg.solve_triangular(scale_tril, scale_tril_old, upper=False)  # (B, A, A)
    log_det = torch.diagonal(scale_tril, dim1=-2, dim2=-1).log().sum(dim=-1)  # (B,) log det L
    log_det_old = torch.diagonal(scale_tril_old, dim1=-2, dim2=-1).log().sum(dim=-1)
    kl_cov = 0.5 * (ratio.pow(2).sum(dim=(-2, -1)) - action_dim + 2.0 * (log_det - log_det_old))
    return kl_mean, kl_cov


class MStepTerms(NamedTuple):
    """The parts of (4.6i), each a scalar tensor with gradients into the new policy."""

    weighted_log_likelihood: torch.Tensor  # J of (4.6g)
    kl_mean: torch.Tensor  # KL_mu of (4.6h), batch mean
    kl_cov: torch.Tensor  # KL_Sigma of (4.6h), batch mean


def m_step_terms(
    weighted_mean: torch.Tensor,
    weighted_covariance: torch.Tensor,
    mean_old: torch.Tensor,
    scale_tril_old: torch.Tensor,
    mean: torch.Tensor,
    scale_tril: torch.Tensor,
) -> MStepTerms:
    """(4.6g-h) J, KL_mu and KL_Sigma for the new policy (mean (B, A), L (B, A, A), with gradients).

    ``weighted_mean`` (B, A) and ``weighted_covariance`` (B, A, A) are the
    E-step weights' statistics of the samples (:func:`weighted_action_statistics`);
    the old policy (B, A), (B, A, A) is detached. The mean part of J holds the
    covariance at the old one and the covariance part holds the mean at the
    old one (MPO's decoupling), so each trust region acts on its own part.
    """
    weighted = (
        expected_log_likelihood(weighted_mean, weighted_covariance, mean, scale_tril_old)
        + expected_log_likelihood(weighted_mean, weighted_covariance, mean_old, scale_tril)
    ).mean()
    kl_mean, kl_cov = decoupled_gaussian_kl(mean_old, scale_tril_old, mean, scale_tril)
    return MStepTerms(weighted, kl_mean.mean(), kl_cov.mean())


def m_step_loss(
    terms: MStepTerms,
    *,
    alpha_mu: float,
    alpha_sigma: float,
    kl_mean_bound: float,
    kl_cov_bound: float,
) -> torch.Tensor:
    """(4.6i) the loss -(J + alpha_mu (eps_mu - KL_mu) + alpha_sigma (eps_Sigma - KL_Sigma)), a scalar."""
    return -(
        terms.weighted_log_likelihood
        + alpha_mu * (kl_mean_bound - terms.kl_mean)
        + alpha_sigma * (kl_cov_bound - terms.kl_cov)
    )


def kl_multiplier_update(
    alpha: float, kl: float, bound: float, *, lr: float, upper: float
) -> float:
    """(4.6j) alpha <- clip(alpha + lr (KL - bound), 0, upper): up while the KL exceeds its bound."""
    return min(max(alpha + lr * (kl - bound), 0.0), upper)


# ---------------------------------------------------------------------------
# The policy
# ---------------------------------------------------------------------------


class CholeskyGaussianActor(nn.Module):
    """pi(a|s) = N(mu(s), L(s) L(s)^T) with mu = tanh(.) in the unit box and L lower triangular.

    A shared MLP trunk feeds a mean head (A outputs) and a Cholesky head
    (A (A + 1) / 2 outputs filling the lower triangle); the diagonal of L is
    softplus(.) + ``min_std`` > 0, the entries below it are free.
    """

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        hidden: Sequence[int] = (128, 128),
        activation: Activation = "relu",
        min_std: float = 1e-4,
    ) -> None:
        super().__init__()
        hidden = tuple(hidden)
        if hidden:
            self.trunk: nn.Module = mlp(
                obs_dim, hidden[:-1], hidden[-1], activation, output_activation=activation
            )
            features = hidden[-1]
        else:
            self.trunk = nn.Identity()
            features = obs_dim
        self.act_dim = int(act_dim)
        self.min_std = float(min_std)
        self.mean_head = nn.Linear(features, self.act_dim)
        self.cholesky_head = nn.Linear(features, self.act_dim * (self.act_dim + 1) // 2)
        rows, columns = torch.tril_indices(self.act_dim, self.act_dim)
        self.register_buffer("_rows", rows, persistent=False)
        self.register_buffer("_columns", columns, persistent=False)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The mean (B, A) and the Cholesky factor L (B, A, A) of pi(.|s)."""
        features = self.trunk(obs)  # (B, hidden[-1])
        mean = torch.tanh(self.mean_head(features))  # (B, A)
        entries = self.cholesky_head(features)  # (B, A (A + 1) / 2)
        lower = entries.new_zeros(entries.shape[0], self.act_dim, self.act_dim)
        lower[:, self._rows, self._columns] = entries  # fill the lower triangle
        diagonal = F.softplus(torch.diagonal(lower, dim1=-2, dim2=-1)) + self.min_std  # (B, A)
        scale_tril = torch.tril(lower, diagonal=-1) + torch.diag_embed(diagonal)  # (B, A, A)
        return mean, scale_tril


def sample_actions(
    mean: torch.Tensor, scale_tril: torch.Tensor, samples: int, *, generator: torch.Generator
) -> torch.Tensor:
    """``samples`` draws a = mean + L noise per state (unclipped): (B, A), (B, A, A) -> (B, S, A)."""
    batch, action_dim = mean.shape
    noise = torch.randn(
        (batch, samples, action_dim), generator=generator, dtype=mean.dtype, device=mean.device
    )
    return mean.unsqueeze(1) + noise @ scale_tril.transpose(-2, -1)  # (B, S, A)


# ---------------------------------------------------------------------------
# The algorithm
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class CVPOConfig:
    """CVPO settings; the defaults are SPEC 4's shared defaults (and SPEC 4.6's lam cap)
    unless marked [ours]; "as the original" names liuzuxin/cvpo-safe-rl's default."""

    actor_hidden: tuple[int, ...] = (128, 128)  # actor MLP widths
    critic_hidden: tuple[int, ...] = (64, 64)  # each Q network's MLP widths (reward and cost)
    activation: str = "relu"  # hidden activation of every MLP [ours]
    actor_lr: float = 3e-4  # Adam learning rate of the actor (M-step)
    critic_lr: float = 3e-4  # Adam learning rate of the reward critics
    cost_critic_lr: float = 3e-4  # Adam learning rate of the cost critics
    gamma: float = 0.99  # discount of reward and cost
    tau: float = 0.005  # polyak rate of both critics' targets and of pi_old (4.6k)
    batch_size: int = 256  # mini-batch size B
    warmup_steps: int = 1000  # env steps of uniform random actions; learning starts after them
    update_every: int = 4  # env steps between updates after the warm-up
    gradient_steps: int = 1  # updates each time one is due [ours]
    buffer_capacity: int = DEFAULT_CAPACITY  # replay capacity (FIFO)
    # -- critics
    # the statistic of the twin cost critic: "max" (pessimistic, the counterpart of
    # the reward critics' min) [ours], "mean" or "min"
    cost_aggregation: str = "max"
    next_action_samples: int = 8  # K' actions from pi_old per next state for V(s') (4.6a) [ours]
    # -- E-step
    # K actions from pi_old per state [ours, as the original's config file]
    action_samples: int = 32
    # KL bound of the non-parametric q (4.6d) [ours, as the original's dual_constraint]
    epsilon: float = 0.1
    lam_max: float = 5.0  # cap of lam (SPEC 4.6)
    initial_eta: float = 0.1  # eta's first warm start [ours, as the original]
    initial_lam: float = 0.1  # lam's first warm start [ours, as the original]
    eta_min: float = 1e-6  # bounds of eta in the dual [ours, as the original]
    eta_max: float = 1e5
    # scipy minimiser of (4.6e): "SLSQP" [ours, as the original] or "L-BFGS-B"
    dual_method: str = "SLSQP"
    dual_max_iterations: int = 50  # its iteration cap per update [ours; the original: 10]
    dual_tolerance: float = 1e-8  # its ``tol`` [ours]
    # q_c_limit from task.cost_limit d: "episode" d (1 - gamma^H) / (1 - gamma) with
    # H = task.max_episode_steps [ours, as the original], or "infinite" d / (1 - gamma)
    cost_value_horizon: str = "episode"
    # q_c_limit given directly; overrides cost_value_horizon and task.cost_limit
    cost_value_limit: float | None = None
    # -- M-step
    m_step_iterations: int = 5  # Adam steps of (4.6i) per update [ours, as the original]
    kl_mean: float = 0.01  # bound eps_mu of KL_mu [ours, as the original]
    kl_cov: float = 1e-4  # bound eps_Sigma of KL_Sigma [ours, as the original]
    # (4.6j) step sizes and caps [ours]. The original's steps (1, 100) and caps
    # (0.1, 10) act on a J that is a mean over the K samples, so in our units they are
    # K times larger (32, 3200; caps 3.2, 320). On a fixed batch, steps of that size
    # make KL_mu swing between 0.4x and 1.7x its bound; these (about a third) settle
    # on it within ~40 M-step iterations. The caps are raised so that the trust
    # regions can always bind.
    alpha_mu_lr: float = 10.0
    alpha_sigma_lr: float = 1000.0
    alpha_mu_max: float = 100.0
    alpha_sigma_max: float = 10000.0
    min_std: float = 1e-4  # floor added to the diagonal of L [ours]

    def __post_init__(self) -> None:
        if not 0.0 <= self.gamma < 1.0:
            raise ValueError(f"gamma must be in [0, 1), got {self.gamma}")
        if not 0.0 < self.tau <= 1.0:
            raise ValueError(f"tau must be in (0, 1], got {self.tau}")
        for name in (
            "actor_lr",
            "critic_lr",
            "cost_critic_lr",
            "epsilon",
            "kl_mean",
            "kl_cov",
            "eta_min",
            "dual_tolerance",
            "min_std",
        ):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        for name in ("alpha_mu_lr", "alpha_sigma_lr", "alpha_mu_max", "alpha_sigma_max", "lam_max"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        for name in (
            "batch_size",
            "update_every",
            "gradient_steps",
            "buffer_capacity",
            "action_samples",
            "next_action_samples",
            "m_step_iterations",
            "dual_max_iterations",
        ):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}")
        if self.action_samples < 2:
            raise ValueError(f"action_samples must be at least 2, got {self.action_samples}")
        if self.warmup_steps < 0:
            raise ValueError(f"warmup_steps must be >= 0, got {self.warmup_steps}")
        if self.buffer_capacity < self.batch_size:
            raise ValueError(
                f"buffer_capacity {self.buffer_capacity} is below batch_size {self.batch_size}"
            )
        if not self.eta_min < self.eta_max:
            raise ValueError(f"need eta_min < eta_max, got {self.eta_min}, {self.eta_max}")
        if not self.eta_min <= self.initial_eta <= self.eta_max:
            raise ValueError(f"initial_eta {self.initial_eta} is outside [eta_min, eta_max]")
        if not 0.0 <= self.initial_lam <= self.lam_max:
            raise ValueError(f"initial_lam {self.initial_lam} is outside [0, lam_max]")
        if self.cost_aggregation not in COST_AGGREGATIONS:
            raise ValueError(
                f"cost_aggregation must be one of {COST_AGGREGATIONS}, got {self.cost_aggregation!r}"
            )
        if self.cost_value_horizon not in COST_VALUE_HORIZONS:
            raise ValueError(
                f"cost_value_horizon must be one of {COST_VALUE_HORIZONS}, "
                f"got {self.cost_value_horizon!r}"
            )
        if self.cost_value_limit is not None and not self.cost_value_limit >= 0:
            raise ValueError(f"cost_value_limit must be >= 0, got {self.cost_value_limit}")
        if self.dual_method not in DUAL_METHODS:
            raise ValueError(f"dual_method must be one of {DUAL_METHODS}, got {self.dual_method!r}")
        if any(width < 1 for width in (*self.actor_hidden, *self.critic_hidden)):
            raise ValueError("hidden widths must be positive")


def q_cost_limit_for(config: CVPOConfig, task: TaskSpec) -> float:
    """The E-step's Q_c limit for ``task`` (see the module docstring's conversion)."""
    if config.cost_value_limit is not None:
        return float(config.cost_value_limit)
    horizon = None if config.cost_value_horizon == "infinite" else task.max_episode_steps
    return cost_value_limit(task.cost_limit, config.gamma, horizon)


class CVPO:
    """Constrained Variational Policy Optimization (SPEC 4.6), driven by :func:`suite.rollout.train`."""

    Config = CVPOConfig

    def __init__(
        self,
        *,
        observation_space: gym.Space,
        action_space: gym.Space,
        task: TaskSpec,
        config: CVPOConfig,
        rng: np.random.Generator,
    ) -> None:
        if not isinstance(observation_space, gym.spaces.Box):
            raise SuiteError(f"CVPO needs a Box observation space, got {observation_space!r}")
        self.config = config
        self.task = task
        self.action_scale = ActionScale.from_space(action_space)
        self.obs_dim = int(np.prod(observation_space.shape))
        self.act_dim = self.action_scale.act_dim
        self.q_cost_limit = q_cost_limit_for(config, task)

        # Every random stream fans out from ``rng`` (as in SAC): warm-up
        # actions use it directly; networks, action noise, update noise and
        # replay sampling get seeds drawn from it here, once.
        self._rng = rng
        network_seed = derive_seed(rng)
        self._act_generator = torch_generator(derive_seed(rng))
        self._update_generator = torch_generator(derive_seed(rng))
        self._sample_rng = np.random.default_rng(derive_seed(rng))

        with torch_seeded(network_seed):
            self.actor = CholeskyGaussianActor(
                self.obs_dim, self.act_dim, config.actor_hidden, config.activation, config.min_std
            )
            self.critic = TwinQ(self.obs_dim, self.act_dim, config.critic_hidden, config.activation)
            self.cost_critic = TwinQ(
                self.obs_dim, self.act_dim, config.critic_hidden, config.activation
            )
        self.actor_target = target_copy(self.actor)  # pi_old
        self.critic_target = target_copy(self.critic)
        self.cost_critic_target = target_copy(self.cost_critic)
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), lr=config.actor_lr)
        self.critic_optimizer = torch.optim.Adam(self.critic.parameters(), lr=config.critic_lr)
        self.cost_critic_optimizer = torch.optim.Adam(
            self.cost_critic.parameters(), lr=config.cost_critic_lr
        )
        self.buffer = ReplayBuffer(self.obs_dim, self.act_dim, config.buffer_capacity)

        # Dual variables: E-step (eta, lam), warm-started from update to
        # update; M-step (alpha_mu, alpha_sigma), carried across updates.
        self.eta = float(config.initial_eta)
        self.lam = float(config.initial_lam)
        self.alpha_mu = 0.0
        self.alpha_sigma = 0.0

        self.env_steps = 0  # transitions observed
        self.episodes_done = 0  # finished episodes observed
        self.gradient_updates = 0  # updates taken
        self._pending_updates = 0  # updates due at the next update()

    # -- the Algorithm protocol ------------------------------------------------

    def act(self, obs: np.ndarray, *, deterministic: bool = False) -> np.ndarray:
        """An env action: mu(s) if ``deterministic``, uniform during warm-up, else clip(a), a ~ pi(.|s)."""
        if deterministic:
            with torch.no_grad():
                mean, _ = self.actor(self._obs_tensor(obs))
            unit = mean[0].numpy()
        elif self.env_steps < self.config.warmup_steps:
            unit = self._rng.uniform(-1.0, 1.0, size=self.act_dim)
        else:
            with torch.no_grad():
                mean, scale_tril = self.actor(self._obs_tensor(obs))
                action = sample_actions(mean, scale_tril, 1, generator=self._act_generator)
            unit = action[0, 0].clamp(-1.0, 1.0).numpy()
        return self.action_scale.to_env(unit)

    def observe(self, transition: Transition, finished_episodes: list[EpisodeRecord]) -> None:
        """Store the transition (action in the unit box) and schedule updates."""
        transition = self.action_scale.unit_transition(transition)
        self.buffer.add(transition)
        self.env_steps += 1
        self.episodes_done += len(finished_episodes)
        self._pending_updates += gradient_steps_due(self.env_steps, self.config)

    def update(self) -> dict[str, float]:
        """Take the updates that are due; their mean diagnostics, or {} if none."""
        steps, self._pending_updates = self._pending_updates, 0
        if steps == 0 or len(self.buffer) < self.config.batch_size:
            return {}
        totals: dict[str, float] = {}
        for _ in range(steps):
            for key, value in self._update_step().items():
                totals[key] = totals.get(key, 0.0) + value
        return {key: value / steps for key, value in totals.items()}

    # -- learning ----------------------------------------------------------------

    def _q_values(
        self, critic: nn.Module, obs: torch.Tensor, actions: torch.Tensor, aggregation: str
    ) -> torch.Tensor:
        """agg_i Q^i(s, clip(a_k)) for S actions per state: (B, obs_dim), (B, S, A) -> (B, S)."""
        batch, samples, _ = actions.shape
        repeated = obs.unsqueeze(1).expand(batch, samples, self.obs_dim).reshape(-1, self.obs_dim)
        q1, q2 = critic(repeated, actions.clamp(-1.0, 1.0).reshape(-1, self.act_dim))
        return aggregate_twin(q1, q2, aggregation).reshape(batch, samples)

    def _update_step(self) -> dict[str, float]:
        config = self.config
        batch = self.buffer.sample(config.batch_size, self._sample_rng)
        generator = self._update_generator

        # (4.6a-c) policy evaluation of both critics, next actions from pi_old
        with torch.no_grad():
            next_mean, next_scale_tril = self.actor_target(batch.next_obs)
            next_actions = sample_actions(
                next_mean, next_scale_tril, config.next_action_samples, generator=generator
            )  # (B, K', A)
            next_q_reward = self._q_values(self.critic_target, batch.next_obs, next_actions, "min")
            next_q_cost = self._q_values(
                self.cost_critic_target, batch.next_obs, next_actions, config.cost_aggregation
            )  # (B, K') each
            target_reward, target_cost = critic_targets(
                batch.reward, batch.cost, batch.done, next_q_reward, next_q_cost, gamma=config.gamma
            )  # (B,) each
        q1, q2 = self.critic(batch.obs, batch.action)  # (B,) each
        loss_critic = critic_loss(q1, q2, target_reward)
        optimizer_step(self.critic_optimizer, loss_critic)
        cost_q1, cost_q2 = self.cost_critic(batch.obs, batch.action)
        loss_cost_critic = critic_loss(cost_q1, cost_q2, target_cost)
        optimizer_step(self.cost_critic_optimizer, loss_cost_critic)

        # (4.6d-f) E-step: K samples from pi_old, scored by the target critics
        with torch.no_grad():
            mean_old, scale_tril_old = self.actor_target(batch.obs)  # (B, A), (B, A, A)
            actions = sample_actions(
                mean_old, scale_tril_old, config.action_samples, generator=generator
            )  # (B, K, A)
            q_reward = self._q_values(self.critic_target, batch.obs, actions, "min")  # (B, K)
            q_cost = self._q_values(
                self.cost_critic_target, batch.obs, actions, config.cost_aggregation
            )  # (B, K)
        dual = solve_e_step_dual(
            q_reward.numpy(),
            q_cost.numpy(),
            epsilon=config.epsilon,
            q_cost_limit=self.q_cost_limit,
            lam_max=config.lam_max,
            initial_eta=self.eta,
            initial_lam=self.lam,
            eta_bounds=(config.eta_min, config.eta_max),
            method=config.dual_method,
            max_iterations=config.dual_max_iterations,
            tolerance=config.dual_tolerance,
        )
        self.eta, self.lam = dual.eta, dual.lam
        weights = e_step_weights(q_reward, q_cost, self.eta, self.lam)  # (B, K)

        # (4.6g-j) M-step
        multipliers, m_step = m_step_iterations(
            self.actor,
            self.actor_optimizer,
            batch.obs,
            actions,
            weights,
            mean_old,
            scale_tril_old,
            KLMultipliers(self.alpha_mu, self.alpha_sigma),
            config,
        )
        self.alpha_mu, self.alpha_sigma = multipliers

        # (4.6k) targets
        soft_update(self.critic_target, self.critic, config.tau)
        soft_update(self.cost_critic_target, self.cost_critic, config.tau)
        soft_update(self.actor_target, self.actor, config.tau)
        self.gradient_updates += 1

        with torch.no_grad():
            kl_to_uniform = weights_kl_to_uniform(weights)
            return {
                "critic_loss": float(loss_critic.item()),
                "cost_critic_loss": float(loss_cost_critic.item()),
                "q_mean": float(0.5 * (q1.detach().mean() + q2.detach().mean()).item()),
                "q_cost_mean": float(
                    0.5 * (cost_q1.detach().mean() + cost_q2.detach().mean()).item()
                ),
                "eta": self.eta,
                "lam": self.lam,
                "dual_iterations": float(dual.iterations),
                "e_step_kl": float(kl_to_uniform.mean().item()),
                "weights_entropy": float(weights_entropy(weights).mean().item()),
                "weighted_q_cost": float((weights * q_cost).sum(dim=-1).mean().item()),
                "q_cost_limit": self.q_cost_limit,
                **m_step,
            }

    def _obs_tensor(self, obs: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(np.asarray(obs, dtype=np.float32).reshape(1, self.obs_dim))

    # -- checkpoints -------------------------------------------------------------

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue training identically, as a deep copy.

        Holds only tensors, plain containers and numbers, so it survives
        ``torch.save`` / ``torch.load(..., weights_only=True)``.
        """
        return copy.deepcopy(
            {
                "actor": self.actor.state_dict(),
                "actor_target": self.actor_target.state_dict(),
                "critic": self.critic.state_dict(),
                "critic_target": self.critic_target.state_dict(),
                "cost_critic": self.cost_critic.state_dict(),
                "cost_critic_target": self.cost_critic_target.state_dict(),
                "actor_optimizer": self.actor_optimizer.state_dict(),
                "critic_optimizer": self.critic_optimizer.state_dict(),
                "cost_critic_optimizer": self.cost_critic_optimizer.state_dict(),
                "buffer": self.buffer.state_dict(),
                "duals": {
                    "eta": self.eta,
                    "lam": self.lam,
                    "alpha_mu": self.alpha_mu,
                    "alpha_sigma": self.alpha_sigma,
                },
                "counters": {
                    "env_steps": self.env_steps,
                    "episodes_done": self.episodes_done,
                    "gradient_updates": self.gradient_updates,
                    "pending_updates": self._pending_updates,
                },
                **streams_state(
                    rng=self._rng,
                    sample_rng=self._sample_rng,
                    act_generator=self._act_generator,
                    update_generator=self._update_generator,
                ),
            }
        )

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a state from :meth:`state_dict` (same spaces and config)."""
        self.actor.load_state_dict(state["actor"])
        self.actor_target.load_state_dict(state["actor_target"])
        self.critic.load_state_dict(state["critic"])
        self.critic_target.load_state_dict(state["critic_target"])
        self.cost_critic.load_state_dict(state["cost_critic"])
        self.cost_critic_target.load_state_dict(state["cost_critic_target"])
        self.actor_optimizer.load_state_dict(state["actor_optimizer"])
        self.critic_optimizer.load_state_dict(state["critic_optimizer"])
        self.cost_critic_optimizer.load_state_dict(state["cost_critic_optimizer"])
        self.buffer.load_state_dict(state["buffer"])
        duals = state["duals"]
        self.eta = float(duals["eta"])
        self.lam = float(duals["lam"])
        self.alpha_mu = float(duals["alpha_mu"])
        self.alpha_sigma = float(duals["alpha_sigma"])
        counters = state["counters"]
        self.env_steps = int(counters["env_steps"])
        self.episodes_done = int(counters["episodes_done"])
        self.gradient_updates = int(counters["gradient_updates"])
        self._pending_updates = int(counters["pending_updates"])
        load_streams_state(
            state,
            rng=self._rng,
            sample_rng=self._sample_rng,
            act_generator=self._act_generator,
            update_generator=self._update_generator,
        )


class KLMultipliers(NamedTuple):
    alpha_mu: float
    alpha_sigma: float


def m_step_iterations(
    actor: CholeskyGaussianActor,
    optimizer: torch.optim.Optimizer,
    obs: torch.Tensor,
    actions: torch.Tensor,
    weights: torch.Tensor,
    mean_old: torch.Tensor,
    scale_tril_old: torch.Tensor,
    multipliers: KLMultipliers,
    config: CVPOConfig,
) -> tuple[KLMultipliers, dict[str, float]]:
    """(4.6g-j) ``config.m_step_iterations`` steps of (4.6j) then (4.6i) on one batch.

    ``obs`` (B, obs_dim), ``actions`` (B, K, A) and ``weights`` (B, K) from
    the E-step, the old policy's (B, A), (B, A, A) detached. Updates ``actor``
    in place; returns the new multipliers and diagnostics, with the KLs
    measured after the last step.
    """
    alpha_mu, alpha_sigma = multipliers
    with torch.no_grad():
        weighted_mean, weighted_covariance = weighted_action_statistics(weights, actions)
    for _ in range(config.m_step_iterations):
        mean, scale_tril = actor(obs)  # (B, A), (B, A, A)
        terms = m_step_terms(
            weighted_mean, weighted_covariance, mean_old, scale_tril_old, mean, scale_tril
        )
        # (4.6j) on the KLs at the current parameters, then (4.6i) with the new alphas
        kl_mean, kl_cov = float(terms.kl_mean.item()), float(terms.kl_cov.item())
        if not (math.isfinite(kl_mean) and math.isfinite(kl_cov)):
            raise FloatingPointError(f"CVPO's M-step KLs are not finite: {kl_mean}, {kl_cov}")
        alpha_mu = kl_multiplier_update(
            alpha_mu, kl_mean, config.kl_mean, lr=config.alpha_mu_lr, upper=config.alpha_mu_max
        )
        alpha_sigma = kl_multiplier_update(
            alpha_sigma,
            kl_cov,
            config.kl_cov,
            lr=config.alpha_sigma_lr,
            upper=config.alpha_sigma_max,
        )
        loss = m_step_loss(
            terms,
            alpha_mu=alpha_mu,
            alpha_sigma=alpha_sigma,
            kl_mean_bound=config.kl_mean,
            kl_cov_bound=config.kl_cov,
        )
        optimizer_step(optimizer, loss)
    with torch.no_grad():
        mean, scale_tril = actor(obs)
        kl_mean_after, kl_cov_after = decoupled_gaussian_kl(
            mean_old, scale_tril_old, mean, scale_tril
        )
        stds = torch.diagonal(scale_tril @ scale_tril.transpose(-2, -1), dim1=-2, dim2=-1).sqrt()
    diagnostics = {
        "actor_loss": float(loss.item()),
        "weighted_log_likelihood": float(terms.weighted_log_likelihood.item()),
        "kl_mean": float(kl_mean_after.mean().item()),
        "kl_cov": float(kl_cov_after.mean().item()),
        "alpha_mu": alpha_mu,
        "alpha_sigma": alpha_sigma,
        "policy_std": float(stds.mean().item()),
    }
    return KLMultipliers(alpha_mu, alpha_sigma), diagnostics
