"""DS-AHP-SAC, SPEC 4.2 (the study's method): K seeds at once (one seed is K = 1).

"An improved safe soft actor-critic path planning algorithm ... based on a
dual-stream Q-network and dynamic AHP": SAC (SPEC 4.1) with a navigation
stream and a safety stream of twin critics, a curriculum weight lambda_t on
the safety term of the actor loss, and a replay of four tiers sampled by
dynamic AHP weights. The labels (4.2a)-(4.2j) are ours, under SPEC section
4.2. For every member k = 1..K, with its own tiered mini-batch, temperature
alpha_k, safety weight lam_k and noise streams (the index k is dropped
below); done = terminated (a truncated step bootstraps, in both streams),
expectations are batch means within a member, a' ~ pi(.|s'), a~ ~ pi(.|s)
reparameterised, and the optimised objective is the sum over members:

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

Progress p = member k's episodes completed / ``task.episodes`` drives (4.2g)
and (4.2h). One gradient step does (4.2c) on both streams, then each member's
u2 EMAs from its TD errors, then (4.2d) against the updated critics, then
(4.2e), then (4.2f). Steps start after the warm-up and come every
``update_every`` env steps, as in SAC.

The ``no-ds`` ablation (``critic="single-stream-lagrangian"``) keeps the
tiered AHP replay and replaces the two streams by the critic of SPEC 4.3's
``sac-lag-single``: one twin Q on the penalised reward,

    (4.3-single) y = (r - lam c) + gamma (1 - done) (min_i Q_targ^i(s', a') - alpha log pi(a'|s'))
                 L_actor = E[alpha log pi(a~|s) - min_i Q^i(s, a~)]

with lam member k's Lagrange multiplier (:mod:`algos.common.lagrange`, the
settings of sac-lag-single: one step per finished episode on its cost against
its budget d, SPEC 4.7).

**[ours]** The ``budget`` variant (``safety_weight="budget"``, SPEC 4.7) keeps
both streams and puts the study's method under the task's budget: its safety
weight is max(lambda_t, lam), lam a Lagrange multiplier of the same settings
on each finished episode's cost against d, so the curriculum stays its floor
and the multiplier raises the weight while the budget is exceeded. The
default (``"curriculum"``) is the study's fixed-penalty method, whose
trade-off curve is its lambda_max sweep.

Why the code is shaped so:

- **One ensemble.** One actor and one Q ensemble of H = 4 heads per member
  (:mod:`algos.common.ensemble`; heads 0, 1 the navigation twin, 2, 3 the
  safety twin; H = 2 in no-ds), so each of a step's three critic passes is one
  fused pass over K * H networks; heads share only their input, so the streams
  stay independent networks. Member k's parameters enter only its own loss
  term and Adam is elementwise, so a member's run does not depend on which or
  how many other seeds share its batch (tested bit for bit).
- **Streams.** Member k draws from ``rngs[k]`` what SAC's members draw
  (:func:`~algos.common.sac_family.member_streams`): the network seed (actor,
  navigation twin, safety twin built under it), the action-noise, update-noise
  and replay-sampling generators; warm-up actions come from ``rngs[k]``. Per
  step it draws from its sampling generator its tier counts and rows, then
  from its update generator the noise of a' ~ pi(.|s'), then of a~ ~ pi(.|s);
  the learner takes that noise as arguments, so finished members draw nothing.
- **Batches.** Each member's rows are gathered straight into its slot of one
  preallocated stacked batch (:meth:`TieredReplay.gather_into`).
- **Lockstep.** All active members are due the same gradient steps, and the
  ensemble's Adam has one step count: that they all hold a batch at the same
  time needs ``tier_capacity >= batch_size``, so a smaller capacity is refused.
- **Finished members** keep their slot, which recomputes its last batch and
  noise; what it produces is discarded (their policy was copied out at ``finish``).
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from algos.common.ahp import ahp_weights
from algos.common.lagrange import (
    MultiplierSettings,
    check_multiplier_settings,
    make_multiplier,
)
from algos.common.members import LockstepMembers, Member, multiplier_report
from algos.common.networks import (
    LOG_STD_MAX,
    LOG_STD_MIN,
    ActionScale,
    frozen_parameters,
)
from algos.common.sac_family import (
    TWIN_AGGREGATIONS,
    MemberBatch,
    SACConfig,
    SACFamilyLearner,
    actor_loss,
    aggregate_twin,
    bellman_target,
    member_streams,
    soft_critic_target,
    twin_critic_loss,
)
from algos.common.schedules import (
    check_beta_schedule,
    check_curriculum,
    curriculum_lambda,
)
from algos.common.schedules import progress as training_progress
from algos.common.tiered_replay import (
    NUM_TIERS,
    REWARD_PERCENTILE,
    REWARD_WINDOW,
    TD_EMA_RATE,
    TIER_CAPACITY,
    TIER_NAMES,
    WEIGHT_INTERVAL,
    WEIGHTINGS,
    TieredReplay,
    importance_weights,
)
from suite.errors import SuiteError
from suite.types import TaskSpec

__all__ = ["DSAHPSAC", "SPEC_COMPARISON_MATRIX", "DSAHPSACConfig", "DSAHPSACLearner"]

SAFETY_AGGREGATIONS = TWIN_AGGREGATIONS
CRITIC_MODES = ("dual-stream", "single-stream-lagrangian")
SAFETY_WEIGHTS = ("curriculum", "budget")

# SPEC 4.2: A_u1, rows and columns A, B, C, D (safety urgency of the tiers).
SPEC_COMPARISON_MATRIX: tuple[tuple[float, ...], ...] = (
    (1.0, 3.0, 1 / 5, 1 / 7),
    (1 / 3, 1.0, 1 / 7, 1 / 9),
    (5.0, 7.0, 1.0, 1 / 3),
    (7.0, 9.0, 3.0, 1.0),
)

# The Q ensemble's heads of a member: the navigation twin, then the safety twin.
NAVIGATION_HEADS = slice(0, 2)
SAFETY_HEADS = slice(2, 4)

# ---------------------------------------------------------------------------
# Loss maths: pure functions; ... is any leading shape ((K,) for K members, or
# none), B the batch (the last axis, over which expectations are means), and
# q (..., H, B) the values of H heads: the navigation twin's, then (H = 4) the
# safety twin's
# ---------------------------------------------------------------------------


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
    """(4.2a) y_nav, SAC's soft clipped double-Q target (4.1a); all (..., B), alpha a
    float or (..., 1). Call under no_grad."""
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
    """(4.2b) y_safe = c + gamma (1 - done) agg(Q_safe_targ^1, Q_safe_targ^2)(s', a'); no
    entropy; all (..., B)."""
    return bellman_target(cost, done, aggregate_twin(next_q1, next_q2, aggregation), gamma=gamma)


def penalised_reward(
    reward: torch.Tensor, cost: torch.Tensor, lam: float | torch.Tensor
) -> torch.Tensor:
    """(4.3-single) r - lam c: reward, cost (..., B), lam a float or (..., 1)."""
    return reward - lam * cost


def twin_mse(
    q: torch.Tensor, target: torch.Tensor, weights: torch.Tensor | None = None
) -> torch.Tensor:
    """MSE(Q^1, y) + MSE(Q^2, y), or with importance ``weights`` E[w (Q^1 - y)^2] + E[w (Q^2 - y)^2]:
    q (..., 2, B), target and weights (..., B), target detached -> (...)."""
    if weights is None:
        return twin_critic_loss(q, target)  # (4.1b)
    return (weights.unsqueeze(-2) * (q - target.unsqueeze(-2)).square()).mean(dim=-1).sum(dim=-1)


def dual_stream_critic_loss(
    q: torch.Tensor,
    nav_target: torch.Tensor,
    safe_target: torch.Tensor,
    weights: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(4.2c) (L_critic, L_nav, L_safe), L_critic = L_nav + L_safe, each (...): q (..., 4, B),
    targets and weights (..., B), targets detached."""
    nav_loss = twin_mse(q[..., NAVIGATION_HEADS, :], nav_target, weights)
    safe_loss = twin_mse(q[..., SAFETY_HEADS, :], safe_target, weights)
    return nav_loss + safe_loss, nav_loss, safe_loss


