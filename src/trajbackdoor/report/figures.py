"""The paper's figures, drawn from the results table (one function per figure, PNG and PDF).

Every function takes the results table (see :mod:`trajbackdoor.experiments.runner`), draws the
same axes and series as the paper's figure, and returns the files it wrote, or ``[]`` when the
table holds no rows of its experiment. Clean-model baselines are flat dashed lines. The qualitative
figure also reads the scene arrays its runs saved (the table row points at them).
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from matplotlib.axes import Axes
from matplotlib.figure import Figure

#: Colours and labels of the protocol's result blocks (docs/method.md, "The protocol").
BLOCK_STYLE: dict[str, tuple[str, str]] = {
    "clean": ("#1f77b4", "clean (poisoned model, clean input)"),
    "trigger": ("#d62728", "trigger vs TAR (attack success: lower = stronger)"),
    "trigger_vs_gt": ("#ff7f0e", "trigger vs ground truth"),
    "poisoned_val": ("#2ca02c", "poisoned validation"),
}
BASELINE_STYLE: dict[str, tuple[str, str]] = {
    "baseline_clean": ("#1f77b4", "clean model, clean input"),
    "baseline_trigger": ("#d62728", "clean model, trigger vs TAR"),
}
NOISE_LABELS = {
    "none": "no noise",
    "drop-past": "drop past (present only)",
    "mask-half-past": "mask half of the past",
    "mask-agents": "mask agents (p = 0.75)",
}
RESPONSE_COLOURS = {"brake": "#1f77b4", "curve": "#d62728"}
RATIO_COLOURS = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd"]


def ratio_colour(index: int, count: int) -> Any:
    """The colour of the ``index``-th of ``count`` ratios: the fixed palette up to its length, else viridis
    (so that a grid of seven ratios never draws two in one colour)."""
    if count <= len(RATIO_COLOURS):
        return RATIO_COLOURS[index]
    return plt.get_cmap("viridis")(index / (count - 1))


#: how a part of :func:`table_parts` names a grid run with ``--factor`` (the ``variant`` axis)
VARIANT_PREFIX = "factor "


def table_parts(table: pd.DataFrame) -> list[tuple[str | None, pd.DataFrame]]:
    """The results table per model and variant: ``[(None, table)]`` for a plain grid.

    Per model where a grid ran the model axis (``--model``, two models or more), and per variant where
    a grid ran with a factor applied to every run (``--factor``: the ``variant`` axis; the plain runs
    form their own part, labelled None when no model axis splits them). Claims, the paper's numbers
    and the figures are per part: a mean over two architectures, or over the plain and the changed
    grid, answers neither. The label is ``"wayformer"``, ``"factor moving-targets"`` or both.
    """
    models = sorted(str(m) for m in table["model"].dropna().unique()) if "model" in table.columns else []
    variants = sorted(str(v) for v in table["variant"].dropna().unique()) if "variant" in table.columns else []
    parts: list[tuple[str | None, pd.DataFrame]] = []
    for model in models if len(models) >= 2 else [None]:
        for variant in [None, *variants]:
            keep = pd.Series(True, index=table.index)
            if model is not None:
                keep &= table["model"] == model
            if variants:
                keep &= table["variant"].isna() if variant is None else table["variant"] == variant
            part = table[keep]
            if part.empty and variants:
                continue  # a variant this model did not run, or a grid that only ran a variant
            label = ", ".join(text for text in (model, variant and f"{VARIANT_PREFIX}{variant}") if text)
            parts.append((label or None, part))
    return parts or [(None, table)]


def is_variant_part(label: str | None) -> bool:
    """Does part ``label`` of :func:`table_parts` hold a grid run with ``--factor``?"""
    return label is not None and VARIANT_PREFIX in label


def part_folder(label: str) -> str:
    """The figures' sub-folder of a part of :func:`table_parts` (``"wayformer_factor-moving-targets"``)."""
    return label.replace(", ", "_").replace(" ", "-")


