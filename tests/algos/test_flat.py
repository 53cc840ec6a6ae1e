"""algos.common.flat: a group's tensors become views of one padded buffer (values kept),
backward fills the flat gradient, the fused Adam step is Adam, a member's step does not
depend on K, the target lerp is the polyak average, and deep copies stay one group."""

import copy

import pytest
import torch
from torch import nn

from algos.common.flat import ALIGNMENT, FlatParameters, flat_adam, flat_polyak_


def _layer(seed: int = 0) -> nn.Linear:
    torch.manual_seed(seed)
    return nn.Linear(5, 3)


def test_the_tensors_become_views_of_a_padded_buffer_with_their_values():
    layer = _layer()
    before = [parameter.detach().clone() for parameter in layer.parameters()]
    flat = FlatParameters(layer.parameters())
    assert flat.data.numel() % ALIGNMENT == 0 and flat.data.numel() >= 18
    for parameter, value in zip(layer.parameters(), before, strict=True):
        assert torch.equal(parameter, value)
        assert parameter.untyped_storage().data_ptr() == flat.data.untyped_storage().data_ptr()
    assert torch.equal(flat.data[18:], torch.zeros(flat.data.numel() - 18))


def test_backward_fills_the_flat_gradient_and_the_fused_step_is_adam():
    layer, reference = _layer(), _layer()
    flat = FlatParameters(layer.parameters())
    optimizer = flat_adam((flat, 1e-2))
    reference_optimizer = torch.optim.Adam(reference.parameters(), lr=1e-2, foreach=False)
    x = torch.randn(7, 5, generator=torch.Generator().manual_seed(1))
    for _ in range(5):
        flat.zero_grad()
        layer(x).pow(2).sum().backward()
        flat.check_seated()
        optimizer.step()
        reference_optimizer.zero_grad()
        reference(x).pow(2).sum().backward()
        reference_optimizer.step()
    # The same maths in another rounding order: after 5 steps of lr 1e-2 the weights
    # agree to a few float32 ulps of their size (about 0.5).
    for a, b in zip(layer.parameters(), reference.parameters(), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=64 * torch.finfo(torch.float32).eps)
    assert torch.equal(flat.data[18:], torch.zeros(flat.data.numel() - 18))  # padding stays 0


def test_a_members_fused_adam_step_does_not_depend_on_k():
    """Member 0 of stacked (K, 13, 7) and (K, 1, 1) tensors under the same gradients:
    bit-equal for K = 1, 2, 3 and 9 (buffers of different lengths, one kernel call each)."""
    start = torch.randn(9, 13, 7, generator=torch.Generator().manual_seed(2))
    results = []
    for members in (1, 2, 3, 9):
        weight = nn.Parameter(start[:members].clone())
        bias = nn.Parameter(torch.zeros(members, 1, 1))
        flat = FlatParameters([weight, bias])
        optimizer = flat_adam((flat, 3e-3))
        generator = torch.Generator().manual_seed(3)
        for _ in range(10):
            flat.zero_grad()
            weight.grad += torch.randn(13, 7, generator=generator)
            bias.grad += torch.randn(1, 1, generator=generator)
            optimizer.step()
        results.append((weight[0].detach().clone(), bias[0].detach().clone()))
    for weight, bias in results[1:]:
        assert torch.equal(weight, results[0][0]) and torch.equal(bias, results[0][1])


def test_the_target_lerp_is_the_polyak_average():
    source, target = FlatParameters(_layer(0).parameters()), FlatParameters(
        _layer(1).parameters(), gradients=False)
    expected = [(1 - 0.25) * t.double() + 0.25 * s.double()
                for t, s in zip(target.tensors, source.tensors, strict=True)]
    flat_polyak_(target, source, 0.25)
    for got, want in zip(target.tensors, expected, strict=True):
        torch.testing.assert_close(got.double(), want, rtol=0,
                                   atol=2 * torch.finfo(torch.float32).eps)


def test_a_deep_copy_is_one_group_again_and_a_replaced_gradient_is_refused():
    layer = _layer()
    flat = FlatParameters(layer.parameters())
    optimizer = flat_adam((flat, 1e-2))
    copied_layer, copied_flat, copied_optimizer = copy.deepcopy((layer, flat, optimizer))
    copied_flat.zero_grad()
    copied_layer(torch.ones(2, 5)).sum().backward()
    copied_flat.check_seated()
    copied_optimizer.step()
    assert not torch.equal(copied_layer.weight, layer.weight)  # the copy stepped alone
    assert copied_optimizer.param_groups[0]["params"][0] is copied_flat.parameter
    layer.weight.grad = None
    with pytest.raises(RuntimeError, match="re-allocated"):
        flat.check_seated()
