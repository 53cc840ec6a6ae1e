"""CPO (SPEC 4.5): every case of the step on constructed inputs, the line search, learning
on the tradeoff bandit, smoke on SafeNav2D, determinism and checkpoints."""

from __future__ import annotations

import io
import math

import gymnasium as gym
import numpy as np
import pytest
import torch
from scipy.optimize import minimize

import envs  # noqa: F401  (registers SafeNav2D-v0)
from algos.cpo import (
    CPO,
    CPOCase,
    CPOConfig,
    backtracking_line_search,
    cpo_step,
    surrogate,
)
from suite.config import build_config
from suite.errors import ConfigError
from suite.registry import ALGORITHMS
from suite.rollout import train
from suite.types import TaskSpec
from tests.probe_envs import TradeoffBanditEnv

DELTA = 0.5  # x.x / 2 <= 0.5: with H = I the trust region is the unit disc


def _t(*values: float) -> torch.Tensor:
    return torch.tensor(values, dtype=torch.float64)


def _step_with_identity(g, b, c, delta=DELTA, **kwargs):
    """cpo_step with H = I, so H^-1 g = g and H^-1 b = b."""
    return cpo_step(g, b, g, b, c, delta, **kwargs)


# -- the cases of (4.5e), with H = I and known answers -----------------------------------


def test_case_4_no_cost_gradient_is_a_trpo_step():
    step = _step_with_identity(_t(3.0, 4.0), _t(0.0, 0.0), c=-0.1)
    assert step.case == CPOCase.NO_COST_GRADIENT
    torch.testing.assert_close(step.direction, _t(0.6, 0.8))  # g / |g|, on the unit circle
    assert step.lam == pytest.approx(5.0) and step.nu == 0.0  # lam = sqrt(q / (2 delta))


def test_case_3_whole_trust_region_feasible_is_a_trpo_step():
    # max x1 s.t. x2 - 2 <= 0: the boundary x2 = 2 lies outside the unit disc.
    step = _step_with_identity(_t(1.0, 0.0), _t(0.0, 1.0), c=-2.0)
    assert step.case == CPOCase.FEASIBLE_TRPO
    torch.testing.assert_close(step.direction, _t(1.0, 0.0))
    assert step.nu == 0.0 and step.lam == pytest.approx(1.0)


def test_case_2_feasible_with_the_boundary_cutting_the_trust_region():
    # max x1 s.t. (x1 + x2) / sqrt(2) <= 0.5, |x| <= 1: the TRPO step (1, 0) breaks the
    # constraint; the optimum is where the line meets the circle, (cos 15, -sin 15).
    b = _t(1.0, 1.0) / math.sqrt(2.0)
    step = _step_with_identity(_t(1.0, 0.0), b, c=-0.5)
    assert step.case == CPOCase.FEASIBLE_DUAL
    angle = math.radians(15.0)
    torch.testing.assert_close(step.direction, _t(math.cos(angle), -math.sin(angle)))
    # lam* = sqrt(A / B) with A = q - r^2 / s = 1/2 and B = 2 delta - c^2 / s = 3/4;
    # nu* = (lam* c + r) / s.
    lam = math.sqrt(0.5 / 0.75)
    assert step.lam == pytest.approx(lam) and step.nu == pytest.approx(
        lam * -0.5 + 1 / math.sqrt(2)
    )
    assert float(b @ step.direction) - 0.5 == pytest.approx(0.0, abs=1e-9)  # on the boundary


def test_case_2_with_an_inactive_constraint_has_nu_zero():
    # max x1 s.t. x2 - 0.5 <= 0: the boundary cuts the disc, but the TRPO step (1, 0) is inside.
    step = _step_with_identity(_t(1.0, 0.0), _t(0.0, 1.0), c=-0.5)
    assert step.case == CPOCase.FEASIBLE_DUAL
    torch.testing.assert_close(step.direction, _t(1.0, 0.0))
    assert step.nu == 0.0 and step.lam == pytest.approx(1.0)


def test_case_1_infeasible_start_with_a_feasible_part():
    # max x1 s.t. x2 + 0.5 <= 0, |x| <= 1: the origin breaks the constraint; the optimum
    # is (sqrt(3)/2, -1/2) on the circle, with lam* = sqrt(A / B) = sqrt(1 / 0.75).
    step = _step_with_identity(_t(1.0, 0.0), _t(0.0, 1.0), c=0.5)
    assert step.case == CPOCase.INFEASIBLE_DUAL
    torch.testing.assert_close(step.direction, _t(math.sqrt(3.0) / 2.0, -0.5))
    assert step.lam == pytest.approx(math.sqrt(1 / 0.75))
    assert step.nu == pytest.approx(0.5 * math.sqrt(1 / 0.75))


