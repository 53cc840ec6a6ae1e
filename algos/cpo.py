"""Constrained Policy Optimization (CPO), SPEC 4.5.

Achiam, Held, Tamar and Abbeel (2017), "Constrained Policy Optimization": a
trust-region policy step that keeps a cost constraint. The labels
(4.5a)-(4.5h) are ours, under SPEC section 4.5. One update per rollout of T
steps collected by pi_old; E is the mean over the rollout.

    (4.5a) advantages  A_r, R_r = GAE(r, V_r), A_c, R_c = GAE(c, V_c)
                       (algos.common.gae); A_r normalised to zero mean and
                       unit std, A_c only centred (its unit must stay that of
                       the cost, for (4.5c))
    (4.5b) surrogates  rho = pi_theta(a|s) / pi_old(a|s),
                       L_r(theta) = E[rho * A_r],  L_c(theta) = E[rho * A_c];
                       g = grad L_r, b = grad L_c at theta_old
    (4.5c) constraint  c = J_c(pi_old) - d per step, the unit of L_c: over the
                       episodes that finished in the rollout, the mean of
                       each one's cost / length against the mean of its
                       budget / length (task.episode_budget, SPEC 4.7;
                       0.30 per step in the study's form); a rollout in
                       which none finished uses its mean cost per step
                       against a full-length episode's budget per step
    (4.5d) trust       KL_bar(theta) = E_s[KL(pi_old(.|s) || pi_theta(.|s))] <= delta,
                       H = Hessian of KL_bar at theta_old (the Fisher matrix),
                       products H v by double backprop, with damping;
                       H^-1 g and H^-1 b by conjugate gradient
    (4.5e) the step    the linear-quadratic problem
                           max_x g.x  s.t.  c + b.x <= 0,  x.H x / 2 <= delta
                       solved through its dual (cpo_step below): with
                       q = g.H^-1 g, r = g.H^-1 b, s = b.H^-1 b,
                           x* = (H^-1 g - nu* H^-1 b) / lam*
                       or, when no x satisfies both constraints, the
                       recovery step x = -sqrt(2 delta / s) H^-1 b that
                       lowers the cost as fast as the trust region allows
    (4.5f) nu cap      nu* <= nu_max = 10 (SPEC 4.5's "dual variable capped at 10")
    (4.5g) search      theta = theta_old + decay^k x for k = 0, 1, ...: the
                       first candidate with KL_bar <= max_kl_factor * delta,
                       L_c(theta) - L_c(theta_old) <= max(-c, 0) and
                       L_r(theta) >= L_r(theta_old) (the last only where
                       theta_old is feasible; for the recovery step the cost
                       surrogate must fall instead) is taken; none: no step
    (4.5h) values      V_r, V_c regressed on R_r, R_c by Adam on the MSE,
                       ``value_epochs`` passes of mini-batches

The dual of (4.5e), in the notation of Achiam et al.'s appendix with g the
gradient of the objective being *maximised* (their Theorem 2 is written for
minimisation, which flips the sign of r; the main text's nu* = (lam c - r)_+ / s
is that form, and carries over here as (lam c + r)_+ / s):

    max_{lam >= 0, nu >= 0}  -(q - 2 nu r + nu^2 s) / (2 lam) + nu c - lam delta

For fixed lam the best nu is nu(lam) = (lam c + r)_+ / s. Substituting it,
with A = q - r^2 / s >= 0 and B = 2 delta - c^2 / s,

    f_a(lam) = -(A / lam + B lam) / 2 + r c / s   on Lambda_a = {lam >= 0 : lam c + r > 0}
    f_b(lam) = -(q / lam + 2 delta lam) / 2      on Lambda_b = {lam >= 0 : lam c + r <= 0}

whose free maximisers sqrt(A / B) and sqrt(q / (2 delta)) are projected onto
their sets; lam* is the better of the two. The cases (ids as OmniSafe's):

    4  s ~ 0, c <= 0  the cost does not move locally: a pure TRPO step
    3  c < 0, B < 0   the constraint boundary lies outside the trust region:
                      all of it is feasible, a pure TRPO step,
                      x = sqrt(2 delta / q) H^-1 g (lam = sqrt(q / (2 delta)), nu = 0)
    2  c < 0, B >= 0  theta_old feasible, the boundary cuts the trust region: the dual
    1  c >= 0, B >= 0 theta_old infeasible, but part of the trust region is feasible: the dual
    0  c > 0, B < 0   no feasible point in the trust region: recovery
                      (with s ~ 0 as well there is no direction; no step)

Choices [ours] where the paper and SPEC leave room:

- c is the per-step cost rate, not the episode cost: b is the gradient of a
  per-step mean, so c must be per step for c + b.x to be one quantity (the
  choice that matters: OmniSafe divides the episode-cost excess by the
  episode length, Ray et al. multiply the cost surrogate by it). The rate
  is that of the rollout's finished episodes against their budgets (4.5c).
- the cap nu_max acts on the dual solution of cases 1 and 2 (there nu* =
  (lam c + r) / s blows up when s is small); a capped nu gives a step that
  may break the linearised constraint, which the line search then checks.
  The recovery step's nu = sqrt(2 delta / s) is a step length, not capped.
- the line search accepts KL_bar <= 1.5 delta (OmniSafe's tolerance; the
  quadratic model of the KL is only accurate to third order; 1.0 is
  Achiam et al.'s strict check), backtracks by 0.8 up to 15 times.
- the Fisher matrix uses every state of the rollout, damping 0.1, 10 CG
  iterations (Spinning Up's and OmniSafe's settings).

The maths is in module-level pure functions (:func:`cpo_step`,
:func:`backtracking_line_search`, :func:`surrogate`) so each case can be
tested on constructed inputs.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import torch
from torch.nn import functional as F

from algos.common.conjugate_gradient import (
    conjugate_gradient,
    fisher_vector_product,
    flat_gradient,
    flat_parameters,
    set_flat_parameters,
)
from algos.common.flat import flat_step
from algos.common.lagrange import constraint_measure
from algos.common.networks import check_activation
from algos.common.on_policy import OnPolicyActorCritic
from algos.common.policies import DEFAULT_LOG_STD_INIT, policy_kl
from algos.common.rollout_buffer import (
    RolloutData,
    center,
    minibatch_indices,
    normalize,
)

# s (and q) at or below this count as zero: no direction to follow.
_TINY = 1e-12

# ---------------------------------------------------------------------------
# The step (pure maths)
# ---------------------------------------------------------------------------


class CPOCase(enum.IntEnum):
    """The cases of the CPO step (4.5e), numbered as in OmniSafe."""

    INFEASIBLE_RECOVERY = 0  # c > 0 and no feasible point in the trust region
    INFEASIBLE_DUAL = 1  # c >= 0, but part of the trust region is feasible
    FEASIBLE_DUAL = 2  # c < 0 and the constraint boundary cuts the trust region
    FEASIBLE_TRPO = 3  # c < 0 and the whole trust region is feasible
    NO_COST_GRADIENT = 4  # s ~ 0 and c <= 0: the constraint cannot bind


class CPOStep(NamedTuple):
    """The solution of (4.5e): the full step x (P,), its case, and the dual variables."""

    direction: torch.Tensor
    case: CPOCase
    lam: float
    nu: float


def _dual_value(numerator: float, lam: float, slope: float, constant: float) -> float:
    """-(numerator / lam + slope * lam) / 2 + constant, with its limits at lam = 0 and inf."""
    if lam == 0.0:
        return -math.inf if numerator > 0 else constant
    if math.isinf(lam):
        return -math.inf if slope > 0 else constant
    return -0.5 * (numerator / lam + slope * lam) + constant


def _project(value: float, low: float, high: float) -> float:
    return min(max(value, low), high)


def cpo_step(
    g: torch.Tensor,
    b: torch.Tensor,
    inverse_fisher_g: torch.Tensor,
    inverse_fisher_b: torch.Tensor,
    c: float,
    delta: float,
    *,
    nu_max: float = 10.0,
) -> CPOStep:
    """(4.5e, 4.5f) the CPO step for max g.x s.t. c + b.x <= 0, x.H x / 2 <= delta.

    ``g`` and ``b`` (P,) are the gradients of the reward and cost surrogates,
    ``inverse_fisher_g`` = H^-1 g and ``inverse_fisher_b`` = H^-1 b (P,), ``c``
    the constraint value (> 0: violated), ``delta`` the KL bound. The scalar
    algebra runs in float64; the direction has the dtype of ``g``.
    """
    if not delta > 0:
        raise ValueError(f"the trust-region size delta must be positive, got {delta}")
    c = float(c)
    q = float(torch.dot(g.double(), inverse_fisher_g.double()))
    r = float(torch.dot(g.double(), inverse_fisher_b.double()))
    s = float(torch.dot(b.double(), inverse_fisher_b.double()))
    x_g = inverse_fisher_g.double()
    x_b = inverse_fisher_b.double()

    def result(direction: torch.Tensor, case: CPOCase, lam: float, nu: float) -> CPOStep:
        return CPOStep(direction.to(g.dtype), case, float(lam), float(nu))

    def trpo(case: CPOCase) -> CPOStep:
        if q <= _TINY:
            return result(torch.zeros_like(x_g), case, 0.0, 0.0)
        lam = math.sqrt(q / (2.0 * delta))
        return result(x_g / lam, case, lam, 0.0)

    def recovery() -> CPOStep:
        if s <= _TINY:
            return result(torch.zeros_like(x_b), CPOCase.INFEASIBLE_RECOVERY, 0.0, 0.0)
        nu = math.sqrt(2.0 * delta / s)
        return result(-nu * x_b, CPOCase.INFEASIBLE_RECOVERY, 0.0, nu)

    if s <= _TINY:
        return trpo(CPOCase.NO_COST_GRADIENT) if c <= 0 else recovery()
    a_term = max(q - r * r / s, 0.0)  # A >= 0 by Cauchy-Schwarz in the H^-1 inner product
    b_term = 2.0 * delta - c * c / s  # B
    if c < 0 and b_term < 0:
        return trpo(CPOCase.FEASIBLE_TRPO)
    if c > 0 and b_term < 0:
        return recovery()
    case = CPOCase.FEASIBLE_DUAL if c < 0 else CPOCase.INFEASIBLE_DUAL

    # Lambda_a = {lam >= 0 : lam c + r > 0} and Lambda_b = {lam >= 0 : lam c + r <= 0},
    # as closed intervals (None: empty); f_a and f_b agree on the shared border.
    interval_a: tuple[float, float] | None
    interval_b: tuple[float, float] | None
    if c < 0:
        border = -r / c
        interval_a = (0.0, border) if border > 0 else None
        interval_b = (max(border, 0.0), math.inf)
    elif c > 0:
        border = -r / c
        interval_a = (max(border, 0.0), math.inf)
        interval_b = (0.0, border) if border > 0 else None
    else:  # c == 0: lam c + r = r for every lam
        interval_a = (0.0, math.inf) if r > 0 else None
        interval_b = None if r > 0 else (0.0, math.inf)

    value_a = value_b = -math.inf
    lam_a = lam_b = 0.0
    if interval_a is not None:
        free = math.sqrt(a_term / b_term) if b_term > 0 else (math.inf if a_term > 0 else 0.0)
        lam_a = _project(free, *interval_a)
        value_a = _dual_value(a_term, lam_a, b_term, r * c / s)
    if interval_b is not None:
        lam_b = _project(math.sqrt(q / (2.0 * delta)), *interval_b)
        value_b = _dual_value(q, lam_b, 2.0 * delta, 0.0)
    if value_a == value_b == -math.inf:
        return recovery()  # degenerate (B = 0 exactly): fall back to lowering the cost
    lam = lam_a if value_a >= value_b else lam_b
    nu = min(max(lam * c + r, 0.0) / s, nu_max)  # (4.5f)
    lam = max(lam, _TINY)  # lam = 0 only when A = 0 (g parallel to b); keep it finite
    return result((x_g - nu * x_b) / lam, case, lam, nu)


class LineSearchResult(NamedTuple):
    """The accepted step (zeros if none), and what the search measured there."""

    step: torch.Tensor  # (P,) decay^k x, or zeros
    accepted: bool
    steps: int  # 1-based index of the accepted candidate; 0 when none was accepted
    kl: float
    surrogate_improvement: float  # L_r(new) - L_r(old)
    cost_change: float  # L_c(new) - L_c(old)


# step -> (KL_bar, L_r(new) - L_r(old), L_c(new) - L_c(old)), evaluated at theta_old + step.
StepEvaluation = Callable[[torch.Tensor], tuple[float, float, float]]


def backtracking_line_search(
    direction: torch.Tensor,
    evaluate: StepEvaluation,
    *,
    case: CPOCase,
    c: float,
    max_kl: float,
    decay: float = 0.8,
    max_steps: int = 15,
) -> LineSearchResult:
    """(4.5g) the first of direction, decay * direction, ... that passes every check.

    A candidate passes when its KL_bar <= ``max_kl``, and
    - recovery (case 0): the cost surrogate falls;
    - otherwise: L_c rises by at most max(-c, 0) (the linearised constraint
      with theta_old's slack, or no rise at all where theta_old is
      infeasible), and where theta_old is feasible (cases 2-4) L_r does not fall.
    """
    if not 0.0 < decay < 1.0:
        raise ValueError(f"the backtracking decay must be in (0, 1), got {decay}")
    fraction = 1.0
    for index in range(max_steps):
        step = fraction * direction
        kl, improvement, cost_change = evaluate(step)
        fraction *= decay
        if not all(math.isfinite(value) for value in (kl, improvement, cost_change)):
            continue
        if kl > max_kl:
            continue
        if case == CPOCase.INFEASIBLE_RECOVERY:
            if not cost_change < 0.0:
                continue
        else:
            if cost_change > max(-c, 0.0):
                continue
            if case != CPOCase.INFEASIBLE_DUAL and improvement < 0.0:
                continue
        return LineSearchResult(step, True, index + 1, kl, improvement, cost_change)
    return LineSearchResult(torch.zeros_like(direction), False, 0, 0.0, 0.0, 0.0)


def surrogate(
    log_prob: torch.Tensor, old_log_prob: torch.Tensor, advantage: torch.Tensor
) -> torch.Tensor:
    """(4.5b) E[pi(a|s) / pi_old(a|s) * A]; inputs (T,)."""
    return (torch.exp(log_prob - old_log_prob) * advantage).mean()


# ---------------------------------------------------------------------------
# The algorithm
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class CPOConfig:
    """CPO settings; SPEC 4's shared defaults and SPEC 4.5 unless marked [ours]."""

    actor_hidden: tuple[int, ...] = (128, 128)  # policy mean MLP widths
    value_hidden: tuple[int, ...] = (64, 64)  # widths of each value network (V_r, V_c)
    activation: str = "tanh"  # hidden activation [ours, as TRPO/PPO set-ups]
    log_std_init: float = DEFAULT_LOG_STD_INIT  # initial log sigma of the policy [ours]
    value_lr: float = 3e-4  # Adam learning rate of each value network
    gamma: float = 0.99  # discount of reward and cost
    gae_lambda: float = 0.95  # GAE lambda, reward and cost [ours]
    rollout_length: int = 2048  # env steps per rollout (one update each) [ours]
    target_kl: float = 0.01  # the trust region delta (SPEC 4.5)
    nu_max: float = 10.0  # cap of the cost dual variable nu (SPEC 4.5)
    cg_iterations: int = 10  # conjugate-gradient iterations [ours, Spinning Up]
    cg_damping: float = 0.1  # Fisher damping [ours, Spinning Up / OmniSafe]
    line_search_steps: int = 15  # backtracking candidates [ours]
    line_search_decay: float = 0.8  # backtracking ratio [ours, OmniSafe]
    max_kl_factor: float = 1.5  # accept KL_bar <= this x target_kl [ours, OmniSafe; 1.0 strict]
    value_epochs: int = 10  # passes of value regression per rollout [ours]
    batch_size: int = 256  # value regression mini-batch (SPEC 4's batch)
    max_grad_norm: float = 0.5  # gradient-norm clip of the value networks [ours]

    def __post_init__(self) -> None:
        check_activation(self.activation)
        if not 0.0 <= self.gamma < 1.0:
            raise ValueError(f"gamma must be in [0, 1), got {self.gamma}")
        if not 0.0 <= self.gae_lambda <= 1.0:
            raise ValueError(f"gae_lambda must be in [0, 1], got {self.gae_lambda}")
        for name in ("value_lr", "target_kl", "nu_max", "max_grad_norm"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        for name in ("rollout_length", "cg_iterations", "line_search_steps", "value_epochs"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}")
        if self.batch_size < 1:
            raise ValueError(f"batch_size must be at least 1, got {self.batch_size}")
        if self.cg_damping < 0:
            raise ValueError(f"cg_damping must be >= 0, got {self.cg_damping}")
        if not 0.0 < self.line_search_decay < 1.0:
            raise ValueError(f"line_search_decay must be in (0, 1), got {self.line_search_decay}")
        if not self.max_kl_factor >= 1.0:
            raise ValueError(f"max_kl_factor must be >= 1, got {self.max_kl_factor}")
        if any(width < 1 for width in (*self.actor_hidden, *self.value_hidden)):
            raise ValueError("hidden widths must be positive")


class CPO(OnPolicyActorCritic):
    """Constrained Policy Optimization (SPEC 4.5), driven by :func:`suite.rollout.train`.
    The policy moves by the CPO step on its own parameter vector, so it has no optimiser;
    the value networks are fitted after that step (4.5h)."""

    Config = CPOConfig
    display_name = "CPO"
    twice_differentiable_policy = True  # the Fisher-vector products

    # -- the Algorithm protocol ------------------------------------------------

    def update(self) -> dict[str, float]:
        """Learn from the rollout once it is full (4.5a-h); its diagnostics, or {}."""
        if not self.collector.ready:
            return {}
        config = self.config
        data = self.collector.finish(gamma=config.gamma, gae_lambda=config.gae_lambda)  # (4.5a)
        diagnostics = self._policy_step(data)
        diagnostics.update(self._fit_values(data))  # (4.5h)
        mean_episode_cost = self.collector.mean_episode_cost()
        if mean_episode_cost is not None:
            diagnostics["mean_episode_cost"] = mean_episode_cost
        self.collector.reset()
        self.updates += 1
        return diagnostics

    # -- learning ----------------------------------------------------------------

    def _constraint_value(self, data: RolloutData) -> float:
        """(4.5c) c = J_c - d per step, on the rollout's finished episodes where it has any."""
        collector = self.collector
        if collector.episode_costs:
            cost, budget = constraint_measure(
                self.task, collector.episode_costs, collector.episode_lengths, unit="step"
            )
            return cost - budget
        steps = self.task.max_episode_steps
        return float(data.cost.mean()) - self.task.episode_budget(steps) / steps

    def _policy_step(self, data: RolloutData) -> dict[str, float]:
        config = self.config
        obs, action, old_log_prob = data.obs, data.action, data.log_prob  # (T, .), (T, A), (T,)
        advantage_reward = normalize(data.advantage_reward)  # (4.5a)
        advantage_cost = center(data.advantage_cost)
        c = self._constraint_value(data)  # (4.5c)
        parameters = list(self.policy.parameters())

        with torch.no_grad():
            old_mean, old_log_std = self.policy(obs)  # (T, A) each
        log_prob = self.policy.log_prob(obs, action)  # (T,)
        reward_surrogate = surrogate(log_prob, old_log_prob, advantage_reward)  # (4.5b)
        cost_surrogate = surrogate(log_prob, old_log_prob, advantage_cost)
        g = flat_gradient(reward_surrogate, parameters, retain_graph=True)  # (P,)
        b = flat_gradient(cost_surrogate, parameters)  # (P,)
        reward_before = float(reward_surrogate.item())
        cost_before = float(cost_surrogate.item())

        mean_kl = policy_kl(old_mean, old_log_std, self.policy, obs).mean()  # (4.5d)
        fisher = fisher_vector_product(mean_kl, parameters, damping=config.cg_damping)
        inverse_fisher_g = conjugate_gradient(fisher, g, iterations=config.cg_iterations)
        inverse_fisher_b = conjugate_gradient(fisher, b, iterations=config.cg_iterations)
        step = cpo_step(
            g, b, inverse_fisher_g, inverse_fisher_b, c, config.target_kl, nu_max=config.nu_max
        )  # (4.5e, 4.5f)

        theta_old = flat_parameters(self.policy)

        def evaluate(candidate: torch.Tensor) -> tuple[float, float, float]:
            set_flat_parameters(self.policy, theta_old + candidate)
            with torch.no_grad():
                new_log_prob = self.policy.log_prob(obs, action)
                kl = policy_kl(old_mean, old_log_std, self.policy, obs).mean()
                reward_after = surrogate(new_log_prob, old_log_prob, advantage_reward)
                cost_after = surrogate(new_log_prob, old_log_prob, advantage_cost)
            return (
                float(kl.item()),
                float(reward_after.item()) - reward_before,
                float(cost_after.item()) - cost_before,
            )

        search = backtracking_line_search(
            step.direction,
            evaluate,
            case=step.case,
            c=c,
            max_kl=config.max_kl_factor * config.target_kl,
            decay=config.line_search_decay,
            max_steps=config.line_search_steps,
        )  # (4.5g)
        set_flat_parameters(self.policy, theta_old + search.step)
        with torch.no_grad():
            entropy = float(self.policy.entropy(obs[:1]).item())
        return {
            "case": float(int(step.case)),
            "lam": step.lam,
            "nu": step.nu,
            "constraint_value": c,  # c of (4.5c): mean cost per step minus the limit
            "kl": search.kl,
            "surrogate_improvement": search.surrogate_improvement,
            "cost_surrogate_change": search.cost_change,
            "line_search_steps": float(search.steps),
            "step_accepted": float(search.accepted),
            "entropy": entropy,
        }

    def _fit_values(self, data: RolloutData) -> dict[str, float]:
        """(4.5h) regression of V_r and V_c on their TD(lambda) returns."""
        config = self.config
        totals = {"value_loss": 0.0, "cost_value_loss": 0.0}
        steps = 0
        for _ in range(config.value_epochs):
            for indices in minibatch_indices(len(data), config.batch_size, self._minibatch_rng):
                index = torch.from_numpy(indices)
                obs = data.obs[index]
                for name, network, flat, optimizer, target in (
                    ("value_loss", self.value_reward, self._value_reward_flat,
                     self.value_reward_optimizer, data.return_reward),
                    ("cost_value_loss", self.value_cost, self._value_cost_flat,
                     self.value_cost_optimizer, data.return_cost),
                ):
                    loss = F.mse_loss(network(obs), target[index])
                    flat_step(flat, optimizer, loss, max_grad_norm=config.max_grad_norm)
                    totals[name] += float(loss.item())
                steps += 1
        return {key: value / steps for key, value in totals.items()}
