"""DS-AHP-SAC (SPEC 4.2) and its ablations as the suite runs them: tiered sampling into the
stacked batch, learning on probe envs, smoke and determinism on SafeNav2D, the member axis
(members never mix; a member's run does not depend on K), checkpoints, finished members,
config validation and registration. The maths: test_ds_ahp_sac_losses.py and
test_ds_ahp_sac_safety_weight.py.

Single runs are K = 1, trained through the suite's lockstep loop (:func:`train_lockstep`).
"""

from __future__ import annotations

import copy
import dataclasses
import io
import math

import gymnasium as gym
import numpy as np
import pytest
import torch

import envs  # noqa: F401  (registers SafeNav2D-v0)
from algos.common.ahp import ahp_weights
from algos.ds_ahp_sac import DSAHPSAC, DSAHPSACConfig, DSAHPSACLearner
from algos.ds_ahp_sac.algorithm import make_tiered_replay
from algos.ds_ahp_sac.losses import NAVIGATION_HEADS, SAFETY_HEADS
from suite.batched import train_lockstep
from suite.config import build_config
from suite.errors import ConfigError, SuiteError
from suite.registry import ALGORITHMS
from suite.types import SeedBatchedAlgorithm, TaskSpec, Transition
from tests.algos.ds_ahp_sac_setup import (
    TASK,
    fill,
    make_algorithm,
    small_config,
    train,
    variant_overrides,
)
from tests.lockstep import Lockstep
from tests.probe_envs import ChainEnv, RandomLengthEnv, TradeoffBanditEnv
from tests.states import assert_states_equal
from tests.tiny import NAV2D_TINY, NO_ENTROPY

# For SafeNav2D smoke runs: tiny networks, a short warm-up, W recomputed often.
TINY = {**NAV2D_TINY, "weight_interval": 10, "tier_capacity": 2000}
VARIANTS = ["default", "no-ds", "no-ahp", "static-ahp"]
DIAGNOSTIC_KEYS = {
    "lam",
    "beta1",
    "beta2",
    "beta3",
    "r30",
    "critic_loss",
    "nav_critic_loss",
    "actor_loss",
    "alpha",
    "entropy",
    "q_nav_mean",
} | {f"{prefix}_{tier}" for prefix in ("W", "size", "td_ema") for tier in "ABCD"}
SAFETY_KEYS = {"safe_critic_loss", "q_safe_mean"}
RANDOM_LENGTH = TaskSpec(id="random-length", env_id="random-length", episodes=12)


def _train_random_length(algorithm: DSAHPSAC, seeds):
    """Member k on its own RandomLengthEnv, seeded with ``seeds[k]``."""
    members_envs = [RandomLengthEnv() for _ in seeds]
    return train_lockstep(members_envs, algorithm, episodes=RANDOM_LENGTH.episodes, seeds=list(seeds))


def _mean_q(algorithm: DSAHPSAC, heads: slice, obs: np.ndarray, samples: int = 64) -> float:
    """Member 0's twin ``heads`` at ``obs``, averaged over both heads and uniform actions."""
    generator = torch.Generator().manual_seed(0)
    obs_batch = torch.as_tensor(np.repeat(obs[None, None], samples, axis=1))  # (1, S, obs_dim)
    actions = torch.rand((1, samples, algorithm.act_dim), generator=generator) * 2.0 - 1.0
    with torch.no_grad():
        q = algorithm.learner.critic(obs_batch, actions)[0, heads]  # (2, S)
    return float(0.5 * (q[0].mean() + q[1].mean()))


# -- tiered sampling into the stacked batch -------------------------------------------------


@pytest.mark.parametrize("importance", [False, True])
def test_tiered_sampling_draws_what_tiered_replay_sample_draws(importance):
    config = small_config(importance_weights=importance, weight_interval=3, batch_size=64)
    algorithm = make_algorithm(RandomLengthEnv(), seeds=(0, 1), config=config)
    fill(algorithm, 300, seed=5, member=1)
    state = algorithm.member_states[1]
    twin = copy.deepcopy(state.replay)
    twin_rng = copy.deepcopy(state.streams.sample_rng)
    for draw in range(7):  # W recomputed at draws 0, 3, 6 (progress moving)
        state.episodes_done = draw
        counts = algorithm._draw(1)
        expected = twin.sample(64, twin_rng, progress=algorithm.progress(1))
        for name in ("obs", "action", "reward", "cost", "next_obs", "terminated"):
            assert torch.equal(getattr(algorithm.batch, name)[1], getattr(expected.batch, name))
        assert np.array_equal(np.repeat(np.arange(4), counts), expected.tiers)
        if importance:
            assert torch.equal(algorithm.batch_weights[1], expected.weights)
        assert state.streams.sample_rng.bit_generator.state == twin_rng.bit_generator.state
        assert (state.replay.draws, state.replay.betas) == (twin.draws, twin.betas)
        assert np.array_equal(state.replay.weights, twin.weights)
    assert not algorithm.batch.obs[0].any()  # member 0's slot untouched


