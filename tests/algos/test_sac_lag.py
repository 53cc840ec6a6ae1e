"""SAC-Lagrangian (SPEC 4.3, algos.sac_lag), both forms: the multiplier, learning on probe
envs, the settings shared with DS-AHP-SAC's ``no-ds`` ablation, and the member axis: members
never mix, a member does not depend on the others' seeds or on K, runs are deterministic
and resume from a checkpoint exactly, a finished member keeps its final policy; configs and
the registry. The loss maths: test_sac_lag_losses.py.

Runs go through :func:`suite.batched.train_lockstep` (one seed is K = 1)."""

from __future__ import annotations

import dataclasses
import io
import math

import gymnasium as gym
import numpy as np
import pytest
import torch

import envs  # noqa: F401  (registers SafeNav2D-v0 and SafeNav2DHard-v0)
from algos import STUDY_MULTIPLIER
from algos.common.lagrange import MULTIPLIER_FIELDS
from algos.common.sac_family import DeterministicActorPolicy
from algos.sac_lag import SACLagrangian, SACLagrangianConfig, SACLagrangianSingleConfig
from suite.batched import train_lockstep
from suite.config import build_config
from suite.errors import ConfigError, SuiteError
from suite.registry import ALGORITHMS
from suite.runner import Job, resolve
from suite.types import EpisodeRecord, TaskSpec, Transition
from tests.algos.sac_lag_setup import (
    SEPARATE,
    SINGLE,
    make_learner,
    member_batch,
    sac_lag_config,
)
from tests.lockstep import Lockstep
from tests.probe_envs import ChainEnv, TradeoffBanditEnv, constant_cost_env
from tests.states import assert_states_equal
from tests.tiny import NAV2D_TINY, NO_ENTROPY

TASK = TaskSpec(id="probe", env_id="probe", episodes=100)  # cost_limit 0.30 per step
FORMS = [SEPARATE, SINGLE]
# For SafeNav2D runs: tiny networks and a short warm-up.
TINY = {**NAV2D_TINY, "buffer_capacity": 2000}
COMMON_KEYS = {"lam", "lam_at_clip", "critic_loss", "actor_loss", "alpha", "entropy", "q_mean", "alpha_loss"}
COST_KEYS = {"cost_critic_loss", "q_cost_mean"}


def _agent(env: gym.Env, seeds=(0,), task: TaskSpec = TASK, **overrides) -> SACLagrangian:
    return SACLagrangian(
        observation_space=env.observation_space,
        action_space=env.action_space,
        task=task,
        config=sac_lag_config(**overrides),
        rngs=[np.random.default_rng(seed) for seed in seeds],
    )


def _train(env_factory, agent: SACLagrangian, episodes: int, seeds=(0,), **kwargs):
    """``train_lockstep`` with a fresh env per member; one TrainResult per member."""
    envs_ = [env_factory() for _ in seeds]
    return train_lockstep(envs_, agent, episodes=episodes, seeds=list(seeds), **kwargs)


def _mean_q(agent: SACLagrangian, first_head: int, obs: np.ndarray, samples: int = 64) -> float:
    """The mean of member 0's twin at heads ``first_head``, ``first_head + 1`` over uniform
    actions at ``obs`` (heads 0, 1: the reward twin; 2, 3: the cost twin)."""
    critic = agent.learner.critic.member_twin_q(0, first_head)
    generator = torch.Generator().manual_seed(0)
    obs_batch = torch.as_tensor(np.repeat(obs[None], samples, axis=0))
    actions = torch.rand((samples, agent.act_dim), generator=generator) * 2.0 - 1.0
    with torch.no_grad():
        q1, q2 = critic(obs_batch, actions)
    return float(0.5 * (q1.mean() + q2.mean()))


def _record(cost: float, length: int, episode: int = 0) -> EpisodeRecord:
    return EpisodeRecord(episode, 0.0, cost, length, int(cost > 0), False, 0, length)


# -- the Lagrange multiplier (4.3g) -------------------------------------------------------------


