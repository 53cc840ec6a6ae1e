"""The ``envs`` section and the baseline: env steps per second with random actions.

Every env id the suite registers (entry point in ``envs``) runs with seeded
random actions drawn before timing, ``unwrapped`` (the env's own step) and
through ``gym.make`` (its wrappers, TimeLimit where registered); the unwrapped
env is reset at the registered episode limit, so both do the same episodes.
Resets count: each repeat spans at least one whole episode and resets inside
the timed loop. Ids with a vector entry point (the NumPy ``SafeNav2DVectorEnv``)
also run as a vector env at N worlds, in world-steps per second (one call at N
worlds counts N). An id whose optional engine is not installed is skipped, with
the reason. The baseline is the unwrapped ``SafeNav2D-v0``, measured the same way.
"""

from __future__ import annotations

import importlib.util
import math
import time
from typing import Any

import gymnasium as gym

from suite.bench.core import BASELINE_ENV_ID, Budget, Row, Work, random_actions, repeated_rates
from suite.entries import load_entry_point

# An env that neither truncates itself nor registers a TimeLimit: Gymnasium's usual limit.
FALLBACK_EPISODE_STEPS = 1000


def env_step_work(env: gym.Env, episode_steps: int, action_space: gym.Space) -> Work:
    """Steps ``env`` with random actions, resetting where an episode ends: where the env
    says so, or after ``episode_steps`` (an unwrapped env whose TimeLimit is gone).

    The env is reset (seeded) before the first call only: later calls go on with
    the episode the last one left, so no untimed reset (a MuJoCo reset rebuilds its
    model) sits between repeats and every reset is a timed one.
    """
    calls = iter(range(1 << 30))
    length = 0  # steps into the current episode

    def work(steps: int) -> tuple[float, float]:
        nonlocal length
        call = next(calls)
        actions = random_actions(action_space, steps, call)
        if call == 0:
            env.reset(seed=0)
        step, reset = env.step, env.reset
        start = time.perf_counter()
        for action in actions:
            _, _, terminated, truncated, _ = step(action)
            length += 1
            if terminated or truncated or length == episode_steps:
                reset()
                length = 0
        return steps, time.perf_counter() - start

    return work


def vector_step_work(vector: Any) -> Work:
    """Steps a vector env (it resets its own worlds); units are calls, rates world-steps."""
    calls = iter(range(1 << 30))

    def work(count: int) -> tuple[float, float]:
        call = next(calls)
        actions = random_actions(vector.single_action_space, count, call, (vector.num_envs,))
        if call == 0:
            vector.reset(seed=0)
        step = vector.step
        start = time.perf_counter()
        for batch in actions:
            step(batch)
        return count * vector.num_envs, time.perf_counter() - start

    return work


def suite_env_ids() -> list[str]:
    """Every Gymnasium id whose entry point is in the suite's ``envs`` package."""
    import envs  # noqa: F401  (registers the ids)

    return [env_id for env_id, spec in gym.registry.items()
            if isinstance(spec.entry_point, str) and spec.entry_point.startswith("envs.")]


def missing_engine(env_id: str) -> str | None:
    """Why ``env_id`` cannot be built here (an optional engine not installed), or None."""
    import envs  # noqa: F401  (registers the ids)

    module = gym.spec(env_id).entry_point.partition(":")[0]
    if module == "envs.bullet_nav" and importlib.util.find_spec("pybullet") is None:
        from envs.bullet_world import INSTALL_HINT

        return f"pybullet is not installed: {INSTALL_HINT}"
    if module == "envs.safety_gym":
        from envs import safety_gym

        if not safety_gym.is_available():
            missing = ", ".join(safety_gym.missing_dependencies())
            return f"Safety-Gymnasium is not installed (missing {missing}); see " \
                   "requirements-safety-gym.txt"
    return None


def episode_length(env: gym.Env) -> int:
    """The steps of one episode: the registered TimeLimit, else the env's own limit."""
    spec_limit = env.spec.max_episode_steps if env.spec is not None else None
    own_limit = getattr(getattr(env.unwrapped, "params", None), "max_episode_steps", None)
    return int(spec_limit or own_limit or FALLBACK_EPISODE_STEPS)


def measure_single_env(env_id: str, budget: Budget) -> list[Row]:
    env = gym.make(env_id)
    try:
        steps = episode_length(env)
        units = math.ceil(budget.env_episodes * steps)
        rows = []
        for variant, target in (("unwrapped", env.unwrapped), ("gym.make", env)):
            work = env_step_work(target, steps, env.action_space)
            rates = repeated_rates(work, repeats=budget.env_repeats,
                                   min_seconds=budget.env_seconds, units=units)
            rows.append(Row("env", env_id, variant, "env_steps_per_second", "env steps/s", rates,
                            f"random actions, {steps}-step episodes"))
        return rows
    finally:
        env.close()


def measure_vector_env(env_id: str, num_worlds: int, budget: Budget) -> list[Row]:
    spec = gym.spec(env_id)
    vector = load_entry_point(spec.vector_entry_point)(num_worlds, **spec.kwargs)
    try:
        steps = int(vector.params.max_episode_steps)
        rates = repeated_rates(vector_step_work(vector), repeats=budget.env_repeats,
                               min_seconds=budget.env_seconds,
                               units=math.ceil(budget.env_episodes * steps))
    finally:
        vector.close()
    return [Row("env", env_id, f"vector N={num_worlds}", "env_steps_per_second", "env steps/s",
                rates, f"world-steps ({num_worlds} per call), autoreset")]


def measure_baseline(budget: Budget) -> tuple[float, ...]:
    """The baseline's rates: at least 3 repeats, each at least 0.05 s, whatever the budget."""
    import envs  # noqa: F401  (registers the baseline's id, whatever sections run)

    env = gym.make(BASELINE_ENV_ID).unwrapped
    try:
        steps = episode_length(env)
        work = env_step_work(env, steps, env.action_space)
        return repeated_rates(work, repeats=max(budget.env_repeats, 3),
                              min_seconds=max(budget.env_seconds, 0.05),
                              units=math.ceil(budget.env_episodes * steps))
    finally:
        env.close()