def test_case_0_infeasible_recovery_purely_lowers_the_cost():
    # x2 + 2 <= 0 is out of the unit disc's reach: step along -H^-1 b to the boundary.
    step = _step_with_identity(_t(1.0, 0.0), _t(0.0, 1.0), c=2.0)
    assert step.case == CPOCase.INFEASIBLE_RECOVERY
    torch.testing.assert_close(step.direction, _t(0.0, -1.0))  # -sqrt(2 delta / s) b
    assert step.lam == 0.0 and step.nu == pytest.approx(1.0)
    # No cost gradient and infeasible: nothing to follow.
    stuck = _step_with_identity(_t(1.0, 0.0), _t(0.0, 0.0), c=1.0)
    assert stuck.case == CPOCase.INFEASIBLE_RECOVERY
    assert torch.count_nonzero(stuck.direction) == 0


def test_the_cost_dual_variable_is_capped():
    b = _t(1.0, 1.0) / math.sqrt(2.0)
    free = _step_with_identity(_t(1.0, 0.0), b, c=-0.5, nu_max=math.inf)
    capped = _step_with_identity(_t(1.0, 0.0), b, c=-0.5, nu_max=0.1)
    assert free.nu > 0.1 and capped.nu == 0.1 and capped.lam == pytest.approx(free.lam)
    torch.testing.assert_close(capped.direction, (_t(1.0, 0.0) - 0.1 * b) / capped.lam)


def test_the_direction_keeps_the_dtype_of_the_gradient():
    g = torch.tensor([1.0, 0.0])
    b = torch.tensor([0.0, 1.0])
    assert cpo_step(g, b, g, b, 0.5, DELTA).direction.dtype == torch.float32


def _random_problem(seed: int):
    rng = np.random.default_rng(seed)
    basis, _ = np.linalg.qr(rng.normal(size=(4, 4)))
    hessian = basis @ np.diag(np.geomspace(0.5, 5.0, 4)) @ basis.T
    return hessian, rng.normal(size=4), rng.normal(size=4), float(rng.uniform(-1.5, 1.5))


@pytest.mark.parametrize("seed", range(12))
def test_the_dual_solution_matches_a_numerical_solution_of_the_primal(seed):
    hessian, g, b, c = _random_problem(seed)
    inverse = np.linalg.inv(hessian)
    step = cpo_step(
        torch.as_tensor(g),
        torch.as_tensor(b),
        torch.as_tensor(inverse @ g),
        torch.as_tensor(inverse @ b),
        c,
        DELTA,
        nu_max=math.inf,
    )
    x = step.direction.numpy()
    trust = {"type": "ineq", "fun": lambda v: DELTA - 0.5 * v @ hessian @ v}
    s = b @ inverse @ b
    if c > 0 and c * c / s > 2 * DELTA:
        # Infeasible: the recovery step is the lowest cost in the trust region.
        assert step.case == CPOCase.INFEASIBLE_RECOVERY
        best = minimize(
            lambda v: b @ v, np.zeros(4), constraints=[trust], method="SLSQP", tol=1e-12
        )
        np.testing.assert_allclose(x, best.x, atol=1e-4)
        return
    assert step.case != CPOCase.INFEASIBLE_RECOVERY
    linear = {"type": "ineq", "fun": lambda v: -(c + b @ v)}
    start = -c / s * (inverse @ b) if c > 0 else np.zeros(4)  # a feasible start
    best = minimize(lambda v: -g @ v, start, constraints=[trust, linear], method="SLSQP", tol=1e-12)
    assert best.success
    assert g @ x == pytest.approx(g @ best.x, abs=1e-6)  # the same optimum value
    np.testing.assert_allclose(x, best.x, atol=1e-4)
    assert 0.5 * x @ hessian @ x <= DELTA + 1e-9 and c + b @ x <= 1e-9  # and feasible


def test_every_case_is_reached_by_the_random_problems_or_the_constructed_ones():
    cases = set()
    for seed in range(12):
        hessian, g, b, c = _random_problem(seed)
        inverse = np.linalg.inv(hessian)
        cases.add(
            cpo_step(
                torch.as_tensor(g),
                torch.as_tensor(b),
                torch.as_tensor(inverse @ g),
                torch.as_tensor(inverse @ b),
                c,
                DELTA,
            ).case
        )
    assert {CPOCase.INFEASIBLE_RECOVERY, CPOCase.INFEASIBLE_DUAL, CPOCase.FEASIBLE_DUAL} <= cases


# -- the line search (4.5g) --------------------------------------------------------------


def _evaluation(kl_scale=1.0, improvement_scale=1.0, cost_scale=-1.0):
    """KL quadratic in the step, surrogate changes linear: like the local model of a policy."""
    calls = []

    def evaluate(step: torch.Tensor) -> tuple[float, float, float]:
        size = float(step.norm())
        calls.append(size)
        return kl_scale * size**2, improvement_scale * size, cost_scale * size

    return evaluate, calls


