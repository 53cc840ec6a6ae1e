"""SafeNav2D as a plain Gymnasium env: its spec states its horizon, and importing it is quiet."""

import subprocess
import sys

import gymnasium
import pytest

import envs  # noqa: F401  (registers the ids)


@pytest.mark.parametrize("env_id", ["SafeNav2D-v0", "SafeNav2DHard-v0"])
def test_the_spec_states_the_horizon_the_env_truncates_at(env_id):
    env = gymnasium.make(env_id)
    assert env.spec.max_episode_steps == env.unwrapped.params.max_episode_steps == 300
    env.reset(seed=0)
    steps, truncated = 0, False
    while not truncated:
        _, _, terminated, truncated, _ = env.step(env.action_space.low * 0)  # stand still
        steps += 1
        assert not terminated
    assert steps == env.spec.max_episode_steps
    # A TimeLimit asked for at make is the spec's horizon, as Gymnasium does it.
    assert gymnasium.make(env_id, max_episode_steps=50).spec.max_episode_steps == 50


def test_importing_envs_and_making_one_prints_nothing_and_loads_no_torch():
    code = (
        "import sys, envs, gymnasium; gymnasium.make('SafeNav2D-v0').reset(seed=0); "
        "print('torch' in sys.modules)"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            check=True)
    assert result.stderr == ""
    assert result.stdout.strip() == "False"
