"""One ``numpy.random.SeedSequence`` per run, fanned out to every consumer.

The run seed alone (not the task or the algorithm) picks the env stream, so
every algorithm meets the same sequence of layouts for the same seed: a
paired comparison across algorithms.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class RunSeeds:
    env: int  # seeds the env once, at its first reset
    algorithm: np.random.Generator  # the algorithm's own stream (warm-up, sampling, torch seeds)
    evaluation: int  # held-out layouts for deterministic evaluation


def run_seeds(seed: int) -> RunSeeds:
    env_sequence, algorithm_sequence, evaluation_sequence = np.random.SeedSequence(seed).spawn(3)
    return RunSeeds(
        env=int(env_sequence.generate_state(1)[0]),
        algorithm=np.random.default_rng(algorithm_sequence),
        evaluation=int(evaluation_sequence.generate_state(1)[0]),
    )
