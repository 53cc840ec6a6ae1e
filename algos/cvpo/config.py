"""CVPO's settings (:class:`CVPOConfig`) and the E-step's cost limit q_c_limit from a task's budget.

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
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from algos.common.buffers import DEFAULT_CAPACITY
from algos.common.networks import check_activation
from algos.common.sac_family import TWIN_AGGREGATIONS
from suite.types import TaskSpec

COST_AGGREGATIONS = TWIN_AGGREGATIONS
COST_VALUE_HORIZONS = ("episode", "infinite")
DUAL_METHODS = ("SLSQP", "L-BFGS-B")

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
    """The E-step's Q_c limit for ``task`` (see the module docstring), from a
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
