"""Exact comparison of nested state dicts (checkpoints), shared by the tests."""

from __future__ import annotations

import torch


def assert_states_equal(a, b, path="state"):
    """``a`` and ``b`` hold the same keys, tensors equal bit for bit and equal plain values."""
    if isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and torch.equal(a, b), path
    elif isinstance(a, dict):
        assert a.keys() == b.keys(), path
        for key in a:
            assert_states_equal(a[key], b[key], f"{path}.{key}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), path
        for index, (x, y) in enumerate(zip(a, b)):
            assert_states_equal(x, y, f"{path}[{index}]")
    else:
        assert a == b, path
