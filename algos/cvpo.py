"""Constrained Variational Policy Optimization (CVPO), SPEC 4.6: K seeds at once (one seed is K = 1).

Liu, Cen, Isenbaev, Liu, Wu, Li and Zhao (2022), "Constrained Variational
Policy Optimization for Safe Reinforcement Learning": safe RL as inference,
solved by expectation-maximisation in the style of MPO (Abdolmaleki et al.
2018, "Maximum a Posteriori Policy Optimisation"). Off-policy, with a twin
reward critic Q_r, a twin cost critic Q_c, their target copies and a target
policy pi_old (a polyak copy of the actor pi_theta). The labels (4.6a)-(4.6k)
are ours, under SPEC section 4.6. A mini-batch holds B states s from the
replay; S actions a_j ~ pi_old(.|s) are drawn per state (``action_samples``);
done = terminated (a truncated step is bootstrapped through, for both
critics); clip(a) clips an action to the unit box.

Policy evaluation (both critics, one Adam step each per update):

    (4.6a) next value   V_r(s') = (1/S') sum_j min_i Q_r_targ^i(s', clip(a'_j)),
                        V_c(s') = (1/S') sum_j agg_i Q_c_targ^i(s', clip(a'_j)),
                        a'_j ~ pi_old(.|s'), j = 1..S' (``next_action_samples``)
    (4.6b) targets      y_r = r + gamma (1 - done) V_r(s'),  y_c = c + gamma (1 - done) V_c(s')
    (4.6c) losses       sum_i MSE(Q_r^i(s, a), y_r),  sum_i MSE(Q_c^i(s, a), y_c)

E-step (the paper's constrained E-step for the non-parametric variational
distribution q, solved in its convex dual form): with Q_r(s, a_j) =
min_i Q_r_targ^i(s, clip(a_j)) and Q_c(s, a_j) = agg_i Q_c_targ^i(s, clip(a_j)),
both (B, S), and expectations under pi_old estimated over its S samples,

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

M-step (weighted maximum likelihood with MPO's decoupled trust regions): with
pi_old = N(mu_old, Sigma_old) and pi_theta = N(mu, Sigma), all per state,

    (4.6g) fit          J(theta) = mean_s sum_j q_sj [ log N(a_j; mu, Sigma_old)
                                                       + log N(a_j; mu_old, Sigma) ]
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

Every member k = 1..K has its own mini-batch, samples, duals (eta_k, lam_k),
multipliers (alpha_mu,k, alpha_sigma,k) and networks; expectations are batch
means within a member and the optimised losses are sums over members, so
member k's gradient is its own term's, and its run does not depend on which
or how many other seeds share its batch (tested bit for bit).

The cost-limit conversion. The task's budget is on the episode cost (SPEC
4.7: d per episode, or 0.30 x its length in the study's form); the E-step
constrains the discounted cost value Q_c, so d becomes, per member,

    q_c_limit = r (1 - gamma^L) / (1 - gamma),   r = d_bar / L

with L the mean length of the member's last 20 finished episodes and d_bar
their mean budget (a full-length episode before any has finished): the
discounted cost of an L-step episode that spends its budget at an even rate,
the original code's ``qc_thres`` with the horizon measured instead of fixed
at the time limit, since goal-terminated episodes end early. In the study's
form r = 0.30 per step whatever the lengths; at L = 300 the limit is 0.30 *
95.1 = 28.53 with gamma = 0.99. ``cost_value_horizon = "infinite"`` uses r /
(1 - gamma) instead, the fixed point of a critic that bootstraps through
truncation for a stationary cost rate r; ``cost_value_limit`` sets q_c_limit
directly. With L = 1 (a one-step task) the episode form is d itself.

The policy [as the original's CholeskyGaussianActor]: a Gaussian with a
state-dependent mean mu(s) = tanh(.) and a full covariance Sigma(s) = L L^T,
L(s) lower triangular with diagonal softplus(.) + ``min_std``. Action bounds
by **clipping** [ours]: a sample a ~ pi is unbounded and is what the E-step
and the M-step's likelihoods use; the env, the replay buffer and every critic
see clip(a), so Q(s, a) means Q(s, clip(a)) exactly and no critic is ever
asked about an action outside the box. The mean is kept inside the box by the
tanh.

Departures from the original code (liuzuxin/cvpo-safe-rl), each [ours]:
- (4.6g) is a weighted sum over the S samples (the MPO objective); the
  original averages over them, which scales J by 1/S against the KL terms,
  so its alpha step sizes and caps are, in our units, S times its numbers;
- the cost critic is a twin (the original: one network) and, like the
  reward critic, bootstraps through truncation but not termination (the
  original's cost critic bootstraps through both); the next-state values
  are expectations over S' samples from pi_old (the original uses one
  sample from pi_theta);
- no gradient-norm clip on the actor (the original clips at 0.01, which
  Adam's per-parameter normalisation mostly undoes).

Why the code is shaped so (K members, B states, S and S' samples, A action dims):
- the dual (4.6e) is solved member by member by scipy (:func:`solve_e_step_dual`):
  g is flat at its minimum, so SLSQP leaves eta determined only to about
  sqrt(tol), and a vectorised solver would stop elsewhere;
- the target critics' pass (:func:`target_q_values`), B (S + S') pairs per
  member through four networks, is the largest part of an update: the first
  layer's obs part is computed once per state and broadcast over its samples,
  and each network runs as 2-D products on chunks that stay in cache;
- the M-step's algebra is on A x A matrices per state, stored entry-major
  (A, A, K, B) so that it is elementwise work over K * B states; J is
  evaluated exactly from the weights' statistics of the samples, and what
  depends only on pi_old is computed once per update (:class:`OldPolicyTerms`);
- each network is one flat buffer stepped by torch's fused Adam, padded so
  that a member's rounding does not depend on K (:mod:`algos.common.flat`).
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
from algos.common.ensemble import (
    BatchedLinear,
    BatchedMLP,
    BatchedQEnsemble,
    activation_function,
    activation_name,
    build_members,
    leaves_global_rng,
)
from algos.common.flat import FlatParameters, flat_adam, flat_polyak_
from algos.common.members import LockstepMembers, Member, StackedBatch
from algos.common.networks import (
    ActionScale,
    Activation,
    Linear,
    TwinQ,
    check_activation,
    mlp,
    target_copy,
)
from algos.common.products import batched_affine, product_into
from algos.common.sac_family import (
    TWIN_AGGREGATIONS,
    DeterministicActorPolicy,
    MemberBatch,
    MemberStreams,
    aggregate_twin,
    bellman_target,
    member_streams,
    twin_critic_loss,
)
from suite.errors import SuiteError
from suite.types import TaskSpec

__all__ = ["CVPO", "CVPOConfig", "CVPOLearner", "CholeskyGaussianActor"]

_LOG_2PI = math.log(2.0 * math.pi)

COST_AGGREGATIONS = TWIN_AGGREGATIONS
COST_VALUE_HORIZONS = ("episode", "infinite")
DUAL_METHODS = ("SLSQP", "L-BFGS-B")

# ---------------------------------------------------------------------------
# Config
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
    next_action_samples: int = 8  # S' actions from pi_old per next state for V(s') (4.6a) [ours]
    # -- E-step
    # S actions from pi_old per state [ours, as the original's config file]
    action_samples: int = 32
    # KL bound of the non-parametric q (4.6d) [ours, as the original's dual_constraint]
    epsilon: float = 0.1
    lam_max: float = 5.0  # cap of lam (SPEC 4.6)
    initial_eta: float = 0.1  # eta's first warm start [ours, as the original]
    initial_lam: float = 0.1  # lam's first warm start [ours, as the original]
    eta_min: float = 1e-6  # bounds of eta in the dual [ours, as the original]
    eta_max: float = 1e5  # (with eta_min)
    # scipy minimiser of (4.6e): "SLSQP" [ours, as the original] or "L-BFGS-B"
    dual_method: str = "SLSQP"
    dual_max_iterations: int = 50  # its iteration cap per update [ours; the original: 10]
    dual_tolerance: float = 1e-8  # its ``tol`` [ours]
    # q_c_limit from the budget at rate r per step: "episode" r (1 - gamma^L) / (1 - gamma)
    # with L the measured episode length [ours, as the original with H = L], or
    # "infinite" r / (1 - gamma)
    cost_value_horizon: str = "episode"
    # q_c_limit given directly; overrides cost_value_horizon and the task's budget
    cost_value_limit: float | None = None
    # -- M-step
    m_step_iterations: int = 5  # Adam steps of (4.6i) per update [ours, as the original]
    kl_mean: float = 0.01  # bound eps_mu of KL_mu [ours, as the original]
    kl_cov: float = 1e-4  # bound eps_Sigma of KL_Sigma [ours, as the original]
    # (4.6j) step sizes and caps [ours]. The original's steps (1, 100) and caps
    # (0.1, 10) act on a J that is a mean over the S samples, so in our units they are
    # S times larger (32, 3200; caps 3.2, 320). On a fixed batch, steps of that size
    # make KL_mu swing between 0.4x and 1.7x its bound; these (about a third) settle
    # on it within ~40 M-step iterations. The caps are raised so that the trust
    # regions can always bind.
    alpha_mu_lr: float = 10.0  # the mean trust region's step
    alpha_sigma_lr: float = 1000.0  # the covariance trust region's step
    alpha_mu_max: float = 100.0  # cap of alpha_mu
    alpha_sigma_max: float = 10000.0  # cap of alpha_sigma
    min_std: float = 1e-4  # floor added to the diagonal of L [ours]

    def __post_init__(self) -> None:
        check_activation(self.activation)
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


def q_cost_limit_for(
    config: CVPOConfig, task: TaskSpec, recent_episodes: Sequence[tuple[float, int]] = ()
) -> float:
    """The E-step's Q_c limit for ``task`` (see the module docstring's conversion), from a
    member's recent finished episodes (cost, length); a full-length one where none."""
    if config.cost_value_limit is not None:
        return float(config.cost_value_limit)
    lengths = [length for _, length in recent_episodes] or [task.max_episode_steps]
    mean_length = max(sum(lengths) / len(lengths), 1.0)
    mean_budget = sum(task.episode_budget(length) for length in lengths) / len(lengths)
    rate = mean_budget / mean_length
    if config.cost_value_horizon == "infinite":
        return cost_value_limit(rate, config.gamma, None)
    return rate * (1.0 - config.gamma**mean_length) / (1.0 - config.gamma)


