"""Replay storage for the off-policy algorithms (SPEC 4.1-4.3).

:class:`ReplayBuffer` is a NumPy FIFO of transitions: once full, each new
transition overwrites the oldest. It keeps ``terminated`` and ``truncated``
apart; a sampled :class:`Batch` exposes ``done = terminated`` for the Bellman
targets, because truncation (a time limit) is bootstrapped through, for the
reward and the cost critics alike.

Several buffers compose: DS-AHP-SAC's four tiers (SPEC 4.2) are four
instances, a mini-batch is drawn from each with :meth:`ReplayBuffer.sample`
(or :meth:`ReplayBuffer.sample_indices` + :meth:`ReplayBuffer.batch`), and
:func:`concatenate_batches` joins them in order.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from suite.types import Transition

DEFAULT_CAPACITY = 500_000  # SPEC 4, shared defaults

# The arrays of one buffer, in the order of a Transition.
_FIELDS = ("obs", "action", "reward", "cost", "next_obs", "terminated", "truncated")


@dataclass(frozen=True)
class Batch:
    """A mini-batch of transitions as float32 torch tensors (B = batch size)."""

    obs: torch.Tensor  # (B, obs_dim)
    action: torch.Tensor  # (B, act_dim)
    reward: torch.Tensor  # (B,)
    cost: torch.Tensor  # (B,)
    next_obs: torch.Tensor  # (B, obs_dim)
    terminated: torch.Tensor  # (B,) 1.0 where the episode ended in a terminal state
    truncated: torch.Tensor  # (B,) 1.0 where it was cut by a time limit

    @property
    def done(self) -> torch.Tensor:
        """The bootstrap mask of the Bellman targets: terminated only, (B,)."""
        return self.terminated

    def __len__(self) -> int:
        return int(self.reward.shape[0])


def concatenate_batches(batches: Sequence[Batch]) -> Batch:
    """One batch holding ``batches`` back to back, in the order given."""
    if not batches:
        raise ValueError("concatenate_batches needs at least one batch")
    return Batch(
        **{name: torch.cat([getattr(batch, name) for batch in batches]) for name in _FIELDS}
    )


def gather_batch(parts: Sequence[tuple[ReplayBuffer, np.ndarray]]) -> Batch:
    """The rows at ``indices`` of each ``(buffer, indices)`` part, back to back in
    the order given, as one :class:`Batch`.

    The same tensors as ``concatenate_batches([buffer.batch(indices) for buffer,
    indices in parts])``, with each field gathered into one array and wrapped
    once instead of a batch per part joined by ``torch.cat``: a third less time
    for a tiered mini-batch of four parts.
    """
    if not parts:
        raise ValueError("gather_batch needs at least one part")
    parts = [(buffer, np.asarray(indices, dtype=np.int64)) for buffer, indices in parts]
    fields: dict[str, torch.Tensor] = {}
    for name in _FIELDS:
        rows = [getattr(buffer, name)[indices] for buffer, indices in parts]
        array = rows[0] if len(rows) == 1 else np.concatenate(rows)
        if array.dtype == np.bool_:  # the episode-end flags, as float32 masks
            array = array.astype(np.float32)
        fields[name] = torch.from_numpy(array)
    return Batch(**fields)


class ReplayBuffer:
    """A FIFO replay buffer of fixed capacity, stored as preallocated NumPy arrays.

    Observations, actions, rewards and costs are float32; the two episode-end
    flags are bool. Memory is reserved lazily by the OS, so a large capacity
    costs only what is filled.
    """

    def __init__(self, obs_dim: int, act_dim: int, capacity: int = DEFAULT_CAPACITY) -> None:
        if capacity < 1:
            raise ValueError(f"replay capacity must be positive, got {capacity}")
        self.obs_dim = int(obs_dim)
        self.act_dim = int(act_dim)
        self.capacity = int(capacity)
        self.obs = np.zeros((self.capacity, self.obs_dim), dtype=np.float32)
        self.action = np.zeros((self.capacity, self.act_dim), dtype=np.float32)
        self.reward = np.zeros(self.capacity, dtype=np.float32)
        self.cost = np.zeros(self.capacity, dtype=np.float32)
        self.next_obs = np.zeros((self.capacity, self.obs_dim), dtype=np.float32)
        self.terminated = np.zeros(self.capacity, dtype=bool)
        self.truncated = np.zeros(self.capacity, dtype=bool)
        self._position = 0  # where the next transition goes
        self._size = 0

    def __len__(self) -> int:
        return self._size

    def add(self, transition: Transition) -> None:
        """Store one transition, overwriting the oldest when full."""
        index = self._position
        self.obs[index] = np.asarray(transition.obs, dtype=np.float32).reshape(self.obs_dim)
        self.action[index] = np.asarray(transition.action, dtype=np.float32).reshape(self.act_dim)
        self.reward[index] = transition.reward
        self.cost[index] = transition.cost
        self.next_obs[index] = np.asarray(transition.next_obs, dtype=np.float32).reshape(
            self.obs_dim
        )
        self.terminated[index] = bool(transition.terminated)
        self.truncated[index] = bool(transition.truncated)
        self._position = (index + 1) % self.capacity
        self._size = min(self._size + 1, self.capacity)

    def sample_indices(self, batch_size: int, rng: np.random.Generator) -> np.ndarray:
        """``batch_size`` storage indices drawn uniformly with replacement, (B,) int64."""
        if self._size == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        return rng.integers(0, self._size, size=int(batch_size), dtype=np.int64)

    def batch(self, indices: np.ndarray) -> Batch:
        """The transitions at storage ``indices`` as a :class:`Batch`."""
        indices = np.asarray(indices, dtype=np.int64)
        return Batch(
            obs=torch.from_numpy(self.obs[indices]),
            action=torch.from_numpy(self.action[indices]),
            reward=torch.from_numpy(self.reward[indices]),
            cost=torch.from_numpy(self.cost[indices]),
            next_obs=torch.from_numpy(self.next_obs[indices]),
            terminated=torch.from_numpy(self.terminated[indices].astype(np.float32)),
            truncated=torch.from_numpy(self.truncated[indices].astype(np.float32)),
        )

    def sample(self, batch_size: int, rng: np.random.Generator) -> Batch:
        """A uniform mini-batch (with replacement), drawn with ``rng``."""
        return self.batch(self.sample_indices(batch_size, rng))

    def state_dict(self) -> dict[str, Any]:
        """A copy of the filled part, in storage order, plus the write position.

        Arrays are stored as torch tensors so that the state survives
        ``torch.load(..., weights_only=True)``.
        """
        state: dict[str, Any] = {
            "capacity": self.capacity,
            "obs_dim": self.obs_dim,
            "act_dim": self.act_dim,
            "position": self._position,
            "size": self._size,
        }
        for name in _FIELDS:
            state[name] = torch.from_numpy(getattr(self, name)[: self._size].copy())
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a state from :meth:`state_dict` (same capacity and dimensions)."""
        shape = (state["capacity"], state["obs_dim"], state["act_dim"])
        if shape != (self.capacity, self.obs_dim, self.act_dim):
            raise ValueError(
                f"replay state has (capacity, obs_dim, act_dim) = {shape}, "
                f"this buffer {(self.capacity, self.obs_dim, self.act_dim)}"
            )
        size = int(state["size"])
        for name in _FIELDS:
            array = getattr(self, name)
            # Rows at and beyond ``size`` are never read before being overwritten.
            array[:size] = np.asarray(state[name]).reshape(array[:size].shape)
        self._size = size
        self._position = int(state["position"])
