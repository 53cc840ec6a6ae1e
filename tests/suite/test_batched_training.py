"""Seed-batched SAC training (suite.batched): member k is the unbatched run with its seed.

Two tasks: test copies of nav2d (2 held-out episodes instead of 20, to stay
fast) and a tiny env whose episode lengths are drawn per seed, so members
finish their budgets at different steps and the finished-member path runs.
"""

from __future__ import annotations

import dataclasses
import math
from typing import ClassVar

import gymnasium as gym
import numpy as np
import pytest
import torch

import suite.batched
import suite.runner
from algos.batched_sac import SeedBatchedSAC
from suite.batched import check_seed_batch, train_seed_batched
from suite.errors import InvalidActionError, SuiteError
from suite.registry import TASKS, register_task
from suite.runner import Job, execute
from suite.seeding import run_seeds
from suite.types import TaskSpec
from tasks import NAV2D
from tests.tiny import TINY


class RandomLengthEnv(gym.Env):
    """Episodes of 3-30 steps, the length drawn at reset from ``np_random``.

    Observations are uniform in [-1, 1]^3, drawn every step independently of
    the actions, so two runs with one seed see the same lengths and states
    whatever their policies do. Reward -|a - obs[:2]|^2 and cost max(0, a_0)
    are smooth in the action (a rounding-level change of a policy changes
    them at rounding level only). ``report_cost=False`` leaves info['cost'] out;
    ``action_bound`` b gives the action box [-b, b]^2 (clipped to [-1, 1] inside).
    """

    metadata: ClassVar[dict] = {"render_modes": []}

    def __init__(self, report_cost: bool = True, action_bound: float = 1.0) -> None:
        self.report_cost = bool(report_cost)
        self.observation_space = gym.spaces.Box(-1.0, 1.0, shape=(3,), dtype=np.float32)
        self.action_space = gym.spaces.Box(
            -action_bound, action_bound, shape=(2,), dtype=np.float32
        )
        self._obs = np.zeros(3, dtype=np.float32)
        self._length = self._steps = 0

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._length = int(self.np_random.integers(3, 31))
        self._steps = 0
        self._obs = self.np_random.uniform(-1.0, 1.0, 3).astype(np.float32)
        return self._obs.copy(), {"length": self._length}

    def step(self, action):
        action = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        reward = -float(np.sum((action - self._obs[:2]) ** 2))
        cost = max(0.0, float(action[0]))
        self._steps += 1
        self._obs = self.np_random.uniform(-1.0, 1.0, 3).astype(np.float32)
        info = {"cost": cost} if self.report_cost else {}
        return self._obs.copy(), reward, False, self._steps >= self._length, info


ENV_ID = "SuiteTestRandomLength-v0"
if ENV_ID not in gym.registry:
    gym.register(ENV_ID, entry_point="tests.suite.test_batched_training:RandomLengthEnv")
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


# Diagnostics compared more loosely, and why: CVPO's E-step dual is solved by SLSQP,
# whose stopping point moves with rounding-level changes of its inputs (an unbatched
# run with its critics scaled by 1 + 1e-7 moves as much; tests/algos/test_batched_cvpo.py):
# (rel, abs) per key.
LOOSE_DIAGNOSTICS = {
    "cvpo": {
        "dual_iterations": (0.0, 1.0),
        "alpha_sigma": (1e-3, 1e-2),
        **{key: (1e-2, 1e-3)
           for key in ("eta", "lam", "e_step_kl", "weights_entropy", "weighted_q_cost")},
    },
}


def _assert_results_close(batched, unbatched, rtol=1e-4, atol=1e-5, loose=None):
    """Equal lengths and flags; returns, costs and diagnostics to float32 rounding
    (the keys of ``loose`` within their own (rel, abs))."""
    loose = loose or {}
    assert len(batched.episodes) == len(unbatched.episodes)
    for mine, theirs in zip(batched.episodes, unbatched.episodes):
        assert (mine.episode, mine.length, mine.total_steps, mine.success) == (
            theirs.episode,
            theirs.length,
            theirs.total_steps,
            theirs.success,
        )
        assert math.isclose(mine.episode_return, theirs.episode_return, rel_tol=rtol, abs_tol=atol)
        assert math.isclose(mine.episode_cost, theirs.episode_cost, rel_tol=rtol, abs_tol=atol)
    assert len(batched.diagnostics) == len(unbatched.diagnostics)
    for mine, theirs in zip(batched.diagnostics, unbatched.diagnostics):
        assert mine.keys() == theirs.keys()
        for key in mine:
            rel, tolerance = loose.get(key, (rtol, atol))
            assert math.isclose(mine[key], theirs[key], rel_tol=rel, abs_tol=tolerance), key
    assert batched.env_steps == unbatched.env_steps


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