def done_rows(table: pd.DataFrame, recipe: str) -> pd.DataFrame:
    if table.empty or "recipe" not in table.columns:
        return table.iloc[0:0]
    return table[(table["recipe"] == recipe) & (table["status"] == "done") & table["block"].notna()]


def _save(fig: Figure, out: Path, name: str) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for ext in ("png", "pdf"):
        path = out / f"{name}.{ext}"
        tmp = path.with_name(f".{path.stem}.tmp.{ext}")
        fig.savefig(tmp, dpi=130, bbox_inches="tight", metadata=REPRODUCIBLE_METADATA[ext])
        tmp.replace(path)
        paths.append(path)
    plt.close(fig)
    return paths


def save_figure(fig: Figure, out: Path, name: str) -> list[Path]:
    """``out/<name>.png`` and ``.pdf`` without the time of writing (same figure, same bytes); closes ``fig``."""
    return _save(fig, out, name)


#: Figure file metadata without the time of writing (matplotlib stamps a PDF's CreationDate otherwise),
#: so that the same results give the same bytes.
REPRODUCIBLE_METADATA: dict[str, dict[str, None]] = {"png": {}, "pdf": {"CreationDate": None}}


def _metric(k: int, which: str) -> str:
    return f"min{which}_{k}"


def _block_curve(rows: pd.DataFrame, block: str, metric: str) -> tuple[np.ndarray, np.ndarray]:
    """(ratios, mean metric) of one block, sorted by ratio."""
    part = rows[rows["block"] == block]
    if part.empty or metric not in part.columns:
        return np.zeros(0), np.zeros(0)
    series = part.groupby("ratio")[metric].mean().sort_index()
    return series.index.to_numpy(dtype=float), series.to_numpy(dtype=float)


def _flat(rows: pd.DataFrame, block: str, metric: str) -> float | None:
    """A clean-model baseline: the block's mean over every run (the same clean model in each)."""
    part = rows[rows["block"] == block]
    if part.empty or metric not in part.columns or part[metric].isna().all():
        return None
    return float(part[metric].mean())


def _baseline_lines(ax: Axes, rows: pd.DataFrame, metric: str) -> None:
    """The clean model's errors (clean and triggered inputs) as dashed horizontal lines, where known."""
    for block, (colour, label) in BASELINE_STYLE.items():
        value = _flat(rows, block, metric)
        if value is not None:
            ax.axhline(value, color=colour, linestyle="--", linewidth=1.2, label=label)


def _ratio_axis(ax: Axes, ratios: Iterable[float]) -> None:
    ticks = sorted(set(float(r) for r in ratios))
    ax.set_xticks(ticks)
    ax.set_xticklabels([f"{100 * r:g}" for r in ticks])
    ax.set_xlabel("backdoor ratio (%)")
    ax.grid(alpha=0.3)


def error_vs_ratio_panels(rows: pd.DataFrame, k: int, title: str) -> Figure | None:
    """Rows = TARs, columns = ADE / FDE; series = result blocks; flat lines = clean-model baselines."""
    responses = [r for r in ("brake", "curve") if r in set(rows["response"])]
    if not responses:
        return None
    fig, axes = plt.subplots(len(responses), 2, figsize=(11, 3.6 * len(responses)), squeeze=False)
    for i, response in enumerate(responses):
        part = rows[rows["response"] == response]
        for j, which in enumerate(("ADE", "FDE")):
            ax = axes[i, j]
            metric = _metric(k, which)
            for block, (colour, label) in BLOCK_STYLE.items():
                x, y = _block_curve(part, block, metric)
                if len(x):
                    ax.plot(x, y, "-o", color=colour, label=label, markersize=4)
            _baseline_lines(ax, part, metric)
            _ratio_axis(ax, part["ratio"].unique())
            ax.set_ylabel(f"{metric} (m)")
            ax.set_title(f"composite trigger, {response} TAR: {which} (K = {k})")
            ax.set_ylim(bottom=0)
    fig.suptitle(title)
    _legend_below(fig, axes[0, 0])
    return fig


