"""The learners' matrix products, through NumPy's OpenBLAS: pinned, reproducible and fast.

Under the pinned numerics (:mod:`suite.numerics`) torch's products run in
MKL's ``COMPATIBLE`` branch, the only one Intel documents as giving the same
results on Intel and AMD CPUs, and it is SSE2 code: 25-35 GFLOP/s on one core
of this machine at the learners' shapes, a third of what the CPU does with
AVX2. NumPy's OpenBLAS, pinned to its Haswell kernels
(``OPENBLAS_CORETYPE=Haswell``), runs the same AVX2 + FMA code on every AVX2
CPU, with blocking constants fixed per kernel rather than measured from the
cache, and reaches 75-90 GFLOP/s at these shapes (measured here: a
(256 x 128) by (128 x 128) product, 92 against 240 us).

:func:`product` is ``left @ right`` with its forward and backward products
done by ``numpy.matmul`` on the tensors' memory (no copies); its backward is
made of the same products, so it differentiates twice (CPO's Fisher-vector
products). :func:`batched_affine` is ``torch.baddbmm(bias, x, weight)`` and
:func:`linear` is ``F.linear`` on it. ``numpy.matmul`` runs one BLAS call per
member of a stack, so a member's product is the same for any number of
members.

:data:`COUNTER` counts their multiply-adds when enabled (``suite bench``'s
floor section; autograd-level counters do not see NumPy).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch


@dataclass
class ProductCounter:
    """Multiply-adds of the products run while ``enabled`` (forward and backward)."""

    enabled: bool = False
    multiply_adds: int = 0

    def add(self, *shapes: tuple[int, ...]) -> None:
        # shapes: (..., rows, inner), (..., inner, columns) of one product
        if self.enabled:
            left, right = shapes
            self.multiply_adds += int(np.prod(left)) * int(right[-1])


COUNTER = ProductCounter()


def _matmul(left: np.ndarray, right: np.ndarray) -> torch.Tensor:
    COUNTER.add(left.shape, right.shape)
    return torch.from_numpy(np.matmul(left, right))


def _array(tensor: torch.Tensor) -> np.ndarray:
    return tensor.detach().numpy()


class _Product(torch.autograd.Function):
    """left @ right for left (..., B, in), right (..., in, out). Its backward is two more
    of these products, so it differentiates again (CPO's Fisher-vector products)."""

    @staticmethod
    def forward(ctx, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(left, right)
        return _matmul(_array(left), _array(right))

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        left, right = ctx.saved_tensors
        # Incoming gradients can be broadcast views (stride 0), which BLAS cannot read.
        grad = grad.contiguous()
        grad_left = grad_right = None
        if ctx.needs_input_grad[0]:
            grad_left = _Product.apply(grad, right.transpose(-1, -2))
        if ctx.needs_input_grad[1]:
            grad_right = _Product.apply(left.transpose(-1, -2), grad)
        return grad_left, grad_right


class _Affine(torch.autograd.Function):
    """left @ right + bias in one autograd node (an add node less per layer: about 5 %
    of a SAC step here); bias broadcast to the output, or None."""

    @staticmethod
    def forward(ctx, left: torch.Tensor, right: torch.Tensor, bias: torch.Tensor | None):
        ctx.save_for_backward(left, right)
        ctx.bias_shape = None if bias is None else bias.shape
        out = _matmul(_array(left), _array(right))
        return out if bias is None else out.add_(bias)

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        grad_left, grad_right = _Product.backward(ctx, grad)
        grad_bias = None
        if ctx.bias_shape is not None and ctx.needs_input_grad[2]:
            grad_bias = grad.sum_to_size(ctx.bias_shape)
        return grad_left, grad_right, grad_bias


def product(left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
    """``left @ right`` through NumPy's OpenBLAS, differentiable (twice and more):
    (..., B, in) @ (..., in, out), stacks of the same shape on both sides."""
    return _Product.apply(left, right)


def batched_affine(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """``torch.baddbmm(bias, x, weight)``: x (M, B, in), weight (M, in, out), bias (M, 1, out)
    -> (M, B, out), its products through NumPy's OpenBLAS (see the module docstring)."""
    return _Affine.apply(x, weight, bias)


def product_into(left: torch.Tensor, right: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
    """``torch.mm(left, right, out=out)`` (or ``torch.mv``) without autograd, through
    NumPy's OpenBLAS; ``out`` must be contiguous."""
    COUNTER.add(left.shape, right.shape if right.dim() > 1 else (*right.shape, 1))
    np.matmul(_array(left), _array(right), out=out.numpy())
    return out


def linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    """``torch.nn.functional.linear``: x (..., in), weight (out, in), bias (out,) -> (..., out),
    its products through NumPy's OpenBLAS."""
    return _Affine.apply(x, weight.t(), bias)
