"""Where a grid stands: its runs done, failed and to do, its nodes per kind, the node time spent and left.

A long grid (issue 31's ran for days on two cores, across machines) is planned against a budget of
hours, so the question before each sitting is "what is left, and how long will it take". This module
answers it from the results folder alone, without running or locking anything: a node is done when its
``node.json`` exists, in progress when a killed or running attempt left its partial directory, and to
do otherwise. Its cost is the ``elapsed_s`` that :func:`~trajbackdoor.experiments.tasks.execute_node`
records; what is left is estimated from the median cost of the done nodes of the same kind (the grid's
own first, the folder's when the grid has none done yet), so the estimate carries the load the done
nodes ran under. A training in progress counts the share of its epochs that its ``log.csv`` holds.
"""

from __future__ import annotations

import json
import statistics
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from trajbackdoor.core.errors import ConfigError
from trajbackdoor.experiments.recipes import Run
from trajbackdoor.experiments.registry import NODE_FILE
from trajbackdoor.experiments.runner import CACHE_DIR, run_dir, run_finished
from trajbackdoor.experiments.tasks import Node, node_dir, partial_dir


@dataclass(frozen=True)
class KindStatus:
    """The nodes of one kind that a grid needs."""

    kind: str
    done: int
    in_progress: int
    to_do: int
    #: Summed ``elapsed_s`` of the done nodes (a node shared with another grid counts in both).
    spent_s: float
    #: Median ``elapsed_s`` of a done node of this kind (None: none done, here or in the folder).
    per_node_s: float | None
    #: Node seconds left: the nodes to do plus the unfinished share of those in progress (None: unknown).
    left_s: float | None


@dataclass(frozen=True)
class GridStatus:
    runs_done: int
    runs_failed: int
    runs_to_do: int
    kinds: tuple[KindStatus, ...]

    @property
    def spent_s(self) -> float:
        return sum(kind.spent_s for kind in self.kinds)

    @property
    def left_s(self) -> float | None:
        """Node seconds left, or None when a kind with work left has no done node to estimate it from."""
        if any(kind.left_s is None for kind in self.kinds):
            return None
        return sum(kind.left_s or 0.0 for kind in self.kinds)

    def wall_left_s(self, jobs: int) -> float | None:
        """Wall seconds left with ``jobs`` nodes at a time (an optimistic bound: dependencies serialise)."""
        left = self.left_s
        return None if left is None else left / max(jobs, 1)


