"""``trajbackdoor demo``: the short end-to-end story on the embedded default (SUMO traffic).

1. simulate the ``demo`` traffic (grid network; train/val/test from separate runs) and describe it;
2. train a clean AutoBot-Ego (small, K = 1) and one on poisoned data (the setting of
   :func:`~trajbackdoor.experiments.recipes.demo_setting`, chosen from measured learning curves);
3. run the attack protocol (docs/method.md, "The protocol") for both and print them side by side;
4. compare the clean model with constant velocity on the validation split;
5. run the off-road and clustering defenses on the poisoned data and print their scores;
6. write the report (figures, tables, the paper's claims checked).

Steps 1-2 and the defenses' grid runs go through the experiment runner (:func:`run_recipe` with the
``demo`` recipe), so a killed demo resumes where it stopped and reuses nothing it should not.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from rich.console import Console
from rich.table import Table

from trajbackdoor.core.console import make_console
from trajbackdoor.experiments.recipes import (
    data_node,
    dataset_node,
    demo_setting,
    expand_recipe,
    get_scale,
    poisoned_val_node,
    train_node,
)
from trajbackdoor.experiments.runner import CACHE_DIR, run_dir, run_recipe
from trajbackdoor.experiments.tasks import Node, node_dir

if TYPE_CHECKING:
    from trajbackdoor.defenses.runner import DefenseOutcome

PROTOCOL_BLOCKS = ("clean", "trigger", "trigger_vs_gt", "baseline_trigger", "poisoned_val")
PROTOCOL_METRICS = {
    "minADE_1": "ADE_1",
    "minFDE_1": "FDE_1",
    "miss_rate_2m_1": "MR_2m",
    "asr_2m_moved": "ASR_2m",
    "asr_2m_raw": "ASR_2m raw",
}
BASELINE_METRICS = ("minADE_1", "minFDE_1", "minADE_5", "minFDE_5", "miss_rate_2m_1", "offroad_rate_1")


def _node_path(out: Path, node: Node, name: str) -> Path:
    return node_dir(out / CACHE_DIR, node.kind, node.key) / name


def run_demo(out: Path, scale_name: str = "demo", jobs: int = 2, console: Console | None = None) -> Path:
    """Run the demo into ``out`` (resumable); returns the report directory."""
    console = console or make_console()
    if console.is_terminal:  # the protocol table has eleven columns: wider than a default terminal's 80
        console = Console(width=max(132, console.width))
    started = time.perf_counter()
    scale = get_scale(scale_name)
    setting = demo_setting(scale)
    trigger, response, ratio = setting.trigger, setting.response, setting.ratio
    results = out / "results"
    cpus = os.cpu_count() or 1
    console.rule(f"[bold]trajbackdoor demo[/] ({scale.name} scale, {trigger} trigger, {response} TAR, {ratio:.0%})")
    console.print(f"why this setting: {setting.why}")
    summary = run_recipe("demo", scale.name, results, jobs=jobs, threads=max(1, cpus // jobs), console=console)
    if not summary.ok:
        console.print(f"[red]{len(summary.failed)} run(s) failed; see {results}/*/*/error.json[/]")

    clean_data = _node_path(results, dataset_node(scale), "dataset")
    poisoned_node = data_node(scale, trigger, response, ratio)
    poisoned_data = _node_path(results, poisoned_node, "dataset")
    poisoned_val = _node_path(results, poisoned_val_node(scale, trigger, response, ratio), "dataset")
    clean_run = _node_path(results, train_node(scale, dataset_node(scale), 1), "run")
    poisoned_run = _node_path(results, train_node(scale, poisoned_node, 1), "run")

    _describe_data(clean_data, poisoned_data, out, console)
    _baseline_table(clean_data, clean_run, out, console)
    _protocol_table(results, scale.name, setting.trigger, setting.response, console)
    _learning_curve(poisoned_run, out, console)
    console.rule("defenses on the poisoned validation split")
    defenses_dir = out / "defenses"
    if not defenses_dir.exists():
        tmp = out / ".defenses.tmp"
        if tmp.exists():
            import shutil

            shutil.rmtree(tmp)
        run_demo_defenses(poisoned_val, tmp, console, split="val")
        tmp.rename(defenses_dir)
    else:
        console.print(f"(already written: {defenses_dir})")

    from trajbackdoor.report.builder import build_report

    report = build_report(results, out / "report", overwrite=True)
    console.rule("done")
    console.print(f"report: {report / 'report.html'} (and report.md)")
    console.print(f"wall time: {time.perf_counter() - started:.0f} s")
    return report


def _describe_data(clean_data: Path, poisoned_data: Path, out: Path, console: Console) -> None:
    from trajbackdoor.data.dataset import SPLITS, load_dataset
    from trajbackdoor.report.scenes import plot_dataset_scene
    from trajbackdoor.report.summary import summarize_dataset
    from trajbackdoor.report.terminal import print_dataset_summary

    console.rule("the simulated data")
    clean = load_dataset(clean_data)
    print_dataset_summary(summarize_dataset(clean), console)
    poisoned = load_dataset(poisoned_data)
    assert poisoned.manifest is not None
    scene = plot_dataset_scene(clean, int(clean.split_indices("train")[0]), out / "scene.png")
    poisoned_scene = plot_dataset_scene(poisoned, int(poisoned.manifest["row"].iloc[0]), out / "scene-poisoned.png")
    console.print(f"scene plots: {scene} (clean), {poisoned_scene} (a poisoned sample: trigger and TAR)")
    split_of = clean.meta["split"].to_numpy()[poisoned.manifest["row"].to_numpy()]
    counts = ", ".join(
        f"{int((split_of == split).sum())} of {len(clean.split_indices(split))} {split}"
        for split in SPLITS
        if (split_of == split).any()
    )
    console.print(f"poisoned samples: {counts}")


def _baseline_table(clean_data: Path, clean_run: Path, out: Path, console: Console) -> None:
    """The clean AutoBot-Ego next to constant velocity on the validation split."""
    from trajbackdoor.data.dataset import load_dataset
    from trajbackdoor.evaluation.protocols import evaluate_run
    from trajbackdoor.training.config import TrainConfig
    from trajbackdoor.training.trainer import train

    console.rule("clean model vs constant velocity (val split)")
    dataset = load_dataset(clean_data)
    cv_run = out / "constant-velocity"
    if not (cv_run / "done.json").exists():
        train(TrainConfig(data=clean_data, out=cv_run, model="constant-velocity", modes=1, progress=False))
    rows: dict[str, dict[str, Any]] = {}
    for name, label, run in (
        ("AutoBot-Ego small (K=1)", "autobot-clean", clean_run),
        ("constant velocity", "constant-velocity", cv_run),
    ):
        metrics_file = out / "eval" / label / "metrics.json"
        if not metrics_file.exists():
            evaluate_run(run, dataset, split="val", out_dir=metrics_file.parent)
        rows[name] = json.loads(metrics_file.read_text())["metrics"]
    table = Table(title="val split, metres", title_justify="left")
    table.add_column("model")
    for metric in BASELINE_METRICS:
        table.add_column(metric, justify="right")
    for name, values in rows.items():
        table.add_row(name, *(_fmt(values.get(metric)) for metric in BASELINE_METRICS))
    console.print(table)


def _protocol_table(results: Path, scale: str, trigger: str, response: str, console: Console) -> None:
    """The protocol's blocks for the clean model (ratio 0) and the poisoned one, side by side."""
    console.rule(f"attack protocol: {trigger} trigger, {response} TAR, test split (K = 1)")
    blocks: dict[float, dict[str, dict[str, float]]] = {}
    for run in expand_recipe("demo", scale):
        if run.recipe != "composite":
            continue
        result_file = run_dir(results, run) / "result.json"
        if result_file.exists():
            blocks[float(run.axes["ratio"])] = json.loads(result_file.read_text())["result"].get("blocks", {})
    table = Table(
        title="metres; ASR_2m = share of triggered predictions ending within 2 m of the TAR, over the samples "
        "whose TAR ends > 2 m from the truth (raw: over all, free hits included)",
        title_justify="left",
    )
    table.add_column("block")
    for r in sorted(blocks):
        for metric in PROTOCOL_METRICS:
            table.add_column(f"{PROTOCOL_METRICS[metric]} @{r:.0%}", justify="right")
    for block in PROTOCOL_BLOCKS:
        cells = [_fmt(blocks[r].get(block, {}).get(metric)) for r in sorted(blocks) for metric in PROTOCOL_METRICS]
        table.add_row(block, *cells)
    console.print(table)
    console.print(
        "clean: benign error (stealth); trigger: vs the TAR (lower = backdoor works); trigger_vs_gt: vs the truth; "
        "baseline_trigger: the clean model on triggered input vs the TAR; poisoned_val: the victim's own view."
    )


