"""DS-AHP-SAC's safety weight and sampling schedules (SPEC 4.2): lambda_t (4.2g) and the
criteria weights (4.2h) over progress, and the Lagrange multiplier of no-ds and of the
budget variant."""

from __future__ import annotations

import dataclasses
import math

import pytest

from algos.common.lagrange import LagrangeMultiplier, lagrange_update
from algos.common.schedules import (
    beta_weights,
    check_beta_schedule,
    curriculum_lambda,
    progress,
)
from algos.ds_ahp_sac import DSAHPSACConfig
from suite.config import build_config
from suite.errors import ConfigError
from tests.algos.ds_ahp_sac_setup import (
    TASK,
    make_algorithm,
    train,
)
from tests.probe_envs import ChainEnv

# -- schedules (4.2g, 4.2h) ---------------------------------------------------------------


@pytest.mark.parametrize(
    ("p", "lam", "betas"),
    [
        (0.0, 0.1, (0.6, 0.3, 0.1)),  # start
        (0.2, 0.1, (0.52, 0.34, 0.14)),  # T1: the ramp starts
        (0.4, 0.4, (0.44, 0.38, 0.18)),  # half-way up the ramp
        (0.6, 0.7, (0.36, 0.42, 0.22)),  # T2: lam_max reached
        (0.8, 0.7, (0.28, 0.46, 0.26)),
        (1.0, 0.7, (0.2, 0.5, 0.3)),  # T
    ],
)
def test_lambda_and_beta_schedules(p, lam, betas):
    config = DSAHPSACConfig()
    assert curriculum_lambda(
        p,
        lam_min=config.lam_min,
        lam_max=config.lam_max,
        ramp_start=config.lam_ramp_start,
        ramp_end=config.lam_ramp_end,
    ) == pytest.approx(lam)
    got = beta_weights(
        p,
        beta1_initial=config.beta1_initial,
        beta1_final=config.beta1_final,
        beta3_initial=config.beta3_initial,
        beta3_final=config.beta3_final,
    )
    assert got == pytest.approx(betas) and sum(got) == pytest.approx(1.0)

    # The same through the algorithm: p = a member's episodes completed / task.episodes.
    algorithm = make_algorithm(ChainEnv(), seeds=(0, 1), task=dataclasses.replace(TASK, episodes=500))
    algorithm.member_states[1].episodes_done = round(p * 500)
    assert algorithm.progress(1) == pytest.approx(p) and algorithm.progress(0) == 0.0
    assert algorithm.lam(1) == pytest.approx(lam)
    assert algorithm.member_states[1].replay.betas_at(algorithm.progress(1)) == pytest.approx(betas)


def test_progress_counts_finished_episodes_and_is_clamped():
    assert progress(0, 10) == 0.0 and progress(5, 10) == 0.5 and progress(15, 10) == 1.0
    with pytest.raises(ValueError):
        progress(1, 0)
    env = ChainEnv(length=5)
    algorithm = make_algorithm(env, task=dataclasses.replace(TASK, episodes=4), warmup_steps=10_000)
    train(env, algorithm, episodes=6)
    assert algorithm.member_states[0].episodes_done == 6 and algorithm.progress(0) == 1.0
    assert algorithm.lam(0) == 0.7


def test_curriculum_step_and_validation():
    assert curriculum_lambda(0.49, lam_min=0.1, lam_max=0.9, ramp_start=0.5, ramp_end=0.5) == 0.1
    assert curriculum_lambda(0.5, lam_min=0.1, lam_max=0.9, ramp_start=0.5, ramp_end=0.5) == 0.9
    with pytest.raises(ConfigError, match="lam_ramp_start <= lam_ramp_end"):
        build_config(DSAHPSACConfig, {"lam_ramp_start": 0.7, "lam_ramp_end": 0.6})
    with pytest.raises(ConfigError, match="lam_min <= lam_max"):
        build_config(DSAHPSACConfig, {"lam_min": 0.8, "lam_max": 0.7})


