"""DS-AHP-SAC, SPEC 4.2: safe SAC with a dual-stream Q-network and dynamic-AHP tiered replay.

The study's method ("An improved safe soft actor-critic path planning
algorithm ... based on a dual-stream Q-network and dynamic AHP"). SAC (SPEC
4.1, :mod:`algos.sac`) with four changes: a navigation stream and a safety
stream of twin critics, a curriculum weight lambda_t on the safety term of the
actor loss, and a replay of four tiers sampled by dynamic AHP weights. The
labels (4.2a)-(4.2j) are ours, under SPEC section 4.2; done = terminated (a
truncated step is bootstrapped through, in both streams), expectations are
batch means over a tiered mini-batch, a' ~ pi(.|s'), a~ ~ pi(.|s) reparameterised:

    (4.2a) navigation target  y_nav  = r + gamma (1 - done) (min_i Q_nav_targ^i(s', a') - alpha log pi(a'|s'))
    (4.2b) safety target      y_safe = c + gamma (1 - done) agg_i Q_safe_targ^i(s', a')      (no entropy term)
    (4.2c) critic loss        L_critic = sum_i MSE(Q_nav^i, y_nav) + sum_i MSE(Q_safe^i, y_safe)
    (4.2d) actor loss         L_actor = E[alpha log pi(a~|s) - min_i Q_nav^i(s, a~) + lambda_t agg_i Q_safe^i(s, a~)]
    (4.2e) temperature        (4.1d), H_target = -|A|
    (4.2f) targets            polyak, tau, for each stream's twin separately (4.1e)
    (4.2g) curriculum         lambda_t = lam_min up to T1, linear to lam_max at T2, then lam_max
                              (:func:`algos.common.schedules.curriculum_lambda`)
    (4.2h) criteria weights   beta1(p), beta3(p) linear in p, beta2 = 1 - beta1 - beta3
    (4.2i) tier weights       W = beta1 u1 + beta2 u2 + beta3 u3 (:mod:`algos.common.tiered_replay`)
    (4.2j) importance weights optional, off by default (see there)

agg is ``safety_aggregation``: "min" (the study's, the default: it
under-estimates cost, SPEC 4.2 keeps it), "mean" or "max" (the conservative
choice). The same switch serves the target (4.2b) and the actor (4.2d), so the
actor is scored by the statistic its critic was trained to estimate. With
importance weights on, each MSE of (4.2c) becomes E[w (Q - y)^2]; the actor loss
is never weighted. A transition's TD error for u2 is |delta_nav| + |delta_safe|,
each averaged over its twin critics, taken from the pre-update critics of (4.2c).

Progress p = episodes completed / ``task.episodes`` drives (4.2g) and (4.2h).
One gradient step does (4.2c) on both streams, then the EMA update of the
sampled tiers, then (4.2d) against the updated critics, then (4.2e), then
(4.2f). Steps start after the warm-up and come every ``update_every`` env steps,
as in SAC.

The ``no-ds`` ablation (``critic="single-stream-lagrangian"``) keeps the
tiered AHP replay and replaces the two streams by the critic of SPEC 4.3's
``sac-lag-single``: one twin Q on the penalised reward,

    (4.3-single) y = (r - lam c) + gamma (1 - done) (min_i Q_targ^i(s', a') - alpha log pi(a'|s'))
                 L_actor = E[alpha log pi(a~|s) - min_i Q^i(s, a~)]

with lam the Lagrange multiplier of :mod:`algos.common.lagrange` (lr 0.01,
clipped to [0, 1.5], limit ``task.cost_limit`` per step). **[ours]** Its
"average cost" is the cost rate (episode cost / length) of each finished
episode, one multiplier step per episode (``multiplier_cost="episode"``); the
alternative ``"batch"`` steps it after every gradient step on the mini-batch's
mean cost, which the AHP weights bias towards the costly tiers.
"""

from __future__ import annotations

