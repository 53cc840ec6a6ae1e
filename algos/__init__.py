"""Algorithms. Importing this package registers each with the suite's registry.

Entry points are strings, so listing algorithms does not import torch.
"""

from suite.registry import register_algorithm

# Pairwise judgements A_u1 (rows and columns tiers A, B, C, D), reciprocal by construction.
MATRIX_MILD = (
    (1.0, 2.0, 1 / 3, 1 / 4),
    (1 / 2, 1.0, 1 / 4, 1 / 5),
    (3.0, 4.0, 1.0, 1 / 2),
    (4.0, 5.0, 2.0, 1.0),
)
MATRIX_STRONG = (
    (1.0, 2.0, 1 / 3, 1 / 9),
    (1 / 2, 1.0, 1 / 5, 1 / 9),
    (3.0, 5.0, 1.0, 1 / 6),
    (9.0, 9.0, 6.0, 1.0),
)

# SPEC 4.7: every Lagrangian method's multiplier in the study's settings (lr 0.01 on the
# per-step cost, clipped at 1.5) and in Stooke et al.'s PID form, as named variants.
STUDY_MULTIPLIER = {"multiplier_unit": "step", "multiplier_lr": 0.01, "multiplier_max": 1.5}
PID_MULTIPLIER = {"multiplier": "pid"}
LAGRANGIAN_VARIANTS = {"study-multiplier": STUDY_MULTIPLIER, "pid": PID_MULTIPLIER}

register_algorithm(
    "random",
    "algos.random_policy:RandomPolicy",
    description="uniform random actions (the floor; learns nothing)",
    learns=False,
)
# Classical planners (issue 16, algos/planners): non-learning rows beside the learners on
# the SafeNav2D boards. The first two see only the observation; the reference planner
# reads each episode's layout through the rollout's reset hook (suite.types.ResetObserver).
register_algorithm(
    "apf",
    "algos.planners.apf:PotentialField",
    description=(
        "artificial potential field on the observation: constant goal pull, lidar-ray "
        "repulsion inside the influence distance with a tangential share"
    ),
    learns=False,
    relative_cost=0.05,
)
register_algorithm(
    "dwa",
    "algos.planners.dwa:DynamicWindow",
    description=(
        "dynamic window approach on the observation: sampled (v, w) arcs forward-simulated "
        "against the obstacles the lidar implies, scored on heading, clearance and speed"
    ),
    learns=False,
    relative_cost=0.1,
)
register_algorithm(
    "reference-planner",
    "algos.planners.reference:ReferencePlanner",
    description=(
        "privileged reference: reads the layout, the minimum of path length + weight x the "
        "task's cost integrated along it on a grid, tracked by pure pursuit"
    ),
    learns=False,
    relative_cost=0.2,
)
register_algorithm(
    "sac",
    "algos.sac:SAC",
    description="Soft Actor-Critic, twin Q, auto-tuned temperature; ignores cost (SPEC 4.1)",
    batched=True,
)
register_algorithm(
    "ds-ahp-sac",
    "algos.ds_ahp_sac:DSAHPSAC",
    description=(
        "DS-AHP-SAC, the study's method: dual-stream (navigation/safety) twin Q, curriculum "
        "safety weight, four-tier replay sampled by dynamic AHP weights (SPEC 4.2)"
    ),
    variants={
        # SPEC 4.2 ablations, as plain config overrides of DSAHPSACConfig.
        "no-ds": {"critic": "single-stream-lagrangian"},
        "no-ahp": {"replay_weighting": "uniform-tiers"},
        "static-ahp": {"static_criteria": True},
        # The `lambda` protocol (SPEC 5): lambda_max swept; 0.7 is the default.
        **{f"lam-max-{value}": {"lam_max": value} for value in (0.3, 0.5, 0.9)},
        # The `matrix` protocol (SPEC 5) [ours]: two more A_u1 with SPEC's ordering
        # D > C > A > B, one milder, one stronger (CR 0.018 and 0.058; see tests/algos/test_ahp.py).
        "matrix-mild": {"comparison_matrix": MATRIX_MILD},
        "matrix-strong": {"comparison_matrix": MATRIX_STRONG},
        # SPEC 4.7 [ours]: the safety weight max(lambda_t, lam), lam a Lagrange multiplier
        # on the task's budget, so the study's method enters the feasibility test.
        "budget": {"safety_weight": "budget"},
        "budget-pid": {"safety_weight": "budget", **PID_MULTIPLIER},
    },
    batched=True,
)
register_algorithm(
    "ppo-lag",
    "algos.ppo_lag:PPOLagrangian",
    description=(
        "PPO-Lagrangian: clipped PPO with reward and cost GAE, separate value networks, a "
        "Lagrange multiplier on the episode cost (SPEC 4.4); variant pid: Stooke et al.'s PID form"
    ),
    variants=LAGRANGIAN_VARIANTS,
    relative_cost=0.3,  # per-run training time on nav2d: 43 s against SAC's 161 s
)
register_algorithm(
    "cpo",
    "algos.cpo:CPO",
    description=(
        "Constrained Policy Optimization: trust region KL <= 0.01 by conjugate gradient, the "
        "dual solution of the constrained step, infeasible recovery, line search (SPEC 4.5)"
    ),
    relative_cost=0.45,  # 69 s per nav2d run against SAC's 161 s
)
register_algorithm(
    "sac-lag",
    "algos.sac_lag:SACLagrangian",
    description=(
        "SAC-Lagrangian, the common form: SAC plus a separate twin cost critic, actor loss "
        "alpha log pi - Q_r + lam Q_c, lam by projected ascent on each episode's cost over its "
        "budget (SPEC 4.3, 4.7)"
    ),
    variants={"cost-min": {"cost_aggregation": "min"}, **LAGRANGIAN_VARIANTS},
    batched=True,
)
register_algorithm(
    "sac-lag-single",
    "algos.sac_lag:SACLagrangian",
    # The same class; its config's default critic is "penalised-reward".
    config="algos.sac_lag:SACLagrangianSingleConfig",
    description=(
        "SAC-Lagrangian, the study's form: one twin critic on the penalised reward r - lam c, "
        "the multiplier of sac-lag (the critic of DS-AHP-SAC's no-ds ablation; SPEC 4.3)"
    ),
    variants=LAGRANGIAN_VARIANTS,
    batched=True,
)
register_algorithm(
    "cvpo",
    "algos.cvpo:CVPO",
    description=(
        "Constrained Variational Policy Optimization: E-step non-parametric weights "
        "exp((Q_r - lam Q_c) / eta) from the convex dual under a KL bound, M-step weighted "
        "maximum likelihood with decoupled mean/covariance trust regions (SPEC 4.6)"
    ),
    relative_cost=7.0,  # its update: 29 ms against SAC's 4.2 ms (suite bench, floor)
    batched=True,
)
