"""What a registry entry of an algorithm is: its class by entry point, its variants.

Its own module so that both the registry and the plugin loader (which builds
entries from installed packages' classes) use it without importing each other.
"""

from __future__ import annotations

import difflib
import importlib
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from suite.errors import UnknownIdError

DEFAULT_VARIANT = "default"


def load_entry_point(entry_point: str) -> Any:
    module_name, _, attribute = entry_point.partition(":")
    target = importlib.import_module(module_name)
    for part in attribute.split("."):
        target = getattr(target, part)
    return target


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
                f"{did_you_mean(variant, self.variant_names())}; "
                f"variants: {', '.join(self.variant_names())}"
            )
        return self.variants[variant]

    def variant_names(self) -> list[str]:
        return [DEFAULT_VARIANT, *sorted(self.variants)]


def did_you_mean(name: str, known: list[str]) -> str:
    """' (did you mean 'x'?)' for the closest of ``known``, or ''."""
    close = difflib.get_close_matches(name, known, n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""
