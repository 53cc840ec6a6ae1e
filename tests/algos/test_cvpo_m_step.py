"""CVPO's M-step (SPEC 4.6): the entry-major Gaussian maths, the M-step's terms and the
decoupled KLs against torch's densities and closed forms, its loss and multipliers."""

from __future__ import annotations

import pytest
import torch
from torch.distributions import MultivariateNormal, kl_divergence

from algos.cvpo.entry_major import (
    GaussianEntries,
    entry_major_matrices,
    entry_major_vectors,
    sample_entries,
    tril_inverse,
    weighted_statistics_entries,
)
from algos.cvpo.m_step import (
    MStepTerms,
    OldPolicyTerms,
    kl_multiplier_update,
    m_step_loss,
    m_step_terms,
)
from algos.cvpo.policy import sample_actions

# -- Gaussian maths (entry-major) against torch's densities and closed forms -----------------


def _random_gaussians(shape=(2, 5), dim: int = 3, seed: int = 0):
    """Means (*shape, dim) and Cholesky factors (*shape, dim, dim), float64."""
    generator = torch.Generator().manual_seed(seed)
    mean = torch.randn((*shape, dim), generator=generator, dtype=torch.float64)
    raw = torch.randn((*shape, dim, dim), generator=generator, dtype=torch.float64)
    scale_tril = torch.tril(raw, -1) + torch.diag_embed(raw.diagonal(dim1=-2, dim2=-1).abs() + 0.3)
    return mean, scale_tril


def _samples_and_weights(shape, samples: int, dim: int, seed: int):
    """Actions (*shape, S, dim) and softmax weights (*shape, S), float64."""
    actions = torch.randn(
        (*shape, samples, dim), generator=torch.Generator().manual_seed(seed), dtype=torch.float64
    )
    logits = torch.randn(
        (*shape, samples), generator=torch.Generator().manual_seed(seed + 1), dtype=torch.float64
    )
    return actions, torch.softmax(logits, dim=-1)


def _weighted_log_prob(weights, actions, mean, scale_tril) -> torch.Tensor:
    """sum_j q_j log N(a_j; mean, L L^T) per state, sample by sample with torch's own density."""
    density = MultivariateNormal(mean.unsqueeze(-2), scale_tril=scale_tril.unsqueeze(-3))
    return (weights * density.log_prob(actions)).sum(dim=-1)


def _old_terms(weights, actions, mean_old, tril_old) -> OldPolicyTerms:
    return OldPolicyTerms.of(
        weights, entry_major_vectors(actions), GaussianEntries.of(mean_old, tril_old)
    )


def test_weighted_statistics_by_hand():
    actions = torch.tensor([[[0.0, 1.0], [2.0, 3.0]]], dtype=torch.float64)  # (B=1, S=2, A=2)
    weights = torch.tensor([[0.25, 0.75]], dtype=torch.float64)
    weighted_mean, weighted_covariance = weighted_statistics_entries(
        weights, entry_major_vectors(actions)
    )
    torch.testing.assert_close(weighted_mean, torch.tensor([[1.5], [2.5]], dtype=torch.float64))
    # deviations -1.5 and +0.5 in both components: 0.25 * 2.25 + 0.75 * 0.25 = 0.75
    torch.testing.assert_close(
        weighted_covariance, torch.full((2, 2, 1), 0.75, dtype=torch.float64)
    )


@pytest.mark.parametrize("dim", [1, 2, 3])
def test_entry_major_inverse_and_sampling(dim):
    mean, scale_tril = _random_gaussians((2, 5), dim, seed=dim)
    torch.testing.assert_close(
        tril_inverse(entry_major_matrices(scale_tril)),
        entry_major_matrices(torch.linalg.inv(scale_tril)),
    )
    noise = torch.randn(
        (2, 5, 4, dim), generator=torch.Generator().manual_seed(0), dtype=torch.float64
    )
    sampled = torch.stack(sample_entries(GaussianEntries.of(mean, scale_tril), noise), dim=-1)
    expected = mean.unsqueeze(-2) + torch.einsum("kbij,kbsj->kbsi", scale_tril, noise)
    torch.testing.assert_close(sampled, expected)
    torch.testing.assert_close(sample_actions(mean, scale_tril, noise), expected)


