"""algos.common.products: the NumPy-backed products are torch's baddbmm / addmm, to within
the rounding bound of a float32 dot product, gradients included; a member's result does not
depend on the other members; and the counter sees every product."""

import numpy as np
import pytest
import torch

from algos.common.products import COUNTER, batched_affine, linear, product, product_into

U = np.finfo(np.float32).eps / 2  # unit roundoff of float32


def _bound(inner: int, magnitudes: np.ndarray) -> np.ndarray:
    """Higham's bound on a float32 dot product of length ``inner`` (plus a bias add):
    gamma_n * sum |a_i b_i|, gamma_n = n u / (1 - n u)."""
    n = inner + 1
    return n * U / (1 - n * U) * magnitudes


def _exact_affine(x, w, b):
    return x.double() @ w.double() + b.double()


@pytest.mark.parametrize("shape", [(3, 256, 23, 64), (1, 256, 128, 128), (4, 17, 64, 1)])
def test_batched_affine_and_its_gradients_are_within_the_rounding_bound(shape):
    members, batch, inner, out = shape
    generator = torch.Generator().manual_seed(0)
    x = torch.randn(members, batch, inner, generator=generator, requires_grad=True)
    w = torch.randn(members, inner, out, generator=generator, requires_grad=True)
    b = torch.randn(members, 1, out, generator=generator, requires_grad=True)
    upstream = torch.randn(members, batch, out, generator=generator)
    y = batched_affine(x, w, b)
    (y * upstream).sum().backward()

    exact = _exact_affine(x.detach(), w.detach(), b.detach())
    magnitude = x.detach().abs().double() @ w.detach().abs().double() + b.detach().abs().double()
    assert np.all(np.abs(y.detach().double() - exact).numpy() <= _bound(inner, magnitude.numpy()))
    g = upstream.double()
    checks = [
        (x.grad, g @ w.detach().double().transpose(1, 2),
         g.abs() @ w.detach().abs().double().transpose(1, 2), out),
        (w.grad, x.detach().double().transpose(1, 2) @ g,
         x.detach().abs().double().transpose(1, 2) @ g.abs(), batch),
        (b.grad, g.sum(dim=1, keepdim=True), g.abs().sum(dim=1, keepdim=True), batch),
    ]
    for got, exact_grad, magnitude, length in checks:
        error = np.abs(got.double() - exact_grad).numpy()
        assert np.all(error <= _bound(length, magnitude.numpy()))


def test_linear_is_f_linear_within_the_rounding_bound_and_product_into_is_mm():
    generator = torch.Generator().manual_seed(1)
    x, w, b = (torch.randn(40, 23, generator=generator), torch.randn(23, 7, generator=generator),
               torch.randn(7, generator=generator))
    magnitude = (x.abs().double() @ w.abs().double() + b.abs().double()).numpy()
    error = np.abs(linear(x, w.t(), b).double() - _exact_affine(x, w, b)).numpy()
    assert np.all(error <= _bound(23, magnitude))
    out = torch.empty(40, 7)
    assert product_into(x, w, out) is out
    assert torch.equal(out, torch.from_numpy(x.numpy() @ w.numpy()))


def test_a_members_product_does_not_depend_on_the_other_members():
    generator = torch.Generator().manual_seed(2)
    x = torch.randn(5, 256, 64, generator=generator)
    w = torch.randn(5, 64, 33, generator=generator)
    b = torch.randn(5, 1, 33, generator=generator)
    upstream = torch.randn(5, 256, 33, generator=generator)
    results = []
    for members in (1, 3, 5):
        leaves = [t[:members].clone().requires_grad_() for t in (x, w, b)]
        y = batched_affine(*leaves)
        (y * upstream[:members]).sum().backward()
        results.append([y.detach()[0], *(leaf.grad[0] for leaf in leaves)])
    for other in results[1:]:
        for a, c in zip(results[0], other, strict=True):
            assert torch.equal(a, c)


def test_the_counter_sees_the_forward_and_both_backward_products():
    x = torch.randn(5, 256, 64, requires_grad=True)
    w = torch.randn(5, 64, 32, requires_grad=True)
    b = torch.zeros(5, 1, 32, requires_grad=True)
    COUNTER.enabled, COUNTER.multiply_adds = True, 0
    try:
        batched_affine(x, w, b).sum().backward()
    finally:
        COUNTER.enabled = False
    assert COUNTER.multiply_adds == 3 * 5 * 256 * 64 * 32


def test_the_product_differentiates_twice_as_torch_matmul_does():
    """A Hessian-vector product through two layers (what CPO's Fisher-vector product
    does): within the rounding bound of float32 of the one torch's matmul gives."""
    generator = torch.Generator().manual_seed(4)
    x = torch.randn(64, 6, generator=generator)
    start = [torch.randn(6, 16, generator=generator), torch.randn(16, 3, generator=generator)]
    vector = [torch.randn_like(w) for w in start]
    results = []
    for multiply in (product, torch.matmul):
        weights = [w.clone().double().requires_grad_() if multiply is torch.matmul
                   else w.clone().requires_grad_() for w in start]
        inputs = x.double() if multiply is torch.matmul else x
        loss = torch.tanh(multiply(torch.tanh(multiply(inputs, weights[0])), weights[1])).pow(2).sum()
        grads = torch.autograd.grad(loss, weights, create_graph=True)
        dot = sum((g * v.to(g.dtype)).sum() for g, v in zip(grads, vector, strict=True))
        results.append(torch.autograd.grad(dot, weights))
    for got, exact in zip(*results, strict=True):
        scale = exact.abs().max().item()
        # The chain is about ten products of at most 64 terms and a dozen elementwise
        # steps, each at most ~65 unit roundoffs of the scale: 2000 u bounds it with room.
        assert (got.double() - exact).abs().max().item() <= 2000 * U * scale
