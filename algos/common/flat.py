"""One flat buffer per group of parameters: a fused Adam step, one zeroing, one target lerp.

A learner's networks hold a few dozen small tensors; torch's per-tensor Adam
runs about ten kernels on each of them every step, and zeroing gradients or
moving a target network one more per tensor. :class:`FlatParameters` makes
the parameters of a group (a network, or a network and a temperature) views
into one contiguous buffer and their gradients views into another, so that
the whole group steps with one call of torch's fused Adam kernel
(:func:`flat_adam`), zeroes with one ``zero_()`` and tracks its target with
one ``lerp_`` (:func:`flat_polyak_`).

**K-independence.** Every member of a seed batch must get the same numbers
whatever K is. A vectorised ATen loop (the fused kernel among them) runs its
vector body over the leading multiple of the vector width and handles the
rest in a tail, which need not round as the body does (torch's fused CPU
Adam has run its tail as a scalar loop in double); which entries fall in that
tail would depend on the buffer's length, so on K. The buffer is therefore
padded to a multiple of :data:`ALIGNMENT` floats (a multiple of every vector
width ATen uses: 8 floats in AVX2 and the default kernels, 16 in AVX-512): no
entry is ever in a tail, so how a tail rounds cannot matter. The padding has
zero gradient, so Adam leaves it at zero. This holds on one thread, as every
training process runs (``parallel_for`` would cut the buffer into chunks).
"""

from __future__ import annotations

import copy
from collections.abc import Iterable

import torch
from torch import nn

# Floats: every buffer's length is a multiple of this (see the module docstring).
ALIGNMENT = 64