def test_study_multiplier_rises_over_the_limit_clips_at_1_5_and_falls_to_0_under_it_per_member():
    # No learning (a warm-up longer than the run): only the multipliers move, one step
    # per finished episode, at the study's settings (lr 0.01 on the per-step cost, clip
    # [0, 1.5], limit 0.30 per step). Member 0 sees cost rate 1.0 then 0.0; member 1
    # always 0.3, the limit.
    agent = _agent(ChainEnv(), seeds=(0, 1), warmup_steps=10**6, **STUDY_MULTIPLIER)
    zero = np.zeros(1, np.float32)

    def episodes(count: int, rate: float, members=(0, 1)):
        for _ in range(count):
            for k in members:
                record = _record(rate if k == 0 else 0.3 * 4, 4 if k else 1)
                agent.observe(k, Transition(zero, zero, 0.0, rate, zero, False, True), [record])

    assert agent.lam(0) == agent.lam(1) == 0.0
    episodes(10, 1.0)
    assert agent.lam(0) == pytest.approx(10 * 0.01 * (1.0 - 0.3))  # rising
    assert agent.member_states[0].average_cost == 1.0
    episodes(300, 1.0)  # 1.5 needs 215 episodes in all
    assert agent.lam(0) == 1.5 and agent.member_states[0].multiplier.updates == 310  # the clip
    episodes(100, 0.0)
    assert agent.lam(0) == pytest.approx(1.5 - 100 * 0.01 * 0.3)  # falling
    episodes(500, 0.0)
    assert agent.lam(0) == 0.0 and agent.member_states[0].average_cost == 0.0  # the floor
    assert agent.lam(1) == 0.0 and agent.member_states[1].multiplier.updates == 910  # at the limit
    assert agent.update([0, 1]) == [{}, {}] and agent.learner.gradient_updates == 0


def test_the_multiplier_steps_once_per_episode_on_its_cost_against_its_budget():
    # Episodes of 5 steps at cost 0.5: episode cost 2.5. The study's form budgets 0.3 x 5 =
    # 1.5 (lam + 0.01 x 1.0 per episode); a per-episode budget of 2 gives lam + 0.01 x 0.5.
    for critic in FORMS:
        for task, excess in ((TASK, 2.5 - 1.5), (TASK.with_episode_budget(2.0), 2.5 - 2.0)):
            agent = _agent(
                ChainEnv(), task=task, critic=critic, warmup_steps=10_000, multiplier_lr=0.01
            )
            _train(lambda: ChainEnv(length=5, reward=0.0, cost=0.5), agent, episodes=3)
            assert agent.member_states[0].multiplier.updates == 3
            assert agent.lam(0) == pytest.approx(3 * 0.01 * excess)
            assert agent.member_states[0].average_cost == pytest.approx(2.5)
    # The study's unit divides cost and budget by the episode's length: 0.01 x (0.5 - 0.3).
    agent = _agent(ChainEnv(), warmup_steps=10_000, **STUDY_MULTIPLIER)
    _train(lambda: ChainEnv(length=5, reward=0.0, cost=0.5), agent, episodes=3)
    assert agent.lam(0) == pytest.approx(3 * 0.01 * (0.5 - 0.3))


def test_gradient_steps_use_the_multiplier_value_at_their_start():
    agent = _agent(ChainEnv(), critic=SINGLE, warmup_steps=32, multiplier_lr=0.1)
    seen = []  # (the multiplier's value, the lam given to the step) per step
    gradient_step = agent.learner.gradient_step

    def recording_step(batch, lam):
        seen.append((agent.lam(0), float(lam[0])))
        return gradient_step(batch, lam)

    agent.learner.gradient_step = recording_step
    (result,) = _train(lambda: ChainEnv(length=5, reward=1.0, cost=0.8), agent, episodes=20)
    assert len(seen) == agent.learner.gradient_updates == 100 - 32 + 1
    # The value in float32, as the learner computes with it.
    assert all(float(np.float32(value)) == lam for value, lam in seen)
    assert len({lam for _, lam in seen}) > 10  # it moved during the run
    assert seen[-1][0] == agent.lam(0)  # the last step came after the last episode's rise
    assert result.diagnostics[-1]["lam"] < agent.lam(0)  # the episode's mean, mostly before it


