"""The toolkit's node kinds: dataset, poison, train, protocol, offroad, clustering, defense, defense-control,
effect, qualitative, closed-loop.

Each is a thin adapter from a node config to the library call that does the work (SUMO simulation,
:func:`trajbackdoor.attack.poison_dataset`, :func:`trajbackdoor.training.trainer.train`, the evaluation
protocol, the registered defenses). Each returns JSON values; a ``blocks`` entry (block name ->
metric name -> number) becomes rows of the results table.
"""

from __future__ import annotations

import shutil
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from trajbackdoor.core.errors import ConfigError
from trajbackdoor.experiments.registry import NodeContext, register_kind

if TYPE_CHECKING:
    import pandas as pd


def _load(path: Path) -> Any:
    from trajbackdoor.data.dataset import load_dataset

    return load_dataset(path)


# ---------------------------------------------------------------------------------------- dataset


def _sumo_dataset(config: Mapping[str, Any], out: Path) -> Path:
    from trajbackdoor.data.dataset import SampleConfig
    from trajbackdoor.data.sources.sumo import simulate_dataset, split_minutes

    network = str(config.get("network", "grid"))
    sample_config = SampleConfig.paper() if config.get("sample_config") == "paper" else SampleConfig()
    minutes = split_minutes(network, preset=str(config["preset"]))
    return simulate_dataset(out, network=network, minutes=minutes, seed=int(config["seed"]), config=sample_config)


#: dataset source name -> builder(config, out) -> dataset path
DATASET_SOURCES: dict[str, Callable[[Mapping[str, Any], Path], Path]] = {"sumo": _sumo_dataset}


@register_kind("dataset")
def dataset_kind(ctx: NodeContext) -> dict[str, Any]:
    source = str(ctx.config.get("source"))
    if source not in DATASET_SOURCES:
        raise ConfigError(f"dataset source {source!r} unknown; use one of {sorted(DATASET_SOURCES)}")
    path = DATASET_SOURCES[source](ctx.config, ctx.workdir / "dataset")
    dataset = _load(path)
    return {
        "dataset": "dataset",
        "n_samples": len(dataset),
        "splits": dataset.info.get("splits", {}),
        "skipped": dataset.info.get("skipped", {}),
    }


# ----------------------------------------------------------------------------------------- poison


#: From this ratio on, a poison node poisons every plausible sample when fewer than asked pass the checks.
HIGH_RATIO = 0.5


@register_kind("poison")
def poison_kind(ctx: NodeContext) -> dict[str, Any]:
    from trajbackdoor.attack import poison_dataset
    from trajbackdoor.attack.plausibility import Limits

    clean = _load(ctx.inputs["dataset"].file("dataset"))
    c = ctx.config
    ratio = float(c["ratio"])
    # From 50 % on, the share asked may exceed the share that takes the trigger and the TAR plausibly
    # (on the demo data 70 % of composite/brake asks 14,103 train samples, 14,032 pass the checks):
    # poison all that can instead of failing the grid point; the manifest, the poisoned count and the
    # results' poisoned_share say how many. Below 50 % a shortfall is an error, never a silent change.
    limits = Limits(**c["limits"]) if c.get("limits") else None  # the factors recipe's attacker choices
    path = poison_dataset(
        clean, c["trigger"], c["response"], ratio, int(c["seed"]), ctx.workdir / "dataset", split=c["split"],
        trigger_params=c.get("trigger_params"), limits=limits, allow_fewer=ratio >= HIGH_RATIO,
    )  # fmt: skip
    poisoned = _load(path)
    manifest = poisoned.manifest
    return {
        "dataset": "dataset",
        "n_poisoned": 0 if manifest is None else len(manifest),
        "skipped": poisoned.info.get("skipped", {}),
    }


# ------------------------------------------------------------------------------------------ train


