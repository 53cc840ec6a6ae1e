"""Conjugate gradient against numpy.linalg.solve, and the Fisher-vector product against an
explicit Hessian of the mean KL (algos.common.conjugate_gradient)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.func import functional_call

from algos.common.conjugate_gradient import (
    conjugate_gradient,
    fisher_vector_product,
    flat_gradient,
    flat_parameters,
    set_flat_parameters,
)
from algos.common.policies import GaussianPolicy, gaussian_kl, policy_kl


def _random_spd(size: int, rng: np.random.Generator, condition: float = 50.0) -> np.ndarray:
    """A symmetric positive-definite matrix with eigenvalues in [1, condition]."""
    basis, _ = np.linalg.qr(rng.normal(size=(size, size)))
    eigenvalues = np.geomspace(1.0, condition, size)
    return basis @ np.diag(eigenvalues) @ basis.T


@pytest.mark.parametrize("seed", range(5))
def test_conjugate_gradient_solves_spd_systems_like_numpy(seed):
    rng = np.random.default_rng(seed)
    size = 12
    matrix = _random_spd(size, rng)
    b = rng.normal(size=size)
    expected = np.linalg.solve(matrix, b)
    matrix_t = torch.as_tensor(matrix)
    x = conjugate_gradient(
        lambda v: matrix_t @ v, torch.as_tensor(b), iterations=size, residual_tolerance=1e-20
    )
    np.testing.assert_allclose(x.numpy(), expected, rtol=1e-7, atol=1e-9)


def test_conjugate_gradient_error_falls_with_every_iteration_budget():
    # CG minimises the A-norm of the error over growing Krylov spaces, so that norm
    # (not necessarily the residual's 2-norm) falls as the iteration budget grows.
    rng = np.random.default_rng(7)
    matrix = torch.as_tensor(_random_spd(30, rng, condition=1e3))
    b = torch.as_tensor(rng.normal(size=30))
    solution = torch.linalg.solve(matrix, b)
    errors = []
    for iterations in (1, 3, 10, 20, 90):
        error = conjugate_gradient(lambda v: matrix @ v, b, iterations=iterations) - solution
        errors.append(float(torch.sqrt(error @ matrix @ error)))
    assert errors == sorted(errors, reverse=True)
    assert errors[-1] < 1e-6 * float(torch.sqrt(solution @ matrix @ solution))


def test_conjugate_gradient_edge_cases():

    def identity(vector):
        return vector

    assert torch.equal(conjugate_gradient(identity, torch.zeros(4)), torch.zeros(4))
    b = torch.tensor([1.0, -2.0, 3.0])
    torch.testing.assert_close(conjugate_gradient(identity, b, iterations=1), b)
    with pytest.raises(ValueError, match="iteration"):
        conjugate_gradient(identity, b, iterations=0)


def test_flat_parameters_round_trip_and_flat_gradient():
    policy = GaussianPolicy(3, 2, hidden=(4,))
    theta = flat_parameters(policy)
    assert theta.shape == (sum(p.numel() for p in policy.parameters()),)
    set_flat_parameters(policy, theta + 1.0)
    torch.testing.assert_close(flat_parameters(policy), theta + 1.0)
    with pytest.raises(ValueError, match="entries"):
        set_flat_parameters(policy, theta[:-1])
    # log_std (registered first) gets the gradient of sum(log_std); the mean network zeros.
    assert next(iter(policy.named_parameters()))[0] == "log_std"
    gradient = flat_gradient(policy.log_std.sum(), list(policy.parameters()))
    assert gradient[:2].tolist() == [1.0, 1.0] and torch.count_nonzero(gradient[2:]) == 0


def _tiny_policy() -> tuple[GaussianPolicy, torch.Tensor]:
    """A small float64 policy with non-trivial weights, and a batch of states."""
    generator = torch.Generator().manual_seed(0)
    policy = GaussianPolicy(3, 2, hidden=(4,)).double()
    with torch.no_grad():
        for parameter in policy.parameters():
            parameter.copy_(
                0.7 * torch.randn(parameter.shape, generator=generator, dtype=torch.float64)
            )
    obs = torch.randn((6, 3), generator=generator, dtype=torch.float64)
    return policy, obs


def _fisher_product(policy: GaussianPolicy, obs: torch.Tensor, damping: float):
    """v -> (H + damping I) v, H the Hessian of the mean KL to ``policy`` as it is now."""
    with torch.no_grad():
        old_mean, old_log_std = policy(obs)
    mean_kl = policy_kl(old_mean, old_log_std, policy, obs).mean()
    return fisher_vector_product(mean_kl, list(policy.parameters()), damping=damping)


def test_fisher_vector_product_matches_the_explicit_hessian_of_the_mean_kl():
    policy, obs = _tiny_policy()
    names = [name for name, _ in policy.named_parameters()]
    shapes = [parameter.shape for parameter in policy.parameters()]
    theta_old = flat_parameters(policy)
    with torch.no_grad():
        old_mean, old_log_std = policy(obs)

    def mean_kl_at(flat: torch.Tensor) -> torch.Tensor:
        tensors, offset = {}, 0
        for name, shape in zip(names, shapes, strict=True):
            count = int(np.prod(shape))
            tensors[name] = flat[offset : offset + count].reshape(shape)
            offset += count
        mean, log_std = functional_call(policy, tensors, (obs,))
        return gaussian_kl(old_mean, old_log_std, mean, log_std).mean()

    hessian = torch.autograd.functional.hessian(mean_kl_at, theta_old)  # (P, P)
    assert torch.allclose(hessian, hessian.T, atol=1e-12)
    eigenvalues = torch.linalg.eigvalsh(hessian)
    assert eigenvalues.min() > -1e-10 and eigenvalues.max() > 1e-3  # the Fisher: PSD, not zero

    mean_kl = policy_kl(old_mean, old_log_std, policy, obs).mean()
    assert mean_kl.item() == pytest.approx(0.0, abs=1e-12)  # at theta_old
    damping = 0.1
    product = fisher_vector_product(mean_kl, list(policy.parameters()), damping=damping)
    generator = torch.Generator().manual_seed(1)
    for _ in range(3):  # the graph is reused for several products
        vector = torch.randn(theta_old.shape, generator=generator, dtype=torch.float64)
        torch.testing.assert_close(product(vector), hessian @ vector + damping * vector)
    torch.testing.assert_close(_fisher_product(policy, obs, damping=0.0)(vector), hessian @ vector)


def test_fisher_matches_the_closed_form_for_the_log_std():
    # For N(mu, sigma^2) the Fisher information of log sigma is 2 per action dimension,
    # state-independent: the log_std block of H is 2 I.
    policy, obs = _tiny_policy()
    product = _fisher_product(policy, obs, damping=0.0)
    unit = torch.zeros_like(flat_parameters(policy))
    unit[0] = 1.0  # the first log_std entry (log_std comes first in parameters())
    column = product(unit)
    torch.testing.assert_close(column[:2], torch.tensor([2.0, 0.0], dtype=torch.float64))
    torch.testing.assert_close(column[2:], torch.zeros_like(column[2:]))  # no mean cross-terms


def test_cg_with_fisher_products_solves_the_damped_system():
    policy, obs = _tiny_policy()
    product = _fisher_product(policy, obs, damping=0.1)
    b = torch.randn(
        flat_parameters(policy).shape,
        generator=torch.Generator().manual_seed(2),
        dtype=torch.float64,
    )
    x = conjugate_gradient(product, b, iterations=200, residual_tolerance=1e-24)
    torch.testing.assert_close(product(x), b, atol=1e-8, rtol=1e-8)
