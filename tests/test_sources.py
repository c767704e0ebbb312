"""The data-source contract: every source registered, one ImportReport, and docs/extending.md's steps for a source
followed once (a source defined here, on the shared AV2 scenario, writes what the built-in AV2 source writes)."""

from __future__ import annotations

import dataclasses
import pkgutil
from pathlib import Path

import numpy as np
import pytest

import trajbackdoor.data.sources as sources_package
from trajbackdoor.core.errors import DataError
from trajbackdoor.core.io import check_output_free
from trajbackdoor.data.builder import build_samples
from trajbackdoor.data.dataset import SPLITS, DatasetWriter, SampleConfig, load_dataset
from trajbackdoor.data.sources.av2 import (
    AV2Source,
    load_scenario_fast,
    load_scenario_map,
    road_map_from_av2,
    scenario_dirs,
    scenario_tracks,
)
from trajbackdoor.data.sources.base import SOURCES, ImportReport, Source, get_source, load_sources, register_source
from trajbackdoor.data.sources.scenarionet import import_scenarionet


def test_every_source_module_registers_a_source_dataclass() -> None:
    modules = {info.name for info in pkgutil.iter_modules(sources_package.__path__)} - {"base"}
    registry = load_sources()
    assert {cls.__module__.rsplit(".", 1)[-1] for cls in registry.values()} == modules
    for name, cls in registry.items():
        assert issubclass(cls, Source) and dataclasses.is_dataclass(cls) and cls.name == name
        assert get_source(name) is cls


def test_the_report_is_the_written_datasets_record(scenarionet_dir: Path, tmp_path: Path) -> None:
    report = import_scenarionet(scenarionet_dir, tmp_path / "ds", split="train", limit=3)
    info = load_dataset(report.path).info
    assert isinstance(report, ImportReport) and report.source == "scenarionet" and report.path == tmp_path / "ds"
    assert list(report.samples) == list(SPLITS) and report.samples == {"train": 3, "val": 0, "test": 0}
    assert report.samples == info["splits"] and report.n_samples == info["n_samples"] == 3
    assert report.skipped == info["skipped"] == {}
    assert report.counts == {"n_files": 3, "n_scenes": 1, "dropped_lanes": 0}
    assert report.seconds > 0


@dataclasses.dataclass
class FocalTrackSource(Source):
    """docs/extending.md's source steps: AV2 scenario folders read with the AV2 module's parsers."""

    src: Path
    split: str = "val"

    def write(self, out: Path) -> dict[str, int]:
        config = SampleConfig()
        out = check_output_free(out)
        dirs = scenario_dirs(self.src)
        with DatasetWriter(out, config, {"kind": "test-focal-track", "scenarios": len(dirs)}) as writer:
            for directory in dirs:
                table = load_scenario_fast(next(directory.glob("scenario_*.parquet")))
                road_map, _ = road_map_from_av2(load_scenario_map(directory), f"av2-{table.scenario_id}")
                tracks, focal, present = scenario_tracks(table, road_map.map_id, config)
                if focal < 0 or not tracks.valid[focal, present]:
                    writer.count_skip("focal track not usable")
                    continue
                writer.add_map(road_map)
                arrays, meta = build_samples(
                    tracks, road_map, np.array([focal]), np.array([present]), config, self.split
                )
                writer.add(arrays, meta)
            writer.close()
        return {"n_scenarios": len(dirs)}


def test_a_source_defined_here_writes_what_the_built_in_source_writes(av2_scenario_dir: Path, tmp_path: Path) -> None:
    register_source("test-focal-track")(FocalTrackSource)
    try:
        assert get_source("test-focal-track") is FocalTrackSource
        report = FocalTrackSource(av2_scenario_dir.parent).import_to(tmp_path / "mine")
    finally:
        del SOURCES["test-focal-track"]
    assert report.source == "test-focal-track" and report.samples == {"train": 0, "val": 1, "test": 0}
    assert report.skipped == {} and report.counts == {"n_scenarios": 1}
    mine = load_dataset(report.path)
    built_in = load_dataset(AV2Source(av2_scenario_dir.parent, split="val").import_to(tmp_path / "av2").path)
    assert mine.meta["sample_id"].tolist() == built_in.meta["sample_id"].tolist()
    for name, values in built_in.arrays.items():
        np.testing.assert_array_equal(mine.arrays[name], values, err_msg=name)
    with pytest.raises(DataError, match="already exists"):
        FocalTrackSource(av2_scenario_dir.parent).import_to(tmp_path / "mine")