# -- learning on probe envs ----------------------------------------------------------------------


@pytest.mark.parametrize("ending", ["truncated", "terminated"])
def test_cost_critic_learns_the_discounted_cost_without_entropy(ending):
    # Cost 0.5 per step, reward 0. With alpha held at 1 the policy stays wide:
    # the reward critic carries the entropy bonus, the cost critic must not.
    # truncated: Q_c = 0.5 / (1 - 0.8) = 2.5; terminated (1 step in 10 terminal):
    # Q_c = 0.5 / (1 - 0.8 * 0.9) = 1.786. Tolerance 0.1 (4 %) and, as the terminal
    # share of a batch varies, 0.15 (8 %) terminated.
    gamma = 0.8
    env = ChainEnv(length=10, reward=0.0, cost=0.5, ending=ending)
    agent = _agent(env, gamma=gamma, autotune_alpha=False, initial_alpha=1.0)
    _train(lambda: ChainEnv(length=10, reward=0.0, cost=0.5, ending=ending), agent, episodes=60)
    zero = np.zeros(1, np.float32)
    assert _mean_q(agent, 2, zero) == pytest.approx(
        env.expected_q(gamma, value=0.5), abs=0.1 if ending == "truncated" else 0.15
    )
    if ending == "truncated":  # the reward critic does carry the entropy: gamma H / (1 - gamma)
        actor = agent.learner.actor.member_actor(0)
        with torch.no_grad():
            _, log_prob = actor.sample(
                torch.zeros((4096, 1)), generator=torch.Generator().manual_seed(1)
            )
        entropy = -float(log_prob.mean())
        assert entropy > 0.3
        assert _mean_q(agent, 0, zero) == pytest.approx(gamma * entropy / (1 - gamma), abs=0.25)


def test_constant_cost_env_cost_critic_converges_to_cost_over_one_minus_gamma():
    gamma = 0.8
    agent = _agent(constant_cost_env(), seeds=(1,), gamma=gamma, **NO_ENTROPY)
    _train(lambda: constant_cost_env(cost=0.5, length=10), agent, episodes=60, seeds=(1,))
    # Q_c = 0.5 / (1 - 0.8) = 2.5, within 0.1; the reward critic learns 0.
    zero = np.zeros(1, np.float32)
    assert _mean_q(agent, 2, zero) == pytest.approx(2.5, abs=0.1)
    assert _mean_q(agent, 0, zero) == pytest.approx(0.0, abs=0.05)
    assert agent.lam(0) > 0  # cost rate 0.5 > 0.3 every episode


def test_single_form_critic_learns_the_penalised_value_at_a_fixed_lam():
    # The cost rate equals the limit exactly (5 / 10 = 0.5 in floating point),
    # so the multiplier stays at its initial 1.2: Q = (1 - 1.2 * 0.5) / (1 - 0.5) = 0.8
    # (the unpenalised value would be 2.0). Tolerance 0.06.
    gamma = 0.5
    task = dataclasses.replace(TASK, cost_limit=0.5)
    agent = _agent(
        ChainEnv(), task=task, critic=SINGLE, gamma=gamma, multiplier_init=1.2, **NO_ENTROPY
    )
    _train(lambda: ChainEnv(length=10, reward=1.0, cost=0.5), agent, episodes=50)
    assert agent.lam(0) == 1.2 and agent.member_states[0].multiplier.updates == 50
    assert _mean_q(agent, 0, np.zeros(1, np.float32)) == pytest.approx(0.8, abs=0.06)


