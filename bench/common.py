"""What the bench scripts share: one simulated SUMO dataset per preset, made once and reused."""

from __future__ import annotations

import os
from pathlib import Path


def simulated_dataset(preset: str, given: str | Path | None = None) -> Path:
    """``given`` when set, else the SUMO ``grid`` dataset of ``preset`` under ``$TRAJBACKDOOR_BENCH_DIR``.

    The directory defaults to ``/tmp/trajbackdoor-bench``; the dataset is simulated on first use.
    """
    if given:
        return Path(given)
    root = Path(os.environ.get("TRAJBACKDOOR_BENCH_DIR", "/tmp/trajbackdoor-bench"))
    path = root / f"sumo-grid-{preset}"
    if not path.exists():
        from trajbackdoor.data.sources.sumo import simulate_dataset, split_minutes

        root.mkdir(parents=True, exist_ok=True)
        print(f"simulating {path} ({preset} preset, once) ...", flush=True)
        simulate_dataset(path, network="grid", minutes=split_minutes("grid", preset=preset), seed=0)
    return path
