"""Writing a payload as the workbench page: a folder that opens from disk, no server, no external library.

Layout of the output folder::

    index.html              the page (fixed: no data is written into it)
    workbench.js, .css      the code that draws the scenes (see :mod:`trajbackdoor.workbench.assets`)
    data/index.js           the item list: ids, splits, scores, flags, clusters; panel names; facts
    data/chunk-NNNNN.js     the scenes of ``chunk_size`` items in page order, loaded when first shown
    data/truth-NNNNN.js     the manifest's truth of the same items, loaded only on "reveal"

A closed-loop replay (:mod:`trajbackdoor.workbench.episodes`) writes the same folder with
``replay.js`` instead of ``workbench.js``, ``data/index.js`` listing the episodes (cell, seed, status,
headline metrics) and ``data/chunk-NNNNN.js`` holding the traces of ``chunk_size`` episodes.

Items are in page order: highest score first (NaN last), ties by the source's order. The data files
are JavaScript that calls a registration function with JSON (``<`` escaped so no string can close a
tag), because a browser refuses ``fetch`` of ``file://`` URLs but runs ``<script>`` tags.
"""

from __future__ import annotations

import hashlib
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
from rich.progress import track

from trajbackdoor.core.io import atomic_directory, check_output_free
from trajbackdoor.data.dataset import AGENT_TYPES
from trajbackdoor.workbench import assets
from trajbackdoor.workbench.episodes import ReplayPayload, list_entry
from trajbackdoor.workbench.payload import WorkbenchPayload, encode_panel_items, encode_panel_truth

#: Items per data chunk: a chunk of SUMO scenes is ~0.3 MB, parsed in a few milliseconds.
DEFAULT_CHUNK_SIZE = 100
#: Episodes per data chunk of a replay: a 14 s episode is ~10-30 kB of JSON.
REPLAY_CHUNK_SIZE = 10
#: Cluster labelings kept for the page's cluster filter (all k would make the index heavy).
CLUSTER_KS = (2, 3, 4, 5, 6, 8, 10, 15, 20, 30, 40, 50)


def page_order(scores: np.ndarray) -> np.ndarray:
    """Item indices by decreasing score, NaN last, ties in the given order."""
    scores = np.asarray(scores, dtype=np.float64)
    key = np.where(np.isnan(scores), np.inf, -scores)
    return np.argsort(key, kind="stable")


def js_call(function: str, *args: Any, parse: bool = False) -> str:
    """``function(arg, ...);`` with each argument as JSON safe inside a page (no ``<``, ASCII only).

    ``parse``: the last argument as ``JSON.parse("...")``: V8 parses JSON faster than an object literal
    of the same data (its own advice for large data), which is what a chunk of scenes is.
    """
    parts = [json.dumps(arg, ensure_ascii=True, separators=(",", ":"), allow_nan=False) for arg in args]
    if parse and parts:
        parts[-1] = f"JSON.parse({json.dumps(parts[-1])})"
    return f"{function}({','.join(parts)});\n".replace("<", "\\u003c")


def _scores_json(scores: np.ndarray) -> list[float | None]:
    return [None if not np.isfinite(s) else float(f"{s:.6g}") for s in np.asarray(scores, dtype=np.float64)]


