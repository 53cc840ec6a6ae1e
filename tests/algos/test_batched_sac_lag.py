"""Seed-batched SAC-Lagrangian (algos.batched_sac_lag), both forms: member k is the unbatched
``SACLagrangian`` with its seed (warm-up bit for bit, learning to float32 rounding), members
never mix, runs are deterministic and resume from a checkpoint exactly, finished members
keep their final policy; the loss maths by member; and (slow) the step's timing.

The batched class is driven here by a small lockstep loop (:class:`_Lockstep`), the loop of
``suite.batched.train_seed_batched`` reduced to what the tests need, on SafeNav2D (300-step
episodes, layouts in ``info["layout"]``) with tiny networks.
"""

from __future__ import annotations

import copy
import io
import math
import time

import gymnasium as gym
import numpy as np
import pytest
import torch

import envs  # noqa: F401  (registers SafeNav2D-v0)
from algos.batched_sac import MemberBatch, sac_member_streams
from algos.batched_sac_lag import (
    BatchedSACLagrangianLearner,
    SeedBatchedSACLagrangian,
    member_lagrangian_actor_losses,
)
from algos.common.buffers import ReplayBuffer
from algos.common.ensemble import keep_freed_memory
from algos.sac_lag import (
    SACLagrangian,
    SACLagrangianConfig,
    SACLagrangianSingleConfig,
    lagrangian_actor_loss,
)
from suite.errors import SuiteError
from suite.rollout import EpisodeTally, train
from suite.runner import make_env
from suite.seeding import run_seeds
from suite.types import EpisodeRecord, Transition
from tasks import NAV2D

SEPARATE, SINGLE = "separate-cost-critic", "penalised-reward"
FORMS = [SEPARATE, SINGLE]
# Tiny networks, learning from step 64. The multiplier starts at 0.5 and moves fast, so
# lam_k matters from the first gradient step and differs between members.
TINY = {
    "warmup_steps": 64,
    "batch_size": 32,
    "actor_hidden": (16,),
    "critic_hidden": (16,),
    "buffer_capacity": 2000,
    "multiplier_init": 0.5,
    "multiplier_lr": 0.2,
}
# Rounding agreement of learning (see test_learning_tracks_the_unbatched_runs).
RTOL, ATOL = 1e-5, 1e-6


@pytest.fixture(autouse=True)
def _one_thread():
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


def _config(critic: str, **overrides) -> SACLagrangianConfig:
    config_class = SACLagrangianConfig if critic == SEPARATE else SACLagrangianSingleConfig
    return config_class(**{**TINY, **overrides})


def _env(action_bound: float = 1.0) -> gym.Env:
    env = make_env(NAV2D)
    if action_bound != 1.0:  # a non-unit action box: actions are stored in the unit box
        env = gym.wrappers.RescaleAction(env, -action_bound, action_bound)
    return env


def _batched(config, seeds, action_bound=1.0) -> SeedBatchedSACLagrangian:
    env = _env(action_bound)
    return SeedBatchedSACLagrangian(
        observation_space=env.observation_space,
        action_space=env.action_space,
        task=NAV2D,
        config=config,
        rngs=[run_seeds(seed).algorithm for seed in seeds],
    )


def _unbatched(config, seed, action_bound=1.0) -> SACLagrangian:
    env = _env(action_bound)
    return SACLagrangian(
        observation_space=env.observation_space,
        action_space=env.action_space,
        task=NAV2D,
        config=config,
        rng=run_seeds(seed).algorithm,
    )