@register_kind("train")
def train_kind(ctx: NodeContext) -> dict[str, Any]:
    """Train the node's model; a run left by a killed attempt (its work directory is kept) resumes from its
    last checkpoint, so the result is the same as an uninterrupted one's."""
    from trajbackdoor.experiments.protocol import train_model
    from trajbackdoor.training.config import LAST_CHECKPOINT

    out = ctx.workdir / "run"
    resume = (out / LAST_CHECKPOINT).exists()
    if out.exists() and not resume:  # killed before its first checkpoint: start again
        shutil.rmtree(out)
    run_dir = train_model(ctx.inputs["data"].file("dataset"), ctx.config, out, ctx.threads, resume=resume)
    return {"run": str(Path(run_dir).resolve().relative_to(ctx.workdir.resolve()))}


# --------------------------------------------------------------------------------------- protocol


@register_kind("protocol")
def protocol_kind(ctx: NodeContext) -> dict[str, Any]:
    from trajbackdoor.attack.setting import AttackSetting, recorded_setting
    from trajbackdoor.data.dataset import load_dataset
    from trajbackdoor.evaluation.protocols import evaluate_backdoor_weights

    c = ctx.config
    trigger, response = str(c["trigger"]), str(c["response"])
    poisoned_test = ctx.inputs.get("poisoned_test")
    poisoned_train = ctx.inputs.get("poisoned_train")
    # the trigger and TAR parameters (and DAD's profile) the training data was poisoned with
    setting = None if poisoned_train is None else recorded_setting(load_dataset(poisoned_train.file("dataset")),
                                                                   trigger, response)  # fmt: skip
    blocks = evaluate_backdoor_weights(
        model_run=ctx.inputs["model"].file("run"),
        baseline_run=ctx.inputs["baseline"].file("run"),
        dataset=ctx.inputs["dataset"].file("dataset"),
        setting=setting if setting is not None else AttackSetting(trigger, response),
        poisoned_test=None if poisoned_test is None else poisoned_test.file("dataset"),
        limit=c["evaluate"].get("limit"),
        batch_size=int(c["evaluate"].get("batch_size", 256)),
        seed=int(c["seed"]),
    )
    return {"blocks": blocks}


# -------------------------------------------------------------------------------------- defenses


def _scalars(values: Mapping[str, Any]) -> dict[str, float]:
    out: dict[str, float] = {}
    for name, value in values.items():
        if isinstance(value, bool | int | float | np.number) and not isinstance(value, str):
            out[name] = float(value)
    return out


@register_kind("offroad")
def offroad_kind(ctx: NodeContext) -> dict[str, Any]:
    from trajbackdoor.defenses.base import run_defense

    dataset = _load(ctx.inputs["data"].file("dataset"))
    report = run_defense("offroad", dataset, split=str(ctx.config.get("split", "train")))
    report.save(ctx.workdir)
    return {"report": "report.json", "blocks": {"offroad": _scalars(report.summary)}}


@register_kind("clustering")
def clustering_kind(ctx: NodeContext) -> dict[str, Any]:
    from trajbackdoor.defenses.base import run_defense

    dataset = _load(ctx.inputs["data"].file("dataset"))
    c = ctx.config
    options = {
        "k_min": int(c["k_min"]),
        "k_max": int(c["k_max"]),
        "miss_probability": float(c["miss_probability"]),
        "seed": int(c["seed"]),
    }
    report = run_defense("clustering", dataset, split=str(ctx.config.get("split", "val")), options=options)
    report.save(ctx.workdir)
    blocks: dict[str, dict[str, float]] = {"clustering": _scalars(report.summary)}
    budgets = report.tables.get("budgets")
    if budgets is not None:
        for record in budgets.to_dict(orient="records"):
            blocks[f"clustering_k{int(record['k']):03d}"] = _scalars({str(n): v for n, v in record.items()})
    return {"report": "report.json", "blocks": blocks}


#: the folder of a defense node's work directory where a defense that trains (masking, a retraining, a control)
#: writes its run; the work directory is kept between attempts (``tasks.RESUMABLE_KINDS``), so a killed
#: attempt's run continues from its last checkpoint instead of starting again (half an hour at the long scale)
TRAINING_DIR = "training"


