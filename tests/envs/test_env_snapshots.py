"""Every env id pickles mid-episode and the copy goes on exactly as the original.

The PyBullet and MuJoCo envs pickle as their episode's replay (envs.episode_replay),
SafeNav2D as itself. The test runs each env through episode ends and unseeded resets
(the generators' stream), pickles it mid-episode, then steps the original and the
copy with the same actions through more episode ends: every observation, reward,
flag and info value must be identical, bit for bit.
"""

import pickle

import gymnasium as gym
import numpy as np
import pytest

import envs  # noqa: F401  # registers the ids
from envs.episode_replay import EpisodeReplay, rebuild
from tests.engines import needs_bullet, needs_safety_gym

# (env id, short episodes through gym.make so that a few end within the test, marks)
ENV_IDS = [
    pytest.param("SafeNav2D-v0", 30, id="SafeNav2D-v0"),
    pytest.param("SafeNav2DHard-v0", 30, id="SafeNav2DHard-v0"),
    pytest.param("BulletSafeNav-v0", 30, marks=needs_bullet, id="BulletSafeNav-v0"),
    pytest.param("BulletSafeNavHard-v0", 30, marks=needs_bullet, id="BulletSafeNavHard-v0"),
    pytest.param("BulletSafeNavDynamic-v0", 30, marks=needs_bullet, id="BulletSafeNavDynamic-v0"),
    pytest.param("BulletSafeNavDynamicHard-v0", 30, marks=needs_bullet,
                 id="BulletSafeNavDynamicHard-v0"),
    pytest.param("SuiteSafetyPointGoal1-v0", 40, marks=needs_safety_gym,
                 id="SuiteSafetyPointGoal1-v0"),
]


def _step(env, action, outcomes):
    observation, reward, terminated, truncated, info = env.step(action)
    outcomes.append((observation.tobytes(), reward, terminated, truncated, sorted(info.items())))
    if terminated or truncated:
        observation, _ = env.reset()
        outcomes.append(("reset", observation.tobytes()))


@pytest.mark.parametrize(("env_id", "episode_steps"), ENV_IDS)
def test_a_pickled_env_goes_on_as_the_original_bit_for_bit(env_id, episode_steps):
    actions = np.random.default_rng(7).uniform(-1, 1, (5 * episode_steps, 2)).astype(np.float32)
    original = gym.make(env_id, max_episode_steps=episode_steps)
    original.reset(seed=11)
    before = int(2.5 * episode_steps)  # two episodes ended, mid-way through the third
    for action in actions[:before]:
        _step(original, action, [])
    copy = pickle.loads(pickle.dumps(original))
    mine, theirs = [], []
    try:
        for action in actions[before:]:
            _step(original, action, mine)
            _step(copy, action, theirs)
        assert sum(1 for outcome in mine if outcome[0] == "reset") >= 2
        assert mine == theirs
    finally:
        original.close()
        copy.close()


@needs_bullet
def test_a_replayed_env_leaves_numpys_global_generator_alone_and_an_unreset_env_pickles():
    from envs.bullet_nav import BulletSafeNavEnv

    env = BulletSafeNavEnv()
    state = np.random.get_state()[1].copy()
    copy = pickle.loads(pickle.dumps(env))  # never reset: nothing to replay
    assert np.array_equal(np.random.get_state()[1], state)
    with pytest.raises(gym.error.ResetNeeded):
        copy.step(np.zeros(2, dtype=np.float32))
    env.close()
    copy.close()


def test_rebuild_replays_a_seeded_reset_and_its_actions():
    class Recorder:
        def __init__(self, **arguments):
            self.arguments, self.calls = arguments, []

        def reset(self, seed=None, options=None):
            self.calls.append(("reset", seed, options))

        def step(self, action):
            self.calls.append(("step", action.tolist()))

    replay = EpisodeReplay()
    replay.begin(5, None, {"pose": (1.0, 2.0, 0.0)})
    replay.record([0.5, -0.5])
    env = rebuild(Recorder, {"size": 3}, replay)
    assert env.arguments == {"size": 3}
    assert env.calls == [("reset", 5, {"pose": (1.0, 2.0, 0.0)}), ("step", [0.5, -0.5])]