class _Lockstep:
    """``train_seed_batched``'s loop, reduced: member k runs ``budgets[k]`` episodes on its own
    env, seeded once with ``run_seeds(seeds[k]).env``; records, diagnostics (per episode, the
    mean of its updates' reports, as ``suite.rollout.train``) and reset layouts per member."""

    def __init__(self, algorithm, seeds, budgets, action_bound=1.0) -> None:
        self.algorithm = algorithm
        self.budgets = list(budgets)
        self.envs = [_env(action_bound) for _ in seeds]
        self.obs, self.layouts = [], [[] for _ in seeds]
        for k, (env, seed) in enumerate(zip(self.envs, seeds)):
            obs, info = env.reset(seed=run_seeds(seed).env)
            self.obs.append(obs)
            self.layouts[k].append(info["layout"])
        self.tallies = [EpisodeTally() for _ in seeds]
        self.sums = [{} for _ in seeds]
        self.counts = [{} for _ in seeds]
        self.records: list[list[EpisodeRecord]] = [[] for _ in seeds]
        self.diagnostics: list[list[dict]] = [[] for _ in seeds]
        self.env_steps = [0 for _ in seeds]
        self.finished = [False for _ in seeds]

    def step(self) -> bool:
        """One lockstep iteration; False once every member has finished."""
        active = [k for k, done in enumerate(self.finished) if not done]
        if not active:
            return False
        obs = np.zeros((len(self.envs), self.envs[0].observation_space.shape[0]), np.float32)
        for k in active:
            obs[k] = self.obs[k]
        actions = self.algorithm.act(obs, active)
        ended = []
        for k in active:
            action = np.asarray(actions[k], dtype=np.float32)
            next_obs, reward, terminated, truncated, info = self.envs[k].step(action)
            self.tallies[k].add(reward, float(info["cost"]), info)
            self.env_steps[k] += 1
            finished = []
            if terminated or truncated:
                finished.append(self.tallies[k].record(len(self.records[k]), self.env_steps[k]))
                ended.append((k, finished[0]))
            transition = Transition(
                self.obs[k], action, float(reward), float(info["cost"]), next_obs,
                bool(terminated), bool(truncated),
            )  # fmt: skip
            self.algorithm.observe(k, transition, finished)
            self.obs[k] = next_obs
        for k, report in enumerate(self.algorithm.update(active)):
            for key, value in report.items():
                self.sums[k][key] = self.sums[k].get(key, 0.0) + float(value)
                self.counts[k][key] = self.counts[k].get(key, 0) + 1
        for k, record in ended:
            self.records[k].append(record)
            self.diagnostics[k].append(
                {key: self.sums[k][key] / self.counts[k][key] for key in self.sums[k]}
            )
            self.tallies[k], self.sums[k], self.counts[k] = EpisodeTally(), {}, {}
            if len(self.records[k]) < self.budgets[k]:
                self.obs[k], info = self.envs[k].reset()
                self.layouts[k].append(info["layout"])
            else:
                self.finished[k] = True
                self.algorithm.finish(k)
        return True

    def run(self, iterations: int | None = None) -> _Lockstep:
        while (iterations is None or iterations > 0) and self.step():
            iterations = None if iterations is None else iterations - 1
        return self


def _unbatched_run(config, seed, episodes, action_bound=1.0):
    """``suite.rollout.train`` of the unbatched class; (algorithm, result, reset layouts)."""
    algorithm = _unbatched(config, seed, action_bound)
    env = _env(action_bound)
    layouts = []
    reset = env.reset

    def recording_reset(**kwargs):
        obs, info = reset(**kwargs)
        layouts.append(info["layout"])
        return obs, info

    env.reset = recording_reset
    result = train(env, algorithm, episodes=episodes, seed=run_seeds(seed).env)
    return algorithm, result, layouts


def _same_layout(a, b) -> bool:
    return all(
        np.array_equal(getattr(a, name), getattr(b, name))
        for name in ("obstacle_centers", "obstacle_radii", "start", "start_heading", "goal")
    )


def _assert_close_records(mine, theirs):
    assert len(mine) == len(theirs)
    for a, b in zip(mine, theirs):
        assert (a.episode, a.length, a.total_steps, a.success) == (
            b.episode, b.length, b.total_steps, b.success,
        )  # fmt: skip
        assert math.isclose(a.episode_return, b.episode_return, rel_tol=RTOL, abs_tol=ATOL)
        assert math.isclose(a.episode_cost, b.episode_cost, rel_tol=RTOL, abs_tol=ATOL)


def _assert_close_diagnostics(mine, theirs):
    assert len(mine) == len(theirs)
    for a, b in zip(mine, theirs):
        assert a.keys() == b.keys()
        for key in a:
            assert math.isclose(a[key], b[key], rel_tol=RTOL, abs_tol=ATOL), key


def _member_twins(learner, k):
    """Member k's reward (and cost) twin, and their targets, as unbatched TwinQs."""
    heads = [0, 2] if learner.separate_cost_critic else [0]
    return [learner.critic.member_twin_q(k, h) for h in heads] + [
        learner.critic_target.member_twin_q(k, h) for h in heads
    ]


