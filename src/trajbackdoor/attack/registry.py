"""Looking up registered attack parts (triggers, responses) by name, with checked parameters."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import fields
from typing import Any

from trajbackdoor.errors import AttackError, ConfigError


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
    return out