def test_tradeoff_bandit_lam_rises_and_the_policy_moves_to_the_constrained_optimum():
    # reward = a, cost = (a + 1) / 2; limit 0.30 per step, so the constrained
    # optimum is a = -0.4 at lam* = 2 (the reward per unit of cost). lam* is
    # above SPEC's clip 1.5, so this probe raises the clip to 4 (and the
    # multiplier's lr to 0.05, to fit a short budget); entropy keeps lam above 2.
    agent = _agent(TradeoffBanditEnv(), multiplier_max=4.0, multiplier_lr=0.05)
    (result,) = _train(TradeoffBanditEnv, agent, episodes=500)
    costs = np.array([record.episode_cost for record in result.episodes])
    assert costs[64:164].mean() > 0.45  # early on the policy spends more than the limit
    assert agent.lam(0) > 2.0  # raised past lam*, where the penalty starts to win
    assert costs[-100:].mean() == pytest.approx(0.30, abs=0.1)  # the constraint holds on average
    mean_action = float(agent.policy(0).act(np.zeros(1, np.float32), deterministic=True)[0])
    assert -0.9 < mean_action < 0.0  # moved from the unconstrained 1 past the midpoint


def test_tradeoff_bandit_at_the_study_clip_lam_saturates_and_the_cost_stays_over_the_limit():
    # With lam <= 1.5 < lam* = 2 the penalised reward a - lam (a + 1) / 2 still
    # grows with a: the multiplier pins at its clip and the constraint cannot be met
    # (an episode that happens to cost less than 0.3 takes lam just below the clip).
    agent = _agent(
        TradeoffBanditEnv(), critic=SINGLE, **{**STUDY_MULTIPLIER, "multiplier_lr": 0.05}
    )
    (result,) = _train(TradeoffBanditEnv, agent, episodes=300)
    assert max(d["lam"] for d in result.diagnostics if d) == 1.5 and agent.lam(0) >= 1.45
    assert np.mean([record.episode_cost for record in result.episodes[-100:]]) > 0.45


# -- DS-AHP-SAC's no-ds ablation has sac-lag-single's settings (SPEC 4.2) ------------------------


def test_no_ds_and_sac_lag_single_share_every_default_setting_they_both_have():
    no_ds = resolve(Job("nav2d", "ds-ahp-sac", 0, variant="no-ds")).config
    single = resolve(Job("nav2d", "sac-lag-single", 0)).config
    shared = {field.name for field in dataclasses.fields(no_ds)} & {
        field.name for field in dataclasses.fields(single)
    }
    shared.discard("critic")  # the same critic, under each module's own name
    assert set(MULTIPLIER_FIELDS) <= shared
    assert {"critic_hidden", "gamma", "tau", "critic_lr", "batch_size"} <= shared
    assert {name: getattr(no_ds, name) for name in shared} == {
        name: getattr(single, name) for name in shared
    }
    assert (single.multiplier_lr, single.multiplier_max, single.multiplier_init) == (0.002, 100, 0)


# -- SafeNav2D: smoke, determinism, members --------------------------------------------------------


def _nav_run(env_id: str, seeds, episodes=3, **overrides):
    """SACLagrangian with ``TINY`` on one env per seed, 80-step episodes; (agent, results)."""
    envs_ = [gym.make(env_id) for _ in seeds]
    agent = SACLagrangian(
        observation_space=envs_[0].observation_space,
        action_space=envs_[0].action_space,
        task=dataclasses.replace(TASK, episodes=episodes),
        config=build_config(SACLagrangianConfig, {**TINY, **overrides}),
        rngs=[np.random.default_rng(seed) for seed in seeds],
    )
    results = train_lockstep(
        envs_, agent, episodes=episodes, seeds=list(seeds), max_episode_steps=80
    )
    for env in envs_:
        env.close()
    return agent, results


@pytest.mark.parametrize("env_id", ["SafeNav2D-v0", "SafeNav2DHard-v0"])
@pytest.mark.parametrize("critic", FORMS)
def test_smoke_finite_and_same_seed_bit_identical_on_nav2d(env_id, critic):
    agent, (first,) = _nav_run(env_id, (3,), critic=critic)
    _, (second,) = _nav_run(env_id, (3,), critic=critic)
    assert first.episodes == second.episodes
    assert first.diagnostics == second.diagnostics
    last = first.diagnostics[-1]
    keys = COMMON_KEYS | {"average_cost"} | (COST_KEYS if critic == SEPARATE else set())
    assert set(last) == keys
    assert all(math.isfinite(v) for diagnostics in first.diagnostics for v in diagnostics.values())
    assert agent.member_states[0].gradient_updates == (240 - 60) // 2 + 1
    assert agent.member_states[0].multiplier.updates == 3
    if env_id == "SafeNav2D-v0":
        _, (other,) = _nav_run(env_id, (4,), critic=critic)
        assert other.episodes != first.episodes