import copy
import dataclasses
import itertools
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from algos.common.ahp import ahp_weights
from algos.common.buffers import Batch
from algos.common.lagrange import LagrangeMultiplier
from algos.common.networks import (
    LOG_STD_MAX,
    LOG_STD_MIN,
    ActionScale,
    SquashedGaussianActor,
    TwinQ,
    frozen_parameters,
    gradient_steps_due,
    optimizer_step,
    parameter_list,
    soft_update,
    target_copy,
)
from algos.common.schedules import (
    check_beta_schedule,
    check_curriculum,
    curriculum_lambda,
)
from algos.common.schedules import progress as training_progress
from algos.common.seeding import (
    derive_seed,
    load_streams_state,
    streams_state,
    torch_generator,
    torch_seeded,
)
from algos.common.tiered_replay import (
    REWARD_PERCENTILE,
    REWARD_WINDOW,
    TD_EMA_RATE,
    TIER_CAPACITY,
    TIER_NAMES,
    WEIGHT_INTERVAL,
    WEIGHTINGS,
    TieredReplay,
)
from algos.sac import (
    SACConfig,
    Temperature,
    actor_loss,
    bellman_target,
    critic_loss,
    soft_critic_target,
)
from suite.errors import SuiteError
from suite.types import EpisodeRecord, TaskSpec, Transition

SAFETY_AGGREGATIONS = ("min", "mean", "max")
CRITIC_MODES = ("dual-stream", "single-stream-lagrangian")
MULTIPLIER_COSTS = ("episode", "batch")

# SPEC 4.2: A_u1, rows and columns A, B, C, D (safety urgency of the tiers).
SPEC_COMPARISON_MATRIX: tuple[tuple[float, ...], ...] = (
    (1.0, 3.0, 1 / 5, 1 / 7),
    (1 / 3, 1.0, 1 / 7, 1 / 9),
    (5.0, 7.0, 1.0, 1 / 3),
    (7.0, 9.0, 3.0, 1.0),
)

# ---------------------------------------------------------------------------
# Loss maths (pure functions on tensors; shapes: B = batch size)
# ---------------------------------------------------------------------------


def aggregate_twin(q1: torch.Tensor, q2: torch.Tensor, aggregation: str) -> torch.Tensor:
    """min, mean or max of a twin pair elementwise; (B,) each, (B,) out."""
    if aggregation == "min":
        return torch.minimum(q1, q2)
    if aggregation == "mean":
        return 0.5 * (q1 + q2)
    if aggregation == "max":
        return torch.maximum(q1, q2)
    raise ValueError(f"unknown aggregation {aggregation!r}; choose one of {SAFETY_AGGREGATIONS}")


def navigation_target(
    reward: torch.Tensor,
    done: torch.Tensor,
    next_q1: torch.Tensor,
    next_q2: torch.Tensor,
    next_log_prob: torch.Tensor,
    *,
    gamma: float,
    alpha: float | torch.Tensor,
) -> torch.Tensor:
    """(4.2a) y_nav, SAC's soft clipped double-Q target (4.1a); all (B,). Call under no_grad."""
    return soft_critic_target(
        reward, done, next_q1, next_q2, next_log_prob, gamma=gamma, alpha=alpha
    )


def safety_target(
    cost: torch.Tensor,
    done: torch.Tensor,
    next_q1: torch.Tensor,
    next_q2: torch.Tensor,
    *,
    gamma: float,
    aggregation: str = "min",
) -> torch.Tensor:
    """(4.2b) y_safe = c + gamma (1 - done) agg(Q_safe_targ^1, Q_safe_targ^2)(s', a'); no entropy; (B,)."""
    return bellman_target(cost, done, aggregate_twin(next_q1, next_q2, aggregation), gamma=gamma)


def penalised_reward(reward: torch.Tensor, cost: torch.Tensor, lam: float) -> torch.Tensor:
    """(4.3-single) r - lam * c, (B,)."""
    return reward - lam * cost


def twin_mse(
    q1: torch.Tensor, q2: torch.Tensor, target: torch.Tensor, weights: torch.Tensor | None = None
) -> torch.Tensor:
    """MSE(Q^1, y) + MSE(Q^2, y), or with importance ``weights`` E[w (Q^1 - y)^2] + E[w (Q^2 - y)^2]; (B,) in."""
    if weights is None:
        return critic_loss(q1, q2, target)  # (4.1b)
    return (weights * (q1 - target).pow(2)).mean() + (weights * (q2 - target).pow(2)).mean()


