"""The work of an experiment as a DAG of cached nodes.

A :class:`Node` is one step (build a dataset, poison it, train a model, evaluate it, run a defense)
with a resolved, JSON-able config and named dependencies. Its key is the hash of its kind, config and
the keys of its dependencies, so the same step asked for by two runs (the clean dataset of a scale,
the clean model of a grid) is the same node and is done once.

A node lives in ``<cache>/<kind>/<key>/``: the node function writes its outputs into a temporary
sibling directory, ``node.json`` (config, seed, code version, result) is written last, and the
directory is renamed into place. A node whose directory holds ``node.json`` is done; anything else
(a killed run's temporary directory) is ignored and redone. Node functions return only JSON values;
paths they return are relative to their own directory (see :class:`NodeInputs`).

Node kinds are looked up by name in :data:`NODE_KINDS`; the toolkit's own kinds are in
:mod:`trajbackdoor.experiments.kinds`.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import traceback
import uuid
from collections.abc import Iterator, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from trajbackdoor.core.errors import ConfigError, TrajBackdoorError
from trajbackdoor.experiments.registry import NODE_FILE, NODE_KINDS, NodeContext, NodeFunction, NodeOutput


def canonical_json(value: Any) -> str:
    """The JSON text hashed into keys: sorted keys, no whitespace, so equal configs hash equally."""
    return json.dumps(value, sort_keys=True, separators=(",", ":"), default=_json_default)


def _json_default(value: object) -> object:
    if isinstance(value, Path):
        return str(value)
    if hasattr(value, "item"):
        return value.item()  # numpy scalars
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def config_key(value: Any, length: int = 16) -> str:
    """A short hex digest of the canonical JSON of ``value``."""
    return hashlib.sha256(canonical_json(value).encode()).hexdigest()[:length]


@dataclass(frozen=True, eq=False)
class Node:
    """One cached step: ``kind`` names the function, ``config`` its resolved parameters."""

    kind: str
    config: Mapping[str, Any]
    deps: Mapping[str, Node] = field(default_factory=dict)

    @property
    def key(self) -> str:
        cached = self.__dict__.get("_key")
        if cached is None:
            cached = config_key(
                {"kind": self.kind, "config": self.config, "deps": {n: d.key for n, d in self.deps.items()}}
            )
            object.__setattr__(self, "_key", cached)
        return str(cached)

    @property
    def label(self) -> str:
        return f"{self.kind}/{self.key}"

    def walk(self) -> Iterator[Node]:
        """This node and everything it depends on, dependencies first (each once)."""
        seen: set[str] = set()

        def visit(node: Node) -> Iterator[Node]:
            if node.key in seen:
                return
            seen.add(node.key)
            for dep in node.deps.values():
                yield from visit(dep)
            yield node

        yield from visit(self)

    def spec(self) -> NodeSpec:
        return NodeSpec(
            kind=self.kind,
            key=self.key,
            config=json.loads(canonical_json(self.config)),
            deps={name: (dep.kind, dep.key) for name, dep in self.deps.items()},
        )


@dataclass(frozen=True)
class NodeSpec:
    """What a worker needs to run a node: plain data, cheap to send to another process or machine."""

    kind: str
    key: str
    config: dict[str, Any]
    deps: dict[str, tuple[str, str]]


def node_dir(cache: Path, kind: str, key: str) -> Path:
    return Path(cache) / kind / key


def node_done(cache: Path, kind: str, key: str) -> bool:
    return (node_dir(cache, kind, key) / NODE_FILE).exists()


def read_node(cache: Path, kind: str, key: str) -> dict[str, Any]:
    file = node_dir(cache, kind, key) / NODE_FILE
    try:
        return dict(json.loads(file.read_text()))
    except (OSError, json.JSONDecodeError) as exc:
        raise ConfigError(f"{file}: unreadable node record ({exc})") from exc


def _node_function(kind: str) -> NodeFunction:
    if kind not in NODE_KINDS:
        import trajbackdoor.experiments.kinds  # noqa: F401  (registers the toolkit's kinds)
    if kind not in NODE_KINDS:
        raise ConfigError(f"unknown node kind {kind!r}; known: {sorted(NODE_KINDS)}")
    return NODE_KINDS[kind]


def _temporary_dir(final: Path) -> Path:
    return final.with_name(f".{final.name}.tmp-{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:8]}")


#: Node kinds whose work directory survives a kill or a failure (``.<key>.partial``), so that the
#: next attempt continues it: a training resumes from its last epoch's checkpoint instead of
#: restarting (hours at the long scale), and so does a defense's training (masking, a retraining
#: after a removal, its control: ``kinds.TRAINING_DIR``); a closed-loop grid skips the episodes it has done.
RESUMABLE_KINDS = frozenset({"train", "defense", "defense-control", "closed-loop"})


def partial_dir(final: Path) -> Path:
    """The work directory a resumable node keeps between attempts (renamed to ``final`` when done)."""
    return final.with_name(f".{final.name}.partial")


def execute_node(spec: NodeSpec, cache: str, threads: int = 1) -> dict[str, Any]:
    """Run one node unless it is done; returns its record. Top-level so that workers can import it.

    Raises whatever the node function raises; the temporary directory is removed then.
    """
    from trajbackdoor.core.io import code_version

    cache_path = Path(cache)
    final = node_dir(cache_path, spec.kind, spec.key)
    if (final / NODE_FILE).exists():
        return read_node(cache_path, spec.kind, spec.key)
    _limit_threads(threads)
    inputs: dict[str, NodeOutput] = {}
    for name, (kind, key) in spec.deps.items():
        if not node_done(cache_path, kind, key):
            raise ConfigError(f"{node_dir(cache_path, kind, key)}: dependency {name!r} is not done")
        record = read_node(cache_path, kind, key)
        inputs[name] = NodeOutput(node_dir(cache_path, kind, key), record["result"], record["config"])
    from trajbackdoor.experiments.pack import require_packed_inputs

    require_packed_inputs(spec.kind, inputs)
    final.parent.mkdir(parents=True, exist_ok=True)
    resumable = spec.kind in RESUMABLE_KINDS
    tmp = partial_dir(final) if resumable else _temporary_dir(final)
    tmp.mkdir(exist_ok=resumable)
    started = time.time()
    try:
        result = _node_function(spec.kind)(NodeContext(spec.config, inputs, tmp, threads))
        record = {
            "kind": spec.kind,
            "key": spec.key,
            "config": spec.config,
            "seed": spec.config.get("seed"),
            "split": spec.config.get("split"),
            "deps": {name: {"kind": kind, "key": key} for name, (kind, key) in spec.deps.items()},
            "result": result,
            "code_version": code_version(),
            "elapsed_s": round(time.time() - started, 3),
            "host": socket.gethostname(),
        }
        (tmp / NODE_FILE).write_text(json.dumps(record, indent=2, sort_keys=True, default=_json_default) + "\n")
        try:
            os.rename(tmp, final)
        except OSError:
            if not (final / NODE_FILE).exists():
                raise
            shutil.rmtree(tmp, ignore_errors=True)  # another worker finished the same node first
            return read_node(cache_path, spec.kind, spec.key)
        return record
    except BaseException:
        if not resumable:
            shutil.rmtree(tmp, ignore_errors=True)
        raise


#: the environment variable that tells a node process the PID of the worker that started it
PARENT_ENV = "TRAJBACKDOOR_NODE_PARENT"

#: Node kinds run in a fresh Python process each (see :func:`execute`); a ``defense`` node too when it
#: trains (:func:`runs_isolated`).
ISOLATED_KINDS = frozenset({"train", "defense-control"})


def runs_isolated(spec: NodeSpec) -> bool:
    """Whether :func:`execute` runs ``spec`` in a fresh process: every node that trains a model."""
    if spec.kind == "defense":
        from trajbackdoor.experiments.kinds import defense_trains

        return defense_trains(spec.config)
    return spec.kind in ISOLATED_KINDS


class NodeFailed(TrajBackdoorError):
    """A node run in its own process failed; carries the child's traceback."""

    def __init__(self, message: str, child_traceback: str = ""):
        super().__init__(message)
        self.child_traceback = child_traceback