def single_stream_actor_loss(
    log_prob: torch.Tensor, q: torch.Tensor, alpha: float | torch.Tensor
) -> torch.Tensor:
    """SAC's (4.1c) E[alpha log pi - min(Q^1, Q^2)]: log_prob (..., B), q (..., H, B) at a~
    (its first two heads are used), alpha a float or (..., 1) -> (...)."""
    return actor_loss(log_prob, torch.minimum(q[..., 0, :], q[..., 1, :]), alpha)


def dual_stream_actor_loss(
    log_prob: torch.Tensor,
    q: torch.Tensor,
    *,
    alpha: float | torch.Tensor,
    lam: float | torch.Tensor,
    aggregation: str = "min",
) -> torch.Tensor:
    """(4.2d) E[alpha log pi - min(Q_nav^1, Q_nav^2) + lam agg(Q_safe^1, Q_safe^2)] -> (...):
    log_prob (..., B), q (..., 4, B) at a~, alpha a float or (..., 1), lam a float or (...).

    Written as SAC's actor loss (4.1c) plus lam times the mean aggregated safety
    value, since the expectation is linear.
    """
    safety = aggregate_twin(q[..., 2, :], q[..., 3, :], aggregation)  # (..., B)
    return single_stream_actor_loss(log_prob, q, alpha) + lam * safety.mean(dim=-1)


