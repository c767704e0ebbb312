"""Issue 28: the inputs and situations where a result could silently be wrong or a process misbehaved.

One test per defect; through the CLI in a subprocess where the defect is in the CLI, with real signals
to real processes and real processes racing for a lock. The fault matrix is docs/fault-matrix.md.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from trajbackdoor.core.errors import DataError
from trajbackdoor.data.dataset import FINGERPRINT_FIELD, Dataset, load_dataset, write_overlay

# ------------------------------------------------------------------------------ the base of an overlay


def _overlay(base: Dataset, path: Path) -> Path:
    rows = np.array([0, 3])
    values = np.asarray(base.arrays["fut_xy"][rows]) + 1.0
    return write_overlay(base, path, rows, {"fut_xy": values}, pd.DataFrame({"row": rows}), {"attack": "test"})


def _reordered_copy(base: Dataset, path: Path) -> Path:
    """The same samples as ``base`` in another row order (same count, same shapes)."""
    shutil.copytree(base.path, path)
    order = np.roll(np.arange(len(base)), 1)
    base.meta.iloc[order].reset_index(drop=True).to_parquet(path / "meta.parquet", index=False)
    for name in base.specs:
        np.save(path / "arrays" / f"{name}.npy", np.asarray(base.arrays[name])[order])
    return path


def _set_base(overlay: Path, base: Path, drop_fingerprint: bool = False) -> None:
    info = json.loads((overlay / "dataset.json").read_text())
    info["base"] = str(base)
    if drop_fingerprint:
        info.pop(FINGERPRINT_FIELD)
    (overlay / "dataset.json").write_text(json.dumps(info))


def test_overlay_refuses_a_reordered_base_naming_both(sumo: Dataset, tmp_path: Path) -> None:
    overlay = _overlay(sumo, tmp_path / "poisoned")
    assert load_dataset(overlay).info[FINGERPRINT_FIELD] == sumo.fingerprint
    other = _reordered_copy(sumo, tmp_path / "reordered")
    _set_base(overlay, other)
    with pytest.raises(DataError) as refused:
        load_dataset(overlay)
    message = str(refused.value)
    assert str(overlay) in message and str(other) in message and "sample ids" in message
    assert sumo.fingerprint["sample_ids_sha256"] in message
    assert load_dataset(other).fingerprint["sample_ids_sha256"] in message


def test_overlay_without_fingerprint_still_loads(sumo: Dataset, tmp_path: Path) -> None:
    """An overlay written before fingerprints: only the sample count is checked, as before."""
    overlay = _overlay(sumo, tmp_path / "poisoned")
    _set_base(overlay, sumo.path, drop_fingerprint=True)
    loaded = load_dataset(overlay)
    np.testing.assert_array_equal(loaded.arrays["fut_xy"][3], np.asarray(sumo.arrays["fut_xy"][3]) + 1.0)


def test_overlay_whose_base_is_itself_is_one_line(sumo: Dataset, tmp_path: Path) -> None:
    overlay = _overlay(sumo, tmp_path / "poisoned")
    _set_base(overlay, overlay)
    with pytest.raises(DataError, match="loop of overlays"):
        load_dataset(overlay)
