"""Plugins: algorithms and tasks from installed packages, and ``module:attr`` references.

An installed package adds algorithms and tasks to the suite by declaring entry
points (``importlib.metadata``) in two groups; every process that consults the
registry (the driver, its pool and Ray workers, `suite status`, `suite
leaderboard`) finds them the same way, from what is installed.

``safe_rl_suite.algorithms``, each entry point one of

- ``my-algo = "my_package.my_algo:MyAlgo"``: an algorithm class, registered under
  the entry point's name, described by the class itself (:func:`algorithm_entry`);
- ``my-package = "my_package.suite_plugin:register"``: a function, called with no
  arguments, that registers with :func:`suite.registry.register_algorithm` (any
  number of algorithms, with variants and descriptions, from string entry points:
  `suite list` then imports none of the package's classes);
- ``my-package = "my_package.suite_plugin"``: a module whose import registers.

``safe_rl_suite.tasks``: ``my-task = "my_package.tasks:MY_TASK"``, a
:class:`~suite.types.TaskSpec` whose id is the entry point's name; or a
registration function or module as above. A registration function of either group
may register protocols too (:func:`suite.registry.register_protocol`).

The registry reads a group only when an id is not one of the suite's own, or
when it lists every id (`suite list`), so a lookup of a built-in id never
imports a plugin. A plugin that fails to load is one line naming it and the fix.

A reference (``--algo my_module:MyAlgo``, ``--task my_module:MY_TASK``) names its
object itself: the id is the reference, and each process imports it where it
looks it up, so the workers, `suite status` and `suite leaderboard` resolve it as
the driver did. A module in the current directory is found as ``python -m``
finds it.
"""

from __future__ import annotations

import dataclasses
import importlib
import importlib.metadata
import inspect
import os
import sys
import types
from collections.abc import Mapping
from typing import Any

from suite.entries import DEFAULT_VARIANT, AlgorithmEntry
from suite.errors import SuiteError
from suite.types import TaskSpec

ALGORITHM_GROUP = "safe_rl_suite.algorithms"
TASK_GROUP = "safe_rl_suite.tasks"

# The groups read in this process (what is installed does not change while it runs: an
# unknown id looked up again reads nothing), and per group the error line of the entry
# point that failed to load (raised again on every later read, nothing registered twice).
_read: set[str] = set()
_failed: dict[str, str] = {}


def load_group(group: str) -> list[AlgorithmEntry | TaskSpec]:
    """Load every installed entry point of ``group`` (see the module doc), once: the
    algorithm entries and task specs they name, for the registry to register (what a
    registration function or module registers, it registers itself)."""
    if group in _failed:
        raise SuiteError(_failed[group])
    if group in _read:
        return []
    _read.add(group)
    found: list[AlgorithmEntry | TaskSpec] = []
    for point in entry_points(group):
        try:
            found += _load_point(group, point)
        except Exception as error:  # noqa: BLE001  (any failure of a plugin: one line)
            _failed[group] = _failure(group, point, error)
            raise SuiteError(_failed[group]) from None
    return found


def entry_points(group: str) -> list[importlib.metadata.EntryPoint]:
    """The group's entry points, by name; one distribution found twice on the path once."""
    points: dict[tuple[str, str], importlib.metadata.EntryPoint] = {}
    for point in importlib.metadata.entry_points(group=group):
        points.setdefault((point.name, point.value), point)
    return [points[key] for key in sorted(points)]


def _load_point(
    group: str, point: importlib.metadata.EntryPoint
) -> list[AlgorithmEntry | TaskSpec]:
    target = point.load()
    if group == ALGORITHM_GROUP and isinstance(target, type):
        return [algorithm_entry(point.name, f"{point.module}:{point.attr}", target)]
    if group == TASK_GROUP and isinstance(target, TaskSpec):
        if target.id != point.name:
            raise SuiteError(
                f"it names the task {target.id!r} under the name {point.name!r}: name the entry "
                f"point {target.id!r}"
            )
        return [target]
    if isinstance(target, types.ModuleType):
        return []  # its import registered what it has
    if callable(target):
        target()
        return []
    wanted = "an algorithm class" if group == ALGORITHM_GROUP else "a TaskSpec"
    raise SuiteError(
        f"it names a {type(target).__name__}: name {wanted}, a registration function or a module"
    )


