"""The lockstep trainer (suite.batched): member k of a seed batch is the run with seed k,
bit for bit, whatever shares its batch; one seed alone is a batch of one.

Two tasks: test copies of nav2d (2 held-out episodes instead of 20, to stay
fast) and a tiny env whose episode lengths are drawn per seed, so members
finish their budgets at different steps and the finished-member path runs.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import gymnasium as gym
import numpy as np
import pytest
import torch

import suite.batched
import suite.runner
from algos.sac import SAC
from suite.batched import check_seed_batch, train_seed_batched
from suite.errors import InvalidActionError, SuiteError
from suite.registry import TASKS, register_task
from suite.runner import Job, execute
from suite.seeding import run_seeds
from suite.types import TaskSpec
from tasks import NAV2D
from tests.lockstep import outcome
from tests.tiny import TINY

ENV_ID = "SuiteTestRandomLength-v0"
if ENV_ID not in gym.registry:
    gym.register(ENV_ID, entry_point="tests.probe_envs:RandomLengthEnv")
NAV2D_TEST = dataclasses.replace(
    NAV2D, id="nav2d-batched-test", eval_episodes=2, description="test only"
)
RANDOM_LENGTH = TaskSpec(
    id="random-length-test",
    env_id=ENV_ID,
    episodes=20,
    eval_episodes=2,
    has_success=False,
    description="test only",
)
NO_COST = dataclasses.replace(
    RANDOM_LENGTH, id="random-length-no-cost-test", env_kwargs={"report_cost": False}
)
WIDE_ACTIONS = dataclasses.replace(
    RANDOM_LENGTH, id="random-length-wide-actions-test", env_kwargs={"action_bound": 2.0}
)
for _task in (NAV2D_TEST, RANDOM_LENGTH, NO_COST, WIDE_ACTIONS):
    if _task.id not in TASKS.ids():
        register_task(_task)

TINY_SAC = TINY["sac"]


@pytest.fixture(autouse=True)
def _one_thread():
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


def _jobs(task: str, seeds, overrides=TINY_SAC, episodes=None) -> list[Job]:
    return [Job(task, "sac", seed, episodes=episodes, overrides=overrides) for seed in seeds]


class _RecordingEnv(gym.Wrapper):
    """Keeps the seed of every reset and the layout it returned."""

    made: ClassVar[list[_RecordingEnv]] = []

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.resets: list[tuple[int | None, object]] = []
        _RecordingEnv.made.append(self)

    def reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        self.resets.append((seed, info.get("layout")))
        return obs, info


def _layouts_by_first_seed(envs: list[_RecordingEnv]) -> dict[int, list]:
    return {env.resets[0][0]: [layout for _, layout in env.resets] for env in envs}


def _same_layout(a, b) -> bool:
    return (
        np.array_equal(a.obstacle_centers, b.obstacle_centers)
        and np.array_equal(a.obstacle_radii, b.obstacle_radii)
        and np.array_equal(a.start, b.start)
        and a.start_heading == b.start_heading
        and np.array_equal(a.goal, b.goal)
    )


# -- member k is the run with seed k, bit for bit ---------------------------------------


def test_members_meet_the_layouts_and_records_of_their_seeds_run(monkeypatch):
    """Member k's records, held-out evaluation and every layout it meets equal
    execute()'s for seed k (a batch of one) bit for bit; envs are seeded at their first
    reset only, the training env with seeds.env, the evaluation env with seeds.evaluation."""
    make_env = suite.runner.make_env
    monkeypatch.setattr(_RecordingEnv, "made", [])

    def recording(task):
        return _RecordingEnv(make_env(task))

    monkeypatch.setattr(suite.runner, "make_env", recording)
    monkeypatch.setattr(suite.batched, "make_env", recording)
    seeds = (0, 1, 2)
    jobs = _jobs("nav2d-batched-test", seeds, episodes=2)
    batched = train_seed_batched(jobs)
    batched_envs = list(_RecordingEnv.made)
    _RecordingEnv.made.clear()
    unbatched = [execute(job) for job in jobs]
    unbatched_envs = list(_RecordingEnv.made)

    for job, mine, theirs in zip(jobs, batched, unbatched):
        assert mine.job == job
        assert outcome(mine) == outcome(theirs) and len(mine.episodes) == 2
        assert all(mine.diagnostics) and len(mine.evals) == 2  # learning in both episodes
        assert (mine.execution, theirs.execution) == ("seed-batch of 3", "single")
    # Members differ from each other (the comparison is not between copies).
    assert batched[0].episodes != batched[1].episodes

    # Training envs (first reset with seeds.env) and eval envs (seeds.evaluation):
    # the same layouts, episode by episode, as the unbatched runs'.
    mine, theirs = _layouts_by_first_seed(batched_envs), _layouts_by_first_seed(unbatched_envs)
    expected = {run_seeds(s).env for s in seeds} | {run_seeds(s).evaluation for s in seeds}
    assert set(mine) == set(theirs) == expected
    for first_seed, layouts in theirs.items():
        assert len(mine[first_seed]) == len(layouts) == 2
        assert all(_same_layout(a, b) for a, b in zip(mine[first_seed], layouts))
    for env in (*batched_envs, *unbatched_envs):  # seeded at the first reset only
        assert [seed for seed, _ in env.resets[1:]] == [None] * (len(env.resets) - 1)


def test_members_finishing_at_different_steps_equal_their_seeds_runs():
    """Episode lengths drawn per seed: members finish their 20 episodes at different
    steps, and the rest keep learning; each member still equals its seed's run alone,
    over every episode, and stops at its own step count."""
    jobs = _jobs("random-length-test", (0, 1, 2))
    batched = train_seed_batched(jobs)
    steps = [result.env_steps for result in batched]
    assert len(set(steps)) == 3, "the test needs members that finish at different steps"
    for job, mine in zip(jobs, batched):
        theirs = execute(job)
        assert sum(1 for diagnostics in theirs.diagnostics if diagnostics) >= 10
        assert outcome(mine) == outcome(theirs)


def test_several_gradient_steps_and_a_wider_action_box():
    """Two gradient steps per update (diagnostics averaged over them) and actions in
    [-2, 2]^2 (stored in the unit box): a member of two equals its seed's run alone."""
    overrides = TINY_SAC + (("gradient_steps", 2),)
    jobs = _jobs("random-length-wide-actions-test", (5, 6), overrides)
    pair = train_seed_batched(jobs)
    alone = execute(jobs[0])
    assert sum(1 for diagnostics in alone.diagnostics if diagnostics) >= 10
    assert outcome(pair[0]) == outcome(alone)