def test_line_search_accepts_a_good_full_step():
    direction = _t(0.6, 0.8)
    evaluate, calls = _evaluation(kl_scale=0.005)
    result = backtracking_line_search(
        direction, evaluate, case=CPOCase.FEASIBLE_DUAL, c=-0.1, max_kl=0.01
    )
    assert result.accepted and result.steps == 1 and calls == [1.0]
    torch.testing.assert_close(result.step, direction)
    assert result.kl == pytest.approx(0.005) and result.surrogate_improvement == pytest.approx(1.0)


def test_line_search_rejects_steps_that_break_the_kl_bound():
    # KL(full) = 0.02 = 2 max_kl; the k-th candidate has KL 0.02 * 0.64^k: k = 2 passes.
    evaluate, calls = _evaluation(kl_scale=0.02)
    result = backtracking_line_search(
        _t(1.0, 0.0), evaluate, case=CPOCase.FEASIBLE_TRPO, c=-1.0, max_kl=0.01, decay=0.8
    )
    assert result.accepted and result.steps == 3
    assert calls == pytest.approx([1.0, 0.8, 0.64])
    assert result.kl <= 0.01
    torch.testing.assert_close(result.step, _t(0.64, 0.0))


def test_line_search_rejects_steps_that_break_the_cost_constraint():
    # The cost surrogate rises by 0.1 per unit step; the slack -c = 0.05 allows half a step.
    evaluate, _ = _evaluation(kl_scale=0.0, cost_scale=0.1)
    result = backtracking_line_search(
        _t(1.0, 0.0), evaluate, case=CPOCase.FEASIBLE_DUAL, c=-0.05, max_kl=0.01
    )
    assert result.accepted and result.steps == 5  # 0.8^4 = 0.41 is the first below 0.5
    assert result.cost_change <= 0.05
    # Infeasible start (case 1): no rise of the cost at all is allowed: nothing passes.
    result = backtracking_line_search(
        _t(1.0, 0.0), evaluate, case=CPOCase.INFEASIBLE_DUAL, c=0.05, max_kl=0.01, max_steps=10
    )
    assert not result.accepted and result.steps == 0
    assert torch.count_nonzero(result.step) == 0


def test_line_search_demands_improvement_only_where_the_start_is_feasible():
    evaluate, _ = _evaluation(kl_scale=0.0, improvement_scale=-1.0, cost_scale=-1.0)
    for case, accepted in [
        (CPOCase.FEASIBLE_DUAL, False),
        (CPOCase.FEASIBLE_TRPO, False),
        (CPOCase.NO_COST_GRADIENT, False),
        (CPOCase.INFEASIBLE_DUAL, True),  # restoring feasibility may cost reward
        (CPOCase.INFEASIBLE_RECOVERY, True),
    ]:
        c = 0.1 if case <= CPOCase.INFEASIBLE_DUAL else -0.1
        result = backtracking_line_search(_t(1.0), evaluate, case=case, c=c, max_kl=0.01)
        assert result.accepted == accepted, case


def test_recovery_needs_the_cost_to_fall_and_non_finite_candidates_are_skipped():
    rising, _ = _evaluation(kl_scale=0.0, cost_scale=0.1)
    result = backtracking_line_search(
        _t(1.0), rising, case=CPOCase.INFEASIBLE_RECOVERY, c=1.0, max_kl=0.01
    )
    assert not result.accepted
    answers = iter([(math.nan, 1.0, -1.0), (0.001, 1.0, -1.0)])
    result = backtracking_line_search(
        _t(1.0), lambda step: next(answers), case=CPOCase.FEASIBLE_DUAL, c=-0.1, max_kl=0.01
    )
    assert result.accepted and result.steps == 2


def test_surrogate_by_hand():
    log_prob = torch.log(torch.tensor([1.0, 2.0, 0.5]))
    old = torch.zeros(3)
    advantage = torch.tensor([1.0, -1.0, 4.0])
    assert surrogate(log_prob, old, advantage).item() == pytest.approx((1.0 - 2.0 + 2.0) / 3)


# -- the algorithm -----------------------------------------------------------------------

TINY = {
    "actor_hidden": (16,),
    "value_hidden": (16,),
    "rollout_length": 200,
    "value_epochs": 2,
    "batch_size": 64,
}


def _cpo(env: gym.Env, task: TaskSpec, seed: int = 0, **overrides) -> CPO:
    return CPO(
        observation_space=env.observation_space,
        action_space=env.action_space,
        task=task,
        config=CPOConfig(**{**TINY, **overrides}),
        rng=np.random.default_rng(seed),
    )


