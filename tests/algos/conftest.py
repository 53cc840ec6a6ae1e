"""Shared fixtures of the algorithm tests."""

import pytest
import torch


@pytest.fixture(autouse=True)
def _one_thread():
    """Torch on one thread, as the runner's workers run it: CPU results are then
    bit-identical from run to run, which the determinism tests rely on."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)
