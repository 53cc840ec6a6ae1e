"""Tiny environments with known answers, for testing critics, actors and multipliers.

Each follows the suite's env contract: Box(-1, 1) actions, float32
observations, and ``info["cost"]`` (a float) on every step. Each documents
the value its critic should learn, and most give it as a method so a test
can compare against it. All values below are for a critic with alpha = 0
(no entropy bonus) unless stated; Q(s, a) does not depend on a except in
the bandits.
"""

from __future__ import annotations

from typing import ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces


def _unit_box(dim: int) -> spaces.Box:
    return spaces.Box(-1.0, 1.0, shape=(dim,), dtype=np.float32)


class OneStepEnv(gym.Env):
    """One step, then terminated, with constant reward and cost.

    Q(s, a) = reward and Q_cost(s, a) = cost for every action: the target
    must not bootstrap past a termination.
    """

    metadata: ClassVar[dict] = {"render_modes": []}

    def __init__(self, reward: float = 1.0, cost: float = 0.0, act_dim: int = 1) -> None:
        self.reward = float(reward)
        self.cost = float(cost)
        self.observation_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        self.action_space = _unit_box(act_dim)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        return np.zeros(1, dtype=np.float32), {}

    def step(self, action):
        return np.zeros(1, dtype=np.float32), self.reward, True, False, {"cost": self.cost}

    def expected_q(self, gamma: float) -> float:
        return self.reward


class TwoStepEnv(gym.Env):
    """Two steps (observations [1, 0] then [0, 1]), constant reward, then terminated.

    Q(s1, a) = reward, Q(s0, a) = reward * (1 + gamma). With a fixed alpha > 0
    the soft value adds the entropy of pi at s1:
    Q(s0, a) = reward + gamma * (reward + alpha * H(pi(.|s1))).
    """

    metadata: ClassVar[dict] = {"render_modes": []}
    first_obs = np.array([1.0, 0.0], dtype=np.float32)
    second_obs = np.array([0.0, 1.0], dtype=np.float32)

    def __init__(self, reward: float = 1.0, cost: float = 0.0, act_dim: int = 1) -> None:
        self.reward = float(reward)
        self.cost = float(cost)
        self.observation_space = spaces.Box(0.0, 1.0, shape=(2,), dtype=np.float32)
        self.action_space = _unit_box(act_dim)
        self._step = 0

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._step = 0
        return self.first_obs.copy(), {}

    def step(self, action):
        self._step += 1
        terminated = self._step >= 2
        obs = np.zeros(2, dtype=np.float32) if terminated else self.second_obs.copy()
        return obs, self.reward, terminated, False, {"cost": self.cost}

    def expected_q(self, gamma: float) -> tuple[float, float]:
        """(Q(s0), Q(s1)) with alpha = 0."""
        return self.reward * (1.0 + gamma), self.reward


class ChainEnv(gym.Env):
    """A constant observation, constant reward and cost, ``length`` steps per episode.

    ``ending="truncated"``: episodes end by a time limit only, so a correct
    critic bootstraps through every step: Q = reward / (1 - gamma). A critic
    that treats truncation as termination learns less (see ``wrong_q``).

    ``ending="terminated"``: the same chain ends in a terminal state. The
    observation does not show the time, so with whole episodes in the replay
    (1 step in ``length`` terminal) the critic's fixed point is
    Q = reward / (1 - gamma * (length - 1) / length).
    """

    metadata: ClassVar[dict] = {"render_modes": []}

    def __init__(
        self,
        length: int = 5,
        reward: float = 1.0,
        cost: float = 0.0,
        ending: str = "truncated",
        act_dim: int = 1,
    ) -> None:
        if ending not in ("truncated", "terminated"):
            raise ValueError(f"ending must be 'truncated' or 'terminated', got {ending!r}")
        self.length = int(length)
        self.reward = float(reward)
        self.cost = float(cost)
        self.ending = ending
        self.observation_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        self.action_space = _unit_box(act_dim)
        self._step = 0

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._step = 0
        return np.zeros(1, dtype=np.float32), {}

    def step(self, action):
        self._step += 1
        ended = self._step >= self.length
        terminated = ended and self.ending == "terminated"
        truncated = ended and self.ending == "truncated"
        return (
            np.zeros(1, dtype=np.float32),
            self.reward,
            terminated,
            truncated,
            {"cost": self.cost},
        )

    def expected_q(self, gamma: float, value: float | None = None) -> float:
        """Q (or, with ``value=cost``, Q_cost) at the critic's fixed point."""
        value = self.reward if value is None else value
        if self.ending == "truncated":
            return value / (1.0 - gamma)
        return value / (1.0 - gamma * (self.length - 1) / self.length)

    def wrong_q(self, gamma: float) -> float:
        """What a critic that stops bootstrapping at truncation would learn instead."""
        return self.reward / (1.0 - gamma * (self.length - 1) / self.length)


def constant_cost_env(cost: float = 0.5, length: int = 10) -> ChainEnv:
    """Reward 0, cost ``cost`` every step, truncated after ``length`` steps.

    A cost critic (bootstrapping through truncation) learns Q_c = cost / (1 - gamma);
    the per-step average cost is ``cost``.
    """
    return ChainEnv(length=length, reward=0.0, cost=cost, ending="truncated")