def test_tier_td_emas_by_counts_update_as_by_tiers_bit_for_bit():
    replay = make_tiered_replay(small_config(), obs_dim=3, act_dim=2, safety_urgency=[0.25] * 4)
    twin = copy.deepcopy(replay)
    rng = np.random.default_rng(0)
    for counts in ([32, 0, 0, 0], [5, 0, 20, 7], [0, 9, 0, 23], [1, 1, 1, 29]):
        errors = (rng.normal(size=32) * 10 ** rng.uniform(-3, 3, size=32)).astype(np.float32)
        replay.update_td_errors_by_counts(np.array(counts), errors)
        twin.update_td_errors(np.repeat(np.arange(4), counts), errors)
        assert np.array_equal(replay.td_ema, twin.td_ema)
        assert np.array_equal(replay.td_sampled, twin.td_sampled)


# -- learning on probe envs --------------------------------------------------------------------


@pytest.mark.parametrize("ending", ["truncated", "terminated"])
def test_both_streams_learn_their_known_values(ending):
    gamma = 0.5
    env = ChainEnv(length=5, reward=1.0, cost=0.5, ending=ending)
    algorithm = make_algorithm(env, gamma=gamma, **NO_ENTROPY)
    train(env, algorithm, episodes=100)
    # truncated: Q_nav = 1 / (1 - 0.5) = 2, Q_safe = 0.5 / (1 - 0.5) = 1;
    # terminated: 1 / (1 - 0.5 * 4/5) = 1.667 and 0.833.
    obs = np.zeros(1, np.float32)
    assert _mean_q(algorithm, NAVIGATION_HEADS, obs) == pytest.approx(
        env.expected_q(gamma), abs=0.1
    )
    assert _mean_q(algorithm, SAFETY_HEADS, obs) == pytest.approx(
        env.expected_q(gamma, value=0.5), abs=0.05
    )


def test_safety_stream_has_no_entropy_bonus_but_navigation_does():
    # With alpha fixed at 1 and a flat Q, pi keeps a high entropy: the
    # navigation value carries it, the safety value must not.
    gamma = 0.5
    env = ChainEnv(length=5, reward=0.0, cost=0.5, ending="truncated", act_dim=2)
    algorithm = make_algorithm(
        env, gamma=gamma, autotune_alpha=False, initial_alpha=1.0, lam_min=0.0, lam_max=0.0
    )
    train(env, algorithm, episodes=100)
    obs = torch.zeros((1, 4096, 1))
    with torch.no_grad():
        _, log_prob = algorithm.learner.actor.sample(
            obs, generators=[torch.Generator().manual_seed(1)]
        )
    entropy = -float(log_prob.mean())
    assert entropy > 0.5
    zero = np.zeros(1, np.float32)
    assert _mean_q(algorithm, SAFETY_HEADS, zero) == pytest.approx(1.0, abs=0.06)
    assert _mean_q(algorithm, NAVIGATION_HEADS, zero) == pytest.approx(
        gamma * entropy / (1 - gamma), abs=0.15
    )


def test_no_ds_learns_the_penalised_value_at_the_clipped_multiplier():
    # Cost rate 0.5 > 0.3: a fast multiplier climbs to its clip 1.5 within a few
    # episodes, then Q = (r - 1.5 c) / (1 - gamma) = (1 - 0.75) / 0.5 = 0.5.
    gamma = 0.5
    env = ChainEnv(length=5, reward=1.0, cost=0.5, ending="truncated")
    algorithm = make_algorithm(
        env, gamma=gamma, critic="single-stream-lagrangian", multiplier_lr=1.0,
        multiplier_max=1.5, **NO_ENTROPY
    )
    train(env, algorithm, episodes=100)
    assert algorithm.lam(0) == 1.5 and algorithm.learner.critic.heads == 2
    assert _mean_q(algorithm, NAVIGATION_HEADS, np.zeros(1, np.float32)) == pytest.approx(
        0.5, abs=0.06
    )