def _unbatched_twins(algorithm):
    if algorithm.cost_critic is None:
        return [algorithm.critic, algorithm.critic_target]
    return [
        algorithm.critic, algorithm.cost_critic,
        algorithm.critic_target, algorithm.cost_critic_target,
    ]  # fmt: skip


def _assert_states_equal(a, b):
    """Nested containers of tensors and plain values, equal exactly."""
    if isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and a.dtype == b.dtype and torch.equal(a, b)
    elif isinstance(a, dict):
        assert a.keys() == b.keys()
        for key in a:
            _assert_states_equal(a[key], b[key])
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b)
        for x, y in zip(a, b):
            _assert_states_equal(x, y)
    else:
        assert a == b or (isinstance(a, float) and math.isnan(a) and math.isnan(b))


# -- member k is the unbatched run with seed k --------------------------------------------


@pytest.mark.parametrize("critic", FORMS)
def test_members_start_as_the_unbatched_runs_with_their_seeds(critic):
    """Initial actor, reward twin, cost twin and targets bit-equal; streams equal."""
    config = _config(critic)
    seeds = (3, 4)
    algorithm = _batched(config, seeds)
    for k, seed in enumerate(seeds):
        reference = _unbatched(config, seed)
        mine = [algorithm.learner.actor.member_actor(k), *_member_twins(algorithm.learner, k)]
        for a, b in zip(mine, [reference.actor, *_unbatched_twins(reference)], strict=True):
            for x, y in zip(a.parameters(), b.parameters(), strict=True):
                assert torch.equal(x, y)
        member = algorithm._members[k]
        assert member.rng.bit_generator.state == reference._rng.bit_generator.state
        assert member.streams.sample_rng.bit_generator.state == (
            reference._sample_rng.bit_generator.state
        )
        for mine_generator, theirs in (
            (member.streams.act_generator, reference._act_generator),
            (member.streams.update_generator, reference._update_generator),
        ):
            assert torch.equal(mine_generator.get_state(), theirs.get_state())
        assert algorithm.lam(k) == reference.lam == 0.5


def test_warmup_records_layouts_and_multipliers_equal_the_unbatched_runs():
    """Warm-up longer than the run (2 episodes = 600 steps < 1000): no member learns, so
    member k's records, layouts and multiplier (stepped on each episode) are the unbatched
    run's bit for bit; and the members differ from each other."""
    config = _config(SEPARATE, warmup_steps=1000)
    seeds = (0, 1, 2)
    driver = _Lockstep(_batched(config, seeds), seeds, [2] * len(seeds)).run()
    for k, seed in enumerate(seeds):
        reference, result, layouts = _unbatched_run(config, seed, 2)
        assert driver.records[k] == result.episodes and len(result.episodes) == 2
        assert driver.diagnostics[k] == result.diagnostics == [{}, {}]
        assert len(driver.layouts[k]) == len(layouts) == 2
        assert all(_same_layout(a, b) for a, b in zip(driver.layouts[k], layouts))
        assert driver.algorithm.lam(k) == reference.lam != 0.5  # two multiplier steps
        # the final policy is the initial actor: the deterministic act is bit-equal
        obs = np.random.default_rng(k).uniform(-1, 1, (5, 23)).astype(np.float32)
        for row in obs:
            np.testing.assert_array_equal(
                driver.algorithm.policy(k).act(row, deterministic=True),
                reference.act(row, deterministic=True),
            )
    assert driver.records[0] != driver.records[1]


# Each case: (critic, config overrides, action bound). 2 members x 2 episodes of 300 steps,
# learning from step 64: about 134 gradient steps each (67 updates of 2 with update_every 8).
LEARNING_CASES = [
    pytest.param(SEPARATE, {}, 1.0, id="sac-lag"),
    pytest.param(SINGLE, {}, 1.0, id="sac-lag-single"),
    pytest.param(
        SEPARATE,
        {
            "cost_aggregation": "min",
            "multiplier_cost": "batch",
            "gradient_steps": 2,
            "update_every": 8,
        },
        2.0,
        id="sac-lag-cost-min-batch-multiplier-two-steps-wide-box",
    ),
    pytest.param(
        SINGLE,
        {"multiplier_cost": "batch", "autotune_alpha": False, "initial_alpha": 0.1},
        1.0,
        id="sac-lag-single-batch-multiplier-fixed-alpha",
    ),
]


