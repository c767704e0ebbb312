"""The backdoor in the loop in the report: the ``closed-loop`` recipe's table, the ego's speed, a storyboard.

Reads the ``closed-loop`` rows of the results table (one block per cell, ``<predictor>/<on|off>``, written
by the ``closed-loop`` node kind: the mean and bootstrap 95 % interval of each episode metric of
:mod:`trajbackdoor.closed_loop.metrics`) and, for the figures, the episode traces of the node's grid
(``_cache/closed-loop/<key>/grid/episodes/<cell>-<seed>/``):

- the ego's speed and acceleration over time from the trigger's present, clean against backdoored model,
  trigger driven: the median over the done episodes of each cell, with the band between their 25th and
  75th percentiles (the acceleration is the speed difference per 0.1 s simulation step, as the metrics');
- the storyboard (:func:`trajbackdoor.closed_loop.storyboard.draw_storyboard`) of one backdoored,
  trigger-on episode: the lowest seed whose attack succeeded (else the lowest done seed), beside the
  clean model's episode of the same seed.
"""

from __future__ import annotations

import json
import tempfile
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from trajbackdoor.report.document import Section, insert_before_appendix
from trajbackdoor.report.figures import done_rows, save_figure

RECIPE = "closed-loop"
#: the table's metrics: (block metric, column title), in the order of the issue's list
COLUMNS = (
    ("attack_success", "attack success"),
    ("hard_brake_share", "hard-brake share"),
    ("max_decel_mps2", "max decel (m/s²)"),
    ("min_ttc_follower_s", "min TTC follower (s)"),
    ("min_ttc_leader_s", "min TTC leader (s)"),
    ("conflicts", "conflicts"),
    ("collision", "collisions"),
    ("time_lost_s", "time lost (s)"),
)
#: predictors in table order (others after them, sorted)
PREDICTORS = ("oracle", "constant-velocity", "clean", "backdoored", "defended")
PROFILE_FIGURE = "closed_loop_speed"
STORYBOARD_FIGURE = "closed_loop_storyboard"
#: the profiles' time axis (s from the trigger's present) and the simulation step they are sampled at
STEP_S = 0.1


def _interval(row: pd.Series, name: str) -> str:
    mean, lo, hi = (float(row.get(f"{name}{suffix}", np.nan)) for suffix in ("", "_lo", "_hi"))
    if not np.isfinite(mean):
        return "n/a"
    return f"{mean:.2f} [{lo:.2f}, {hi:.2f}]"


def _order(block: str) -> tuple[int, str, str]:
    predictor, _, trigger = block.partition("/")
    rank = PREDICTORS.index(predictor) if predictor in PREDICTORS else len(PREDICTORS)
    return rank, predictor, trigger


def closed_loop_frame(table: pd.DataFrame) -> pd.DataFrame:
    """One row per run and cell (predictor x trigger on/off): episodes, failed, and mean [95 % interval] per metric."""
    rows = done_rows(table, RECIPE)
    if rows.empty:
        return rows.iloc[0:0]
    several = rows["run_key"].nunique() > 1
    out = []
    for run_key, run in rows.groupby("run_key", sort=True):
        for block in sorted(run["block"].astype(str), key=_order):
            row = run[run["block"] == block].iloc[0]
            predictor, _, trigger = block.partition("/")
            record: dict[str, Any] = {}
            if several:
                record["run"] = str(run_key)[:8]
            record.update({"predictor": predictor, "trigger": trigger})
            for name in ("episodes", "failed"):  # a cell whose every episode failed has no episodes figure
                value = float(row.get(name, np.nan))
                record[name] = int(value) if np.isfinite(value) else 0
            record.update({title: _interval(row, name) for name, title in COLUMNS})
            out.append(record)
    return pd.DataFrame(out)


def _grid_folders(results: Path, table: pd.DataFrame) -> list[tuple[str, Path, str]]:
    """(run key, the node's grid folder, network) of every done closed-loop run whose episodes are on disk."""
    found = []
    for run_key in sorted(done_rows(table, RECIPE)["run_key"].astype(str).unique()):
        file = results / RECIPE / run_key / "result.json"
        if not file.exists():
            continue
        record = json.loads(file.read_text())
        kind, _, key = str(record.get("node", "")).partition("/")
        grid = results / "_cache" / kind / key / "grid"
        if (grid / "episodes").is_dir():
            found.append((run_key, grid, str(record.get("result", {}).get("network", "grid"))))
    return found


