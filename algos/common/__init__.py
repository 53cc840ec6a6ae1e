"""Parts shared by the algorithms: networks, replay buffers, seeding."""

from algos.common.buffers import DEFAULT_CAPACITY, Batch, ReplayBuffer, concatenate_batches
from algos.common.networks import (
    ActionScale,
    SquashedGaussianActor,
    TwinQ,
    frozen_parameters,
    hard_update,
    mlp,
    optimizer_step,
    soft_update,
    squashed_gaussian_log_prob,
    target_copy,
)
from algos.common.seeding import (
    derive_seed,
    numpy_generator_from_rng,
    torch_generator,
    torch_generator_from_rng,
    torch_seeded,
)

__all__ = [
    "DEFAULT_CAPACITY",
    "ActionScale",
    "Batch",
    "ReplayBuffer",
    "SquashedGaussianActor",
    "TwinQ",
    "concatenate_batches",
    "derive_seed",
    "frozen_parameters",
    "hard_update",
    "mlp",
    "numpy_generator_from_rng",
    "optimizer_step",
    "soft_update",
    "squashed_gaussian_log_prob",
    "target_copy",
    "torch_generator",
    "torch_generator_from_rng",
    "torch_seeded",
]