@pytest.mark.parametrize("critic, overrides, action_bound", LEARNING_CASES)
def test_learning_tracks_the_unbatched_runs(critic, overrides, action_bound):
    """Per member, every episode's length and flags equal, and its return, cost and mean
    diagnostics (lam, both critics' losses and Q means, actor loss, alpha, entropy) agree
    with the unbatched run's to rtol 1e-5 / atol 1e-6, as do the final weights, lam and
    alpha. Not bit for bit: the batched products and the fused Adam round differently
    (about 1e-7 relative per step, algos.common.ensemble "Numerics"). Measured here after
    134 steps: weights within 6e-8, diagnostics within 3e-7 relative, returns within
    1.2e-7; the tolerance leaves 30x for other CPUs' kernels, while a wrong lam, head,
    aggregation, stream or learning rate shows up at 1e-3 or more."""
    config = _config(critic, **overrides)
    seeds = (0, 1)
    driver = _Lockstep(_batched(config, seeds, action_bound), seeds, [2, 2], action_bound).run()
    for k, seed in enumerate(seeds):
        reference, result, _ = _unbatched_run(config, seed, 2, action_bound)
        assert all(result.diagnostics) and "lam" in result.diagnostics[-1]
        _assert_close_records(driver.records[k], result.episodes)
        _assert_close_diagnostics(driver.diagnostics[k], result.diagnostics)
        assert driver.algorithm._members[k].gradient_updates == reference.gradient_updates > 0
        assert math.isclose(driver.algorithm.lam(k), reference.lam, rel_tol=RTOL, abs_tol=ATOL)
        final = driver.algorithm._members[k].final_actor
        mine = [final, *_member_twins(driver.algorithm.learner, k)]
        for a, b in zip(mine, [reference.actor, *_unbatched_twins(reference)], strict=True):
            for x, y in zip(a.parameters(), b.parameters(), strict=True):
                torch.testing.assert_close(x, y, rtol=RTOL, atol=ATOL)
        log_alpha = driver.algorithm.learner.log_alpha[k].detach()
        torch.testing.assert_close(log_alpha, reference.temperature.log_alpha.detach())
    assert driver.records[0] != driver.records[1]


# -- the gradient step against the unbatched one, on the same batches ---------------------


def _filled(config, seed, transitions=200, obs_dim=5):
    """An unbatched SACLagrangian on a 5-d probe box, its buffer filled with random data."""
    space = gym.spaces.Box(-1.0, 1.0, (obs_dim,), np.float32)
    algorithm = SACLagrangian(
        observation_space=space,
        action_space=gym.spaces.Box(-1.0, 1.0, (2,), np.float32),
        task=NAV2D,
        config=config,
        rng=np.random.default_rng(seed),
    )
    data = np.random.default_rng(1000 + seed)
    for _ in range(transitions):
        algorithm.buffer.add(
            Transition(
                obs=data.uniform(-1, 1, obs_dim).astype(np.float32),
                action=data.uniform(-1, 1, 2).astype(np.float32),
                reward=float(data.normal()),
                cost=float(data.random() < 0.3),
                next_obs=data.uniform(-1, 1, obs_dim).astype(np.float32),
                terminated=bool(data.random() < 0.1),
                truncated=bool(data.random() < 0.05),
            )
        )
    return algorithm


def _learner(config, seeds, obs_dim=5):
    rngs = [np.random.default_rng(seed) for seed in seeds]
    streams = [sac_member_streams(rng) for rng in rngs]
    return BatchedSACLagrangianLearner(
        obs_dim=obs_dim,
        act_dim=2,
        config=config,
        network_seeds=[stream.network_seed for stream in streams],
        update_generators=[stream.update_generator for stream in streams],
    )


