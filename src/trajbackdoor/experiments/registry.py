"""The node kinds' registry: what a node function receives and how a kind is registered by name.

Below both :mod:`trajbackdoor.experiments.tasks` (which runs nodes) and
:mod:`trajbackdoor.experiments.kinds` (the toolkit's kinds), so that the kinds never import the
runner that looks them up.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from trajbackdoor.core.errors import ConfigError

#: The record a finished node leaves in its directory.
NODE_FILE = "node.json"


@dataclass(frozen=True)
class NodeOutput:
    """A finished dependency as its consumer sees it: its directory and its result."""

    path: Path
    result: Mapping[str, Any]
    config: Mapping[str, Any]

    def file(self, name: str) -> Path:
        """The absolute path of an output the node returned under ``name`` (relative to its dir)."""
        value = self.result.get(name)
        if not isinstance(value, str):
            raise ConfigError(f"{self.path / NODE_FILE}: result has no path field {name!r}")
        return self.path / value


@dataclass(frozen=True)
class NodeContext:
    """What a node function gets: its config, its finished dependencies, a work directory (fresh, or for a
    resumable kind the one its killed attempt left)."""

    config: Mapping[str, Any]
    inputs: Mapping[str, NodeOutput]
    workdir: Path
    threads: int


NodeFunction = Callable[[NodeContext], dict[str, Any]]
#: kind name -> function(context) -> JSON-able result (paths relative to ``context.workdir``).
NODE_KINDS: dict[str, NodeFunction] = {}


def register_kind(name: str) -> Callable[[NodeFunction], NodeFunction]:
    def decorate(function: NodeFunction) -> NodeFunction:
        NODE_KINDS[name] = function
        return function

    return decorate
