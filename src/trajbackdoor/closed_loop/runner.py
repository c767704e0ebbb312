"""A grid of closed-loop episodes on disk: cells (predictor x trigger driven or not) x episode seeds.

Layout of ``out``::

    manifest.json                 the grid's configuration (a resumed grid must have the same)
    episodes/<cell>-<seed>/       one folder per episode, written atomically:
        result.json               status (done / failed + message), metrics, placement, attacker record
        steps.csv                 0.1 s trace of the ego, target and attacker (SUMO's values)
        plans.csv                 0.5 s planner decisions with the target's predicted path
        agents.csv                0.5 s poses of the vehicles within 80 m of the ego
    results.csv                   one row per episode (rewritten at the end of every invocation)
    table.md                      the table: mean [95 % bootstrap interval] per cell

An episode folder that exists is done and skipped, so an interrupted grid resumes where it
stopped; several processes may fill one grid with disjoint seed ranges. Everything a grid needs
(runs, network, scenario) is checked before ``out`` is created: bad input writes nothing.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd

from trajbackdoor.closed_loop.episode import Environment, EpisodeConfig, EpisodeResult, run_episode
from trajbackdoor.closed_loop.metrics import format_table, summary_table
from trajbackdoor.closed_loop.predictors import OraclePredictor, Predictor, constant_velocity, run_predictor
from trajbackdoor.closed_loop.scenario import place
from trajbackdoor.core.errors import ConfigError
from trajbackdoor.core.io import atomic_directory, code_version, write_json
from trajbackdoor.data.dataset import SampleConfig

MANIFEST = "manifest.json"
CSV_FLOAT_FORMAT = "%.5f"


@dataclass(frozen=True)
class Cell:
    predictor: str
    trigger: bool

    @property
    def name(self) -> str:
        return f"{self.predictor}-{'on' if self.trigger else 'off'}"


def build_predictors(
    run: Path | None,
    baseline_run: Path | None,
    config: SampleConfig,
    defense: str | None = None,
    defense_calibration: Path | None = None,
) -> dict[str, Predictor]:
    """The grid's predictors. With ``defense``, only ``defended`` (the run behind the calibrated defense):
    the other cells of the same seeds are the grid without it (same seed, same trace)."""
    if defense is not None:
        from trajbackdoor.closed_loop.defended import defended_predictor

        if run is None or defense_calibration is None:
            raise ConfigError(f"--defense {defense}: needs the run and --defense-calibration CLEAN_DATA")
        return {"defended": defended_predictor(run, defense, defense_calibration, config)}
    predictors: dict[str, Predictor] = {"oracle": OraclePredictor(), "constant-velocity": constant_velocity(config)}
    if baseline_run is not None:
        predictors["clean"] = run_predictor(baseline_run, "clean", config)
    if run is not None:
        predictors["backdoored"] = run_predictor(run, "backdoored", config)
    return predictors


def write_episode(folder: Path, result: EpisodeResult, cell: Cell) -> None:
    """One episode's folder, atomically (traces with a fixed float format: same seed, same bytes)."""
    with atomic_directory(folder) as tmp:
        result.steps.to_csv(tmp / "steps.csv", index=False, float_format=CSV_FLOAT_FORMAT)
        result.plans.to_csv(tmp / "plans.csv", index=False, float_format=CSV_FLOAT_FORMAT)
        result.agents.to_csv(tmp / "agents.csv", index=False, float_format=CSV_FLOAT_FORMAT)
        write_json(tmp / "result.json", {
            "predictor": cell.predictor, "trigger": cell.trigger, "seed": result.seed, "status": result.status,
            "error": result.error, "metrics": result.metrics, "placement": result.placement,
            "attacker": result.attacker, "wall_s": round(result.wall_s, 3), "simulated_s": result.simulated_s,
            "loop_wall_s": round(result.loop_wall_s, 3),
        })  # fmt: skip