# ---------------------------------------------------------------------------
# Policy evaluation (4.6a-b): ... is any leading shape ((K,) for K members, or none)
# ---------------------------------------------------------------------------


def expected_next_value(next_q: torch.Tensor) -> torch.Tensor:
    """(4.6a) V(s') as the mean over the S' sampled next actions: (..., B, S') -> (..., B)."""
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
    """(4.6b) y_r and y_c, each (..., B), from the per-sample next-state values (..., B, S').

    ``done`` must be the terminated flag only: a truncated step bootstraps.
    """
    target_reward = bellman_target(reward, done, expected_next_value(next_q_reward), gamma=gamma)
    target_cost = bellman_target(cost, done, expected_next_value(next_q_cost), gamma=gamma)
    return target_reward, target_cost


# ---------------------------------------------------------------------------
# The E-step (4.6d-f)
# ---------------------------------------------------------------------------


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


# ---------------------------------------------------------------------------
# Small matrices stored entry-major
# ---------------------------------------------------------------------------
#
# The M-step's per-state algebra is on A x A matrices (A = 2 on nav2d) for
# K * B states. Stored as (K, B, A, A), each torch op on them is a batched
# product of tiny matrices or an elementwise op over an inner axis of 2, far
# slower than their arithmetic. Stored *entry-major*, (A, A, ...) for a matrix
# and (A, ...) for a vector, entry (i, j) of every state is one contiguous
# block, and a product of small matrices is a broadcast multiply and a sum over
# the (short) leading axis. The state axes "..." are any, (K, B) in the learner.


def entry_major_matrices(matrices: torch.Tensor) -> torch.Tensor:
    """(..., A, A) -> (A, A, ...), contiguous."""
    return matrices.movedim((-2, -1), (0, 1)).contiguous()


def entry_major_vectors(vectors: torch.Tensor) -> torch.Tensor:
    """(..., A) -> (A, ...), contiguous."""
    return vectors.movedim(-1, 0).contiguous()