# -- smoke and determinism on SafeNav2D ------------------------------------------------------


def _nav2d_run(variant: str, seed: int, **extra):
    env = gym.make("SafeNav2D-v0")
    config = build_config(DSAHPSACConfig, {**variant_overrides(variant), **TINY, **extra})
    algorithm = make_algorithm(
        env, seeds=(seed,), task=dataclasses.replace(TASK, episodes=3), config=config
    )
    result = train(env, algorithm, episodes=3, seed=seed, max_episode_steps=80)
    env.close()
    return algorithm, result


@pytest.mark.parametrize("variant", VARIANTS)
def test_smoke_and_same_seed_bit_identical_on_nav2d(variant):
    algorithm, first = _nav2d_run(variant, seed=3)
    again, second = _nav2d_run(variant, seed=3)
    assert first.episodes == second.episodes
    assert first.diagnostics == second.diagnostics
    assert_states_equal(algorithm.state_dict(), again.state_dict())
    last = first.diagnostics[-1]
    keys = DIAGNOSTIC_KEYS | (set() if variant == "no-ds" else SAFETY_KEYS)
    assert keys <= last.keys()
    assert all(
        math.isfinite(value) for diagnostics in first.diagnostics for value in diagnostics.values()
    )
    assert sum(last[f"W_{tier}"] for tier in "ABCD") == pytest.approx(1.0)
    state = algorithm.member_states[0]
    assert state.gradient_updates == (240 - 60) // 2 + 1
    nonempty = [tier for tier in "ABCD" if state.replay.sizes["ABCD".index(tier)] > 0]
    if variant == "no-ahp":
        assert all(last[f"W_{tier}"] == pytest.approx(1 / len(nonempty)) for tier in nonempty)
    if variant == "static-ahp":
        assert (last["beta1"], last["beta3"]) == pytest.approx((0.6, 0.1))
    if variant == "default":
        assert last["beta1"] < 0.6  # p has moved on
    _, other = _nav2d_run(variant, seed=4)
    assert other.episodes != first.episodes


OTHER_SWITCHES = {
    "importance-weights": {"importance_weights": True},
    "max-aggregation": {"safety_aggregation": "max"},
    "eigenvector": {"ahp_method": "eigenvector"},
    "tanh-linear-actor-fixed-alpha": {
        "activation": "tanh",
        "actor_hidden": (),
        "autotune_alpha": False,
        "initial_alpha": 0.0,
        "safety_aggregation": "mean",
    },
    "gelu-target-entropy": {"activation": "gelu", "critic_hidden": (8, 8), "target_entropy": -0.5},
    "linear-critics-no-ds": {"critic": "single-stream-lagrangian", "critic_hidden": ()},
    "two-gradient-steps-pid-multiplier": {
        "critic": "single-stream-lagrangian",
        "multiplier": "pid",
        "gradient_steps": 2,
    },
    "budget-weight": {"safety_weight": "budget", "multiplier_unit": "step"},
}


@pytest.mark.parametrize("case", list(OTHER_SWITCHES))
def test_smoke_with_other_config_switches(case):
    algorithm, result = _nav2d_run("default", seed=0, **OTHER_SWITCHES[case])
    assert algorithm.member_states[0].gradient_updates > 0
    assert all(math.isfinite(v) for d in result.diagnostics for v in d.values())


def test_the_global_torch_rng_is_never_drawn_from():
    torch.manual_seed(1)
    before = torch.get_rng_state()
    env = TradeoffBanditEnv()
    train(env, make_algorithm(env, seeds=(2,)), episodes=120)
    assert torch.equal(torch.get_rng_state(), before)


# -- the member axis: members never mix -----------------------------------------------------


def _member_parameters(algorithm: DSAHPSAC, k: int) -> list[torch.Tensor]:
    """Member k's slices of every stacked tensor of the learner (weights, targets, alpha)."""
    learner = algorithm.learner
    heads = learner.critic.heads
    actor = [p[k] for p in learner.actor.parameters()]
    critics = [
        p[k * heads : (k + 1) * heads]
        for module in (learner.critic, learner.critic_target)
        for p in module.parameters()
    ]
    return [*actor, *critics, learner.log_alpha[k].detach()]


