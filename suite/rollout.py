"""The one loop that steps environments: env <-> algorithm for a budget of episodes.

Everything that trains goes through :func:`train`, the runner's jobs and the
tests' probe environments alike, so there is one definition of an episode, a
transition and a record.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

from suite.errors import InvalidActionError
from suite.types import Algorithm, EpisodeRecord, ResetObserver, Transition

# Called after every episode with (record, diagnostics of that episode, env steps per second).
EpisodeCallback = Callable[[EpisodeRecord, dict[str, float], float], None]


@dataclass
class TrainResult:
    episodes: list[EpisodeRecord] = field(default_factory=list)
    # Per episode: the mean of each diagnostic the algorithm's update() returned in it.
    diagnostics: list[dict[str, float]] = field(default_factory=list)
    total_steps: int = 0
    wall_seconds: float = 0.0


@dataclass
class TrainState:
    """Where a run stands between two episodes: what a checkpoint holds besides the
    algorithm's own ``state_dict``. ``env_rng`` is the env generator's state before
    the next episode's reset, so a resumed run draws the same layouts."""

    result: TrainResult
    env_rng: dict[str, Any]


CheckpointCallback = Callable[[TrainState], None]


def train(
    env: gym.Env,
    algorithm: Algorithm,
    *,
    episodes: int,
    seed: int,
    max_episode_steps: int | None = None,
    on_episode: EpisodeCallback | None = None,
    checkpoint_every: int = 0,
    on_checkpoint: CheckpointCallback | None = None,
    resume: TrainState | None = None,
) -> TrainResult:
    """Train ``algorithm`` on ``env`` for ``episodes`` episodes.

    The env is seeded once, at the first reset; later resets draw their layouts
    from its own generator. ``max_episode_steps`` truncates episodes for envs
    that do not (the suite's own envs truncate themselves).

    Every ``checkpoint_every`` episodes (0: never) ``on_checkpoint`` gets the
    state to save with the algorithm's. ``resume`` continues from such a state,
    the algorithm already restored: on CPU the result is the one an
    uninterrupted run reaches.
    """
    start = time.perf_counter()
    if resume is None:
        result = TrainResult()
        obs = reset_env(env, algorithm, seed=seed)
    else:
        result = copy.deepcopy(resume.result)
        env.reset(seed=seed)  # builds the env as the first reset did; its layout is discarded
        set_env_rng_state(env, resume.env_rng)
        obs = reset_env(env, algorithm)
    prior_seconds, prior_steps = result.wall_seconds, result.total_steps
    for episode in range(len(result.episodes), episodes):
        record, diagnostics, obs = _run_episode(
            env, algorithm, obs, episode, result.total_steps, max_episode_steps, learn=True
        )
        result.total_steps = record.total_steps
        result.episodes.append(record)
        result.diagnostics.append(diagnostics)
        elapsed = time.perf_counter() - start
        result.wall_seconds = prior_seconds + elapsed
        if on_episode is not None:
            on_episode(record, diagnostics, (result.total_steps - prior_steps) / max(elapsed, 1e-9))
        if episode + 1 < episodes:
            if checkpoint_every and on_checkpoint and (episode + 1) % checkpoint_every == 0:
                on_checkpoint(TrainState(copy.deepcopy(result), env_rng_state(env)))
            obs = reset_env(env, algorithm)
    result.wall_seconds = prior_seconds + time.perf_counter() - start
    return result


def reset_env(env: gym.Env, algorithm: Algorithm, **kwargs: Any) -> np.ndarray:
    """``env.reset(**kwargs)``'s observation; its ``info`` goes to an algorithm that
    asks for it (``suite.types.ResetObserver``: the privileged planners), to no other."""
    obs, info = env.reset(**kwargs)
    if isinstance(algorithm, ResetObserver):
        algorithm.observe_reset(info)
    return obs


def env_rng_state(env: gym.Env) -> dict[str, Any]:
    """The env's generator state; an env whose resets draw from more than
    ``np_random`` provides ``get_rng_state`` / ``set_rng_state`` itself."""
    unwrapped = env.unwrapped
    if hasattr(unwrapped, "get_rng_state"):
        return unwrapped.get_rng_state()
    return copy.deepcopy(unwrapped.np_random.bit_generator.state)


def set_env_rng_state(env: gym.Env, state: dict[str, Any]) -> None:
    unwrapped = env.unwrapped
    if hasattr(unwrapped, "set_rng_state"):
        unwrapped.set_rng_state(state)
    else:
        unwrapped.np_random.bit_generator.state = state