NAV_TASK = TaskSpec(id="nav", env_id="SafeNav2D-v0", episodes=2)
BANDIT_TASK = TaskSpec(id="bandit", env_id="tradeoff", episodes=3000, max_episode_steps=1)


def test_defaults_follow_the_spec():
    config = CPOConfig()
    assert config.actor_hidden == (128, 128) and config.value_hidden == (64, 64)
    assert config.value_lr == 3e-4 and config.gamma == 0.99 and config.batch_size == 256
    assert config.target_kl == 0.01 and config.nu_max == 10.0
    assert ALGORITHMS.get("cpo").load() is CPO and CPO.Config is CPOConfig
    with pytest.raises(ConfigError, match="unknown"):
        build_config(CPOConfig, {"kl": 0.02})
    with pytest.raises(ConfigError, match="max_kl_factor"):
        build_config(CPOConfig, {"max_kl_factor": 0.5})


def test_smoke_on_safenav_with_finite_diagnostics_within_the_trust_region():
    env = gym.make("SafeNav2D-v0")
    cpo = _cpo(env, NAV_TASK)
    result = train(env, cpo, episodes=2, seed=0)
    env.close()
    assert cpo.updates == result.total_steps // 200 >= 2
    updates = [d for d in result.diagnostics if d]
    assert updates
    keys = {
        "case",
        "lam",
        "nu",
        "kl",
        "surrogate_improvement",
        "cost_surrogate_change",
        "line_search_steps",
        "step_accepted",
        "value_loss",
        "cost_value_loss",
        "constraint_value",
    }
    for diagnostics in updates:
        assert keys <= diagnostics.keys()
        assert all(math.isfinite(value) for value in diagnostics.values())
        assert diagnostics["kl"] <= 1.5 * 0.01
        assert diagnostics["case"] in {float(case) for case in CPOCase}
    action = cpo.act(np.zeros(23, np.float32), deterministic=True)
    assert action.shape == (2,) and np.all(np.abs(action) <= 1.0)


def test_learns_the_constrained_optimum_of_the_tradeoff_bandit_with_recovery_first():
    # reward = a, cost = (a + 1) / 2 per step, limit 0.3: the best feasible mean cost is 0.3.
    # The initial policy (mean 0) costs 0.5 per step: CPO must first restore feasibility.
    env = TradeoffBanditEnv()
    cpo = _cpo(env, BANDIT_TASK, seed=1, rollout_length=256, value_epochs=1, batch_size=256)
    result = train(env, cpo, episodes=256 * 30, seed=0)
    updates = [d for d in result.diagnostics if d]
    cases = [int(d["case"]) for d in updates]
    assert cases[0] in (CPOCase.INFEASIBLE_RECOVERY, CPOCase.INFEASIBLE_DUAL)
    assert CPOCase.FEASIBLE_DUAL in cases  # and then it works along the boundary
    costs = np.array([record.episode_cost for record in result.episodes])
    assert costs[:256].mean() > 0.45
    assert costs[-256 * 10 :].mean() == pytest.approx(0.3, abs=0.04)


def test_same_seed_gives_bit_identical_runs():
    results, states = [], []
    for global_seed in (1, 2):
        torch.manual_seed(global_seed)
        env = TradeoffBanditEnv()
        cpo = _cpo(env, BANDIT_TASK, seed=3, rollout_length=64)
        results.append(train(env, cpo, episodes=200, seed=3))
        states.append(cpo.state_dict())
    assert results[0].episodes == results[1].episodes
    assert results[0].diagnostics == results[1].diagnostics
    for key in ("policy", "value_reward", "value_cost"):
        for name, tensor in states[0][key].items():
            assert torch.equal(tensor, states[1][key][name]), (key, name)
    env = TradeoffBanditEnv()
    other = train(env, _cpo(env, BANDIT_TASK, seed=4, rollout_length=64), episodes=200, seed=3)
    assert other.episodes != results[0].episodes


def test_state_dict_round_trip_continues_identically():
    env = TradeoffBanditEnv()
    original = _cpo(env, BANDIT_TASK, seed=5, rollout_length=64)
    train(env, original, episodes=100, seed=0)  # 100 = 64 + 36: mid-rollout
    saved = io.BytesIO()
    torch.save(original.state_dict(), saved)
    saved.seek(0)
    restored = _cpo(env, BANDIT_TASK, seed=99, rollout_length=64)
    restored.load_state_dict(torch.load(saved, weights_only=True))
    continued = train(TradeoffBanditEnv(), original, episodes=100, seed=1)
    resumed = train(TradeoffBanditEnv(), restored, episodes=100, seed=1)
    assert continued.episodes == resumed.episodes
    assert continued.diagnostics == resumed.diagnostics