@pytest.mark.parametrize("variant", ["default", "no-ds"])
def test_no_gradient_crosses_members(variant):
    """Member 1's batch, noise, weights and safety weight changed: members 0 and 2 take,
    bit for bit, the same step; member 1 does not."""
    config = small_config(variant, importance_weights=True)
    algorithm = make_algorithm(RandomLengthEnv(), seeds=(0, 1, 2), config=config)
    for k in range(3):
        fill(algorithm, 100, seed=k, member=k)
    algorithm.gradient_step([0, 1, 2])  # fill the batch, noise and weights once
    twin = copy.deepcopy(algorithm)
    with torch.no_grad():
        twin.batch.obs[1].mul_(-1.5)
        twin.batch.reward[1].add_(3.0)
        twin.batch.cost[1].add_(1.0)
        twin.noise[1].mul_(2.0)
        twin.batch_weights[1].mul_(0.5)
    results = []
    for run in (algorithm, twin):
        lam = torch.tensor([0.1, 0.9 if run is twin else 0.1, 0.1])
        results.append(
            run.learner.gradient_step(
                run.batch, lam=lam, next_noise=run.next_noise, noise=run.noise,
                weights=run.batch_weights,
            )
        )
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


def test_a_member_does_not_depend_on_the_other_members_seeds_or_on_k():
    """Seed 3 alone (K = 1), beside seeds 1, 2 and beside 1, 9 (K = 3): bit for bit the
    same run, though the members finish their budgets at different steps."""
    config = small_config("no-ds")
    runs = {}
    for seeds in ((1, 2, 3), (1, 9, 3), (3,)):
        algorithm = make_algorithm(RandomLengthEnv(), seeds=seeds, config=config)
        runs[seeds] = (algorithm, _train_random_length(algorithm, seeds))
    first, other, alone = runs[(1, 2, 3)], runs[(1, 9, 3)], runs[(3,)]
    assert len({result.total_steps for result in first[1]}) == 3  # finished at different steps
    for mine, theirs, k in ((first, other, 0), (first, other, 2), (first, alone, 2)):
        j = 0 if theirs is alone else k
        assert mine[1][k].episodes == theirs[1][j].episodes
        assert mine[1][k].diagnostics == theirs[1][j].diagnostics
        for a, b in zip(
            mine[0].policy(k).actor.parameters(), theirs[0].policy(j).actor.parameters(),
            strict=True,
        ):
            assert torch.equal(a, b)
        assert_states_equal(
            mine[0].state_dict()["members"][k], theirs[0].state_dict()["members"][j]
        )
    assert first[1][1].episodes != other[1][1].episodes


# -- checkpoints and finished members ------------------------------------------------------


@pytest.mark.parametrize("variant", VARIANTS)
def test_state_dict_round_trip_continues_identically(variant):
    config = small_config(variant, gradient_steps=2, update_every=3, weight_interval=7)
    seeds = [0, 1, 2]
    original = Lockstep.of(
        make_algorithm(RandomLengthEnv(), seeds=seeds, config=config),
        RandomLengthEnv,
        seeds,
        RANDOM_LENGTH.episodes,
    )
    original.run_until_a_member_finishes()  # then save while the others learn on
    original.run(max_steps=5)
    saved = io.BytesIO()
    torch.save(original.algorithm.state_dict(), saved)
    saved.seek(0)
    restored = make_algorithm(RandomLengthEnv(), seeds=(7, 8, 9), config=config)  # other weights
    restored.load_state_dict(torch.load(saved, weights_only=True))
    assert_states_equal(restored.state_dict(), original.algorithm.state_dict())
    resumed = original.resumed_with(restored)
    original.run()
    resumed.run()
    assert original.records == resumed.records
    assert original.diagnostics == resumed.diagnostics
    assert_states_equal(original.algorithm.state_dict(), resumed.algorithm.state_dict())


def test_a_checkpoint_of_other_members_is_refused():
    env = RandomLengthEnv()
    state = make_algorithm(env, seeds=(1, 2), config=small_config()).state_dict()
    with pytest.raises(SuiteError, match="2 members cannot restore 1"):
        make_algorithm(env, seeds=(1,), config=small_config()).load_state_dict(state)


