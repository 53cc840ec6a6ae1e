"""SAC-Lagrangian, SPEC 4.3: SAC under a cost constraint, K seeds at once (one seed is K = 1).

The constrained MDP of SPEC 1, max_pi J_r(pi) subject to J_c(pi) <= d, as the
saddle point max_pi min_{lam >= 0} J_r(pi) - lam (J_c(pi) - d): SAC (SPEC 4.1)
on the policy side and projected gradient ascent on lam. For every member
k = 1..K of an ensemble (:mod:`algos.common.ensemble`), with its own
mini-batch, temperature alpha_k, multiplier lam_k and noise streams;
expectations are batch means within a member, done = terminated (a truncated
step is bootstrapped through, by every critic), a' ~ pi_k(.|s'), a~ ~ pi_k(.|s)
reparameterised, and the optimised objective is the sum over members. Two
forms, chosen by ``critic`` (both on the leaderboard); the labels
(4.3a)-(4.3g) are ours, under SPEC section 4.3.

``sac-lag``, ``critic="separate-cost-critic"`` (the common form, with a cost
critic of its own as in OmniSafe's SACLag, here a twin like the reward's):

    (4.3a) y_r,k = r_k + gamma (1 - done_k) (min_i Q_r_targ,k^i(s', a') - alpha_k log pi_k(a'|s'))
    (4.3b) y_c,k = c_k + gamma (1 - done_k) agg_i Q_c_targ,k^i(s', a')           (no entropy term)
    (4.3c) L_Q   = sum_k [sum_i MSE(Q_r,k^i, y_r,k) + sum_i MSE(Q_c,k^i, y_c,k)]
    (4.3d) L_pi  = sum_k E[alpha_k log pi_k(a~|s) - min_i Q_r,k^i(s, a~) + lam_k agg_i Q_c,k^i(s, a~)]
    (4.3e) alpha_k by (4.1d), H_target = -|A|; targets polyak, tau (4.1e)

``sac-lag-single``, ``critic="penalised-reward"`` (the study's form): one twin
critic per member on the penalised reward, and SAC's actor loss on it:

    (4.3f) y_k = (r_k - lam_k c_k) + gamma (1 - done_k) (min_i Q_targ,k^i(s', a') - alpha_k log pi_k(a'|s'))
           L_Q = sum_k sum_i MSE(Q_k^i, y_k);  L_pi: (4.1c) per member

The multiplier, the same in both forms (:mod:`algos.common.lagrange`), one per
member, from member k's data only, one step per finished episode on its cost
J_c,k against its budget d (``task.episode_budget``, SPEC 4.7):

    (4.3g) lam_k <- clip(lam_k + lr (J_c,k - d), 0, lam_max)

**[ours]** lr = 0.01 per unit of episode cost and lam_max = 100
(:class:`~algos.common.lagrange.MultiplierSettings`); the study's settings,
lr 0.01 on the per-step cost (J_c and d divided by the episode's length) and
lam_max = 1.5, are the ``study-multiplier`` variant, and ``pid`` is the PID
form. These are the rule and the settings of DS-AHP-SAC's ``no-ds`` ablation
(SPEC 4.2: "the critic, multiplier and settings of sac-lag-single"). A
gradient step uses each lam_k at its start, for the critic target and the
actor alike.

agg is ``cost_aggregation``, for (4.3b) and (4.3d) alike, so the actor is
scored by the statistic its critic was trained to estimate. **[ours]** The
default is "max": the actor *minimises* lam Q_c, so errors in Q_c are
exploited downwards (the mirror image of the over-estimation that clipped
double-Q's min corrects in Q_r), and the max of the twin is the pessimistic,
safe-side estimate. "min" is the study's choice for its safety stream (SPEC
4.2; the ``cost-min`` variant of ``sac-lag``) and "mean" sits between.

Why the code is shaped so:

- Member k's reward twin and cost twin are the four heads of one
  :class:`BatchedQEnsemble` (heads 0, 1 = Q_r^1, Q_r^2; 2, 3 = Q_c^1, Q_c^2;
  the penalised form has heads 0, 1 only), with one target copy: every critic
  pass is three batched products for both twins. One Adam over the four heads
  is two critics' Adams at one ``critic_lr`` (Adam is elementwise and their
  step counts are equal); one backward of L_r + L_c gives each head exactly the
  gradient of its own loss, since the two losses reach disjoint heads.
- log_alpha's gradient is closed-form in the actor pass's log pi, and the
  actor loss uses alpha from the step's start.
- A step's two noise draws per member go into one preallocated tensor and the
  members' mini-batches into preallocated arrays; each parameter group is one
  flat buffer (:mod:`algos.common.flat`): one zeroing, one fused Adam call.
- Member k's parameters enter only its own term, so a member's run does not
  depend on which or how many other seeds share its batch (tested bit for
  bit). A finished member's slot goes on computing on an all-zero mini-batch;
  all it produces is discarded.

:class:`SACLagrangianLearner` holds the networks, optimisers and the gradient
step (the multipliers are the caller's); :class:`SACLagrangian` puts acting,
per-member replay, the multipliers and the update schedule on top of it as a
:class:`suite.types.SeedBatchedAlgorithm`, which
:func:`suite.batched.train_seed_batched` trains.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from algos.common.buffers import ReplayBuffer
from algos.common.lagrange import (
    MultiplierSettings,
    check_multiplier_settings,
    make_multiplier,
)
from algos.common.members import (
    LockstepMembers,
    Member,
    StackedBatch,
    member_rngs,
    multiplier_report,
)
from algos.common.networks import frozen_parameters, space_sizes
from algos.common.sac_family import (
    TWIN_AGGREGATIONS,
    MemberBatch,
    SACConfig,
    SACFamilyLearner,
    actor_loss,
    aggregate_twin,
    bellman_target,
    soft_critic_target,
    twin_critic_loss,
)
from suite.errors import SuiteError
from suite.types import TaskSpec

__all__ = [
    "SACLagrangian",
    "SACLagrangianConfig",
    "SACLagrangianLearner",
    "SACLagrangianSingleConfig",
]

CRITIC_MODES = ("separate-cost-critic", "penalised-reward")
COST_AGGREGATIONS = TWIN_AGGREGATIONS

# ---------------------------------------------------------------------------
# Config
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class SACLagrangianConfig(SACConfig, MultiplierSettings):
    """SAC-Lagrangian settings: :class:`SACConfig`'s fields (SPEC 4's shared defaults;
    ``critic_hidden`` and ``critic_lr`` serve the reward and the cost critics alike),
    the multiplier's (:class:`MultiplierSettings`, SPEC 4.7) and SPEC 4.3's, unless
    marked [ours].

    This is ``sac-lag`` (``critic="separate-cost-critic"``);
    :class:`SACLagrangianSingleConfig` is ``sac-lag-single``, the same fields
    with ``critic="penalised-reward"``.
    """

    # -- the critic (4.3a-f) --
    critic: str = "separate-cost-critic"  # "separate-cost-critic" (sac-lag) | "penalised-reward"
    cost_aggregation: str = "max"  # agg of (4.3b) and (4.3d): "min" | "mean" | "max" [ours]

    def __post_init__(self) -> None:
        super().__post_init__()  # the SAC fields' rules first
        for name, allowed in (
            ("critic", CRITIC_MODES),
            ("cost_aggregation", COST_AGGREGATIONS),
        ):
            if getattr(self, name) not in allowed:
                raise ValueError(
                    f"{name} must be one of {', '.join(allowed)}, got {getattr(self, name)!r}"
                )
        check_multiplier_settings(self)

    @property
    def separate_cost_critic(self) -> bool:
        return self.critic == "separate-cost-critic"


@dataclass(frozen=True)
class SACLagrangianSingleConfig(SACLagrangianConfig):
    """``sac-lag-single``: :class:`SACLagrangianConfig` with the penalised-reward critic (4.3f).

    A separate class only so that the registry's id ``sac-lag-single`` has its
    own defaults; ``cost_aggregation`` is unused by this critic.
    """

    critic: str = "penalised-reward"


# ---------------------------------------------------------------------------
# Loss maths: pure functions; ... is any leading shape ((K,) for K members, or
# none), B the batch (the last axis, over which expectations are means)
# ---------------------------------------------------------------------------


def cost_target(
    cost: torch.Tensor,
    done: torch.Tensor,
    next_cost_q1: torch.Tensor,
    next_cost_q2: torch.Tensor,
    *,
    gamma: float,
    aggregation: str = "max",
) -> torch.Tensor:
    """(4.3b) y_c = c + gamma (1 - done) agg(Q_c_targ^1, Q_c_targ^2)(s', a'), (..., B).

    No entropy term: the cost critic estimates the discounted cost alone.
    ``done`` is the terminated flag only. Call under ``torch.no_grad()``.
    """
    next_value = aggregate_twin(next_cost_q1, next_cost_q2, aggregation)  # (..., B)
    return bellman_target(cost, done, next_value, gamma=gamma)


def penalised_reward(
    reward: torch.Tensor, cost: torch.Tensor, lam: float | torch.Tensor
) -> torch.Tensor:
    """r - lam c, (..., B); ``lam`` a float or (..., 1)."""
    return reward - lam * cost


def penalised_target(
    reward: torch.Tensor,
    cost: torch.Tensor,
    done: torch.Tensor,
    next_q1: torch.Tensor,
    next_q2: torch.Tensor,
    next_log_prob: torch.Tensor,
    *,
    gamma: float,
    alpha: float | torch.Tensor,
    lam: float | torch.Tensor,
) -> torch.Tensor:
    """(4.3f) SAC's soft clipped double-Q target (4.1a) on the penalised reward r - lam c.

    All tensors (..., B); ``alpha`` and ``lam`` floats or (..., 1). Call under
    ``torch.no_grad()``.
    """
    return soft_critic_target(
        penalised_reward(reward, cost, lam),
        done,
        next_q1,
        next_q2,
        next_log_prob,
        gamma=gamma,
        alpha=alpha,
    )


def lagrangian_actor_loss(
    log_prob: torch.Tensor,
    q1: torch.Tensor,
    q2: torch.Tensor,
    cost_q1: torch.Tensor,
    cost_q2: torch.Tensor,
    *,
    alpha: float | torch.Tensor,
    lam: float | torch.Tensor,
    aggregation: str = "max",
) -> torch.Tensor:
    """(4.3d) E[alpha log pi - min(Q_r^1, Q_r^2) + lam agg(Q_c^1, Q_c^2)] at a~ -> (...).

    Inputs (..., B); ``alpha`` a float or (..., 1), ``lam`` a float or (...).
    SAC's actor loss (4.1c) plus lam times the mean aggregated cost value (the
    expectation is linear).
    """
    cost_value = aggregate_twin(cost_q1, cost_q2, aggregation).mean(dim=-1)  # (...)
    return actor_loss(log_prob, torch.minimum(q1, q2), alpha) + lam * cost_value


# ---------------------------------------------------------------------------
# The learner
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class CriticLosses:
    """The critic losses of one step, per member, with their graphs."""

    reward: torch.Tensor  # (K,) L_r of (4.3c), or L_Q of (4.3f) on the penalised reward
    cost: torch.Tensor | None  # (K,) L_c of (4.3c); None with the penalised-reward critic
    q: torch.Tensor  # (K, H, B) every head at (s, a), detached


class SACLagrangianLearner(SACFamilyLearner):
    """K SAC-Lagrangian learners (SPEC 4.3, either form) as one ensemble: networks,
    optimisers and the gradient step; the multipliers are the caller's (lam per step).

    Member k's actor, its reward twin, then its cost twin are initialised under
    ``torch_seeded`` from ``network_seeds[k]``; it draws its update noise from
    ``update_generators[k]``.
    """

    def __init__(
        self,
        *,
        obs_dim: int,
        act_dim: int,
        config: SACLagrangianConfig,
        network_seeds: Sequence[int],
        update_generators: Sequence[torch.Generator],
    ) -> None:
        # Heads 0, 1: the reward twin (on r - lam c in the penalised form); 2, 3: the cost twin.
        super().__init__(
            obs_dim=obs_dim, act_dim=act_dim, config=config, network_seeds=network_seeds,
            update_generators=update_generators, twins=2 if config.separate_cost_critic else 1,
        )
        self.separate_cost_critic = config.separate_cost_critic
        self._noise = torch.empty(2, self.members, config.batch_size, self.act_dim)

    def draw_noise(self, batch_size: int) -> torch.Tensor:
        """A step's noise, (2, K, B, act_dim): [0] for a' at s', [1] for a~ at s, each
        member's two randn((B, act_dim)) drawn in that order from its update generator."""
        if self._noise.shape[2] != batch_size:
            self._noise = torch.empty(2, self.members, batch_size, self.act_dim)
        noise = self._noise
        for k, generator in enumerate(self.update_generators):
            torch.randn(noise.shape[2:], generator=generator, out=noise[0, k])
            torch.randn(noise.shape[2:], generator=generator, out=noise[1, k])
        return noise

    def critic_losses(
        self, batch: MemberBatch, next_noise: torch.Tensor, alpha: torch.Tensor, lam: torch.Tensor
    ) -> CriticLosses:
        """(4.3a-c), or (4.3f) with the penalised-reward critic; alpha and lam (K,),
        ``next_noise`` (K, B, act_dim) for a' ~ pi(.|s'), one a' shared by both twins.

        The targets come from the target critics under no_grad, so L_r reaches
        only the reward heads and L_c only the cost heads.
        """
        config = self.config
        alpha_column, lam_column = alpha[:, None], lam[:, None]  # (K, 1): broadcast over B
        with torch.no_grad():
            next_action, next_log_prob = self.actor.sample_with_noise(
                batch.next_obs, next_noise
            )  # (K, B, act_dim), (K, B)
            next_q = self.critic_target(batch.next_obs, next_action)  # (K, H, B)
            if self.separate_cost_critic:
                target = soft_critic_target(
                    batch.reward,
                    batch.done,
                    next_q[:, 0],
                    next_q[:, 1],
                    next_log_prob,
                    gamma=config.gamma,
                    alpha=alpha_column,
                )  # (K, B) (4.3a)
                target_cost = cost_target(
                    batch.cost,
                    batch.done,
                    next_q[:, 2],
                    next_q[:, 3],
                    gamma=config.gamma,
                    aggregation=config.cost_aggregation,
                )  # (K, B) (4.3b)
            else:
                target = penalised_target(
                    batch.reward,
                    batch.cost,
                    batch.done,
                    next_q[:, 0],
                    next_q[:, 1],
                    next_log_prob,
                    gamma=config.gamma,
                    alpha=alpha_column,
                    lam=lam_column,
                )  # (K, B) (4.3f)
        q = self.critic(batch.obs, batch.action)  # (K, H, B)
        reward_loss = twin_critic_loss(q[:, :2], target)  # (K,)
        cost_loss = (
            twin_critic_loss(q[:, 2:], target_cost) if self.separate_cost_critic else None
        )  # (K,)
        return CriticLosses(reward_loss, cost_loss, q.detach())

    def actor_losses(
        self, obs: torch.Tensor, noise: torch.Tensor, alpha: torch.Tensor, lam: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(4.3d), or (4.1c) with the penalised-reward critic, at a~ from ``noise``
        (K, B, act_dim); alpha and lam (K,) -> (loss (K,), log pi (K, B))."""
        action, log_prob = self.actor.sample_with_noise(obs, noise)
        q_pi = self.critic(obs, action)  # (K, H, B)
        if self.separate_cost_critic:
            loss = lagrangian_actor_loss(
                log_prob,
                q_pi[:, 0],
                q_pi[:, 1],
                q_pi[:, 2],
                q_pi[:, 3],
                alpha=alpha[:, None],
                lam=lam,
                aggregation=self.config.cost_aggregation,
            )  # (K,)
        else:
            loss = actor_loss(log_prob, torch.minimum(q_pi[:, 0], q_pi[:, 1]), alpha[:, None])
        return loss, log_prob

    def gradient_step(self, batch: MemberBatch, lam: torch.Tensor) -> dict[str, torch.Tensor]:
        """One SAC-Lagrangian gradient step for every member at multipliers ``lam`` (K,).

        Returns detached (K,) diagnostics (``lam`` and ``average_cost`` excepted,
        which belong to the multipliers).
        """
        alpha = self.alpha  # (K,) fixed for this step
        noise = self.draw_noise(batch.obs.shape[1])

        # (4.3a-c) or (4.3f): the critics, L_r + L_c in one backward (disjoint heads)
        losses = self.critic_losses(batch, noise[0], alpha, lam)
        total = losses.reward if losses.cost is None else losses.reward + losses.cost
        self.critic_step(total)

        # (4.3d) or (4.1c): the actor, through the updated critics (their weights frozen
        # here); (4.3e) alpha by its closed-form gradient
        with frozen_parameters(self._critic_parameters):
            loss_actor, log_prob = self.actor_losses(batch.obs, noise[1], alpha, lam)
            self.actor_step(loss_actor)
        diagnostics = self.end_step(log_prob)  # (4.3e), (4.1e)

        head_means = losses.q.mean(dim=-1)  # (K, H)
        diagnostics.update(
            critic_loss=losses.reward.detach(),
            actor_loss=loss_actor.detach(),
            alpha=alpha,
            q_mean=0.5 * (head_means[:, 0] + head_means[:, 1]),
        )
        if losses.cost is not None:
            diagnostics["cost_critic_loss"] = losses.cost.detach()
            diagnostics["q_cost_mean"] = 0.5 * (head_means[:, 2] + head_means[:, 3])
        return diagnostics


# ---------------------------------------------------------------------------
# The seed-batched algorithm (suite.types.SeedBatchedAlgorithm)
# ---------------------------------------------------------------------------

# The diagnostics update() reports, in its order (those a form lacks are skipped).
DIAGNOSTICS = (
    "lam",
    "critic_loss",
    "actor_loss",
    "alpha",
    "entropy",
    "q_mean",
    "cost_critic_loss",
    "q_cost_mean",
    "average_cost",
    "alpha_loss",
)
class SACLagrangian(LockstepMembers):
    """K seeds of SAC-Lagrangian (SPEC 4.3, either form by ``config.critic``, any variant)
    in lockstep: :class:`SACLagrangianLearner` plus, per member, acting, replay, the
    multiplier and the update schedule (:class:`LockstepMembers`).

    Member k draws its streams from ``rngs[k]`` (:func:`member_streams`), takes its
    warm-up actions from it, its action noise from its own generator, and samples
    its own :class:`ReplayBuffer` with its own stream; the update schedule
    (:func:`gradient_steps_due`) is counted per member.
    """

    # Both forms: the config's ``critic`` picks one (the registry builds sac-lag-single's
    # config from SACLagrangianSingleConfig).
    Config = SACLagrangianConfig

    def __init__(
        self,
        *,
        observation_space: gym.Space,
        action_space: gym.Space,
        task: TaskSpec,
        config: SACLagrangianConfig,
        rngs: Sequence[np.random.Generator],
    ) -> None:
        if not isinstance(config, SACLagrangianConfig):
            raise SuiteError(
                f"SAC-Lagrangian needs a SACLagrangianConfig, got {type(config).__name__}"
            )
        self.action_scale, self.obs_dim, self.act_dim = space_sizes(
            "SAC-Lagrangian", observation_space, action_space)
        rngs = member_rngs("SAC-Lagrangian", rngs)
        self.config = config
        self.task = task
        self.learner, streams = SACLagrangianLearner.from_rngs(
            obs_dim=self.obs_dim, act_dim=self.act_dim, config=config, rngs=rngs
        )
        self.member_states = [
            Member(
                rng,
                stream,
                ReplayBuffer(self.obs_dim, self.act_dim, config.buffer_capacity),
                make_multiplier(config, task),
            )
            for rng, stream in zip(rngs, streams)
        ]
        self.stacked_batch = StackedBatch(len(rngs), config.batch_size, self.obs_dim, self.act_dim)

    @property
    def separate_cost_critic(self) -> bool:
        return self.config.separate_cost_critic

    def lam(self, member: int) -> float:
        """Member ``member``'s Lagrange multiplier now."""
        return self.member_states[member].multiplier.value

    # -- learning (the rest of the protocol: LockstepMembers) -------------------------

    def gradient_step(self, active: Sequence[int]) -> dict[int, dict[str, float]]:
        """One gradient step of every member; the diagnostics of the active ones."""
        batch = self.stacked_batch.draw(self.member_states, active)
        lam_values = [state.multiplier.value for state in self.member_states]  # fixed this step
        diagnostics = self.learner.gradient_step(
            batch, torch.tensor(lam_values, dtype=torch.float32)
        )
        keys = [key for key in DIAGNOSTICS if key in diagnostics]
        values = torch.stack([diagnostics[key] for key in keys]).tolist()  # one host copy
        reports: dict[int, dict[str, float]] = {}
        for k in active:
            state = self.member_states[k]
            state.gradient_updates += 1
            per_member = {key: row[k] for key, row in zip(keys, values)}
            report = multiplier_report(state.multiplier)  # the lam this step used: it steps
            # only on finished episodes, never within a gradient step
            for key in DIAGNOSTICS[1:]:
                if key in per_member:
                    report[key] = per_member[key]
                elif key == "average_cost" and state.average_cost is not None:
                    report[key] = state.average_cost
            reports[k] = report
        return reports

    # -- checkpoints -------------------------------------------------------------

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue every member identically, as a deep copy.

        Holds only tensors, plain containers and numbers, so it survives
        ``torch.save`` / ``torch.load(..., weights_only=True)``. A finished
        member's slot computes on zeros, which need no saving.
        """
        return copy.deepcopy(
            {
                "critic_mode": self.config.critic,
                **self.learner.networks_state(),
                "members": self.members_state(),
            }
        )

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a state from :meth:`state_dict` (same spaces, config and members)."""
        if state["critic_mode"] != self.config.critic:
            raise SuiteError(
                f"a checkpoint of the {state['critic_mode']!r} critic cannot restore "
                f"a {self.config.critic!r} one"
            )
        self.load_members_state(state["members"])
        self.learner.load_networks_state(state)