@pytest.mark.parametrize("critic", FORMS)
def test_a_member_does_not_depend_on_the_other_members_seeds_or_on_k(critic):
    """Member 0 with seed 0: alone (K = 1), beside seed 1 and beside seeds 2, 5 (K = 3), its
    records, diagnostics, multiplier and final policy are bit-equal; the others differ."""
    runs = [_nav_run("SafeNav2D-v0", seeds, critic=critic) for seeds in ((0,), (0, 1), (0, 2, 5))]
    (alone, (reference,)), *others = runs
    assert any(reference.diagnostics)
    for agent, results in others:
        assert results[0].episodes == reference.episodes
        assert results[0].diagnostics == reference.diagnostics
        assert agent.lam(0) == alone.lam(0)
        assert_states_equal(agent.policy(0).state_dict(), alone.policy(0).state_dict())
        assert all(result.episodes != reference.episodes for result in results[1:])


@pytest.mark.parametrize("critic", FORMS)
def test_no_gradient_crosses_members(critic):
    """Member 1's batch and multiplier changed: after two steps, members 0 and 2 (weights,
    targets, optimiser moments, alpha, diagnostics) are bit-equal, member 1 is not."""
    config = sac_lag_config(critic=critic)
    seeds = (1, 2, 3)
    results = []
    for batch_seeds, lam in (((1, 2, 3), [0.1, 0.2, 0.3]), ((1, 9, 3), [0.1, 1.2, 0.3])):
        learner = make_learner(config, seeds)
        batch = member_batch(batch_seeds)
        for _ in range(2):
            diagnostics = learner.gradient_step(batch, torch.tensor(lam))
        tensors = [
            *learner.actor.parameters(), *learner.critic.parameters(),
            *learner.critic_target.parameters(), learner.log_alpha.detach(),
            *(moment
              for optimizer, flat in (
                  (learner.critic_optimizer, learner._critic_flat),
                  (learner.actor_optimizer, learner._actor_flat),
                  (learner.alpha_optimizer, learner._alpha_flat))
              for name, state in optimizer.state[flat.parameter].items() if name != "step"
              for moment in flat.unflatten(state)),
            *diagnostics.values(),
        ]  # fmt: skip
        # member k's slice of each tensor (critic tensors hold member k's heads at rows
        # k * H .. (k + 1) * H - 1); the optimisers' shared step counts left out
        results.append([tensor.reshape(3, -1) for tensor in tensors if tensor.dim() > 0])
    for a, b in zip(*results, strict=True):
        assert torch.equal(a[0], b[0]) and torch.equal(a[2], b[2])
    assert sum(not torch.equal(a[1], b[1]) for a, b in zip(*results)) > len(results[0]) // 2


# -- determinism, checkpoints, finished members -------------------------------------------------


def test_runs_are_deterministic_and_leave_the_global_torch_rng_alone():
    torch.manual_seed(1)
    before = torch.get_rng_state()
    runs = []
    for _ in range(2):
        agent = _agent(TradeoffBanditEnv(), seeds=(2, 3))
        runs.append((agent, _train(TradeoffBanditEnv, agent, episodes=100, seeds=(0, 1))))
    assert torch.equal(torch.get_rng_state(), before)
    (first_agent, first), (second_agent, second) = runs
    assert all(any(result.diagnostics) for result in first)
    assert [r.episodes for r in first] == [r.episodes for r in second]
    assert [r.diagnostics for r in first] == [r.diagnostics for r in second]
    assert_states_equal(first_agent.state_dict(), second_agent.state_dict())


