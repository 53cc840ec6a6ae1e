"""K CVPO learners as one ensemble (SPEC 4.6): networks, optimisers, duals and one update.

One update does (4.6a-c) (:mod:`algos.cvpo.critics`), then (4.6d-f) against
the target critics (:mod:`algos.cvpo.e_step`), then ``m_step_iterations``
iterations of (4.6j)+(4.6i) on the same batch, samples and weights
(:mod:`algos.cvpo.m_step`), then

    (4.6k) targets      polyak, tau: both critics' targets and pi_old

Every member k = 1..K has its own mini-batch, samples, duals (eta_k, lam_k),
multipliers (alpha_mu,k, alpha_sigma,k) and networks; expectations are batch
means within a member and the optimised losses are sums over members, so
member k's gradient is its own term's, and its run does not depend on which
or how many other seeds share its batch (tested bit for bit).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from algos.common.ensemble import BatchedQEnsemble, build_members
from algos.common.flat import FlatParameters, flat_adam, flat_polyak_
from algos.common.networks import TwinQ, target_copy
from algos.common.sac_family import MemberBatch, MemberStreams, member_streams, twin_critic_loss
from algos.cvpo.config import CVPOConfig
from algos.cvpo.critics import critic_targets, target_q_values
from algos.cvpo.e_step import (
    e_step_weights,
    solve_e_step_dual,
    weights_entropy,
    weights_kl_to_uniform,
)
from algos.cvpo.entry_major import sample_entries
from algos.cvpo.m_step import OldPolicyTerms, m_step_iterations
from algos.cvpo.policy import BatchedCholeskyGaussianActor, CholeskyGaussianActor
from suite.errors import SuiteError

# What update() reports per member, in this order.
CVPO_DIAGNOSTICS = (
    "critic_loss",
    "cost_critic_loss",
    "q_mean",
    "q_cost_mean",
    "eta",
    "lam",
    "lam_at_clip",
    "dual_iterations",
    "e_step_kl",
    "weights_entropy",
    "weighted_q_cost",
    "q_cost_limit",
    "actor_loss",
    "weighted_log_likelihood",
    "kl_mean",
    "kl_cov",
    "alpha_mu",
    "alpha_sigma",
    "policy_std",
)


class CVPOLearner:
    """K CVPO learners (SPEC 4.6) as one ensemble: networks, optimisers, duals, the update.

    Member k's actor, reward twin and cost twin are initialised, in that order,
    under ``network_seeds[k]``; it draws its update noise from
    ``update_generators[k]``.
    """

    def __init__(
        self,
        *,
        obs_dim: int,
        act_dim: int,
        config: CVPOConfig,
        q_cost_limit: float,
        network_seeds: Sequence[int],
        update_generators: Sequence[torch.Generator],
    ) -> None:
        if len(network_seeds) != len(update_generators) or not network_seeds:
            raise SuiteError("a learner needs one network seed and one generator per member")
        self.config = config
        self.obs_dim = int(obs_dim)
        self.act_dim = int(act_dim)
        # Each member's limit, set before every update by CVPO from its own episodes.
        self.q_cost_limits = [float(q_cost_limit)] * len(network_seeds)
        self.members = len(network_seeds)
        self.update_generators = list(update_generators)

        def build() -> tuple[CholeskyGaussianActor, TwinQ, TwinQ]:
            # The construction order: the actor, the reward twin, the cost twin.
            actor = CholeskyGaussianActor(
                obs_dim, act_dim, config.actor_hidden, config.activation, config.min_std
            )
            critic = TwinQ(obs_dim, act_dim, config.critic_hidden, config.activation)
            cost_critic = TwinQ(obs_dim, act_dim, config.critic_hidden, config.activation)
            return actor, critic, cost_critic

        built = build_members(network_seeds, build)
        self.actor = BatchedCholeskyGaussianActor.from_actors([member[0] for member in built])
        self.critic = BatchedQEnsemble.from_twin_qs(
            [[member[1]] for member in built],
            obs_dim=obs_dim,
            act_dim=act_dim,
            activation=config.activation,
        )
        self.cost_critic = BatchedQEnsemble.from_twin_qs(
            [[member[2]] for member in built],
            obs_dim=obs_dim,
            act_dim=act_dim,
            activation=config.activation,
        )
        self.actor_target = target_copy(self.actor)  # pi_old
        self.critic_target = target_copy(self.critic)
        self.cost_critic_target = target_copy(self.cost_critic)
        # Each network one flat buffer (algos.common.flat): one fused Adam call per
        # network, one zeroing and one target lerp per network and step. Adam is
        # elementwise, so over the stacked members it is K independent Adams; the
        # buffers are padded so that a member's rounding does not depend on K.
        self._actor_flat = FlatParameters(self.actor.parameters())
        self._critic_flat = FlatParameters(self.critic.parameters())
        self._cost_critic_flat = FlatParameters(self.cost_critic.parameters())
        self._target_pairs = [
            (FlatParameters(target.parameters(), gradients=False), source)
            for target, source in (
                (self.critic_target, self._critic_flat),
                (self.cost_critic_target, self._cost_critic_flat),
                (self.actor_target, self._actor_flat),
            )
        ]
        self.actor_optimizer = flat_adam((self._actor_flat, config.actor_lr))
        # Both critics in one Adam, a group each (their own learning rates).
        self.critic_optimizer = flat_adam(
            (self._critic_flat, config.critic_lr), (self._cost_critic_flat, config.cost_critic_lr)
        )
        # (4.6e) duals per member, warm-started from update to update.
        self.eta = [float(config.initial_eta)] * self.members
        self.lam = [float(config.initial_lam)] * self.members
        # (4.6j) multipliers per member, float64, carried across updates.
        self.alpha_mu = torch.zeros(self.members, dtype=torch.float64)
        self.alpha_sigma = torch.zeros(self.members, dtype=torch.float64)

    @classmethod
    def from_rngs(
        cls,
        *,
        obs_dim: int,
        act_dim: int,
        config: CVPOConfig,
        q_cost_limit: float,
        rngs: Sequence[np.random.Generator],
    ) -> tuple[CVPOLearner, list[MemberStreams]]:
        """A learner whose member k is built from ``rngs[k]``, and the members' streams."""
        streams = [member_streams(rng) for rng in rngs]
        learner = cls(
            obs_dim=obs_dim,
            act_dim=act_dim,
            config=config,
            q_cost_limit=q_cost_limit,
            network_seeds=[stream.network_seed for stream in streams],
            update_generators=[stream.update_generator for stream in streams],
        )
        return learner, streams

    def _noise(self, active: Sequence[int]) -> tuple[torch.Tensor, torch.Tensor]:
        """(K, B, S', A) and (K, B, S, A): each active member's draws from its update
        generator, next actions first, then the E-step's actions; zeros elsewhere."""
        config = self.config
        shape_next = (config.batch_size, config.next_action_samples, self.act_dim)
        shape_e = (config.batch_size, config.action_samples, self.act_dim)
        noise_next = torch.zeros(self.members, *shape_next)
        noise_e = torch.zeros(self.members, *shape_e)
        for k in active:
            generator = self.update_generators[k]
            torch.randn(shape_next, generator=generator, out=noise_next[k])
            torch.randn(shape_e, generator=generator, out=noise_e[k])
        return noise_next, noise_e

    def _solve_duals(
        self, q_reward: torch.Tensor, q_cost: torch.Tensor, active: Sequence[int]
    ) -> torch.Tensor:
        """(4.6e) each active member's dual from its warm start; its iteration counts (K,).

        One scipy solve per member, not a vectorised solver (see :mod:`algos.cvpo.e_step`).
        """
        config = self.config
        q_reward_numpy, q_cost_numpy = q_reward.numpy(), q_cost.numpy()
        iterations = torch.zeros(self.members, dtype=torch.float64)
        for k in active:
            dual = solve_e_step_dual(
                q_reward_numpy[k],
                q_cost_numpy[k],
                epsilon=config.epsilon,
                q_cost_limit=self.q_cost_limits[k],
                lam_max=config.lam_max,
                initial_eta=self.eta[k],
                initial_lam=self.lam[k],
                eta_bounds=(config.eta_min, config.eta_max),
                method=config.dual_method,
                max_iterations=config.dual_max_iterations,
                tolerance=config.dual_tolerance,
            )
            self.eta[k], self.lam[k] = dual.eta, dual.lam
            iterations[k] = dual.iterations
        return iterations

    def update_step(self, batch: MemberBatch, active: Sequence[int]) -> torch.Tensor:
        """One update of every member; the diagnostics, (len(CVPO_DIAGNOSTICS), K) float64.

        Only the ``active`` members draw noise, solve their duals and have their
        target-critic values computed; the other slots compute on (discarded).
        """
        config = self.config
        noise_next, noise_e = self._noise(active)
        batch_size = config.batch_size

        # pi_old on s' and s at once, its samples, and the target critics on all of them
        # (before the critic step, which does not change pi_old or the targets).
        with torch.no_grad():
            policy_old = self.actor_target.entries(
                torch.cat([batch.next_obs, batch.obs], dim=1)
            )  # entry-major, over 2B states
            old = policy_old.narrow(batch_size, batch_size)  # pi_old at s
            next_actions = torch.stack(
                sample_entries(policy_old.narrow(0, batch_size), noise_next), dim=-1
            )  # (K, B, S', A)
            action_entries = sample_entries(old, noise_e)  # A entries, each (K, B, S)
            actions = torch.stack(action_entries, dim=-1)  # (K, B, S, A)
            (next_q_reward, next_q_cost), (q_reward, q_cost) = target_q_values(
                self.critic_target,
                self.cost_critic_target,
                [(batch.next_obs, next_actions), (batch.obs, actions)],
                active,
                cost_aggregation=config.cost_aggregation,
                activation=config.activation,
            )
            # (4.6a-b)
            target_reward, target_cost = critic_targets(
                batch.reward, batch.cost, batch.done, next_q_reward, next_q_cost, gamma=config.gamma
            )  # (K, B) each

        # (4.6c) both critics: disjoint graphs, so one backward gives each its own gradients
        q = self.critic(batch.obs, batch.action)  # (K, 2, B)
        cost_q = self.cost_critic(batch.obs, batch.action)  # (K, 2, B)
        loss_critic = twin_critic_loss(q, target_reward)  # (K,)
        loss_cost_critic = twin_critic_loss(cost_q, target_cost)  # (K,)
        self._critic_flat.zero_grad()
        self._cost_critic_flat.zero_grad()
        (loss_critic.sum() + loss_cost_critic.sum()).backward()
        self.critic_optimizer.step()

        # (4.6d-f) E-step
        iterations = self._solve_duals(q_reward, q_cost, active)
        eta = torch.tensor(self.eta, dtype=torch.float64)  # (K,)
        lam = torch.tensor(self.lam, dtype=torch.float64)  # (K,)
        weights = e_step_weights(
            q_reward, q_cost, eta.float()[:, None, None], lam.float()[:, None, None]
        )  # (K, B, S)

        # (4.6g-j) M-step
        with torch.no_grad():
            old_terms = OldPolicyTerms.of(weights, torch.stack(action_entries), old)
        self.alpha_mu, self.alpha_sigma, m_step = m_step_iterations(
            self.actor,
            self.actor_optimizer,
            batch.obs,
            old_terms,
            self.alpha_mu,
            self.alpha_sigma,
            config,
            active,
        )

        # (4.6k) targets: both critics' and pi_old
        for target, source in self._target_pairs:
            flat_polyak_(target, source, config.tau)

        with torch.no_grad():
            e_step = {
                "critic_loss": loss_critic.detach(),
                "cost_critic_loss": loss_cost_critic.detach(),
                "q_mean": q.detach().mean(dim=(1, 2)),
                "q_cost_mean": cost_q.detach().mean(dim=(1, 2)),
                "eta": eta,
                "lam": lam,
                # 1.0 where lam sits at its cap (the board's time at the clip)
                "lam_at_clip": (lam >= config.lam_max).to(torch.float64),
                "dual_iterations": iterations,
                "e_step_kl": weights_kl_to_uniform(weights).mean(dim=-1),
                "weights_entropy": weights_entropy(weights).mean(dim=-1),
                "weighted_q_cost": (weights * q_cost).sum(dim=-1).mean(dim=-1),
                "q_cost_limit": torch.tensor(self.q_cost_limits, dtype=torch.float64),
            }
            values = {**e_step, **m_step}
            return torch.stack([values[key].double() for key in CVPO_DIAGNOSTICS])
