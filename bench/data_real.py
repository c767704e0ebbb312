"""Import speed of the real-data sources, in samples/s: nuScenes (through nuscenes-devkit) and AV2.

    python bench/data_real.py                      # defaults: 40 nuScenes scenes, 100 AV2 scenarios
    python bench/data_real.py --nuscenes-scenes 100 --av2-scenarios 400

nuScenes cannot be downloaded here, so the benchmark writes a dataset in the nuScenes table format
(tests/nuscenes_fixture.py) sized like the real one per scene: 20 s scenes (40 keyframes), ~30
annotated road users plus a cone, ~60 challenge instances per scene (the full train split has
32,186 instances over 550 scenes, ~59 per scene). Figures: the whole command (devkit table load,
map discretisation, samples, shards, final assembly) and the sample building alone.

AV2: the one real scenario of ../shared/data/av2, copied under new scenario ids (same tracks and
map, so the per-scenario work is real), imported with the column-wise track loader (default) and
with av2's ``load_argoverse_scenario_parquet``; the map always goes through av2's map loader.

Peak memory (max RSS of this process) is printed too: the import streams samples to disk shard by
shard, so it should not grow with the number of instances beyond the devkit's own tables.
"""

from __future__ import annotations

import argparse
import json
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path

import pandas as pd

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))

from nuscenes_fixture import LOCATION, write_nuscenes_fixture  # noqa: E402
from trajbackdoor.data.dataset import SampleConfig  # noqa: E402
from trajbackdoor.data.sources.av2 import import_av2  # noqa: E402
from trajbackdoor.data.sources.nuscenes import (  # noqa: E402
    build_scene_samples,
    challenge_tokens,
    import_nuscenes,
    load_nuscenes,
    load_road_map,
    plan_shards,
)

AV2_SCENARIO = REPO.parent / "shared" / "data" / "av2" / "0a1e6f0a-1817-4a98-b02e-db8c9327d151"


def max_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def bench_nuscenes(work: Path, n_scenes: int, shard_instances: int) -> None:
    from nuscenes.utils.splits import create_splits_scenes

    scenes = create_splits_scenes()["train"][200 : 200 + n_scenes]  # the challenge's "train" part
    agents = ["target", "lead"] + [f"extra{i}" for i in range(0, 26, 2)]  # cars on the lane, seen throughout
    challenge = [(agent, frame) for agent in agents[:3] for frame in range(4, 24)]
    start = time.perf_counter()
    write_nuscenes_fixture(
        work / "nuscenes",
        version="v1.0-trainval",
        scene_names=scenes,
        n_frames=40,
        challenge=challenge,
        extra_agents=26,
    )
    print(
        f"nuScenes fixture: {n_scenes} scenes x {len(challenge)} instances "
        f"written in {time.perf_counter() - start:.1f} s"
    )
    start = time.perf_counter()
    report = import_nuscenes(
        work / "nuscenes",
        work / "nuscenes-out",
        version="v1.0-trainval",
        split="train",
        shard_instances=shard_instances,
    )
    elapsed = time.perf_counter() - start
    print(
        f"nuScenes import (whole command): {report.n_samples} samples, {report.counts['n_shards']} shards "
        f"in {elapsed:.2f} s = {report.n_samples / elapsed:.0f} samples/s"
    )
    # the parts: devkit table load, map, per-scene sample building (no writing)
    from nuscenes.prediction import PredictHelper

    start = time.perf_counter()
    nusc = load_nuscenes(work / "nuscenes", "v1.0-trainval")
    helper = PredictHelper(nusc)
    pairs = challenge_tokens(nusc, helper, work / "nuscenes", "train")
    t_tables = time.perf_counter() - start
    start = time.perf_counter()
    road_map, _ = load_road_map(work / "nuscenes", LOCATION)
    t_map = time.perf_counter() - start
    start = time.perf_counter()
    n = 0
    for shard in plan_shards(nusc, pairs, shard_instances):
        for scene, scene_pairs in shard:
            n += len(build_scene_samples(nusc, helper, scene, scene_pairs, road_map, SampleConfig(), "train")[1])
    t_build = time.perf_counter() - start
    print(
        f"  parts: tables + PredictHelper + split {t_tables:.2f} s, map {t_map:.2f} s, "
        f"samples {t_build:.2f} s = {n / t_build:.0f} samples/s (building alone)"
    )
    info = json.loads((work / "nuscenes-out" / "dataset.json").read_text())
    print(f"  dataset: {info['n_samples']} samples, splits {info['splits']}")


def bench_av2(work: Path, n_scenarios: int) -> None:
    if not AV2_SCENARIO.is_dir():
        print(f"AV2: {AV2_SCENARIO} not found, skipped")
        return
    src = work / "av2" / "train"
    parquet = next(AV2_SCENARIO.glob("scenario_*.parquet"))
    map_json = next(AV2_SCENARIO.glob("log_map_archive_*.json"))
    table = pd.read_parquet(parquet)
    original = str(table["scenario_id"].iloc[0])
    for i in range(n_scenarios):
        scenario_id = f"{original[:-8]}{i:08d}"
        folder = src / scenario_id
        folder.mkdir(parents=True)
        table.assign(scenario_id=scenario_id).to_parquet(folder / f"scenario_{scenario_id}.parquet", index=False)
        shutil.copy(map_json, folder / f"log_map_archive_{scenario_id}.json")
    for loader, jobs in (("fast", 1), ("av2", 1), ("fast", 2)):
        start = time.perf_counter()
        report = import_av2(src, work / f"av2-out-{loader}-{jobs}", loader=loader, jobs=jobs)
        elapsed = time.perf_counter() - start
        print(
            f"AV2 import (whole command, {loader} track loader, {jobs} process(es)): {report.n_samples} samples from "
            f"{report.counts['n_scenarios']} scenarios in {elapsed:.2f} s = {report.n_samples / elapsed:.1f} samples/s"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--nuscenes-scenes", type=int, default=40)
    parser.add_argument("--shard-instances", type=int, default=1024)
    parser.add_argument("--av2-scenarios", type=int, default=100)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench-data-real-") as tmp:
        work = Path(tmp)
        bench_nuscenes(work, args.nuscenes_scenes, args.shard_instances)
        print(f"  peak RSS so far: {max_rss_mib():.0f} MiB")
        bench_av2(work, args.av2_scenarios)
        print(f"  peak RSS: {max_rss_mib():.0f} MiB")


if __name__ == "__main__":
    main()
