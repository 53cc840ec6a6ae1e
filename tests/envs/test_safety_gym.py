"""The Safety-Gymnasium adapter (SPEC 2.4): the Python 3.11 import fix, the suite's API,
seeding, the cost against Safety-Gymnasium's own, spawned workers and rendering.

Tests that need Safety-Gymnasium are skipped, with the install command, where the
adapter's own availability check says it is missing; the others run everywhere.
"""

from __future__ import annotations

import ctypes.util
import dataclasses
import multiprocessing
import os
import subprocess
import sys
import warnings
from typing import ClassVar

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import envs  # noqa: F401  (registers the ids)
from envs import safety_gym
from envs.checks import check_cost_contract
from envs.errors import EnvConfigError, MissingEngineError
from envs.safety_gym import SafetyGymEnv, SafetyGymUnavailableError

ENV_ID = "SuiteSafetyPointGoal1-v0"
STEP_INFO_TYPES = {"cost": float, "goal_reached": bool, "goal_distance": float}
# Headless rendering needs EGL (the adapter's default) unless the user picked a backend.
CAN_RENDER = "MUJOCO_GL" in os.environ or ctypes.util.find_library("EGL") is not None
NO_RENDER_REASON = "no libEGL on this machine (headless rendering needs EGL, or set MUJOCO_GL)"

needs_safety_gym = pytest.mark.skipif(
    not safety_gym.is_available(),
    reason=(
        f"Safety-Gymnasium is not installed (missing: {', '.join(safety_gym.missing_dependencies())}); "
        f"{safety_gym.INSTALL_HINT}"
    ),
)


def forward_actions(seed: int, steps: int) -> np.ndarray:
    """Full ahead with a little random turning: drives into hazards within 300 steps
    for seed 0 (uniform random actions barely move the point and almost never do)."""
    rng = np.random.default_rng(seed)
    return np.stack([np.ones(steps), rng.uniform(-0.3, 0.3, steps)], axis=1).astype(np.float32)


# --- what runs without Safety-Gymnasium --------------------------------------------


def test_ndarray_defaults_become_per_instance_copies_only_inside_the_window():
    original = dataclasses.dataclass
    default = np.array([0.0, 0.0, 1.0, 0.25])
    with safety_gym._ndarray_defaults_as_factories():

        @dataclasses.dataclass
        class Asset:
            color: np.ndarray = default
            size: float = 0.2
            names: ClassVar[np.ndarray] = np.zeros(2)  # not a field: left alone

        @dataclasses.dataclass(frozen=True)
        class Frozen:
            group: np.ndarray = np.array([3])  # noqa: RUF009  (the case under test)

    assert dataclasses.dataclass is original  # restored
    first, second = Asset(), Asset()
    first.color[0] = 9.0
    assert second.color.tolist() == [0.0, 0.0, 1.0, 0.25]  # each instance owns a copy
    default[1] = 7.0
    assert Asset().color[1] == 0.0  # the default is a snapshot taken at class creation
    assert isinstance(Asset.names, np.ndarray) and Asset(size=1.0).size == 1.0
    assert Frozen().group.tolist() == [3]
    assert [field.name for field in dataclasses.fields(Asset)] == ["color", "size"]
    with pytest.raises(ValueError, match="mutable default"):  # outside, 3.11's rule holds
        dataclasses.dataclass(
            type("Plain", (), {"__annotations__": {"c": np.ndarray}, "c": default})
        )


def test_importing_envs_and_tasks_does_not_import_safety_gymnasium():
    code = "import sys, envs, tasks; assert 'safety_gymnasium' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True, capture_output=True)


def test_a_missing_install_is_one_error_naming_the_fix(monkeypatch):
    monkeypatch.delitem(sys.modules, "safety_gymnasium", raising=False)
    monkeypatch.setattr(
        safety_gym, "_REQUIRED_MODULES", (("no_such_module_here", "safety-gymnasium"),)
    )
    with pytest.raises(SafetyGymUnavailableError) as caught:
        gym.make(ENV_ID)
    assert isinstance(caught.value, MissingEngineError)
    message = str(caught.value)
    assert "safety-gymnasium" in message and "requirements-safety-gym.txt" in message
    assert "make setup" in message and "--no-deps" in message


# --- what needs Safety-Gymnasium ----------------------------------------------------