# -- member k is the unbatched run with seed k ---------------------------------------


def test_warmup_episodes_and_layouts_equal_the_unbatched_runs(monkeypatch):
    """Warm-up longer than the budget (2 nav2d episodes <= 600 steps < 1000): no member
    learns, so member k's records, held-out evaluation (its initial network) and every
    layout it meets equal execute()'s for seed k bit for bit."""
    make_env = suite.runner.make_env
    monkeypatch.setattr(_RecordingEnv, "made", [])

    def recording(task):
        return _RecordingEnv(make_env(task))

    monkeypatch.setattr(suite.runner, "make_env", recording)
    monkeypatch.setattr(suite.batched, "make_env", recording)
    seeds = (0, 1, 2)
    jobs = _jobs("nav2d-batched-test", seeds, TINY_SAC + (("warmup_steps", 1000),), episodes=2)
    batched = train_seed_batched(jobs)
    batched_envs = list(_RecordingEnv.made)
    _RecordingEnv.made.clear()
    unbatched = [execute(job) for job in jobs]
    unbatched_envs = list(_RecordingEnv.made)

    for job, mine, theirs in zip(jobs, batched, unbatched):
        assert mine.job == job
        assert mine.episodes == theirs.episodes and len(mine.episodes) == 2
        assert mine.diagnostics == theirs.diagnostics == [{}, {}]
        assert mine.evals == theirs.evals and len(mine.evals) == 2
        assert mine.env_steps == theirs.env_steps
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


def test_batched_learning_agrees_with_unbatched_runs_on_nav2d():
    """The learning test (nav2d, tiny config, 2 seeds x 2 episodes of 300 steps, learning
    from step 64: about 134 gradient steps per member): per member, every episode's
    length and flags are equal and its return, cost and mean losses, alpha, entropy and
    Q agree with execute()'s for that seed to rtol 1e-4. The batched products round
    differently from the unbatched ones (about 1e-7 relative, see algos.common.ensemble),
    so this is agreement to rounding, a stronger claim than statistical
    indistinguishability; it cannot pass vacuously (diagnostics present in every
    episode, members differ)."""
    jobs = _jobs("nav2d-batched-test", (0, 1), episodes=2)
    batched = train_seed_batched(jobs)
    for job, mine in zip(jobs, batched):
        theirs = execute(job)
        assert all(diagnostics for diagnostics in theirs.diagnostics)
        _assert_results_close(mine, theirs)
        assert len(mine.evals) == len(theirs.evals) == 2
        for a, b in zip(mine.evals, theirs.evals):
            assert math.isclose(a.episode_return, b.episode_return, rel_tol=1e-4, abs_tol=1e-5)
    assert batched[0].episodes[1].episode_return != batched[1].episodes[1].episode_return


def test_members_finishing_at_different_steps_agree_with_unbatched_runs():
    """Episode lengths drawn per seed: members finish their 20 episodes at different
    steps, and the rest keep learning; each member still agrees with its unbatched run
    to rounding, over every episode, and stops at its own step count."""
    jobs = _jobs("random-length-test", (0, 1, 2))
    batched = train_seed_batched(jobs)
    steps = [result.env_steps for result in batched]
    assert len(set(steps)) == 3, "the test needs members that finish at different steps"
    for job, mine in zip(jobs, batched):
        theirs = execute(job)
        assert sum(1 for diagnostics in theirs.diagnostics if diagnostics) >= 10
        _assert_results_close(mine, theirs)
        for a, b in zip(mine.evals, theirs.evals):
            assert math.isclose(a.episode_return, b.episode_return, rel_tol=1e-4, abs_tol=1e-5)


def test_one_member_several_gradient_steps_and_a_wider_action_box_agree():
    """K = 1, two gradient steps per update (diagnostics averaged over them, as SAC's
    update() does) and actions in [-2, 2]^2 (stored in the unit box): still the
    unbatched run to rounding."""
    overrides = TINY_SAC + (("gradient_steps", 2),)
    (job,) = jobs = _jobs("random-length-wide-actions-test", (5,), overrides)
    (mine,) = train_seed_batched(jobs)
    theirs = execute(job)
    assert sum(1 for diagnostics in theirs.diagnostics if diagnostics) >= 10
    _assert_results_close(mine, theirs)


