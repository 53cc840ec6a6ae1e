"""DS-AHP-SAC's loss maths (SPEC 4.2), both streams and the no-ds single stream, as pure functions.

For every member, with done = terminated (a truncated step bootstraps, in both
streams), expectations batch means, a' ~ pi(.|s'), a~ ~ pi(.|s) reparameterised:

    (4.2a) navigation target  y_nav  = r + gamma (1 - done) (min_i Q_nav_targ^i(s', a') - alpha log pi(a'|s'))
    (4.2b) safety target      y_safe = c + gamma (1 - done) agg_i Q_safe_targ^i(s', a')      (no entropy term)
    (4.2c) critic loss        L_critic = sum_i MSE(Q_nav^i, y_nav) + sum_i MSE(Q_safe^i, y_safe)
    (4.2d) actor loss         L_actor = E[alpha log pi(a~|s) - min_i Q_nav^i(s, a~) + lambda_t agg_i Q_safe^i(s, a~)]

and in the ``no-ds`` ablation one twin Q on the penalised reward (SPEC 4.3's
``sac-lag-single``),

    (4.3-single) y = (r - lam c) + gamma (1 - done) (min_i Q_targ^i(s', a') - alpha log pi(a'|s'))
                 L_actor = E[alpha log pi(a~|s) - min_i Q^i(s, a~)]

agg is ``safety_aggregation``: "min" (the study's, the default: it
under-estimates cost, SPEC 4.2 keeps it), "mean" or "max" (the conservative
choice). The same switch serves the target (4.2b) and the actor (4.2d), so the
actor is scored by the statistic its critic was trained to estimate. lam in
(4.3-single) is member k's Lagrange multiplier (:mod:`algos.common.lagrange`,
the settings of sac-lag-single: one step per finished episode on its cost
against its budget d, SPEC 4.7).

With importance weights on, each MSE of (4.2c) becomes E[w (Q - y)^2]; the
actor loss is never weighted. A transition's TD error for u2 is |delta_nav| +
|delta_safe|, each averaged over its twin critics, taken from the pre-update
critics of (4.2c).

Shapes: ... is any leading shape ((K,) for K members, or none), B the batch
(the last axis, over which expectations are means), and q (..., H, B) the
values of H heads: the navigation twin's, then (H = 4) the safety twin's.
"""

from __future__ import annotations

import torch

from algos.common.sac_family import (
    actor_loss,
    aggregate_twin,
    bellman_target,
    soft_critic_target,
    twin_critic_loss,
)

# The Q ensemble's heads of a member: the navigation twin, then the safety twin.
NAVIGATION_HEADS = slice(0, 2)
SAFETY_HEADS = slice(2, 4)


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