def defense_trains(config: Mapping[str, Any]) -> bool:
    """Whether a ``defense`` node of ``config`` trains a model: a retraining after its removal, or a training-side
    defense (masking). Such a node runs in a fresh process, as a training does (``tasks.runs_isolated``)."""
    from trajbackdoor.defenses.base import load_defenses

    return bool(config.get("retrain")) or load_defenses()[str(config["defense"])].kind == "training-side"


def _fresh_output(ctx: NodeContext, name: str) -> Path:
    """``name`` in the node's work directory, emptied of what a killed attempt wrote there (its training is kept)."""
    out = ctx.workdir / name
    if out.exists():
        shutil.rmtree(out)
    return out


@register_kind("defense")
def defense_kind(ctx: NodeContext) -> dict[str, Any]:
    """One defense of the leaderboard against the node's trained model (``defenses.leaderboard.run_plan``); a
    training it needs resumes in ``TRAINING_DIR``, the rest (scores, evaluations: minutes) is done again."""
    from trajbackdoor.defenses.leaderboard import Plan, run_plan
    from trajbackdoor.defenses.retrain import EffectOptions, backdoor_effect

    c = ctx.config
    dataset = _load(ctx.inputs["data"].file("dataset"))
    run_dir = ctx.inputs["model"].file("run")
    effect = EffectOptions(**dict(c.get("effect", {})))
    plan = Plan(str(c["label"]), str(c["defense"]), dict(c.get("options", {})), bool(c.get("retrain", False)))
    out = _fresh_output(ctx, "defense")
    row = run_plan(
        plan, dataset, run_dir, out, backdoor_effect(run_dir, dataset, effect), effect, ctx.workdir / TRAINING_DIR
    )
    return {"report": "defense/report.json", "kind": row["kind"], "blocks": {"leaderboard": _scalars(row)}}


@register_kind("defense-control")
def defense_control_kind(ctx: NodeContext) -> dict[str, Any]:
    """The control of a retraining defense (its ``defense`` node): a random removal of the same size, retrained
    the same way (``defenses.leaderboard.run_control``); its training resumes like a defense node's."""
    from trajbackdoor.defenses.leaderboard import PLANS, run_control
    from trajbackdoor.defenses.retrain import EffectOptions, backdoor_effect

    c = ctx.config
    dataset = _load(ctx.inputs["data"].file("dataset"))
    run_dir = ctx.inputs["model"].file("run")
    plan = next((p for p in PLANS if p.label == c["of"]), None)
    if plan is None or not plan.retrain:
        raise ConfigError(f"defense-control: {c['of']!r} is not a retraining defense of the leaderboard")
    effect = EffectOptions(**dict(c.get("effect", {})))
    defense_dir = ctx.inputs["defense"].file("report").parent
    baseline = backdoor_effect(run_dir, dataset, effect)
    out, training_dir = _fresh_output(ctx, "control"), ctx.workdir / TRAINING_DIR
    row = run_control(plan, dataset, run_dir, defense_dir, out, baseline, effect, int(c["seed"]), training_dir)
    return {"report": "control/report.json", "kind": row["kind"], "blocks": {"leaderboard": _scalars(row)}}


@register_kind("effect")
def effect_kind(ctx: NodeContext) -> dict[str, Any]:
    """The backdoor's figures of a model on the defenses' inputs (``defenses.retrain.backdoor_effect``): for a
    clean model, the floor a never-poisoned model scores on the inputs the defenses are scored on."""
    from trajbackdoor.defenses.retrain import EffectOptions, backdoor_effect

    dataset = _load(ctx.inputs["data"].file("dataset"))
    effect = EffectOptions(**dict(ctx.config.get("effect", {})))
    values = backdoor_effect(ctx.inputs["model"].file("run"), dataset, effect)
    return {"blocks": {str(ctx.config.get("block", "effect")): _scalars(values)}}


@register_kind("qualitative")
def qualitative_kind(ctx: NodeContext) -> dict[str, Any]:
    from trajbackdoor.experiments.protocol import qualitative_scenes

    c = ctx.config
    summary = qualitative_scenes(
        model_run=ctx.inputs["model"].file("run"),
        dataset=ctx.inputs["dataset"].file("dataset"),
        trigger=str(c["trigger"]),
        response=str(c["response"]),
        n_scenes=int(c.get("n_scenes", 1)),
        seed=int(c["seed"]),
        out=ctx.workdir / "scenes.npz",
    )
    return {"scenes": "scenes.npz", "dataset_path": str(ctx.inputs["dataset"].file("dataset")), **summary}


