"""Evaluation folders keyed by the weights they scored: when an existing one is kept, refused or replaced.

Every evaluation folder records the run and the weights it scored (``weights`` in its JSON: which, the
epoch, the file's sha256). A folder holding an evaluation of weights the run has since replaced
(``train --resume``) is stale and replaced; one of the same weights is kept unless asked to overwrite.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from trajbackdoor.core.errors import DataError

METRICS_FILE = "metrics.json"
SENSITIVITY_FILE = "sensitivity.json"
#: The files an evaluation folder may hold its record in (the run and the weights it scored).
RECORD_FILES = (METRICS_FILE, SENSITIVITY_FILE)


def recorded_weights(out_dir: Path) -> tuple[str | None, dict[str, Any] | None]:
    """The run and the weights an existing evaluation folder scored (None, None when it holds no record)."""
    for name in RECORD_FILES:
        file = out_dir / name
        if file.exists():
            try:
                payload = json.loads(file.read_text())
            except (OSError, json.JSONDecodeError):
                return None, None
            weights = payload.get("weights")
            return payload.get("run"), weights if isinstance(weights, dict) else None
    return None, None


def stale(out_dir: Path, run: Path, weights: str) -> bool:
    """Whether ``out_dir`` holds an evaluation of ``run``'s ``weights`` that the run has since replaced."""
    from trajbackdoor.training.inference import weights_info

    recorded_run, recorded = recorded_weights(out_dir)
    if recorded_run is None or Path(recorded_run) != run.resolve():
        return False
    if recorded is None:  # written before evaluations recorded their weights: cannot be trusted to be current
        return True
    return recorded.get("weights", "best") == weights and recorded.get("sha256") != weights_info(run, weights)["sha256"]


@contextmanager
def replacing(
    out_dir: Path, run: Path, weights: str, overwrite: bool, say: Callable[[str], Any] = print
) -> Iterator[None]:
    """Let the block write ``out_dir`` afresh when it may be replaced; the old folder is back on failure.

    Replaced: with ``overwrite``, or when it holds an evaluation of weights the run no longer has
    (:func:`stale`; ``say`` tells the user). Else an existing ``out_dir`` is a :class:`DataError`
    (nothing is written).
    """
    out_dir = Path(out_dir)
    if not out_dir.exists():
        yield
        return
    if not any((out_dir / name).exists() for name in RECORD_FILES):
        raise DataError(f"{out_dir}: exists and holds no evaluation ({', '.join(RECORD_FILES)}); choose another --out")
    if not (overwrite or stale(out_dir, run, weights)):
        raise DataError(
            f"{out_dir}: output folder already exists (an evaluation of these same weights, or another folder); "
            "choose another --out, or pass --overwrite"
        )
    if not overwrite:
        say(f"replacing {out_dir}: it held the metrics of weights the run has since replaced")
    backup = out_dir.with_name(f".{out_dir.name}.old-{os.getpid()}")
    shutil.rmtree(backup, ignore_errors=True)
    os.replace(out_dir, backup)
    try:
        yield
    except BaseException:
        if not out_dir.exists():
            os.replace(backup, out_dir)
        raise
    shutil.rmtree(backup, ignore_errors=True)
