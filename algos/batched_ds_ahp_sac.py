"""Seed-batched DS-AHP-SAC, SPEC 4.2: K runs of :mod:`algos.ds_ahp_sac` trained as one ensemble.

The equations are :mod:`algos.ds_ahp_sac`'s (4.2a)-(4.2j), and in ``no-ds``
(``critic="single-stream-lagrangian"``) its (4.3-single), applied to every
member k = 1..K with its own tiered mini-batch, temperature alpha_k, safety
weight lam_k (lambda_t from member k's own episode count, or member k's own
Lagrange multiplier in no-ds) and noise streams. Expectations are batch means
within a member; the optimised objective is the sum over members,

    (4.2a)  y_nav,k   = r_k + gamma (1 - done_k) (min_i Q_nav_targ,k^i(s'_k, a'_k) - alpha_k log pi_k(a'_k|s'_k))
    (4.2b)  y_safe,k  = c_k + gamma (1 - done_k) agg_i Q_safe_targ,k^i(s'_k, a'_k)
    (4.2c)  L_critic  = sum_k [sum_i MSE(Q_nav,k^i, y_nav,k) + sum_i MSE(Q_safe,k^i, y_safe,k)]
    (4.2d)  L_actor   = sum_k E[alpha_k log pi_k(a~_k|s_k) - min_i Q_nav,k^i(s_k, a~_k) + lam_k agg_i Q_safe,k^i(s_k, a~_k)]
    (4.2e)  L_alpha   = sum_k E[-log_alpha_k (log pi_k(a~_k|s_k) + H_target)]
    (4.2f)  theta_targ,k <- (1 - tau) theta_targ,k + tau theta_k  (both streams)

so d L / d theta_k = d L_k / d theta_k and member k takes the step its
unbatched run takes on the same batch and noise (to float32 rounding; see
*Numerics*). The order within a step is DS-AHP-SAC's: (4.2c), then each
member's u2 EMAs from its TD errors, then (4.2d) through the updated
critics, then (4.2e), then (4.2f), then (no-ds, ``multiplier_cost="batch"``)
the multiplier on the batch's mean cost.

**Networks.** One :class:`~algos.common.ensemble.BatchedSquashedGaussianActor`
and one :class:`~algos.common.ensemble.BatchedQEnsemble` of H = 4 heads per
member holding both streams (heads 0, 1 the navigation twin, 2, 3 the safety
twin; H = 2, the single stream, in no-ds), so each of a step's three critic
passes, (s', a') on the targets, (s, a) and (s, a~), is one fused pass over
K * H networks. Heads share nothing but their input, so the streams stay
independent networks. One Adam over all heads is the unbatched run's
one Adam over both streams (Adam is elementwise).

**Member k is the unbatched run with rng ``rngs[k]``.** From ``rngs[k]``
member k draws what ``DSAHPSAC.__init__`` draws from ``rng``, in its order
(:func:`algos.batched_sac.sac_member_streams`, DS-AHP-SAC's streams are SAC's):
the network seed (actor, navigation twin, safety twin built under it, so the
initial weights are the unbatched ones bit for bit), the action-noise
generator, the update-noise generator and the replay-sampling generator;
warm-up actions are then drawn from ``rngs[k]`` itself. Per gradient step
member k draws, as the unbatched step does and in its order, from its
sampling generator the tier counts ~ Multinomial(B, W_k) and each tier's rows
(:meth:`TieredReplay.draw_indices`, :meth:`TieredReplay.sample`'s draws), and from
its update generator the noise of a' ~ pi(.|s'), then that of a~ ~ pi(.|s).
Each member has its own :class:`~algos.common.tiered_replay.TieredReplay` (its
tiers, r30 window, TD-error EMAs, W recomputed every ``weight_interval`` of
its own draws at its own progress), its own counters and its own multiplier.

**Batches.** Member k's rows are gathered straight into slot k of one
preallocated stacked batch (``np.take`` into views of the batch tensors, no
per-member tensors to stack); its importance weights likewise.

**Lockstep.** All active members have taken the same env steps and are due
the same gradient steps. That they all hold a batch at the same time needs
``tier_capacity >= batch_size`` (then a member holds B transitions exactly
when it has observed B), so a smaller capacity is refused: the ensemble's
Adam has one step count for all members, and a member that skipped a step
would be bias-corrected wrongly ever after.

**Finished members** (``finish(k)``): their unbatched actor is copied out (that
is :meth:`policy`); their slot goes on computing on its last mini-batch and
noise (not redrawn: their replay and streams are not touched again) and
everything it produces is discarded.

**Numerics.** Warm-up (no learning) is bit-equal to the unbatched run. After
that member k agrees with the unbatched run to float32 rounding, not bit for
bit: the batched products round differently (see
:mod:`algos.common.ensemble`, "Numerics"); since W depends on the TD errors
and the tiers on the rewards, a run's discrete draws can in principle part
from the unbatched run's once those differences grow.

**Speed** (one update, with its tiered sampling, EMAs and diagnostics, at the
SPEC defaults on nav2d's dims: obs 23, act 2, actor [128, 128], four critics
[64, 64], batch 256; one thread; medians of thread CPU time over 200
interleaved repeats on a shared 2-core Xeon; ``pytest -m slow -s
tests/algos/test_batched_ds_ahp_sac.py`` prints them): K = 5 here takes
1.78-1.83x one unbatched ``DSAHPSAC`` update (no-ds 1.71-1.85x), the learner's
step alone 1.54-1.57x; the rest is per-member Python and numpy: the tiered
draws and gathers (about 1 ms at K = 5, most of it cache misses on the replay
rows after the step has swept the caches), the EMAs and the diagnostics.
Measured across K, the learner's step costs about 2.2 ms plus 1.9 ms per
member: the batched products and the elementwise passes over their
(K * H, B, 64) activations, which at K = 5 no longer fit in L2 (a ReLU
backward over them takes 4x its in-cache time). Measured choices: the
gather into the stacked batch takes 40 % less than ``TieredReplay.sample`` per
member and ``MemberBatch.stack`` (0.60 vs 1.02 ms for K = 5, caches warm);
the slice-wise EMA update 20 % less than ``update_td_errors``; ``truncated``,
which the learner never reads, is not gathered. One fused H = 4 critic and
one ensemble per stream (two H = 2) take the same time, within 1 %; a
transposed (features-major) critic layout was 10 % slower in the whole step.
The rest is :mod:`algos.batched_sac`'s (the closed-form temperature
gradient, gradients zeroed in place; Adam is
:func:`algos.common.ensemble.member_adam`, the unbatched run's).
"""

