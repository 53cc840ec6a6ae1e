"""Conjugate gradient and Fisher-vector products, for trust-region steps (CPO, SPEC 4.5).

Natural-gradient methods need x = H^-1 g for the Fisher matrix H of the
policy, far too large to form (parameters x parameters). Two matrix-free
pieces do it:

**Conjugate gradient** (Hestenes and Stiefel 1952; Nocedal and Wright,
Algorithm 5.2) solves A x = b for a symmetric positive-definite A given only
v -> A v. From x_0 = 0, r_0 = p_0 = b:

    alpha_k = r_k.r_k / p_k.A p_k
    x_{k+1} = x_k + alpha_k p_k,     r_{k+1} = r_k - alpha_k A p_k
    beta_k  = r_{k+1}.r_{k+1} / r_k.r_k,     p_{k+1} = r_{k+1} + beta_k p_k

exact after n iterations in exact arithmetic; a few (10) are enough for a
good step direction.

**Fisher-vector products.** At theta = theta_old the Hessian of the mean KL

    KL_bar(theta) = mean_s KL(pi_old(.|s) || pi_theta(.|s))

is the Fisher information matrix (its gradient vanishes there and its
Hessian is E[grad log pi grad log pi^T]). H v is one double backward pass:
g(theta) = grad KL_bar (with ``create_graph``), then H v = grad (g . v).
Damping adds beta v (H + beta I is safely positive definite and keeps CG
stable when some directions of the policy do not move the KL).

The flat-parameter helpers view a module's parameters as one vector, the
space CG and CPO's step work in.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from torch import nn

MatrixVectorProduct = Callable[[torch.Tensor], torch.Tensor]


def conjugate_gradient(
    matrix_vector_product: MatrixVectorProduct,
    b: torch.Tensor,
    *,
    iterations: int = 10,
    residual_tolerance: float = 1e-10,
) -> torch.Tensor:
    """An approximate solution x of A x = b for symmetric positive-definite A, from x_0 = 0.

    ``matrix_vector_product`` maps a vector like ``b`` to A times it. Stops
    early when the squared residual norm falls below ``residual_tolerance``.
    """
    if iterations < 1:
        raise ValueError(f"conjugate gradient needs at least one iteration, got {iterations}")
    x = torch.zeros_like(b)
    residual = b.clone()
    direction = b.clone()
    residual_norm = torch.dot(residual, residual)
    for _ in range(iterations):
        if residual_norm <= residual_tolerance:
            break
        product = matrix_vector_product(direction)
        curvature = torch.dot(direction, product)
        if curvature <= 0:
            # Not positive definite along this direction (or numerically zero):
            # stop with the current iterate rather than step towards infinity.
            break
        alpha = residual_norm / curvature
        x = x + alpha * direction
        residual = residual - alpha * product
        new_residual_norm = torch.dot(residual, residual)
        direction = residual + (new_residual_norm / residual_norm) * direction
        residual_norm = new_residual_norm
    return x


# ---------------------------------------------------------------------------
# Flat parameters
# ---------------------------------------------------------------------------


def flat_parameters(module: nn.Module) -> torch.Tensor:
    """All parameters of ``module`` as one detached vector, in ``parameters()`` order."""
    return torch.cat([parameter.detach().reshape(-1) for parameter in module.parameters()])


@torch.no_grad()
def set_flat_parameters(module: nn.Module, vector: torch.Tensor) -> None:
    """Write a vector from :func:`flat_parameters` back into the module's parameters."""
    parameters = list(module.parameters())
    total = sum(parameter.numel() for parameter in parameters)
    if vector.numel() != total:
        raise ValueError(f"the vector has {vector.numel()} entries, the module {total} parameters")
    offset = 0
    for parameter in parameters:
        count = parameter.numel()
        parameter.copy_(vector[offset : offset + count].view_as(parameter))
        offset += count


def flat_gradient(
    output: torch.Tensor,
    parameters: Sequence[torch.Tensor],
    *,
    create_graph: bool = False,
    retain_graph: bool | None = None,
) -> torch.Tensor:
    """d output / d parameters as one vector (zeros for parameters it does not depend on)."""
    gradients = torch.autograd.grad(
        output,
        list(parameters),
        create_graph=create_graph,
        retain_graph=retain_graph,
        allow_unused=True,
    )
    return torch.cat(
        [
            torch.zeros_like(parameter).reshape(-1) if gradient is None else gradient.reshape(-1)
            for gradient, parameter in zip(gradients, parameters, strict=True)
        ]
    )


def fisher_vector_product(
    mean_kl: torch.Tensor, parameters: Sequence[torch.Tensor], *, damping: float
) -> MatrixVectorProduct:
    """v -> (H + damping I) v, with H the Hessian of ``mean_kl`` in ``parameters``.

    ``mean_kl`` is the mean KL(pi_old || pi_theta) over a batch of states,
    computed with the old policy detached, so that at theta = theta_old its
    Hessian is the Fisher matrix. The first backward pass is taken once here
    (with ``create_graph``); each product is one more backward pass through it.
    """
    if damping < 0:
        raise ValueError(f"damping must be >= 0, got {damping}")
    parameters = list(parameters)
    kl_gradient = flat_gradient(mean_kl, parameters, create_graph=True)  # (P,)

    def product(vector: torch.Tensor) -> torch.Tensor:
        directional = torch.dot(kl_gradient, vector.detach())
        hessian_vector = flat_gradient(directional, parameters, retain_graph=True)  # (P,)
        return hessian_vector + damping * vector

    return product