def dual_stream_critic_loss(
    nav_q1: torch.Tensor,
    nav_q2: torch.Tensor,
    nav_target: torch.Tensor,
    safe_q1: torch.Tensor,
    safe_q2: torch.Tensor,
    safe_target: torch.Tensor,
    weights: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(4.2c) (L_critic, L_nav, L_safe) with L_critic = L_nav + L_safe; inputs (B,), targets detached."""
    nav_loss = twin_mse(nav_q1, nav_q2, nav_target, weights)
    safe_loss = twin_mse(safe_q1, safe_q2, safe_target, weights)
    return nav_loss + safe_loss, nav_loss, safe_loss


def dual_stream_actor_loss(
    log_prob: torch.Tensor,
    nav_q1: torch.Tensor,
    nav_q2: torch.Tensor,
    safe_q1: torch.Tensor,
    safe_q2: torch.Tensor,
    *,
    alpha: float | torch.Tensor,
    lam: float,
    aggregation: str = "min",
) -> torch.Tensor:
    """(4.2d) E[alpha log pi - min(Q_nav^1, Q_nav^2) + lam * agg(Q_safe^1, Q_safe^2)]; inputs (B,).

    Equals SAC's actor loss (4.1c) plus lam times the mean aggregated safety
    value, since the expectation is linear.
    """
    safety = aggregate_twin(safe_q1, safe_q2, aggregation)  # (B,)
    return actor_loss(log_prob, nav_q1, nav_q2, alpha) + lam * safety.mean()


def absolute_td_error(q1: torch.Tensor, q2: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """|delta| averaged over a twin pair: (|Q^1 - y| + |Q^2 - y|) / 2, (B,), detached."""
    return 0.5 * ((q1 - target).abs() + (q2 - target).abs()).detach()


@dataclass(frozen=True)
class CriticLosses:
    """The critic losses of one mini-batch and what the replay and the diagnostics need."""

    total: torch.Tensor  # () L_critic, (4.2c) or (4.3-single)
    navigation: torch.Tensor  # () L_nav (the single stream's loss in no-ds)
    safety: torch.Tensor | None  # () L_safe; None in no-ds
    td_error: np.ndarray  # (B,) |delta_nav| + |delta_safe| (|delta| in no-ds), for u2
    q_nav_mean: float
    q_safe_mean: float | None


# ---------------------------------------------------------------------------
# Config
# ---------------------------------------------------------------------------

# The fields DS-AHP-SAC shares with SAC (all but SAC's single replay capacity);
# they are checked by SACConfig's own rules, so the rules live in one place.
_SAC_FIELDS = tuple(
    field.name for field in dataclasses.fields(SACConfig) if field.name != "buffer_capacity"
)


@dataclass(frozen=True)
class DSAHPSACConfig:
    """DS-AHP-SAC settings. Defaults: SPEC 4's shared defaults and SPEC 4.2, unless marked [ours].

    Variants are overrides of these fields: ``no-ds`` is
    ``critic="single-stream-lagrangian"``, ``no-ahp`` is
    ``replay_weighting="uniform-tiers"``, ``static-ahp`` is ``static_criteria=True``.
    """

    # -- the SAC family (SPEC 4, shared defaults; same meaning as in SACConfig) --
    actor_hidden: tuple[int, ...] = (128, 128)  # actor MLP widths
    critic_hidden: tuple[int, ...] = (64, 64)  # each of the four Q networks' MLP widths
    activation: str = "relu"  # hidden activation of every MLP [ours]
    actor_lr: float = 3e-4
    critic_lr: float = 3e-4  # Adam learning rate of both critic streams
    alpha_lr: float = 3e-4
    gamma: float = 0.99  # discount, of both streams
    tau: float = 0.005  # polyak rate of both streams' targets (4.2f)
    batch_size: int = 256
    warmup_steps: int = 1000  # env steps of uniform random actions before learning
    update_every: int = 4  # env steps between gradient updates after the warm-up
    gradient_steps: int = 1  # gradient steps each time an update is due [ours]
    autotune_alpha: bool = True  # (4.2e); False holds alpha at initial_alpha
    initial_alpha: float = 1.0  # [ours, as SAC]
    target_entropy: float | None = None  # None means -|A|
    log_std_min: float = LOG_STD_MIN  # [ours]
    log_std_max: float = LOG_STD_MAX

    # -- the critic (4.2a-d) --
    critic: str = "dual-stream"  # "dual-stream" | "single-stream-lagrangian" (no-ds)
    safety_aggregation: str = "min"  # agg of (4.2b) and (4.2d): "min" | "mean" | "max"

    # -- the curriculum lambda_t (4.2g), on progress p in [0, 1] --
    lam_min: float = 0.1  # lambda_t up to T1
    lam_max: float = 0.7  # lambda_t from T2 on (the `lambda` protocol sweeps it)
    lam_ramp_start: float = 0.2  # T1 / T [ours]
    lam_ramp_end: float = 0.6  # T2 / T [ours]

    # -- the tiered replay and its AHP weights (4.2h-j) --
    tier_capacity: int = TIER_CAPACITY  # FIFO capacity of each of the four tiers
    reward_window: int = REWARD_WINDOW  # r30 over this many most recent transitions
    reward_percentile: float = REWARD_PERCENTILE  # the "30" of r30
    comparison_matrix: tuple[tuple[float, ...], ...] = SPEC_COMPARISON_MATRIX  # A_u1, rows/cols A-D
    ahp_method: str = "geometric-mean"  # u1 from A_u1: "geometric-mean" (SPEC) | "eigenvector"
    td_ema_rate: float = TD_EMA_RATE  # u2's EMA rate [ours]
    weight_interval: int = WEIGHT_INTERVAL  # gradient steps between recomputations of W
    beta1_initial: float = 0.6  # beta1 at p = 0 [ours]
    beta1_final: float = 0.2  # beta1 at p = 1 [ours]
    beta3_initial: float = 0.1  # beta3 at p = 0 [ours]
    beta3_final: float = 0.3  # beta3 at p = 1 [ours]; beta2 = 1 - beta1 - beta3
    replay_weighting: str = "ahp"  # "ahp" | "uniform-tiers" (no-ahp: equal odds per non-empty tier)
    static_criteria: bool = False  # static-ahp: beta1-3 frozen at their p = 0 values
    importance_weights: bool = False  # (4.2j) weight the critic MSEs; off as in the study
    importance_exponent: float = 1.0  # the exponent of (4.2j) [ours]: 1 corrects fully

    # -- the Lagrange multiplier of no-ds (SPEC 4.3; unused by the dual stream) --
    multiplier_init: float = 0.0  # lam at the start [ours]
    multiplier_lr: float = 0.01  # SPEC 4.3
    multiplier_max: float = 1.5  # lam clipped to [0, multiplier_max], SPEC 4.3
    multiplier_cost: str = "episode"  # "episode" (cost rate per finished episode) | "batch" [ours]

    def __post_init__(self) -> None:
        # The SAC-family fields follow SACConfig's rules (its replay capacity is not ours).
        SACConfig(
            **{name: getattr(self, name) for name in _SAC_FIELDS},
            buffer_capacity=max(int(self.batch_size), 1),
        )
        # A matrix from the command line arrives as lists; keep it hashable and frozen.
        try:
            matrix = tuple(tuple(float(value) for value in row) for row in self.comparison_matrix)
        except (TypeError, ValueError) as error:
            raise ValueError(
                f"comparison_matrix must be a 4 x 4 table of numbers: {error}"
            ) from None
        object.__setattr__(self, "comparison_matrix", matrix)
        if len(matrix) != len(TIER_NAMES) or any(len(row) != len(TIER_NAMES) for row in matrix):
            raise ValueError(
                f"comparison_matrix must be 4 x 4 (tiers {', '.join(TIER_NAMES)}), "
                f"got rows of lengths {[len(row) for row in matrix]}"
            )
        # Refuses a non-reciprocal or inconsistent (CR >= 0.1) matrix with a ConfigError.
        ahp_weights(matrix, method=self.ahp_method)
        for name, allowed in (
            ("critic", CRITIC_MODES),
            ("safety_aggregation", SAFETY_AGGREGATIONS),
            ("replay_weighting", WEIGHTINGS),
            ("multiplier_cost", MULTIPLIER_COSTS),
        ):
            if getattr(self, name) not in allowed:
                raise ValueError(
                    f"{name} must be one of {', '.join(allowed)}, got {getattr(self, name)!r}"
                )
        check_curriculum(
            lam_min=self.lam_min,
            lam_max=self.lam_max,
            ramp_start=self.lam_ramp_start,
            ramp_end=self.lam_ramp_end,
        )
        check_beta_schedule(
            beta1_initial=self.beta1_initial,
            beta1_final=self.beta1_final,
            beta3_initial=self.beta3_initial,
            beta3_final=self.beta3_final,
        )
        for name in ("tier_capacity", "reward_window", "weight_interval"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}")
        if not 0.0 <= self.reward_percentile <= 100.0:
            raise ValueError(f"reward_percentile must be in [0, 100], got {self.reward_percentile}")
        if not 0.0 < self.td_ema_rate <= 1.0:
            raise ValueError(f"td_ema_rate must be in (0, 1], got {self.td_ema_rate}")
        if self.importance_exponent < 0:
            raise ValueError(f"importance_exponent must be >= 0, got {self.importance_exponent}")
        if not self.multiplier_lr > 0:
            raise ValueError(f"multiplier_lr must be positive, got {self.multiplier_lr}")
        if not 0.0 <= self.multiplier_init <= self.multiplier_max:
            raise ValueError(
                f"need 0 <= multiplier_init <= multiplier_max, got {self.multiplier_init} "
                f"and {self.multiplier_max}"
            )

    @property
    def dual_stream(self) -> bool:
        return self.critic == "dual-stream"


def make_tiered_replay(
    config: DSAHPSACConfig, obs_dim: int, act_dim: int, safety_urgency: Sequence[float]
) -> TieredReplay:
    """The four-tier replay of one DS-AHP-SAC run (its seed-batched members use it too)."""
    return TieredReplay(
        obs_dim,
        act_dim,
        safety_urgency=safety_urgency,
        tier_capacity=config.tier_capacity,
        reward_window=config.reward_window,
        reward_percentile=config.reward_percentile,
        td_ema_rate=config.td_ema_rate,
        weight_interval=config.weight_interval,
        beta1_initial=config.beta1_initial,
        beta1_final=config.beta1_final,
        beta3_initial=config.beta3_initial,
        beta3_final=config.beta3_final,
        weighting=config.replay_weighting,
        static_criteria=config.static_criteria,
        use_importance_weights=config.importance_weights,
        importance_exponent=config.importance_exponent,
    )


# ---------------------------------------------------------------------------
# The algorithm
# ---------------------------------------------------------------------------


class DSAHPSAC:
    """DS-AHP-SAC (SPEC 4.2) and its ablations, driven by :func:`suite.rollout.train`."""

    Config = DSAHPSACConfig

    def __init__(
        self,
        *,
        observation_space: gym.Space,
        action_space: gym.Space,
        task: TaskSpec,
        config: DSAHPSACConfig,
        rng: np.random.Generator,
    ) -> None:
        if not isinstance(observation_space, gym.spaces.Box):
            raise SuiteError(f"DS-AHP-SAC needs a Box observation space, got {observation_space!r}")
        self.config = config
        self.task = task
        self.action_scale = ActionScale.from_space(action_space)
        self.obs_dim = int(np.prod(observation_space.shape))
        self.act_dim = self.action_scale.act_dim
        self.ahp = ahp_weights(config.comparison_matrix, method=config.ahp_method)  # u1, CR

        # Every random stream fans out from ``rng``, as in SAC: warm-up actions
        # use it directly; networks, action noise, update noise and replay
        # sampling get seeds drawn from it here, once.
        self._rng = rng
        network_seed = derive_seed(rng)
        self._act_generator = torch_generator(derive_seed(rng))
        self._update_generator = torch_generator(derive_seed(rng))
        self._sample_rng = np.random.default_rng(derive_seed(rng))

        with torch_seeded(network_seed):
            self.actor = SquashedGaussianActor(
                self.obs_dim,
                self.act_dim,
                config.actor_hidden,
                config.activation,
                config.log_std_min,
                config.log_std_max,
            )
            # The navigation stream (the only one in no-ds), then the safety stream.
            self.nav_critic = TwinQ(
                self.obs_dim, self.act_dim, config.critic_hidden, config.activation
            )
            self.safe_critic = (
                TwinQ(self.obs_dim, self.act_dim, config.critic_hidden, config.activation)
                if config.dual_stream
                else None
            )
        self.nav_critic_target = target_copy(self.nav_critic)
        self.safe_critic_target = (
            None if self.safe_critic is None else target_copy(self.safe_critic)
        )
        # Listed once for every gradient step's freeze and polyak updates (see
        # networks.Parameters); load_state_dict copies into these same tensors.
        # One list per stream, the navigation stream first.
        self._critic_parameters = [parameter_list(critic) for critic in self._critics()]
        self._target_parameters = [
            parameter_list(target)
            for target in (self.nav_critic_target, self.safe_critic_target)
            if target is not None
        ]
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), lr=config.actor_lr)
        # One Adam over both streams: Adam is elementwise, so this is the same as
        # one optimiser per stream, and (4.2c) is one loss.
        self.critic_optimizer = torch.optim.Adam(
            itertools.chain(*(critic.parameters() for critic in self._critics())),
            lr=config.critic_lr,
        )
        target_entropy = (
            -float(self.act_dim) if config.target_entropy is None else config.target_entropy
        )
        self.temperature = Temperature(
            initial_alpha=config.initial_alpha,
            target_entropy=target_entropy,
            lr=config.alpha_lr,
            autotune=config.autotune_alpha,
        )
        self.multiplier = (
            None
            if config.dual_stream
            else LagrangeMultiplier(
                cost_limit=task.cost_limit,
                initial_value=config.multiplier_init,
                lr=config.multiplier_lr,
                lower=0.0,
                upper=config.multiplier_max,
            )
        )
        self.replay = make_tiered_replay(config, self.obs_dim, self.act_dim, self.ahp.weights)

        self.env_steps = 0  # transitions observed
        self.episodes_done = 0  # finished episodes observed
        self.gradient_updates = 0  # gradient steps taken
        self._pending_updates = 0  # gradient steps due at the next update()

    # -- schedules -------------------------------------------------------------------

    @property
    def progress(self) -> float:
        """p = episodes completed / the task's episode budget, in [0, 1]."""
        return training_progress(self.episodes_done, self.task.episodes)

    def curriculum_lam(self, p: float | None = None) -> float:
        """(4.2g) lambda_t at progress ``p`` (now, by default)."""
        config = self.config
        return curriculum_lambda(
            self.progress if p is None else p,
            lam_min=config.lam_min,
            lam_max=config.lam_max,
            ramp_start=config.lam_ramp_start,
            ramp_end=config.lam_ramp_end,
        )

    @property
    def lam(self) -> float:
        """The safety weight in use: lambda_t (dual stream) or the Lagrange multiplier (no-ds)."""
        return self.curriculum_lam() if self.multiplier is None else self.multiplier.value

    # -- the Algorithm protocol ------------------------------------------------

    def act(self, obs: np.ndarray, *, deterministic: bool = False) -> np.ndarray:
        """An env action: tanh(mean) if ``deterministic``, uniform during warm-up, else pi(.|s)."""
        # inference_mode, not no_grad: acting never needs autograd's bookkeeping.
        if deterministic:
            with torch.inference_mode():
                unit = self.actor.deterministic(self._obs_tensor(obs))[0].numpy()
        elif self.env_steps < self.config.warmup_steps:
            unit = self._rng.uniform(-1.0, 1.0, size=self.act_dim)
        else:
            with torch.inference_mode():
                action = self.actor.sample_action(
                    self._obs_tensor(obs), generator=self._act_generator
                )
            unit = action[0].numpy()
        return self.action_scale.to_env(unit)

    def observe(self, transition: Transition, finished_episodes: list[EpisodeRecord]) -> None:
        """Store the transition in its tier (action in the unit box) and schedule updates.

        In no-ds with ``multiplier_cost="episode"`` each finished episode's
        cost rate steps the multiplier.
        """
        transition = self.action_scale.unit_transition(transition)
        self.replay.add(transition)
        self.env_steps += 1
        self.episodes_done += len(finished_episodes)
        if self.multiplier is not None and self.config.multiplier_cost == "episode":
            for record in finished_episodes:
                self.multiplier.update(record.episode_cost / max(record.length, 1))
        self._pending_updates += gradient_steps_due(self.env_steps, self.config)

    def update(self) -> dict[str, float]:
        """Take the gradient steps that are due; their mean diagnostics, or {} if none."""
        steps, self._pending_updates = self._pending_updates, 0
        if steps == 0 or len(self.replay) < self.config.batch_size:
            return {}
        totals: dict[str, float] = {}
        for _ in range(steps):
            for key, value in self._gradient_step().items():
                totals[key] = totals.get(key, 0.0) + value
        return {key: value / steps for key, value in totals.items()}

    # -- learning ----------------------------------------------------------------

    def critic_losses(
        self,
        batch: Batch,
        *,
        alpha: torch.Tensor | float,
        lam: float,
        weights: torch.Tensor | None = None,
    ) -> CriticLosses:
        """(4.2a-c), or (4.3-single) in no-ds, on ``batch``; the losses keep their graphs.

        The targets come from the target critics and a' ~ pi(.|s') under
        no_grad, so L_nav reaches only the navigation stream's parameters and
        L_safe only the safety stream's.
        """
        config = self.config
        with torch.no_grad():
            next_action, next_log_prob = self.actor.sample(
                batch.next_obs, generator=self._update_generator
            )  # (B, act_dim), (B,)
            reward = (
                batch.reward
                if config.dual_stream
                else penalised_reward(batch.reward, batch.cost, lam)
            )
            next_nav_q1, next_nav_q2 = self.nav_critic_target(batch.next_obs, next_action)
            nav_target = navigation_target(
                reward,
                batch.done,
                next_nav_q1,
                next_nav_q2,
                next_log_prob,
                gamma=config.gamma,
                alpha=alpha,
            )  # (B,)
        nav_q1, nav_q2 = self.nav_critic(batch.obs, batch.action)  # (B,) each
        td_error = absolute_td_error(nav_q1, nav_q2, nav_target)  # (B,)
        q_nav_mean = float(0.5 * (nav_q1.detach().mean() + nav_q2.detach().mean()))
        if self.safe_critic is None:
            loss = twin_mse(nav_q1, nav_q2, nav_target, weights)
            return CriticLosses(loss, loss, None, td_error.numpy(), q_nav_mean, None)

        with torch.no_grad():
            next_safe_q1, next_safe_q2 = self.safe_critic_target(batch.next_obs, next_action)
            safe_target = safety_target(
                batch.cost,
                batch.done,
                next_safe_q1,
                next_safe_q2,
                gamma=config.gamma,
                aggregation=config.safety_aggregation,
            )  # (B,)
        safe_q1, safe_q2 = self.safe_critic(batch.obs, batch.action)  # (B,) each
        td_error = td_error + absolute_td_error(safe_q1, safe_q2, safe_target)
        total, nav_loss, safe_loss = dual_stream_critic_loss(
            nav_q1, nav_q2, nav_target, safe_q1, safe_q2, safe_target, weights
        )
        q_safe_mean = float(0.5 * (safe_q1.detach().mean() + safe_q2.detach().mean()))
        return CriticLosses(total, nav_loss, safe_loss, td_error.numpy(), q_nav_mean, q_safe_mean)

    def policy_loss(
        self, obs: torch.Tensor, *, alpha: torch.Tensor | float, lam: float
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(4.2d), or SAC's (4.1c) on the single stream in no-ds; returns (loss, log pi (B,))."""
        action, log_prob = self.actor.sample(obs, generator=self._update_generator)
        nav_q1, nav_q2 = self.nav_critic(obs, action)  # (B,) each
        if self.safe_critic is None:
            return actor_loss(log_prob, nav_q1, nav_q2, alpha), log_prob
        safe_q1, safe_q2 = self.safe_critic(obs, action)  # (B,) each
        loss = dual_stream_actor_loss(
            log_prob,
            nav_q1,
            nav_q2,
            safe_q1,
            safe_q2,
            alpha=alpha,
            lam=lam,
            aggregation=self.config.safety_aggregation,
        )
        return loss, log_prob

    def _gradient_step(self) -> dict[str, float]:
        config = self.config
        drawn = self.replay.sample(config.batch_size, self._sample_rng, progress=self.progress)
        batch = drawn.batch
        alpha = self.temperature.alpha  # () detached, fixed for this step
        lam = self.lam  # fixed for this step

        # (4.2a-c) both streams, then u2's EMAs from this batch's TD errors
        losses = self.critic_losses(batch, alpha=alpha, lam=lam, weights=drawn.weights)
        optimizer_step(self.critic_optimizer, losses.total)
        self.replay.update_td_errors(drawn.tiers, losses.td_error)

        # (4.2d) actor, through the updated critics (their weights frozen here)
        with frozen_parameters(*self._critic_parameters):
            loss_actor, log_prob = self.policy_loss(batch.obs, alpha=alpha, lam=lam)
            optimizer_step(self.actor_optimizer, loss_actor)

        # (4.2e) temperature, (4.2f) targets
        loss_alpha = self.temperature.update(log_prob)
        for target, online in zip(self._target_parameters, self._critic_parameters, strict=True):
            soft_update(target, online, config.tau)  # navigation, then safety
        if self.multiplier is not None and config.multiplier_cost == "batch":
            self.multiplier.update(float(batch.cost.mean()))
        self.gradient_updates += 1

        diagnostics = {
            "lam": float(lam),
            **self.replay.diagnostics(),
            "critic_loss": float(losses.total.item()),
            "nav_critic_loss": float(losses.navigation.item()),
            "actor_loss": float(loss_actor.item()),
            "alpha": float(alpha.item()),
            "entropy": float(-log_prob.detach().mean().item()),
            "q_nav_mean": losses.q_nav_mean,
        }
        if losses.safety is not None:
            diagnostics["safe_critic_loss"] = float(losses.safety.item())
            diagnostics["q_safe_mean"] = float(losses.q_safe_mean)
        if loss_alpha is not None:
            diagnostics["alpha_loss"] = loss_alpha
        return diagnostics

    def _critics(self) -> list[TwinQ]:
        return (
            [self.nav_critic] if self.safe_critic is None else [self.nav_critic, self.safe_critic]
        )

    def _obs_tensor(self, obs: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(np.asarray(obs, dtype=np.float32).reshape(1, self.obs_dim))

    # -- checkpoints -------------------------------------------------------------

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue training identically, as a deep copy.

        Holds only tensors, plain containers and numbers, so it survives
        ``torch.save`` / ``torch.load(..., weights_only=True)``.
        """
        state = {
            "actor": self.actor.state_dict(),
            "nav_critic": self.nav_critic.state_dict(),
            "nav_critic_target": self.nav_critic_target.state_dict(),
            "actor_optimizer": self.actor_optimizer.state_dict(),
            "critic_optimizer": self.critic_optimizer.state_dict(),
            "temperature": self.temperature.state_dict(),
            "replay": self.replay.state_dict(),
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
        if self.safe_critic is not None:
            state["safe_critic"] = self.safe_critic.state_dict()
            state["safe_critic_target"] = self.safe_critic_target.state_dict()
        if self.multiplier is not None:
            state["multiplier"] = self.multiplier.state_dict()
        return copy.deepcopy(state)

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a state from :meth:`state_dict` (same spaces and config)."""
        self.actor.load_state_dict(state["actor"])
        self.nav_critic.load_state_dict(state["nav_critic"])
        self.nav_critic_target.load_state_dict(state["nav_critic_target"])
        if self.safe_critic is not None:
            self.safe_critic.load_state_dict(state["safe_critic"])
            self.safe_critic_target.load_state_dict(state["safe_critic_target"])
        if self.multiplier is not None:
            self.multiplier.load_state_dict(state["multiplier"])
        self.actor_optimizer.load_state_dict(state["actor_optimizer"])
        self.critic_optimizer.load_state_dict(state["critic_optimizer"])
        self.temperature.load_state_dict(state["temperature"])
        self.replay.load_state_dict(state["replay"])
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