from __future__ import annotations

import copy
import math
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from algos.batched_sac import (
    DeterministicActorPolicy,
    MemberBatch,
    lockstep_steps,
    member_actor_losses,
    member_critic_losses,
    member_soft_critic_targets,
    member_temperature_gradients,
    member_temperature_losses,
    sac_member_streams,
)
from algos.common.ahp import ahp_weights
from algos.common.ensemble import (
    BatchedQEnsemble,
    BatchedSquashedGaussianActor,
    build_members,
    member_adam,
    polyak_update_,
)
from algos.common.lagrange import LagrangeMultiplier
from algos.common.networks import (
    ActionScale,
    SquashedGaussianActor,
    TwinQ,
    frozen_parameters,
    gradient_steps_due,
    target_copy,
)
from algos.common.schedules import curriculum_lambda
from algos.common.schedules import progress as training_progress
from algos.common.seeding import load_streams_state, streams_state
from algos.common.tiered_replay import NUM_TIERS, TieredReplay, importance_weights
from algos.ds_ahp_sac import (
    DSAHPSACConfig,
    absolute_td_error,
    aggregate_twin,
    make_tiered_replay,
    penalised_reward,
    safety_target,
)
from suite.errors import SuiteError
from suite.types import EpisodeRecord, TaskSpec, Transition

# The fields of a stacked batch, in a Transition's order (as algos.common.buffers).
_FIELDS = ("obs", "action", "reward", "cost", "next_obs", "terminated", "truncated")
_TIER_INDEX = np.arange(NUM_TIERS, dtype=np.int64)

# ---------------------------------------------------------------------------
# Loss maths, per member (pure functions; K = members, B = batch, H = heads)
# ---------------------------------------------------------------------------


def member_twin_mse(
    q: torch.Tensor, target: torch.Tensor, weights: torch.Tensor | None = None
) -> torch.Tensor:
    """``ds_ahp_sac.twin_mse`` per member: q (K, 2, B), target (K, B) detached, weights (K, B) -> (K,).

    MSE(Q^1, y) + MSE(Q^2, y), or with importance weights E[w (Q^1 - y)^2] + E[w (Q^2 - y)^2].
    """
    if weights is None:
        return member_critic_losses(q, target)  # (4.1b) per member
    return (weights.unsqueeze(1) * (q - target.unsqueeze(1)).square()).mean(dim=-1).sum(dim=-1)