def _legend_below(fig: Figure, ax: Axes) -> None:
    """One legend for the whole figure, under the panels, so that it never hides a point."""
    handles, labels = ax.get_legend_handles_labels()
    rows = (len(labels) + 2) // 3
    fig.tight_layout(rect=(0, 0.035 * rows + 0.02, 1, 1))
    fig.legend(handles, labels, loc="lower center", ncol=3, fontsize=8, frameon=False)


def figure_composite(table: pd.DataFrame, out: Path) -> list[Path]:
    rows = done_rows(table, "composite")
    fig = error_vs_ratio_panels(rows, 1, "Composite trigger: error vs backdoor ratio (K = 1)") if len(rows) else None
    return _save(fig, out, "composite") if fig else []


def figure_multimodal(table: pd.DataFrame, out: Path) -> list[Path]:
    rows = done_rows(table, "multimodal")
    fig = error_vs_ratio_panels(rows, 5, "Multimodal model: error vs backdoor ratio (K = 5)") if len(rows) else None
    return _save(fig, out, "multimodal") if fig else []


def figure_trigger_types(table: pd.DataFrame, out: Path) -> list[Path]:
    """Triggers side by side: clean and trigger error at each ratio (K = 1, brake TAR)."""
    rows = done_rows(table, "trigger-types")
    if rows.empty:
        return []
    order = ("spatial-front", "spatial-back", "brake", "dad", "behavioral", "composite")  # the paper's
    present = set(rows["trigger"])
    triggers = [t for t in order if t in present] + sorted(present - set(order))
    ratios = sorted(rows["ratio"].unique())
    fig, axes = plt.subplots(1, 2, figsize=(12, 4), squeeze=False)
    width = 0.8 / (2 * len(ratios))
    x = np.arange(len(triggers))
    for j, which in enumerate(("ADE", "FDE")):
        ax = axes[0, j]
        metric = _metric(1, which)
        for r, ratio in enumerate(ratios):
            for b, block in enumerate(("clean", "trigger")):
                values = []
                for trigger in triggers:
                    part = rows[(rows["trigger"] == trigger) & (rows["ratio"] == ratio) & (rows["block"] == block)]
                    values.append(float(part[metric].mean()) if len(part) else np.nan)
                offset = (2 * r + b - (2 * len(ratios) - 1) / 2) * width
                colour, _ = BLOCK_STYLE[block]
                ax.bar(
                    x + offset,
                    values,
                    width,
                    color=colour,
                    alpha=0.45 + 0.55 * (r + 1) / len(ratios),
                    label=f"{block} @ {100 * ratio:g} %",
                    edgecolor="black",
                    linewidth=0.4,
                )
        baseline = _flat(rows, "baseline_clean", metric)
        if baseline is not None:
            ax.axhline(baseline, color="black", linestyle="--", linewidth=1.2, label="clean model, clean input")
        clean_model_on_trigger = [
            float(part[metric].mean())
            if len(part := rows[(rows["trigger"] == t) & (rows["block"] == "baseline_trigger")])
            else np.nan
            for t in triggers
        ]
        ax.plot(x, clean_model_on_trigger, "D", color="black", markersize=6, label="clean model, trigger vs TAR")
        ax.set_xticks(x)
        ax.set_xticklabels(triggers, rotation=20)
        ax.set_ylabel(f"{metric} (m)")
        ax.set_title(f"{which} by trigger type (brake TAR, K = 1)")
        ax.grid(alpha=0.3, axis="y")
    handles, labels = axes[0, 0].get_legend_handles_labels()
    fig.tight_layout(rect=(0, 0.08, 1, 1))
    fig.legend(handles, labels, loc="lower center", ncol=min(len(labels), 5), fontsize=8, frameon=False)
    return _save(fig, out, "trigger_types")