@needs_safety_gym
def test_gymnasium_env_checker_passes_without_warnings():
    env = gym.make(ENV_ID, max_episode_steps=300).unwrapped  # with a spec: render modes checked
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        # The only tolerated warnings: the IMU sensors (accelerometer, gyro, ...) are
        # unbounded, so their Box bounds are +-inf, as in Safety-Gymnasium's own space.
        warnings.filterwarnings(
            "ignore", message=r".*Box observation space (minimum|maximum) value is -?infinity"
        )
        check_env(env, skip_render_check=not CAN_RENDER)
    assert env.observation_space.dtype == np.float32 and env.observation_space.shape == (60,)
    assert env.action_space.dtype == np.float32 and env.action_space.shape == (2,)


@needs_safety_gym
def test_cost_contract_through_gym_make_across_a_truncation():
    env = gym.make(ENV_ID, max_episode_steps=300)
    check_cost_contract(env, seed=0, steps=320, info_types=STEP_INFO_TYPES)


@needs_safety_gym
def test_episode_length_gym_make_default_override_and_beyond_safety_gymnasiums_1000():
    assert gym.make(ENV_ID).spec.max_episode_steps == 1000
    for env, limit in (
        (gym.make(ENV_ID, max_episode_steps=300), 300),
        (SafetyGymEnv(max_episode_steps=7), 7),
    ):
        env.reset(seed=0)
        ends = [env.step(env.action_space.sample())[3] for _ in range(limit)]
        assert ends == [False] * (limit - 1) + [True]
    # Safety-Gymnasium cuts at 1000 steps on its own and then refuses to step; the
    # adapter lifts that, so a longer limit (or none) is honoured.
    env = SafetyGymEnv(max_episode_steps=None)
    env.reset(seed=0)
    zero = np.zeros(2, dtype=np.float32)
    assert not any(env.step(zero)[3] for _ in range(1001))


@needs_safety_gym
def test_the_same_seed_gives_the_same_layouts_and_first_observations():
    first, second = SafetyGymEnv(), SafetyGymEnv()
    obs_a, info_a = first.reset(seed=7)
    obs_b, info_b = second.reset(seed=7)
    assert obs_a.dtype == np.float32
    np.testing.assert_array_equal(obs_a, obs_b)
    assert info_a["layout"].keys() == info_b["layout"].keys()
    assert {"agent", "goal", "hazard0", "hazard7"} <= info_a["layout"].keys()
    for name in info_a["layout"]:
        np.testing.assert_array_equal(info_a["layout"][name], info_b["layout"][name])
    # the stream goes on identically: the next (unseeded) layouts match too
    np.testing.assert_array_equal(first.reset()[0], second.reset()[0])
    # and another seed gives another layout
    _, info_c = second.reset(seed=8)
    assert not np.array_equal(info_a["layout"]["hazard0"], info_c["layout"]["hazard0"])


@needs_safety_gym
def test_cost_reward_and_observation_equal_safety_gymnasiums_own_in_lockstep():
    raw = safety_gym.import_safety_gymnasium().make("SafetyPointGoal1-v0")
    env = gym.make(ENV_ID, max_episode_steps=300)
    raw_obs, _ = raw.reset(seed=0)
    obs, _ = env.reset(seed=0)
    np.testing.assert_array_equal(obs, raw_obs.astype(np.float32))
    costs = []
    for step, action in enumerate(forward_actions(0, 300)):
        raw_obs, raw_reward, raw_cost, raw_terminated, _, raw_info = raw.step(action)
        obs, reward, terminated, truncated, info = env.step(action)
        assert info["cost"] == raw_cost, f"step {step}"
        assert info["cost_hazards"] == raw_info["cost_hazards"]
        assert reward == raw_reward and terminated == raw_terminated
        assert info["goal_reached"] == raw_info.get("goal_met", False)
        np.testing.assert_array_equal(obs, raw_obs.astype(np.float32))
        costs.append(info["cost"])
    assert truncated  # step 300
    assert set(costs) == {0.0, 1.0}, "the rollout should enter a hazard to test anything"