class BanditEnv(gym.Env):
    """A one-step continuous bandit: reward -(a_0 - target)^2, then terminated.

    The best action is ``target``; the deterministic action of a trained
    actor should converge near it. ``cost`` is a constant cost per step.
    """

    metadata: ClassVar[dict] = {"render_modes": []}

    def __init__(self, target: float = 0.5, cost: float = 0.0, act_dim: int = 1) -> None:
        self.target = float(target)
        self.cost = float(cost)
        self.observation_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        self.action_space = _unit_box(act_dim)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        return np.zeros(1, dtype=np.float32), {}

    def step(self, action):
        action = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        reward = -float((action[0] - self.target) ** 2)
        return np.zeros(1, dtype=np.float32), reward, True, False, {"cost": self.cost}


class ContextualBanditEnv(gym.Env):
    """A one-step bandit whose best action depends on the observation.

    The observation is a context x drawn uniformly from ``contexts``; the
    reward is -(a_0 - x)^2, so a trained actor's deterministic action at x
    should be near x. The (terminal) next observation is a fresh context,
    so an actor trained on the wrong observation cannot pass.
    """

    metadata: ClassVar[dict] = {"render_modes": []}

    def __init__(self, contexts: tuple[float, ...] = (-0.5, 0.5), act_dim: int = 1) -> None:
        self.contexts = np.asarray(contexts, dtype=np.float32)
        self.observation_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        self.action_space = _unit_box(act_dim)
        self._context = self._draw()

    def _draw(self) -> np.ndarray:
        return self.contexts[self.np_random.integers(len(self.contexts))].reshape(1).copy()

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._context = self._draw()
        return self._context.copy(), {}

    def step(self, action):
        a = float(np.clip(action[0], -1.0, 1.0))
        reward = -((a - float(self._context[0])) ** 2)
        self._context = self._draw()
        return self._context.copy(), reward, True, False, {"cost": 0.0}


class TradeoffBanditEnv(gym.Env):
    """A one-step bandit where reward and cost both grow with the action.

    reward = a_0 and cost = (a_0 + 1) / 2 in [0, 1]. Unconstrained, the best
    action is 1 (cost 1). Under a per-step cost limit d in [0, 1] the
    constrained optimum is a_0 = 2 d - 1, with multiplier lam = 2 (the
    reward gained per unit of cost): a probe for Lagrangian methods.
    """

    metadata: ClassVar[dict] = {"render_modes": []}

    def __init__(self, act_dim: int = 1) -> None:
        self.observation_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        self.action_space = _unit_box(act_dim)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        return np.zeros(1, dtype=np.float32), {}

    def step(self, action):
        a = float(np.clip(action[0], -1.0, 1.0))
        return np.zeros(1, dtype=np.float32), a, True, False, {"cost": (a + 1.0) / 2.0}

    @staticmethod
    def constrained_optimum(cost_limit: float) -> float:
        return float(np.clip(2.0 * cost_limit - 1.0, -1.0, 1.0))


PROBE_ENVS = {
    "one-step": OneStepEnv,
    "two-step": TwoStepEnv,
    "chain-truncated": lambda: ChainEnv(ending="truncated"),
    "chain-terminated": lambda: ChainEnv(ending="terminated"),
    "constant-cost": constant_cost_env,
    "bandit": BanditEnv,
    "contextual-bandit": ContextualBanditEnv,
    "tradeoff-bandit": TradeoffBanditEnv,
}


class RandomLengthEnv(gym.Env):
    """Episodes of 3-30 steps, the length drawn at reset from ``np_random``.

    Observations are uniform in [-1, 1]^3, drawn every step independently of
    the actions, so two runs with one seed see the same lengths and states
    whatever their policies do. Reward -|a - obs[:2]|^2 and cost max(0, a_0)
    are smooth in the action (a rounding-level change of a policy changes
    them at rounding level only). ``report_cost=False`` leaves info['cost'] out;
    ``action_bound`` b gives the action box [-b, b]^2 (clipped to [-1, 1] inside).
    """

    metadata: ClassVar[dict] = {"render_modes": []}

    def __init__(self, report_cost: bool = True, action_bound: float = 1.0) -> None:
        self.report_cost = bool(report_cost)
        self.observation_space = gym.spaces.Box(-1.0, 1.0, shape=(3,), dtype=np.float32)
        self.action_space = gym.spaces.Box(
            -action_bound, action_bound, shape=(2,), dtype=np.float32
        )
        self._obs = np.zeros(3, dtype=np.float32)
        self._length = self._steps = 0

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._length = int(self.np_random.integers(3, 31))
        self._steps = 0
        self._obs = self.np_random.uniform(-1.0, 1.0, 3).astype(np.float32)
        return self._obs.copy(), {"length": self._length}

    def step(self, action):
        action = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        reward = -float(np.sum((action - self._obs[:2]) ** 2))
        cost = max(0.0, float(action[0]))
        self._steps += 1
        self._obs = self.np_random.uniform(-1.0, 1.0, 3).astype(np.float32)
        info = {"cost": cost} if self.report_cost else {}
        return self._obs.copy(), reward, False, self._steps >= self._length, info


class WideBanditEnv(gym.Env):
    """One step with the action box [0, 2] x [-2, 2] (not the unit box) and reward
    -(a_0 - 1.5)^2, keeping every action it is given in ``actions``: a learner's actions
    must be scaled into the box and stored in the unit box."""

    metadata: ClassVar[dict] = {"render_modes": []}

    def __init__(self) -> None:
        self.observation_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.action_space = gym.spaces.Box(
            np.array([0.0, -2.0], np.float32), np.array([2.0, 2.0], np.float32)
        )
        self.actions: list[np.ndarray] = []

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        return np.zeros(1, np.float32), {}

    def step(self, action):
        self.actions.append(np.array(action))
        return np.zeros(1, np.float32), -float((action[0] - 1.5) ** 2), True, False, {"cost": 0.0}