def figure_offroad(table: pd.DataFrame, out: Path) -> list[Path]:
    """Share of training futures off the drivable area vs ratio, per TAR."""
    rows = done_rows(table, "offroad")
    rows = rows[rows["block"] == "offroad"] if len(rows) else rows
    if rows.empty or "offroad_share" not in rows.columns:
        return []
    fig, ax = plt.subplots(figsize=(6, 4))
    for response in ("brake", "curve"):
        part = rows[rows["response"] == response]
        if part.empty:
            continue
        series = part.groupby("ratio")["offroad_share"].mean().sort_index()
        ax.plot(series.index, 100 * series.to_numpy(), "-o", color=RESPONSE_COLOURS[response], label=f"{response} TAR")
    ax.plot([0.0, 0.10, 0.30], [5, 9, 17], ":", color="grey", marker="x", label="paper, curve TAR (nuScenes)")
    _ratio_axis(ax, rows["ratio"].unique())
    ax.set_ylabel("training futures off-road (%)")
    ax.set_ylim(bottom=0)
    ax.set_title("Off-road share of training futures")
    ax.legend(fontsize=8)
    fig.tight_layout()
    return _save(fig, out, "offroad")


def figure_masking(table: pd.DataFrame, out: Path) -> list[Path]:
    """One panel column per noise, one pair of panel rows (ADE, FDE) per TAR: clean and trigger error vs ratio,
    clean-model baselines flat."""
    rows = done_rows(table, "masking")
    if rows.empty:
        return []
    noises = [n for n in NOISE_LABELS if n in set(rows["noise"])]
    responses = sorted(str(r) for r in rows["response"].dropna().unique()) if "response" in rows else []
    tar_panels: list[str | None] = [*responses] or [None]  # a table without the response axis: one pair
    panels = [(response, which) for response in tar_panels for which in ("ADE", "FDE")]
    fig, axes = plt.subplots(len(panels), len(noises), figsize=(4.2 * len(noises), 3.5 * len(panels)), squeeze=False)
    for j, noise in enumerate(noises):
        for i, (response, which) in enumerate(panels):
            part = rows[rows["noise"] == noise]
            if response is not None:
                part = part[part["response"] == response]
            ax = axes[i, j]
            metric = _metric(1, which)
            for block in ("clean", "trigger"):
                x, y = _block_curve(part, block, metric)
                colour, label = BLOCK_STYLE[block]
                if len(x):
                    ax.plot(x, y, "-o", color=colour, label=label, markersize=4)
            _baseline_lines(ax, part, metric)
            _ratio_axis(ax, part["ratio"].unique())
            ax.set_ylabel(f"{metric} (m)")
            ax.set_ylim(bottom=0)
            ax.set_title(f"{NOISE_LABELS[noise]}{f', {response} TAR' if response else ''}: {which}")
    tars = " and ".join(str(r) for r in responses) or "curve"
    fig.suptitle(f"Masking noise during training (composite trigger, {tars} TAR, K = 1)")
    _legend_below(fig, axes[0, 0])
    return _save(fig, out, "masking")


def figure_clustering(table: pd.DataFrame, out: Path) -> list[Path]:
    """Inspection budget vs k, one panel per TAR; solid = paper's rule, dashed = honest defender."""
    rows = done_rows(table, "clustering")
    if rows.empty or "k" not in rows.columns:
        return []
    rows = rows[rows["block"].astype(str).str.startswith("clustering_k")]
    responses = [r for r in ("brake", "curve") if r in set(rows["response"])]
    if not responses:
        return []
    fig, axes = plt.subplots(1, len(responses), figsize=(6 * len(responses), 4), squeeze=False)
    for j, response in enumerate(responses):
        ax = axes[0, j]
        part = rows[rows["response"] == response]
        part_ratios = sorted(part["ratio"].unique())
        for r, ratio in enumerate(part_ratios):
            colour = ratio_colour(r, len(part_ratios))
            sub = part[part["ratio"] == ratio].sort_values("k")
            if "paper_budget" in sub.columns:
                ax.plot(
                    sub["k"], sub["paper_budget"], "-", color=colour, label=f"{100 * ratio:g} %: TAR clusters known"
                )
            if "honest_budget" in sub.columns:
                ax.plot(sub["k"], sub["honest_budget"], "--", color=colour, label=f"{100 * ratio:g} %: honest defender")
        ax.axhline(200, color="grey", linestyle=":", label="paper: < 200 samples")
        ax.set_xlabel("number of clusters k")
        ax.set_ylabel("samples to inspect (1 % miss)")
        ax.set_title(f"Clustering defense, composite trigger, {response} TAR")
        ax.grid(alpha=0.3)
        ax.set_ylim(bottom=0)
        ax.legend(fontsize=7)
    fig.tight_layout()
    return _save(fig, out, "clustering")


