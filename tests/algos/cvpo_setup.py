"""Settings and builders shared by the CVPO test modules (tests/algos/test_cvpo*.py)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from suite.types import TaskSpec

TASK = TaskSpec(id="probe", env_id="probe", episodes=100)
OBS_DIM, ACT_DIM = 5, 2
# Small networks and few samples, for the tests that update on random data.
SMALL = {
    "actor_hidden": (16, 16),
    "critic_hidden": (16, 16),
    "batch_size": 32,
    "action_samples": 8,
    "next_action_samples": 3,
    "actor_lr": 3e-3,
    "critic_lr": 3e-3,
    "cost_critic_lr": 1e-3,
    "tau": 0.05,
    "m_step_iterations": 3,
}


def unit_spaces() -> dict[str, gym.spaces.Box]:
    """The unit-box observation (OBS_DIM) and action (ACT_DIM) spaces, as CVPO's keywords."""
    return {
        "observation_space": gym.spaces.Box(-1.0, 1.0, (OBS_DIM,), np.float32),
        "action_space": gym.spaces.Box(-1.0, 1.0, (ACT_DIM,), np.float32),
    }