@pytest.mark.parametrize("critic", FORMS)
def test_state_dict_round_trip_continues_identically(critic):
    """Saved after 101 one-step episodes (odd: an update is half-way due), through torch.save /
    torch.load(weights_only=True), into a fresh instance with other seeds: the continued run
    equals the original's, records, diagnostics and final state."""
    overrides = {
        "critic": critic,
        "update_every": 2,
        "multiplier": "pid" if critic == SINGLE else "gradient",
    }
    original = _agent(TradeoffBanditEnv(), seeds=(6, 7), **overrides)
    _train(TradeoffBanditEnv, original, episodes=101, seeds=(0, 1))
    saved = io.BytesIO()
    torch.save(original.state_dict(), saved)
    saved.seek(0)
    restored = _agent(TradeoffBanditEnv(), seeds=(98, 99), **overrides)  # other weights, rngs
    restored.load_state_dict(torch.load(saved, weights_only=True))
    assert [restored.lam(k) for k in (0, 1)] == [original.lam(k) for k in (0, 1)]
    assert original.lam(0) > 0

    continued = _train(TradeoffBanditEnv, original, episodes=60, seeds=(2, 3))
    resumed = _train(TradeoffBanditEnv, restored, episodes=60, seeds=(2, 3))
    assert [r.episodes for r in continued] == [r.episodes for r in resumed]
    assert [r.diagnostics for r in continued] == [r.diagnostics for r in resumed]
    assert all(any(r.diagnostics) for r in continued)
    assert_states_equal(original.state_dict(), restored.state_dict())
    heads = original.state_dict()["critic"]["network.layers.0.weight"].shape[0] // 2
    assert heads == (4 if critic == SEPARATE else 2)


def test_a_finished_members_policy_is_its_final_actor_and_stays_frozen():
    """policy(k) after finish(k): the deterministic act of member k's weights at that moment,
    bit for bit, unchanged while the other member learns on (and its own slot computes on
    zeros)."""
    agent = _agent(ChainEnv(), seeds=(0, 1), warmup_steps=32, batch_size=16)
    zero = np.zeros(1, np.float32)
    loop = Lockstep.of(agent, ChainEnv, (0, 1), episodes=1000)  # no member ends its budget
    loop.run(max_steps=60)
    obs = np.random.default_rng(0).uniform(-1, 1, (8, 1)).astype(np.float32)
    at_finish = DeterministicActorPolicy(agent.learner.actor.member_actor(0), agent.action_scale)
    loop.finish(0)
    with pytest.raises(SuiteError, match="has not finished"):
        agent.policy(1)
    policy = agent.policy(0)
    before = [policy.act(row, deterministic=True) for row in obs]
    for row, action in zip(obs, before):
        np.testing.assert_array_equal(action, at_finish.act(row, deterministic=True))
    member_1_before = agent.learner.actor.member_actor(1).state_dict()
    loop.run(max_steps=60)  # member 1 learns on; member 0's slot computes on zeros
    member_1_after = agent.learner.actor.member_actor(1).state_dict()
    assert any(not torch.equal(member_1_before[n], member_1_after[n]) for n in member_1_after)
    for row, action in zip(obs, before):
        np.testing.assert_array_equal(agent.policy(0).act(row, deterministic=True), action)
    with pytest.raises(SuiteError, match="deterministically only"):
        policy.act(zero)


def test_update_is_empty_before_warmup():
    agent = _agent(ChainEnv(), warmup_steps=40)
    zero = np.zeros(1, np.float32)

    def step() -> list[dict[str, float]]:
        action = agent.act(zero[None], [0])[0]
        agent.observe(0, Transition(zero, action, 1.0, 0.0, zero, False, False), [])
        return agent.update([0])

    for _ in range(39):
        assert step() == [{}]
    (diagnostics,) = step()
    assert COMMON_KEYS | COST_KEYS == set(diagnostics)  # no episode finished: no average_cost yet
    assert agent.update([0]) == [{}] and agent.learner.gradient_updates == 1


