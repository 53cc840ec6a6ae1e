"""Seed-batched SAC-Lagrangian, SPEC 4.3: K runs of ``sac-lag`` or ``sac-lag-single`` at once.

The equations are :mod:`algos.sac_lag`'s (4.3a)-(4.3g), applied to every member
k = 1..K of an ensemble (:mod:`algos.common.ensemble`) with its own mini-batch,
its own temperature alpha_k, its own multiplier lam_k and its own noise
streams; expectations are batch means within a member and the optimised
objective is the sum over members, so member k's parameters get exactly the
gradient of its own loss (see :mod:`algos.batched_sac`). Both forms, by
``config.critic`` as in :class:`algos.sac_lag.SACLagrangian`:

``critic="separate-cost-critic"`` (``sac-lag``, and its ``cost-min`` variant):
member k's reward twin and cost twin are the four heads of one
:class:`BatchedQEnsemble` (heads 0, 1 = Q_r^1, Q_r^2; 2, 3 = Q_c^1, Q_c^2),
with one target copy of it, so every critic pass is three batched products
for both twins:

    (4.3a) y_r,k = r_k + gamma (1 - done_k) (min_i Q_r_targ,k^i(s', a') - alpha_k log pi_k(a'|s'))
    (4.3b) y_c,k = c_k + gamma (1 - done_k) agg_i Q_c_targ,k^i(s', a')
    (4.3c) L_Q   = sum_k [sum_i MSE(Q_r,k^i, y_r,k) + sum_i MSE(Q_c,k^i, y_c,k)]
    (4.3d) L_pi  = sum_k E[alpha_k log pi_k(a~|s) - min_i Q_r,k^i(s, a~) + lam_k agg_i Q_c,k^i(s, a~)]

``critic="penalised-reward"`` (``sac-lag-single``): one twin per member (H = 2),

    (4.3f) y_k = (r_k - lam_k c_k) + gamma (1 - done_k) (min_i Q_targ,k^i(s', a') - alpha_k log pi_k(a'|s'))
           L_Q = sum_k sum_i MSE(Q_k^i, y_k);  L_pi: SAC's (4.1c) per member

then (4.3e) alpha_k by (4.1d) and the polyak targets, and the multiplier of
member k, from member k's data only:

    (4.3g) lam_k <- clip(lam_k + lr (J_c,k - d), 0, lam_max)

one :class:`LagrangeMultiplier` per member, stepped by ``observe`` on each
of member k's finished episodes (``multiplier_cost="episode"``) or after each
gradient step on the mean cost of member k's mini-batch (``"batch"``), as the
unbatched class does. A gradient step uses each lam_k at its start.

**Reuse.** The targets are :mod:`algos.sac_lag`'s own pure functions
(``soft_critic_target``, ``cost_target``, ``penalised_target``: elementwise,
so (K, B) tensors with alpha and lam as (K, 1) columns give every member's
target at once); the per-member means are :mod:`algos.batched_sac`'s
(``member_critic_losses``, ``member_actor_losses``, temperature), plus lam_k
times the mean of ``ds_ahp_sac.aggregate_twin``'s aggregate for (4.3d).

**One Adam for both critics.** The unbatched class steps two Adams (reward
and cost critic, both at ``critic_lr``) once per gradient step each; one
fused Adam over the four-head ensemble is the same (Adam is elementwise, and
their step counts are always equal), with one backward pass of
L_r + L_c: the two losses reach disjoint heads, so each head gets exactly the
gradient of its own loss.

**Member k is the unbatched run with its seed.** Member k draws from
``rngs[k]`` what ``SACLagrangian.__init__`` draws from its rng, in its order
(:func:`algos.batched_sac.sac_member_streams`: the network seed, under which
the actor, the reward twin and then the cost twin are built, so member k's
initial weights are bit-equal to the unbatched run's; the action-noise,
update-noise and replay-sampling generators); warm-up actions come from
``rngs[k]`` itself. Once learning starts, member k agrees with the unbatched
run to float32 rounding (the batched products round differently).

**Finished members** (``finish``): the final actor is copied out (what
``policy`` acts with); the slot goes on computing on an all-zero mini-batch
(set at ``finish``, so it is the same after a resume), its update noise still
drawn from its own generator; all it produces is discarded.

**Speed** (one whole gradient step, mini-batch sampling and diagnostics
included, at the SPEC defaults on nav2d's dims: obs 23, act 2, actor
[128, 128], critics [64, 64], batch 256; one thread; medians of thread CPU
time over interleaved repeats on a shared, loaded 2-core Xeon;
``pytest -m slow -s tests/algos/test_batched_sac_lag.py`` prints them):
``sac-lag`` K = 1 through :mod:`algos.sac_lag` 6.4-7.6 ms, K = 5 here
11.6-13.7 ms (1.6-1.9x); ``sac-lag-single`` K = 1 5.0-5.3 ms, K = 5 8.9-9.4 ms
(1.75-1.8x), measured with fused Adam, since replaced by
:func:`algos.common.ensemble.member_adam` (K-independence; a few % back).
Beyond :mod:`algos.batched_sac`'s measures (in-place activations,
closed-form alpha gradient), what bought time here (0.6-1.1 ms): alpha's
Adam as a group of the actor's Adam (one optimiser step fewer),
gradients zeroed by one ``torch._foreach_zero_`` over lists kept from the
start (``Optimizer.zero_grad`` regroups them every call), the step's noise
drawn straight into one preallocated tensor, and the mini-batch gathered into
preallocated arrays. Splitting the critic's first layer in the actor pass (so
that its backward computes d/da~ only over the action columns) saved under
1 % and is not used. What remains is compute: about half is the batched
products (140 GFLOP/s on these shapes), most of the rest one pass each over
(K * H, B, 64) activations (bias broadcast, ReLU and its backward).
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from algos.batched_sac import (
    DeterministicActorPolicy,
    MemberBatch,
    MemberStreams,
    lockstep_steps,
    member_actor_losses,
    member_critic_losses,
    member_temperature_gradients,
    member_temperature_losses,
    sac_member_streams,
)
from algos.common.buffers import ReplayBuffer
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
from algos.ds_ahp_sac import aggregate_twin
from algos.sac import soft_critic_target
from algos.sac_lag import (
    SACLagrangianConfig,
    cost_target,
    episode_cost_rate,
    penalised_target,
)
from suite.errors import SuiteError
from suite.types import EpisodeRecord, TaskSpec, Transition

# ---------------------------------------------------------------------------
# Loss maths, per member (K = members, B = batch)
# ---------------------------------------------------------------------------


def member_lagrangian_actor_losses(
    log_prob: torch.Tensor,
    q: torch.Tensor,
    alpha: torch.Tensor,
    lam: torch.Tensor,
    *,
    aggregation: str,
) -> torch.Tensor:
    """(4.3d) per member: log_prob (K, B), q (K, 4, B) at a~ (reward twin, cost twin), alpha and
    lam (K,) -> (K,): SAC's (4.1c) plus lam_k times the mean aggregated cost value, as
    ``sac_lag.lagrangian_actor_loss`` for each member."""
    cost_value = aggregate_twin(q[:, 2], q[:, 3], aggregation).mean(dim=-1)  # (K,)
    return member_actor_losses(log_prob, q[:, :2], alpha) + lam * cost_value


# ---------------------------------------------------------------------------
# The learner
# ---------------------------------------------------------------------------


def _zero_gradients(parameters: Sequence[torch.Tensor]) -> list[torch.Tensor]:
    """Give every parameter a zero ``.grad`` (backward accumulates into it); the list of them."""
    for parameter in parameters:
        parameter.grad = torch.zeros_like(parameter)
    return [parameter.grad for parameter in parameters]


class BatchedSACLagrangianLearner:
    """K SAC-Lagrangian learners (SPEC 4.3, either form) as one ensemble: networks,
    optimisers and the gradient step; the multipliers are the caller's (lam per step).

    Member k is initialised as ``SACLagrangian`` initialises from ``network_seeds[k]``
    (the actor, the reward twin, then the cost twin, under ``torch_seeded``) and draws
    its update noise from ``update_generators[k]``.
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
        if len(network_seeds) != len(update_generators) or not network_seeds:
            raise SuiteError(
                "a batched learner needs one network seed and one generator per member"
            )
        self.config = config
        self.obs_dim = int(obs_dim)
        self.act_dim = int(act_dim)
        self.members = len(network_seeds)
        self.separate_cost_critic = config.separate_cost_critic
        self.update_generators = list(update_generators)

        def build() -> tuple[SquashedGaussianActor, list[TwinQ]]:
            # SACLagrangian.__init__'s construction order: actor, reward twin, cost twin.
            actor = SquashedGaussianActor(
                obs_dim,
                act_dim,
                config.actor_hidden,
                config.activation,
                config.log_std_min,
                config.log_std_max,
            )
            twins = [TwinQ(obs_dim, act_dim, config.critic_hidden, config.activation)]
            if config.separate_cost_critic:
                twins.append(TwinQ(obs_dim, act_dim, config.critic_hidden, config.activation))
            return actor, twins

        unbatched = build_members(network_seeds, build)
        self.actor = BatchedSquashedGaussianActor.from_actors([actor for actor, _ in unbatched])
        # Heads 0, 1: the reward twin (on r - lam c in the penalised form); 2, 3: the cost twin.
        self.critic = BatchedQEnsemble.from_twin_qs(
            [twins for _, twins in unbatched],
            obs_dim=obs_dim,
            act_dim=act_dim,
            activation=config.activation,
        )
        self.critic_target = target_copy(self.critic)
        self._critic_parameters = list(self.critic.parameters())
        self._target_parameters = list(self.critic_target.parameters())
        # Elementwise, so K independent Adams (and, over the four heads, the unbatched
        # reward and cost critics' two Adams at one lr).
        self.critic_optimizer = member_adam(self._critic_parameters, lr=config.critic_lr)
        # alpha_k = exp(log_alpha[k]), (K,). Its Adam is a second parameter group of the
        # actor's (its own lr, its own moments: the same K scalar Adams as the unbatched
        # Temperature's), so that one optimiser step moves both: log_alpha's gradient is
        # closed-form in the actor pass's log pi, and the actor loss uses alpha's value
        # from the step's start, so the two steps are independent.
        initial = float(np.log(config.initial_alpha)) if config.initial_alpha > 0 else -float("inf")
        self.log_alpha = torch.full(
            (self.members,), initial, dtype=torch.float32, requires_grad=config.autotune_alpha
        )
        actor_groups = [{"params": list(self.actor.parameters()), "lr": config.actor_lr}]
        if config.autotune_alpha:
            actor_groups.append({"params": [self.log_alpha], "lr": config.alpha_lr})
        self.actor_optimizer = member_adam(actor_groups)
        # Gradients live in place from the start and are zeroed by one foreach call
        # (Optimizer.zero_grad regroups the tensors by device and dtype every call).
        self._critic_gradients = _zero_gradients(self._critic_parameters)
        self._actor_gradients = _zero_gradients(actor_groups[0]["params"])
        self.target_entropy = (
            -float(act_dim) if config.target_entropy is None else float(config.target_entropy)
        )
        self.gradient_updates = 0
        # Each step's two noise draws per member, (2, K, B, act_dim): [0] for a' at s', [1]
        # for a~ at s, drawn in that order from member k's update generator, as the
        # unbatched step draws them (each the randn((B, act_dim)) of SquashedGaussianActor).
        self._noise = torch.empty(2, self.members, config.batch_size, self.act_dim)

    @property
    def autotune_alpha(self) -> bool:
        return self.log_alpha.requires_grad

    @property
    def alpha(self) -> torch.Tensor:
        """alpha per member, detached, (K,)."""
        return self.log_alpha.detach().exp()

    def gradient_step(self, batch: MemberBatch, lam: torch.Tensor) -> dict[str, torch.Tensor]:
        """One SAC-Lagrangian gradient step for every member at multipliers ``lam`` (K,).

        Returns detached (K,) diagnostics under ``SACLagrangian``'s keys (``lam``
        and ``average_cost`` excepted, which belong to the multipliers).
        """
        config = self.config
        separate = self.separate_cost_critic
        alpha = self.alpha  # (K,) fixed for this step
        alpha_column, lam_column = alpha[:, None], lam[:, None]  # (K, 1): broadcast over B

        if self._noise.shape[2] != batch.obs.shape[1]:
            self._noise = torch.empty(2, self.members, batch.obs.shape[1], self.act_dim)
        noise = self._noise
        for k, generator in enumerate(self.update_generators):
            torch.randn(noise.shape[2:], generator=generator, out=noise[0, k])
            torch.randn(noise.shape[2:], generator=generator, out=noise[1, k])

        # (4.3a-c) or (4.3f): the critics, one a' ~ pi(.|s') shared by both twins
        with torch.no_grad():
            next_action, next_log_prob = self.actor.sample_with_noise(
                batch.next_obs, noise[0]
            )  # (K, B, act_dim), (K, B)
            next_q = self.critic_target(batch.next_obs, next_action)  # (K, H, B)
            if separate:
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
        reward_loss = member_critic_losses(q[:, :2], target)  # (K,)
        total = reward_loss
        if separate:
            cost_loss = member_critic_losses(q[:, 2:], target_cost)  # (K,)
            total = reward_loss + cost_loss
        torch._foreach_zero_(self._critic_gradients)
        total.sum().backward()
        self.critic_optimizer.step()

        # (4.3d) or (4.1c): the actor, through the updated critics (their weights frozen
        # here); (4.3e) alpha by its closed-form gradient, in the same optimiser step
        with frozen_parameters(self._critic_parameters):
            action, log_prob = self.actor.sample_with_noise(batch.obs, noise[1])
            q_pi = self.critic(batch.obs, action)  # (K, H, B)
            if separate:
                loss_actor = member_lagrangian_actor_losses(
                    log_prob, q_pi, alpha, lam, aggregation=config.cost_aggregation
                )  # (K,)
            else:
                loss_actor = member_actor_losses(log_prob, q_pi, alpha)  # (K,)
            torch._foreach_zero_(self._actor_gradients)
            loss_actor.sum().backward()
        log_prob = log_prob.detach()  # (K, B)
        diagnostics: dict[str, torch.Tensor] = {}
        if self.autotune_alpha:
            diagnostics["alpha_loss"] = member_temperature_losses(
                self.log_alpha.detach(), log_prob, self.target_entropy
            )  # (K,) before the step, as the unbatched class reports it
            self.log_alpha.grad = member_temperature_gradients(log_prob, self.target_entropy)
        self.actor_optimizer.step()
        polyak_update_(self._target_parameters, self._critic_parameters, config.tau)
        self.gradient_updates += 1

        head_means = q.detach().mean(dim=-1)  # (K, H)
        diagnostics.update(
            critic_loss=reward_loss.detach(),
            actor_loss=loss_actor.detach(),
            alpha=alpha,
            entropy=-log_prob.mean(dim=-1),
            q_mean=0.5 * (head_means[:, 0] + head_means[:, 1]),
        )
        if separate:
            diagnostics["cost_critic_loss"] = cost_loss.detach()
            diagnostics["q_cost_mean"] = 0.5 * (head_means[:, 2] + head_means[:, 3])
        return diagnostics