def execute(spec: NodeSpec, cache: str, threads: int = 1) -> dict[str, Any]:
    """Run a node the way the executors do: one that trains (:func:`runs_isolated`) in a fresh process.

    Why: measured here, a model trained in a process that did other work before (built a dataset,
    trained another model) differs slightly (~1e-3 in its weights) from one trained in a fresh
    process, so a resumed grid, whose processes see other histories, would not reproduce an
    uninterrupted one. A fresh interpreter per training node makes the result a function of the
    node's config alone (on a given machine and library versions).
    """
    if not runs_isolated(spec) or node_done(Path(cache), spec.kind, spec.key):
        return execute_node(spec, cache, threads)
    payload = json.dumps({"spec": asdict(spec), "cache": str(cache), "threads": threads})
    with tempfile.TemporaryDirectory(prefix="trajbackdoor-node-") as tmp:
        error_file = Path(tmp) / "error.json"
        result = subprocess.run(
            [sys.executable, "-m", "trajbackdoor.experiments.tasks", str(error_file)],
            input=payload,
            text=True,
            capture_output=True,
            check=False,
            env={**os.environ, PARENT_ENV: str(os.getpid())},
        )
        if result.returncode != 0:
            if error_file.exists():
                info = json.loads(error_file.read_text())
                raise NodeFailed(info["error"], info.get("traceback", ""))
            tail = " | ".join(result.stderr.strip().splitlines()[-5:])
            raise NodeFailed(f"node process for {spec.kind}/{spec.key} exited with status {result.returncode}: {tail}")
    return read_node(Path(cache), spec.kind, spec.key)