def index_payload(payload: WorkbenchPayload, order: np.ndarray, chunk_size: int) -> dict[str, Any]:
    """The page's item list (``data/index.js``) in page order."""
    splits = sorted(set(payload.splits.tolist()))
    split_code = {name: i for i, name in enumerate(splits)}
    kept_ks = [k for k in sorted(payload.clusters) if k in CLUSTER_KS] or sorted(payload.clusters)[:10]
    key_source = f"{payload.source}|{payload.kind}|{len(payload)}|{time.time_ns()}"
    return {
        "key": hashlib.sha256(key_source.encode()).hexdigest()[:16],
        "kind": payload.kind,
        "title": payload.title,
        "source": payload.source,
        "facts": [[key, value] for key, value in payload.facts.items()],
        "scoreName": payload.score_name,
        "n": len(payload),
        "chunkSize": chunk_size,
        "nChunks": -(-len(payload) // chunk_size),
        "ids": payload.sample_ids[order].tolist(),
        "splits": splits,
        "split": [split_code[s] for s in payload.splits[order].tolist()],
        "score": _scores_json(payload.scores[order]),
        "flagged": payload.flagged[order].astype(int).tolist() if payload.flagged is not None else None,
        "clusters": {str(k): np.asarray(payload.clusters[k])[order].tolist() for k in kept_ks},
        # grouped by cluster from the start: at k = 10 (the clustering defense's score uses k <= 10), else the median k
        "clusterDefault": (10 if 10 in kept_ks else kept_ks[len(kept_ks) // 2]) if kept_ks else None,
        "panels": [
            {
                "title": panel.title,
                "predictions": [p.name for p in panel.predictions],
                "missing": f"no {panel.title} for this sample (the trigger could not be placed plausibly)",
            }
            for panel in payload.panels
        ],
        "hasTruth": payload.poisoned is not None,
        "agentTypes": {str(code): name for name, code in AGENT_TYPES.items()},
    }


def write_page(
    payload: WorkbenchPayload, out: str | Path, chunk_size: int = DEFAULT_CHUNK_SIZE, progress: bool = False
) -> Path:
    """Write the page for ``payload`` into the new folder ``out`` (refused if it exists; atomic rename)."""
    if chunk_size < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
    out = check_output_free(out)
    order = page_order(payload.scores)
    n_chunks = -(-len(payload) // chunk_size)
    with atomic_directory(out) as tmp:
        (tmp / "data").mkdir()
        (tmp / "index.html").write_text(assets.HTML, encoding="utf-8")
        (tmp / "workbench.js").write_text(assets.JS, encoding="utf-8")
        (tmp / "workbench.css").write_text(assets.CSS, encoding="utf-8")
        index = index_payload(payload, order, chunk_size)
        (tmp / "data" / "index.js").write_text(js_call("TBW.index", index), encoding="ascii")
        chunks = range(n_chunks)
        for c in track(chunks, description="workbench", transient=True, disable=not progress):
            items = order[c * chunk_size : (c + 1) * chunk_size].astype(np.int64)
            scenes = {"panels": [encode_panel_items(panel, items) for panel in payload.panels]}
            (tmp / "data" / f"chunk-{c:05d}.js").write_text(
                js_call("TBW.chunk", c, scenes, parse=True), encoding="ascii"
            )
            if payload.poisoned is not None:
                truth = {
                    "poisoned": payload.poisoned[items].astype(int).tolist(),
                    "panels": [encode_panel_truth(panel, items) for panel in payload.panels],
                }
                (tmp / "data" / f"truth-{c:05d}.js").write_text(
                    js_call("TBW.truth", c, truth, parse=True), encoding="ascii"
                )
    return out


def write_replay_page(
    payload: ReplayPayload, out: str | Path, chunk_size: int = REPLAY_CHUNK_SIZE, progress: bool = False
) -> Path:
    """Write the replay page of closed-loop episodes into the new folder ``out`` (refused if it exists; atomic)."""
    if chunk_size < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
    out = check_output_free(out)
    n_chunks = -(-len(payload) // chunk_size)
    entries = [list_entry(e) for e in payload.episodes]
    key_source = f"{payload.source}|{payload.kind}|{len(payload)}|{time.time_ns()}"
    index = {
        "key": hashlib.sha256(key_source.encode()).hexdigest()[:16],
        "kind": payload.kind,
        "title": payload.title,
        "source": payload.source,
        "facts": [[key, value] for key, value in payload.facts.items()],
        "n": len(payload),
        "chunkSize": chunk_size,
        "nChunks": n_chunks,
        "episodes": entries,
        "cells": sorted({e["cell"] for e in entries}),
        "statuses": sorted({e["status"] for e in entries}),
    }
    with atomic_directory(out) as tmp:
        (tmp / "data").mkdir()
        (tmp / "index.html").write_text(assets.REPLAY_HTML, encoding="utf-8")
        (tmp / "replay.js").write_text(assets.REPLAY_JS, encoding="utf-8")
        (tmp / "workbench.css").write_text(assets.CSS + assets.REPLAY_CSS, encoding="utf-8")
        (tmp / "data" / "index.js").write_text(js_call("TBW.index", index), encoding="ascii")
        for c in track(range(n_chunks), description="replay", transient=True, disable=not progress):
            episodes = [e.frames for e in payload.episodes[c * chunk_size : (c + 1) * chunk_size]]
            (tmp / "data" / f"chunk-{c:05d}.js").write_text(
                js_call("TBW.chunk", c, {"episodes": episodes}, parse=True), encoding="ascii"
            )
    return out
