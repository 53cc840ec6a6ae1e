"""Configs are frozen dataclasses with documented fields; an unknown key is an error."""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import typing
from collections.abc import Mapping
from typing import Any, TypeVar

from suite.errors import ConfigError

C = TypeVar("C")


def build_config(config_class: type[C], overrides: Mapping[str, Any] | None = None) -> C:
    """Instantiate ``config_class`` with ``overrides``; unknown keys are refused.

    Values given as strings (from the command line) are converted to the
    field's type, so ``--set lr=1e-3`` works like ``lr=0.001``.
    """
    overrides = dict(overrides or {})
    fields = {f.name: f for f in dataclasses.fields(config_class)}
    unknown = sorted(set(overrides) - set(fields))
    if unknown:
        raise ConfigError(
            f"unknown config key(s) {', '.join(unknown)} for {config_class.__name__}; "
            f"valid keys: {', '.join(sorted(fields))}"
        )
    hints = _type_hints(config_class)
    converted = {
        key: _coerce(value, hints.get(key), key, config_class) for key, value in overrides.items()
    }
    try:
        return config_class(**converted)
    except (TypeError, ValueError) as error:
        raise ConfigError(f"invalid {config_class.__name__}: {error}") from error


@functools.cache
def _type_hints(config_class: type) -> dict[str, Any]:
    """The fields' types, evaluated once per class (`suite status` of every protocol
    builds some 750 configs)."""
    return typing.get_type_hints(config_class)


def _coerce(value: Any, hint: Any, key: str, config_class: type) -> Any:
    if not isinstance(value, str) or hint is None or hint is str:
        return value
    try:
        parsed = json.loads(value)
    except json.JSONDecodeError:
        parsed = value
    origin = typing.get_origin(hint)
    if hint is float and isinstance(parsed, (int, float)) and not isinstance(parsed, bool):
        return float(parsed)
    if hint is int and isinstance(parsed, int) and not isinstance(parsed, bool):
        return parsed
    if hint is bool and isinstance(parsed, bool):
        return parsed
    if origin is tuple and isinstance(parsed, list):
        converted = _tuple_of(parsed, hint)
        if converted is not None:
            return converted
    if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)):
        return parsed
    if isinstance(parsed, str) and hint not in (int, float, bool) and origin is not tuple:
        return parsed
    expected = getattr(hint, "__name__", None) if origin is None else None
    raise ConfigError(
        f"{config_class.__name__}.{key} expects {expected or _describe(hint)}, got {value!r}"
    )


def _describe(hint: Any) -> str:
    """'a list of int', 'a list of lists of float' for tuple hints; the hint otherwise."""
    if typing.get_origin(hint) is tuple:
        args = typing.get_args(hint)
        inner = args[0] if args else Any
        if typing.get_origin(inner) is tuple:
            return "a list of " + _describe(inner).replace("a list of", "lists of", 1)
        return f"a list of {getattr(inner, '__name__', inner)} (JSON, e.g. [1, 2])"
    return str(hint)


def _tuple_of(items: list, hint: Any) -> tuple | None:
    """``items`` as the tuple ``hint`` names (tuple[int, ...], tuple[tuple[float, ...], ...]),
    or None where an element has the wrong type."""
    args = typing.get_args(hint)
    element_hints = [args[0]] * len(items) if len(args) == 2 and args[1] is Ellipsis else args
    if len(element_hints) != len(items):
        return None
    converted = []
    for item, element_hint in zip(items, element_hints):
        if isinstance(item, bool):
            return None
        if element_hint is int and isinstance(item, int):
            converted.append(item)
        elif element_hint is float and isinstance(item, (int, float)):
            converted.append(float(item))
        elif typing.get_origin(element_hint) is tuple and isinstance(item, list):
            inner = _tuple_of(item, element_hint)
            if inner is None:
                return None
            converted.append(inner)
        elif element_hint in (Any, str) and isinstance(item, str):
            converted.append(item)
        else:
            return None
    return tuple(converted)


def config_to_dict(config: Any) -> dict[str, Any]:
    """A JSON-ready dict of a config dataclass or a dict of them (tuples become lists)."""
    values = dataclasses.asdict(config) if dataclasses.is_dataclass(config) else config
    return json.loads(json.dumps(values, default=_json_default))


def config_hash(config: Any) -> str:
    """A short stable hash of a config, part of a run's key in the store."""
    text = json.dumps(config_to_dict(config), sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:12]


def _json_default(value: Any) -> Any:
    if hasattr(value, "tolist"):
        return value.tolist()
    raise TypeError(f"not JSON serialisable: {value!r}")
