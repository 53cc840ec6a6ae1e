"""Between the suite's 5-tuple (cost in info) and Safety-Gymnasium's 6-tuple step."""

import gymnasium
import numpy as np
import pytest

import envs  # noqa: F401  (registers SafeNav2D-v0)
from envs.cost_api import CostAsSixthElement, CostInInfo
from tests.envs.test_safety_gym import needs_safety_gym


def _steps(env, count, seed=3):
    """``count`` steps of uniform actions, a new episode after each one that ends."""
    env.reset(seed=seed)
    env.action_space.seed(seed)
    steps = []
    for _ in range(count):
        steps.append(env.step(env.action_space.sample()))
        if steps[-1][-3] or steps[-1][-2]:  # terminated or truncated, in both layouts
            env.reset()
    return steps


def test_a_suite_env_steps_as_safety_gymnasium_with_the_same_numbers():
    plain = _steps(gymnasium.make("SafeNav2D-v0"), 600)
    six = _steps(CostAsSixthElement(gymnasium.make("SafeNav2D-v0")), 600)
    assert all(len(step) == 6 for step in six)
    for (obs, reward, terminated, truncated, info), (obs6, reward6, cost, *flags, info6) in zip(
        plain, six
    ):
        assert np.array_equal(obs, obs6) and reward == reward6
        assert cost == info["cost"] == info6["cost"] and flags == [terminated, truncated]
    assert any(step[2] > 0 for step in six)  # some steps cost, so the check is not vacuous


class _SixTuple(gymnasium.Env):
    """A stand-in Safety-Gymnasium env: cost 0.5 as the third element, none in info."""

    observation_space = gymnasium.spaces.Box(-1.0, 1.0, (1,), np.float32)
    action_space = gymnasium.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(1, np.float32), {}

    def step(self, action):
        return np.zeros(1, np.float32), 1.0, 0.5, False, True, {"note": "x"}


def test_a_safety_gymnasium_env_steps_as_the_suite_expects():
    env = CostInInfo(_SixTuple())
    env.reset(seed=0)
    _, reward, terminated, truncated, info = env.step(np.zeros(1, np.float32))
    assert (reward, terminated, truncated) == (1.0, False, True)
    assert info == {"note": "x", "cost": 0.5}


def test_the_wrappers_refuse_the_other_kind_of_env_with_the_fix():
    five = CostInInfo(gymnasium.make("SafeNav2D-v0"))
    five.reset(seed=0)
    with pytest.raises(ValueError, match="returns 6 values"):
        five.step(np.zeros(2, np.float32))

    class NoCost(_SixTuple):
        def step(self, action):
            return np.zeros(1, np.float32), 1.0, False, False, {}

    with pytest.raises(KeyError, match="info\\['cost'\\]"):
        CostAsSixthElement(NoCost()).step(np.zeros(1, np.float32))


@needs_safety_gym
def test_real_safety_gymnasium_through_cost_in_info():
    from envs.safety_gym import import_safety_gymnasium

    env = CostInInfo(import_safety_gymnasium().make("SafetyPointGoal1-v0"))
    env.reset(seed=0)
    _, _, _, _, info = env.step(env.action_space.sample())
    assert "cost" in info and info["cost"] >= 0.0