def test_a_finished_members_policy_is_its_final_deterministic_actor():
    seeds = [0, 1, 2]
    algorithm = make_algorithm(RandomLengthEnv(), seeds=seeds, config=small_config())
    loop = Lockstep.of(algorithm, RandomLengthEnv, seeds, RANDOM_LENGTH.episodes)
    with pytest.raises(SuiteError, match="has not finished"):
        algorithm.policy(0)
    k = loop.run_until_a_member_finishes()
    at_finish = algorithm.learner.actor.member_actor(k)
    loop.run()  # the others learn on; the finished slot goes on computing
    assert not all(
        torch.equal(a, b)
        for a, b in zip(algorithm.learner.actor.member_actor(k).parameters(), at_finish.parameters())
    )
    policy = algorithm.policy(k)
    assert all(torch.equal(a, b) for a, b in zip(policy.actor.parameters(), at_finish.parameters()))
    obs_rng = np.random.default_rng(1)
    for _ in range(5):
        obs = obs_rng.uniform(-1, 1, 3).astype(np.float32)
        with torch.no_grad():
            expected = at_finish.deterministic(torch.as_tensor(obs[None]))[0].numpy()
        assert np.array_equal(policy.act(obs, deterministic=True), expected)  # the unit box
    with pytest.raises(SuiteError, match="deterministically"):
        policy.act(obs)
    with pytest.raises(SuiteError, match="does not learn"):
        policy.observe(None, [])


# -- the protocol's edges -------------------------------------------------------------------


def test_update_reports_every_member_and_learns_only_when_due():
    config = small_config()
    algorithm = make_algorithm(RandomLengthEnv(), seeds=(0, 1), config=config)
    assert isinstance(algorithm, SeedBatchedAlgorithm) and algorithm.members == 2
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
    assert [state.gradient_updates for state in algorithm.member_states] == [1, 1]
    assert algorithm.update([0, 1]) == [{}, {}]  # nothing new observed: nothing due
    algorithm.finish(1)
    assert algorithm.update([0]) == [{}, {}]  # none due until the next update_every


def test_registered_variants_construct_and_learn():
    zero = np.zeros(3, dtype=np.float32)
    for variant in ALGORITHMS.get("ds-ahp-sac").variant_names():
        config = small_config(variant, warmup_steps=32)
        algorithm = make_algorithm(RandomLengthEnv(), seeds=(0, 1), config=config)
        for _ in range(32):
            for k in (0, 1):
                algorithm.observe(k, Transition(zero, zero[:2], 0.0, 0.1, zero, False, False), [])
        reports = algorithm.update([0, 1])
        assert all(reports) and reports[0]["lam"] == pytest.approx(
            0.0 if variant == "no-ds" else config.lam_min
        )


def test_bad_input_is_refused():
    env = RandomLengthEnv()
    with pytest.raises(SuiteError, match="tier_capacity"):
        make_algorithm(env, seeds=(0, 1), config=small_config(tier_capacity=16))
    with pytest.raises(SuiteError, match="at least one member"):
        make_algorithm(env, seeds=(), config=small_config())
    with pytest.raises(SuiteError, match="at least one member"):
        DSAHPSACLearner(obs_dim=3, act_dim=2, config=small_config(), network_seeds=[])
    with pytest.raises(SuiteError, match="Box observation space"):
        DSAHPSAC(
            observation_space=gym.spaces.Discrete(3),
            action_space=env.action_space,
            task=TASK,
            config=small_config(),
            rngs=[np.random.default_rng(0)],
        )


# -- config and registration ----------------------------------------------------------------------


def test_registered_variants_are_config_overrides():
    entry = ALGORITHMS.get("ds-ahp-sac")
    assert entry.variant_names() == [
        "default", "budget", "budget-pid", "lam-max-0.3", "lam-max-0.5", "lam-max-0.9",
        "matrix-mild", "matrix-strong", "no-ahp", "no-ds", "static-ahp",
    ]
    assert build_config(DSAHPSACConfig, entry.variant_overrides("budget")).has_multiplier
    assert build_config(DSAHPSACConfig, entry.variant_overrides("lam-max-0.3")).lam_max == 0.3
    assert (
        build_config(DSAHPSACConfig, entry.variant_overrides("no-ds")).critic
        == "single-stream-lagrangian"
    )
    assert (
        build_config(DSAHPSACConfig, entry.variant_overrides("no-ahp")).replay_weighting
        == "uniform-tiers"
    )
    assert (
        build_config(DSAHPSACConfig, entry.variant_overrides("static-ahp")).static_criteria is True
    )
    assert entry.load() is DSAHPSAC and entry.batched and DSAHPSAC.Config is DSAHPSACConfig


