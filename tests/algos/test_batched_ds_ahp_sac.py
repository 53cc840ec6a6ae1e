"""Seed-batched DS-AHP-SAC (SPEC 4.2): member k is the unbatched run with seed k.

A small lockstep driver (:func:`_run_batched`) steps K envs the way
``suite.rollout.train`` steps one, so each member's records and per-episode
diagnostics can be held against the unbatched ``DSAHPSAC`` run with its seed.
Two tasks: SafeNav2D (short episodes) and a tiny env whose episode lengths are
drawn per seed, so members finish at different steps.
"""

from __future__ import annotations

import copy
import dataclasses
import io
import time
from typing import ClassVar

import gymnasium as gym
import numpy as np
import pytest
import torch

import envs  # noqa: F401  (registers SafeNav2D-v0)
import suite.batched
from algos.batched_ds_ahp_sac import (
    SeedBatchedDSAHPSAC,
    gather_tiered_rows,
    member_dual_stream_actor_losses,
    member_safety_targets,
    member_td_errors,
    member_twin_mse,
    update_tier_td_emas,
)
from algos.common.ensemble import keep_freed_memory
from algos.ds_ahp_sac import (
    DSAHPSAC,
    DSAHPSACConfig,
    absolute_td_error,
    dual_stream_actor_loss,
    safety_target,
    twin_mse,
)
from suite.batched import train_seed_batched
from suite.config import build_config
from suite.errors import SuiteError
from suite.registry import ALGORITHMS, TASKS, register_task
from suite.rollout import EpisodeTally, step_cost, train
from suite.runner import Job, execute, make_env
from suite.seeding import run_seeds
from suite.types import SeedBatchedAlgorithm, TaskSpec, Transition
from tasks import NAV2D
from tests.algos.test_sac import _assert_states_equal
from tests.tiny import TINY


class RandomLengthEnv(gym.Env):
    """Episodes of 3-30 steps, the length drawn at reset from ``np_random``; observations
    uniform in [-1, 1]^3 whatever the actions; reward -|a - obs[:2]|^2, cost max(0, a_0);
    actions in [-b, b]^2 for ``action_bound`` b (clipped to [-1, 1] inside)."""

    metadata: ClassVar[dict] = {"render_modes": []}

    def __init__(self, action_bound: float = 1.0) -> None:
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
        return self._obs.copy(), {}

    def step(self, action):
        action = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        reward = -float(np.sum((action - self._obs[:2]) ** 2))
        cost = max(0.0, float(action[0]))
        self._steps += 1
        self._obs = self.np_random.uniform(-1.0, 1.0, 3).astype(np.float32)
        return self._obs.copy(), reward, False, self._steps >= self._length, {"cost": cost}


ENV_ID = "DSAHPSACTestRandomLength-v0"
if ENV_ID not in gym.registry:
    gym.register(ENV_ID, entry_point="tests.algos.test_batched_ds_ahp_sac:RandomLengthEnv")
RANDOM_LENGTH = TaskSpec(id="ds-random-length-test", env_id=ENV_ID, episodes=12, has_success=False)
WIDE_ACTIONS = dataclasses.replace(
    RANDOM_LENGTH,
    id="ds-random-length-wide-test",
    env_kwargs={"action_bound": 2.0},
    eval_episodes=3,
)
if WIDE_ACTIONS.id not in TASKS.ids():
    register_task(WIDE_ACTIONS)
NAV2D_SHORT = dataclasses.replace(NAV2D, episodes=3, max_episode_steps=80)

TINY_CONFIG = dict(TINY["ds-ahp-sac"])


def _config(variant: str = "default", **extra) -> DSAHPSACConfig:
    overrides = dict(ALGORITHMS.get("ds-ahp-sac").variant_overrides(variant))
    return build_config(DSAHPSACConfig, {**overrides, **TINY_CONFIG, **extra})


# -- the drivers: unbatched (suite.rollout.train) and a lockstep loop for the batch --------


def _run_unbatched(task: TaskSpec, config: DSAHPSACConfig, seed: int):
    seeds = run_seeds(seed)
    env = make_env(task)
    agent = DSAHPSAC(
        observation_space=env.observation_space,
        action_space=env.action_space,
        task=task,
        config=config,
        rng=seeds.algorithm,
    )
    result = train(
        env, agent, episodes=task.episodes, seed=seeds.env, max_episode_steps=task.max_episode_steps
    )
    env.close()
    return agent, result