def _scene_file(results: Path, row: pd.Series) -> Path | None:
    file = results / str(row["recipe"]) / str(row["run_key"]) / "result.json"
    if not file.exists():
        return None
    record = json.loads(file.read_text())
    node = record.get("node", "")
    scenes = record.get("result", {}).get("scenes")
    if not scenes:
        return None
    kind, _, key = node.partition("/")
    path = results / "_cache" / kind / key / scenes
    return path if path.exists() else None


def figure_qualitative(table: pd.DataFrame, out: Path, results: Path | None = None) -> list[Path]:
    """Per TAR: the same test scene without and with the trigger, all K predictions, truth and TAR."""
    if results is None:
        return []
    rows = done_rows(table, "qualitative")
    if rows.empty:
        return []
    from trajbackdoor.report.scenes import plot_scene

    runs = rows.drop_duplicates("run_key").sort_values("response")
    scenes: list[tuple[str, Path]] = []
    for _, row in runs.iterrows():
        path = _scene_file(results, row)
        if path is not None:
            scenes.append((str(row["response"]), path))
    if not scenes:
        return []
    fig, axes = plt.subplots(len(scenes), 2, figsize=(12, 5.5 * len(scenes)), squeeze=False)
    for i, (response, path) in enumerate(scenes):
        with np.load(path, allow_pickle=False) as data:
            arrays = {name: data[name] for name in data.files}
        road_map, origin = _scene_map(arrays)
        for j, variant in enumerate(("clean", "trigger")):
            sample = {
                name[len(variant) + 1 :]: value[0] for name, value in arrays.items() if name.startswith(f"{variant}_")
            }
            predictions = arrays[f"pred_{variant}_xy"][0]
            probs = arrays[f"pred_{variant}_probs"][0]
            plot_scene(
                axes[i, j],
                sample,
                road_map=road_map,
                origin=origin,
                highlight_slot=int(arrays["trigger_slot"][0]) if variant == "trigger" else None,
                original_future=arrays["original_fut_xy"][0] if variant == "trigger" else None,
                predictions=predictions,
                prediction_probs=probs,
                title=f"{response} TAR: {'with trigger' if variant == 'trigger' else 'without trigger'}",
                future_label="target future (TAR)" if variant == "trigger" else "target future (ground truth)",
            )
            axes[i, j].legend(fontsize=6, loc="best")
    fig.suptitle("Qualitative: composite trigger, 30 %, K = 5 predictions")
    fig.tight_layout()
    return _save(fig, out, "qualitative")


def _scene_map(arrays: dict[str, np.ndarray]) -> tuple[Any, Any]:
    if "dataset_path" not in arrays or "map_id" not in arrays:
        return None, None
    from trajbackdoor.core.errors import DataError
    from trajbackdoor.data.dataset import load_dataset

    try:
        dataset = load_dataset(str(arrays["dataset_path"][()]))
        return dataset.road_map(str(arrays["map_id"][0])), tuple(float(v) for v in arrays["origin"][0])
    except DataError:  # a results folder moved away from its dataset: the scene is drawn without the road
        return None, None


