"""A whole MLP as one autograd node, its backward written out: the same numbers, less overhead.

Layer by layer, autograd records a product node and an activation node, and its
engine visits each one on the way back; at the learners' shapes that costs more
than the arithmetic of a layer (docs/benchmarks.md, issue 19). :func:`mlp_apply`
runs every layer of an MLP in one :class:`torch.autograd.Function` and its
backward by hand, with the operations autograd runs for the per-layer graph, in
its order:

- the activation's gradient by the kernel autograd itself calls
  (``threshold_backward`` for ReLU, ``tanh_backward`` for tanh), from the
  layer's output;
- each layer's two products through NumPy's OpenBLAS, as
  :mod:`algos.common.products` does them, and the bias gradient as
  ``sum_to_size``;
- except the input gradient of a layer of width 1 (a critic's output layer):
  an outer product, which NumPy runs outside BLAS (a strided (1, n) operand)
  at a fiftieth of the speed; computed as a broadcast multiply plus 0.0, it
  rounds exactly as that loop does (one product added to a zero).

So a network gives the same numbers bit for bit through this node as through
the per-layer graph (tested). The node differentiates once: where a second
derivative is needed (CPO's Fisher-vector products) the per-layer graph stays.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch.autograd.function import once_differentiable

from algos.common.products import COUNTER

# Activations the node differentiates by hand: the in-place forward, and the
# backward kernel autograd calls for it (both need only the layer's output).
FORWARD = {"relu": torch.relu_, "tanh": torch.tanh_}
BACKWARD = {
    "relu": lambda grad, out: torch.ops.aten.threshold_backward(grad, out, 0),
    "tanh": torch.ops.aten.tanh_backward,
}
SUPPORTED = frozenset(FORWARD)


def _product(left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
    COUNTER.add(left.shape, right.shape)
    return torch.from_numpy(np.matmul(left.detach().numpy(), right.detach().numpy()))


class _MLP(torch.autograd.Function):
    """x -> layers: ``out_i = act_i(in_i @ W_i + b_i)``; W_i (..., in, out), or (out, in) as
    ``nn.Linear`` holds it where ``transposed``; b_i broadcast to the output;
    ``activations[i]`` a name of FORWARD or None (linear)."""

    @staticmethod
    def forward(ctx, activations: tuple[str | None, ...], transposed: bool, x: torch.Tensor,
                *tensors):
        layers = len(activations)
        weights, biases = tensors[:layers], tensors[layers:]
        if transposed:
            weights = tuple(weight.t() for weight in weights)
        values = [x]
        for weight, bias, activation in zip(weights, biases, activations):
            out = _product(values[-1], weight).add_(bias)
            if activation is not None:
                FORWARD[activation](out)
            values.append(out)
        ctx.activations = activations
        ctx.transposed = transposed
        ctx.bias_shapes = [bias.shape for bias in biases]
        ctx.save_for_backward(*values, *weights)
        return values[-1]

    @staticmethod
    @once_differentiable
    def backward(ctx, grad: torch.Tensor):
        activations = ctx.activations
        layers = len(activations)
        saved = ctx.saved_tensors
        values, weights = saved[: layers + 1], saved[layers + 1 :]
        needs = ctx.needs_input_grad[2:]  # (x, *weights, *biases)
        weight_grads: list[torch.Tensor | None] = [None] * layers
        bias_grads: list[torch.Tensor | None] = [None] * layers
        for index in reversed(range(layers)):
            if activations[index] is not None:
                grad = BACKWARD[activations[index]](grad, values[index + 1])
            # The products read a dense copy (an incoming gradient can be a stride-0
            # broadcast, which BLAS cannot read); the bias sum reads the gradient itself,
            # as the per-layer graph's does (a reduction's order may follow the layout).
            dense = grad.contiguous()
            if needs[1 + index]:
                weight_grad = _product(values[index].transpose(-1, -2), dense)
                weight_grads[index] = weight_grad.t() if ctx.transposed else weight_grad
            if needs[1 + layers + index]:
                bias_grads[index] = grad.sum_to_size(ctx.bias_shapes[index])
            if index == 0 and not needs[0]:
                break
            weight = weights[index]
            if weight.shape[-1] == 1:  # see the module docstring
                COUNTER.add(dense.shape, weight.transpose(-1, -2).shape)
                grad = (dense * weight.transpose(-1, -2)).add_(0.0)
            else:
                grad = _product(dense, weight.transpose(-1, -2))
        input_grad = grad if needs[0] else None
        return (None, None, input_grad, *weight_grads, *bias_grads)


def mlp_apply(
    x: torch.Tensor,
    weights: Sequence[torch.Tensor],
    biases: Sequence[torch.Tensor],
    activations: Sequence[str | None],
    *,
    transposed: bool = False,
) -> torch.Tensor:
    """The layers ``x @ W_i + b_i`` with ``activations[i]`` after each (None: linear), as one
    autograd node: x (..., B, in), W_i (..., in_i, out_i) (``transposed``: (out_i, in_i),
    ``nn.Linear``'s layout, for x (B, in)), b_i broadcastable to the output."""
    return _MLP.apply(tuple(activations), transposed, x, *weights, *biases)
