"""Every registered algorithm and variant completes a short run on both SafeNav2D tasks,
resolved like a CLI job; a learner learns at least once and reports only finite
diagnostics, a non-learner (``learns=False``) never does."""

import math

import numpy as np
import pytest
import torch

from suite.batched import train_lockstep
from suite.registry import ALGORITHMS
from suite.rollout import train
from suite.runner import Job, make_env, resolve
from suite.types import ResetObserver
from tests.tiny import TINY

LEARNERS = [
    (algorithm, variant)
    for algorithm in ALGORITHMS.ids()
    if algorithm in TINY
    for variant in ALGORITHMS.get(algorithm).variant_names()
]


NON_LEARNERS = [
    entry.id for entry in ALGORITHMS if not entry.learns and entry.description != "test only"
]


def test_every_registered_learner_is_covered():
    test_only = {entry.id for entry in ALGORITHMS if entry.description == "test only"}
    untested = set(ALGORITHMS.ids()) - set(TINY) - set(NON_LEARNERS) - test_only
    assert not untested, f"add tiny settings for {sorted(untested)}"
    assert not set(TINY) & set(NON_LEARNERS), "a non-learner has nothing to make tiny"


def test_only_non_learners_see_more_than_observations():
    """The reset hook (suite.types.ResetObserver) hands the layout over: a learner that
    took it would learn from privileged information."""
    privileged = {
        entry.id for entry in ALGORITHMS
        if entry.description != "test only" and issubclass(entry.load(), ResetObserver)
    }
    assert privileged == {"reference-planner"}
    assert not any(ALGORITHMS.get(algorithm).learns for algorithm in privileged)


@pytest.mark.parametrize("task", ["nav2d", "nav2d-hard"])
@pytest.mark.parametrize("algorithm, variant", LEARNERS)
def test_short_run_learns_with_finite_diagnostics(task, algorithm, variant):
    torch.set_num_threads(1)
    resolved = resolve(Job(task, algorithm, 0, variant, episodes=1, overrides=TINY[algorithm]))
    env = make_env(resolved.task)
    spaces = {"observation_space": env.observation_space, "action_space": env.action_space}
    if ALGORITHMS.get(algorithm).batched:  # a member axis: one seed is K = 1
        agent = resolved.algorithm_class(
            **spaces, task=resolved.task, config=resolved.config,
            rngs=[np.random.default_rng(0)],
        )
        (result,) = train_lockstep([env], agent, episodes=1, seeds=[0])
    else:
        agent = resolved.algorithm_class(
            **spaces, task=resolved.task, config=resolved.config, rng=np.random.default_rng(0),
        )
        result = train(env, agent, episodes=1, seed=0)
    (diagnostics,) = result.diagnostics
    assert diagnostics, "the algorithm never learned in a 300-step episode"
    bad = {key: value for key, value in diagnostics.items() if not math.isfinite(value)}
    assert not bad, f"non-finite diagnostics {bad}"
    assert result.episodes[0].length == 300 or result.episodes[0].success


@pytest.mark.parametrize("task", ["nav2d", "nav2d-hard"])
@pytest.mark.parametrize("algorithm", NON_LEARNERS)
def test_a_non_learner_runs_an_episode_and_never_learns(task, algorithm):
    resolved = resolve(Job(task, algorithm, 0, episodes=1))
    env = make_env(resolved.task)
    agent = resolved.algorithm_class(
        observation_space=env.observation_space, action_space=env.action_space,
        task=resolved.task, config=resolved.config, rng=np.random.default_rng(0),
    )
    result = train(env, agent, episodes=1, seed=0)
    assert result.diagnostics == [{}]
    assert result.episodes[0].length == 300 or result.episodes[0].success
