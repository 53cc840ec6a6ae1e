"""CVPO's M-step (SPEC 4.6): weighted maximum likelihood with MPO's decoupled trust regions.

With the E-step's weights q_sj over the S samples a_j ~ pi_old(.|s), and
pi_old = N(mu_old, Sigma_old) and pi_theta = N(mu, Sigma), all per state,

    (4.6g) fit          J(theta) = mean_s sum_j q_sj [ log N(a_j; mu, Sigma_old)
                                                       + log N(a_j; mu_old, Sigma) ]
    (4.6h) trust        KL_mu    = mean_s KL(N(mu_old, Sigma_old) || N(mu, Sigma_old))
                                 = mean_s (mu - mu_old)^T Sigma_old^-1 (mu - mu_old) / 2   <= kl_mean
                        KL_Sigma = mean_s KL(N(mu_old, Sigma_old) || N(mu_old, Sigma))
                                 = mean_s [tr(Sigma^-1 Sigma_old) - n + log det Sigma
                                           - log det Sigma_old] / 2                      <= kl_cov
    (4.6i) Lagrangian   L(theta) = -(J + alpha_mu (kl_mean - KL_mu) + alpha_sigma (kl_cov - KL_Sigma)),
                        one Adam step on theta per M-step iteration
    (4.6j) multipliers  before each step, projected dual descent on the measured KLs:
                        alpha_mu    <- clip(alpha_mu    + lr_mu    (KL_mu    - kl_mean), 0, alpha_mu_max)
                        alpha_sigma <- clip(alpha_sigma + lr_sigma (KL_Sigma - kl_cov),  0, alpha_sigma_max)

J is evaluated exactly from the weights' statistics of the samples, on the
entry-major layout of :mod:`algos.cvpo.entry_major`, so an iteration costs
(A, A, K, B) work, not (K, B, S, A); what depends only on pi_old is computed
once per update (:class:`OldPolicyTerms`). The measurements: docs/benchmarks.md.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import torch

from algos.cvpo.config import CVPOConfig
from algos.cvpo.entry_major import (
    GaussianEntries,
    matmul_entries,
    matvec_entries,
    trace_form_entries,
    tril_inverse,
    weighted_statistics_entries,
)
from algos.cvpo.policy import BatchedCholeskyGaussianActor

_LOG_2PI = math.log(2.0 * math.pi)


class MStepTerms(NamedTuple):
    """The parts of (4.6i) per member, each (...) (batch means), with gradients into the new policy."""

    weighted_log_likelihood: torch.Tensor  # J of (4.6g)
    kl_mean: torch.Tensor  # KL_mu of (4.6h)
    kl_cov: torch.Tensor  # KL_Sigma of (4.6h)


@dataclass(frozen=True)
class OldPolicyTerms:
    """The parts of (4.6g-h) that depend only on pi_old and the weighted samples, entry-major.

    With a_bar, C the weights' statistics (:func:`weighted_statistics_entries`),
    d = a_bar - mu_old, X = L^-1 and X_old = L_old^-1, per state:

        sum_j q_j log N(a_j; mu, Sigma_old) = -(tr(X_old C X_old^T) + |X_old a_bar - X_old mu|^2) / 2
                                              - log det L_old - A log(2 pi) / 2
        sum_j q_j log N(a_j; mu_old, Sigma) = -tr(X (C + d d^T) X^T) / 2 - log det L - A log(2 pi) / 2
        KL_mu    = |X_old mu - X_old mu_old|^2 / 2
        KL_Sigma = (tr(X Sigma_old X^T) - A + 2 log det L - 2 log det L_old) / 2

    exactly (C + d d^T = sum_j q_j (a_j - mu_old)(a_j - mu_old)^T and
    |L^-1 L_old|_F^2 = tr(X Sigma_old X^T)), so the M-step's iterations cost
    (A, A, K, B) work, not (K, B, S, A). What does not depend on the new policy
    is computed here, once per update: X_old, X_old a_bar, X_old mu_old,
    [C + d d^T, Sigma_old], and the batch means of the constant terms.
    """

    inverse_old: torch.Tensor  # (A, A, K, B) X_old
    standardised_weighted_mean: torch.Tensor  # (A, K, B) X_old a_bar
    standardised_mean_old: torch.Tensor  # (A, K, B) X_old mu_old
    trace_matrices: torch.Tensor  # (2, A, A, K, B): C + d d^T, Sigma_old
    # (K,) mean_s [-tr(X_old C X_old^T) / 2 - log det L_old] - A log(2 pi)
    log_likelihood_constant: torch.Tensor
    kl_cov_constant: torch.Tensor  # (K,) mean_s [-log det L_old] - A / 2

    @classmethod
    def of(
        cls, weights: torch.Tensor, actions: torch.Tensor, old: GaussianEntries
    ) -> OldPolicyTerms:
        """From the E-step's weights (K, B, S), its actions entry-major (A, K, B, S)
        (the samples of ``old``) and pi_old itself."""
        act_dim = actions.shape[0]
        weighted_mean, weighted_covariance = weighted_statistics_entries(weights, actions)
        inverse_old = tril_inverse(old.scale_tril)
        offset = weighted_mean - old.mean  # (A, K, B) d
        trace_old = trace_form_entries(inverse_old, weighted_covariance)  # (K, B)
        return cls(
            inverse_old=inverse_old,
            standardised_weighted_mean=matvec_entries(inverse_old, weighted_mean),
            standardised_mean_old=matvec_entries(inverse_old, old.mean),
            trace_matrices=torch.stack(
                [
                    weighted_covariance + offset.unsqueeze(1) * offset.unsqueeze(0),
                    matmul_entries(old.scale_tril, old.scale_tril.transpose(0, 1)),
                ]
            ),
            log_likelihood_constant=(-0.5 * trace_old - old.log_det).mean(dim=-1)
            - act_dim * _LOG_2PI,
            kl_cov_constant=-old.log_det.mean(dim=-1) - 0.5 * act_dim,
        )


def m_step_terms(old: OldPolicyTerms, new: GaussianEntries) -> MStepTerms:
    """(4.6g-h) J, KL_mu and KL_Sigma per member, each (K,), for the new policy ``new``.

    The mean part of J holds the covariance at the old one and the covariance
    part holds the mean at the old one (MPO's decoupling), so each trust region
    acts on its own part; see :class:`OldPolicyTerms` for the forms.
    """
    standardised_mean = matvec_entries(old.inverse_old, new.mean)  # (A, K, B) X_old mu
    inverse = tril_inverse(new.scale_tril)  # (A, A, K, B) X = L^-1
    traces = trace_form_entries(inverse, old.trace_matrices)  # (2, K, B)
    mean_part = (old.standardised_weighted_mean - standardised_mean).pow(2).sum(dim=0)
    log_likelihood = -0.5 * (mean_part + traces[0]) - new.log_det  # (K, B), less the constant
    kl_mean = (standardised_mean - old.standardised_mean_old).pow(2).sum(dim=0)  # (K, B), x2
    kl_cov = 0.5 * traces[1] + new.log_det  # (K, B), less the constant
    return MStepTerms(
        log_likelihood.mean(dim=-1) + old.log_likelihood_constant,
        0.5 * kl_mean.mean(dim=-1),
        kl_cov.mean(dim=-1) + old.kl_cov_constant,
    )


def m_step_loss(
    terms: MStepTerms,
    *,
    alpha_mu: float | torch.Tensor,
    alpha_sigma: float | torch.Tensor,
    kl_mean_bound: float,
    kl_cov_bound: float,
) -> torch.Tensor:
    """(4.6i) -(J + alpha_mu (eps_mu - KL_mu) + alpha_sigma (eps_Sigma - KL_Sigma)) per member, (...)."""
    return -(
        terms.weighted_log_likelihood
        + alpha_mu * (kl_mean_bound - terms.kl_mean)
        + alpha_sigma * (kl_cov_bound - terms.kl_cov)
    )


def kl_multiplier_update(
    alpha: torch.Tensor, kl: torch.Tensor, bound: float, *, lr: float, upper: float
) -> torch.Tensor:
    """(4.6j) alpha <- clip(alpha + lr (KL - bound), 0, upper), up while the KL exceeds its
    bound; per member, in float64: (K,), (K,) -> (K,)."""
    return (alpha + lr * (kl.double() - bound)).clamp(0.0, upper)


def zero_gradients(parameters: Sequence[torch.Tensor]) -> None:
    """Zero the gradients in place, in one fused call (``zero_grad(set_to_none=False)``
    without its per-group walk)."""
    gradients = [parameter.grad for parameter in parameters if parameter.grad is not None]
    if gradients:
        torch._foreach_zero_(gradients)


def m_step_iterations(
    actor: BatchedCholeskyGaussianActor,
    optimizer: torch.optim.Optimizer,
    obs: torch.Tensor,
    old: OldPolicyTerms,
    alpha_mu: torch.Tensor,
    alpha_sigma: torch.Tensor,
    config: CVPOConfig,
    active: Sequence[int],
) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
    """(4.6g-j) ``config.m_step_iterations`` steps of (4.6j) then (4.6i) on one batch.

    ``obs`` (K, B, obs_dim), ``old`` the E-step's :class:`OldPolicyTerms`;
    ``alpha_mu``, ``alpha_sigma`` (K,) float64. Updates ``actor`` in place;
    returns the new multipliers and (K,) diagnostics, the KLs measured after
    the last step. Raises ``FloatingPointError`` if an ``active`` member's KLs
    were not finite at some iteration (checked once, after the iterations; a
    finished member's slot may go non-finite, its results are discarded).
    """
    parameters = [parameter for group in optimizer.param_groups for parameter in group["params"]]
    measured = []
    for _ in range(config.m_step_iterations):
        terms = m_step_terms(old, actor.entries(obs))
        # (4.6j) on the KLs at the current parameters, then (4.6i) with the new alphas
        kl_mean, kl_cov = terms.kl_mean.detach(), terms.kl_cov.detach()
        measured.append(kl_mean + kl_cov)
        alpha_mu = kl_multiplier_update(
            alpha_mu, kl_mean, config.kl_mean, lr=config.alpha_mu_lr, upper=config.alpha_mu_max
        )
        alpha_sigma = kl_multiplier_update(
            alpha_sigma,
            kl_cov,
            config.kl_cov,
            lr=config.alpha_sigma_lr,
            upper=config.alpha_sigma_max,
        )
        loss = m_step_loss(
            terms,
            alpha_mu=alpha_mu.float(),
            alpha_sigma=alpha_sigma.float(),
            kl_mean_bound=config.kl_mean,
            kl_cov_bound=config.kl_cov,
        )  # (K,)
        zero_gradients(parameters)
        loss.sum().backward()
        optimizer.step()
    finite = torch.stack(measured).isfinite().all(dim=0)  # (K,)
    if not bool(finite[list(active)].all()):
        bad = [k for k in active if not bool(finite[k])]
        raise FloatingPointError(f"CVPO's M-step KLs are not finite for members {bad}")
    with torch.no_grad():
        new = actor.entries(obs)
        after = m_step_terms(old, new)
        # sqrt(diag(L L^T)): the norms of L's rows, (A, K, B)
        stds = new.scale_tril.pow(2).sum(dim=1).sqrt()
    diagnostics = {
        "actor_loss": loss.detach(),
        "weighted_log_likelihood": terms.weighted_log_likelihood.detach(),
        "kl_mean": after.kl_mean,
        "kl_cov": after.kl_cov,
        "alpha_mu": alpha_mu,
        "alpha_sigma": alpha_sigma,
        # Each member's (A, B) block contiguous, so its sum's order does not depend on K.
        "policy_std": stds.transpose(0, 1).reshape(stds.shape[1], -1).mean(dim=-1),
    }
    return alpha_mu, alpha_sigma, diagnostics