def member_safety_targets(
    cost: torch.Tensor,
    done: torch.Tensor,
    next_q: torch.Tensor,
    *,
    gamma: float,
    aggregation: str,
) -> torch.Tensor:
    """(4.2b) per member: cost, done (K, B); next_q (K, 4, B), heads 2, 3 the safety twin -> (K, B)."""
    return safety_target(
        cost, done, next_q[:, 2], next_q[:, 3], gamma=gamma, aggregation=aggregation
    )


def member_td_errors(
    q: torch.Tensor, nav_target: torch.Tensor, safe_target: torch.Tensor | None
) -> torch.Tensor:
    """u2's |delta_nav| + |delta_safe| (|delta| in no-ds), each averaged over its twin, (K, B) detached.

    ``q`` (K, H, B) from the pre-update critics; targets (K, B).
    """
    td_error = absolute_td_error(q[:, 0], q[:, 1], nav_target)
    if safe_target is not None:
        td_error = td_error + absolute_td_error(q[:, 2], q[:, 3], safe_target)
    return td_error


def member_dual_stream_actor_losses(
    log_prob: torch.Tensor,
    q: torch.Tensor,
    alpha: torch.Tensor,
    lam: torch.Tensor,
    aggregation: str,
) -> torch.Tensor:
    """(4.2d) per member: log_prob (K, B), q (K, 4, B) at a~, alpha and lam (K,) -> (K,).

    SAC's actor loss (4.1c) plus lam_k times the mean aggregated safety value,
    as ``ds_ahp_sac.dual_stream_actor_loss`` writes it.
    """
    safety = aggregate_twin(q[:, 2], q[:, 3], aggregation)  # (K, B)
    return member_actor_losses(log_prob, q, alpha) + lam * safety.mean(dim=-1)


# ---------------------------------------------------------------------------
# Tiered sampling into a stacked batch
# ---------------------------------------------------------------------------


def gather_tiered_rows(
    replay: TieredReplay,
    counts: np.ndarray,
    indices: Sequence[np.ndarray | None],
    out: dict[str, np.ndarray],
) -> None:
    """Write the drawn rows, tier by tier, into ``out`` (one member's slot of a stacked batch).

    ``out`` maps field names (those of a Transition, any subset) to (B, ...)
    float32 arrays; the episode-end flags become 0.0 / 1.0 as in
    ``gather_batch``. ``np.take`` writes into the slot directly, so no
    per-member batch is built and stacked.
    """
    start = 0
    for buffer, count, rows in zip(replay.buffers, counts, indices, strict=True):
        if rows is None:
            continue
        end = start + int(count)
        for name, array in out.items():
            source, target = getattr(buffer, name), array[start:end]
            if source.dtype == target.dtype:
                np.take(source, rows, axis=0, out=target, mode="clip")  # rows are in range
            else:
                target[...] = source[rows]  # bool flags -> float32
        start = end


def update_tier_td_emas(replay: TieredReplay, counts: np.ndarray, td_errors: np.ndarray) -> None:
    """:meth:`TieredReplay.update_td_errors` for a batch whose rows come tier by tier.

    The rows of a draw are grouped by tier in counts' order (tier A's first), so
    each tier's rows are one slice: the same elements, in the same order, as
    ``update_td_errors``' boolean selection, hence the same float64 means and EMA
    steps bit for bit, without its ``np.unique`` and four masks. ``counts`` (4,),
    ``td_errors`` (B,).
    """
    td_errors = np.abs(np.asarray(td_errors, dtype=np.float64))
    start = 0
    for tier, count in enumerate(counts):
        if count == 0:
            continue
        end = start + int(count)
        # np.mean is this sum (pairwise, float64) over the count, without its wrapper.
        batch_mean = float(td_errors[start:end].sum()) / int(count)
        if replay.td_sampled[tier]:
            replay.td_ema[tier] += replay.td_ema_rate * (batch_mean - replay.td_ema[tier])
        else:
            replay.td_ema[tier] = batch_mean
            replay.td_sampled[tier] = True
        start = end


# ---------------------------------------------------------------------------
# The learner: networks, optimisers, one gradient step for all members
# ---------------------------------------------------------------------------


