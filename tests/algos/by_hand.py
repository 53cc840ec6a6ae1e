"""Shared pieces of the algorithm tests' by-hand checks: a hand-made mini-batch, seeded
random transitions, and an actor's gradient of a loss with its critic frozen."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from torch import nn

from algos.common.buffers import Batch, ReplayBuffer
from algos.common.networks import frozen_parameters
from suite.types import Transition


def hand_batch() -> Batch:
    """Three rows of one-dimensional zero states and actions: terminated, truncated and
    ordinary, with rewards 1, 0.5, -1 and costs 0.2, 0.3, 0."""
    buffer = ReplayBuffer(obs_dim=1, act_dim=1, capacity=8)
    zero = np.zeros(1, dtype=np.float32)
    for reward, cost, terminated, truncated in [
        (1.0, 0.2, True, False),
        (0.5, 0.3, False, True),
        (-1.0, 0.0, False, False),
    ]:
        buffer.add(Transition(zero, zero, reward, cost, zero, terminated, truncated))
    return buffer.batch(np.arange(3))


def seeded_transitions(
    seed: int, count: int, obs_dim: int, act_dim: int, *, cost_rate: float
) -> list[Transition]:
    """``count`` random transitions of data set ``seed``: a cost of 1 at rate ``cost_rate``,
    10 % terminated, 5 % truncated."""
    data = np.random.default_rng(1000 + seed)
    return [
        Transition(
            obs=data.uniform(-1, 1, obs_dim).astype(np.float32),
            action=data.uniform(-1, 1, act_dim).astype(np.float32),
            reward=float(data.normal()),
            cost=float(data.random() < cost_rate),
            next_obs=data.uniform(-1, 1, obs_dim).astype(np.float32),
            terminated=bool(data.random() < 0.1),
            truncated=bool(data.random() < 0.05),
        )
        for _ in range(count)
    ]


def actor_gradient(actor: nn.Module, critic: nn.Module, loss: Callable[[], torch.Tensor]):
    """The actor's gradient of ``loss()`` summed over members, with the critic's weights
    frozen, as one flat vector."""
    actor.zero_grad(set_to_none=True)
    with frozen_parameters(critic):
        loss().sum().backward()
    return torch.cat([parameter.grad.flatten() for parameter in actor.parameters()])