def twin_absolute_error(q: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """|delta| averaged over a twin: (|Q^1 - y| + |Q^2 - y|) / 2, q (..., 2, B), target
    (..., B) -> (..., B), detached."""
    return 0.5 * ((q[..., 0, :] - target).abs() + (q[..., 1, :] - target).abs()).detach()


def td_errors(
    q: torch.Tensor, nav_target: torch.Tensor, safe_target: torch.Tensor | None
) -> torch.Tensor:
    """u2's |delta_nav| + |delta_safe| (|delta| alone in no-ds, ``safe_target`` None), each
    averaged over its twin: q (..., H, B) of the pre-update critics, targets (..., B) -> (..., B)."""
    error = twin_absolute_error(q[..., NAVIGATION_HEADS, :], nav_target)
    if safe_target is not None:
        error = error + twin_absolute_error(q[..., SAFETY_HEADS, :], safe_target)
    return error


# ---------------------------------------------------------------------------
# Config
# ---------------------------------------------------------------------------

# The fields DS-AHP-SAC shares with SAC (all but SAC's single replay capacity);
# they are checked by SACConfig's own rules, so the rules live in one place.
_SAC_FIELDS = tuple(
    field.name for field in dataclasses.fields(SACConfig) if field.name != "buffer_capacity"
)


@dataclass(frozen=True)
class DSAHPSACConfig(MultiplierSettings):
    """DS-AHP-SAC settings. Defaults: SPEC 4's shared defaults and SPEC 4.2, unless marked [ours];
    the multiplier's (of no-ds and budget) are :class:`MultiplierSettings`' (SPEC 4.7).

    Variants are overrides of these fields: ``no-ds`` is
    ``critic="single-stream-lagrangian"``, ``no-ahp`` is
    ``replay_weighting="uniform-tiers"``, ``static-ahp`` is ``static_criteria=True``,
    ``budget`` is ``safety_weight="budget"``.
    """

    # -- the SAC family (SPEC 4, shared defaults; same meaning as in SACConfig) --
    actor_hidden: tuple[int, ...] = (128, 128)  # actor MLP widths
    critic_hidden: tuple[int, ...] = (64, 64)  # each of the four Q networks' MLP widths
    activation: str = "relu"  # hidden activation of every MLP [ours]
    actor_lr: float = 3e-4  # Adam learning rate of the actor
    critic_lr: float = 3e-4  # Adam learning rate of both critic streams
    alpha_lr: float = 3e-4  # Adam learning rate of log_alpha
    gamma: float = 0.99  # discount, of both streams
    tau: float = 0.005  # polyak rate of both streams' targets (4.2f)
    batch_size: int = 256  # mini-batch size
    warmup_steps: int = 1000  # env steps of uniform random actions before learning
    update_every: int = 4  # env steps between gradient updates after the warm-up
    gradient_steps: int = 1  # gradient steps each time an update is due [ours]
    autotune_alpha: bool = True  # (4.2e); False holds alpha at initial_alpha
    initial_alpha: float = 1.0  # [ours, as SAC]
    target_entropy: float | None = None  # None means -|A|
    log_std_min: float = LOG_STD_MIN  # [ours]
    log_std_max: float = LOG_STD_MAX  # its upper clamp

    # -- the critic (4.2a-d) --
    critic: str = "dual-stream"  # "dual-stream" | "single-stream-lagrangian" (no-ds)
    safety_aggregation: str = "min"  # agg of (4.2b) and (4.2d): "min" | "mean" | "max"

    # -- the curriculum lambda_t (4.2g), on progress p in [0, 1] --
    lam_min: float = 0.1  # lambda_t up to T1
    lam_max: float = 0.7  # lambda_t from T2 on (the `lambda` protocol sweeps it)
    lam_ramp_start: float = 0.2  # T1 / T [ours]
    lam_ramp_end: float = 0.6  # T2 / T [ours]
    # "curriculum": lambda_t alone (the study's); "budget": max(lambda_t, lam) with lam a
    # Lagrange multiplier on the task's budget [ours, SPEC 4.7]
    safety_weight: str = "curriculum"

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
            ("safety_weight", SAFETY_WEIGHTS),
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
        check_multiplier_settings(self)
        if self.safety_weight == "budget" and not self.dual_stream:
            raise ValueError(
                "safety_weight='budget' weighs the safety stream: it needs critic='dual-stream' "
                "(no-ds already has a multiplier as its weight)"
            )

    @property
    def dual_stream(self) -> bool:
        return self.critic == "dual-stream"

    @property
    def has_multiplier(self) -> bool:
        """no-ds (the multiplier is the weight) and budget (it raises lambda_t) have one."""
        return not self.dual_stream or self.safety_weight == "budget"


def make_tiered_replay(
    config: DSAHPSACConfig, obs_dim: int, act_dim: int, safety_urgency: Sequence[float]
) -> TieredReplay:
    """The four-tier replay of one member (its own tiers, r30 window, EMAs and W)."""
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
# The learner
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class CriticLosses:
    """The critic losses of one stacked mini-batch, and what the replay and the diagnostics need."""

    total: torch.Tensor  # (K,) L_critic, (4.2c) or (4.3-single), with its graph
    navigation: torch.Tensor  # (K,) L_nav (the single stream's loss in no-ds)
    safety: torch.Tensor | None  # (K,) L_safe; None in no-ds
    td_error: torch.Tensor  # (K, B) |delta_nav| + |delta_safe| (|delta| in no-ds), for u2
    q: torch.Tensor  # (K, H, B) the pre-update critics at (s, a), detached


class DSAHPSACLearner(SACFamilyLearner):
    """K DS-AHP-SAC learners (SPEC 4.2), or K no-ds learners, as one ensemble: networks,
    optimisers, the gradient step.

    Member k's actor, navigation twin, then (dual stream) safety twin are built
    under ``torch_seeded`` from ``network_seeds[k]``. The step takes its noise as
    arguments, so the caller decides whose streams are drawn (finished members'
    are not).
    """

    def __init__(
        self, *, obs_dim: int, act_dim: int, config: DSAHPSACConfig, network_seeds: Sequence[int]
    ) -> None:
        # The order of the draws from a network seed: actor, navigation twin, safety
        # twin; (K, H, B) values: heads 0, 1 navigation, 2, 3 safety (dual stream only).
        super().__init__(
            obs_dim=obs_dim, act_dim=act_dim, config=config, network_seeds=network_seeds,
            update_generators=None, twins=2 if config.dual_stream else 1,
        )
        self.dual_stream = config.dual_stream

    def critic_losses(
        self,
        batch: MemberBatch,
        *,
        alpha: torch.Tensor,
        lam: torch.Tensor,
        next_noise: torch.Tensor,
        weights: torch.Tensor | None = None,
    ) -> CriticLosses:
        """(4.2a-c), or (4.3-single) in no-ds; the losses keep their graphs.

        ``alpha``, ``lam`` (K,); ``next_noise`` (K, B, act_dim) the standard normal
        draws of a' ~ pi(.|s'); ``weights`` (K, B) or None. The targets come from
        the target critics under no_grad, so L_nav reaches only the navigation
        heads and L_safe only the safety heads.
        """
        config = self.config
        with torch.no_grad():
            next_action, next_log_prob = self.actor.sample_with_noise(batch.next_obs, next_noise)
            reward = (
                batch.reward
                if self.dual_stream
                else penalised_reward(batch.reward, batch.cost, lam[:, None])
            )  # (K, B)
            next_q = self.critic_target(batch.next_obs, next_action)  # (K, H, B)
            nav_target = navigation_target(
                reward,
                batch.done,
                next_q[:, 0],
                next_q[:, 1],
                next_log_prob,
                gamma=config.gamma,
                alpha=alpha[:, None],
            )  # (K, B)
            safe_target = (
                safety_target(
                    batch.cost,
                    batch.done,
                    next_q[:, 2],
                    next_q[:, 3],
                    gamma=config.gamma,
                    aggregation=config.safety_aggregation,
                )
                if self.dual_stream
                else None
            )  # (K, B)
        q = self.critic(batch.obs, batch.action)  # (K, H, B)
        q_detached = q.detach()
        td_error = td_errors(q_detached, nav_target, safe_target)  # (K, B)
        if safe_target is None:
            nav_loss = twin_mse(q[:, NAVIGATION_HEADS], nav_target, weights)  # (K,)
            return CriticLosses(nav_loss, nav_loss, None, td_error, q_detached)
        total, nav_loss, safe_loss = dual_stream_critic_loss(q, nav_target, safe_target, weights)
        return CriticLosses(total, nav_loss, safe_loss, td_error, q_detached)

    def actor_losses(
        self, obs: torch.Tensor, *, alpha: torch.Tensor, lam: torch.Tensor, noise: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(4.2d), or SAC's (4.1c) on the single stream in no-ds: the (K,) losses and
        log pi(a~|s) (K, B); ``noise`` (K, B, act_dim) the draws of a~ ~ pi(.|s)."""
        action, log_prob = self.actor.sample_with_noise(obs, noise)
        q = self.critic(obs, action)  # (K, H, B)
        if not self.dual_stream:
            return single_stream_actor_loss(log_prob, q, alpha[:, None]), log_prob
        loss = dual_stream_actor_loss(
            log_prob, q, alpha=alpha[:, None], lam=lam, aggregation=self.config.safety_aggregation
        )
        return loss, log_prob

    def gradient_step(
        self,
        batch: MemberBatch,
        *,
        lam: torch.Tensor,
        next_noise: torch.Tensor,
        noise: torch.Tensor,
        weights: torch.Tensor | None = None,
    ) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        """One gradient step for every member: the diagnostics, detached (K,) tensors, and
        the TD errors for u2, (K, B), from the pre-update critics.

        ``lam`` (K,) is each member's safety weight for this step (lambda_t, or its
        multiplier in no-ds); ``next_noise``, ``noise`` (K, B, act_dim) the draws of
        a' ~ pi(.|s') and a~ ~ pi(.|s); ``weights`` (K, B) or None. Gradients are
        zeroed in place, one flat buffer per group (they are views of it).
        """
        alpha = self.alpha  # (K,) fixed for this step

        # (4.2a-c), or (4.3-single) in no-ds
        losses = self.critic_losses(
            batch, alpha=alpha, lam=lam, next_noise=next_noise, weights=weights
        )
        self.critic_step(losses.total)

        # (4.2d) actor, through the updated critics (their weights frozen here)
        with frozen_parameters(self._critic_parameters):
            loss_actor, log_prob = self.actor_losses(batch.obs, alpha=alpha, lam=lam, noise=noise)
            self.actor_step(loss_actor)

        # (4.2e) temperature, by its closed-form gradient; (4.2f) both streams' targets
        diagnostics = self.end_step(log_prob)

        head_means = losses.q.mean(dim=-1)  # (K, H)
        diagnostics.update(
            critic_loss=losses.total.detach(),
            nav_critic_loss=losses.navigation.detach(),
            actor_loss=loss_actor.detach(),
            alpha=alpha,
            q_nav_mean=0.5 * (head_means[:, 0] + head_means[:, 1]),
        )
        if losses.safety is not None:
            diagnostics["safe_critic_loss"] = losses.safety.detach()
            diagnostics["q_safe_mean"] = 0.5 * (head_means[:, 2] + head_means[:, 3])
        return diagnostics, losses.td_error


# ---------------------------------------------------------------------------
# The algorithm (suite.types.SeedBatchedAlgorithm)
# ---------------------------------------------------------------------------

# The fields of a stacked batch, in a Transition's order (as algos.common.buffers).
_FIELDS = ("obs", "action", "reward", "cost", "next_obs", "terminated", "truncated")
_TIER_INDEX = np.arange(NUM_TIERS, dtype=np.int64)

# The learner's diagnostics in the order update() reports them, after lam and the replay's.
_REPORT_ORDER = (
    "critic_loss",
    "nav_critic_loss",
    "actor_loss",
    "alpha",
    "entropy",
    "q_nav_mean",
    "safe_critic_loss",
    "q_safe_mean",
    "alpha_loss",
)


class DSAHPSAC(LockstepMembers):
    """K seeds of DS-AHP-SAC (SPEC 4.2, any variant) in lockstep: :class:`DSAHPSACLearner`
    plus, per member, acting, tiered replay, safety weight and the update schedule
    (:class:`LockstepMembers`).

    Member k draws its streams from ``rngs[k]`` (:func:`member_streams`), its
    warm-up actions from it, its action noise from its own generator, and
    samples its own :class:`TieredReplay` with its own stream; its progress,
    lambda_t, multiplier and update schedule are its own.
    """

    Config = DSAHPSACConfig

    def __init__(
        self,
        *,
        observation_space: gym.Space,
        action_space: gym.Space,
        task: TaskSpec,
        config: DSAHPSACConfig,
        rngs: Sequence[np.random.Generator],
    ) -> None:
        if not isinstance(observation_space, gym.spaces.Box):
            raise SuiteError(f"DS-AHP-SAC needs a Box observation space, got {observation_space!r}")
        rngs = list(rngs)
        if not rngs:
            raise SuiteError("DS-AHP-SAC needs at least one member (one rng per member)")
        if config.tier_capacity < config.batch_size:
            raise SuiteError(
                f"DS-AHP-SAC needs tier_capacity >= batch_size, got tier_capacity "
                f"{config.tier_capacity} and batch_size {config.batch_size}: with smaller tiers "
                "members can hold a batch at different steps, and the ensemble's members must "
                "take their gradient steps together"
            )
        self.config = config
        self.task = task
        self.action_scale = ActionScale.from_space(action_space)
        self.obs_dim = int(np.prod(observation_space.shape))
        self.act_dim = self.action_scale.act_dim
        self.ahp = ahp_weights(config.comparison_matrix, method=config.ahp_method)  # u1, CR

        streams = [member_streams(rng) for rng in rngs]
        self.learner = DSAHPSACLearner(
            obs_dim=self.obs_dim,
            act_dim=self.act_dim,
            config=config,
            network_seeds=[stream.network_seed for stream in streams],
        )
        self.member_states = [
            Member(
                rng,
                stream,
                make_tiered_replay(config, self.obs_dim, self.act_dim, self.ahp.weights),
                self._new_multiplier(),
            )
            for rng, stream in zip(rngs, streams)
        ]

        # One stacked mini-batch, noise and importance weights, reused every step:
        # member k's rows are written into slot k (the numpy views share the memory).
        members, batch = len(rngs), config.batch_size
        shapes = {
            "obs": (members, batch, self.obs_dim),
            "action": (members, batch, self.act_dim),
            "next_obs": (members, batch, self.obs_dim),
        }
        self._batch_tensors = {
            name: torch.zeros(shapes.get(name, (members, batch))) for name in _FIELDS
        }
        # The fields the learner reads: ``truncated`` is not (a truncated step
        # bootstraps like any other), so it is not gathered and stays 0.
        self._batch_arrays = {
            name: tensor.numpy()
            for name, tensor in self._batch_tensors.items()
            if name != "truncated"
        }
        self.batch = MemberBatch(**self._batch_tensors)
        self.next_noise = torch.zeros(members, batch, self.act_dim)  # (K, B, act_dim)
        self.noise = torch.zeros(members, batch, self.act_dim)  # (K, B, act_dim)
        self.batch_weights = torch.ones(members, batch) if config.importance_weights else None

    def _new_multiplier(self) -> Any:
        return make_multiplier(self.config, self.task) if self.config.has_multiplier else None

    # -- schedules -------------------------------------------------------------------

    def progress(self, member: int) -> float:
        """Member ``member``'s p = episodes completed / the task's episode budget, in [0, 1]."""
        return training_progress(self.member_states[member].episodes_done, self.task.episodes)

    def curriculum_lam(self, p: float) -> float:
        """(4.2g) lambda_t at progress ``p``."""
        config = self.config
        return curriculum_lambda(
            p,
            lam_min=config.lam_min,
            lam_max=config.lam_max,
            ramp_start=config.lam_ramp_start,
            ramp_end=config.lam_ramp_end,
        )

    def lam(self, member: int) -> float:
        """Member ``member``'s safety weight: lambda_t (4.2g); its multiplier in no-ds; the
        larger of the two in the budget variant."""
        multiplier = self.member_states[member].multiplier
        if multiplier is not None and not self.config.dual_stream:
            return multiplier.value
        curriculum = self.curriculum_lam(self.progress(member))
        return curriculum if multiplier is None else max(curriculum, multiplier.value)

    # -- learning ----------------------------------------------------------------

    def _draw(self, member: int) -> np.ndarray:
        """Member ``member``'s tiered mini-batch into its slot of the stacked batch, with its
        importance weights, then its update noise (a' first, then a~); its tier counts (4,)."""
        state = self.member_states[member]
        batch_size = self.config.batch_size
        replay = state.replay
        counts, indices = replay.draw_indices(
            batch_size, state.streams.sample_rng, progress=self.progress(member)
        )
        replay.gather_into(
            counts, indices, {name: array[member] for name, array in self._batch_arrays.items()}
        )
        if self.batch_weights is not None:
            tiers = np.repeat(_TIER_INDEX, counts)  # (B,)
            self.batch_weights.numpy()[member] = importance_weights(
                tiers, replay.weights, replay.sizes, replay.importance_exponent
            )
        generator = state.streams.update_generator
        torch.randn((batch_size, self.act_dim), generator=generator, out=self.next_noise[member])
        torch.randn((batch_size, self.act_dim), generator=generator, out=self.noise[member])
        return counts

    def gradient_step(self, members: list[int]) -> dict[int, dict[str, float]]:
        """One step for every member: those in ``members`` draw and report; the others'
        slots recompute their last batch and noise, and that is discarded."""
        lams = [self.lam(k) for k in range(self.members)]
        counts = {k: self._draw(k) for k in members}
        diagnostics, td_error = self.learner.gradient_step(
            self.batch,
            lam=torch.tensor(lams, dtype=torch.float32),
            next_noise=self.next_noise,
            noise=self.noise,
            weights=self.batch_weights,
        )
        td_errors = td_error.numpy()  # (K, B)
        for k in members:
            self.member_states[k].replay.update_td_errors_by_counts(counts[k], td_errors[k])
        names = list(diagnostics)
        values = torch.stack([diagnostics[name] for name in names]).tolist()  # (keys, K)
        reports = {}
        for k in members:
            state = self.member_states[k]
            state.gradient_updates += 1
            report = {"lam": float(lams[k]), **state.replay.diagnostics()}
            if state.multiplier is not None:
                multiplier = multiplier_report(state.multiplier)
                report["multiplier"] = multiplier["lam"]
                report["lam_at_clip"] = multiplier["lam_at_clip"]
            for name in _REPORT_ORDER:
                if name in diagnostics:
                    report[name] = values[names.index(name)][k]
            reports[k] = report
        return reports

    # -- checkpoints -------------------------------------------------------------

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue every member identically, as a deep copy.

        Holds only tensors, plain containers and numbers (``torch.load(...,
        weights_only=True)`` reads it): the ensembles and their optimisers, and
        per member its replay, counters, streams, multiplier and final actor;
        also the stacked batch and noise, which finished members' slots reuse.
        """
        return copy.deepcopy(
            {
                "members": self.members_state(),
                **self.learner.networks_state(),
                "batch": dict(self._batch_tensors),
                "next_noise": self.next_noise,
                "noise": self.noise,
                "weights": self.batch_weights,
            }
        )

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a state from :meth:`state_dict` (same spaces, config and member count)."""
        self.load_members_state(state["members"])
        self.learner.load_networks_state(state)
        with torch.no_grad():
            for name, tensor in self._batch_tensors.items():
                tensor.copy_(state["batch"][name])
            self.next_noise.copy_(state["next_noise"])
            self.noise.copy_(state["noise"])
            if self.batch_weights is not None:
                self.batch_weights.copy_(state["weights"])
