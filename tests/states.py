"""Exact comparison of nested state dicts (checkpoints) and of networks, shared by the tests."""

from __future__ import annotations

import math

import torch
from torch import nn


def assert_states_equal(a, b, path="state"):
    """``a`` and ``b`` hold the same keys, tensors of one dtype equal bit for bit, and equal
    plain values (a NaN float equals a NaN: a state that holds one is restored as it was)."""
    if isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and a.dtype == b.dtype and torch.equal(a, b), path
    elif isinstance(a, dict):
        assert a.keys() == b.keys(), path
        for key in a:
            assert_states_equal(a[key], b[key], f"{path}.{key}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), path
        for index, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_states_equal(x, y, f"{path}[{index}]")
    else:
        assert a == b or (isinstance(a, float) and math.isnan(a) and math.isnan(b)), path


def assert_parameters_equal(a: nn.Module, b: nn.Module, path="parameters"):
    """Two networks of one layout hold the same parameters, bit for bit."""
    for x, y in zip(a.parameters(), b.parameters(), strict=True):
        assert torch.equal(x, y), path
