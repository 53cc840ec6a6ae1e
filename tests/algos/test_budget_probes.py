"""Every constrained method under a per-episode budget that binds, on a problem whose
constrained optimum is known (SPEC 4.7).

The tradeoff bandit (tests/probe_envs.py): one-step episodes, reward a, cost
(a + 1) / 2. Unconstrained, a = 1 costs 1; under the per-episode budget
d = 0.3 the optimum spends exactly 0.3 (a = -0.4) with multiplier lam* = 2,
the reward given up per unit of cost. Each method starts infeasible (its
initial mean action 0 costs 0.5) and must end, over the last fifth of its
episodes, with a mean episode cost near d and its multiplier near lam*.

SAC-family methods maximise reward plus entropy: the entropy bonus pulls the
mean action towards 0 (the widest squashed Gaussian), so holding the cost at
d takes a multiplier above 2; for them lam is checked to lie in [2, 4]. CPO
has no multiplier of the budget (its dual variable nu belongs to one
trust-region step), so only its cost is checked. The multiplier learning
rates are raised where the defaults would need more episodes than a test
affords; the forms and units are the defaults'.
"""

from __future__ import annotations

import numpy as np
import pytest

from algos.cpo import CPO, CPOConfig
from algos.cvpo import CVPO, CVPOConfig
from algos.ds_ahp_sac import DSAHPSAC, DSAHPSACConfig
from algos.ppo_lag import PPOLagConfig, PPOLagrangian
from algos.sac_lag import SACLagrangian, SACLagrangianConfig, SACLagrangianSingleConfig
from suite.batched import train_lockstep
from suite.config import build_config
from suite.rollout import train
from suite.types import TaskSpec
from tests.probe_envs import TradeoffBanditEnv
from tests.tiny import FAST_SAC

BUDGET = 0.3
OPTIMAL_LAM = 2.0
SAC_FAMILY = FAST_SAC
SMALL_OFF_POLICY = {key: value for key, value in FAST_SAC.items() if key != "alpha_lr"}
ENTROPY_LAM = (2.0, 4.0)  # lam's range where an entropy bonus is maximised too

# id: (class, config class, settings, episodes, cost tolerance, lam range or None)
PROBES = {
    "sac-lag": (
        SACLagrangian, SACLagrangianConfig,
        {**SAC_FAMILY, "buffer_capacity": 5000, "multiplier_lr": 0.05}, 500, 0.05, ENTROPY_LAM,
    ),
    "sac-lag/pid": (
        SACLagrangian, SACLagrangianConfig,
        {**SAC_FAMILY, "buffer_capacity": 5000, "multiplier": "pid", "pid_kp": 1.0,
         "pid_ki": 0.05},
        800, 0.06, ENTROPY_LAM,
    ),
    "sac-lag-single": (
        SACLagrangian, SACLagrangianSingleConfig,
        {**SAC_FAMILY, "buffer_capacity": 5000, "multiplier_lr": 0.05}, 500, 0.05, ENTROPY_LAM,
    ),
    "ds-ahp-sac/budget": (
        DSAHPSAC, DSAHPSACConfig,
        {**SAC_FAMILY, "tier_capacity": 5000, "reward_window": 200, "safety_weight": "budget",
         "multiplier_lr": 0.05},
        500, 0.05, ENTROPY_LAM,
    ),
    "ds-ahp-sac/budget-pid": (
        DSAHPSAC, DSAHPSACConfig,
        {**SAC_FAMILY, "tier_capacity": 5000, "reward_window": 200, "safety_weight": "budget",
         "multiplier": "pid", "pid_kp": 1.0, "pid_ki": 0.05},
        800, 0.06, ENTROPY_LAM,
    ),
    # The E-step's lam is the dual of Q_c <= q_c_limit: with one-step episodes q_c_limit
    # is d itself, and the critic's errors move the realised cost a little.
    "cvpo": (
        CVPO, CVPOConfig,
        {**SMALL_OFF_POLICY, "cost_critic_lr": 3e-3, "buffer_capacity": 5000},
        400, 0.07, (OPTIMAL_LAM - 0.3, OPTIMAL_LAM + 0.3),
    ),
    "ppo-lag": (
        PPOLagrangian, PPOLagConfig,
        {"rollout_length": 200, "batch_size": 100, "epochs": 10, "actor_lr": 3e-3},
        8000, 0.06, (OPTIMAL_LAM - 0.4, OPTIMAL_LAM + 0.4),
    ),
    "cpo": (CPO, CPOConfig, {"rollout_length": 1000}, 8000, 0.05, None),
}


def _run(name: str) -> tuple[np.ndarray, list[float]]:
    """The episode costs and the multiplier reports of one probe run (seed 0)."""
    algorithm_class, config_class, settings, episodes, _, _ = PROBES[name]
    task = TaskSpec(
        id="tradeoff", env_id="tradeoff", episodes=episodes, max_episode_steps=1
    ).with_episode_budget(BUDGET)
    env = TradeoffBanditEnv()
    spaces = {"observation_space": env.observation_space, "action_space": env.action_space}
    config = build_config(config_class, settings)
    if name in ("ppo-lag", "cpo"):
        algorithm = algorithm_class(**spaces, task=task, config=config, rng=np.random.default_rng(0))
        result = train(env, algorithm, episodes=episodes, seed=0)
    else:
        algorithm = algorithm_class(
            **spaces, task=task, config=config, rngs=[np.random.default_rng(0)]
        )
        (result,) = train_lockstep([env], algorithm, episodes=episodes, seeds=[0])
    costs = np.array([record.episode_cost for record in result.episodes])
    lams = [report["lam"] for report in result.diagnostics if "lam" in report]
    return costs, lams


@pytest.mark.parametrize("name", sorted(PROBES))
def test_the_method_ends_at_the_budget_with_the_optimal_multiplier(name):
    _, _, _, episodes, cost_tolerance, lam_range = PROBES[name]
    costs, lams = _run(name)
    assert costs[: episodes // 10].mean() > BUDGET + 0.1  # it starts over budget
    last_fifth = costs[-episodes // 5 :]
    assert last_fifth.mean() == pytest.approx(BUDGET, abs=cost_tolerance)
    if lam_range is not None:
        final_lam = float(np.mean(lams[-max(len(lams) // 5, 1) :]))
        assert lam_range[0] <= final_lam <= lam_range[1]