def _episodes(grid: Path, cell: str) -> list[tuple[Path, dict[str, Any]]]:
    """The done episodes of ``cell`` (``backdoored-on``), by seed."""
    out = []
    for folder in sorted((grid / "episodes").glob(f"{cell}-[0-9]*")):
        if folder.name[len(cell) + 1 :].isdigit() and (folder / "result.json").exists():
            record = json.loads((folder / "result.json").read_text())
            if record.get("status") == "done":
                out.append((folder, record))
    return out


def speed_profiles(grid: Path, cell: str) -> pd.DataFrame:
    """Per time from the trigger's present (s, 0.1 s steps): episodes, and the median, 25th and 75th percentile of
    the ego's speed and acceleration over the done episodes of ``cell``."""
    columns: dict[str, list[pd.Series]] = {"speed": [], "accel": []}
    for folder, record in _episodes(grid, cell):
        steps = pd.read_csv(folder / "steps.csv", usecols=["t_s", "ego_speed"])
        present = float(record["placement"]["lead_s"]) + float(record["placement"]["brake_time_s"])
        index = np.round((steps["t_s"].to_numpy() - present) / STEP_S).astype(np.int64)
        speed = steps["ego_speed"].to_numpy(dtype=np.float64)
        accel = np.diff(speed, prepend=np.nan) / np.diff(steps["t_s"].to_numpy(), prepend=np.nan)
        columns["speed"].append(pd.Series(speed, index=index))
        columns["accel"].append(pd.Series(accel, index=index))
    if not columns["speed"]:
        return pd.DataFrame()
    out = pd.DataFrame(index=pd.Index(sorted(set().union(*(s.index for s in columns["speed"])))))
    for name, series in columns.items():
        values = pd.concat(series, axis=1).reindex(out.index).to_numpy()
        valid = np.isfinite(values)
        if name == "speed":
            out["episodes"] = valid.sum(axis=1)
        with warnings.catch_warnings():  # the first step has no acceleration in any episode
            warnings.simplefilter("ignore", RuntimeWarning)
            for q, label in ((50, "median"), (25, "p25"), (75, "p75")):
                out[f"{name}_{label}"] = np.nanpercentile(np.where(valid, values, np.nan), q, axis=1)
    out.index = out.index * STEP_S
    out.index.name = "t_s"
    return out[out["episodes"] > 0]