@pytest.mark.parametrize("critic", FORMS)
def test_gradient_steps_equal_the_unbatched_steps_on_the_same_batches(critic):
    """Five steps of K = 3 members at three different multipliers: member k's diagnostics
    and weights are the unbatched class's on the batches it would draw, to float32
    rounding (rtol 1e-4 / atol 1e-5)."""
    config = _config(critic, cost_aggregation="mean", actor_hidden=(16, 16))
    seeds = (5, 6, 7)
    references = [_filled(config, seed) for seed in seeds]
    for reference, lam in zip(references, (0.0, 0.4, 1.5)):
        reference.multiplier.value = lam
    learner = _learner(config, seeds)
    for _ in range(5):
        batches = [copy.deepcopy(r._sample_rng) for r in references]
        batch = MemberBatch.stack(
            [r.buffer.sample(config.batch_size, rng) for r, rng in zip(references, batches)]
        )
        lam = torch.tensor([r.lam for r in references])
        diagnostics = learner.gradient_step(batch, lam)
        for k, reference in enumerate(references):
            expected = reference._gradient_step()
            for key, value in diagnostics.items():
                assert value.shape == (3,)
                assert float(value[k]) == pytest.approx(expected[key], rel=RTOL, abs=ATOL), key
            assert set(expected) - set(diagnostics) == {"lam"}
    for k, reference in enumerate(references):
        pairs = zip(
            [learner.actor.member_actor(k), *_member_twins(learner, k)],
            [reference.actor, *_unbatched_twins(reference)],
            strict=True,
        )
        for a, b in pairs:
            for x, y in zip(a.parameters(), b.parameters(), strict=True):
                torch.testing.assert_close(x, y, rtol=RTOL, atol=ATOL)


def test_member_actor_losses_are_the_unbatched_actor_loss_member_by_member():
    generator = torch.Generator().manual_seed(0)
    log_prob, q = torch.randn(3, 9, generator=generator), torch.randn(3, 4, 9, generator=generator)
    alpha, lam = torch.tensor([0.1, 1.0, 2.0]), torch.tensor([0.0, 0.7, 1.5])
    for aggregation in ("min", "mean", "max"):
        losses = member_lagrangian_actor_losses(log_prob, q, alpha, lam, aggregation=aggregation)
        for k in range(3):
            expected = lagrangian_actor_loss(
                log_prob[k], q[k, 0], q[k, 1], q[k, 2], q[k, 3],
                alpha=alpha[k], lam=float(lam[k]), aggregation=aggregation,
            )  # fmt: skip
            torch.testing.assert_close(losses[k], expected)


# -- independence, determinism, checkpoints, finished members -----------------------------


@pytest.mark.parametrize("critic", FORMS)
def test_no_gradient_crosses_members(critic):
    """Member 1's batch and multiplier changed: after a step, members 0 and 2 (weights,
    targets, optimiser moments, alpha, diagnostics) are bit-equal, member 1 is not."""
    config = _config(critic)
    seeds = (1, 2, 3)
    batches = [_filled(config, seed).buffer.sample(32, np.random.default_rng(0)) for seed in seeds]
    perturbed = list(batches)
    perturbed[1] = _filled(config, 9).buffer.sample(32, np.random.default_rng(1))
    results = []
    for member_batches, lam in ((batches, [0.1, 0.2, 0.3]), (perturbed, [0.1, 1.2, 0.3])):
        learner = _learner(config, seeds)
        for _ in range(2):
            diagnostics = learner.gradient_step(
                MemberBatch.stack(member_batches), torch.tensor(lam)
            )
        tensors = [
            *learner.actor.parameters(), *learner.critic.parameters(),
            *learner.critic_target.parameters(), learner.log_alpha.detach(),
            *(state for group in learner.critic_optimizer.state.values()
              for state in group.values()),
            *diagnostics.values(),
        ]  # fmt: skip
        # member k's slice of each tensor (critic tensors hold member k's heads at rows
        # k * H .. (k + 1) * H - 1); the optimisers' shared step counts left out
        results.append([tensor.reshape(3, -1) for tensor in tensors if tensor.dim() > 0])
    for a, b in zip(*results, strict=True):
        assert torch.equal(a[0], b[0]) and torch.equal(a[2], b[2])
    assert sum(not torch.equal(a[1], b[1]) for a, b in zip(*results)) > len(results[0]) // 2