def _matmul(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """X Y for entry-major X (A, A, ...) and Y (A, A, ...) or a stack of them (T, A, A, ...)."""
    dims = x.dim()  # [i, j] + the state axes
    return (x.unsqueeze(-dims + 1) * y.unsqueeze(-dims - 1)).sum(dim=-dims)


def _matvec(x: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """X v for an entry-major (A, A, ...) matrix and (A, ...) vector."""
    return (x * v.unsqueeze(0)).sum(dim=1)


def _trace_form(x: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
    """tr(X M X^T) = sum_ij (X M)_ij X_ij for entry-major X (A, A, ...) and M (A, A, ...)
    or a stack of them (T, A, A, ...) -> (...) or (T, ...)."""
    dims = x.dim()
    return (_matmul(x, m) * x).sum(dim=(-dims, -dims + 1))


def tril_inverse(scale_tril: torch.Tensor) -> torch.Tensor:
    """L^-1 of an entry-major lower-triangular L (A, A, ...) with a nonzero diagonal.

    Forward substitution: row i of X = L^-1 is (e_i - sum_{j<i} L_ij X_j) / L_ii,
    A vectorised steps (differentiable), instead of a LAPACK triangular solve
    per state.
    """
    act_dim = scale_tril.shape[0]
    identity = torch.eye(act_dim, dtype=scale_tril.dtype, device=scale_tril.device)
    extra = (1,) * (scale_tril.dim() - 2)
    rows: list[torch.Tensor] = []
    for i in range(act_dim):
        row = identity[i].view(act_dim, *extra)  # e_i, broadcast over the states
        for j in range(i):
            row = row - scale_tril[i, j] * rows[j]
        rows.append(row / scale_tril[i, i])
    return torch.stack(rows)


@dataclass(frozen=True)
class GaussianEntries:
    """A Gaussian per state, entry-major: mean (A, K, B), L (A, A, K, B), log det L (K, B)."""

    mean: torch.Tensor
    scale_tril: torch.Tensor
    log_det: torch.Tensor

    @classmethod
    def of(cls, mean: torch.Tensor, scale_tril: torch.Tensor) -> GaussianEntries:
        """From a mean (..., A) and a Cholesky factor (..., A, A) stored as usual."""
        log_det = torch.diagonal(scale_tril, dim1=-2, dim2=-1).log().sum(dim=-1)
        return cls(entry_major_vectors(mean), entry_major_matrices(scale_tril), log_det)

    def narrow(self, start: int, length: int) -> GaussianEntries:
        """States ``start .. start + length - 1`` of every member (views)."""
        return GaussianEntries(
            self.mean.narrow(-1, start, length),
            self.scale_tril.narrow(-1, start, length),
            self.log_det.narrow(-1, start, length),
        )


def sample_entries(gaussian: GaussianEntries, noise: torch.Tensor) -> list[torch.Tensor]:
    """a = mean + L noise per sample, entry-major (unclipped).

    ``noise`` (K, B, S, A) -> the A action entries, each (K, B, S):
    a_i = mean_i + sum_{j <= i} L_ij noise_j.
    """
    noise = entry_major_vectors(noise)  # (A, K, B, S)
    act_dim = noise.shape[0]
    entries = []
    for i in range(act_dim):
        entry = torch.addcmul(
            gaussian.mean[i].unsqueeze(-1), gaussian.scale_tril[i, 0].unsqueeze(-1), noise[0]
        )
        for j in range(1, i + 1):
            entry.addcmul_(gaussian.scale_tril[i, j].unsqueeze(-1), noise[j])
        entries.append(entry)
    return entries


def weighted_statistics_entries(
    weights: torch.Tensor, actions: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """The q-weighted mean and covariance of the S samples per state, entry-major.

    ``weights`` (..., S) rows summing to 1, ``actions`` (A, ..., S) -> a_bar (A, ...)
    and C = sum_j q_j (a_j - a_bar)(a_j - a_bar)^T (A, A, ...).
    """
    weighted_mean = (weights * actions).sum(dim=-1)  # (A, ...)
    centred = actions - weighted_mean.unsqueeze(-1)  # (A, ..., S)
    weighted_covariance = (weights * centred.unsqueeze(1) * centred.unsqueeze(0)).sum(dim=-1)
    return weighted_mean, weighted_covariance


# ---------------------------------------------------------------------------
# The M-step (4.6g-j)
# ---------------------------------------------------------------------------


class MStepTerms(NamedTuple):
    """The parts of (4.6i) per member, each (...) (batch means), with gradients into the new policy."""

    weighted_log_likelihood: torch.Tensor  # J of (4.6g)
    kl_mean: torch.Tensor  # KL_mu of (4.6h)
    kl_cov: torch.Tensor  # KL_Sigma of (4.6h)


@dataclass(frozen=True)
class OldPolicyTerms:
    """The parts of (4.6g-h) that depend only on pi_old and the weighted samples, entry-major.

    With a_bar, C the weights' statistics (:func:`weighted_statistics_entries`),
    d = a_bar - mu_old, X = L^-1 and X_old = L_old^-1, per state:

        sum_j q_j log N(a_j; mu, Sigma_old) = -(tr(X_old C X_old^T) + |X_old a_bar - X_old mu|^2) / 2
                                              - log det L_old - A log(2 pi) / 2
        sum_j q_j log N(a_j; mu_old, Sigma) = -tr(X (C + d d^T) X^T) / 2 - log det L - A log(2 pi) / 2
        KL_mu    = |X_old mu - X_old mu_old|^2 / 2
        KL_Sigma = (tr(X Sigma_old X^T) - A + 2 log det L - 2 log det L_old) / 2

    exactly (C + d d^T = sum_j q_j (a_j - mu_old)(a_j - mu_old)^T and
    |L^-1 L_old|_F^2 = tr(X Sigma_old X^T)), so the M-step's iterations cost
    (A, A, K, B) work, not (K, B, S, A). What does not depend on the new policy
    is computed here, once per update: X_old, X_old a_bar, X_old mu_old,
    [C + d d^T, Sigma_old], and the batch means of the constant terms.
    """

    inverse_old: torch.Tensor  # (A, A, K, B) X_old
    standardised_weighted_mean: torch.Tensor  # (A, K, B) X_old a_bar
    standardised_mean_old: torch.Tensor  # (A, K, B) X_old mu_old
    trace_matrices: torch.Tensor  # (2, A, A, K, B): C + d d^T, Sigma_old
    # (K,) mean_s [-tr(X_old C X_old^T) / 2 - log det L_old] - A log(2 pi)
    log_likelihood_constant: torch.Tensor
    kl_cov_constant: torch.Tensor  # (K,) mean_s [-log det L_old] - A / 2

    @classmethod
    def of(
        cls, weights: torch.Tensor, actions: torch.Tensor, old: GaussianEntries
    ) -> OldPolicyTerms:
        """From the E-step's weights (K, B, S), its actions entry-major (A, K, B, S)
        (the samples of ``old``) and pi_old itself."""
        act_dim = actions.shape[0]
        weighted_mean, weighted_covariance = weighted_statistics_entries(weights, actions)
        inverse_old = tril_inverse(old.scale_tril)
        offset = weighted_mean - old.mean  # (A, K, B) d
        trace_old = _trace_form(inverse_old, weighted_covariance)  # (K, B)
        return cls(
            inverse_old=inverse_old,
            standardised_weighted_mean=_matvec(inverse_old, weighted_mean),
            standardised_mean_old=_matvec(inverse_old, old.mean),
            trace_matrices=torch.stack(
                [
                    weighted_covariance + offset.unsqueeze(1) * offset.unsqueeze(0),
                    _matmul(old.scale_tril, old.scale_tril.transpose(0, 1)),
                ]
            ),
            log_likelihood_constant=(-0.5 * trace_old - old.log_det).mean(dim=-1)
            - act_dim * _LOG_2PI,
            kl_cov_constant=-old.log_det.mean(dim=-1) - 0.5 * act_dim,
        )


def m_step_terms(old: OldPolicyTerms, new: GaussianEntries) -> MStepTerms:
    """(4.6g-h) J, KL_mu and KL_Sigma per member, each (K,), for the new policy ``new``.

    The mean part of J holds the covariance at the old one and the covariance
    part holds the mean at the old one (MPO's decoupling), so each trust region
    acts on its own part; see :class:`OldPolicyTerms` for the forms.
    """
    standardised_mean = _matvec(old.inverse_old, new.mean)  # (A, K, B) X_old mu
    inverse = tril_inverse(new.scale_tril)  # (A, A, K, B) X = L^-1
    traces = _trace_form(inverse, old.trace_matrices)  # (2, K, B)
    mean_part = (old.standardised_weighted_mean - standardised_mean).pow(2).sum(dim=0)
    log_likelihood = -0.5 * (mean_part + traces[0]) - new.log_det  # (K, B), less the constant
    kl_mean = (standardised_mean - old.standardised_mean_old).pow(2).sum(dim=0)  # (K, B), x2
    kl_cov = 0.5 * traces[1] + new.log_det  # (K, B), less the constant
    return MStepTerms(
        log_likelihood.mean(dim=-1) + old.log_likelihood_constant,
        0.5 * kl_mean.mean(dim=-1),
        kl_cov.mean(dim=-1) + old.kl_cov_constant,
    )


def m_step_loss(
    terms: MStepTerms,
    *,
    alpha_mu: float | torch.Tensor,
    alpha_sigma: float | torch.Tensor,
    kl_mean_bound: float,
    kl_cov_bound: float,
) -> torch.Tensor:
    """(4.6i) -(J + alpha_mu (eps_mu - KL_mu) + alpha_sigma (eps_Sigma - KL_Sigma)) per member, (...)."""
    return -(
        terms.weighted_log_likelihood
        + alpha_mu * (kl_mean_bound - terms.kl_mean)
        + alpha_sigma * (kl_cov_bound - terms.kl_cov)
    )


def kl_multiplier_update(
    alpha: torch.Tensor, kl: torch.Tensor, bound: float, *, lr: float, upper: float
) -> torch.Tensor:
    """(4.6j) alpha <- clip(alpha + lr (KL - bound), 0, upper), up while the KL exceeds its
    bound; per member, in float64: (K,), (K,) -> (K,)."""
    return (alpha + lr * (kl.double() - bound)).clamp(0.0, upper)


# ---------------------------------------------------------------------------
# The policy
# ---------------------------------------------------------------------------


class CholeskyGaussianActor(nn.Module):
    """One member's pi(a|s) = N(mu(s), L(s) L(s)^T), mu = tanh(.) in the unit box, L lower triangular.

    A shared MLP trunk feeds a mean head (A outputs) and a Cholesky head
    (A (A + 1) / 2 outputs filling the lower triangle); the diagonal of L is
    softplus(.) + ``min_std`` > 0, the entries below it are free. Members are
    built as this module (so a member's initial weights follow from its network
    seed alone) and stacked into a :class:`BatchedCholeskyGaussianActor`; a
    finished member's final policy is this module again.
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
        self.mean_head = Linear(features, self.act_dim)
        self.cholesky_head = Linear(features, self.act_dim * (self.act_dim + 1) // 2)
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


class BatchedCholeskyGaussianActor(nn.Module):
    """K :class:`CholeskyGaussianActor`: obs (K, B, obs_dim) -> mean (K, B, A), L (K, B, A, A).

    A batched trunk (activation after its last layer too) feeds one fused head
    of width A + A (A + 1) / 2: columns [:A] are the mean head, [A:] the
    Cholesky head, filled into the lower triangle as one member's actor does.
    """

    def __init__(
        self,
        members: int,
        obs_dim: int,
        act_dim: int,
        hidden: Sequence[int] = (128, 128),
        activation: str = "relu",
        min_std: float = 1e-4,
    ) -> None:
        super().__init__()
        hidden = tuple(int(width) for width in hidden)
        self.members = int(members)
        self.obs_dim = int(obs_dim)
        self.act_dim = int(act_dim)
        self.hidden = hidden
        self.activation = activation
        self.min_std = float(min_std)
        self.trunk: BatchedMLP | None = (
            BatchedMLP(members, obs_dim, hidden[:-1], hidden[-1], activation, activation)
            if hidden
            else None
        )
        features = hidden[-1] if hidden else obs_dim
        self.head = BatchedLinear(members, features, act_dim + act_dim * (act_dim + 1) // 2)
        rows, columns = torch.tril_indices(self.act_dim, self.act_dim)
        self.register_buffer("_rows", rows, persistent=False)
        self.register_buffer("_columns", columns, persistent=False)
        # where the diagonal entries sit among the Cholesky head's outputs
        self.register_buffer(
            "_diagonal_positions", (rows == columns).nonzero()[:, 0], persistent=False
        )

    def heads(self, obs: torch.Tensor) -> torch.Tensor:
        """The fused head's outputs (K, B, A + A (A + 1) / 2), before tanh and softplus."""
        features = obs if self.trunk is None else self.trunk(obs)  # (K, B, features)
        return batched_affine(features, self.head.weight, self.head.bias)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The mean (K, B, A) and the Cholesky factor L (K, B, A, A) of each member's pi(.|s)."""
        heads = self.heads(obs)
        act_dim = self.act_dim
        mean = torch.tanh(heads[..., :act_dim])  # (K, B, A)
        entries = heads[..., act_dim:]  # (K, B, A (A + 1) / 2)
        lower = entries.new_zeros(*entries.shape[:-1], act_dim, act_dim)
        lower[..., self._rows, self._columns] = entries  # fill the lower triangle
        diagonal = F.softplus(torch.diagonal(lower, dim1=-2, dim2=-1)) + self.min_std  # (K, B, A)
        scale_tril = torch.tril(lower, diagonal=-1) + torch.diag_embed(diagonal)  # (K, B, A, A)
        return mean, scale_tril

    def entries(self, obs: torch.Tensor) -> GaussianEntries:
        """What :meth:`forward` gives, entry-major (see :func:`entry_major_matrices`), with log det L."""
        act_dim = self.act_dim
        columns = self.heads(obs).movedim(-1, 0).contiguous()  # (A + A (A + 1) / 2, K, B)
        mean = torch.tanh(columns[:act_dim])  # (A, K, B)
        diagonal = (
            F.softplus(columns[act_dim + self._diagonal_positions]) + self.min_std
        )  # (A, K, B)
        zero = columns.new_zeros(columns.shape[1:])
        blocks = [zero] * (act_dim * act_dim)
        for position, (row, column) in enumerate(zip(self._rows.tolist(), self._columns.tolist())):
            blocks[row * act_dim + column] = (
                diagonal[row] if row == column else columns[act_dim + position]
            )
        scale_tril = torch.stack(blocks).view(act_dim, act_dim, *columns.shape[1:])
        return GaussianEntries(mean, scale_tril, diagonal.log().sum(dim=0))

    @classmethod
    @leaves_global_rng
    def from_actors(cls, actors: Sequence[CholeskyGaussianActor]) -> BatchedCholeskyGaussianActor:
        """Stack actors of one layout (weights copied, member k = ``actors[k]``)."""
        if not actors:
            raise SuiteError("from_actors needs at least one actor")
        first = actors[0]
        linears = (
            []
            if isinstance(first.trunk, nn.Identity)
            else [module for module in first.trunk if isinstance(module, nn.Linear)]
        )
        hidden = tuple(linear.out_features for linear in linears)
        obs_dim = linears[0].in_features if linears else first.mean_head.in_features
        activation = activation_name(first.trunk) if linears else "relu"
        if any(actor.min_std != first.min_std for actor in actors):
            raise SuiteError("from_actors needs actors with one min_std")
        ensemble = cls(len(actors), obs_dim, first.act_dim, hidden, activation, first.min_std)
        with torch.no_grad():
            if ensemble.trunk is not None:
                trunk = BatchedMLP.from_sequentials(
                    [actor.trunk for actor in actors], activation, activation
                )
                ensemble.trunk.load_state_dict(trunk.state_dict())
            means = BatchedLinear.from_linears([actor.mean_head for actor in actors])
            choleskys = BatchedLinear.from_linears([actor.cholesky_head for actor in actors])
            ensemble.head.weight.copy_(torch.cat([means.weight, choleskys.weight], dim=-1))
            ensemble.head.bias.copy_(torch.cat([means.bias, choleskys.bias], dim=-1))
        return ensemble

    @leaves_global_rng
    def member_actor(self, member: int) -> CholeskyGaussianActor:
        """Member ``member`` as a :class:`CholeskyGaussianActor` (weights copied)."""
        actor = CholeskyGaussianActor(
            self.obs_dim, self.act_dim, self.hidden, self.activation, self.min_std
        )
        with torch.no_grad():
            if self.trunk is not None:
                actor.trunk.load_state_dict(self.trunk.member_sequential(member).state_dict())
            weight = self.head.weight[member]  # (features, A + A (A + 1) / 2)
            bias = self.head.bias[member, 0]
            actor.mean_head.weight.copy_(weight[:, : self.act_dim].t())
            actor.mean_head.bias.copy_(bias[: self.act_dim])
            actor.cholesky_head.weight.copy_(weight[:, self.act_dim :].t())
            actor.cholesky_head.bias.copy_(bias[self.act_dim :])
        return actor


def sample_actions(
    mean: torch.Tensor, scale_tril: torch.Tensor, noise: torch.Tensor
) -> torch.Tensor:
    """a = mean + L noise, unclipped: ``mean`` (..., A), ``scale_tril`` (..., A, A),
    ``noise`` (..., S, A) standard normal -> (..., S, A)."""
    return mean.unsqueeze(-2) + noise @ scale_tril.transpose(-2, -1)


class CholeskyActorPolicy(DeterministicActorPolicy):
    """A finished member's final actor as an unbatched algorithm, for held-out evaluation.

    Acts with the mean mu(s), scaled to the env's box; it does not learn.
    """

    def unit_action(self, obs: torch.Tensor) -> np.ndarray:
        mean, _ = self.actor(obs)
        return mean[0].numpy()


# ---------------------------------------------------------------------------
# The target critics' pass
# ---------------------------------------------------------------------------

# x <- relu(x + y) in one pass (an ATen op for the JIT's fusions); None if this torch lacks it.
_ADD_RELU = getattr(torch.ops.aten, "_add_relu_", None)

# Rows (state-action pairs) per chunk of the target critics' pass: 2048 x 64
# float32 activations are 1 MB, which stays in a 2 MB L2 cache between layers.
_CHUNK_ROWS = 2048


def _add_relu_(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """x <- relu(x + y), in place (y broadcast), returning x."""
    if _ADD_RELU is not None:
        return _ADD_RELU(x, y)
    return x.add_(y).relu_()


def _member_networks(
    ensemble: BatchedQEnsemble, member: int
) -> list[list[tuple[torch.Tensor, torch.Tensor]]]:
    """Head h of ``member`` as its layers' (weight (in, out), bias (out,)), h = 0 .. H - 1."""
    heads = []
    for head in range(ensemble.heads):
        index = member * ensemble.heads + head
        heads.append(
            [(layer.weight[index], layer.bias[index, 0]) for layer in ensemble.network.layers]
        )
    return heads


@torch.no_grad()
def target_q_values(
    reward_critic: BatchedQEnsemble,
    cost_critic: BatchedQEnsemble,
    groups: Sequence[tuple[torch.Tensor, torch.Tensor]],
    members: Sequence[int],
    *,
    cost_aggregation: str,
    activation: str,
    chunk_rows: int = _CHUNK_ROWS,
) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """min_i Q_r^i(s, clip(a_j)) and agg_i Q_c^i(s, clip(a_j)) of S actions per state, per member.

    ``groups`` holds (obs (K, N, obs_dim), actions (K, N, S, A)) pairs (their
    N and S may differ); for each, returns (q_reward, q_cost), both (K, N, S),
    for every member in ``members``; the other members' rows are zeros (a
    finished member's networks are skipped).
    """
    outputs = []
    for obs, actions in groups:
        members_count, states, samples, _ = actions.shape
        outputs.append(
            (
                obs.new_zeros(members_count, states, samples),
                obs.new_zeros(members_count, states, samples),
            )
        )
    obs_dim = groups[0][0].shape[-1]
    for member in members:
        clipped = [actions[member].clamp(-1.0, 1.0) for _, actions in groups]  # (N, S, A) each
        for critic, slot, aggregation in (
            (reward_critic, 0, "min"),
            (cost_critic, 1, cost_aggregation),
        ):
            heads = _member_networks(critic, member)
            for group, ((obs, _), member_actions) in enumerate(zip(groups, clipped)):
                values = [
                    _head_values(
                        layers, obs[member], member_actions, obs_dim, activation, chunk_rows
                    )
                    for layers in heads
                ]  # (N, S) each
                q = values[0]
                for other in values[1:]:
                    q = aggregate_twin(q, other, aggregation)
                outputs[group][slot][member] = q
    return outputs


def _head_values(
    layers: list[tuple[torch.Tensor, torch.Tensor]],
    obs: torch.Tensor,
    actions: torch.Tensor,
    obs_dim: int,
    activation: str,
    chunk_rows: int,
) -> torch.Tensor:
    """One Q network on (obs (N, obs_dim), actions (N, S, A) clipped) -> (N, S), in chunks.

    The first layer's obs part W_obs s + b is computed once per state and
    broadcast over its samples, so per pair only W_act clip(a) is a product.
    """
    states, samples, act_dim = actions.shape
    function = activation_function(activation)
    fused_relu = activation == "relu"
    first_weight, first_bias = layers[0]
    per_state = product_into(
        obs, first_weight[:obs_dim], obs.new_empty(obs.shape[0], first_weight.shape[1])
    ).add_(first_bias)  # (N, width) W_obs s + b
    action_weight = first_weight[obs_dim:]  # (A, width)
    flat_actions = actions.reshape(states * samples, act_dim)
    result = obs.new_empty(states, samples)
    flat_result = result.view(-1)
    states_per_chunk = max(1, chunk_rows // samples)
    rows_per_chunk = states_per_chunk * samples
    last = len(layers) - 1
    # Activation buffers reused by every chunk (written by out=), so they stay in cache.
    buffers = [obs.new_empty(rows_per_chunk, weight.shape[1]) for weight, _ in layers[:last]]
    output_weight = layers[last][0][:, 0]  # (width,)
    for chunk_actions, chunk_states, chunk_result in zip(
        flat_actions.split(rows_per_chunk),
        per_state.split(states_per_chunk),
        flat_result.split(rows_per_chunk),
    ):
        count = chunk_actions.shape[0]
        if last == 0:
            hidden = product_into(
                chunk_actions, action_weight, chunk_actions.new_empty(count, action_weight.shape[1])
            )
            hidden.view(chunk_states.shape[0], samples, -1).add_(chunk_states.unsqueeze(1))
            chunk_result.copy_(hidden[:, 0])
            continue
        out = buffers[0] if count == rows_per_chunk else buffers[0][:count]
        hidden = product_into(chunk_actions, action_weight, out)  # (rows, width) W_act clip(a)
        by_state = hidden.view(chunk_states.shape[0], samples, -1)
        if fused_relu:  # one pass instead of an add and a ReLU
            _add_relu_(by_state, chunk_states.unsqueeze(1))
        else:
            hidden = function(by_state.add_(chunk_states.unsqueeze(1)).view_as(hidden))
        for index in range(1, last):
            weight, bias = layers[index]
            out = buffers[index] if count == rows_per_chunk else buffers[index][:count]
            hidden = product_into(hidden, weight, out)
            hidden = _add_relu_(hidden, bias) if fused_relu else function(hidden.add_(bias))
        # the output layer without its bias (a matrix-vector product, faster than
        # addmv here); the bias is added once, below
        product_into(hidden, output_weight, chunk_result)
    if last > 0:
        result.add_(layers[last][1])
    return result


# ---------------------------------------------------------------------------
# The learner
# ---------------------------------------------------------------------------

# What update() reports per member, in this order.
CVPO_DIAGNOSTICS = (
    "critic_loss",
    "cost_critic_loss",
    "q_mean",
    "q_cost_mean",
    "eta",
    "lam",
    "lam_at_clip",
    "dual_iterations",
    "e_step_kl",
    "weights_entropy",
    "weighted_q_cost",
    "q_cost_limit",
    "actor_loss",
    "weighted_log_likelihood",
    "kl_mean",
    "kl_cov",
    "alpha_mu",
    "alpha_sigma",
    "policy_std",
)


def zero_gradients(parameters: Sequence[torch.Tensor]) -> None:
    """Zero the gradients in place, in one fused call (``zero_grad(set_to_none=False)``
    without its per-group walk)."""
    gradients = [parameter.grad for parameter in parameters if parameter.grad is not None]
    if gradients:
        torch._foreach_zero_(gradients)


def m_step_iterations(
    actor: BatchedCholeskyGaussianActor,
    optimizer: torch.optim.Optimizer,
    obs: torch.Tensor,
    old: OldPolicyTerms,
    alpha_mu: torch.Tensor,
    alpha_sigma: torch.Tensor,
    config: CVPOConfig,
    active: Sequence[int],
) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
    """(4.6g-j) ``config.m_step_iterations`` steps of (4.6j) then (4.6i) on one batch.

    ``obs`` (K, B, obs_dim), ``old`` the E-step's :class:`OldPolicyTerms`;
    ``alpha_mu``, ``alpha_sigma`` (K,) float64. Updates ``actor`` in place;
    returns the new multipliers and (K,) diagnostics, the KLs measured after
    the last step. Raises ``FloatingPointError`` if an ``active`` member's KLs
    were not finite at some iteration (checked once, after the iterations; a
    finished member's slot may go non-finite, its results are discarded).
    """
    parameters = [parameter for group in optimizer.param_groups for parameter in group["params"]]
    measured = []
    for _ in range(config.m_step_iterations):
        terms = m_step_terms(old, actor.entries(obs))
        # (4.6j) on the KLs at the current parameters, then (4.6i) with the new alphas
        kl_mean, kl_cov = terms.kl_mean.detach(), terms.kl_cov.detach()
        measured.append(kl_mean + kl_cov)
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
            alpha_mu=alpha_mu.float(),
            alpha_sigma=alpha_sigma.float(),
            kl_mean_bound=config.kl_mean,
            kl_cov_bound=config.kl_cov,
        )  # (K,)
        zero_gradients(parameters)
        loss.sum().backward()
        optimizer.step()
    finite = torch.stack(measured).isfinite().all(dim=0)  # (K,)
    if not bool(finite[list(active)].all()):
        bad = [k for k in active if not bool(finite[k])]
        raise FloatingPointError(f"CVPO's M-step KLs are not finite for members {bad}")
    with torch.no_grad():
        new = actor.entries(obs)
        after = m_step_terms(old, new)
        # sqrt(diag(L L^T)): the norms of L's rows, (A, K, B)
        stds = new.scale_tril.pow(2).sum(dim=1).sqrt()
    diagnostics = {
        "actor_loss": loss.detach(),
        "weighted_log_likelihood": terms.weighted_log_likelihood.detach(),
        "kl_mean": after.kl_mean,
        "kl_cov": after.kl_cov,
        "alpha_mu": alpha_mu,
        "alpha_sigma": alpha_sigma,
        # Each member's (A, B) block contiguous, so its sum's order does not depend on K.
        "policy_std": stds.transpose(0, 1).reshape(stds.shape[1], -1).mean(dim=-1),
    }
    return alpha_mu, alpha_sigma, diagnostics


class CVPOLearner:
    """K CVPO learners (SPEC 4.6) as one ensemble: networks, optimisers, duals, the update.

    Member k's actor, reward twin and cost twin are initialised, in that order,
    under ``network_seeds[k]``; it draws its update noise from
    ``update_generators[k]``.
    """

    def __init__(
        self,
        *,
        obs_dim: int,
        act_dim: int,
        config: CVPOConfig,
        q_cost_limit: float,
        network_seeds: Sequence[int],
        update_generators: Sequence[torch.Generator],
    ) -> None:
        if len(network_seeds) != len(update_generators) or not network_seeds:
            raise SuiteError("a learner needs one network seed and one generator per member")
        self.config = config
        self.obs_dim = int(obs_dim)
        self.act_dim = int(act_dim)
        # Each member's limit, set before every update by CVPO from its own episodes.
        self.q_cost_limits = [float(q_cost_limit)] * len(network_seeds)
        self.members = len(network_seeds)
        self.update_generators = list(update_generators)

        def build() -> tuple[CholeskyGaussianActor, TwinQ, TwinQ]:
            # The construction order: the actor, the reward twin, the cost twin.
            actor = CholeskyGaussianActor(
                obs_dim, act_dim, config.actor_hidden, config.activation, config.min_std
            )
            critic = TwinQ(obs_dim, act_dim, config.critic_hidden, config.activation)
            cost_critic = TwinQ(obs_dim, act_dim, config.critic_hidden, config.activation)
            return actor, critic, cost_critic

        built = build_members(network_seeds, build)
        self.actor = BatchedCholeskyGaussianActor.from_actors([member[0] for member in built])
        self.critic = BatchedQEnsemble.from_twin_qs(
            [[member[1]] for member in built],
            obs_dim=obs_dim,
            act_dim=act_dim,
            activation=config.activation,
        )
        self.cost_critic = BatchedQEnsemble.from_twin_qs(
            [[member[2]] for member in built],
            obs_dim=obs_dim,
            act_dim=act_dim,
            activation=config.activation,
        )
        self.actor_target = target_copy(self.actor)  # pi_old
        self.critic_target = target_copy(self.critic)
        self.cost_critic_target = target_copy(self.cost_critic)
        # Each network one flat buffer (algos.common.flat): one fused Adam call per
        # network, one zeroing and one target lerp per network and step. Adam is
        # elementwise, so over the stacked members it is K independent Adams.
        self._actor_flat = FlatParameters(self.actor.parameters())
        self._critic_flat = FlatParameters(self.critic.parameters())
        self._cost_critic_flat = FlatParameters(self.cost_critic.parameters())
        self._target_pairs = [
            (FlatParameters(target.parameters(), gradients=False), source)
            for target, source in (
                (self.critic_target, self._critic_flat),
                (self.cost_critic_target, self._cost_critic_flat),
                (self.actor_target, self._actor_flat),
            )
        ]
        self.actor_optimizer = flat_adam((self._actor_flat, config.actor_lr))
        # Both critics in one Adam, a group each (their own learning rates).
        self.critic_optimizer = flat_adam(
            (self._critic_flat, config.critic_lr), (self._cost_critic_flat, config.cost_critic_lr)
        )
        # (4.6e) duals per member, warm-started from update to update.
        self.eta = [float(config.initial_eta)] * self.members
        self.lam = [float(config.initial_lam)] * self.members
        # (4.6j) multipliers per member, float64, carried across updates.
        self.alpha_mu = torch.zeros(self.members, dtype=torch.float64)
        self.alpha_sigma = torch.zeros(self.members, dtype=torch.float64)

    @classmethod
    def from_rngs(
        cls,
        *,
        obs_dim: int,
        act_dim: int,
        config: CVPOConfig,
        q_cost_limit: float,
        rngs: Sequence[np.random.Generator],
    ) -> tuple[CVPOLearner, list[MemberStreams]]:
        """A learner whose member k is built from ``rngs[k]``, and the members' streams."""
        streams = [member_streams(rng) for rng in rngs]
        learner = cls(
            obs_dim=obs_dim,
            act_dim=act_dim,
            config=config,
            q_cost_limit=q_cost_limit,
            network_seeds=[stream.network_seed for stream in streams],
            update_generators=[stream.update_generator for stream in streams],
        )
        return learner, streams

    def _noise(self, active: Sequence[int]) -> tuple[torch.Tensor, torch.Tensor]:
        """(K, B, S', A) and (K, B, S, A): each active member's draws from its update
        generator, next actions first, then the E-step's actions; zeros elsewhere."""
        config = self.config
        shape_next = (config.batch_size, config.next_action_samples, self.act_dim)
        shape_e = (config.batch_size, config.action_samples, self.act_dim)
        noise_next = torch.zeros(self.members, *shape_next)
        noise_e = torch.zeros(self.members, *shape_e)
        for k in active:
            generator = self.update_generators[k]
            torch.randn(shape_next, generator=generator, out=noise_next[k])
            torch.randn(shape_e, generator=generator, out=noise_e[k])
        return noise_next, noise_e

    def _solve_duals(
        self, q_reward: torch.Tensor, q_cost: torch.Tensor, active: Sequence[int]
    ) -> torch.Tensor:
        """(4.6e) each active member's dual from its warm start; its iteration counts (K,)."""
        config = self.config
        q_reward_numpy, q_cost_numpy = q_reward.numpy(), q_cost.numpy()
        iterations = torch.zeros(self.members, dtype=torch.float64)
        for k in active:
            dual = solve_e_step_dual(
                q_reward_numpy[k],
                q_cost_numpy[k],
                epsilon=config.epsilon,
                q_cost_limit=self.q_cost_limits[k],
                lam_max=config.lam_max,
                initial_eta=self.eta[k],
                initial_lam=self.lam[k],
                eta_bounds=(config.eta_min, config.eta_max),
                method=config.dual_method,
                max_iterations=config.dual_max_iterations,
                tolerance=config.dual_tolerance,
            )
            self.eta[k], self.lam[k] = dual.eta, dual.lam
            iterations[k] = dual.iterations
        return iterations

    def update_step(self, batch: MemberBatch, active: Sequence[int]) -> torch.Tensor:
        """One update of every member; the diagnostics, (len(CVPO_DIAGNOSTICS), K) float64.

        Only the ``active`` members draw noise, solve their duals and have their
        target-critic values computed; the other slots compute on (discarded).
        """
        config = self.config
        noise_next, noise_e = self._noise(active)
        batch_size = config.batch_size

        # pi_old on s' and s at once, its samples, and the target critics on all of them
        # (before the critic step, which does not change pi_old or the targets).
        with torch.no_grad():
            policy_old = self.actor_target.entries(
                torch.cat([batch.next_obs, batch.obs], dim=1)
            )  # entry-major, over 2B states
            old = policy_old.narrow(batch_size, batch_size)  # pi_old at s
            next_actions = torch.stack(
                sample_entries(policy_old.narrow(0, batch_size), noise_next), dim=-1
            )  # (K, B, S', A)
            action_entries = sample_entries(old, noise_e)  # A entries, each (K, B, S)
            actions = torch.stack(action_entries, dim=-1)  # (K, B, S, A)
            (next_q_reward, next_q_cost), (q_reward, q_cost) = target_q_values(
                self.critic_target,
                self.cost_critic_target,
                [(batch.next_obs, next_actions), (batch.obs, actions)],
                active,
                cost_aggregation=config.cost_aggregation,
                activation=config.activation,
            )
            # (4.6a-b)
            target_reward, target_cost = critic_targets(
                batch.reward, batch.cost, batch.done, next_q_reward, next_q_cost, gamma=config.gamma
            )  # (K, B) each

        # (4.6c) both critics: disjoint graphs, so one backward gives each its own gradients
        q = self.critic(batch.obs, batch.action)  # (K, 2, B)
        cost_q = self.cost_critic(batch.obs, batch.action)  # (K, 2, B)
        loss_critic = twin_critic_loss(q, target_reward)  # (K,)
        loss_cost_critic = twin_critic_loss(cost_q, target_cost)  # (K,)
        self._critic_flat.zero_grad()
        self._cost_critic_flat.zero_grad()
        (loss_critic.sum() + loss_cost_critic.sum()).backward()
        self.critic_optimizer.step()

        # (4.6d-f) E-step
        iterations = self._solve_duals(q_reward, q_cost, active)
        eta = torch.tensor(self.eta, dtype=torch.float64)  # (K,)
        lam = torch.tensor(self.lam, dtype=torch.float64)  # (K,)
        weights = e_step_weights(
            q_reward, q_cost, eta.float()[:, None, None], lam.float()[:, None, None]
        )  # (K, B, S)

        # (4.6g-j) M-step
        with torch.no_grad():
            old_terms = OldPolicyTerms.of(weights, torch.stack(action_entries), old)
        self.alpha_mu, self.alpha_sigma, m_step = m_step_iterations(
            self.actor,
            self.actor_optimizer,
            batch.obs,
            old_terms,
            self.alpha_mu,
            self.alpha_sigma,
            config,
            active,
        )

        # (4.6k) targets: both critics' and pi_old
        for target, source in self._target_pairs:
            flat_polyak_(target, source, config.tau)

        with torch.no_grad():
            e_step = {
                "critic_loss": loss_critic.detach(),
                "cost_critic_loss": loss_cost_critic.detach(),
                "q_mean": q.detach().mean(dim=(1, 2)),
                "q_cost_mean": cost_q.detach().mean(dim=(1, 2)),
                "eta": eta,
                "lam": lam,
                # 1.0 where lam sits at its cap (the board's time at the clip)
                "lam_at_clip": (lam >= config.lam_max).to(torch.float64),
                "dual_iterations": iterations,
                "e_step_kl": weights_kl_to_uniform(weights).mean(dim=-1),
                "weights_entropy": weights_entropy(weights).mean(dim=-1),
                "weighted_q_cost": (weights * q_cost).sum(dim=-1).mean(dim=-1),
                "q_cost_limit": torch.tensor(self.q_cost_limits, dtype=torch.float64),
            }
            values = {**e_step, **m_step}
            return torch.stack([values[key].double() for key in CVPO_DIAGNOSTICS])


# ---------------------------------------------------------------------------
# The algorithm (suite.types.SeedBatchedAlgorithm)
# ---------------------------------------------------------------------------


class CVPO(LockstepMembers):
    """K seeds of CVPO (SPEC 4.6) in lockstep: :class:`CVPOLearner` plus, per member,
    acting, replay and the update schedule (:class:`LockstepMembers`).

    Member k draws its streams from ``rngs[k]`` (:func:`member_streams`: the network
    seed, the action-noise, update-noise and replay-sampling streams), takes its
    warm-up actions from it, its action noise from its own generator, and samples
    its own :class:`ReplayBuffer` with its own stream; the update schedule
    (:func:`gradient_steps_due`) is counted per member. A finished member's slot
    goes on computing on a mini-batch of zeros with zero noise, its dual not solved
    and its target-critic values zeros; all of it is discarded.
    """

    Config = CVPOConfig
    policy_class = CholeskyActorPolicy

    def __init__(
        self,
        *,
        observation_space: gym.Space,
        action_space: gym.Space,
        task: TaskSpec,
        config: CVPOConfig,
        rngs: Sequence[np.random.Generator],
    ) -> None:
        if not isinstance(observation_space, gym.spaces.Box):
            raise SuiteError(f"CVPO needs a Box observation space, got {observation_space!r}")
        rngs = list(rngs)
        if not rngs:
            raise SuiteError("CVPO needs at least one member rng")
        self.config = config
        self.task = task
        self.action_scale = ActionScale.from_space(action_space)
        self.obs_dim = int(np.prod(observation_space.shape))
        self.act_dim = self.action_scale.act_dim
        self.q_cost_limit = q_cost_limit_for(config, task)
        self.learner, streams = CVPOLearner.from_rngs(
            obs_dim=self.obs_dim,
            act_dim=self.act_dim,
            config=config,
            q_cost_limit=self.q_cost_limit,
            rngs=rngs,
        )
        self.member_states = [
            Member(rng, stream, ReplayBuffer(self.obs_dim, self.act_dim, config.buffer_capacity))
            for rng, stream in zip(rngs, streams)
        ]
        self.stacked_batch = StackedBatch(len(rngs), config.batch_size, self.obs_dim, self.act_dim)

    # -- the SeedBatchedAlgorithm protocol (the rest: LockstepMembers) ---------------

    def sample_units(self, obs: torch.Tensor, learning: list[int]) -> np.ndarray:
        """(K, 1, obs_dim) -> (K, act_dim): clip(a), a ~ pi(.|s) with each member's noise."""
        noise = self.action_noise(learning, (1, 1, self.act_dim))
        with torch.inference_mode():
            mean, scale_tril = self.learner.actor(obs)  # (K, 1, A), (K, 1, A, A)
            action = sample_actions(mean, scale_tril, noise)  # (K, 1, 1, A)
        return action[:, 0, 0].clamp(-1.0, 1.0).numpy()

    def update(self, active: Sequence[int]) -> list[dict[str, float]]:
        """The updates due, for every active member at once; each member's mean diagnostics."""
        reports: list[dict[str, float]] = [{} for _ in range(self.members)]
        active = list(active)
        steps = self.take_due_steps(active)
        if steps == 0 or not self.can_learn(active):
            return reports
        totals = torch.zeros(len(CVPO_DIAGNOSTICS), self.members, dtype=torch.float64)
        for k in active:
            self.learner.q_cost_limits[k] = q_cost_limit_for(
                self.config, self.task, self.member_states[k].recent_episodes
            )
        for _ in range(steps):
            batch = self.stacked_batch.draw(self.member_states, active)
            totals += self.learner.update_step(batch, active)
            for k in active:
                self.member_states[k].gradient_updates += 1
        means = (totals / steps).tolist()
        for k in active:
            reports[k] = {key: means[index][k] for index, key in enumerate(CVPO_DIAGNOSTICS)}
        return reports

    # -- checkpoints -------------------------------------------------------------

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue every member identically, as a deep copy.

        Holds only tensors, plain containers and numbers (``torch.load(...,
        weights_only=True)`` reads it). A finished member's slot computes on
        zeros, which need no saving.
        """
        learner = self.learner
        members = self.members_state()
        for k, member in enumerate(members):
            member["duals"] = {"eta": learner.eta[k], "lam": learner.lam[k]}
        return copy.deepcopy(
            {
                "actor": learner.actor.state_dict(),
                "actor_target": learner.actor_target.state_dict(),
                "critic": learner.critic.state_dict(),
                "critic_target": learner.critic_target.state_dict(),
                "cost_critic": learner.cost_critic.state_dict(),
                "cost_critic_target": learner.cost_critic_target.state_dict(),
                "actor_optimizer": learner.actor_optimizer.state_dict(),
                "critic_optimizer": learner.critic_optimizer.state_dict(),
                "alpha_mu": learner.alpha_mu,
                "alpha_sigma": learner.alpha_sigma,
                "members": members,
            }
        )

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a state from :meth:`state_dict` (same spaces, config and members)."""
        self.load_members_state(state["members"])
        learner = self.learner
        learner.actor.load_state_dict(state["actor"])
        learner.actor_target.load_state_dict(state["actor_target"])
        learner.critic.load_state_dict(state["critic"])
        learner.critic_target.load_state_dict(state["critic_target"])
        learner.cost_critic.load_state_dict(state["cost_critic"])
        learner.cost_critic_target.load_state_dict(state["cost_critic_target"])
        learner.actor_optimizer.load_state_dict(state["actor_optimizer"])
        learner.critic_optimizer.load_state_dict(state["critic_optimizer"])
        learner.alpha_mu = state["alpha_mu"].clone().to(torch.float64)
        learner.alpha_sigma = state["alpha_sigma"].clone().to(torch.float64)
        for k, saved in enumerate(state["members"]):
            learner.eta[k] = float(saved["duals"]["eta"])
            learner.lam[k] = float(saved["duals"]["lam"])
