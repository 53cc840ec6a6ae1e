"""Uniform random policy: the floor every learner on the leaderboard must clear.

It learns nothing; it is also the fastest way to exercise the runner and the
store end to end.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from suite.errors import SuiteError
from suite.types import EpisodeRecord, TaskSpec, Transition


@dataclass(frozen=True)
class RandomPolicyConfig:
    """No settings: actions are uniform over the action box."""


class RandomPolicy:
    Config = RandomPolicyConfig

    def __init__(
        self,
        *,
        observation_space: gym.Space,
        action_space: gym.spaces.Box,
        task: TaskSpec,
        config: RandomPolicyConfig,
        rng: np.random.Generator,
    ) -> None:
        self._low = action_space.low.astype(np.float64)
        self._high = action_space.high.astype(np.float64)
        self._rng = rng

    def act(self, obs: np.ndarray, *, deterministic: bool = False) -> np.ndarray:
        if deterministic:
            return ((self._low + self._high) / 2).astype(np.float32)
        return self._rng.uniform(self._low, self._high).astype(np.float32)

    def observe(self, transition: Transition, finished_episodes: list[EpisodeRecord]) -> None:
        pass

    def update(self) -> dict[str, float]:
        return {}

    def state_dict(self) -> dict[str, Any]:
        return {"rng": self._rng.bit_generator.state}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self._rng.bit_generator.state = state["rng"]

    # suite.types.PolicyState: the deterministic action is the box's centre, which the
    # action space gives; there is nothing to keep.
    def policy_state(self) -> dict[str, Any]:
        return {}

    def load_policy_state(self, state: dict[str, Any]) -> None:
        if state:
            raise SuiteError(f"the random policy keeps no policy state, got keys {sorted(state)}")