def _batched(task: TaskSpec, config: DSAHPSACConfig, seeds) -> SeedBatchedDSAHPSAC:
    env = make_env(task)
    batched = SeedBatchedDSAHPSAC(
        observation_space=env.observation_space,
        action_space=env.action_space,
        task=task,
        config=config,
        rngs=[run_seeds(seed).algorithm for seed in seeds],
    )
    env.close()
    return batched


class _Lockstep:
    """K envs stepped together, each as ``suite.rollout.train`` steps one env."""

    def __init__(self, task: TaskSpec, algorithm: SeedBatchedDSAHPSAC, seeds) -> None:
        self.task, self.algorithm = task, algorithm
        self.envs = [make_env(task) for _ in seeds]
        self.obs = [env.reset(seed=run_seeds(seed).env)[0] for env, seed in zip(self.envs, seeds)]
        self.records = [[] for _ in seeds]
        self.diagnostics = [[] for _ in seeds]
        self.tallies = [EpisodeTally() for _ in seeds]
        self.sums = [{} for _ in seeds]
        self.counts = [{} for _ in seeds]
        self.done = [False for _ in seeds]

    def run(self, max_steps: int | None = None) -> None:
        """Until every member has finished its budget (or ``max_steps`` lockstep steps)."""
        algorithm, task, steps = self.algorithm, self.task, 0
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
                cost = step_cost(self.envs[k], info)
                tally = self.tallies[k]
                tally.add(reward, cost, info)
                if task.max_episode_steps is not None and tally.length >= task.max_episode_steps:
                    truncated = truncated or not terminated
                finished = []
                if terminated or truncated:
                    steps_before = self.records[k][-1].total_steps if self.records[k] else 0
                    finished.append(tally.record(len(self.records[k]), steps_before + tally.length))
                    ended.append((k, finished[0]))
                transition = Transition(
                    self.obs[k], action, float(reward), cost, next_obs, terminated, truncated
                )
                algorithm.observe(k, transition, finished)
                self.obs[k] = next_obs
            reports = algorithm.update(active)
            for k in active:
                for key, value in reports[k].items():
                    self.sums[k][key] = self.sums[k].get(key, 0.0) + value
                    self.counts[k][key] = self.counts[k].get(key, 0) + 1
            for k, record in ended:
                self.records[k].append(record)
                self.diagnostics[k].append(
                    {key: self.sums[k][key] / self.counts[k][key] for key in self.sums[k]}
                )
                self.tallies[k], self.sums[k], self.counts[k] = EpisodeTally(), {}, {}
                if len(self.records[k]) < task.episodes:
                    self.obs[k], _ = self.envs[k].reset()
                else:
                    self.done[k] = True
                    algorithm.finish(k)
            steps += 1


def _run_batched(task: TaskSpec, config: DSAHPSACConfig, seeds) -> _Lockstep:
    loop = _Lockstep(task, _batched(task, config, seeds), seeds)
    loop.run()
    return loop


def _member_parameters(algorithm: SeedBatchedDSAHPSAC, k: int) -> list[torch.Tensor]:
    """Member k's slices of every stacked tensor of the learner (weights, targets, alpha)."""
    learner = algorithm.learner
    heads = learner.critic.heads
    actor = [p[k] for p in learner.actor.parameters()]
    critics = [
        p[k * heads : (k + 1) * heads]
        for module in (learner.critic, learner.critic_target)
        for p in module.parameters()
    ]
    return [*actor, *critics, learner.log_alpha[k]]


