"""K DS-AHP-SAC learners as one ensemble (SPEC 4.2): networks, optimisers, the gradient step.

One gradient step does (4.2c) on both streams (:mod:`algos.ds_ahp_sac.losses`),
then (4.2d) against the updated critics, then

    (4.2e) temperature        SAC's (4.1d), H_target = -|A|
    (4.2f) targets            polyak, tau, for each stream's twin separately (4.1e)

One actor and one Q ensemble of H = 4 heads per member
(:mod:`algos.common.ensemble`; heads 0, 1 the navigation twin, 2, 3 the safety
twin; H = 2 in no-ds), so each of a step's three critic passes is one fused
pass over K * H networks; heads share only their input, so the streams stay
independent networks. Member k's parameters enter only its own loss term and
Adam is elementwise, so a member's run does not depend on which or how many
other seeds share its batch (tested bit for bit).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

from algos.common.networks import frozen_parameters
from algos.common.sac_family import MemberBatch, SACFamilyLearner
from algos.ds_ahp_sac.config import DSAHPSACConfig
from algos.ds_ahp_sac.losses import (
    NAVIGATION_HEADS,
    dual_stream_actor_loss,
    dual_stream_critic_loss,
    navigation_target,
    penalised_reward,
    safety_target,
    single_stream_actor_loss,
    td_errors,
    twin_mse,
)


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
