"""Soft Actor-Critic, SPEC 4.1: K seeds at once (one seed is K = 1).

For every member k = 1..K of an ensemble (:mod:`algos.common.ensemble`), with
its own mini-batch, temperature alpha_k and noise streams; expectations are
batch means within a member, and the optimised objective is the sum over
members:

    (4.1a)  y_k        = r_k + gamma (1 - done_k) (min_i Q_targ,k^i(s'_k, a'_k) - alpha_k log pi_k(a'_k|s'_k))
    (4.1b)  L_Q        = sum_k sum_i MSE(Q_k^i(s_k, a_k), y_k)
    (4.1c)  L_pi       = sum_k E[alpha_k log pi_k(a~_k|s_k) - min_i Q_k^i(s_k, a~_k)]
    (4.1d)  L_alpha    = sum_k E[-log_alpha_k (log pi_k(a~_k|s_k) + H_target)]
    (4.1e)  theta_targ,k <- (1 - tau) theta_targ,k + tau theta_k

Member k's parameters enter only its own term and Adam is elementwise, so a
member's run does not depend on which or how many other seeds share its batch
(tested bit for bit). The order within a step: critics, then the actor through
the updated critics, then alpha, then the targets.

:class:`SACLearner` holds the networks, optimisers and the gradient step;
:class:`SAC` puts acting, per-member replay and the update schedule on top of
it as a :class:`suite.types.SeedBatchedAlgorithm`, which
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

from algos.common.buffers import Batch, ReplayBuffer
from algos.common.networks import (
    ActionScale,
    SquashedGaussianActor,
    frozen_parameters,
    gradient_steps_due,
)
from algos.common.sac_family import (
    DeterministicActorPolicy,
    MemberBatch,
    MemberStreams,
    SACConfig,
    SACFamilyLearner,
    actor_loss,
    lockstep_steps,
    soft_critic_target,
    twin_critic_loss,
)
from suite.errors import SuiteError
from suite.types import EpisodeRecord, TaskSpec, Transition

__all__ = ["SAC", "SACConfig", "SACLearner"]

# ---------------------------------------------------------------------------
# The learner
# ---------------------------------------------------------------------------


class SACLearner(SACFamilyLearner):
    """K SAC learners (SPEC 4.1) as one ensemble: one twin Q per member, the gradient step.

    Member k's actor, then its twin Q, are initialised under ``torch_seeded`` from
    ``network_seeds[k]``; it draws its update noise from ``update_generators[k]``.
    """

    def __init__(
        self,
        *,
        obs_dim: int,
        act_dim: int,
        config: SACConfig,
        network_seeds: Sequence[int],
        update_generators: Sequence[torch.Generator],
    ) -> None:
        super().__init__(
            obs_dim=obs_dim, act_dim=act_dim, config=config, network_seeds=network_seeds,
            update_generators=update_generators, twins=1,
        )

    def gradient_step(self, batch: MemberBatch) -> dict[str, torch.Tensor]:
        """One SAC gradient step for every member; diagnostics are detached (K,) tensors.

        Gradients are zeroed in place, one flat buffer per group (they are views of it).
        """
        config = self.config
        alpha = self.alpha  # (K,) fixed for this step

        # (4.1a-b) critics
        with torch.no_grad():
            next_action, next_log_prob = self.actor.sample(
                batch.next_obs, generators=self.update_generators
            )  # (K, B, act_dim), (K, B)
            next_q = self.critic_target(batch.next_obs, next_action)  # (K, 2, B)
            target = soft_critic_target(
                batch.reward,
                batch.done,
                next_q[:, 0],
                next_q[:, 1],
                next_log_prob,
                gamma=config.gamma,
                alpha=alpha[:, None],
            )  # (K, B)
        q = self.critic(batch.obs, batch.action)  # (K, 2, B)
        loss_critic = twin_critic_loss(q, target)  # (K,)
        self.critic_step(loss_critic)

        # (4.1c) actor, through the updated critics (their weights frozen here)
        with frozen_parameters(self._critic_parameters):
            action, log_prob = self.actor.sample(batch.obs, generators=self.update_generators)
            q_pi = self.critic(batch.obs, action)  # (K, 2, B)
            min_q_pi = torch.minimum(q_pi[:, 0], q_pi[:, 1])  # (K, B)
            loss_actor = actor_loss(log_prob, min_q_pi, alpha[:, None])  # (K,)
            self.actor_step(loss_actor)

        # (4.1d) temperature, by its closed-form gradient; (4.1e) targets
        log_prob = log_prob.detach()  # (K, B)
        diagnostics = {}
        alpha_loss = self.temperature_step(log_prob)
        if alpha_loss is not None:
            diagnostics["alpha_loss"] = alpha_loss  # (K,) before the step
        self.update_target()
        self.gradient_updates += 1

        diagnostics.update(
            critic_loss=loss_critic.detach(),
            actor_loss=loss_actor.detach(),
            alpha=alpha,
            entropy=-log_prob.mean(dim=-1),
            q_mean=q.detach().mean(dim=(1, 2)),
        )
        return diagnostics


# ---------------------------------------------------------------------------
# The seed-batched algorithm (suite.types.SeedBatchedAlgorithm)
# ---------------------------------------------------------------------------

# SAC's diagnostics, in the order update() reports them.
SAC_DIAGNOSTICS = ("critic_loss", "actor_loss", "alpha", "entropy", "q_mean", "alpha_loss")


@dataclass
class _SACMember:
    """What one member holds besides its networks: streams, replay, counters."""

    rng: np.random.Generator
    streams: MemberStreams
    buffer: ReplayBuffer
    env_steps: int = 0
    episodes_done: int = 0
    pending_updates: int = 0
    finished: bool = False
    final_actor: SquashedGaussianActor | None = None
    last_batch: Batch | None = None


class SAC:
    """K seeds of SAC (SPEC 4.1) in lockstep: :class:`SACLearner` plus, per member,
    acting, replay and the update schedule.

    Member k draws its streams from ``rngs[k]`` (:func:`member_streams`), takes its
    warm-up actions from it, its action noise from its own generator, and samples
    its own :class:`ReplayBuffer` with its own stream; the update schedule
    (:func:`gradient_steps_due`) is counted per member.
    """

    Config = SACConfig

    def __init__(
        self,
        *,
        observation_space: gym.Space,
        action_space: gym.Space,
        task: TaskSpec,
        config: SACConfig,
        rngs: Sequence[np.random.Generator],
    ) -> None:
        if not isinstance(observation_space, gym.spaces.Box):
            raise SuiteError(f"SAC needs a Box observation space, got {observation_space!r}")
        self.config = config
        self.task = task
        self.action_scale = ActionScale.from_space(action_space)
        self.obs_dim = int(np.prod(observation_space.shape))
        self.act_dim = self.action_scale.act_dim
        rngs = list(rngs)
        self.learner, streams = SACLearner.from_rngs(
            obs_dim=self.obs_dim, act_dim=self.act_dim, config=config, rngs=rngs
        )
        self.members = len(rngs)
        self._members = [
            _SACMember(rng, member_streams, self._new_buffer())
            for rng, member_streams in zip(rngs, streams)
        ]

    def _new_buffer(self) -> ReplayBuffer:
        return ReplayBuffer(self.obs_dim, self.act_dim, self.config.buffer_capacity)

    # -- the SeedBatchedAlgorithm protocol ---------------------------------------

    def act(self, obs: np.ndarray, active: list[int]) -> np.ndarray:
        """Uniform during a member's warm-up (from its rng), else pi(.|s) with its noise."""
        units = np.zeros((self.members, self.act_dim))
        learning = [k for k in active if self._members[k].env_steps >= self.config.warmup_steps]
        for k in active:
            if self._members[k].env_steps < self.config.warmup_steps:
                units[k] = self._members[k].rng.uniform(-1.0, 1.0, size=self.act_dim)
        if learning:
            # Each member's noise: randn((1, act_dim)) from its action generator.
            noise = torch.zeros(self.members, 1, self.act_dim)  # the others' rows: unused
            for k in learning:
                noise[k] = torch.randn(
                    (1, self.act_dim), generator=self._members[k].streams.act_generator
                )
            obs_tensor = torch.as_tensor(
                np.asarray(obs, dtype=np.float32).reshape(self.members, 1, self.obs_dim)
            )
            with torch.inference_mode():
                action, _ = self.learner.actor.sample_with_noise(obs_tensor, noise)
            sampled = action[:, 0].numpy()
            for k in learning:
                units[k] = sampled[k]
        return np.stack([self.action_scale.to_env(unit) for unit in units])

    def observe(
        self, member: int, transition: Transition, finished_episodes: list[EpisodeRecord]
    ) -> None:
        """Store the transition (action in the unit box), count, schedule updates."""
        state = self._members[member]
        transition = self.action_scale.unit_transition(transition)
        state.buffer.add(transition)
        state.env_steps += 1
        state.episodes_done += len(finished_episodes)
        state.pending_updates += gradient_steps_due(state.env_steps, self.config)

    def update(self, active: list[int]) -> list[dict[str, float]]:
        """The gradient steps due, for every active member at once."""
        reports: list[dict[str, float]] = [{} for _ in range(self.members)]
        pending = {k: self._members[k].pending_updates for k in active}
        for k in active:
            self._members[k].pending_updates = 0
        steps = lockstep_steps(pending)
        if steps == 0 or len(self._members[active[0]].buffer) < self.config.batch_size:
            return reports
        totals: dict[int, dict[str, float]] = {k: {} for k in active}
        for _ in range(steps):
            diagnostics = self.learner.gradient_step(self._member_batch())
            values = {key: diagnostics[key].tolist() for key in SAC_DIAGNOSTICS if key in diagnostics}
            for k in active:
                for key, per_member in values.items():
                    totals[k][key] = totals[k].get(key, 0.0) + per_member[k]
        for k in active:
            reports[k] = {key: value / steps for key, value in totals[k].items()}
        return reports

    def finish(self, member: int) -> None:
        state = self._members[member]
        state.finished = True
        state.final_actor = self.learner.actor.member_actor(member)

    def policy(self, member: int) -> DeterministicActorPolicy:
        final_actor = self._members[member].final_actor
        if final_actor is None:
            raise SuiteError(f"member {member} has not finished; it has no final policy yet")
        return DeterministicActorPolicy(final_actor, self.action_scale)

    def _member_batch(self) -> MemberBatch:
        """One mini-batch per member: an unfinished member samples its own buffer with its own
        stream; a finished member's slot gets its last batch again, or, if it
        never learned, one drawn from its buffer without touching its streams (discarded)."""
        batches = []
        for state in self._members:
            if not state.finished:
                state.last_batch = state.buffer.sample(
                    self.config.batch_size, state.streams.sample_rng
                )
            elif state.last_batch is None:
                state.last_batch = state.buffer.sample(
                    self.config.batch_size, np.random.default_rng(0)
                )
            batches.append(state.last_batch)
        return MemberBatch.stack(batches)

    # -- checkpoints -------------------------------------------------------------

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue every member identically, as a deep copy.

        A finished member's slot goes on computing on a repeated batch after it
        finishes; that batch is not saved (its results are discarded either way).
        """
        learner = self.learner
        members = []
        for state in self._members:
            members.append(
                {
                    "buffer": state.buffer.state_dict(),
                    "counters": {
                        "env_steps": state.env_steps,
                        "episodes_done": state.episodes_done,
                        "pending_updates": state.pending_updates,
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
                **learner.networks_state(),
                "members": members,
            }
        )

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a state from :meth:`state_dict` (same spaces, config and members)."""
        if len(state["members"]) != self.members:
            raise SuiteError(
                f"a checkpoint of {len(state['members'])} members cannot restore {self.members}"
            )
        learner = self.learner
        learner.load_networks_state(state)
        for member, saved in zip(self._members, state["members"]):
            member.buffer.load_state_dict(saved["buffer"])
            counters = saved["counters"]
            member.env_steps = int(counters["env_steps"])
            member.episodes_done = int(counters["episodes_done"])
            member.pending_updates = int(counters["pending_updates"])
            member.finished = bool(counters["finished"])
            member.last_batch = None
            member.final_actor = None
            if saved["final_actor"] is not None:
                member.final_actor = self.learner.actor.member_actor(0)
                member.final_actor.load_state_dict(saved["final_actor"])
            member.streams.load_state(saved, member.rng)