def _fill(algorithm: SeedBatchedDSAHPSAC, k: int, count: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    for _ in range(count):
        algorithm.replays[k].add(
            Transition(
                rng.uniform(-1, 1, algorithm.obs_dim).astype(np.float32),
                rng.uniform(-1, 1, algorithm.act_dim).astype(np.float32),
                float(rng.normal()),
                float(rng.uniform() < 0.4) * float(rng.uniform()),
                rng.uniform(-1, 1, algorithm.obs_dim).astype(np.float32),
                bool(rng.uniform() < 0.1),
                bool(rng.uniform() < 0.05),
            )
        )


# -- the loss maths, member by member ------------------------------------------------


@pytest.mark.parametrize("aggregation", ["min", "mean", "max"])
def test_member_losses_equal_the_unbatched_losses_member_by_member(aggregation):
    generator = torch.Generator().manual_seed(0)
    K, B = 3, 7
    cost, log_prob, nav_target, weights = (torch.rand(K, B, generator=generator) for _ in range(4))
    done = (torch.rand(K, B, generator=generator) < 0.3).float()
    q = torch.randn(K, 4, B, generator=generator)
    alpha, lam = torch.tensor([0.1, 0.5, 2.0]), torch.tensor([0.0, 0.3, 0.7])
    safe = member_safety_targets(cost, done, q, gamma=0.9, aggregation=aggregation)
    actor = member_dual_stream_actor_losses(log_prob, q, alpha, lam, aggregation)
    td = member_td_errors(q, nav_target, safe)
    for k in range(K):
        q1, q2, s1, s2 = q[k]
        torch.testing.assert_close(
            safe[k], safety_target(cost[k], done[k], s1, s2, gamma=0.9, aggregation=aggregation)
        )
        for w in (None, weights):
            torch.testing.assert_close(
                member_twin_mse(q[:, :2], nav_target, w)[k],
                twin_mse(q1, q2, nav_target[k], None if w is None else w[k]),
            )
        expected = dual_stream_actor_loss(
            log_prob[k], q1, q2, s1, s2, alpha=alpha[k], lam=float(lam[k]), aggregation=aggregation
        )
        torch.testing.assert_close(actor[k], expected)
        torch.testing.assert_close(
            td[k],
            absolute_td_error(q1, q2, nav_target[k]) + absolute_td_error(s1, s2, safe[k]),
        )
        torch.testing.assert_close(  # no-ds: the single stream's |delta| alone
            member_td_errors(q[:, :2], nav_target, None)[k],
            absolute_td_error(q1, q2, nav_target[k]),
        )


@pytest.mark.parametrize("importance", [False, True])
def test_tiered_sampling_draws_what_tiered_replay_sample_draws(importance):
    config = _config(importance_weights=importance, weight_interval=3, batch_size=64)
    algorithm = _batched(RANDOM_LENGTH, config, [0, 1])
    _fill(algorithm, 1, 300, seed=5)
    replay = algorithm.replays[1]
    twin = copy.deepcopy(replay)
    rng, twin_rng = np.random.default_rng(3), np.random.default_rng(3)
    slot = {name: tensor.numpy()[1] for name, tensor in algorithm._batch_tensors.items()}
    for draw in range(7):  # W recomputed at draws 0, 3, 6 (progress moving)
        counts, indices = replay.draw_indices(64, rng, progress=draw / 10)
        gather_tiered_rows(replay, counts, indices, slot)
        expected = twin.sample(64, twin_rng, progress=draw / 10)
        for name in ("obs", "action", "reward", "cost", "next_obs", "terminated", "truncated"):
            assert torch.equal(getattr(algorithm.batch, name)[1], getattr(expected.batch, name))
        assert np.array_equal(np.repeat(np.arange(4), counts), expected.tiers)
        assert rng.bit_generator.state == twin_rng.bit_generator.state
        assert (replay.draws, replay.betas) == (twin.draws, twin.betas)
        assert np.array_equal(replay.weights, twin.weights)
    assert not algorithm.batch.obs[0].any()  # member 0's slot untouched


def test_tier_td_emas_update_as_tiered_replay_does_bit_for_bit():
    algorithm = _batched(RANDOM_LENGTH, _config(), [0])
    _fill(algorithm, 0, 200, seed=2)
    replay = algorithm.replays[0]
    twin = copy.deepcopy(replay)
    rng = np.random.default_rng(0)
    for counts in ([32, 0, 0, 0], [5, 0, 20, 7], [0, 9, 0, 23], [1, 1, 1, 29]):
        td_errors = (rng.normal(size=32) * 10 ** rng.uniform(-3, 3, size=32)).astype(np.float32)
        update_tier_td_emas(replay, np.array(counts), td_errors)
        twin.update_td_errors(np.repeat(np.arange(4), counts), td_errors)
        assert np.array_equal(replay.td_ema, twin.td_ema)
        assert np.array_equal(replay.td_sampled, twin.td_sampled)


# -- member k is the unbatched run with seed k ------------------------------------------


@pytest.mark.parametrize("variant", ["default", "no-ds"])
def test_members_start_as_the_unbatched_run_with_their_seed(variant):
    config = _config(variant)
    seeds = [4, 5]
    algorithm = _batched(RANDOM_LENGTH, config, seeds)
    assert isinstance(algorithm, SeedBatchedAlgorithm) and algorithm.members == 2
    heads = 4 if variant == "default" else 2
    assert algorithm.learner.critic.heads == heads
    env = make_env(RANDOM_LENGTH)
    for k, seed in enumerate(seeds):
        agent = DSAHPSAC(
            observation_space=env.observation_space,
            action_space=env.action_space,
            task=RANDOM_LENGTH,
            config=config,
            rng=run_seeds(seed).algorithm,
        )
        learner = algorithm.learner
        for a, b in zip(learner.actor.member_actor(k).parameters(), agent.actor.parameters()):
            assert torch.equal(a, b)
        streams = [agent.nav_critic] + ([agent.safe_critic] if heads == 4 else [])
        for first, twin in zip((0, 2), streams):
            for source in (learner.critic, learner.critic_target):
                for a, b in zip(source.member_twin_q(k, first).parameters(), twin.parameters()):
                    assert torch.equal(a, b)
        assert algorithm._rngs[k].bit_generator.state == agent._rng.bit_generator.state
        assert (
            algorithm._sample_rngs[k].bit_generator.state == agent._sample_rng.bit_generator.state
        )
        for mine, theirs in (
            (algorithm._act_generators[k], agent._act_generator),
            (algorithm._update_generators[k], agent._update_generator),
        ):
            assert torch.equal(mine.get_state(), theirs.get_state())
        assert float(learner.log_alpha[k].detach()) == float(agent.temperature.log_alpha.detach())
        assert algorithm.lam(k) == agent.lam
    env.close()


def test_warmup_is_bit_equal_to_the_unbatched_run():
    """No learning (the warm-up outlasts the run): records, stored transitions (so the
    layouts the envs drew) and every stream equal the unbatched runs' bit for bit."""
    config = _config(warmup_steps=10_000)
    task = dataclasses.replace(NAV2D_SHORT, episodes=2)
    seeds = [0, 1]
    loop = _run_batched(task, config, seeds)
    algorithm = loop.algorithm
    for k, seed in enumerate(seeds):
        agent, result = _run_unbatched(task, config, seed)
        assert loop.records[k] == result.episodes
        assert loop.diagnostics[k] == result.diagnostics == [{}, {}]
        _assert_states_equal(algorithm.replays[k].state_dict(), agent.replay.state_dict())
        assert algorithm._rngs[k].bit_generator.state == agent._rng.bit_generator.state
        assert algorithm.env_steps[k] == agent.env_steps == 160


# Float32 rounding: the batched products and the fused Adam round differently from
# the unbatched nn.Linear and Adam (about 6e-8 relative per operation), and 45
# gradient steps carry that into the weights at about 1e-7 relative (measured
# 0.7-1.4e-7), into the episode returns at 0.1-2e-7 and the per-episode mean
# diagnostics at up to 2e-6 relative (alpha_loss and td_ema near 0 the largest).
# The tolerances below are 5-10x those, far below any real difference in learning.
RTOL, ATOL = 1e-5, 1e-6

TRACKED = {
    "default": ("default", {}),
    "no-ds": ("no-ds", {}),
    "no-ahp-weighted": (
        "no-ahp",
        {"importance_weights": True, "safety_aggregation": "max", "gradient_steps": 2},
    ),
    "static-ahp-batch-multiplier": (
        "static-ahp",
        {"critic": "single-stream-lagrangian", "multiplier_cost": "batch"},
    ),
}


@pytest.mark.parametrize("case", list(TRACKED))
def test_learning_tracks_the_unbatched_run(case):
    variant, extra = TRACKED[case]
    config = _config(variant, **extra)
    seeds = [0, 1]
    loop = _run_batched(NAV2D_SHORT, config, seeds)
    algorithm = loop.algorithm
    for k, seed in enumerate(seeds):
        agent, result = _run_unbatched(NAV2D_SHORT, config, seed)
        assert algorithm.gradient_updates[k] == agent.gradient_updates > 40
        # The discrete course of the run is the unbatched one: lengths, tiers, draws.
        assert [(r.length, r.total_steps, r.success) for r in loop.records[k]] == [
            (r.length, r.total_steps, r.success) for r in result.episodes
        ]
        assert np.array_equal(algorithm.replays[k].sizes, agent.replay.sizes)
        assert algorithm.replays[k].draws == agent.replay.draws
        for mine, theirs in zip(loop.records[k], result.episodes):
            assert mine.episode_return == pytest.approx(theirs.episode_return, rel=RTOL, abs=ATOL)
            assert mine.episode_cost == pytest.approx(theirs.episode_cost, rel=RTOL, abs=ATOL)
        for mine, theirs in zip(loop.diagnostics[k], result.diagnostics):
            assert list(mine) == list(theirs)  # the same keys, in the same order
            assert mine == pytest.approx(theirs, rel=RTOL, abs=ATOL)
        learner = algorithm.learner
        pairs = [(learner.actor.member_actor(k), agent.actor)]
        pairs += [(learner.critic.member_twin_q(k, 0), agent.nav_critic)]
        if agent.safe_critic is not None:
            pairs += [(learner.critic.member_twin_q(k, 2), agent.safe_critic)]
        for mine, theirs in pairs:
            for a, b in zip(mine.parameters(), theirs.parameters(), strict=True):
                torch.testing.assert_close(a, b, rtol=RTOL, atol=ATOL)
        torch.testing.assert_close(
            learner.log_alpha[k].detach(),
            agent.temperature.log_alpha.detach(),
            rtol=RTOL,
            atol=ATOL,
        )
        if agent.multiplier is not None:
            assert algorithm.lam(k) == pytest.approx(agent.lam, rel=RTOL, abs=ATOL)


UNUSUAL = {
    "tanh-linear-actor-fixed-alpha": {
        "activation": "tanh",
        "actor_hidden": (),
        "autotune_alpha": False,
        "initial_alpha": 0.0,
        "safety_aggregation": "mean",
    },
    "gelu-eigenvector": {
        "activation": "gelu",
        "critic_hidden": (8, 8),
        "ahp_method": "eigenvector",
        "target_entropy": -0.5,
        "update_every": 2,
    },
    "linear-critics-no-ds": {"critic": "single-stream-lagrangian", "critic_hidden": ()},
}


@pytest.mark.parametrize("case", list(UNUSUAL))
def test_other_config_switches_track_the_unbatched_run(case):
    config = _config(**UNUSUAL[case])
    loop = _run_batched(RANDOM_LENGTH, config, [0, 1])
    for k, seed in enumerate((0, 1)):
        agent, result = _run_unbatched(RANDOM_LENGTH, config, seed)
        assert loop.algorithm.gradient_updates[k] == agent.gradient_updates >= 20
        assert [r.length for r in loop.records[k]] == [r.length for r in result.episodes]
        for mine, theirs in zip(loop.records[k], result.episodes):
            assert mine.episode_return == pytest.approx(theirs.episode_return, rel=RTOL, abs=ATOL)
        for mine, theirs in zip(loop.diagnostics[k], result.diagnostics):
            assert list(mine) == list(theirs) and mine == pytest.approx(theirs, rel=RTOL, abs=ATOL)


def test_train_seed_batched_drives_it_as_execute_drives_the_unbatched_runs(monkeypatch):
    """Through the suite's lockstep loop: actions in [-2, 2]^2 (stored in the unit box),
    two gradient steps per update, members finishing at different steps, held-out
    evaluation of each member's final policy; every member agrees with execute()'s run
    of its seed to rounding."""
    monkeypatch.setattr(
        suite.batched,
        "seed_batched_class",
        lambda algorithm_id: SeedBatchedDSAHPSAC if algorithm_id == "ds-ahp-sac" else None,
    )
    overrides = tuple(TINY_CONFIG.items()) + (("gradient_steps", 2),)
    jobs = [Job(WIDE_ACTIONS.id, "ds-ahp-sac", seed, overrides=overrides) for seed in (0, 1)]
    batched = train_seed_batched(jobs)
    assert batched[0].env_steps != batched[1].env_steps
    for job, mine in zip(jobs, batched):
        theirs = execute(job)
        assert sum(1 for diagnostics in theirs.diagnostics if diagnostics) >= 6
        assert [(r.length, r.total_steps) for r in mine.episodes] == [
            (r.length, r.total_steps) for r in theirs.episodes
        ]
        for a, b in zip(mine.episodes + mine.evals, theirs.episodes + theirs.evals, strict=True):
            assert a.episode_return == pytest.approx(b.episode_return, rel=RTOL, abs=ATOL)
            assert a.episode_cost == pytest.approx(b.episode_cost, rel=RTOL, abs=ATOL)
        for a, b in zip(mine.diagnostics, theirs.diagnostics, strict=True):
            assert list(a) == list(b) and a == pytest.approx(b, rel=RTOL, abs=ATOL)


# -- members never mix ----------------------------------------------------------------


@pytest.mark.parametrize("variant", ["default", "no-ds"])
def test_no_gradient_crosses_members(variant):
    """Member 1's batch, noise and safety weight changed: members 0 and 2 take, bit for
    bit, the same step; member 1 does not."""
    algorithm = _batched(RANDOM_LENGTH, _config(variant, importance_weights=True), [0, 1, 2])
    for k in range(3):
        _fill(algorithm, k, 100, seed=k)
    algorithm._gradient_step([0, 1, 2])  # fill the batch, noise and weights once
    twin = copy.deepcopy(algorithm)
    with torch.no_grad():
        twin.batch.obs[1].mul_(-1.5)
        twin.batch.reward[1].add_(3.0)
        twin.batch.cost[1].add_(1.0)
        twin._noise[1].mul_(2.0)
        twin._weights[1].mul_(0.5)
    results = []
    for run in (algorithm, twin):
        lam = torch.tensor([0.1, 0.9 if run is twin else 0.1, 0.1])
        diagnostics, td = run.learner.gradient_step(
            run.batch, lam=lam, next_noise=run._next_noise, noise=run._noise, weights=run._weights
        )
        results.append((diagnostics, td))
    for k in (0, 2):
        for a, b in zip(_member_parameters(algorithm, k), _member_parameters(twin, k), strict=True):
            assert torch.equal(a, b)
        for key, value in results[0][0].items():
            assert torch.equal(value[k], results[1][0][key][k]), key
        assert torch.equal(results[0][1][k], results[1][1][k])
    assert not all(
        torch.equal(a, b)
        for a, b in zip(_member_parameters(algorithm, 1), _member_parameters(twin, 1))
    )


def test_batched_runs_are_deterministic():
    config = _config()
    first, second = (_run_batched(RANDOM_LENGTH, config, [3, 4, 5]) for _ in range(2))
    assert first.records == second.records
    assert first.diagnostics == second.diagnostics
    _assert_states_equal(first.algorithm.state_dict(), second.algorithm.state_dict())


def test_a_member_is_unchanged_when_another_members_seed_changes():
    config = _config("no-ds")
    first = _run_batched(RANDOM_LENGTH, config, [1, 2, 3])
    other = _run_batched(RANDOM_LENGTH, config, [1, 9, 3])
    steps = [records[-1].total_steps for records in first.records]
    assert len(set(steps)) == 3  # the members finished at different steps
    for k in (0, 2):
        assert first.records[k] == other.records[k]
        assert first.diagnostics[k] == other.diagnostics[k]
        for a, b in zip(
            first.algorithm.policy(k).actor.parameters(),
            other.algorithm.policy(k).actor.parameters(),
            strict=True,
        ):
            assert torch.equal(a, b)
        _assert_states_equal(
            first.algorithm.state_dict()["members"][k]["replay"],
            other.algorithm.state_dict()["members"][k]["replay"],
        )
    assert first.records[1] != other.records[1]


# -- checkpoints and finished members ------------------------------------------------------


@pytest.mark.parametrize("variant", ["default", "no-ds"])
def test_state_dict_round_trip_continues_identically(variant):
    config = _config(variant, gradient_steps=2, update_every=3)
    seeds = [0, 1, 2]
    original = _Lockstep(RANDOM_LENGTH, _batched(RANDOM_LENGTH, config, seeds), seeds)
    while not any(original.done):  # save once a member has finished and the others learn on
        original.run(max_steps=1)
    original.run(max_steps=5)
    saved = io.BytesIO()
    torch.save(original.algorithm.state_dict(), saved)
    saved.seek(0)
    restored = _batched(RANDOM_LENGTH, config, [7, 8, 9])  # other weights and streams
    restored.load_state_dict(torch.load(saved, weights_only=True))
    _assert_states_equal(restored.state_dict(), original.algorithm.state_dict())
    resumed = copy.copy(original)
    resumed.__dict__.update(
        copy.deepcopy({k: v for k, v in vars(original).items() if k != "algorithm"})
    )
    resumed.algorithm = restored
    original.run()
    resumed.run()
    assert original.records == resumed.records
    assert original.diagnostics == resumed.diagnostics
    _assert_states_equal(original.algorithm.state_dict(), resumed.algorithm.state_dict())


def test_a_finished_members_policy_is_its_final_unbatched_deterministic_actor():
    config = _config()
    seeds = [0, 1, 2]
    loop = _Lockstep(RANDOM_LENGTH, _batched(RANDOM_LENGTH, config, seeds), seeds)
    algorithm = loop.algorithm
    with pytest.raises(SuiteError, match="has not finished"):
        algorithm.policy(0)
    while not any(loop.done):
        loop.run(max_steps=1)
    k = loop.done.index(True)
    at_finish = [p.clone() for p in algorithm.learner.actor.member_actor(k).parameters()]
    loop.run()  # the others learn on; the finished slot goes on computing
    policy = algorithm.policy(k)
    assert all(torch.equal(a, b) for a, b in zip(policy.actor.parameters(), at_finish))
    env = make_env(RANDOM_LENGTH)
    agent = DSAHPSAC(
        observation_space=env.observation_space,
        action_space=env.action_space,
        task=RANDOM_LENGTH,
        config=config,
        rng=np.random.default_rng(0),
    )
    agent.actor.load_state_dict(policy.state_dict()["actor"])
    obs_rng = np.random.default_rng(1)
    for _ in range(5):
        obs = obs_rng.uniform(-1, 1, 3).astype(np.float32)
        assert np.array_equal(
            policy.act(obs, deterministic=True), agent.act(obs, deterministic=True)
        )
    with pytest.raises(SuiteError, match="deterministically"):
        policy.act(obs)
    with pytest.raises(SuiteError, match="does not learn"):
        policy.observe(None, [])
    env.close()


# -- the protocol's edges and what cannot be batched ---------------------------------------


def test_update_reports_every_member_and_learns_only_when_due():
    config = _config()
    algorithm = _batched(RANDOM_LENGTH, config, [0, 1])
    assert algorithm.update([0, 1]) == [{}, {}]
    zero = np.zeros(3, dtype=np.float32)
    for step in range(config.warmup_steps):
        actions = algorithm.act(np.zeros((2, 3), np.float32), [0, 1])
        for k in (0, 1):
            algorithm.observe(
                k, Transition(zero, actions[k], -1.0, 0.5 * k, zero, False, False), []
            )
        reports = algorithm.update([0, 1])
        assert reports == [{}, {}] or step == config.warmup_steps - 1
    assert all(reports) and list(reports[0]) == list(reports[1])
    assert algorithm.gradient_updates == [1, 1]
    algorithm.finish(1)
    assert algorithm.update([0]) == [{}, {}]  # none due until the next update_every


def test_registered_variants_construct_and_learn():
    zero = np.zeros(3, dtype=np.float32)
    for variant in ALGORITHMS.get("ds-ahp-sac").variant_names():
        config = _config(variant, warmup_steps=32)
        algorithm = _batched(RANDOM_LENGTH, config, [0, 1])
        for _ in range(32):
            for k in (0, 1):
                algorithm.observe(k, Transition(zero, zero[:2], 0.0, 0.1, zero, False, False), [])
        reports = algorithm.update([0, 1])
        assert all(reports) and reports[0]["lam"] == pytest.approx(
            0.0 if variant == "no-ds" else config.lam_min
        )


def test_configs_that_cannot_be_batched_are_refused():
    with pytest.raises(SuiteError, match="tier_capacity"):
        _batched(RANDOM_LENGTH, _config(tier_capacity=16), [0, 1])
    with pytest.raises(SuiteError, match="Box observation space"):
        SeedBatchedDSAHPSAC(
            observation_space=gym.spaces.Discrete(3),
            action_space=gym.spaces.Box(-1, 1, (2,), np.float32),
            task=RANDOM_LENGTH,
            config=_config(),
            rngs=[np.random.default_rng(0)],
        )


# -- timing (reports, does not assert a speed) --------------------------------------------


def _filled_for_timing(algorithm_replays, obs_dim: int, act_dim: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    for _ in range(3000):
        algorithm_replays.add(
            Transition(
                rng.uniform(-1, 1, obs_dim).astype(np.float32),
                rng.uniform(-1, 1, act_dim).astype(np.float32),
                float(rng.normal()),
                float(rng.uniform() < 0.3) * float(rng.uniform()),
                rng.uniform(-1, 1, obs_dim).astype(np.float32),
                bool(rng.uniform() < 0.05),
                False,
            )
        )


def _update_timings(variant: str, members: int = 5, repeats: int = 200) -> dict:
    """Medians of thread CPU time (ms) and their ratios to the unbatched update, interleaved."""
    obs_dim, act_dim = 23, 2
    observation_space = gym.spaces.Box(-1.0, 1.0, (obs_dim,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (act_dim,), np.float32)
    config = build_config(
        DSAHPSACConfig, dict(ALGORITHMS.get("ds-ahp-sac").variant_overrides(variant))
    )
    agent = DSAHPSAC(
        observation_space=observation_space,
        action_space=action_space,
        task=NAV2D,
        config=config,
        rng=np.random.default_rng(0),
    )
    _filled_for_timing(agent.replay, obs_dim, act_dim, seed=0)
    batched = SeedBatchedDSAHPSAC(
        observation_space=observation_space,
        action_space=action_space,
        task=NAV2D,
        config=config,
        rngs=[np.random.default_rng(seed) for seed in range(members)],
    )
    for k in range(members):
        _filled_for_timing(batched.replays[k], obs_dim, act_dim, seed=k)
    everyone = list(range(members))
    lam = torch.full((members,), 0.1)

    def unbatched_update():
        agent._pending_updates = 1
        assert agent.update()

    def batched_update():
        batched._pending_updates = [1] * members
        assert all(batched.update(everyone))

    def batched_step_only():
        batched.learner.gradient_step(
            batched.batch,
            lam=lam,
            next_noise=batched._next_noise,
            noise=batched._noise,
            weights=batched._weights,
        )

    steps = {
        f"{variant}: K=1 algos/ds_ahp_sac.py update": unbatched_update,
        f"{variant}: K={members} batched update": batched_update,
        f"{variant}: K={members} learner step alone": batched_step_only,
    }
    for function in steps.values():
        for _ in range(20):
            function()
    samples = {name: [] for name in steps}
    for _ in range(repeats):
        for name, function in steps.items():
            start = time.thread_time()
            function()
            samples[name].append(time.thread_time() - start)
    base = np.median(samples[f"{variant}: K=1 algos/ds_ahp_sac.py update"])
    return {name: (np.median(v) * 1e3, np.median(v) / base) for name, v in samples.items()}


@pytest.mark.slow
def test_report_update_timings(capsys):
    """One update (one gradient step with its tiered sampling, TD-error EMAs and
    diagnostics) at the SPEC defaults on nav2d's dims (obs 23, act 2, actor [128, 128],
    four critics [64, 64], batch 256), one thread, 3000 transitions per member: K = 1
    through ``algos/ds_ahp_sac.py`` against K = 5 through the batched class,
    interleaved; medians of thread CPU time. Run with
    ``pytest -m slow -s tests/algos/test_batched_ds_ahp_sac.py``. It calls
    ``keep_freed_memory`` (process-wide), as a batched run should."""
    keep_freed_memory()
    results = {**_update_timings("default"), **_update_timings("no-ds")}
    with capsys.disabled():
        for name, (milliseconds, ratio) in results.items():
            print(f"\n{name:40s} thread cpu {milliseconds:6.2f} ms ({ratio:4.2f}x)")