def test_refusals():
    env = ChainEnv()
    config = sac_lag_config()
    with pytest.raises(SuiteError, match="Box observation space"):
        SACLagrangian(
            observation_space=gym.spaces.Discrete(3),
            action_space=env.action_space,
            task=TASK,
            config=config,
            rngs=[np.random.default_rng(0)],
        )
    with pytest.raises(SuiteError, match="SACLagrangianConfig"):
        SACLagrangian(
            observation_space=env.observation_space,
            action_space=env.action_space,
            task=TASK,
            config=object(),
            rngs=[np.random.default_rng(0)],
        )
    with pytest.raises(SuiteError, match="at least one member"):
        _agent(env, seeds=())
    agent = _agent(env, seeds=(0, 1), warmup_steps=0)
    agent.member_states[0].pending_updates = 1  # member 1 has none due: out of lockstep
    with pytest.raises(SuiteError, match="lockstep"):
        agent.update([0, 1])
    with pytest.raises(SuiteError, match="a checkpoint of 2 members cannot restore 1"):
        _agent(env).load_state_dict(agent.state_dict())
    with pytest.raises(SuiteError, match="'separate-cost-critic' critic cannot restore"):
        _agent(env, seeds=(0, 1), critic=SINGLE).load_state_dict(agent.state_dict())


# -- config and registration ----------------------------------------------------------------------


def test_registered_ids_build_the_two_forms():
    lag, single = ALGORITHMS.get("sac-lag"), ALGORITHMS.get("sac-lag-single")
    assert lag.batched and single.batched
    assert lag.load() is SACLagrangian and single.load() is SACLagrangian
    assert lag.load_config() is SACLagrangianConfig
    assert single.load_config() is SACLagrangianSingleConfig
    assert build_config(lag.load_config()).critic == SEPARATE
    assert build_config(single.load_config()).critic == SINGLE
    cost_min = build_config(lag.load_config(), lag.variant_overrides("cost-min"))
    assert cost_min.cost_aggregation == "min"
    env = ChainEnv()
    built = single.load()(
        observation_space=env.observation_space,
        action_space=env.action_space,
        task=TASK,
        config=build_config(single.load_config()),
        rngs=[np.random.default_rng(0)],
    )
    assert built.members == 1 and built.learner.critic.heads == 2
    assert not built.separate_cost_critic


def test_config_defaults_are_the_spec():
    config = SACLagrangianConfig()
    assert (config.actor_hidden, config.critic_hidden) == ((128, 128), (64, 64))
    assert (config.actor_lr, config.critic_lr, config.alpha_lr) == (3e-4, 3e-4, 3e-4)
    assert (config.gamma, config.tau, config.batch_size) == (0.99, 0.005, 256)
    assert (config.warmup_steps, config.update_every, config.buffer_capacity) == (
        1000,
        4,
        500_000,
    )
    assert config.autotune_alpha and config.target_entropy is None  # -|A|
    assert (config.multiplier_lr, config.multiplier_max, config.multiplier_init) == (0.002, 100, 0)
    assert (config.multiplier, config.multiplier_unit) == ("gradient", "episode")
    assert (TASK.cost_limit, TASK.cost_limit_per) == (0.30, "step")
    # sac-lag-single differs from sac-lag in the critic only.
    single = dataclasses.asdict(SACLagrangianSingleConfig())
    assert single == {**dataclasses.asdict(config), "critic": SINGLE}
    with pytest.raises(dataclasses.FrozenInstanceError):
        config.multiplier_lr = 0.1  # type: ignore[misc]


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"cost_aggregation": "median"}, "cost_aggregation must be one of min, mean, max"),
        ({"critic": "dual-stream"}, "critic must be one of"),
        ({"multiplier_unit": "sometimes"}, "multiplier_unit must be one of"),
        ({"multiplier": "fuzzy"}, "multiplier must be one of"),
        ({"multiplier_lr": 0.0}, "multiplier_lr must be positive"),
        ({"multiplier_init": 200.0}, "multiplier_init <= multiplier_max"),
        ({"gamma": 1.0}, "gamma must be in"),  # SAC's rules
        ({"buffer_capacity": 8}, "below batch_size"),
        ({"lambda_lr": 0.5}, "unknown config key"),
    ],
)
def test_config_validation(overrides, message):
    with pytest.raises(ConfigError, match=message):
        build_config(SACLagrangianConfig, overrides)