# ---------------------------------------------------------------------------
# The seed-batched algorithm (suite.types.SeedBatchedAlgorithm)
# ---------------------------------------------------------------------------

# SACLagrangian._gradient_step's diagnostics, in its order (those a form lacks are skipped).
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
# The fields of a stacked mini-batch, as ReplayBuffer names its arrays (float32; bool).
_FLOAT_FIELDS = ("obs", "action", "reward", "cost", "next_obs")
_FLAG_FIELDS = ("terminated", "truncated")


@dataclass
class _Member:
    """What one unbatched SACLagrangian holds besides its networks."""

    rng: np.random.Generator
    streams: MemberStreams
    buffer: ReplayBuffer
    multiplier: LagrangeMultiplier
    env_steps: int = 0
    episodes_done: int = 0
    gradient_updates: int = 0
    pending_updates: int = 0
    average_cost: float | None = None  # the last J_c given to the multiplier (4.3g)
    finished: bool = False
    final_actor: SquashedGaussianActor | None = None

    def step_multiplier(self, average_cost: float) -> None:
        self.average_cost = float(average_cost)
        self.multiplier.update(self.average_cost)


class SeedBatchedSACLagrangian:
    """K seeds of SAC-Lagrangian (SPEC 4.3, either form, any variant) in lockstep.

    Built as ``cls(observation_space=..., action_space=..., task=..., config=..., rngs=[...])``;
    member k is ``SACLagrangian(..., rng=rngs[k])``: :class:`BatchedSACLagrangianLearner`
    plus, per member, what the unbatched class does around its gradient step (warm-up,
    action noise, replay, the update schedule, the multiplier).
    """

    # Both forms: the config's ``critic`` picks one (the registry builds the config
    # from the unbatched class's Config, SACLagrangianSingleConfig for sac-lag-single).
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
        if not isinstance(observation_space, gym.spaces.Box):
            raise SuiteError(
                f"SAC-Lagrangian needs a Box observation space, got {observation_space!r}"
            )
        if not isinstance(config, SACLagrangianConfig):
            raise SuiteError(
                f"SAC-Lagrangian needs a SACLagrangianConfig, got {type(config).__name__}"
            )
        rngs = list(rngs)
        if not rngs:
            raise SuiteError("a seed batch needs at least one member (one rng per member)")
        self.config = config
        self.task = task
        self.action_scale = ActionScale.from_space(action_space)
        self.obs_dim = int(np.prod(observation_space.shape))
        self.act_dim = self.action_scale.act_dim
        self.members = len(rngs)

        # Member k's streams, drawn from rngs[k] in SACLagrangian.__init__'s order.
        streams = [sac_member_streams(rng) for rng in rngs]
        self.learner = BatchedSACLagrangianLearner(
            obs_dim=self.obs_dim,
            act_dim=self.act_dim,
            config=config,
            network_seeds=[stream.network_seed for stream in streams],
            update_generators=[stream.update_generator for stream in streams],
        )
        self._members = [
            _Member(
                rng,
                member_streams,
                ReplayBuffer(self.obs_dim, self.act_dim, config.buffer_capacity),
                LagrangeMultiplier(
                    cost_limit=task.cost_limit,
                    initial_value=config.multiplier_init,
                    lr=config.multiplier_lr,
                    lower=0.0,
                    upper=config.multiplier_max,
                ),
            )
            for rng, member_streams in zip(rngs, streams)
        ]

        # One stacked mini-batch, reused every step: member k's rows are slot k of
        # each array, and the tensors share the arrays' memory.
        members, batch = self.members, config.batch_size
        self._batch_arrays = {
            "obs": np.zeros((members, batch, self.obs_dim), dtype=np.float32),
            "action": np.zeros((members, batch, self.act_dim), dtype=np.float32),
            "reward": np.zeros((members, batch), dtype=np.float32),
            "cost": np.zeros((members, batch), dtype=np.float32),
            "next_obs": np.zeros((members, batch, self.obs_dim), dtype=np.float32),
            "terminated": np.zeros((members, batch), dtype=np.float32),
            "truncated": np.zeros((members, batch), dtype=np.float32),
        }
        self._batch = MemberBatch(
            **{name: torch.from_numpy(array) for name, array in self._batch_arrays.items()}
        )

    @property
    def separate_cost_critic(self) -> bool:
        return self.config.separate_cost_critic

    def lam(self, member: int) -> float:
        """Member ``member``'s Lagrange multiplier now."""
        return self._members[member].multiplier.value

    # -- the SeedBatchedAlgorithm protocol ---------------------------------------

    def act(self, obs: np.ndarray, active: Sequence[int]) -> np.ndarray:
        """(K, obs_dim) -> (K, act_dim): uniform during a member's warm-up (from its rng),
        else pi(.|s) with its own action noise; the rows of inactive members are zeros."""
        units = np.zeros((self.members, self.act_dim), dtype=np.float32)
        warmup = self.config.warmup_steps
        learning = []
        for k in active:
            member = self._members[k]
            if member.env_steps < warmup:
                # SACLagrangian.act's draw; float64, rounded to float32 as to_env does.
                units[k] = member.rng.uniform(-1.0, 1.0, size=self.act_dim)
            else:
                learning.append(k)
        if learning:
            # The draw SACLagrangian.act makes: randn((1, act_dim)) from the member's
            # action generator; the other rows' noise is zero and unused.
            noise = torch.zeros(self.members, 1, self.act_dim)
            for k in learning:
                noise[k] = torch.randn(
                    (1, self.act_dim), generator=self._members[k].streams.act_generator
                )
            obs_tensor = torch.as_tensor(
                np.asarray(obs, dtype=np.float32).reshape(self.members, 1, self.obs_dim)
            )
            with torch.inference_mode():
                mean, log_std = self.learner.actor(obs_tensor)  # (K, 1, act_dim) each
                # SquashedGaussianActor.sample_action's expression, without the log-prob.
                sampled = torch.tanh(mean + log_std.exp() * noise)[:, 0].numpy()
            units[learning] = sampled[learning]
        return self.action_scale.to_env(units)

    def observe(
        self, member: int, transition: Transition, finished_episodes: list[EpisodeRecord]
    ) -> None:
        """As ``SACLagrangian.observe`` for one member: store (action in the unit box), count,
        step its multiplier on each finished episode's cost rate, schedule updates."""
        state = self._members[member]
        transition = self.action_scale.unit_transition(transition)
        state.buffer.add(transition)
        state.env_steps += 1
        state.episodes_done += len(finished_episodes)
        config = self.config
        if config.multiplier_cost == "episode":
            for record in finished_episodes:
                state.step_multiplier(episode_cost_rate(record))
        state.pending_updates += gradient_steps_due(state.env_steps, config)

    def update(self, active: Sequence[int]) -> list[dict[str, float]]:
        """As ``SACLagrangian.update`` for every active member, their gradient steps together."""
        reports: list[dict[str, float]] = [{} for _ in range(self.members)]
        active = list(active)
        if not active:
            return reports
        pending = {k: self._members[k].pending_updates for k in active}
        for k in active:
            self._members[k].pending_updates = 0
        steps = lockstep_steps(pending)
        if steps == 0 or len(self._members[active[0]].buffer) < self.config.batch_size:
            return reports
        totals: list[dict[str, float]] = [{} for _ in range(self.members)]
        for _ in range(steps):
            for k, values in self._gradient_step(active).items():
                member_totals = totals[k]
                for key, value in values.items():
                    member_totals[key] = member_totals.get(key, 0.0) + value
        for k in active:
            reports[k] = {key: value / steps for key, value in totals[k].items()}
        return reports

    def finish(self, member: int) -> None:
        """Member ``member`` is done: copy out its final actor; its slot trains on zeros."""
        state = self._members[member]
        state.finished = True
        state.final_actor = self.learner.actor.member_actor(member)
        for array in self._batch_arrays.values():
            array[member] = 0.0

    def policy(self, member: int) -> DeterministicActorPolicy:
        """A finished member's final policy, acting as ``SACLagrangian.act(obs, deterministic=True)``."""
        final_actor = self._members[member].final_actor
        if final_actor is None:
            raise SuiteError(f"member {member} has not finished; it has no final policy yet")
        return DeterministicActorPolicy(final_actor, self.action_scale)

    # -- learning ----------------------------------------------------------------

    def _sample_batch(self, active: Sequence[int]) -> MemberBatch:
        """Member k's mini-batch into slot k: the indices ``SACLagrangian`` draws from its
        sampling stream (``buffer.sample_indices``), the rows its ``buffer.batch`` gathers."""
        arrays, batch_size = self._batch_arrays, self.config.batch_size
        for k in active:
            state = self._members[k]
            indices = state.buffer.sample_indices(batch_size, state.streams.sample_rng)
            for name in _FLOAT_FIELDS:  # gathered straight into slot k (indices are in range)
                np.take(
                    getattr(state.buffer, name), indices, axis=0, out=arrays[name][k], mode="clip"
                )
            for name in _FLAG_FIELDS:  # bool flags as the 0/1 float32 masks of Batch
                arrays[name][k] = getattr(state.buffer, name)[indices]
        return self._batch

    def _gradient_step(self, active: Sequence[int]) -> dict[int, dict[str, float]]:
        """One gradient step of every member; the diagnostics of the active ones, as
        ``SACLagrangian._gradient_step`` returns them."""
        config = self.config
        batch = self._sample_batch(active)
        lam_values = [state.multiplier.value for state in self._members]  # fixed for this step
        diagnostics = self.learner.gradient_step(
            batch, torch.tensor(lam_values, dtype=torch.float32)
        )
        keys = [key for key in DIAGNOSTICS if key in diagnostics]
        values = torch.stack([diagnostics[key] for key in keys]).tolist()  # one host copy
        if config.multiplier_cost == "batch":
            batch_costs = batch.cost.mean(dim=-1).tolist()  # (K,) as float(batch.cost.mean())
            for k in active:
                self._members[k].step_multiplier(batch_costs[k])
        reports: dict[int, dict[str, float]] = {}
        for k in active:
            state = self._members[k]
            state.gradient_updates += 1
            per_member = {key: row[k] for key, row in zip(keys, values)}
            report = {"lam": float(lam_values[k])}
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
        ``torch.save`` / ``torch.load(..., weights_only=True)``.
        """
        learner = self.learner
        members = []
        for state in self._members:
            members.append(
                {
                    "buffer": state.buffer.state_dict(),
                    "multiplier": state.multiplier.state_dict(),
                    "counters": {
                        "env_steps": state.env_steps,
                        "episodes_done": state.episodes_done,
                        "gradient_updates": state.gradient_updates,
                        "pending_updates": state.pending_updates,
                        "average_cost": state.average_cost,
                        "finished": state.finished,
                    },
                    "final_actor": (
                        None if state.final_actor is None else state.final_actor.state_dict()
                    ),
                    **state.streams.state(state.rng),
                }
            )
        return copy.deepcopy(
            {
                "critic_mode": self.config.critic,
                "actor": learner.actor.state_dict(),
                "critic": learner.critic.state_dict(),
                "critic_target": learner.critic_target.state_dict(),
                "actor_optimizer": learner.actor_optimizer.state_dict(),
                "critic_optimizer": learner.critic_optimizer.state_dict(),
                "log_alpha": learner.log_alpha.detach(),
                "gradient_updates": learner.gradient_updates,
                "members": members,
            }
        )

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a state from :meth:`state_dict` (same spaces, config and members)."""
        if len(state["members"]) != self.members:
            raise SuiteError(
                f"a checkpoint of {len(state['members'])} members cannot restore {self.members}"
            )
        if state["critic_mode"] != self.config.critic:
            raise SuiteError(
                f"a checkpoint of the {state['critic_mode']!r} critic cannot restore "
                f"a {self.config.critic!r} one"
            )
        learner = self.learner
        learner.actor.load_state_dict(state["actor"])
        learner.critic.load_state_dict(state["critic"])
        learner.critic_target.load_state_dict(state["critic_target"])
        learner.actor_optimizer.load_state_dict(state["actor_optimizer"])
        learner.critic_optimizer.load_state_dict(state["critic_optimizer"])
        with torch.no_grad():
            learner.log_alpha.copy_(state["log_alpha"])
        learner.gradient_updates = int(state["gradient_updates"])
        for arrays in self._batch_arrays.values():
            arrays[...] = 0.0
        for k, (member, saved) in enumerate(zip(self._members, state["members"])):
            member.buffer.load_state_dict(saved["buffer"])
            member.multiplier.load_state_dict(saved["multiplier"])
            counters = saved["counters"]
            member.env_steps = int(counters["env_steps"])
            member.episodes_done = int(counters["episodes_done"])
            member.gradient_updates = int(counters["gradient_updates"])
            member.pending_updates = int(counters["pending_updates"])
            average_cost = counters["average_cost"]
            member.average_cost = None if average_cost is None else float(average_cost)
            member.finished = bool(counters["finished"])
            member.final_actor = None
            if saved["final_actor"] is not None:
                member.final_actor = learner.actor.member_actor(k)
                member.final_actor.load_state_dict(saved["final_actor"])
            member.streams.load_state(saved, member.rng)