def _failure(group: str, point: importlib.metadata.EntryPoint, error: Exception) -> str:
    detail = str(error) if isinstance(error, SuiteError) else f"{type(error).__name__}: {error}"
    detail = _first_line(detail) or type(error).__name__
    distribution = getattr(point, "dist", None)
    name = getattr(distribution, "name", None)
    source = f", from {name} {distribution.version}" if name else ""
    remove = f"pip uninstall {name}" if name else "uninstall the package that declares it"
    return (
        f"plugin {point.name!r} ({point.value} in entry-point group {group}{source}) failed to "
        f"load: {detail}. Fix or upgrade the plugin, or remove it ({remove})"
    )


def load_reference(reference: str, option: str) -> Any:
    """The object ``module:attr`` names (``option``: '--algo' or '--task', for the errors)."""
    module_name, _, attribute = reference.partition(":")
    if not module_name or not attribute or ":" in attribute:
        raise SuiteError(
            f"{option} {reference!r} is not a reference: write module:attribute, e.g. "
            "my_package.my_algo:MyAlgo"
        )
    try:
        target: Any = _import(module_name)
    except ModuleNotFoundError as error:
        raise SuiteError(
            f"{option} {reference}: cannot import {module_name!r} ({error}); run from the folder "
            "that holds it, put that folder on PYTHONPATH, or install its package"
        ) from None
    except Exception as error:  # noqa: BLE001  (the user's module failed: one line)
        raise SuiteError(
            f"{option} {reference}: importing {module_name!r} failed "
            f"({type(error).__name__}: {_first_line(str(error))}); fix the module"
        ) from None
    for part in attribute.split("."):
        try:
            target = getattr(target, part)
        except AttributeError:
            raise SuiteError(
                f"{option} {reference}: module {module_name!r} has no attribute {attribute!r}"
            ) from None
    return target


def _import(module_name: str) -> types.ModuleType:
    try:
        return importlib.import_module(module_name)
    except ModuleNotFoundError as error:
        here = os.getcwd()
        if error.name != module_name.partition(".")[0] or here in sys.path or "" in sys.path:
            raise
        # As `python -m` would find it (the `suite` script's path holds only its own
        # folder); appended, so it never shadows an installed package. Spawned pool
        # workers inherit sys.path, and Ray adds the driver's directory to its workers'.
        sys.path.append(here)
        return importlib.import_module(module_name)


def algorithm_entry(algorithm_id: str, reference: str, cls: Any) -> AlgorithmEntry:
    """The registry entry of an algorithm class named by a reference or an entry point.

    The class describes itself: its docstring's first line is the description;
    optional class attributes ``learns`` (default True; False for a planner whose
    ``update()`` always returns {}), ``batched`` (a member-axis class,
    suite.types.SeedBatchedAlgorithm; default: whether its constructor takes
    ``rngs``), ``variants`` (name -> config overrides) and ``relative_cost`` (its
    training time per episode relative to SAC's, a scheduling hint). Its
    ``Config`` (a dataclass of its settings) is required, as for every algorithm.
    """
    if not isinstance(cls, type):
        raise SuiteError(
            f"{reference} is a {type(cls).__name__}, not a class: name an algorithm class "
            "(suite.types.Algorithm) as module:Class"
        )
    config = getattr(cls, "Config", None)
    if not (isinstance(config, type) and dataclasses.is_dataclass(config)):
        raise SuiteError(
            f"{reference} has no Config: give the class a `Config` attribute, a frozen "
            "dataclass of its settings (an empty one where it has none)"
        )
    batched = getattr(cls, "batched", None)
    if batched is None:
        batched = "rngs" in inspect.signature(cls).parameters
    learns = getattr(cls, "learns", True)
    variants = getattr(cls, "variants", None) or {}
    relative_cost = getattr(cls, "relative_cost", 1.0)
    if not (isinstance(batched, bool) and isinstance(learns, bool)):
        raise SuiteError(f"{reference}: the class attributes batched and learns must be True or False")
    if not (isinstance(variants, Mapping)
            and all(isinstance(overrides, Mapping) for overrides in variants.values())):
        raise SuiteError(f"{reference}: the class attribute variants must map names to overrides")
    if DEFAULT_VARIANT in variants:
        raise SuiteError(
            f"{reference}: variant name {DEFAULT_VARIANT!r} is reserved (it means no overrides)")
    if not (isinstance(relative_cost, (int, float)) and relative_cost > 0):
        raise SuiteError(f"{reference}: the class attribute relative_cost must be a number > 0")
    description = _first_line(cls.__doc__ or "") or f"{reference} (the class has no docstring)"
    return AlgorithmEntry(
        algorithm_id, reference, description,
        {name: dict(overrides) for name, overrides in variants.items()},
        batched=batched, relative_cost=float(relative_cost), learns=learns,
    )


def _first_line(text: str) -> str:
    lines = [line.strip() for line in text.strip().splitlines() if line.strip()]
    return lines[0] if lines else ""
