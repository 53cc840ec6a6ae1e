"""Every registered algorithm and variant completes a short run on both SafeNav2D tasks,
resolved like a CLI job, learns at least once, and reports only finite diagnostics."""

import math

import numpy as np
import pytest
import torch

from suite.registry import ALGORITHMS
from suite.rollout import train
from suite.runner import Job, make_env, resolve

# Tiny settings so each run learns within one 300-step episode.
OFF_POLICY = (("warmup_steps", 64), ("batch_size", 32), ("actor_hidden", (16,)),
              ("critic_hidden", (16,)))
TINY = {
    "sac": OFF_POLICY,
    "ds-ahp-sac": OFF_POLICY + (("weight_interval", 5),),
    "sac-lag": OFF_POLICY,
    "sac-lag-single": OFF_POLICY,
    "cvpo": OFF_POLICY + (("action_samples", 4), ("next_action_samples", 2)),
    "ppo-lag": (("rollout_length", 128), ("batch_size", 32), ("epochs", 2),
                ("actor_hidden", (16,)), ("value_hidden", (16,))),
    "cpo": (("rollout_length", 128), ("batch_size", 32), ("actor_hidden", (16,)),
            ("value_hidden", (16,))),
}
LEARNERS = [
    (algorithm, variant)
    for algorithm in ALGORITHMS.ids()
    if algorithm in TINY
    for variant in ALGORITHMS.get(algorithm).variant_names()
]


def test_every_registered_learner_is_covered():
    untested = set(ALGORITHMS.ids()) - set(TINY) - {"random", "nan-policy"}
    assert not untested, f"add tiny settings for {sorted(untested)}"


@pytest.mark.parametrize("task", ["nav2d", "nav2d-hard"])
@pytest.mark.parametrize("algorithm, variant", LEARNERS)
def test_short_run_learns_with_finite_diagnostics(task, algorithm, variant):
    torch.set_num_threads(1)
    resolved = resolve(Job(task, algorithm, 0, variant, episodes=1, overrides=TINY[algorithm]))
    env = make_env(resolved.task)
    agent = resolved.algorithm_class(
        observation_space=env.observation_space, action_space=env.action_space,
        task=resolved.task, config=resolved.config, rng=np.random.default_rng(0),
    )
    result = train(env, agent, episodes=1, seed=0)
    (diagnostics,) = result.diagnostics
    assert diagnostics, "the algorithm never learned in a 300-step episode"
    bad = {key: value for key, value in diagnostics.items() if not math.isfinite(value)}
    assert not bad, f"non-finite diagnostics {bad}"
    assert result.episodes[0].length == 300 or result.episodes[0].success
