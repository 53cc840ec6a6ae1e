"""`suite show ALGO|TASK`: what a user can set, without reading the source.

For an algorithm: every config key with its type, its default and the
one-line comment written beside the field in the config class (or one of the
dataclasses it inherits from), then its variants as overrides. For a task:
every field of its spec with its value.
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import textwrap

from suite.errors import SuiteError, UnknownIdError
from suite.types import TaskSpec


def field_comments(cls: type) -> dict[str, str]:
    """field name -> the comment on its line in the class body, for ``cls`` and the
    dataclasses it inherits from (the nearest class's comment wins)."""
    comments: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if not dataclasses.is_dataclass(klass):
            continue
        try:
            source = textwrap.dedent(inspect.getsource(klass))
        except (OSError, TypeError):  # no source (a class made at run time): no comments
            continue
        lines = source.splitlines()
        (body,) = ast.parse(source).body
        for node in body.body:
            if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
                comment = lines[node.end_lineno - 1].partition("  # ")[2].strip()
                if not comment:  # else the comment block right above the field
                    above = []
                    index = node.lineno - 2
                    while index >= 0 and lines[index].strip().startswith("#"):
                        above.insert(0, lines[index].strip().lstrip("#").strip())
                        index -= 1
                    block = " ".join(part for part in above if not part.startswith("--"))
                    comment = block.split(". ")[0]  # its first sentence: one line
                if comment:
                    comments[node.target.id] = comment
    return comments


def config_rows(config_class: type) -> list[tuple[str, str, str, str]]:
    """(key, type, default, doc) for every field of a config dataclass, in field order."""
    comments = field_comments(config_class)
    defaults = config_class()
    return [
        (
            field.name,
            field.type if isinstance(field.type, str) else getattr(field.type, "__name__", str(field.type)),
            repr(getattr(defaults, field.name)),
            comments.get(field.name, ""),
        )
        for field in dataclasses.fields(config_class)
    ]


def _columns(rows: list[tuple[str, ...]]) -> list[str]:
    widths = [max(len(row[index]) for row in rows) for index in range(len(rows[0]) - 1)]
    return [
        "  " + "  ".join(cell.ljust(width) for cell, width in zip(row, widths)) + "  " + row[-1]
        for row in rows
    ]


def show_algorithm(algorithm_id: str) -> str:
    from suite.registry import ALGORITHMS

    entry = ALGORITHMS.get(algorithm_id)
    config_class = entry.load_config()
    qualified = f"{config_class.__module__}.{config_class.__name__}"
    lines = [f"{entry.id}: {entry.description}",
             f"config {qualified} (set a key with --set KEY=VALUE):"]
    lines += _columns([("key", "type", "default", "what"), *config_rows(config_class)])
    lines.append("variants (overrides of the defaults; --variant NAME):")
    for name in entry.variant_names():
        overrides = entry.variant_overrides(name)
        shown = ", ".join(f"{key}={value!r}" for key, value in overrides.items()) or "the defaults"
        lines.append(f"  {name}: {shown}")
    return "\n".join(lines)


def show_task(task_id: str) -> str:
    from suite.registry import TASKS

    task = TASKS.get(task_id)
    lines = [f"{task.id}: {task.description}", f"cost limit: {task.budget_text}", "spec:"]
    lines += _columns(
        [("field", "value", ""), *((field.name, repr(getattr(task, field.name)), "")
                                   for field in dataclasses.fields(task))]
    )
    return "\n".join(line.rstrip() for line in lines)


def show(name: str) -> str:
    """An algorithm's or a task's page; an id that is neither is one line naming both lists."""
    from suite.registry import ALGORITHMS, TASKS

    if ":" in name:  # a reference (module:Class or module:SPEC): whichever it names
        from suite.plugins import load_reference

        return (show_task if isinstance(load_reference(name, "show"), TaskSpec)
                else show_algorithm)(name)
    # Looked up one by one: a built-in id never reads the installed plugins.
    for registry, page in ((ALGORITHMS, show_algorithm), (TASKS, show_task)):
        try:
            registry.get(name)
        except UnknownIdError:
            continue
        return page(name)
    raise SuiteError(
        f"{name!r} is neither an algorithm ({', '.join(ALGORITHMS.ids())}) nor a task "
        f"({', '.join(TASKS.ids())}); see `suite list`"
    )