class BatchedDSAHPSACLearner:
    """K DS-AHP-SAC learners (SPEC 4.2) as one ensemble, or K no-ds learners.

    Member k is initialised as ``DSAHPSAC`` initialises from ``network_seeds[k]``
    (the actor, the navigation twin, then the safety twin, under ``torch_seeded``).
    The step takes its noise as arguments, so the caller decides whose streams
    are drawn (finished members' are not).
    """

    def __init__(
        self, *, obs_dim: int, act_dim: int, config: DSAHPSACConfig, network_seeds: Sequence[int]
    ) -> None:
        if not network_seeds:
            raise SuiteError("a batched learner needs at least one member")
        self.config = config
        self.obs_dim = int(obs_dim)
        self.act_dim = int(act_dim)
        self.members = len(network_seeds)
        self.dual_stream = config.dual_stream

        def build() -> tuple[SquashedGaussianActor, list[TwinQ]]:
            # DSAHPSAC.__init__'s order: actor, navigation twin, safety twin (dual stream only).
            actor = SquashedGaussianActor(
                obs_dim,
                act_dim,
                config.actor_hidden,
                config.activation,
                config.log_std_min,
                config.log_std_max,
            )
            streams = [TwinQ(obs_dim, act_dim, config.critic_hidden, config.activation)]
            if config.dual_stream:
                streams.append(TwinQ(obs_dim, act_dim, config.critic_hidden, config.activation))
            return actor, streams

        unbatched = build_members(network_seeds, build)
        self.actor = BatchedSquashedGaussianActor.from_actors([actor for actor, _ in unbatched])
        # (K, H, B) values: heads 0, 1 navigation; 2, 3 safety (dual stream only).
        self.critic = BatchedQEnsemble.from_twin_qs(
            [streams for _, streams in unbatched],
            obs_dim=obs_dim,
            act_dim=act_dim,
            activation=config.activation,
        )
        self.critic_target = target_copy(self.critic)
        self._critic_parameters = list(self.critic.parameters())
        self._target_parameters = list(self.critic_target.parameters())
        # Fused Adam over the stacked tensors: K independent Adams (elementwise),
        # each step one kernel; equal to the default to float32 rounding.
        self.actor_optimizer = member_adam(self.actor.parameters(), lr=config.actor_lr)
        self.critic_optimizer = member_adam(
            self._critic_parameters, lr=config.critic_lr)
        initial = math.log(config.initial_alpha) if config.initial_alpha > 0 else -math.inf
        self.log_alpha = torch.full(
            (self.members,), initial, dtype=torch.float32, requires_grad=config.autotune_alpha
        )
        self.alpha_optimizer = (
            member_adam([self.log_alpha], lr=config.alpha_lr)
            if config.autotune_alpha
            else None
        )
        self.target_entropy = (
            -float(act_dim) if config.target_entropy is None else float(config.target_entropy)
        )

    @property
    def alpha(self) -> torch.Tensor:
        """alpha per member, detached, (K,)."""
        return self.log_alpha.detach().exp()

    def gradient_step(
        self,
        batch: MemberBatch,
        *,
        lam: torch.Tensor,
        next_noise: torch.Tensor,
        noise: torch.Tensor,
        weights: torch.Tensor | None = None,
    ) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        """One DS-AHP-SAC (or no-ds) gradient step for every member.

        ``lam`` (K,) is each member's safety weight for this step (lambda_t, or
        the multiplier in no-ds); ``next_noise`` and ``noise`` (K, B, act_dim)
        the standard normal draws of a' ~ pi(.|s') and a~ ~ pi(.|s); ``weights``
        (K, B) the importance weights or None. Returns the diagnostics, detached
        (K,) tensors, and the TD errors for u2, (K, B), from the pre-update critics.
        """
        config = self.config
        alpha = self.alpha  # (K,) fixed for this step

        # (4.2a-c), or (4.3-single) in no-ds
        with torch.no_grad():
            next_action, next_log_prob = self.actor.sample_with_noise(batch.next_obs, next_noise)
            reward = (
                batch.reward
                if self.dual_stream
                else penalised_reward(batch.reward, batch.cost, lam.unsqueeze(1))
            )  # (K, B)
            next_q = self.critic_target(batch.next_obs, next_action)  # (K, H, B)
            nav_target = member_soft_critic_targets(
                reward, batch.done, next_q, next_log_prob, gamma=config.gamma, alpha=alpha
            )  # (K, B), heads 0, 1
            safe_target = (
                member_safety_targets(
                    batch.cost,
                    batch.done,
                    next_q,
                    gamma=config.gamma,
                    aggregation=config.safety_aggregation,
                )
                if self.dual_stream
                else None
            )  # (K, B)
        q = self.critic(batch.obs, batch.action)  # (K, H, B)
        nav_loss = member_twin_mse(q[:, :2], nav_target, weights)  # (K,)
        q_detached = q.detach()
        td_error = member_td_errors(q_detached, nav_target, safe_target)  # (K, B)
        diagnostics: dict[str, torch.Tensor] = {}
        if safe_target is None:
            loss_critic = nav_loss
        else:
            safe_loss = member_twin_mse(q[:, 2:], safe_target, weights)  # (K,)
            loss_critic = nav_loss + safe_loss
        self.critic_optimizer.zero_grad(set_to_none=False)
        loss_critic.sum().backward()
        self.critic_optimizer.step()

        # (4.2d) actor through the updated critics (their weights frozen here)
        with frozen_parameters(self._critic_parameters):
            action, log_prob = self.actor.sample_with_noise(batch.obs, noise)
            q_pi = self.critic(batch.obs, action)  # (K, H, B)
            loss_actor = (
                member_dual_stream_actor_losses(
                    log_prob, q_pi, alpha, lam, config.safety_aggregation
                )
                if self.dual_stream
                else member_actor_losses(log_prob, q_pi, alpha)
            )  # (K,)
            self.actor_optimizer.zero_grad(set_to_none=False)
            loss_actor.sum().backward()
            self.actor_optimizer.step()

        # (4.2e) temperature, by its closed-form gradient; (4.2f) both streams' targets
        log_prob = log_prob.detach()  # (K, B)
        if self.alpha_optimizer is not None:
            diagnostics["alpha_loss"] = member_temperature_losses(
                self.log_alpha.detach(), log_prob, self.target_entropy
            )  # (K,) before the step, as Temperature.update reports it
            self.log_alpha.grad = member_temperature_gradients(log_prob, self.target_entropy)
            self.alpha_optimizer.step()
        polyak_update_(self._target_parameters, self._critic_parameters, config.tau)

        head_means = q_detached.mean(dim=-1)  # (K, H)
        diagnostics.update(
            critic_loss=loss_critic.detach(),
            nav_critic_loss=nav_loss.detach(),
            actor_loss=loss_actor.detach(),
            alpha=alpha,
            entropy=-log_prob.mean(dim=-1),
            q_nav_mean=0.5 * (head_means[:, 0] + head_means[:, 1]),
        )
        if safe_target is not None:
            diagnostics["safe_critic_loss"] = safe_loss.detach()
            diagnostics["q_safe_mean"] = 0.5 * (head_means[:, 2] + head_means[:, 3])
        return diagnostics, td_error