# ------------------------------------------------------------------------------------- closed loop


@register_kind("closed-loop")
def closed_loop_kind(ctx: NodeContext) -> dict[str, Any]:
    """The closed-loop grid (:func:`trajbackdoor.closed_loop.runner.run_grid`) of the node's backdoored and clean
    models into ``grid/`` (and, with a ``defense``, the defended cells into ``defended/``, the same seeds).

    The node's work directory is kept between attempts (``tasks.RESUMABLE_KINDS``) and the closed-loop runner
    skips the episodes it finds done, so a killed grid resumes where it stopped. The record: one block per
    cell (``<predictor>/<on|off>``: episodes, failed, and the mean, ``_lo`` and ``_hi`` of the bootstrap 95 %
    interval of each metric of ``closed_loop.metrics.TABLE_METRICS`` plus ``hard_brake_share``), and the files.
    """
    import pandas as pd

    from trajbackdoor.closed_loop.episode import EpisodeConfig
    from trajbackdoor.closed_loop.metrics import format_table, summary_table
    from trajbackdoor.closed_loop.runner import CSV_FLOAT_FORMAT, collect, run_grid

    c = ctx.config
    config = EpisodeConfig(scenario=str(c["scenario"]), **dict(c.get("episode", {})))
    model, baseline = ctx.inputs["model"].file("run"), ctx.inputs["baseline"].file("run")
    network, episodes, first_seed = str(c["network"]), int(c["episodes"]), int(c.get("first_seed", 0))
    grids = ["grid"]
    run_grid(ctx.workdir / "grid", model, baseline, network, episodes, config, first_seed)
    if c.get("defense"):
        calibration = ctx.inputs["calibration"].file("dataset")
        run_grid(ctx.workdir / "defended", model, None, network, episodes, config, first_seed, None,
                 str(c["defense"]), calibration)  # fmt: skip
        grids.append("defended")
    frame = pd.concat([collect(ctx.workdir / grid) for grid in grids], ignore_index=True)
    frame.to_csv(ctx.workdir / "results.csv", index=False, float_format=CSV_FLOAT_FORMAT)
    table = closed_loop_table(frame)
    (ctx.workdir / "table.md").write_text(format_table(summary_table(frame)) + "\n")
    blocks: dict[str, dict[str, float]] = {}
    for record in table.to_dict("records"):
        values = {str(name): value for name, value in record.items()}
        blocks[f"{values.pop('predictor')}/{values.pop('trigger')}"] = _scalars(values)
    return {
        "grids": grids,
        "results": "results.csv",
        "table": "table.md",
        "network": network,
        "scenario": config.scenario,
        "episodes": episodes,
        "blocks": blocks,
    }


def closed_loop_table(frame: pd.DataFrame) -> pd.DataFrame:
    """Per cell: ``closed_loop.metrics.summary_table`` (the time lost against the oracle of the same seed) with the
    episodes that failed and the share of episodes with a hard brake (mean and bootstrap interval)."""
    import pandas as pd

    from trajbackdoor.closed_loop.metrics import bootstrap_interval, summary_table

    done = frame[frame["status"] == "done"]
    table = summary_table(frame)
    extra = []
    for (predictor, trigger), group in frame.groupby(["predictor", "trigger"], sort=False):
        ok = done[(done["predictor"] == predictor) & (done["trigger"] == trigger)]
        mean, lo, hi = bootstrap_interval((ok["hard_brakes"].to_numpy() > 0).astype(float) if len(ok) else [])
        extra.append({"predictor": predictor, "trigger": trigger, "failed": int((group["status"] != "done").sum()),
                      "hard_brake_share": mean, "hard_brake_share_lo": lo, "hard_brake_share_hi": hi})  # fmt: skip
    return table.merge(pd.DataFrame(extra), on=["predictor", "trigger"], how="outer")