def test_matrix_variants_keep_the_ordering_and_are_consistent():
    """The `matrix` protocol's judgements: SPEC's tier ordering D > C > A > B, CR < 0.1
    (the config refuses worse), one milder and one stronger than SPEC's A_u1."""
    entry = ALGORITHMS.get("ds-ahp-sac")
    weights = {}
    for variant in ("matrix-mild", "default", "matrix-strong"):
        config = build_config(DSAHPSACConfig, entry.variant_overrides(variant))
        result = ahp_weights(config.comparison_matrix)
        assert result.cr < 0.1
        assert list(np.argsort(-result.weights)) == [3, 2, 0, 1]  # D, C, A, B
        weights[variant] = result.weights
    assert weights["matrix-mild"][3] < weights["default"][3] < weights["matrix-strong"][3]


def test_config_refuses_bad_matrices_with_the_cr():
    circular = [[1, 9, 1 / 9, 1], [1 / 9, 1, 9, 1], [9, 1 / 9, 1, 1], [1, 1, 1, 1]]
    with pytest.raises(ConfigError, match=r"too inconsistent: CR = \d+\.\d+ >= 0\.1"):
        build_config(DSAHPSACConfig, {"comparison_matrix": circular})
    with pytest.raises(ConfigError, match="not reciprocal.*CR is"):
        DSAHPSACConfig(comparison_matrix=((1, 3, 1, 1), (1, 1, 1, 1), (1, 1, 1, 1), (1, 1, 1, 1)))
    with pytest.raises(ConfigError, match="4 x 4"):
        build_config(DSAHPSACConfig, {"comparison_matrix": [[1, 2], [0.5, 1]]})


def test_config_accepts_a_matrix_from_the_command_line():
    text = "[[1, 2, 0.25, 0.1666667], [0.5, 1, 0.1666667, 0.125], [4, 6, 1, 0.5], [6, 8, 2, 1]]"
    config = build_config(DSAHPSACConfig, {"comparison_matrix": text})
    assert config.comparison_matrix[0] == (1.0, 2.0, 0.25, 0.1666667)
    assert isinstance(config.comparison_matrix, tuple) and hash(config)


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"safety_aggregation": "median"}, "safety_aggregation must be one of min, mean, max"),
        ({"critic": "triple"}, "critic must be one of"),
        ({"replay_weighting": "prioritised"}, "replay_weighting must be one of"),
        ({"multiplier_unit": "sometimes"}, "multiplier_unit must be one of"),
        ({"safety_weight": "sometimes"}, "safety_weight must be one of"),
        ({"gamma": 1.0}, "gamma must be in"),  # SAC's rules
        ({"tier_capacity": 0}, "tier_capacity must be at least 1"),
        ({"multiplier_init": 200.0}, "multiplier_init <= multiplier_max"),
        ({"reward_percentile": 130.0}, "reward_percentile"),
        ({"ahp_method": "mode"}, "unknown AHP method"),
        ({"lambda_max": 0.5}, "unknown config key"),
    ],
)
def test_config_validation(overrides, message):
    with pytest.raises(ConfigError, match=message):
        build_config(DSAHPSACConfig, overrides)


def test_config_is_frozen_and_defaults_are_the_spec():
    config = DSAHPSACConfig()
    with pytest.raises(dataclasses.FrozenInstanceError):
        config.lam_max = 0.5  # type: ignore[misc]
    assert (config.lam_min, config.lam_max, config.safety_aggregation) == (0.1, 0.7, "min")
    assert (config.tier_capacity, config.reward_window, config.weight_interval) == (
        250_000,
        2000,
        100,
    )
    assert (config.multiplier_lr, config.multiplier_max) == (0.002, 100)
    assert config.importance_weights is False and config.critic == "dual-stream"
    assert config.safety_weight == "curriculum" and not config.has_multiplier

