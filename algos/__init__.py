"""Algorithms. Importing this package registers each with the suite's registry.

Entry points are strings, so listing algorithms does not import torch.
"""

from suite.registry import register_algorithm

register_algorithm(
    "random",
    "algos.random_policy:RandomPolicy",
    description="uniform random actions (the floor; learns nothing)",
)
register_algorithm(
    "sac",
    "algos.sac:SAC",
    description="Soft Actor-Critic, twin Q, auto-tuned temperature; ignores cost (SPEC 4.1)",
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
    },
)
