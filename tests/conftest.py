"""Shared fixtures: the real samples in ../shared/data (skipped when absent, failing under CI)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from attack_data import nuscenes, tiny_sumo
from trajbackdoor.data.dataset import Dataset, load_dataset

REPO = Path(__file__).resolve().parents[1]


def shared_data_dir() -> Path:
    return Path(os.environ.get("TRAJBACKDOOR_SHARED_DATA", REPO.parent / "shared" / "data"))


def _require(path: Path) -> Path:
    if not path.exists():
        if os.environ.get("CI"):
            pytest.fail(f"shared test data missing under CI: {path}")
        pytest.skip(f"shared test data not found: {path}")
    return path


@pytest.fixture(scope="session")
def scenarionet_dir() -> Path:
    """43 real nuScenes samples (mini val scene-0103) in ScenarioNet format."""
    return _require(shared_data_dir() / "nuscenes-scenarionet")


@pytest.fixture(scope="session")
def av2_scenario_dir() -> Path:
    """One real Argoverse 2 scenario folder (parquet + map JSON)."""
    return _require(shared_data_dir() / "av2" / "0a1e6f0a-1817-4a98-b02e-db8c9327d151")


@pytest.fixture(scope="module")
def sumo() -> Dataset:
    """The tiny simulated SUMO dataset (built once per session by ``attack_data.tiny_sumo``)."""
    return load_dataset(tiny_sumo())


@pytest.fixture(scope="module")
def nus(scenarionet_dir: Path) -> Dataset:
    """The real nuScenes samples imported from ScenarioNet (once per session)."""
    return load_dataset(nuscenes(scenarionet_dir))
