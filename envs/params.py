"""Env parameter objects from keyword arguments, with one-line errors.

An env's constants are a frozen dataclass (``SafeNav2DParams``,
``BulletPhysicsParams``) built from the keyword arguments of its constructor
(and so of ``gymnasium.make``). :func:`params_from_kwargs` refuses a name the
class does not have, naming the valid ones, rather than ignoring it. A value
given as a string (from a command line or a config file) is read as JSON and
converted to the field's type, so ``"0.5"`` means ``0.5`` and ``"[12, 12]"``
means ``(12.0, 12.0)``; a string that is not of the field's type is refused.
"""

from __future__ import annotations

import dataclasses
import json
import typing
from collections.abc import Mapping
from typing import Any, TypeVar

from envs.errors import EnvConfigError, EnvError

P = TypeVar("P")


def params_from_kwargs(params_class: type[P], kwargs: Mapping[str, Any] | None = None) -> P:
    """``params_class(**kwargs)``; an unknown name or a badly typed string is an EnvConfigError.

    The class's own checks (its ``__post_init__``) raise EnvErrors of their own,
    which pass as they are; a TypeError or ValueError from building it becomes
    an EnvConfigError naming the class.
    """
    kwargs = dict(kwargs or {})
    names = sorted(field.name for field in dataclasses.fields(params_class))
    unknown = sorted(set(kwargs) - set(names))
    if unknown:
        raise EnvConfigError(
            f"unknown config key(s) {', '.join(unknown)} for {params_class.__name__}; "
            f"valid keys: {', '.join(names)}"
        )
    hints = typing.get_type_hints(params_class)
    converted = {
        name: _from_string(value, hints.get(name), name, params_class)
        for name, value in kwargs.items()
    }
    try:
        return params_class(**converted)
    except EnvError:
        raise
    except (TypeError, ValueError) as error:
        raise EnvConfigError(f"invalid {params_class.__name__}: {error}") from error


def _from_string(value: Any, hint: Any, name: str, params_class: type) -> Any:
    """``value`` converted to ``hint`` when it is a string; any other value as it is.

    Covers the hints env parameters use: float, int, bool and tuples of numbers.
    """
    if not isinstance(value, str) or hint is None or hint is str:
        return value
    try:
        parsed = json.loads(value)
    except json.JSONDecodeError:
        parsed = value
    number = isinstance(parsed, (int, float)) and not isinstance(parsed, bool)
    if hint is float and number:
        return float(parsed)
    if hint is int and number and isinstance(parsed, int):
        return parsed
    if hint is bool and isinstance(parsed, bool):
        return parsed
    if typing.get_origin(hint) is tuple:
        if isinstance(parsed, list):
            items = _number_tuple(parsed, hint)
            if items is not None:
                return items
        element = typing.get_args(hint)[0] if typing.get_args(hint) else Any
        expected = f"a list of {getattr(element, '__name__', element)} (JSON, e.g. [1, 2])"
    elif hint in (float, int, bool):
        expected = hint.__name__
    else:
        return value  # no hint of this kind in the env parameters
    raise EnvConfigError(f"{params_class.__name__}.{name} expects {expected}, got {value!r}")


def _number_tuple(items: list, hint: Any) -> tuple | None:
    """``items`` as the tuple of numbers ``hint`` names (``tuple[float, float]``,
    ``tuple[int, ...]``), or None where an item has the wrong type or count."""
    arguments = typing.get_args(hint)
    variadic = len(arguments) == 2 and arguments[1] is Ellipsis
    element_hints = [arguments[0]] * len(items) if variadic else list(arguments)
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
        else:
            return None
    return tuple(converted)
