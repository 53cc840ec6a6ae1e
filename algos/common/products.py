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

:func:`batched_affine` is ``torch.baddbmm(bias, x, weight)`` with its forward
and backward products done by ``numpy.matmul`` on the tensors' memory (no
copies), and :func:`affine` the 2-D form. ``numpy.matmul`` runs one BLAS call
per member of the stack, so a member's product is the same for any number
of members. The bias gradient is torch's sum over the batch.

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


def _contiguous_array(tensor: torch.Tensor) -> np.ndarray:
    # Incoming gradients can be broadcast views (stride 0), which BLAS cannot read.
    return tensor.detach().contiguous().numpy()


def _swap_last(array: np.ndarray) -> np.ndarray:
    return np.swapaxes(array, -1, -2)


class _Affine(torch.autograd.Function):
    """x @ weight + bias for x (..., B, in), weight (..., in, out), bias broadcast to the output."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(x, weight)
        ctx.bias_shape = bias.shape
        return _matmul(_array(x), _array(weight)).add_(bias)

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        x, weight = ctx.saved_tensors
        upstream = _contiguous_array(grad)
        grad_x = grad_weight = grad_bias = None
        if ctx.needs_input_grad[0]:
            grad_x = _matmul(upstream, _swap_last(_array(weight)))
        if ctx.needs_input_grad[1]:
            grad_weight = _matmul(_swap_last(_array(x)), upstream)
        if ctx.needs_input_grad[2]:
            grad_bias = grad.sum_to_size(ctx.bias_shape)
        return grad_x, grad_weight, grad_bias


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


def affine(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """``torch.addmm(bias, x, weight)``: x (N, in), weight (in, out), bias (out,) -> (N, out)."""
    return _Affine.apply(x, weight, bias)