def _learning_curve(poisoned_run: Path, out: Path, console: Console) -> None:
    """The backdoor per epoch on the run's fixed triggered val subset (``lc_*`` columns of its log), and a PNG."""
    import csv

    from trajbackdoor.evaluation.learning_curve import plot_learning_curves
    from trajbackdoor.training.config import LOG_FILE

    log = poisoned_run / LOG_FILE
    rows = list(csv.DictReader(log.open())) if log.exists() else []
    if not rows or "lc_trigger_minADE_1" not in rows[0]:
        console.print(f"(no learning curve in {log})")
        return
    console.rule("learning curve of the poisoned model (val subset, minADE_1 in metres)")
    done = json.loads((poisoned_run / "done.json").read_text()) if (poisoned_run / "done.json").exists() else {}
    best = done.get("best_epoch")
    table = Table(
        title="trigger: vs the TAR (lower = learned); follows TAR: share ending nearer the TAR", title_justify="left"
    )
    for name in ("epoch", "clean", "trigger", "trigger_vs_gt", "follows TAR", "weights kept"):
        table.add_column(name, justify="right")
    for row in rows:
        epoch = int(row["epoch"])
        kept = ("best" if best is not None and epoch == int(best) else "", "last" if row is rows[-1] else "")
        mark = " + ".join(name for name in kept if name)  # both on one epoch: "best + last"
        table.add_row(
            str(epoch),
            *(
                _fmt(_float(row.get(f"lc_{name}")))
                for name in ("clean_minADE_1", "trigger_minADE_1", "trigger_vs_gt_minADE_1")
            ),
            _fmt(_float(row.get("lc_follow_tar_share"))),
            mark,
        )
    console.print(table)
    figure = plot_learning_curves([poisoned_run], out / "learning-curve.png")
    console.print(f"learning curve figure: {figure}")