@pytest.mark.parametrize("dim", [1, 2, 3])
def test_m_step_terms_match_torchs_densities_and_kls(dim):
    """J of (4.6g) sample by sample with torch's density, KL_mu and KL_Sigma of (4.6h) with
    torch's Gaussian KL and by hand, per member (a leading member axis of 2)."""
    mean_old, tril_old = _random_gaussians((2, 5), dim, seed=0)
    mean, tril = _random_gaussians((2, 5), dim, seed=1)
    actions, weights = _samples_and_weights((2, 5), 7, dim, seed=2)
    terms = m_step_terms(
        _old_terms(weights, actions, mean_old, tril_old), GaussianEntries.of(mean, tril)
    )
    assert all(term.shape == (2,) for term in terms)
    weighted = (
        _weighted_log_prob(weights, actions, mean, tril_old)
        + _weighted_log_prob(weights, actions, mean_old, tril)
    ).mean(dim=-1)
    torch.testing.assert_close(terms.weighted_log_likelihood, weighted)
    old = MultivariateNormal(mean_old, scale_tril=tril_old)
    kl_mean = kl_divergence(old, MultivariateNormal(mean, scale_tril=tril_old)).mean(dim=-1)
    kl_cov = kl_divergence(old, MultivariateNormal(mean_old, scale_tril=tril)).mean(dim=-1)
    torch.testing.assert_close(terms.kl_mean, kl_mean)
    torch.testing.assert_close(terms.kl_cov, kl_cov)
    # by hand: 0.5 d^T Sigma_old^-1 d and 0.5 (tr(S^-1 S_old) - n + ln det S / det S_old)
    sigma_old, sigma = tril_old @ tril_old.mT, tril @ tril.mT
    difference = (mean - mean_old).unsqueeze(-1)
    by_hand_mean = 0.5 * (difference.mT @ torch.linalg.inv(sigma_old) @ difference)[..., 0, 0]
    by_hand_cov = 0.5 * (
        torch.einsum("...ii->...", torch.linalg.inv(sigma) @ sigma_old)
        - dim
        + torch.logdet(sigma)
        - torch.logdet(sigma_old)
    )
    torch.testing.assert_close(terms.kl_mean, by_hand_mean.mean(dim=-1))
    torch.testing.assert_close(terms.kl_cov, by_hand_cov.mean(dim=-1))
    # each KL vanishes when only the other part changes
    old_terms = _old_terms(weights, actions, mean_old, tril_old)
    only_cov = m_step_terms(old_terms, GaussianEntries.of(mean_old, tril))
    only_mean = m_step_terms(old_terms, GaussianEntries.of(mean, tril_old))
    torch.testing.assert_close(only_cov.kl_mean, torch.zeros(2, dtype=torch.float64))
    torch.testing.assert_close(only_mean.kl_cov, torch.zeros(2, dtype=torch.float64))


def test_m_step_loss_by_hand():
    mean_old, tril_old = _random_gaussians((4,), 2, seed=2)
    mean, tril = _random_gaussians((4,), 2, seed=3)
    actions, weights = _samples_and_weights((4,), 6, 2, seed=4)
    terms = m_step_terms(
        _old_terms(weights, actions, mean_old, tril_old), GaussianEntries.of(mean, tril)
    )
    loss = m_step_loss(terms, alpha_mu=0.7, alpha_sigma=3.0, kl_mean_bound=0.01, kl_cov_bound=1e-4)
    expected = -(
        terms.weighted_log_likelihood + 0.7 * (0.01 - terms.kl_mean) + 3.0 * (1e-4 - terms.kl_cov)
    )
    torch.testing.assert_close(loss, expected, rtol=0, atol=0)
    # per member: (K,) multipliers
    two = MStepTerms(*(torch.stack([term, 2.0 * term]) for term in terms))
    losses = m_step_loss(
        two,
        alpha_mu=torch.tensor([0.7, 0.0], dtype=torch.float64),
        alpha_sigma=torch.tensor([3.0, 1.0], dtype=torch.float64),
        kl_mean_bound=0.01,
        kl_cov_bound=1e-4,
    )
    torch.testing.assert_close(losses[0], loss)
    torch.testing.assert_close(
        losses[1], -(2.0 * terms.weighted_log_likelihood + 1.0 * (1e-4 - 2.0 * terms.kl_cov))
    )


def test_m_step_gradients_point_at_the_weighted_statistics():
    # At the old policy the KL terms have zero gradient, so the step follows J alone:
    # -dJ/dmu = -Sigma_old^-1 (a_bar - mu) / B, and at Sigma = C + d d^T the covariance
    # part of J is at its maximum (the weighted maximum-likelihood covariance about mu_old).
    mean_old, tril_old = _random_gaussians((3,), 2, seed=5)
    actions, weights = _samples_and_weights((3,), 9, 2, seed=6)
    old = _old_terms(weights, actions, mean_old, tril_old)
    weighted_mean = (weights.unsqueeze(-1) * actions).sum(dim=-2)  # (B, A)
    mean = mean_old.clone().requires_grad_(True)
    settings = {"alpha_mu": 5.0, "alpha_sigma": 5.0, "kl_mean_bound": 0.01, "kl_cov_bound": 1e-4}
    m_step_loss(m_step_terms(old, GaussianEntries.of(mean, tril_old)), **settings).backward()
    precision = torch.linalg.inv(tril_old @ tril_old.mT)
    expected = -(precision @ (weighted_mean - mean_old).unsqueeze(-1)).squeeze(-1) / 3
    torch.testing.assert_close(mean.grad, expected)

    centred = actions - mean_old.unsqueeze(-2)  # (B, S, A)
    scatter = torch.einsum("bs,bsi,bsj->bij", weights, centred, centred)
    best = torch.linalg.cholesky(scatter).requires_grad_(True)
    m_step_terms(old, GaussianEntries.of(mean_old, best)).weighted_log_likelihood.backward()
    torch.testing.assert_close(torch.tril(best.grad), torch.zeros_like(best), atol=1e-9, rtol=0)


def test_kl_multiplier_update():
    alpha = torch.tensor([1.0, 1.0, 0.05, 99.9], dtype=torch.float64)
    kl = torch.tensor([0.03, 0.0, 0.0, 1.0], dtype=torch.float32)
    updated = kl_multiplier_update(alpha, kl, 0.01, lr=10.0, upper=100.0)
    assert updated.dtype == torch.float64
    # up while above the bound, down below it, projected to >= 0 and capped
    expected = [1.0 + 10.0 * (float(kl[0]) - 0.01), 0.9, 0.0, 100.0]
    assert updated.tolist() == pytest.approx(expected, rel=1e-12)


