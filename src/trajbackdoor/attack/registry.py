"""Looking up registered attack parts (triggers, responses) by name, with checked parameters."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import MISSING, fields
from typing import Any

from trajbackdoor.attack.ranges import check_range
from trajbackdoor.core.errors import AttackError, ConfigError


def registered_class(kind: str, name: str, registry: Mapping[str, type]) -> type:
    """The class registered as ``name``; an unknown name is an :class:`AttackError` listing the known."""
    if name not in registry:
        raise AttackError(f"unknown {kind} {name!r}; known: {', '.join(registry)}")
    return registry[name]


def checked_params(kind: str, name: str, cls: type, params: Mapping[str, Any] | None) -> dict[str, Any]:
    """``params`` as a dict; a name that is not a field of the dataclass ``cls`` is a :class:`ConfigError`."""
    out = dict(params or {})
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(out) - known)
    if unknown:
        raise ConfigError(f"{kind} {name!r}: unknown parameter {unknown[0]!r}; known: {', '.join(sorted(known))}")
    defaults = {f.name: f.default for f in fields(cls) if f.default is not MISSING}
    for key, value in out.items():
        out[key] = _of_default_type(kind, name, key, value, defaults.get(key))
        check_range(kind, name, key, out[key])
    return out


def _of_default_type(kind: str, name: str, key: str, value: Any, default: Any) -> Any:
    """``value`` checked against the type of the field's default (number, integer, flag, text).

    A wrong type fails here, naming the parameter and the value, rather than deep inside a trigger
    with "'>' not supported between instances of 'str' and 'int'". Fields without a default or
    with ``None`` (a profile, a list) are left to the class.
    """

    def wrong(expected: str) -> ConfigError:
        return ConfigError(f"{kind} {name!r}: parameter {key!r} must be {expected}, got {value!r}")

    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise wrong("true or false")
    elif isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value % 1:
            raise wrong("an integer")
        return int(value)
    elif isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise wrong("a finite number")
        return float(value)
    elif isinstance(default, str) and not isinstance(value, str):
        raise wrong("a text")
    return value