def _padded(length: int) -> int:
    return -(-length // ALIGNMENT) * ALIGNMENT


class FlatParameters:
    """``parameters`` re-seated as views of one buffer (values kept), and their
    gradients as views of another (zero), for a learner to step as one tensor.

    ``parameter`` is what an optimiser steps: an ``nn.Parameter`` over the
    whole buffer whose ``.grad`` is the whole gradient buffer. Backward
    accumulates into each view in place, so it fills the flat gradient.
    ``gradients=False`` (a target network) allocates no gradient buffer.
    """

    def __init__(self, parameters: Iterable[torch.Tensor], *, gradients: bool = True) -> None:
        self.tensors = list(parameters)
        length = _padded(sum(tensor.numel() for tensor in self.tensors))
        dtype = self.tensors[0].dtype if self.tensors else torch.float32
        self.parameter = nn.Parameter(torch.zeros(length, dtype=dtype), requires_grad=gradients)
        if gradients:
            self.parameter.grad = torch.zeros(length, dtype=dtype)
        self._seat(copy_values=True)

    @property
    def data(self) -> torch.Tensor:
        return self.parameter.detach()

    @property
    def grad(self) -> torch.Tensor | None:
        return self.parameter.grad

    def _seat(self, *, copy_values: bool) -> None:
        offset = 0
        with torch.no_grad():
            for tensor in self.tensors:
                size = tensor.numel()
                view = self.parameter.detach()[offset:offset + size].view_as(tensor)
                if copy_values:
                    view.copy_(tensor)
                tensor.data = view
                if self.grad is not None:
                    tensor.grad = self.grad[offset:offset + size].view_as(tensor)
                offset += size

    def __deepcopy__(self, memo: dict) -> FlatParameters:
        # Deep copies of the modules and the optimiser would each clone their tensors
        # on their own; re-seat the copies on a copy of this buffer, so that they stay
        # one group (the same objects whichever of them is copied first, via memo).
        copied = object.__new__(FlatParameters)
        memo[id(self)] = copied
        copied.parameter = copy.deepcopy(self.parameter, memo)
        if self.grad is not None:
            copied.parameter.grad = self.grad.clone()
        copied.tensors = [copy.deepcopy(tensor, memo) for tensor in self.tensors]
        copied._seat(copy_values=False)
        return copied

    def unflatten(self, flat: torch.Tensor) -> list[torch.Tensor]:
        """Views of a buffer of this group's layout (an Adam moment, say) shaped as its
        tensors, in their order (the padding left out)."""
        views, offset = [], 0
        for tensor in self.tensors:
            views.append(flat[offset:offset + tensor.numel()].view_as(tensor))
            offset += tensor.numel()
        return views

    def zero_grad(self) -> None:
        """Zero every gradient, in place (the views stay the ones backward fills)."""
        if self.grad is not None:
            self.grad.zero_()

    def check_seated(self) -> None:
        """Raise if a gradient was replaced rather than filled in place (it would be lost
        to the optimiser): what an ``optimizer.zero_grad()`` with ``set_to_none`` does."""
        if self.grad is None:
            return
        start, end = self.grad.data_ptr(), self.grad.data_ptr() + self.grad.nbytes
        for tensor in self.tensors:
            if tensor.grad is None or not start <= tensor.grad.data_ptr() < end:
                raise RuntimeError("a flat parameter's gradient was re-allocated; zero the "
                                   "group with FlatParameters.zero_grad(), not set_to_none")


class FlatAdam(torch.optim.Adam):
    """torch's fused Adam whose ``step`` calls the fused kernel itself once every group has
    its state: the kernel ``Optimizer.step`` ends in, with the same arguments, after the
    same step-count increment, so the same numbers (tested), without the hooks, device
    grouping and checks around it (about 130 us a call, three calls per SAC step, where
    the kernel takes 15). The first step, and any setting the direct call does not cover
    (amsgrad, maximize, decoupled weight decay, a tensor learning rate), go through
    ``torch.optim.Adam.step``; so do state dicts, which are Adam's."""

    def step(self, closure=None):
        if closure is not None or not self._direct_step():
            return super().step(closure)
        return None

    @torch.no_grad()
    def _direct_step(self) -> bool:
        calls = []
        for group in self.param_groups:
            if (group["amsgrad"] or group["maximize"] or group.get("decoupled_weight_decay")
                    or isinstance(group["lr"], torch.Tensor) or not group.get("fused")):
                return False
            params = [parameter for parameter in group["params"] if parameter.grad is not None]
            states = [self.state.get(parameter) for parameter in params]
            if not all(states):  # Adam.step initialises the state
                return False
            calls.append((group, params, states))
        for group, params, states in calls:
            steps = [state["step"] for state in states]
            torch._foreach_add_(steps, 1)
            beta1, beta2 = group["betas"]
            torch._fused_adam_(
                params, [parameter.grad for parameter in params],
                [state["exp_avg"] for state in states], [state["exp_avg_sq"] for state in states],
                [], steps, amsgrad=False, lr=group["lr"], beta1=beta1, beta2=beta2,
                weight_decay=group["weight_decay"], eps=group["eps"], maximize=False,
                grad_scale=None, found_inf=None,
            )
        return True


def flat_adam(*groups: tuple[FlatParameters, float], **settings) -> FlatAdam:
    """torch's fused Adam over flat groups, each ``(group, learning rate)``: one kernel call
    per group and step. Adam is elementwise, so over stacked members it is K
    independent Adams (its step count is shared: all members step together)."""
    return FlatAdam(
        [{"params": [group.parameter], "lr": lr} for group, lr in groups], fused=True, **settings
    )


@torch.no_grad()
def flat_polyak_(target: FlatParameters, source: FlatParameters, tau: float) -> None:
    """target <- target + tau * (source - target): the polyak average, one kernel."""
    target.data.lerp_(source.data, tau)


def flat_step(
    group: FlatParameters, optimizer: torch.optim.Optimizer, loss: torch.Tensor,
    *, max_grad_norm: float | None = None,
) -> None:
    """Zero the group's gradient, backpropagate ``loss``, clip the gradient's global norm
    to ``max_grad_norm`` (as ``clip_grad_norm_``: scaled by max / (norm + 1e-6) where
    that is below 1; the norm of the flat buffer, its zero padding adding nothing) and
    step ``optimizer``, for one unbatched network."""
    group.zero_grad()
    loss.backward()
    if max_grad_norm is not None:
        norm = torch.linalg.vector_norm(group.grad)
        group.grad.mul_(torch.clamp(max_grad_norm / (norm + 1e-6), max=1.0))
    optimizer.step()
