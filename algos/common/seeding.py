"""Seeding for algorithms: every random draw comes from the run's numpy rng.

An algorithm receives one ``numpy.random.Generator`` (fanned out by the runner
from the run's ``SeedSequence``). From it, it draws integer seeds for its own
torch generators and for network initialisation, so nothing relies on the
global torch RNG: two runs with the same seed are bit-identical on CPU (with
``torch.set_num_threads(1)``, as the runner's workers set), whatever else the
process has drawn from ``torch``'s global generator.
"""

from __future__ import annotations

import copy
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np
import torch

# Seeds are drawn below 2**63 so that they fit torch's int64 ``manual_seed``.
_SEED_BOUND = 2**63 - 1


def derive_seed(rng: np.random.Generator) -> int:
    """Draw a fresh integer seed from ``rng`` (advances it by one draw)."""
    return int(rng.integers(0, _SEED_BOUND, dtype=np.int64))


def torch_generator(seed: int) -> torch.Generator:
    """A CPU ``torch.Generator`` seeded with ``seed``."""
    generator = torch.Generator(device="cpu")
    generator.manual_seed(int(seed))
    return generator


def torch_generator_from_rng(rng: np.random.Generator) -> torch.Generator:
    """A CPU ``torch.Generator`` seeded from a fresh draw of ``rng``."""
    return torch_generator(derive_seed(rng))


def numpy_generator_from_rng(rng: np.random.Generator) -> np.random.Generator:
    """An independent numpy generator seeded from a fresh draw of ``rng``."""
    return np.random.default_rng(derive_seed(rng))


@contextmanager
def torch_seeded(seed: int) -> Iterator[None]:
    """Run the block with the global CPU torch RNG seeded to ``seed``, then restore it.

    ``nn.Linear`` and friends initialise their weights from the global
    generator; building networks inside this block makes them a function of
    ``seed`` alone and leaves the caller's global RNG state untouched. Only
    the CPU generator is forked and seeded (no CUDA state is touched).
    """
    with torch.random.fork_rng(devices=[]):
        torch.default_generator.manual_seed(int(seed))
        yield


def numpy_rng_state(rng: np.random.Generator) -> dict[str, Any]:
    """A copy of ``rng``'s bit-generator state (plain dicts and ints)."""
    return copy.deepcopy(rng.bit_generator.state)


def set_numpy_rng_state(rng: np.random.Generator, state: dict[str, Any]) -> None:
    """Restore a state taken by :func:`numpy_rng_state`, in place."""
    rng.bit_generator.state = copy.deepcopy(state)


def torch_generator_state(generator: torch.Generator) -> torch.Tensor:
    """A copy of ``generator``'s state (a uint8 tensor)."""
    return generator.get_state().clone()


def set_torch_generator_state(generator: torch.Generator, state: torch.Tensor) -> None:
    """Restore a state taken by :func:`torch_generator_state`, in place."""
    generator.set_state(state.clone())


def streams_state(
    *,
    rng: np.random.Generator,
    sample_rng: np.random.Generator,
    act_generator: torch.Generator,
    update_generator: torch.Generator,
) -> dict[str, Any]:
    """The four random streams of an off-policy algorithm (SAC family, CVPO), for a
    checkpoint: the run's rng, replay sampling, action noise and update noise."""
    return {
        "rng": numpy_rng_state(rng),
        "sample_rng": numpy_rng_state(sample_rng),
        "act_generator": torch_generator_state(act_generator),
        "update_generator": torch_generator_state(update_generator),
    }


def load_streams_state(
    state: dict[str, Any],
    *,
    rng: np.random.Generator,
    sample_rng: np.random.Generator,
    act_generator: torch.Generator,
    update_generator: torch.Generator,
) -> None:
    """Restore what :func:`streams_state` saved (``state`` may hold other keys too)."""
    set_numpy_rng_state(rng, state["rng"])
    set_numpy_rng_state(sample_rng, state["sample_rng"])
    set_torch_generator_state(act_generator, state["act_generator"])
    set_torch_generator_state(update_generator, state["update_generator"])
