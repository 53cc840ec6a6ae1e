"""Settings and builders shared by the SAC-Lagrangian test modules (tests/algos/test_sac_lag*.py)."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import torch

from algos.common.buffers import ReplayBuffer
from algos.common.sac_family import MemberBatch
from algos.sac_lag import SACLagrangianConfig, SACLagrangianLearner
from suite.types import Transition
from tests.tiny import FAST_SAC

SEPARATE, SINGLE = "separate-cost-critic", "penalised-reward"  # the two critic forms
EPS = float(torch.finfo(torch.float32).eps)
FAST = {**FAST_SAC, "buffer_capacity": 5000}


def sac_lag_config(**overrides) -> SACLagrangianConfig:
    """FAST with ``overrides``."""
    return SACLagrangianConfig(**{**FAST, **overrides})


def random_transitions(
    count: int, obs_dim: int = 1, act_dim: int = 1, seed: int = 0
) -> Iterator[Transition]:
    """``count`` random transitions (costs in [0, 1), 10 % terminated, 10 % truncated)."""
    rng = np.random.default_rng(seed)
    for _ in range(count):
        yield Transition(
            rng.uniform(-1, 1, size=obs_dim).astype(np.float32),
            rng.uniform(-1, 1, size=act_dim).astype(np.float32),
            float(rng.normal()),
            float(rng.uniform() < 0.4) * rng.uniform(),
            rng.uniform(-1, 1, size=obs_dim).astype(np.float32),
            bool(rng.uniform() < 0.1),
            bool(rng.uniform() < 0.1),
        )


def member_batch(seeds, batch_size: int = 32, obs_dim: int = 1, act_dim: int = 1) -> MemberBatch:
    """Member k's mini-batch from a replay of random transitions seeded ``seeds[k]``."""
    batches = []
    for seed in seeds:
        buffer = ReplayBuffer(obs_dim, act_dim, capacity=256)
        for transition in random_transitions(128, obs_dim, act_dim, seed):
            buffer.add(transition)
        batches.append(buffer.sample(batch_size, np.random.default_rng(seed)))
    return MemberBatch.stack(batches)


def make_learner(
    config: SACLagrangianConfig, seeds, obs_dim: int = 1, act_dim: int = 1
) -> SACLagrangianLearner:
    """Members ``seeds``' learner, each built from ``default_rng(seed)``."""
    learner, _ = SACLagrangianLearner.from_rngs(
        obs_dim=obs_dim,
        act_dim=act_dim,
        config=config,
        rngs=[np.random.default_rng(seed) for seed in seeds],
    )
    return learner
