"""The FIFO replay buffer: wrap-around, terminated vs truncated, batches, state."""

from __future__ import annotations

import io

import numpy as np
import pytest
import torch

from algos.common.buffers import Batch, ReplayBuffer, concatenate_batches, gather_batch
from suite.types import Transition


def _transition(index: int, *, terminated: bool = False, truncated: bool = False) -> Transition:
    """A transition whose every field encodes ``index``."""
    return Transition(
        obs=np.full(3, index, dtype=np.float32),
        action=np.full(2, -index, dtype=np.float32),
        reward=float(index),
        cost=0.5 * index,
        next_obs=np.full(3, index + 0.5, dtype=np.float32),
        terminated=terminated,
        truncated=truncated,
    )


def _filled(count: int, capacity: int = 10) -> ReplayBuffer:
    buffer = ReplayBuffer(obs_dim=3, act_dim=2, capacity=capacity)
    for index in range(count):
        buffer.add(_transition(index, terminated=index % 3 == 1, truncated=index % 3 == 2))
    return buffer


def test_add_stores_every_field():
    buffer = _filled(3)
    assert len(buffer) == 3
    batch = buffer.batch(np.array([2, 0, 1]))
    assert isinstance(batch, Batch) and len(batch) == 3
    np.testing.assert_array_equal(batch.obs.numpy(), np.repeat([[2.0], [0.0], [1.0]], 3, axis=1))
    np.testing.assert_array_equal(
        batch.action.numpy(), np.repeat([[-2.0], [0.0], [-1.0]], 2, axis=1)
    )
    np.testing.assert_array_equal(batch.reward.numpy(), [2.0, 0.0, 1.0])
    np.testing.assert_array_equal(batch.cost.numpy(), [1.0, 0.0, 0.5])
    np.testing.assert_array_equal(batch.next_obs.numpy()[:, 0], [2.5, 0.5, 1.5])
    for tensor in (batch.obs, batch.action, batch.reward, batch.cost, batch.terminated):
        assert tensor.dtype == torch.float32


def test_terminated_and_truncated_are_kept_apart():
    batch = _filled(3).batch(np.arange(3))
    np.testing.assert_array_equal(batch.terminated.numpy(), [0.0, 1.0, 0.0])
    np.testing.assert_array_equal(batch.truncated.numpy(), [0.0, 0.0, 1.0])
    # Only termination stops bootstrapping.
    assert torch.equal(batch.done, batch.terminated)


def test_fifo_wraps_around_overwriting_the_oldest():
    buffer = _filled(7, capacity=4)
    assert len(buffer) == 4
    # Slots 0..3 were written 0,1,2,3 then 4,5,6 overwrote slots 0,1,2.
    np.testing.assert_array_equal(buffer.reward, [4.0, 5.0, 6.0, 3.0])
    assert sorted(buffer.batch(np.arange(4)).reward.tolist()) == [3.0, 4.0, 5.0, 6.0]
    # The flags wrap with their transitions: 4 -> terminated, 5 -> truncated, 6 -> neither, 3 -> neither
    np.testing.assert_array_equal(buffer.terminated, [True, False, False, False])
    np.testing.assert_array_equal(buffer.truncated, [False, True, False, False])
    buffer.add(_transition(7))
    np.testing.assert_array_equal(buffer.reward, [4.0, 5.0, 6.0, 7.0])


def test_sample_is_uniform_over_the_filled_part_and_reproducible():
    buffer = _filled(5, capacity=100)
    first = buffer.sample(1000, np.random.default_rng(0))
    second = buffer.sample(1000, np.random.default_rng(0))
    assert torch.equal(first.obs, second.obs) and len(first) == 1000
    assert set(first.reward.tolist()) == {0.0, 1.0, 2.0, 3.0, 4.0}
    indices = buffer.sample_indices(50, np.random.default_rng(1))
    assert indices.dtype == np.int64 and indices.min() >= 0 and indices.max() < 5


def test_empty_buffer_refuses_to_sample():
    with pytest.raises(ValueError, match="empty"):
        ReplayBuffer(1, 1, capacity=4).sample(2, np.random.default_rng(0))
    with pytest.raises(ValueError):
        ReplayBuffer(1, 1, capacity=0)


def test_batches_from_several_buffers_concatenate_in_order():
    # DS-AHP-SAC composes a mini-batch from its tier buffers this way.
    tier_a, tier_b = _filled(3), ReplayBuffer(3, 2, capacity=5)
    tier_b.add(_transition(9, terminated=True))
    batch = concatenate_batches([tier_a.batch(np.array([0, 1])), tier_b.batch(np.array([0, 0, 0]))])
    assert len(batch) == 5
    np.testing.assert_array_equal(batch.reward.numpy(), [0.0, 1.0, 9.0, 9.0, 9.0])
    np.testing.assert_array_equal(batch.done.numpy(), [0.0, 1.0, 1.0, 1.0, 1.0])
    assert batch.obs.shape == (5, 3) and batch.action.shape == (5, 2)
    with pytest.raises(ValueError):
        concatenate_batches([])


def test_gather_batch_equals_concatenated_batches_bit_for_bit():
    # The tiered replay gathers its mini-batch in one pass; the tensors are the same.
    tier_a, tier_b, tier_c = _filled(7), _filled(4, capacity=5), _filled(2)
    parts = [(tier_a, np.array([6, 0, 3, 3])), (tier_b, np.array([1])), (tier_c, np.array([1, 0]))]
    gathered = gather_batch(parts)
    joined = concatenate_batches([buffer.batch(indices) for buffer, indices in parts])
    for name in ("obs", "action", "reward", "cost", "next_obs", "terminated", "truncated"):
        a, b = getattr(gathered, name), getattr(joined, name)
        assert a.dtype == b.dtype == torch.float32 and torch.equal(a, b), name
    single = gather_batch(parts[:1])
    assert torch.equal(single.obs, tier_a.batch(parts[0][1]).obs)
    with pytest.raises(ValueError):
        gather_batch([])


def test_state_dict_round_trip_continues_identically():
    original = _filled(6, capacity=4)  # wrapped
    state = original.state_dict()
    original.add(_transition(100))  # the state is a copy, not a view
    assert 100.0 not in state["reward"].tolist()

    saved = io.BytesIO()
    torch.save(state, saved)
    saved.seek(0)
    restored = ReplayBuffer(3, 2, capacity=4)
    restored.load_state_dict(torch.load(saved, weights_only=True))
    restored.add(_transition(100))
    for name in ("obs", "action", "reward", "cost", "next_obs", "terminated", "truncated"):
        np.testing.assert_array_equal(getattr(restored, name), getattr(original, name))
    assert len(restored) == len(original)
    rng_a, rng_b = np.random.default_rng(4), np.random.default_rng(4)
    assert torch.equal(original.sample(8, rng_a).obs, restored.sample(8, rng_b).obs)


def test_state_dict_of_a_partly_filled_buffer_and_mismatch():
    state = _filled(2, capacity=10).state_dict()
    assert state["size"] == 2 and state["reward"].shape == (2,)
    restored = ReplayBuffer(3, 2, capacity=10)
    restored.load_state_dict(state)
    assert len(restored) == 2
    with pytest.raises(ValueError, match="capacity"):
        ReplayBuffer(3, 2, capacity=11).load_state_dict(state)
