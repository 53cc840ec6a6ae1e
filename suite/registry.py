"""String-id registries for tasks and algorithms, and where their entries come from.

Entries hold string entry points ("module:attr") so that `suite list` does
not import torch, and ids are checked for duplicates at registration. Entries
come from four places, each found the same way in every process (the driver,
its pool and Ray workers, `suite status`, `suite leaderboard`):

- the packages ``tasks`` and ``algos``, which register theirs on import; a
  lookup imports them on first use;
- installed plugins: packages that declare entry points in the groups
  ``safe_rl_suite.algorithms`` and ``safe_rl_suite.tasks`` (:mod:`suite.plugins`),
  read only when an id is not found in the suite's own packages or when every id
  is listed, so that a lookup of a built-in id never imports a plugin;
- references: an id of the form ``module:Class`` (``--algo``) or ``module:SPEC``
  (``--task``) names its object itself, and is imported where it is looked up;
- registrations made at run time by a program that uses the suite as a
  library; the executors hand those to their workers (:func:`runtime_registrations`).
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Iterable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

from suite.entries import DEFAULT_VARIANT, AlgorithmEntry, did_you_mean
from suite.errors import SuiteError, UnknownIdError
from suite.plugins import ALGORITHM_GROUP, TASK_GROUP, algorithm_entry, load_group, load_reference
from suite.types import TaskSpec

E = TypeVar("E")


class Registry(Generic[E]):
    def __init__(
        self,
        kind: str,
        package: str,
        *,
        plugins: Callable[[], None] | None = None,
        reference: Callable[[str], E] | None = None,
    ) -> None:
        self.kind = kind
        self._package = package  # imported on first lookup, which registers its entries
        self._plugins = plugins  # loads the installed plugins (they register their entries)
        self._reference = reference  # the entry a 'module:attr' id names
        self._entries: dict[str, E] = {}
        # 'module:attr' ids looked up so far: resolved once per process, never listed.
        self._references: dict[str, E] = {}
        # What this process registered itself (not a package, plugin or reference).
        self._runtime: dict[str, E] = {}

    def register(self, entry_id: str, entry: E) -> None:
        if entry_id in self._entries:
            raise SuiteError(f"{self.kind} id {entry_id!r} is already registered")
        self._entries[entry_id] = entry
        if not _LOADING:
            self._runtime[entry_id] = entry

    def get(self, entry_id: str) -> E:
        self._load_package()
        if entry_id in self._references:
            return self._references[entry_id]
        if entry_id not in self._entries:
            if ":" in entry_id and self._reference is not None:
                with _loading():  # what importing the reference registers is not run-time
                    self._references[entry_id] = self._reference(entry_id)
                return self._references[entry_id]
            self._load_plugins()
        if entry_id not in self._entries:
            raise UnknownIdError(
                f"unknown {self.kind} {entry_id!r}{did_you_mean(entry_id, list(self._entries))}; "
                f"run `suite list` to see the {self.kind}s"
                + (f" (or name your own as --{self._option} module:{self._attribute})"
                   if self._reference is not None else "")
            )
        return self._entries[entry_id]

    def ids(self) -> list[str]:
        self._load_package()
        self._load_plugins()
        return sorted(self._entries)

    def __iter__(self) -> Iterator[E]:
        return iter(self._entries[entry_id] for entry_id in self.ids())

    def runtime_entries(self) -> dict[str, E]:
        """id -> entry of what this process registered at run time (see the module doc)."""
        return dict(self._runtime)

    def install(self, entries: Mapping[str, E]) -> None:
        """Register ``entries`` (another process's run-time registrations) where this
        process does not have them yet; an id it has with another entry is an error."""
        self._load_package()
        for entry_id, entry in entries.items():
            if entry_id in self._entries:
                if self._entries[entry_id] != entry:
                    raise SuiteError(
                        f"{self.kind} id {entry_id!r} is registered differently in this worker "
                        "than in the driver that resolved its jobs: give one of the two "
                        "registrations another id"
                    )
                continue
            self.register(entry_id, entry)

    @property
    def _option(self) -> str:
        return "algo" if self.kind == "algorithm" else self.kind

    @property
    def _attribute(self) -> str:
        return "Class" if self.kind == "algorithm" else "SPEC"

    def _load_package(self) -> None:
        with _loading():
            importlib.import_module(self._package)

    def _load_plugins(self) -> None:
        if self._plugins is not None:
            with _loading():
                self._plugins()


# Not empty while a package, a plugin or a reference registers its entries (not run time).
_LOADING: list[None] = []


@contextmanager
def _loading() -> Iterator[None]:
    _LOADING.append(None)
    try:
        yield
    finally:
        _LOADING.pop()


def _algorithm_plugins() -> None:
    for entry in load_group(ALGORITHM_GROUP):
        ALGORITHMS.register(entry.id, entry)


def _task_plugins() -> None:
    for task in load_group(TASK_GROUP):
        register_task(task)


def _protocol_plugins() -> None:
    # A protocol names tasks and algorithms: a plugin of either group may register one.
    _task_plugins()
    _algorithm_plugins()


def _algorithm_reference(reference: str) -> AlgorithmEntry:
    return algorithm_entry(reference, reference, load_reference(reference, "--algo"))


def _task_reference(reference: str) -> TaskSpec:
    task = load_reference(reference, "--task")
    if not isinstance(task, TaskSpec):
        what = "class" if isinstance(task, type) else type(task).__name__
        raise SuiteError(
            f"--task {reference} names a {what}, not a task spec: name a suite.types.TaskSpec "
            "instance (module:SPEC)"
        )
    return task


TASKS: Registry[TaskSpec] = Registry(
    "task", "tasks", plugins=_task_plugins, reference=_task_reference)
ALGORITHMS: Registry[AlgorithmEntry] = Registry(
    "algorithm", "algos", plugins=_algorithm_plugins, reference=_algorithm_reference)
# Named grids (tasks.protocols.ProtocolSpec), registered by the `tasks` package and by
# plugins (a registration function of either group).
PROTOCOLS: Registry[Any] = Registry("protocol", "tasks", plugins=_protocol_plugins)


@dataclass(frozen=True)
class Registrations:
    """The algorithms and tasks a process registered at run time (a program that uses the
    suite as a library): what its pool and Ray workers must install to resolve its jobs."""

    algorithms: Mapping[str, AlgorithmEntry] = field(default_factory=dict)
    tasks: Mapping[str, TaskSpec] = field(default_factory=dict)


def runtime_registrations(jobs: Iterable[Any]) -> Registrations:
    """What this process registered at run time of the algorithms and tasks ``jobs``
    (suite.jobs.Job) name: what a worker needs to resolve them as this process did."""
    jobs = list(jobs)
    algorithms, tasks = {job.algorithm for job in jobs}, {job.task for job in jobs}
    return Registrations(
        {key: entry for key, entry in ALGORITHMS.runtime_entries().items() if key in algorithms},
        {key: entry for key, entry in TASKS.runtime_entries().items() if key in tasks},
    )


def install_registrations(registrations: Registrations) -> None:
    """In a worker: register what the driver registered at run time (see Registrations)."""
    TASKS.install(registrations.tasks)
    ALGORITHMS.install(registrations.algorithms)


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