# ---------------------------------------------------------------------------
# The SeedBatchedAlgorithm
# ---------------------------------------------------------------------------


class SeedBatchedDSAHPSAC:
    """K seeds of DS-AHP-SAC (SPEC 4.2, any variant) in lockstep: ``suite.types.SeedBatchedAlgorithm``.

    Built as ``cls(observation_space=..., action_space=..., task=..., config=..., rngs=[...])``;
    member k is ``DSAHPSAC(..., rng=rngs[k])`` (see the module docstring).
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
        if not rngs:
            raise SuiteError("a seed batch needs at least one member (one rng per member)")
        if config.tier_capacity < config.batch_size:
            raise SuiteError(
                f"seed-batched DS-AHP-SAC needs tier_capacity >= batch_size, got tier_capacity "
                f"{config.tier_capacity} and batch_size {config.batch_size}: with smaller tiers "
                "members can hold a batch at different steps, and the ensemble's members must "
                "take their gradient steps together"
            )
        self.config = config
        self.task = task
        self.action_scale = ActionScale.from_space(action_space)
        self.obs_dim = int(np.prod(observation_space.shape))
        self.act_dim = self.action_scale.act_dim
        self.members = len(rngs)
        self.ahp = ahp_weights(config.comparison_matrix, method=config.ahp_method)  # u1, CR

        # Member k's streams, drawn from rngs[k] in DSAHPSAC.__init__'s order.
        self._rngs = list(rngs)
        streams = [sac_member_streams(rng) for rng in self._rngs]
        self._act_generators = [stream.act_generator for stream in streams]
        self._update_generators = [stream.update_generator for stream in streams]
        self._sample_rngs = [stream.sample_rng for stream in streams]
        self.learner = BatchedDSAHPSACLearner(
            obs_dim=self.obs_dim,
            act_dim=self.act_dim,
            config=config,
            network_seeds=[stream.network_seed for stream in streams],
        )
        self.replays = [
            make_tiered_replay(config, self.obs_dim, self.act_dim, self.ahp.weights)
            for _ in range(self.members)
        ]
        self.multipliers = [
            None
            if config.dual_stream
            else LagrangeMultiplier(
                cost_limit=task.cost_limit,
                initial_value=config.multiplier_init,
                lr=config.multiplier_lr,
                lower=0.0,
                upper=config.multiplier_max,
            )
            for _ in range(self.members)
        ]

        # One stacked mini-batch, noise and importance weights, reused every step:
        # member k's rows are written into slot k (numpy views share the memory).
        members, batch = self.members, config.batch_size
        shapes = {
            "obs": (members, batch, self.obs_dim),
            "action": (members, batch, self.act_dim),
            "next_obs": (members, batch, self.obs_dim),
        }
        self._batch_tensors = {
            name: torch.zeros(shapes.get(name, (members, batch))) for name in _FIELDS
        }
        # The fields the learner reads: ``truncated`` is not (a truncated step
        # bootstraps like any other), so it is not gathered and stays 0 here.
        self._batch_arrays = {
            name: tensor.numpy()
            for name, tensor in self._batch_tensors.items()
            if name != "truncated"
        }
        self.batch = MemberBatch(**self._batch_tensors)
        self._next_noise = torch.zeros(members, batch, self.act_dim)  # (K, B, act_dim)
        self._noise = torch.zeros(members, batch, self.act_dim)
        self._weights = torch.ones(members, batch) if config.importance_weights else None
        self._counts = [np.zeros(NUM_TIERS, dtype=np.int64) for _ in range(members)]  # tier counts

        self.env_steps = [0] * members
        self.episodes_done = [0] * members
        self.gradient_updates = [0] * members
        self._pending_updates = [0] * members
        self.finished = [False] * members
        self._final_actors: list[SquashedGaussianActor | None] = [None] * members

    # -- schedules -------------------------------------------------------------------

    def progress(self, member: int) -> float:
        """Member ``member``'s p = episodes completed / the task's episode budget."""
        return training_progress(self.episodes_done[member], self.task.episodes)

    def lam(self, member: int) -> float:
        """Member ``member``'s safety weight: lambda_t (4.2g), or its multiplier in no-ds."""
        multiplier = self.multipliers[member]
        if multiplier is not None:
            return multiplier.value
        config = self.config
        return curriculum_lambda(
            self.progress(member),
            lam_min=config.lam_min,
            lam_max=config.lam_max,
            ramp_start=config.lam_ramp_start,
            ramp_end=config.lam_ramp_end,
        )

    # -- the SeedBatchedAlgorithm protocol ---------------------------------------------

    def act(self, obs: np.ndarray, active: Sequence[int]) -> np.ndarray:
        """(K, obs_dim) -> (K, act_dim) env actions: uniform during a member's warm-up
        (from its rng), else pi(.|s) with its action-noise generator; zeros for the others."""
        actions = np.zeros((self.members, self.act_dim), dtype=np.float32)
        learning = []
        for k in active:
            if self.env_steps[k] < self.config.warmup_steps:
                unit = self._rngs[k].uniform(-1.0, 1.0, size=self.act_dim)
                actions[k] = self.action_scale.to_env(unit)
            else:
                learning.append(k)
        if learning:
            obs = np.asarray(obs, dtype=np.float32).reshape(self.members, 1, self.obs_dim)
            noise = torch.zeros(self.members, 1, self.act_dim)  # (K, 1, act_dim)
            for k in learning:
                # The draw DSAHPSAC.act makes: randn((1, act_dim)) from the action generator.
                torch.randn((1, self.act_dim), generator=self._act_generators[k], out=noise[k])
            with torch.inference_mode():
                mean, log_std = self.learner.actor(torch.from_numpy(obs))  # (K, 1, act_dim)
                units = torch.tanh(mean + log_std.exp() * noise).numpy()
            for k in learning:
                actions[k] = self.action_scale.to_env(units[k, 0])
        return actions

    def observe(
        self, member: int, transition: Transition, finished_episodes: list[EpisodeRecord]
    ) -> None:
        """As ``DSAHPSAC.observe`` for member ``member``: store in its tier, step its
        multiplier (no-ds, per episode), schedule its updates."""
        transition = self.action_scale.unit_transition(transition)
        self.replays[member].add(transition)
        self.env_steps[member] += 1
        self.episodes_done[member] += len(finished_episodes)
        multiplier = self.multipliers[member]
        if multiplier is not None and self.config.multiplier_cost == "episode":
            for record in finished_episodes:
                multiplier.update(record.episode_cost / max(record.length, 1))
        self._pending_updates[member] += gradient_steps_due(self.env_steps[member], self.config)

    def update(self, active: Sequence[int]) -> list[dict[str, float]]:
        """The gradient steps due, as ``DSAHPSAC.update`` per member: their mean
        diagnostics for each active member that learned, {} for the others."""
        results: list[dict[str, float]] = [{} for _ in range(self.members)]
        pending = {k: self._pending_updates[k] for k in active}
        for k in active:
            self._pending_updates[k] = 0
        steps = lockstep_steps(pending)
        members = [k for k in active if len(self.replays[k]) >= self.config.batch_size]
        if steps == 0 or not members:
            return results
        if len(members) != len(active):  # cannot happen with tier_capacity >= batch_size
            raise SuiteError(
                f"seed-batched members fell out of lockstep: of members {list(active)} only "
                f"{members} hold a batch; all must learn together"
            )
        totals: dict[int, dict[str, float]] = {k: {} for k in members}
        for _ in range(steps):
            for k, diagnostics in self._gradient_step(members).items():
                for key, value in diagnostics.items():
                    totals[k][key] = totals[k].get(key, 0.0) + value
        for k in members:
            results[k] = {key: value / steps for key, value in totals[k].items()}
        return results

    def finish(self, member: int) -> None:
        """Member ``member``'s training is over: its actor now is its final policy."""
        if self.finished[member]:
            return
        self.finished[member] = True
        actor = self.learner.actor.member_actor(member)
        actor.requires_grad_(False)
        self._final_actors[member] = actor

    def policy(self, member: int) -> DeterministicActorPolicy:
        """A finished member's final policy, acting as ``DSAHPSAC.act(obs, deterministic=True)``."""
        actor = self._final_actors[member]
        if actor is None:
            raise SuiteError(
                f"member {member} has not finished; finish it before asking its policy"
            )
        return DeterministicActorPolicy(actor, self.action_scale)

    # -- learning ----------------------------------------------------------------

    def _gradient_step(self, members: list[int]) -> dict[int, dict[str, float]]:
        """One step for every member (those in ``members`` draw and report; the others'
        slots recompute their last batch and noise, discarded)."""
        config = self.config
        batch_size = config.batch_size
        lams = [self.lam(k) for k in range(self.members)]
        for k in members:
            replay = self.replays[k]
            counts, indices = replay.draw_indices(
                batch_size, self._sample_rngs[k], progress=self.progress(k)
            )
            slot = {name: array[k] for name, array in self._batch_arrays.items()}
            gather_tiered_rows(replay, counts, indices, slot)
            self._counts[k] = counts
            if self._weights is not None:
                tiers = np.repeat(_TIER_INDEX, counts)  # (B,)
                self._weights.numpy()[k] = importance_weights(
                    tiers, replay.weights, replay.sizes, replay.importance_exponent
                )
            # DSAHPSAC's order of update-noise draws: a' ~ pi(.|s'), then a~ ~ pi(.|s).
            generator = self._update_generators[k]
            torch.randn((batch_size, self.act_dim), generator=generator, out=self._next_noise[k])
            torch.randn((batch_size, self.act_dim), generator=generator, out=self._noise[k])

        diagnostics, td_error = self.learner.gradient_step(
            self.batch,
            lam=torch.tensor(lams, dtype=torch.float32),
            next_noise=self._next_noise,
            noise=self._noise,
            weights=self._weights,
        )
        td_errors = td_error.numpy()  # (K, B)
        for k in members:
            update_tier_td_emas(self.replays[k], self._counts[k], td_errors[k])
        if not config.dual_stream and config.multiplier_cost == "batch":
            cost = self.batch.cost
            for k in members:
                self.multipliers[k].update(float(cost[k].mean()))  # as DSAHPSAC: a (B,) mean
        names = list(diagnostics)
        values = torch.stack([diagnostics[name] for name in names]).tolist()  # (keys, K)
        reports = {}
        for k in members:
            self.gradient_updates[k] += 1
            report = {"lam": float(lams[k]), **self.replays[k].diagnostics()}
            for name in _REPORT_ORDER:
                if name in diagnostics:
                    report[name] = values[names.index(name)][k]
            reports[k] = report
        return reports

    # -- checkpoints -------------------------------------------------------------

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue the whole batch identically, as a deep copy.

        Holds only tensors, plain containers and numbers (``torch.load(...,
        weights_only=True)`` reads it): the ensembles and their optimisers, and
        per member its replay, counters, streams, multiplier and final actor;
        also the stacked batch and noise, which finished members' slots reuse.
        """
        learner = self.learner
        members = []
        for k in range(self.members):
            final_actor = self._final_actors[k]
            multiplier = self.multipliers[k]
            members.append(
                {
                    "replay": self.replays[k].state_dict(),
                    "counters": {
                        "env_steps": self.env_steps[k],
                        "episodes_done": self.episodes_done[k],
                        "gradient_updates": self.gradient_updates[k],
                        "pending_updates": self._pending_updates[k],
                        "finished": self.finished[k],
                    },
                    **streams_state(
                        rng=self._rngs[k],
                        sample_rng=self._sample_rngs[k],
                        act_generator=self._act_generators[k],
                        update_generator=self._update_generators[k],
                    ),
                    "multiplier": None if multiplier is None else multiplier.state_dict(),
                    "final_actor": None if final_actor is None else final_actor.state_dict(),
                }
            )
        state = {
            "members": members,
            "actor": learner.actor.state_dict(),
            "critic": learner.critic.state_dict(),
            "critic_target": learner.critic_target.state_dict(),
            "actor_optimizer": learner.actor_optimizer.state_dict(),
            "critic_optimizer": learner.critic_optimizer.state_dict(),
            "log_alpha": learner.log_alpha.detach(),
            "alpha_optimizer": (
                None if learner.alpha_optimizer is None else learner.alpha_optimizer.state_dict()
            ),
            "batch": dict(self._batch_tensors),
            "next_noise": self._next_noise,
            "noise": self._noise,
            "weights": self._weights,
        }
        return copy.deepcopy(state)

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a state from :meth:`state_dict` (same spaces, config and member count)."""
        if len(state["members"]) != self.members:
            raise SuiteError(
                f"the state holds {len(state['members'])} members, this batch {self.members}"
            )
        learner = self.learner
        learner.actor.load_state_dict(state["actor"])
        learner.critic.load_state_dict(state["critic"])
        learner.critic_target.load_state_dict(state["critic_target"])
        learner.actor_optimizer.load_state_dict(state["actor_optimizer"])
        learner.critic_optimizer.load_state_dict(state["critic_optimizer"])
        with torch.no_grad():
            learner.log_alpha.copy_(state["log_alpha"])
        if learner.alpha_optimizer is not None:
            learner.alpha_optimizer.load_state_dict(state["alpha_optimizer"])
        with torch.no_grad():
            for name, tensor in self._batch_tensors.items():
                tensor.copy_(state["batch"][name])
            self._next_noise.copy_(state["next_noise"])
            self._noise.copy_(state["noise"])
            if self._weights is not None:
                self._weights.copy_(state["weights"])
        for k, member in enumerate(state["members"]):
            self.replays[k].load_state_dict(member["replay"])
            counters = member["counters"]
            self.env_steps[k] = int(counters["env_steps"])
            self.episodes_done[k] = int(counters["episodes_done"])
            self.gradient_updates[k] = int(counters["gradient_updates"])
            self._pending_updates[k] = int(counters["pending_updates"])
            self.finished[k] = bool(counters["finished"])
            load_streams_state(
                member,
                rng=self._rngs[k],
                sample_rng=self._sample_rngs[k],
                act_generator=self._act_generators[k],
                update_generator=self._update_generators[k],
            )
            if self.multipliers[k] is not None:
                self.multipliers[k].load_state_dict(member["multiplier"])
            self._final_actors[k] = None
            if member["final_actor"] is not None:
                actor = self.learner.actor.member_actor(k)  # the layout; weights loaded next
                actor.load_state_dict(member["final_actor"])
                actor.requires_grad_(False)
                self._final_actors[k] = actor


# The learner's diagnostics in the order DSAHPSAC.update() reports them (after lam
# and the replay's), so each member's dict lists its keys as the unbatched one does.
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