def grid_status(runs: Sequence[Run], out: str | Path) -> GridStatus:
    """The status of ``runs`` (one expanded grid) in the results folder ``out``."""
    out = Path(out)
    cache = out / CACHE_DIR
    if not out.is_dir():
        raise ConfigError(f"{out}: no results directory")
    finished = [run_finished(out, run) for run in runs]
    failed = [
        not done and (run_dir(out, run) / "error.json").exists() for run, done in zip(runs, finished, strict=True)
    ]
    nodes: dict[str, Node] = {}
    for run in runs:
        for node in run.node.walk():
            nodes.setdefault(node.key, node)

    costs: dict[str, list[float]] = {}  # kind -> elapsed_s of its done nodes
    left_nodes: dict[str, list[tuple[str, float, bool]]] = {}  # kind -> (cost group, share left, started)
    group_costs: dict[str, list[float]] = {}
    for node in nodes.values():
        group = _cost_group(node.kind, node.config)
        costs.setdefault(node.kind, [])
        left_nodes.setdefault(node.kind, [])
        directory = node_dir(cache, node.kind, node.key)
        record = _read_record(directory / NODE_FILE)
        if record is not None:
            cost = float(record.get("elapsed_s") or 0.0)
            costs[node.kind].append(cost)
            group_costs.setdefault(group, []).append(cost)
        elif partial_dir(directory).is_dir():
            left_nodes[node.kind].append((group, 1.0 - _share_done(node, partial_dir(directory)), True))
        else:
            left_nodes[node.kind].append((group, 1.0, False))

    medians = {group: statistics.median(found) for group, found in group_costs.items()}
    wanted = {group for pending in left_nodes.values() for group, _, _ in pending}
    missing = wanted - set(medians)
    if any(group.endswith(RETRAINS) for group in missing):
        missing |= {"train"} - set(medians)
    medians.update(_folder_medians(cache, missing))
    if "train" in medians:  # a retraining defense none of which is done yet costs about one training
        for group in wanted - set(medians):
            if group.endswith(RETRAINS):
                medians[group] = medians["train"]

    kinds = []
    for kind, done in costs.items():
        pending = left_nodes[kind]
        estimates = [medians.get(group) for group, _, _ in pending]
        left = None
        if all(estimate is not None for estimate in estimates):
            left = sum(share * (estimate or 0.0) for (_, share, _), estimate in zip(pending, estimates, strict=True))
        in_progress = sum(started for _, _, started in pending)
        per_node = statistics.median(done) if done else (estimates[0] if len(set(estimates)) == 1 else None)
        kinds.append(
            KindStatus(
                kind=kind,
                done=len(done),
                in_progress=in_progress,
                to_do=len(pending) - in_progress,
                spent_s=sum(done),
                per_node_s=per_node,
                left_s=left,
            )
        )
    return GridStatus(sum(finished), sum(failed), len(runs) - sum(finished) - sum(failed), tuple(kinds))


#: The suffix of the cost group of a node that retrains a model.
RETRAINS = "(retrains)"


def _cost_group(kind: str, config: Mapping[str, Any]) -> str:
    """Nodes whose costs estimate each other. A defense's cost is its method's (off-road checks take seconds,
    masking trains a model); a defense's control (a random removal of the same size, retrained the same way)
    costs about what its defense's retraining does. Every other kind is one group."""
    if kind == "defense":
        return f"defense {config.get('label')} {RETRAINS if config.get('retrain') else ''}".strip()
    if kind == "defense-control":
        return f"defense {config.get('of')} {RETRAINS}"
    return kind


def _read_record(file: Path) -> dict[str, Any] | None:
    try:
        return dict(json.loads(file.read_text()))
    except FileNotFoundError:
        return None
    except (OSError, json.JSONDecodeError) as exc:
        raise ConfigError(f"{file}: unreadable node record ({exc})") from exc


def _folder_medians(cache: Path, groups: set[str]) -> dict[str, float]:
    """The median cost of every done node of ``groups`` in the folder (another grid's: the same models)."""
    if not groups:
        return {}
    costs: dict[str, list[float]] = {}
    for file in sorted(cache.glob(f"*/*/{NODE_FILE}")):
        record = _read_record(file)
        if record is None:
            continue
        group = _cost_group(str(record.get("kind", file.parent.parent.name)), record.get("config") or {})
        if group in groups:
            costs.setdefault(group, []).append(float(record.get("elapsed_s") or 0.0))
    return {group: statistics.median(found) for group, found in costs.items()}


def _share_done(node: Node, partial: Path) -> float:
    """The share of a node in progress that is done: a training's epochs in its log (a defense's retraining: its
    model's schedule, in ``kinds.TRAINING_DIR``), else nothing."""
    from trajbackdoor.experiments.kinds import TRAINING_DIR

    if node.kind == "train":
        epochs, log = node.config.get("train", {}).get("epochs"), partial / "run" / "log.csv"
    elif "model" in node.deps:
        epochs, log = node.deps["model"].config.get("train", {}).get("epochs"), partial / TRAINING_DIR / "log.csv"
    else:
        return 0.0
    if not epochs or not log.exists():
        return 0.0
    rows = max(len(log.read_text().splitlines()) - 1, 0)  # a header, then one row per finished epoch
    return min(rows / int(epochs), 0.99)
