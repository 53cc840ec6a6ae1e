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
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from algos.common.buffers import ReplayBuffer
from algos.common.members import LockstepMembers, Member, StackedBatch, member_rngs
from algos.common.networks import frozen_parameters, space_sizes
from algos.common.sac_family import (
    MemberBatch,
    SACConfig,
    SACFamilyLearner,
    actor_loss,
    soft_critic_target,
    twin_critic_loss,
)
from suite.types import TaskSpec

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
        return {
            **self.end_step(log_prob),
            "critic_loss": loss_critic.detach(),
            "actor_loss": loss_actor.detach(),
            "alpha": alpha,
            "q_mean": q.detach().mean(dim=(1, 2)),
        }


# ---------------------------------------------------------------------------
# The seed-batched algorithm (suite.types.SeedBatchedAlgorithm)
# ---------------------------------------------------------------------------

# SAC's diagnostics, in the order update() reports them.
SAC_DIAGNOSTICS = ("critic_loss", "actor_loss", "alpha", "entropy", "q_mean", "alpha_loss")


class SAC(LockstepMembers):
    """K seeds of SAC (SPEC 4.1) in lockstep: :class:`SACLearner` plus, per member,
    acting, replay and the update schedule (:class:`LockstepMembers`).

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
        self.action_scale, self.obs_dim, self.act_dim = space_sizes(
            "SAC", observation_space, action_space)
        rngs = member_rngs("SAC", rngs)
        self.config = config
        self.task = task
        self.learner, streams = SACLearner.from_rngs(
            obs_dim=self.obs_dim, act_dim=self.act_dim, config=config, rngs=rngs
        )
        self.member_states = [
            Member(rng, stream, ReplayBuffer(self.obs_dim, self.act_dim, config.buffer_capacity))
            for rng, stream in zip(rngs, streams)
        ]
        self.stacked_batch = StackedBatch(len(rngs), config.batch_size, self.obs_dim, self.act_dim)

    def gradient_step(self, active: list[int]) -> dict[int, dict[str, float]]:
        """One gradient step of every member; the diagnostics of the active ones."""
        batch = self.stacked_batch.draw(self.member_states, active)
        diagnostics = self.learner.gradient_step(batch)
        keys = [key for key in SAC_DIAGNOSTICS if key in diagnostics]
        values = torch.stack([diagnostics[key] for key in keys]).tolist()  # one host copy
        for k in active:
            self.member_states[k].gradient_updates += 1
        return {k: {key: row[k] for key, row in zip(keys, values)} for k in active}

    # -- checkpoints -------------------------------------------------------------

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue every member identically, as a deep copy.

        Holds only tensors, plain containers and numbers (``torch.load(...,
        weights_only=True)`` reads it). A finished member's slot computes on
        zeros, which need no saving.
        """
        return copy.deepcopy(
            {**self.learner.networks_state(), "members": self.members_state()}
        )

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a state from :meth:`state_dict` (same spaces, config and members)."""
        self.load_members_state(state["members"])
        self.learner.load_networks_state(state)