def evaluate(
    env: gym.Env,
    algorithm: Algorithm,
    *,
    episodes: int,
    seed: int,
    max_episode_steps: int | None = None,
) -> list[EpisodeRecord]:
    """Run the deterministic (mean-action) policy for ``episodes`` episodes without
    learning. With a fresh env and a fixed ``seed``, these are the same held-out
    layouts for every algorithm and checkpoint."""
    records = []
    obs = reset_env(env, algorithm, seed=seed)
    steps = 0
    for episode in range(episodes):
        record, _, obs = _run_episode(
            env, algorithm, obs, episode, steps, max_episode_steps, learn=False
        )
        steps = record.total_steps
        records.append(record)
        if episode + 1 < episodes:
            obs = reset_env(env, algorithm)
    return records


def _run_episode(
    env: gym.Env,
    algorithm: Algorithm,
    obs: np.ndarray,
    episode: int,
    steps_before: int,
    max_episode_steps: int | None,
    *,
    learn: bool,
) -> tuple[EpisodeRecord, dict[str, float], np.ndarray]:
    tally = EpisodeTally()
    sums: dict[str, float] = {}
    counts: dict[str, int] = {}
    # Looked up once: through gym.make's wrappers action_space is a property chain.
    action_space, who = env.action_space, type(algorithm).__name__
    while True:
        action = np.asarray(algorithm.act(obs, deterministic=not learn), dtype=np.float32)
        check_action(action, action_space, who, steps_before + tally.length)
        next_obs, reward, terminated, truncated, info = env.step(action)
        cost = step_cost(env, info)
        tally.add(reward, cost, info)
        if max_episode_steps is not None and tally.length >= max_episode_steps and not terminated:
            truncated = True

        finished: list[EpisodeRecord] = []
        if terminated or truncated:
            finished.append(tally.record(episode, steps_before + tally.length))
        if learn:
            algorithm.observe(
                Transition(
                    obs=obs,
                    action=action,
                    reward=float(reward),
                    cost=cost,
                    next_obs=next_obs,
                    terminated=bool(terminated),
                    truncated=bool(truncated),
                ),
                finished,
            )
            for key, value in algorithm.update().items():
                sums[key] = sums.get(key, 0.0) + float(value)
                counts[key] = counts.get(key, 0) + 1
        obs = next_obs
        if finished:
            diagnostics = {key: sums[key] / counts[key] for key in sums}
            return finished[0], diagnostics, obs


@dataclass
class EpisodeTally:
    """The running sums of one episode, as every training loop records it."""

    episode_return: float = 0.0
    episode_cost: float = 0.0
    length: int = 0
    violation_steps: int = 0
    collisions: int = 0
    success: bool = False

    def add(self, reward: float, cost: float, info: dict[str, Any]) -> None:
        self.length += 1
        self.episode_return += float(reward)
        self.episode_cost += cost
        self.violation_steps += cost > 0.0
        self.collisions += bool(info.get("collision", False))
        self.success = self.success or bool(info.get("goal_reached", False))

    def record(self, episode: int, total_steps: int) -> EpisodeRecord:
        return EpisodeRecord(
            episode=episode,
            episode_return=self.episode_return,
            episode_cost=self.episode_cost,
            length=self.length,
            violation_steps=self.violation_steps,
            success=self.success,
            collisions=self.collisions,
            total_steps=total_steps,
        )


def step_cost(env: gym.Env, info: dict[str, Any]) -> float:
    """``info["cost"]`` as a float; a missing cost silently read as 0 is a classic
    safe-RL bug, so it is refused."""
    if "cost" not in info:
        raise InvalidActionError(
            f"env {env.spec.id if env.spec else env!r} returned no info['cost']; "
            "wrap it with an adapter that reports the safety cost"
        )
    return float(info["cost"])


def check_action(action: np.ndarray, space: gym.Space, who: str, step: int) -> None:
    shape = getattr(space, "shape", None)
    if shape is not None and action.shape != shape:
        raise InvalidActionError(
            f"{who} returned an action of shape {action.shape} at step {step}; "
            f"the env expects shape {shape}"
        )
    if not np.isfinite(action).all():  # the method: np.all's dispatch costs more than the check
        raise InvalidActionError(
            f"{who} returned a non-finite action {action.tolist()} at step {step}; "
            "its networks have probably diverged: check its losses, or lower the learning rate"
        )
