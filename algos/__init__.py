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