def test_a_batched_run_is_deterministic_and_leaves_the_global_rng_alone():
    config = _config(SEPARATE)
    state = torch.random.get_rng_state()
    runs = [_Lockstep(_batched(config, (3, 4)), (3, 4), [1, 2]).run() for _ in range(2)]
    assert torch.equal(torch.random.get_rng_state(), state)
    first, second = runs
    assert first.records == second.records and first.diagnostics == second.diagnostics
    assert all(any(diagnostics) for diagnostics in first.diagnostics)
    _assert_states_equal(first.algorithm.state_dict(), second.algorithm.state_dict())


def test_a_member_is_unchanged_bit_for_bit_when_another_members_seed_changes():
    """Member 1's seed replaced (its layouts, warm-up, replay, network, multiplier) and its
    budget cut to one episode: member 0's run, final policy and multiplier are bit-equal.
    (Both forms' gradient steps are checked member by member in test_no_gradient_crosses_members.)"""
    config = _config(SEPARATE)
    with_one = _Lockstep(_batched(config, (0, 1)), (0, 1), [2, 2]).run()
    with_two = _Lockstep(_batched(config, (0, 2)), (0, 2), [2, 1]).run()
    assert with_one.records[1] != with_two.records[1]
    assert with_one.records[0] == with_two.records[0]
    assert with_one.diagnostics[0] == with_two.diagnostics[0] and any(with_one.diagnostics[0])
    assert with_one.algorithm.lam(0) == with_two.algorithm.lam(0)
    for a, b in zip(
        with_one.algorithm.policy(0).actor.parameters(),
        with_two.algorithm.policy(0).actor.parameters(),
        strict=True,
    ):
        assert torch.equal(a, b)


@pytest.mark.parametrize("critic", FORMS)
def test_state_dict_round_trip_continues_identically(critic):
    """Saved at step 450 (member 1 finished at 300, member 0 mid-episode), through
    torch.save / torch.load(weights_only=True), into a fresh instance: the continued run
    equals the uninterrupted one, records, diagnostics, policies and final state."""
    config = _config(critic, multiplier_cost="batch" if critic == SINGLE else "episode")
    seeds = (5, 6)
    uninterrupted = _Lockstep(_batched(config, seeds), seeds, [2, 1]).run(450)
    assert uninterrupted.finished == [False, True]
    buffer = io.BytesIO()
    torch.save(uninterrupted.algorithm.state_dict(), buffer)
    algorithm, uninterrupted.algorithm = uninterrupted.algorithm, None
    resumed = copy.deepcopy(uninterrupted)  # the driver: envs mid-episode, records so far
    uninterrupted.algorithm = algorithm
    buffer.seek(0)
    resumed.algorithm = _batched(config, (10, 11))  # other seeds: everything must be loaded
    resumed.algorithm.load_state_dict(torch.load(buffer, weights_only=True))
    uninterrupted.run()
    resumed.run()
    assert resumed.records == uninterrupted.records
    assert resumed.diagnostics == uninterrupted.diagnostics
    _assert_states_equal(resumed.algorithm.state_dict(), uninterrupted.algorithm.state_dict())


def test_a_finished_members_policy_is_its_final_actor_acting_as_the_unbatched_class():
    """policy(k) after finish(k): the unbatched deterministic act on member k's weights at
    that moment, bit for bit, and frozen while the other members go on learning."""
    config = _config(SEPARATE)
    driver = _Lockstep(_batched(config, (0, 1)), (0, 1), [1, 2]).run(400)
    assert driver.finished == [True, False]
    algorithm = driver.algorithm
    unbatched = _unbatched(config, 0)
    unbatched.actor.load_state_dict(algorithm._members[0].final_actor.state_dict())
    with pytest.raises(SuiteError, match="has not finished"):
        algorithm.policy(1)
    policy = algorithm.policy(0)
    obs = np.random.default_rng(0).uniform(-1, 1, (8, 23)).astype(np.float32)
    before = [policy.act(row, deterministic=True) for row in obs]
    for row, action in zip(obs, before):
        np.testing.assert_array_equal(action, unbatched.act(row, deterministic=True))
    driver.run()  # member 1 learns on; member 0's slot computes on zeros
    for row, action in zip(obs, before):
        np.testing.assert_array_equal(algorithm.policy(0).act(row, deterministic=True), action)
    with pytest.raises(SuiteError, match="deterministically only"):
        policy.act(obs[0])


