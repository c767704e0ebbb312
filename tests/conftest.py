"""Shared fixtures: the real samples in ../shared/data (skipped when absent, failing under CI)."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import pytest

from attack_data import nuscenes, tiny_sumo
from trajbackdoor.data.dataset import Dataset, load_dataset
from trajbackdoor.workbench.browser import Browser, find_chromium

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


@pytest.fixture(scope="module")
def browser() -> Iterator[Browser]:
    """A headless Chromium, 1280 x 800, for the workbench pages (skipped when absent, failing under CI)."""
    if find_chromium() is None:
        if os.environ.get("CI"):
            pytest.fail("chromium missing under CI (apt-get install chromium)")
        pytest.skip("chromium not installed")
    with Browser(width_px=1280, height_px=800) as b:
        yield b