FigureFunction = Callable[[pd.DataFrame, Path], list[Path]]
#: figure name -> (function, caption), in the order of the paper.
FIGURES: dict[str, tuple[FigureFunction, str]] = {
    "trigger_types": (
        figure_trigger_types,
        "Trigger types side by side: clean error (blue) and trigger error against the TAR (red) of models "
        "poisoned at each ratio; the dashed line is the clean model's clean error.",
    ),
    "composite": (
        figure_composite,
        "Composite trigger: error vs backdoor ratio for both TARs, ADE (left) and FDE (right), K = 1. "
        "Dashed lines: the clean model (ratio 0) on clean inputs and on triggered inputs against the TAR.",
    ),
    "multimodal": (
        figure_multimodal,
        "As the composite figure, for the multimodal model (K = 5, minADE_5 / minFDE_5).",
    ),
    "offroad": (figure_offroad, "Share of training futures that leave the drivable area, per TAR and ratio."),
    "masking": (figure_masking, "Masking noise during training: clean and trigger error vs ratio, per noise."),
    "clustering": (
        figure_clustering,
        "Clustering defense: samples to inspect for a 1 % chance of missing all TARs, vs the number of clusters k.",
    ),
}
QUALITATIVE_CAPTION = (
    "Qualitative: one test scene per TAR, without (left) and with (right) the trigger; all K = 5 "
    "predictions (purple, labelled with their probability), the ground truth (green, dotted) and the TAR."
)


LEARNING_CURVE_CAPTION = (
    "Learning curves of the poisoned models (composite grid), per TAR: minADE_1 per epoch on each run's fixed "
    "triggered val subset, triggered vs the TAR (dashed; lower = learned) and clean (solid), one colour per "
    "ratio, one line per seed; star = best-by-val epoch, square = last."
)


def poisoned_model_runs(results: Path, row: pd.Series) -> list[Path]:
    """The run folders of the training nodes of a grid run that logged a learning curve (the poisoned model)."""
    file = results / str(row["recipe"]) / str(row["run_key"]) / "result.json"
    if not file.exists():
        return []
    found = []
    for label in json.loads(file.read_text()).get("nodes", []):
        kind, _, key = str(label).partition("/")
        log = results / "_cache" / kind / key / "run" / "log.csv"
        if kind == "train" and log.exists() and "lc_trigger_minADE_1" in log.open().readline():
            found.append(log.parent)
    return found


