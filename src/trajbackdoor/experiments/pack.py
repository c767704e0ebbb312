"""A grid's results folder without what it rebuilds: the part worth keeping in git between machines.

A results folder (see :mod:`trajbackdoor.experiments.runner`) holds the datasets and their poisoned
copies, hundreds of MB that the grid rebuilds bit for bit from their seeded configs, beside what
took the hours: the trained models, their learning curves, the evaluations and every run's record.
A grid that runs across several sittings on machines that do not outlive them (the ``long`` scale on
2 cores) keeps the second part and nothing else. :func:`pack_results` copies it:

- every run record (``<recipe>/<run key>/``) and the results table;
- every finished node except datasets and poisoned datasets; a finished training without its
  Lightning checkpoint (weights, optimizer and schedule state: only a training in progress resumes
  from one) and, by default, with the weights a later grid reads of it: the best weights
  (``best.pt``, 1.17 MB for the ``small`` model), which the defenses, the fine-tuning defenses,
  the qualitative scenes and the baseline blocks read; the last weights are read only by a protocol
  node evaluating the model (its ``<block>@last`` rows). A poisoned model's protocol nodes are done
  in the packed runs, so it keeps its best weights alone; a clean model (a protocol's baseline) keeps
  both, since every later grid evaluates it again (its 0 % run with a new trigger, TAR or noise),
  and so does a training that no finished protocol has evaluated yet (a run killed between its
  training and its evaluation). ``weights=("best", "last")`` keeps both everywhere, ``weights=()``
  none but those (a pack for the report only: the report reads no weights);
- of every other finished node, all but the model files in it (``*.ckpt``, ``*.pt``): the runs a
  retraining or repairing defense trained (``defense/retrained-run/``, ``defense/repaired-run/``: 1.2 MB
  of weights, 3.3 MB of Lightning checkpoint for the ``small`` model) are read by no later node and no
  report (they read the defense's ``report.json`` and ``samples.parquet``, which are kept); the original
  results folder has them; so are the datasets they retrained on (``filtered-dataset/``: the training set
  without the flagged rows, an overlay of 2.5 MB for the ``long`` data, rebuilt by the retraining alone);
- of a closed-loop grid (node kind ``closed-loop``), its table and manifest, but not its episode traces
  (``<grid>/episodes/``, one folder of CSVs per episode: 82 MB in 8,000 small files, 103 MB on disk, for
  the ``long`` recipe's 2,000 episodes, which the per-file guard below would never catch) unless
  ``episodes``: the report then shows the closed-loop table without the speed figure and the storyboard,
  which read them;
- with ``partials``, the trainings in progress (``.<key>.partial``) whole, so that they resume from
  their last epoch instead of restarting. Off by default: their checkpoint holds the optimizer state.

A pack meant for git stays small by a guard: a file larger than ``max_file_mb`` (1.5 MB by default;
a training in progress's ``last.ckpt`` is ~3.5 MB for the ``small`` model, the ``paper`` model's
weights 5.9 MB) refuses the whole pack, naming the files, before anything is written; ``max_file_mb
= None`` lifts it (a copy between machines, not for git), and ``drop_large_weights`` leaves the
finished trainings' weights over the limit out instead (recorded as below).

What was left out of a finished training is written into ``packed.json`` beside its ``node.json``,
so that a later node that needs it fails with that reason (:func:`require_weights`) instead of
reading a training without it as one that never had it: the protocol would otherwise evaluate the
best weights alone and record a result without its ``@last`` blocks.

The packed folder is a results folder: ``experiment run --out PACKED`` resumes the grid in it (it
rebuilds the datasets first), and ``report PACKED`` writes its report, learning curves included.

A grid packed between sittings (``update=True``) adds to an earlier pack what it lacks: the nodes the pack
does not have, each renamed into place whole (a killed update leaves every node complete or absent), then
the run records, replaced file by file, and the results table, rebuilt from the merged records (the grid's
own may predate its last runs: a killed runner writes its table only at its end). A node the pack has is
kept as it is, never rewritten: the committed store does not churn, and a training packed earlier keeps
the weights it was packed with (a clean model keeps its last weights even if the new pack would leave them
out). A training in progress packed earlier (``partials``) is replaced by its newer state, and removed once
it is finished.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from trajbackdoor.core.errors import ConfigError
from trajbackdoor.core.io import atomic_directory
from trajbackdoor.experiments.registry import NODE_FILE, NodeOutput
from trajbackdoor.experiments.runner import CACHE_DIR, write_results_table
from trajbackdoor.training.config import LAST_CHECKPOINT, WEIGHTS

#: node kinds rebuilt from their configs (seeded, byte-identical), never packed
REBUILT_KINDS = frozenset({"dataset", "poison"})
#: what a finished training leaves out: the Lightning checkpoint (weights, optimizer and schedule state)
FINISHED_TRAINING_SKIPS = frozenset({"run/checkpoints"})
#: the weights a finished training keeps by default: the ones a later grid reads (see the module docstring)
DEFAULT_WEIGHTS = ("best",)
#: the largest file a pack for git takes (MB); the ``small`` model's weights are 1.17 MB
DEFAULT_MAX_FILE_MB = 1.5
#: beside a packed training's node.json: what the pack left out of it
PACKED_FILE = "packed.json"
#: model files: Lightning checkpoints (weights, optimizer and schedule state) and weights
MODEL_SUFFIXES = frozenset({".ckpt", ".pt"})
#: the overlay a retraining defense (or its control) retrained on: read by its retraining alone, 2.5 MB each
FILTERED_DATASET = "filtered-dataset"
#: the node kind whose episode traces (``<grid>/episodes/``) a pack leaves out unless asked
CLOSED_LOOP_KIND = "closed-loop"


def _episodes_folder(relative: Path) -> Path | None:
    """The ``.../episodes`` folder a file of a closed-loop node lies in (one trace file per episode), or None."""
    parts = relative.parts
    return Path(*parts[: parts.index("episodes") + 1]) if "episodes" in parts[:-1] else None


@dataclass
class PackSummary:
    out: Path
    runs: int = 0
    nodes: dict[str, int] = field(default_factory=dict)
    partials: int = 0
    skipped_rebuilt: int = 0
    bytes: int = 0
    #: weight files left out of finished trainings (best.pt / last.pt), and their bytes
    dropped_weights: int = 0
    dropped_bytes: int = 0
    #: the largest file packed (bytes) and its path relative to ``out``
    largest_file: tuple[int, str] = (0, "")
    #: packed trainings given the record of their training data they lacked (``run/attack.json``)
    recorded_attacks: int = 0
    #: model files (``*.ckpt``, ``*.pt``) left out of finished nodes other than trainings
    dropped_model_files: int = 0
    #: files of the datasets a retraining defense or its control retrained on (``filtered-dataset/``)
    dropped_filtered_files: int = 0
    #: an update: the finished nodes the earlier pack had, kept as they were
    kept_existing: int = 0
    #: closed-loop episodes whose traces were left out (``episodes=False``), and their bytes
    dropped_episodes: int = 0
    dropped_episode_bytes: int = 0


def _files(source: Path, skip: frozenset[str] = frozenset()) -> list[Path]:
    """The files under ``source``, relative to it, except those under a relative path in ``skip``."""
    return [
        path.relative_to(source)
        for path in sorted(source.rglob("*"))
        if path.is_file() and not any(path.relative_to(source).is_relative_to(skipped) for skipped in skip)
    ]


def _training_skips(weights: Sequence[str]) -> frozenset[str]:
    return FINISHED_TRAINING_SKIPS | {f"run/{which}.pt" for which in WEIGHTS if which not in weights}


def _done_with_last_weights(cache: Path) -> set[str]:
    """The keys of the trainings whose last weights no later node reads: evaluated by a finished protocol node
    (its ``model``) and the baseline of none (a clean model is evaluated again by every later grid)."""
    evaluated: set[str] = set()
    baselines: set[str] = set()
    for record_file in (cache / "protocol").glob(f"*/{NODE_FILE}"):
        try:
            deps = json.loads(record_file.read_text()).get("deps", {})
        except (OSError, json.JSONDecodeError) as exc:
            raise ConfigError(f"{record_file}: unreadable node record ({exc})") from exc
        for name, into in (("model", evaluated), ("baseline", baselines)):
            if deps.get(name, {}).get("kind") == "train":
                into.add(str(deps[name]["key"]))
    return evaluated - baselines


def _plan(
    results: Path, partials: bool, weights: Sequence[str], episodes: bool = False
) -> tuple[list[tuple[Path, Path]], dict[Path, list[str]], PackSummary]:
    """What to copy, as (source file, path relative to the pack) pairs; per packed node (relative folder), what
    was left out of it (paths relative to the node: a training's weights, a closed loop's episode traces); and
    the counts."""
    cache = results / CACHE_DIR
    summary = PackSummary(out=Path())
    copies: list[tuple[Path, Path]] = []
    dropped: dict[Path, list[str]] = {}
    # the run records and the results table: everything outside the cache but temporaries
    hidden = {entry.name for entry in results.iterdir() if entry.name.startswith(".")}
    copies += [(results / f, f) for f in _files(results, frozenset({CACHE_DIR, *hidden}))]
    summary.runs = sum(1 for _ in results.glob("*/*/result.json"))
    done_with_last = _done_with_last_weights(cache)
    for node in sorted(cache.glob("*/*")):
        kind = node.parent.name
        relative = Path(CACHE_DIR) / kind / node.name
        if node.name.startswith("."):  # a node in progress (or a killed worker's temporary)
            if partials and node.name.endswith(".partial"):
                copies += [(node / f, relative / f) for f in _files(node)]
                summary.partials += 1
        elif not (node / NODE_FILE).exists():
            continue
        elif kind in REBUILT_KINDS:
            summary.skipped_rebuilt += 1
        else:
            kept = weights if kind != "train" or node.name in done_with_last else WEIGHTS
            skip = _training_skips(kept) if kind == "train" else frozenset()
            files = _files(node, skip)
            if kind != "train":  # a defense's retrained or repaired run: no later node or report reads it
                kept_files = [f for f in files if f.suffix not in MODEL_SUFFIXES]
                summary.dropped_model_files += len(files) - len(kept_files)
                files = kept_files
                derived = [f for f in files if FILTERED_DATASET in f.parts[:-1]]  # what it retrained on
                summary.dropped_filtered_files += len(derived)
                files = [f for f in files if FILTERED_DATASET not in f.parts[:-1]]
            if kind == CLOSED_LOOP_KIND and not episodes:
                traces = sorted({_episodes_folder(f) for f in files} - {None}, key=str)
                if traces:
                    dropped[relative] = [str(folder) for folder in traces if folder is not None]
                    left_out = [f for f in files if _episodes_folder(f) is not None]
                    summary.dropped_episodes += sum(1 for f in left_out if f.name == "result.json")
                    summary.dropped_episode_bytes += sum((node / f).stat().st_size for f in left_out)
                    files = [f for f in files if _episodes_folder(f) is None]
            copies += [(node / f, relative / f) for f in files]
            summary.nodes[kind] = summary.nodes.get(kind, 0) + 1
            if kind == "train":
                left = [f"{w}.pt" for w in WEIGHTS if w not in kept and (node / "run" / f"{w}.pt").exists()]
                if left:
                    dropped[relative] = [f"run/{name}" for name in left]
                    summary.dropped_weights += len(left)
                    summary.dropped_bytes += sum((node / "run" / name).stat().st_size for name in left)
    return copies, dropped, summary


def _drop_large_weights(
    copies: list[tuple[Path, Path]], dropped: dict[Path, list[str]], summary: PackSummary, max_file_mb: float
) -> list[tuple[Path, Path]]:
    """``copies`` without the finished trainings' weight files over ``max_file_mb``; ``dropped`` and ``summary``
    record them."""
    kept = []
    weight_names = {f"{which}.pt" for which in WEIGHTS}
    for source, relative in copies:
        parts = relative.parts  # _cache/train/<key>/run/<which>.pt
        is_weights = len(parts) == 5 and parts[1] == "train" and parts[3] == "run" and parts[4] in weight_names
        if is_weights and not parts[2].startswith(".") and source.stat().st_size > max_file_mb * 1e6:
            dropped.setdefault(Path(*parts[:3]), []).append(f"run/{parts[4]}")
            summary.dropped_weights += 1
            summary.dropped_bytes += source.stat().st_size
            continue
        kept.append((source, relative))
    return kept


def pack_results(
    results: str | Path,
    out: str | Path,
    partials: bool = False,
    weights: Sequence[str] = DEFAULT_WEIGHTS,
    max_file_mb: float | None = DEFAULT_MAX_FILE_MB,
    drop_large_weights: bool = False,
    update: bool = False,
    episodes: bool = False,
) -> PackSummary:
    """Copy the part of the results folder ``results`` that its grid cannot rebuild into ``out`` (new; with
    ``update``, an earlier pack that gets what it lacks, see the module docstring).

    ``weights``: the weight files a finished training keeps (of ``best``, ``last``); ``max_file_mb``: refuse
    the pack if a file to copy is larger (None: no limit); ``drop_large_weights``: leave a finished training's
    weight file over that limit out instead (recorded like ``weights``: a node that needs it stops with an error
    naming it), e.g. the ``paper`` model's 5.9 MB weights of a grid whose later runs do not read them;
    ``episodes``: keep the closed-loop grids' episode traces (the report's closed-loop figures). Written
    under a temporary name and renamed: ``out`` is complete or absent, and a refused pack writes nothing.
    """
    results, out = Path(results), Path(out)
    cache = results / CACHE_DIR
    unknown = sorted(set(weights) - set(WEIGHTS))
    if unknown:
        raise ConfigError(f"--weights: unknown weights {', '.join(unknown)}; use some of {', '.join(WEIGHTS)}")
    if not cache.is_dir():
        raise ConfigError(f"{results}: not a results folder of `experiment run` (no {CACHE_DIR}/)")
    if update and not (out / CACHE_DIR).is_dir():
        raise ConfigError(f"{out}: not a pack to update (no {CACHE_DIR}/); leave out --update to pack anew")
    if not update and out.exists():
        raise ConfigError(f"{out}: exists; pack into a new folder, or pass --update to add to this pack")
    copies, dropped, summary = _plan(results, partials, weights, episodes)
    summary.out = out
    if update:
        copies = _new_to(out, results, copies, dropped, summary)
    if drop_large_weights and max_file_mb is not None:
        copies = _drop_large_weights(copies, dropped, summary, max_file_mb)
    sizes = [(source.stat().st_size, str(relative)) for source, relative in copies]
    if max_file_mb is not None:
        large = sorted((size, name) for size, name in sizes if size > max_file_mb * 1e6)
        if large:
            shown = "; ".join(f"{name} ({size / 1e6:.2f} MB)" for size, name in large[-5:][::-1])
            more = f" and {len(large) - 5} more" if len(large) > 5 else ""
            checkpoints = any(Path(name).name == Path(LAST_CHECKPOINT).name for _, name in large)
            hint = (
                "the trainings in progress (--partials) carry their optimizer state: leave them out for git"
                if checkpoints
                else "larger models' weights"
            )
            raise ConfigError(
                f"{results}: {len(large)} file(s) over the pack's limit of {max_file_mb:g} MB: {shown}{more} "
                f"({hint}); pass --max-file-mb with a larger limit, --drop-large-weights to leave such weights out "
                "(a node that needs them then stops, naming them), or --no-size-limit for a copy between machines "
                "that is not for git"
            )
    if update:
        for stale in out.glob(".update-*"):  # a killed update's staging folder: never merged, so nothing lost
            shutil.rmtree(stale, ignore_errors=True)
        stage = out / f".update-{os.getpid()}"
        try:
            summary.recorded_attacks = _write_pack(stage, cache, copies, dropped)
            _merge_into(stage, out)
            write_results_table(out)  # the table of the merged records (the grid's may predate its last runs)
        finally:
            shutil.rmtree(stage, ignore_errors=True)
    else:
        with atomic_directory(out) as tmp:
            summary.recorded_attacks = _write_pack(tmp, cache, copies, dropped)
    summary.bytes = sum(size for size, _ in sizes)
    summary.largest_file = max(sizes, default=(0, ""))
    return summary


def _write_pack(
    into: Path, cache: Path, copies: Sequence[tuple[Path, Path]], dropped: Mapping[Path, Sequence[str]]
) -> int:
    """Write the planned copies and the records of what was left out into ``into``; the trainings given the record
    of their training data (:func:`_record_training_data`)."""
    for source, relative in copies:
        destination = into / relative
        destination.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(source, destination)
    for node, names in dropped.items():
        record = {
            "dropped": list(names),
            "why": "left out by `experiment pack` (--weights, --drop-large-weights, --episodes); the original folder "
            "has them",
        }
        (into / node / PACKED_FILE).write_text(json.dumps(record, indent=2) + "\n")
    return _record_training_data(cache, into / CACHE_DIR)


def _node_of(relative: Path) -> Path | None:
    """The node folder (``_cache/<kind>/<key>``) a planned copy lies in, or None for a run record or the table."""
    parts = relative.parts
    return Path(*parts[:3]) if len(parts) > 3 and parts[0] == CACHE_DIR else None


def _new_to(
    pack: Path, results: Path, copies: list[tuple[Path, Path]], dropped: dict[Path, list[str]], summary: PackSummary
) -> list[tuple[Path, Path]]:
    """The planned copies an earlier ``pack`` lacks: not the files of a finished node it has (counted in
    ``summary.kept_existing``; what the plan would have left out of them is no longer counted)."""
    planned = {node for node in (_node_of(relative) for _, relative in copies) if node is not None}
    kept = {node for node in planned if not node.name.startswith(".") and (pack / node).is_dir()}
    summary.kept_existing = len(kept)
    for node in kept:
        kind = node.parts[1]
        summary.nodes[kind] -= 1
        if not summary.nodes[kind]:
            del summary.nodes[kind]
        names = [name for name in dropped.pop(node, []) if name.endswith(".pt")]  # episodes: counted as packed
        summary.dropped_weights -= len(names)
        summary.dropped_bytes -= sum((results / node / name).stat().st_size for name in names)
    return [(source, relative) for source, relative in copies if _node_of(relative) not in kept]


def _merge_into(stage: Path, pack: Path) -> None:
    """Move the staged nodes into ``pack`` (each renamed whole), then replace its run records and table file by
    file; a training in progress the pack held is replaced by its newer state, or removed once finished."""
    staged_cache = stage / CACHE_DIR
    for node in sorted(staged_cache.glob("*/*")):
        target = pack / CACHE_DIR / node.parent.name / node.name
        target.parent.mkdir(parents=True, exist_ok=True)
        if target.exists():  # only a training in progress: the pack's older state of it
            shutil.rmtree(target)
        os.replace(node, target)
    for partial in sorted((pack / CACHE_DIR).glob("*/.*.partial")):
        if (partial.parent / partial.name.removeprefix(".").removesuffix(".partial") / NODE_FILE).exists():
            shutil.rmtree(partial)
    for file in sorted(p for p in stage.rglob("*") if p.is_file() and not p.is_relative_to(staged_cache)):
        target = pack / file.relative_to(stage)
        target.parent.mkdir(parents=True, exist_ok=True)
        os.replace(file, target)


def _record_training_data(cache: Path, packed_cache: Path) -> int:
    """Give each packed training without ``run/attack.json`` (trained before runs recorded it) one, from its data node.

    Why at pack time: the pack leaves the datasets out, and a packed model is then evaluated on another
    machine from its own record (:mod:`trajbackdoor.training.attack_record`); here the data node is still
    on disk. A training whose data node is gone keeps going without (``evaluate --training-data``).
    """
    from trajbackdoor.data.dataset import load_dataset
    from trajbackdoor.training.attack_record import ATTACK_FILE, record_training_data

    recorded = 0
    for node_file in sorted((packed_cache / "train").glob(f"*/{NODE_FILE}")):
        run = node_file.parent / "run"
        if not run.is_dir() or (run / ATTACK_FILE).exists():
            continue
        dep = json.loads(node_file.read_text()).get("deps", {}).get("data", {})
        data = cache / str(dep.get("kind")) / str(dep.get("key")) / "dataset"
        if (data / "dataset.json").exists():
            record_training_data(run, load_dataset(data))
            recorded += 1
    return recorded


#: node kind -> its training dependencies -> the weights it reads of them (see :func:`require_packed_inputs`)
WEIGHTS_READ: dict[str, dict[str, tuple[str, ...]]] = {
    "protocol": {"model": ("best", "last"), "baseline": ("best",)},
    "defense": {"model": ("best",)},
    "defense-control": {"model": ("best",)},
    "effect": {"model": ("best",)},
    "qualitative": {"model": ("best",)},
}


def require_packed_inputs(kind: str, inputs: Mapping[str, NodeOutput]) -> None:
    """Before a node of ``kind`` runs: refuse it if a training it reads (``inputs``: its finished dependencies)
    was packed without the weights it reads (:data:`WEIGHTS_READ`)."""
    for name, weights in WEIGHTS_READ.get(kind, {}).items():
        if name in inputs and "run" in inputs[name].result:
            require_weights(inputs[name].file("run"), weights)


def require_weights(run_dir: str | Path, weights: Sequence[str]) -> None:
    """Refuse a training packed without some of ``weights`` (``best``, ``last``), naming what was left out.

    The runner calls it before a node that reads a training (:func:`require_packed_inputs`), so that a pack
    without the last weights is a clear error, not a result without its ``@last`` blocks. A training that
    never had ``last.pt`` (trained before it was kept) has no ``packed.json`` and passes.
    """
    record_file = Path(run_dir).parent / PACKED_FILE
    if not record_file.is_file():
        return
    try:
        dropped = {Path(name).name for name in json.loads(record_file.read_text()).get("dropped", [])}
    except (OSError, json.JSONDecodeError) as exc:
        raise ConfigError(f"{record_file}: unreadable pack record ({exc})") from exc
    missing = [which for which in weights if f"{which}.pt" in dropped]
    if missing:
        files = ", ".join(f"{which}.pt" for which in missing)
        raise ConfigError(
            f"{Path(run_dir)}: {files} left out when this results folder was packed (experiment pack --weights); "
            f"this node needs it: pack the original results again with --weights {','.join(WEIGHTS)}, or delete "
            f"{Path(run_dir).parent} to train the model again"
        )
