"""String-id registries for tasks and algorithms.

Entries hold string entry points ("module:attr") so that `suite list` does
not import torch, and ids are checked for duplicates at registration. The
packages `tasks` and `algos` register their entries on import; lookups
import them on first use.
"""

from __future__ import annotations

import difflib
import importlib
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

from suite.errors import SuiteError, UnknownIdError
from suite.types import TaskSpec

E = TypeVar("E")

DEFAULT_VARIANT = "default"


def load_entry_point(entry_point: str) -> Any:
    module_name, _, attribute = entry_point.partition(":")
    return getattr(importlib.import_module(module_name), attribute)


@dataclass(frozen=True)
class AlgorithmEntry:
    """An algorithm: its class (by entry point) and its named variants.

    A variant is a named set of config overrides of the same algorithm; the
    variant ``default`` (no overrides) always exists.
    """

    id: str
    entry_point: str
    description: str
    variants: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    # True: the class has a member axis (suite.types.SeedBatchedAlgorithm) and every
    # run of it, one seed (K = 1) or several, trains in suite.batched's lockstep loop.
    # False: an unbatched suite.types.Algorithm, trained by suite.rollout.train.
    batched: bool = False
    # The config class, where it is not the algorithm class's own Config (one class
    # registered under two ids with different defaults).
    config_entry_point: str | None = None
    # Its training time per episode relative to SAC's, as measured: only a hint for
    # ordering a grid's work where the results store has no runs of it yet.
    relative_cost: float = 1.0
    # False: a non-learner (``random``, the classical planners of ``algos.planners``): its
    # ``update()`` always returns {}, so the tests and ``suite bench`` that require learning
    # leave it out, and ``suite list`` shows it as a planner. It still runs the task's
    # episodes and held-out layouts like any algorithm.
    learns: bool = True

    def load(self) -> type:
        return load_entry_point(self.entry_point)

    def load_config(self) -> type:
        if self.config_entry_point is not None:
            return load_entry_point(self.config_entry_point)
        return self.load().Config

    def variant_overrides(self, variant: str) -> Mapping[str, Any]:
        if variant == DEFAULT_VARIANT:
            return {}
        if variant not in self.variants:
            raise UnknownIdError(
                f"unknown variant {variant!r} of algorithm {self.id!r}"
                f"{_suggestion(variant, self.variant_names())}; "
                f"variants: {', '.join(self.variant_names())}"
            )
        return self.variants[variant]

    def variant_names(self) -> list[str]:
        return [DEFAULT_VARIANT, *sorted(self.variants)]


class Registry(Generic[E]):
    def __init__(self, kind: str, package: str) -> None:
        self.kind = kind
        self._package = package  # imported on first lookup, which registers its entries
        self._entries: dict[str, E] = {}

    def register(self, entry_id: str, entry: E) -> None:
        if entry_id in self._entries:
            raise SuiteError(f"{self.kind} id {entry_id!r} is already registered")
        self._entries[entry_id] = entry

    def get(self, entry_id: str) -> E:
        self._load_package()
        if entry_id not in self._entries:
            raise UnknownIdError(
                f"unknown {self.kind} {entry_id!r}{_suggestion(entry_id, list(self._entries))}; "
                f"run `suite list` to see the {self.kind}s"
            )
        return self._entries[entry_id]

    def ids(self) -> list[str]:
        self._load_package()
        return sorted(self._entries)

    def __iter__(self) -> Iterator[E]:
        return iter(self._entries[entry_id] for entry_id in self.ids())

    def _load_package(self) -> None:
        importlib.import_module(self._package)


def _suggestion(name: str, known: list[str]) -> str:
    close = difflib.get_close_matches(name, known, n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


TASKS: Registry[TaskSpec] = Registry("task", "tasks")
ALGORITHMS: Registry[AlgorithmEntry] = Registry("algorithm", "algos")
# Named grids (tasks.protocols.ProtocolSpec), registered by the `tasks` package.
PROTOCOLS: Registry[Any] = Registry("protocol", "tasks")


def register_task(task: TaskSpec) -> None:
    TASKS.register(task.id, task)


def register_protocol(protocol: Any) -> None:
    PROTOCOLS.register(protocol.id, protocol)


def register_algorithm(
    algorithm_id: str,
    entry_point: str,
    *,
    description: str,
    variants: Mapping[str, Mapping[str, Any]] | None = None,
    batched: bool = False,
    config: str | None = None,
    relative_cost: float = 1.0,
    learns: bool = True,
) -> None:
    variants = dict(variants or {})
    if DEFAULT_VARIANT in variants:
        raise SuiteError(f"variant name {DEFAULT_VARIANT!r} is reserved (it means no overrides)")
    ALGORITHMS.register(
        algorithm_id,
        AlgorithmEntry(
            algorithm_id, entry_point, description, variants, batched, config, relative_cost,
            learns,
        ),
    )
