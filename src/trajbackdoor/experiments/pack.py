"""A grid's results folder without what it rebuilds: the part worth keeping in git between machines.

A results folder (see :mod:`trajbackdoor.experiments.runner`) holds the datasets and their poisoned
copies, hundreds of MB that the grid rebuilds bit for bit from their seeded configs, beside what
took the hours: the trained models, their learning curves, the evaluations and every run's record.
A grid that runs across several sittings on machines that do not outlive them (the ``long`` scale on
2 cores) keeps the second part and nothing else. :func:`pack_results` copies it:

- every run record (``<recipe>/<run key>/``) and the results table;
- every finished node except datasets and poisoned datasets; a training without its Lightning
  checkpoint (only a training in progress resumes from one) but with its best and last weights, so
  the clean model that every pending run is compared with is not trained again;
- with ``partials``, the trainings in progress (``.<key>.partial``) whole, so that they resume from
  their last epoch instead of restarting.

The packed folder is a results folder: ``experiment run --out PACKED`` resumes the grid in it (it
rebuilds the datasets first), and ``report PACKED`` writes its report, learning curves included.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass, field
from pathlib import Path

from trajbackdoor.core.errors import ConfigError
from trajbackdoor.core.io import atomic_directory
from trajbackdoor.experiments.registry import NODE_FILE
from trajbackdoor.experiments.runner import CACHE_DIR

#: node kinds rebuilt from their configs (seeded, byte-identical), never packed
REBUILT_KINDS = frozenset({"dataset", "poison"})
#: what a finished training leaves out: the Lightning checkpoint (weights, optimizer and schedule state)
FINISHED_TRAINING_SKIPS = frozenset({"run/checkpoints"})


@dataclass
class PackSummary:
    out: Path
    runs: int = 0
    nodes: dict[str, int] = field(default_factory=dict)
    partials: int = 0
    skipped_rebuilt: int = 0
    bytes: int = 0


def _copy_tree(source: Path, target: Path, skip: frozenset[str] = frozenset()) -> int:
    """Copy the files under ``source`` into ``target``, except those under a relative path in ``skip``;
    returns the bytes copied."""
    copied = 0
    for path in sorted(source.rglob("*")):
        relative = path.relative_to(source)
        if not path.is_file() or any(relative.is_relative_to(skipped) for skipped in skip):
            continue
        destination = target / relative
        destination.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(path, destination)
        copied += path.stat().st_size
    return copied


def pack_results(results: str | Path, out: str | Path, partials: bool = False) -> PackSummary:
    """Copy the part of the results folder ``results`` that its grid cannot rebuild into ``out`` (new).

    Written under a temporary name and renamed: ``out`` is complete or absent.
    """
    results, out = Path(results), Path(out)
    cache = results / CACHE_DIR
    if not cache.is_dir():
        raise ConfigError(f"{results}: not a results folder of `experiment run` (no {CACHE_DIR}/)")
    if out.exists():
        raise ConfigError(f"{out}: exists; pack into a new folder")
    summary = PackSummary(out=out)
    with atomic_directory(out) as tmp:
        # the run records and the results table: everything outside the cache but temporaries
        hidden = {entry.name for entry in results.iterdir() if entry.name.startswith(".")}
        summary.bytes += _copy_tree(results, tmp, frozenset({CACHE_DIR, *hidden}))
        summary.runs = sum(1 for _ in results.glob("*/*/result.json"))
        for node in sorted(cache.glob("*/*")):
            kind = node.parent.name
            target = tmp / CACHE_DIR / kind / node.name
            if node.name.startswith("."):  # a node in progress (or a killed worker's temporary)
                if partials and node.name.endswith(".partial"):
                    summary.bytes += _copy_tree(node, target)
                    summary.partials += 1
            elif not (node / NODE_FILE).exists():
                continue
            elif kind in REBUILT_KINDS:
                summary.skipped_rebuilt += 1
            else:
                summary.bytes += _copy_tree(node, target, FINISHED_TRAINING_SKIPS if kind == "train" else frozenset())
                summary.nodes[kind] = summary.nodes.get(kind, 0) + 1
    return summary