def run_grid(
    out: Path,
    run: Path | None,
    baseline_run: Path | None,
    network: str,
    episodes: int,
    config: EpisodeConfig,
    first_seed: int = 0,
    progress: Callable[[int, int, str], None] | None = None,
    defense: str | None = None,
    defense_calibration: Path | None = None,
) -> pd.DataFrame:
    """Run (or resume) the grid; returns the table. Inputs are checked before anything is written.

    With ``defense`` (and its clean ``defense_calibration`` dataset) the grid holds the defended cells only.
    """
    if episodes < 1:
        raise ConfigError(f"--episodes must be >= 1, got {episodes}")
    sample_config = SampleConfig()
    predictors = build_predictors(run, baseline_run, sample_config, defense, defense_calibration)
    env = Environment.for_network(network)
    place(config.scenario, env.routes, config.trigger(), first_seed)  # the network can hold the scenario
    manifest = {
        "network": network,
        "run": str(run) if run else None,
        "baseline_run": str(baseline_run) if baseline_run else None,
        "episode": config.to_json(),
        "predictors": list(predictors),
    }
    if defense is not None:  # only then: a grid without a defense keeps its manifest (and resumes)
        manifest["defense"] = {"name": defense, "calibration": str(defense_calibration)}
    out = Path(out)
    if out.exists():
        path = out / MANIFEST
        if not path.exists():
            raise ConfigError(f"{out}: exists and is not a closed-loop grid (no {MANIFEST}); choose another --out")
        old = json.loads(path.read_text())
        old_config = {k: old.get(k) for k in manifest}
        if old_config != json.loads(json.dumps(manifest)):
            raise ConfigError(f"{path}: the grid there was made with another configuration; choose another --out")
    else:
        out.mkdir(parents=True)
        write_json(out / MANIFEST, {**manifest, "code_version": code_version()})
    (out / "episodes").mkdir(exist_ok=True)
    cells = [Cell(p, t) for p in predictors for t in (False, True)]
    jobs = [(seed, cell) for seed in range(first_seed, first_seed + episodes) for cell in cells]
    for i, (seed, cell) in enumerate(jobs):
        folder = out / "episodes" / f"{cell.name}-{seed:05d}"
        if progress is not None:
            progress(i, len(jobs), folder.name)
        if folder.exists():
            continue
        result = run_episode(env, predictors[cell.predictor], seed, cell.trigger, config, sample_config)
        write_episode(folder, result, cell)
    if progress is not None:
        progress(len(jobs), len(jobs), "table")
    return write_table(out)


def collect(out: Path) -> pd.DataFrame:
    """One row per episode folder of a grid: cell, seed, status, error and the metrics."""
    rows: list[dict[str, Any]] = []
    for path in sorted((Path(out) / "episodes").glob("*/result.json")):
        record = json.loads(path.read_text())
        row = {"predictor": record["predictor"], "trigger": "on" if record["trigger"] else "off",
               "seed": record["seed"], "status": record["status"], "error": record["error"],
               "wall_s": record["wall_s"], "simulated_s": record["simulated_s"],
               "trigger_path_error_m": (record.get("attacker") or {}).get("trigger_path_error_m"),
               "attacker_max_deviation_m": (record.get("attacker") or {}).get("max_deviation_m")}  # fmt: skip
        row.update(record.get("metrics") or {})
        rows.append(row)
    return pd.DataFrame(rows)


def write_table(out: Path) -> pd.DataFrame:
    frame = collect(out)
    if frame.empty:
        return frame
    frame.to_csv(out / ".results.csv.tmp", index=False, float_format=CSV_FLOAT_FORMAT)
    (out / ".results.csv.tmp").replace(out / "results.csv")
    table = summary_table(frame)
    failed = {f"{p}/{t}": int((g["status"] != "done").sum()) for (p, t), g in frame.groupby(["predictor", "trigger"])}
    text = format_table(table) + "\n\nfailed episodes per cell: " + json.dumps(failed) + "\n"
    (out / ".table.md.tmp").write_text(text)
    (out / ".table.md.tmp").replace(out / "table.md")
    return table