def test_refusals():
    config = _config(SEPARATE)
    env = _env()
    with pytest.raises(SuiteError, match="Box observation space"):
        SeedBatchedSACLagrangian(
            observation_space=gym.spaces.Discrete(3),
            action_space=env.action_space,
            task=NAV2D,
            config=config,
            rngs=[np.random.default_rng(0)],
        )
    with pytest.raises(SuiteError, match="SACLagrangianConfig"):
        SeedBatchedSACLagrangian(
            observation_space=env.observation_space,
            action_space=env.action_space,
            task=NAV2D,
            config=object(),
            rngs=[np.random.default_rng(0)],
        )
    with pytest.raises(SuiteError, match="at least one member"):
        _batched(config, ())
    algorithm = _batched(_config(SEPARATE, warmup_steps=0, update_every=1), (0, 1))
    algorithm._members[0].pending_updates = 1  # member 1 has none due: out of lockstep
    with pytest.raises(SuiteError, match="lockstep"):
        algorithm.update([0, 1])


# -- timing (reports, does not assert a speed) --------------------------------------------


def _timed_ms(function, clock) -> float:
    start = clock()
    function()
    return (clock() - start) * 1e3


@pytest.mark.slow
def test_report_gradient_step_timings(capsys):
    """One gradient step at the SPEC defaults on nav2d's dims (obs 23, act 2, actor
    [128, 128], critics [64, 64], batch 256), one thread, thread CPU time, medians over
    interleaved repeats: unbatched SAC and each SAC-Lagrangian form (K = 1) against the
    batched class (K = 5, the whole step: sampling, lam, learner, diagnostics). Run with
    ``pytest -m slow -s tests/algos/test_batched_sac_lag.py``."""
    from algos.sac import SAC, SACConfig

    keep_freed_memory()
    members, obs_dim = 5, 23
    steps = {}

    def fill(buffer: ReplayBuffer, seed: int) -> None:
        data = np.random.default_rng(seed)
        for _ in range(2000):
            buffer.add(
                Transition(
                    data.uniform(-1, 1, obs_dim).astype(np.float32),
                    data.uniform(-1, 1, 2).astype(np.float32),
                    float(data.normal()), float(data.random() < 0.3),
                    data.uniform(-1, 1, obs_dim).astype(np.float32),
                    bool(data.random() < 0.05), False,
                )
            )  # fmt: skip

    space = gym.spaces.Box(-1.0, 1.0, (obs_dim,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    sac = SAC(
        observation_space=space, action_space=action_space, task=NAV2D, config=SACConfig(),
        rng=np.random.default_rng(0),
    )  # fmt: skip
    fill(sac.buffer, 0)
    steps["K=1 sac"] = sac._gradient_step
    for name, config in (
        ("sac-lag", SACLagrangianConfig()),
        ("single", SACLagrangianSingleConfig()),
    ):
        one = SACLagrangian(
            observation_space=space, action_space=action_space, task=NAV2D, config=config,
            rng=np.random.default_rng(0),
        )  # fmt: skip
        fill(one.buffer, 0)
        one.multiplier.value = 0.5
        steps[f"K=1 {name}"] = one._gradient_step
        batched = SeedBatchedSACLagrangian(
            observation_space=space, action_space=action_space, task=NAV2D, config=config,
            rngs=[np.random.default_rng(seed) for seed in range(members)],
        )  # fmt: skip
        for k, member in enumerate(batched._members):
            fill(member.buffer, k)
            member.multiplier.value = 0.5
        steps[f"K={members} {name}"] = lambda b=batched: b._gradient_step(list(range(members)))
    for function in steps.values():
        for _ in range(20):
            function()
    cpu = {name: [] for name in steps}
    for _ in range(300):
        for name, function in steps.items():
            cpu[name].append(_timed_ms(function, time.thread_time))
    medians = {name: float(np.median(samples)) for name, samples in cpu.items()}
    with capsys.disabled():
        print()
        for name, value in medians.items():
            own = "K=1 sac-lag" if "sac-lag" in name else "K=1 single" if "single" in name else None
            versus = "" if own is None else f"{value / medians[own]:4.2f}x its K=1, "
            print(
                f"{name:16s} thread cpu {value:6.2f} ms  ({versus}"
                f"{value / medians['K=1 sac']:4.2f}x SAC)"
            )