def _main(argv: list[str]) -> int:
    """Child side of :func:`execute`: a node spec as JSON on stdin; errors go to the file ``argv[0]``."""
    parent = os.environ.get(PARENT_ENV, "")
    if parent.isdigit():  # end with the worker that started this process, however it ends
        from trajbackdoor.core.processes import die_with_parent

        die_with_parent(int(parent))
    values = json.loads(sys.stdin.read())
    raw = values["spec"]
    spec = NodeSpec(raw["kind"], raw["key"], raw["config"], {k: (v[0], v[1]) for k, v in raw["deps"].items()})
    try:
        execute_node(spec, values["cache"], int(values["threads"]))
    except Exception as exc:
        Path(argv[0]).write_text(json.dumps(error_record(exc)))
        return 1
    return 0


def _limit_threads(threads: int) -> None:
    """Pin intra-op threads, so that results do not depend on how many jobs share the machine."""
    os.environ["OMP_NUM_THREADS"] = str(threads)
    try:
        import torch

        if torch.get_num_threads() != threads:
            torch.set_num_threads(threads)
    except ImportError:  # pragma: no cover - torch is a hard dependency
        pass


def format_error(exc: BaseException) -> str:
    """One line for the table, the traceback tail for the error record."""
    return f"{type(exc).__name__}: {exc}"


def error_record(exc: BaseException) -> dict[str, str]:
    if isinstance(exc, NodeFailed):
        return {"error": str(exc), "traceback": exc.child_traceback}
    return {
        "error": format_error(exc),
        "traceback": "".join(traceback.format_exception(type(exc), exc, exc.__traceback__))[-8000:],
    }


def remove_stale_temporaries(cache: Path) -> int:
    """Delete the temporary directories of killed workers of this host; returns how many."""
    host = socket.gethostname()
    removed = 0
    if not Path(cache).is_dir():
        return 0
    for kind_dir in Path(cache).iterdir():
        if not kind_dir.is_dir():
            continue
        for tmp in kind_dir.glob(".*.tmp-*"):
            _, _, tail = tmp.name.partition(".tmp-")
            parts = tail.rsplit("-", 2)
            if len(parts) != 3 or parts[0] != host or not parts[1].isdigit():
                continue
            if _pid_alive(int(parts[1])):
                continue
            shutil.rmtree(tmp, ignore_errors=True)
            removed += 1
    return removed


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


if __name__ == "__main__":
    # run the imported module's _main, not this __main__ copy, so that kinds register in one registry
    from trajbackdoor.experiments import tasks as _tasks

    sys.exit(_tasks._main(sys.argv[1:]))
