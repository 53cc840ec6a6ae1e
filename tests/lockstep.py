"""The suite's lockstep loop for the tests, and what the tests compare of a finished run.

:func:`suite.batched.train_lockstep` runs a seed batch to the end of its budget;
:class:`Lockstep` steps one the same way but can stop between two lockstep steps
(to save a checkpoint, finish a member by hand or look inside) and go on.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np

from suite.rollout import EpisodeTally
from suite.types import EpisodeRecord, SeedBatchedAlgorithm, Transition


def outcome(result: Any) -> tuple:
    """What a run's numbers are, for exact comparison: a job result's records, diagnostics,
    held-out episodes and env steps."""
    return result.episodes, result.diagnostics, result.evals, result.env_steps


class Lockstep:
    """Member k of ``algorithm`` on ``envs[k]`` (reset with ``seeds[k]``) for ``episodes``
    episodes each, stepped as the suite's lockstep loop steps them: every active member
    acts, steps and observes, then all update together, then ended episodes are recorded
    and reset (or the member is finished at the end of its budget)."""

    def __init__(
        self,
        algorithm: SeedBatchedAlgorithm,
        envs: Sequence[gym.Env],
        seeds: Sequence[int],
        episodes: int,
    ) -> None:
        self.algorithm = algorithm
        self.envs = list(envs)
        self.episodes = int(episodes)
        self.obs = [env.reset(seed=seed)[0] for env, seed in zip(self.envs, seeds, strict=True)]
        self.records: list[list[EpisodeRecord]] = [[] for _ in self.envs]
        self.diagnostics: list[list[dict[str, float]]] = [[] for _ in self.envs]
        self.tallies = [EpisodeTally() for _ in self.envs]
        self.sums: list[dict[str, float]] = [{} for _ in self.envs]
        self.counts: list[dict[str, int]] = [{} for _ in self.envs]
        self.done = [False for _ in self.envs]
        self.env_steps = [0 for _ in self.envs]

    @classmethod
    def of(
        cls,
        algorithm: SeedBatchedAlgorithm,
        make_env: Callable[[], gym.Env],
        seeds: Sequence[int],
        episodes: int,
    ) -> Lockstep:
        """One fresh env from ``make_env`` per member."""
        return cls(algorithm, [make_env() for _ in seeds], seeds, episodes)

    def run(self, max_steps: int | None = None) -> None:
        """Until every member has finished its budget (or ``max_steps`` lockstep steps)."""
        algorithm, steps = self.algorithm, 0
        while not all(self.done) and (max_steps is None or steps < max_steps):
            active = [k for k, done in enumerate(self.done) if not done]
            obs = np.zeros((algorithm.members, algorithm.obs_dim), dtype=np.float32)
            for k in active:
                obs[k] = self.obs[k]
            actions = algorithm.act(obs, active)
            ended = []
            for k in active:
                action = np.asarray(actions[k], dtype=np.float32)
                next_obs, reward, terminated, truncated, info = self.envs[k].step(action)
                self.tallies[k].add(reward, info["cost"], info)
                self.env_steps[k] += 1
                finished = []
                if terminated or truncated:
                    record = self.tallies[k].record(len(self.records[k]), self.env_steps[k])
                    finished.append(record)
                    ended.append((k, record))
                transition = Transition(
                    self.obs[k], action, float(reward), info["cost"], next_obs, terminated,
                    truncated,
                )
                algorithm.observe(k, transition, finished)
                self.obs[k] = next_obs
            for k, report in enumerate(algorithm.update(active)):
                for key, value in report.items():
                    self.sums[k][key] = self.sums[k].get(key, 0.0) + value
                    self.counts[k][key] = self.counts[k].get(key, 0) + 1
            for k, record in ended:
                self.records[k].append(record)
                self.diagnostics[k].append(
                    {key: self.sums[k][key] / self.counts[k][key] for key in self.sums[k]}
                )
                self.tallies[k], self.sums[k], self.counts[k] = EpisodeTally(), {}, {}
                if len(self.records[k]) < self.episodes:
                    self.obs[k], _ = self.envs[k].reset()
                else:
                    self.finish(k)
            steps += 1

    def run_until_a_member_finishes(self) -> int:
        """Step by step until some member has finished its budget; that member."""
        while not any(self.done):
            self.run(max_steps=1)
        return self.done.index(True)

    def finish(self, member: int) -> None:
        """``member`` stops here, as at the end of its budget: it acts and learns no more."""
        self.done[member] = True
        self.algorithm.finish(member)

    def resumed_with(self, algorithm: SeedBatchedAlgorithm) -> Lockstep:
        """A copy of this loop (envs, observations, records, the episodes in progress)
        that goes on with ``algorithm``, e.g. one restored from a checkpoint of ours."""
        resumed = copy.copy(self)
        resumed.__dict__.update(
            copy.deepcopy({key: value for key, value in vars(self).items() if key != "algorithm"})
        )
        resumed.algorithm = algorithm
        return resumed
