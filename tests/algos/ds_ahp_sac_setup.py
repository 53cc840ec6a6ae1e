"""Settings and builders shared by the DS-AHP-SAC test modules (tests/algos/test_ds_ahp_sac*.py)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch

from algos.common.sac_family import MemberBatch
from algos.ds_ahp_sac import DSAHPSAC, DSAHPSACConfig
from suite.batched import train_lockstep
from suite.config import build_config
from suite.registry import ALGORITHMS
from suite.rollout import TrainResult
from suite.types import TaskSpec, Transition
from tests.tiny import FAST_SAC, TINY

TASK = TaskSpec(id="probe", env_id="probe", episodes=100)
EPS = float(np.finfo(np.float32).eps)
FAST = {**FAST_SAC, "tier_capacity": 5000}
SMALL = dict(TINY["ds-ahp-sac"])  # the suite's tiny DS-AHP-SAC settings


def variant_overrides(variant: str) -> dict:
    return dict(ALGORITHMS.get("ds-ahp-sac").variant_overrides(variant))


def small_config(variant: str = "default", **extra) -> DSAHPSACConfig:
    """The registered ``variant`` at the suite's tiny settings, plus ``extra``."""
    return build_config(DSAHPSACConfig, {**variant_overrides(variant), **SMALL, **extra})


def make_algorithm(
    env: gym.Env, seeds=(0,), task: TaskSpec = TASK, config: DSAHPSACConfig | None = None,
    **overrides,
) -> DSAHPSAC:
    """Members ``seeds`` on ``env``'s spaces: ``config``, or FAST with ``overrides``."""
    return DSAHPSAC(
        observation_space=env.observation_space,
        action_space=env.action_space,
        task=task,
        config=config if config is not None else DSAHPSACConfig(**{**FAST, **overrides}),
        rngs=[np.random.default_rng(seed) for seed in seeds],
    )


def train(env: gym.Env, algorithm: DSAHPSAC, episodes: int, seed: int = 0, **kwargs) -> TrainResult:
    """One member on one env (K = 1), through the suite's lockstep loop."""
    return train_lockstep([env], algorithm, episodes=episodes, seeds=[seed], **kwargs)[0]


def fill(algorithm: DSAHPSAC, count: int, seed: int = 0, member: int = 0) -> None:
    """Store ``count`` random transitions in a member's replay (no updates taken)."""
    rng = np.random.default_rng(seed)
    for _ in range(count):
        algorithm.member_states[member].replay.add(
            Transition(
                rng.uniform(-1, 1, algorithm.obs_dim).astype(np.float32),
                rng.uniform(-1, 1, algorithm.act_dim).astype(np.float32),
                float(rng.normal()),
                float(rng.uniform() < 0.4) * float(rng.uniform()),
                rng.uniform(-1, 1, algorithm.obs_dim).astype(np.float32),
                bool(rng.uniform() < 0.1),
                bool(rng.uniform() < 0.05),
            )
        )


def stacked_draw(algorithm: DSAHPSAC) -> tuple[MemberBatch, torch.Tensor]:
    """A K = 1 tiered mini-batch from member 0's replay, and noise for its samples."""
    drawn = algorithm.member_states[0].replay.sample(
        algorithm.config.batch_size, np.random.default_rng(0), progress=0.0
    )
    noise = torch.randn(
        (1, algorithm.config.batch_size, algorithm.act_dim),
        generator=torch.Generator().manual_seed(1),
    )
    return MemberBatch.stack([drawn.batch]), noise