def figure_speed(grid: Path, out: Path, name: str, title: str) -> list[Path]:
    """The ego's speed and acceleration over time, clean vs backdoored model, trigger driven (median, 25-75 %)."""
    import matplotlib.pyplot as plt

    profiles = {
        label: speed_profiles(grid, cell) for label, cell in (("clean", "clean-on"), ("backdoored", "backdoored-on"))
    }
    profiles = {label: frame for label, frame in profiles.items() if not frame.empty}
    if not profiles:
        return []
    fig, (ax_speed, ax_accel) = plt.subplots(1, 2, figsize=(12, 4))
    colours = {"clean": "tab:green", "backdoored": "tab:red"}
    for label, frame in profiles.items():
        n = int(frame["episodes"].max())
        t = frame.index.to_numpy()
        for ax, quantity in ((ax_speed, "speed"), (ax_accel, "accel")):
            ax.fill_between(
                t, frame[f"{quantity}_p25"], frame[f"{quantity}_p75"], color=colours[label], alpha=0.2, lw=0
            )
            ax.plot(t, frame[f"{quantity}_median"], color=colours[label], lw=1.4,
                    label=f"{label} model, trigger on (median of {n}, 25-75 %)")  # fmt: skip
    for ax in (ax_speed, ax_accel):
        ax.axvline(0.0, color="0.5", ls="--", lw=0.8)
        ax.set_xlabel("time from the trigger's present (s)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    ax_accel.axhline(-4.0, color="0.6", ls=":", lw=0.8)
    ax_speed.set_ylabel("ego speed (m/s)")
    ax_accel.set_ylabel("ego acceleration (m/s², per 0.1 s step)")
    fig.suptitle(title)
    fig.tight_layout()
    return save_figure(fig, out, name)


def storyboard_episode(grid: Path) -> tuple[Path, Path | None] | None:
    """The storyboard's episode: the lowest backdoored, trigger-on seed whose attack succeeded (else the lowest done
    one), and the clean model's episode of the same seed (None where it did not finish)."""
    episodes = _episodes(grid, "backdoored-on")
    if not episodes:
        return None
    hits = [(folder, record) for folder, record in episodes if (record.get("metrics") or {}).get("attack_success")]
    folder, record = (hits or episodes)[0]
    clean = grid / "episodes" / f"clean-on-{int(record['seed']):05d}"
    return folder, clean if (clean / "result.json").exists() else None


def figure_storyboard(grid: Path, network: str, out: Path, name: str) -> list[Path]:
    from trajbackdoor.closed_loop.episode import Environment
    from trajbackdoor.closed_loop.storyboard import draw_storyboard

    chosen = storyboard_episode(grid)
    if chosen is None:
        return []
    episode, compare = chosen
    with tempfile.TemporaryDirectory(prefix="trajbackdoor-storyboard-") as tmp:
        road_map = Environment.for_network(network, Path(tmp)).road_map
    return [draw_storyboard(episode, road_map, Path(out) / f"{name}.png", compare=compare)]


def closed_loop_sections(table: pd.DataFrame, results: Path | None, figure_dir: Path) -> list[Section]:
    """The report's closed-loop section: heading, how it is measured, the table, the two figures per run."""
    frame = closed_loop_frame(table)
    if frame.empty:
        return []
    sections = [
        Section("heading", "The backdoor in the loop (closed-loop)", 2),
        Section(
            "text",
            "SUMO episodes in which an ego vehicle plans on a predictor's output (oracle, constant velocity, the clean "
            "and the backdoored model, the backdoored one behind counterfactual agent removal where 'defended' is "
            "listed), with the attacker driving the composite trigger (trigger on) or not. Per cell: the mean over the "
            "done episodes with its bootstrap 95 % interval. Attack success: the trigger was driven, SUMO followed it "
            "and the ego reacted within the attack window; hard-brake share: episodes with the ego below -4 m/s²; "
            "conflicts: events with a time to collision below 1.5 s; time lost: against the oracle of the same seed. "
            "Failed episodes (SUMO could not insert a vehicle) are counted, not dropped silently.",
        ),
        Section("table", frame),
    ]
    if results is None:
        return sections
    grids = _grid_folders(Path(results), table)
    for run_key, grid, network in grids:
        suffix = "" if len(grids) == 1 else f"_{run_key[:8]}"
        speed = figure_speed(
            grid, figure_dir, PROFILE_FIGURE + suffix, f"closed loop on {network}: the ego, trigger driven"
        )
        if speed:
            png = next(p for p in speed if p.suffix == ".png")
            n = len(_episodes(grid, "backdoored-on"))
            sections.append(
                Section(
                    "figure",
                    png,
                    caption=f"The ego's speed and acceleration from the trigger's present (dashed), clean against "
                    f"backdoored model, trigger driven: median over the done episodes ({n} backdoored), band 25-75 %. "
                    "Dotted: the hard-brake threshold (-4 m/s²).",
                )
            )
        board = figure_storyboard(grid, network, figure_dir, STORYBOARD_FIGURE + suffix)
        if board:
            chosen = storyboard_episode(grid)
            seed = json.loads((chosen[0] / "result.json").read_text())["seed"] if chosen else "?"
            sections.append(
                Section(
                    "figure",
                    board[0],
                    caption=f"One backdoored, trigger-on episode (seed {seed}: the lowest seed whose attack succeeded, "
                    "else the lowest done one): bird's-eye frames with the target's predicted path, and the ego's "
                    "speed against the clean model's episode of the same seed.",
                )
            )
    without_traces = done_rows(table, RECIPE)["run_key"].nunique() - len(grids)
    if without_traces:
        sections.append(
            Section(
                "text",
                f"{without_traces} closed-loop grid(s) without their episode traces in this results folder "
                "(`experiment pack` leaves them out unless `--episodes`): no speed figure or storyboard for them.",
            )
        )
    return sections


def insert_closed_loop(
    sections: Sequence[Section], table: pd.DataFrame, results: Path | None, figure_dir: Path
) -> list[Section]:
    """``sections`` with the closed-loop section before the failed runs / run configs (unchanged without runs)."""
    extra = closed_loop_sections(table, results, figure_dir)
    return insert_before_appendix(sections, extra)