# -- determinism and independence ------------------------------------------------------


def test_a_batched_run_is_deterministic():
    jobs = _jobs("random-length-test", (3, 4))
    first, second = train_seed_batched(jobs), train_seed_batched(jobs)
    assert [outcome(result) for result in first] == [outcome(result) for result in second]
    assert all(any(result.diagnostics) for result in first)


def test_a_member_is_unchanged_bit_for_bit_by_the_other_members_data():
    """Replacing member 1's seed (its layouts, warm-up actions, replay data, network and
    episode lengths) leaves member 0's whole run bit-equal: no gradient, data or state
    crosses members, also after one of them has finished its budget."""
    with_one = train_seed_batched(_jobs("random-length-test", (0, 1)))
    with_two = train_seed_batched(_jobs("random-length-test", (0, 2)))
    assert with_one[1].episodes != with_two[1].episodes
    assert with_one[1].env_steps != with_two[1].env_steps  # a finish at another step
    assert outcome(with_one[0]) == outcome(with_two[0])
    assert any(with_one[0].diagnostics)


def test_on_episode_reports_every_members_episodes_in_order():
    seen = []
    jobs = _jobs("random-length-test", (0, 1), episodes=3)
    results = train_seed_batched(
        jobs, lambda job, record, diagnostics, rate: seen.append((job.seed, record, rate))
    )
    for job, result in zip(jobs, results):
        assert [record for seed, record, _ in seen if seed == job.seed] == result.episodes
    assert all(rate > 0 for _, _, rate in seen)


# -- refusals ----------------------------------------------------------------------------


@pytest.mark.parametrize(
    "other, message",
    [
        (Job("random-length-test", "sac", 1, episodes=5, overrides=TINY_SAC), "episodes"),
        (Job("nav2d-batched-test", "sac", 1, overrides=TINY_SAC), "task"),
        (Job("random-length-test", "sac", 1), "overrides"),
        (Job("random-length-test", "sac", 0, overrides=TINY_SAC), "distinct seeds"),
        (Job("random-length-test", "sac", 1, overrides=TINY_SAC, cost_limit=8.0), "cost_limit"),
    ],
)
def test_jobs_that_differ_in_more_than_the_seed_are_refused(other, message):
    first = Job("random-length-test", "sac", 0, overrides=TINY_SAC)
    with pytest.raises(SuiteError, match=message):
        check_seed_batch([first, other])


def test_unbatched_algorithms_and_empty_batches_are_refused():
    with pytest.raises(SuiteError, match="cannot be seed-batched"):
        check_seed_batch([Job("random-length-test", "ppo-lag", 0)])
    with pytest.raises(SuiteError, match="at least one job"):
        check_seed_batch([])


def test_a_non_finite_action_is_refused(monkeypatch):
    act = SAC.act

    def diverged(self, obs, active):
        actions = act(self, obs, active)
        actions[active[-1]] = np.nan
        return actions

    monkeypatch.setattr(SAC, "act", diverged)
    with pytest.raises(InvalidActionError, match="non-finite action"):
        train_seed_batched(_jobs("random-length-test", (0, 1)))


def test_a_missing_cost_is_refused():
    with pytest.raises(InvalidActionError, match="info\\['cost'\\]"):
        train_seed_batched(_jobs("random-length-no-cost-test", (0, 1)))


# -- every batched algorithm, through the trainer -----------------------------------------


@pytest.mark.parametrize("algorithm", suite.batched.seed_batched_algorithms())
def test_every_batched_algorithm_gives_a_seed_the_same_run_in_any_batch(algorithm):
    """Through the registry: seed 1 alone (execute: a batch of one), in a batch of two and
    in a batch of four whose members finish at different steps: bit-equal records,
    diagnostics and evaluations, so a run's numbers depend on its run key alone, not on
    --seed-batch, --workers or how the planner cut the grid."""
    def batch(seeds):
        jobs = [Job("random-length-test", algorithm, seed, overrides=TINY[algorithm])
                for seed in seeds]
        return train_seed_batched(jobs)

    alone = execute(Job("random-length-test", algorithm, 1, overrides=TINY[algorithm]))
    pair, four = batch((1, 0)), batch((2, 3, 0, 1))
    assert len({result.env_steps for result in four}) > 1
    assert outcome(alone) == outcome(pair[0]) == outcome(four[3])
    assert outcome(pair[1]) == outcome(four[2])
    assert sum(1 for diagnostics in alone.diagnostics if diagnostics) >= 10