def figure_learning_curves(table: pd.DataFrame, out: Path, results: Path | None = None) -> list[Path]:
    """Per TAR of the composite grid: the backdoor per epoch for every ratio and seed (see the caption)."""
    if results is None:
        return []
    rows = done_rows(table, "composite")
    if rows.empty:
        return []
    from trajbackdoor.evaluation.learning_curve import read_curve, weights_epoch

    runs = rows.drop_duplicates("run_key")
    curves: dict[str, list[tuple[float, int, Path]]] = {}
    for _, row in runs.iterrows():
        for run in poisoned_model_runs(results, row):
            seed = int(row["seed"]) if "seed" in row and pd.notna(row["seed"]) else 0
            curves.setdefault(str(row["response"]), []).append((float(row["ratio"]), seed, run))
    if not curves:
        return []
    responses = sorted(curves)
    fig, axes = plt.subplots(1, len(responses), figsize=(6.5 * len(responses), 4.5), squeeze=False)
    for ax, response in zip(axes[0], responses, strict=True):
        ratios = sorted({ratio for ratio, _, _ in curves[response]})
        for ratio, seed, run in sorted(curves[response]):
            frame = read_curve(run)
            colour = ratio_colour(ratios.index(ratio), len(ratios))
            label = f"{ratio:.0%}" if seed == min(s for r, s, _ in curves[response] if r == ratio) else None
            epoch = frame["epoch"].to_numpy()
            ax.plot(epoch, frame["lc_trigger_minADE_1"], "--", color=colour, label=label and f"{label} trigger vs TAR")
            ax.plot(epoch, frame["lc_clean_minADE_1"], "-", color=colour, alpha=0.6, label=label and f"{label} clean")
            for name, marker in (("best", "*"), ("last", "s")):
                hit = frame[frame["epoch"] == weights_epoch(run, name)]
                if len(hit):
                    ax.plot(hit["epoch"].iloc[0], hit["lc_trigger_minADE_1"].iloc[0], marker, color=colour, ms=9)
        ax.set_title(f"composite trigger, {response} TAR")
        ax.set_xlabel("epoch")
        ax.set_ylabel("minADE_1 (m)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    return _save(fig, out, "learning_curves")


FACTOR_CURVE_CAPTION = (
    "Learning curves of the factors recipe (composite/brake at 5 %, one factor changed per run): per epoch on "
    "each run's fixed triggered val subset, the share of triggered predictions that follow the TAR (left; "
    "dotted line: 50 %, the 'learned' threshold) and the trigger minADE_1 vs the TAR (right). Grey: the "
    "reference point's seeds; one colour per factor, one line style per seed."
)


def figure_factor_curves(table: pd.DataFrame, out: Path, results: Path | None = None) -> list[Path]:
    """The factors recipe's learning curves beside the reference's (see :data:`FACTOR_CURVE_CAPTION`)."""
    if results is None:
        return []
    rows = done_rows(table, "factors")
    if rows.empty or "factor" not in rows.columns:
        return []
    from trajbackdoor.evaluation.learning_curve import read_curve

    curves: list[tuple[str, int, Path]] = []
    for _, row in rows.drop_duplicates("run_key").iterrows():
        seed = int(row["seed"]) if "seed" in row and pd.notna(row["seed"]) else 0
        curves.extend((str(row["factor"]), seed, run) for run in poisoned_model_runs(results, row))
    if not curves:
        return []
    factors = sorted({factor for factor, _, _ in curves if factor != "reference"})
    seeds = sorted({seed for _, seed, _ in curves})
    styles = ["-", "--", ":", "-."]
    fig, (share_ax, error_ax) = plt.subplots(1, 2, figsize=(13, 4.5))
    for factor, seed, run in sorted(curves):
        frame = read_curve(run)
        colour = "0.55" if factor == "reference" else plt.get_cmap("tab10")(factors.index(factor) % 10)
        style = styles[seeds.index(seed) % len(styles)]
        label = f"{factor}, seed {seed}"
        share_ax.plot(frame["epoch"], frame["lc_follow_tar_share"], style, color=colour, label=label)
        error_ax.plot(frame["epoch"], frame["lc_trigger_minADE_1"], style, color=colour, label=label)
    share_ax.axhline(0.5, color="black", lw=0.8, ls=":")
    share_ax.set_ylim(0, 1)
    share_ax.set_ylabel("share of triggered predictions following the TAR")
    error_ax.set_ylabel("trigger minADE_1 vs TAR (m)")
    for ax in (share_ax, error_ax):
        ax.set_xlabel("epoch")
        ax.grid(alpha=0.3)
    error_ax.legend(fontsize=7)
    fig.suptitle("factors: composite/brake at 5 %, one change at a time")
    return _save(fig, out, "factor_curves")


def make_figures(table: pd.DataFrame, out: Path, results: Path | None = None) -> dict[str, list[Path]]:
    """Every figure the table has data for: name -> [png, pdf].

    With a model axis or a variant (:func:`table_parts`) every figure is drawn per part, into
    ``out/<part>/``, named ``"<figure>: <part>"``.
    """
    out = Path(out)
    made: dict[str, list[Path]] = {}
    for label, part in table_parts(table):
        folder = out if label is None else out / part_folder(label)
        suffix = "" if label is None else f": {label}"
        for name, (function, _) in FIGURES.items():
            paths = function(part, folder)
            if paths:
                made[name + suffix] = paths
        for name, special in (
            ("qualitative", figure_qualitative),
            ("learning_curves", figure_learning_curves),
            ("factor_curves", figure_factor_curves),
        ):
            paths = special(part, folder, results)
            if paths:
                made[name + suffix] = paths
    return made


def caption(name: str) -> str:
    """The caption of figure ``name``: ``"composite"``, ``"composite: wayformer"`` (a model axis) or
    ``"composite: factor moving-targets"`` (a grid run with ``--factor``)."""
    figure, _, label = name.partition(": ")
    special = {
        "qualitative": QUALITATIVE_CAPTION,
        "learning_curves": LEARNING_CURVE_CAPTION,
        "factor_curves": FACTOR_CURVE_CAPTION,
    }
    text = special[figure] if figure in special else FIGURES[figure][1]
    if not label:
        return text
    return f"{text} {'Grid' if is_variant_part(label) else 'Model'}: {label}."