def _float(value: str | None) -> float | None:
    try:
        return float(value) if value not in (None, "") else None
    except ValueError:
        return None


def _fmt(value: Any) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return "n/a" if value != value else f"{value:.3f}"
    return str(value)


def run_demo_defenses(data: Path, out_root: Path, console: Console, split: str = "train") -> dict[str, DefenseOutcome]:
    """Off-road and clustering on a (poisoned) dataset, for ``trajbackdoor demo``: write and print each.

    Writes ``out_root/defense-offroad`` and ``out_root/defense-clustering``; k-means runs for
    k = 2..min(50, N / 4) so that small demo splits still work.
    """
    from trajbackdoor.data.dataset import load_dataset
    from trajbackdoor.defenses.runner import defend_to_directory
    from trajbackdoor.report.terminal import print_defense_outcome

    dataset = load_dataset(data)
    n = len(dataset.split_indices(split))
    plans: dict[str, dict[str, Any]] = {"offroad": {}, "clustering": {"k_max": max(2, min(50, n // 4))}}
    outcomes = {}
    for name, options in plans.items():
        outcome = defend_to_directory(name, dataset, out_root / f"defense-{name}", split=split, options=options)
        print_defense_outcome(outcome, console)
        outcomes[name] = outcome
    return outcomes