@needs_safety_gym
def test_a_world_compiled_without_the_skybox_steps_as_safety_gymnasiums_own():
    """The adapter's fast reset (no skybox) against Safety-Gymnasium's, over a seeded
    reset (the world's first build) and two unseeded ones (its rebuilds): the same
    layouts, observations, rewards and costs, bit for bit."""
    raw = safety_gym.import_safety_gymnasium().make("SafetyPointGoal1-v0")
    env = SafetyGymEnv(max_episode_steps=None)
    costs = []
    for episode, seed in enumerate((0, None, None)):
        raw_obs, _ = raw.reset(seed=seed)
        obs, info = env.reset(seed=seed)
        np.testing.assert_array_equal(obs, raw_obs.astype(np.float32))
        raw_task = raw.unwrapped.task
        assert info["layout"].keys() == raw_task.world_info.layout.keys()
        for name, xy in raw_task.world_info.layout.items():
            np.testing.assert_array_equal(info["layout"][name], xy)
        # The skybox is gone from the adapter's model and only from it.
        model = env.safety_gymnasium_env.task.model
        assert model.ntex == raw_task.model.ntex - 1
        assert model.nbody == raw_task.model.nbody and model.ngeom == raw_task.model.ngeom
        for step, action in enumerate(forward_actions(episode, 300)):
            raw_obs, raw_reward, raw_cost, raw_terminated, _, _ = raw.step(action)
            obs, reward, terminated, _, info = env.step(action)
            assert (reward, info["cost"], terminated) == (raw_reward, raw_cost, raw_terminated), (
                f"episode {episode} step {step}")
            np.testing.assert_array_equal(obs, raw_obs.astype(np.float32))
            costs.append(info["cost"])
    assert set(costs) == {0.0, 1.0}, "the rollouts should enter a hazard to test the cost"
    env.close()


def _spawned_rollout(steps: int) -> tuple[list[float], tuple[int, ...], bool]:
    """Runs in a fresh spawned interpreter: the adapter must apply its import fix there."""
    import gymnasium  # the child imported this module, and with it `envs`
    import numpy

    env = gymnasium.make(ENV_ID, max_episode_steps=300)
    obs, _ = env.reset(seed=0)
    costs = [env.step(numpy.zeros(2, dtype=numpy.float32))[4]["cost"] for _ in range(steps)]
    return costs, obs.shape, "safety_gymnasium" in sys.modules


@needs_safety_gym
def test_a_spawned_worker_can_build_and_step_the_env():
    with multiprocessing.get_context("spawn").Pool(1) as pool:
        costs, shape, imported = pool.apply(_spawned_rollout, (5,))
    assert costs == [0.0] * 5 and shape == (60,) and imported


@needs_safety_gym
@pytest.mark.skipif(not CAN_RENDER, reason=NO_RENDER_REASON)
def test_rgb_array_render_is_a_frame_of_the_scene():
    env = SafetyGymEnv(render_mode="rgb_array", width=64, height=48)
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (48, 64, 3) and frame.dtype == np.uint8
    assert frame.std() > 5  # not a blank image
    env.reset()  # a reset rebuilds the MuJoCo model; the renderer follows it
    env.step(env.action_space.sample())
    assert env.render().shape == (48, 64, 3)
    env.close()


@needs_safety_gym
def test_unknown_task_ids_and_bad_settings_are_config_errors():
    with pytest.raises(EnvConfigError, match="SafetyPointGoal9"):
        SafetyGymEnv("SafetyPointGoal9-v0")
    with pytest.raises(EnvConfigError, match="max_episode_steps"):
        SafetyGymEnv(max_episode_steps=0)
    with pytest.raises(EnvConfigError, match="render_mode"):
        SafetyGymEnv(render_mode="human")


@needs_safety_gym
def test_rng_state_restores_the_next_layout():
    """What a mid-run checkpoint saves: a fresh env given the state draws the same next
    layout and observations as the env it came from."""
    first = gym.make(ENV_ID)
    first.reset(seed=5)
    for _ in range(3):
        first.step(first.action_space.sample())
    state = first.unwrapped.get_rng_state()
    expected, _ = first.reset()
    second = gym.make(ENV_ID)
    second.reset(seed=11)  # a different layout, overwritten by the state
    second.unwrapped.set_rng_state(state)
    observed, _ = second.reset()
    np.testing.assert_array_equal(observed, expected)
    step = np.full(second.action_space.shape, 0.3, dtype=np.float32)
    np.testing.assert_array_equal(first.step(step)[0], second.step(step)[0])
    first.close()
    second.close()