# -- determinism and independence ------------------------------------------------------


def _as_tuple(result):
    return result.episodes, result.diagnostics, result.evals, result.env_steps


def test_a_batched_run_is_deterministic():
    jobs = _jobs("random-length-test", (3, 4))
    first, second = train_seed_batched(jobs), train_seed_batched(jobs)
    assert [_as_tuple(result) for result in first] == [_as_tuple(result) for result in second]
    assert all(any(result.diagnostics) for result in first)


def test_a_member_is_unchanged_bit_for_bit_by_the_other_members_data():
    """Replacing member 1's seed (its layouts, warm-up actions, replay data, network and
    episode lengths) leaves member 0's whole run bit-equal: no gradient, data or state
    crosses members, also after one of them has finished its budget."""
    with_one = train_seed_batched(_jobs("random-length-test", (0, 1)))
    with_two = train_seed_batched(_jobs("random-length-test", (0, 2)))
    assert with_one[1].episodes != with_two[1].episodes
    assert with_one[1].env_steps != with_two[1].env_steps  # a finish at another step
    assert _as_tuple(with_one[0]) == _as_tuple(with_two[0])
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
    ],
)
def test_jobs_that_differ_in_more_than_the_seed_are_refused(other, message):
    first = Job("random-length-test", "sac", 0, overrides=TINY_SAC)
    with pytest.raises(SuiteError, match=message):
        check_seed_batch([first, other])


def test_other_algorithms_and_empty_batches_are_refused():
    with pytest.raises(SuiteError, match="cannot be seed-batched"):
        check_seed_batch([Job("random-length-test", "ppo-lag", 0)])
    with pytest.raises(SuiteError, match="at least one job"):
        check_seed_batch([])


def test_a_non_finite_action_is_refused(monkeypatch):
    act = SeedBatchedSAC.act

    def diverged(self, obs, active):
        actions = act(self, obs, active)
        actions[active[-1]] = np.nan
        return actions

    monkeypatch.setattr(SeedBatchedSAC, "act", diverged)
    with pytest.raises(InvalidActionError, match="non-finite action"):
        train_seed_batched(_jobs("random-length-test", (0, 1)))


def test_a_missing_cost_is_refused():
    with pytest.raises(InvalidActionError, match="info\\['cost'\\]"):
        train_seed_batched(_jobs("random-length-no-cost-test", (0, 1)))


# -- every seed-batchable algorithm, through the trainer ---------------------------------


@pytest.mark.parametrize("algorithm", suite.batched.seed_batched_algorithms())
def test_every_batched_algorithm_agrees_with_its_unbatched_runs(algorithm):
    """Through train_seed_batched (the registry's seed-batched class): three members
    finishing at different steps, each agreeing with execute() for its seed to rounding
    over all 20 episodes, learning in most of them."""
    jobs = [Job("random-length-test", algorithm, seed, overrides=TINY[algorithm])
            for seed in (0, 1, 2)]
    batched = train_seed_batched(jobs)
    assert len({result.env_steps for result in batched}) == 3
    for job, mine in zip(jobs, batched):
        theirs = execute(job)
        assert sum(1 for diagnostics in theirs.diagnostics if diagnostics) >= 10
        _assert_results_close(mine, theirs, loose=LOOSE_DIAGNOSTICS.get(algorithm))
        assert mine.execution == "seed-batch of 3"


@pytest.mark.parametrize("algorithm", suite.batched.seed_batched_algorithms())
def test_a_members_run_does_not_depend_on_how_many_share_its_batch(algorithm):
    """Seeds 0 and 1 in a batch of 2 and in a batch of 4: bit-equal runs, so a grid's
    results do not depend on how the planner cut its batches (K >= 2; a single seed
    runs unbatched, through suite.runner.execute)."""
    def batch(seeds):
        jobs = [Job("random-length-test", algorithm, seed, overrides=TINY[algorithm])
                for seed in seeds]
        return train_seed_batched(jobs)

    pair, four = batch((0, 1)), batch((0, 1, 2, 3))
    assert [_as_tuple(result) for result in pair] == [_as_tuple(result) for result in four[:2]]
    assert any(pair[0].diagnostics)
