"""CVPO as the suite runs it (``suite.types.SeedBatchedAlgorithm``): K seeds in lockstep.

Updates start after the warm-up (uniform random actions) and come every
``update_every`` env steps, as in SAC; before each, a member's q_c_limit is
set from its own recent episodes (:func:`algos.cvpo.config.q_cost_limit_for`).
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
from algos.common.networks import space_sizes
from algos.cvpo.config import CVPOConfig, q_cost_limit_for
from algos.cvpo.learner import CVPO_DIAGNOSTICS, CVPOLearner
from algos.cvpo.policy import CholeskyActorPolicy, sample_actions
from suite.types import TaskSpec


class CVPO(LockstepMembers):
    """K seeds of CVPO (SPEC 4.6) in lockstep: :class:`CVPOLearner` plus, per member,
    acting, replay and the update schedule (:class:`LockstepMembers`).

    Member k draws its streams from ``rngs[k]``
    (:func:`~algos.common.sac_family.member_streams`: the network seed, the
    action-noise, update-noise and replay-sampling streams), takes its warm-up
    actions from it, its action noise from its own generator, and samples its own
    :class:`ReplayBuffer` with its own stream; the update schedule
    (:func:`~algos.common.networks.gradient_steps_due`) is counted per member. A
    finished member's slot goes on computing on a mini-batch of zeros with zero
    noise, its dual not solved and its target-critic values zeros; all of it is
    discarded.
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
        self.action_scale, self.obs_dim, self.act_dim = space_sizes(
            "CVPO", observation_space, action_space)
        rngs = member_rngs("CVPO", rngs)
        self.config = config
        self.task = task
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