def test_beta_schedule_validation():
    check_beta_schedule(beta1_initial=0.6, beta1_final=0.2, beta3_initial=0.4, beta3_final=0.3)
    with pytest.raises(ConfigError, match=r"beta2 = -0\.1 at p = 0"):
        build_config(DSAHPSACConfig, {"beta1_initial": 0.8, "beta3_initial": 0.3})
    with pytest.raises(ConfigError, match=r"beta3 = 1\.1 at p = 1"):
        build_config(DSAHPSACConfig, {"beta1_final": 0.0, "beta3_final": 1.1})
    with pytest.raises(ConfigError, match=r"beta1 = -0\.1 at p = 1"):
        build_config(DSAHPSACConfig, {"beta1_final": -0.1})


# -- the Lagrange multiplier (SPEC 4.3, used by no-ds) --------------------------------------


def test_lagrange_multiplier_ascends_on_violation_and_is_clipped():
    assert lagrange_update(0.5, 0.5, 0.3, lr=0.01, lower=0.0, upper=1.5) == pytest.approx(0.502)
    assert lagrange_update(0.5, 0.1, 0.3, lr=0.01, lower=0.0, upper=1.5) == pytest.approx(0.498)
    multiplier = LagrangeMultiplier(cost_limit=0.3, initial_value=0.0, lr=0.5, upper=1.5)
    assert multiplier.update(0.0) == 0.0  # clipped at 0
    for _ in range(10):
        multiplier.update(1.0)  # + 0.35 each, clipped at 1.5
    assert multiplier.value == 1.5 and multiplier.updates == 11
    other = LagrangeMultiplier(cost_limit=0.3)
    other.load_state_dict(multiplier.state_dict())
    assert other.value == 1.5 and other.updates == 11
    with pytest.raises(ValueError):
        LagrangeMultiplier(cost_limit=0.3, initial_value=2.0, upper=1.5)
    with pytest.raises(ValueError):
        multiplier.update(math.nan)


def test_no_ds_steps_the_multiplier_on_each_finished_episodes_cost_against_its_budget():
    env = ChainEnv(length=5, reward=0.0, cost=0.5)
    algorithm = make_algorithm(
        env, critic="single-stream-lagrangian", warmup_steps=10_000, multiplier_lr=0.01
    )
    train(env, algorithm, episodes=3)
    # Three episodes of cost 2.5 against the budget 0.30 x 5 = 1.5, lr 0.01, from 0.
    multiplier = algorithm.member_states[0].multiplier
    assert multiplier.updates == 3
    assert algorithm.lam(0) == pytest.approx(3 * 0.01 * (2.5 - 1.5))
    assert algorithm.lam(0) == multiplier.value


def test_budget_variant_weighs_safety_by_the_larger_of_curriculum_and_multiplier():
    # Episodes of 5 steps at cost 0.5 (2.5 each) against a budget of 0.5: the multiplier
    # climbs 0.02 per episode at lr 0.01; lambda_t starts at lam_min 0.1.
    env = ChainEnv(length=5, reward=0.0, cost=0.5)
    task = TASK.with_episode_budget(0.5)
    algorithm = make_algorithm(
        env, task=task, safety_weight="budget", warmup_steps=10_000, multiplier_lr=0.01
    )
    train(env, algorithm, episodes=3)
    multiplier = algorithm.member_states[0].multiplier
    assert multiplier.value == pytest.approx(3 * 0.01 * 2.0)
    assert algorithm.lam(0) == algorithm.curriculum_lam(algorithm.progress(0)) == 0.1
    train(env, algorithm, episodes=10)
    assert multiplier.value == pytest.approx(13 * 0.02) and algorithm.lam(0) == multiplier.value
    assert algorithm.learner.critic.heads == 4  # both streams stay
    with pytest.raises(ConfigError, match="needs critic='dual-stream'"):
        build_config(
            DSAHPSACConfig, {"safety_weight": "budget", "critic": "single-stream-lagrangian"}
        )


