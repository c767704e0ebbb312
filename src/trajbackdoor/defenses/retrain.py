"""Removal followed by retraining (and training with masking noise): the backdoor's fate after a defense, measured.

A data-side defense that flags training samples is only as good as the model trained without them:
a removal that leaves a third of the poison may leave the backdoor whole. :func:`retrain_after_removal`
writes the flagged samples out of the training split (:func:`write_filtered_dataset`: an overlay
beside the poisoned one, with the removed rows recorded as the ``removed_rows`` extra, which
:func:`trajbackdoor.data.dataset.load_dataset` moves to the ``removed`` split), retrains the run's
own config on it (:func:`retrain_run`: same model, schedule, seed and sample budget,
``limit_train_samples`` drawn from what is left) and measures the backdoor before and after on the
same inputs (:func:`backdoor_effect`). The masking defense (:mod:`~trajbackdoor.defenses.noise_training`)
retrains the same way with a training noise instead of a removal.

Only the train split is filtered (the split the data-side defenses examine); the val split, which
only picks the best epoch, is left as it is. The evaluation inputs are those of every model-needing
defense (:func:`~trajbackdoor.defenses.evaluator.evaluation_inputs`: clean test rows the manifest
never touched, and their triggered copies), so a retrained model's numbers sit beside the
test-time defenses' in one table.
"""

from __future__ import annotations

import shutil
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pydantic
from numpy.typing import NDArray

from trajbackdoor.core.errors import ConfigError
from trajbackdoor.core.io import check_output_free, write_json
from trajbackdoor.data.dataset import REMOVED_ROWS, Dataset, OverlaidArray, load_dataset, write_overlay
from trajbackdoor.defenses.base import DefenseReport, load_defenses, poisoned_rows

FILTERED_DATASET = "filtered-dataset"
RETRAINED_RUN = "retrained-run"
RETRAIN_FILE = "retrain.json"
#: overlay info keys that write_overlay sets itself
_OVERLAY_KEYS = ("format_version", "kind", "base", "base_n_samples", "n_overlay_rows", "code_version")


class EffectOptions(pydantic.BaseModel):
    """The evaluation inputs of :func:`backdoor_effect` (the test-time defenses' defaults, so rows are shared)."""

    model_config = pydantic.ConfigDict(extra="forbid", frozen=True)

    calibration_samples: int = pydantic.Field(default=500, ge=10)
    test_samples: int = pydantic.Field(default=500, ge=1)
    batch_size: int = pydantic.Field(default=256, ge=1)
    seed: int = 0
    trigger: str | None = None
    response: str | None = None


def write_filtered_dataset(
    dataset: Dataset, removed: NDArray[np.integer], out: str | Path, info: Mapping[str, Any] | None = None
) -> Path:
    """An overlay at ``out``: ``dataset`` (clean or poisoned) with the rows ``removed`` taken out of their split.

    The poisoned dataset's replaced rows, manifest and extras are copied (a few MB); the arrays of
    the clean base are shared. The removed rows keep their content (so their scores can still be
    looked up) but belong to the ``removed`` split, which no training or evaluation reads.
    """
    removed = np.unique(np.asarray(removed, dtype=np.int64))
    if len(removed) and (removed[0] < 0 or removed[-1] >= len(dataset)):
        raise ConfigError(f"{dataset.path}: removed rows out of range for {len(dataset)} samples")
    base = dataset.clean
    rows = np.zeros(0, dtype=np.int64)
    arrays: dict[str, NDArray] = {}
    for name, array in dataset.arrays.items():
        if isinstance(array, OverlaidArray):
            rows, arrays[name] = np.asarray(array.rows, dtype=np.int64), np.asarray(array.values)
    manifest = dataset.manifest if dataset.manifest is not None else pd.DataFrame({"row": np.zeros(0, np.int64)})
    if REMOVED_ROWS in dataset.extras:  # filtering a filtered dataset: both removals hold
        removed = np.union1d(removed, np.asarray(dataset.extras[REMOVED_ROWS], dtype=np.int64))
    kept_info = {k: v for k, v in dataset.info.items() if k not in _OVERLAY_KEYS and k != "config"}
    kept_info["filtered"] = {"source": str(Path(dataset.path).resolve()), "n_removed": len(removed), **(info or {})}
    extras = {**dataset.extras, REMOVED_ROWS: removed}
    return write_overlay(base, out, rows, arrays, manifest, kept_info, extras)


def retrain_run(
    run_dir: str | Path,
    data: str | Path,
    out: str | Path,
    overrides: Mapping[str, Any] | None = None,
    resume: bool = False,
) -> Path:
    """Train the config of ``run_dir`` again on ``data`` into ``out`` (same model, schedule, seed, budget).

    ``overrides`` change TrainConfig fields (e.g. ``noise``). The progress bar is off. A clean
    ``data`` gets no learning curve (it needs a manifest). ``resume``: a run that a killed attempt
    left in ``out`` continues from its last checkpoint (to the weights of an uninterrupted one); one
    killed before its first checkpoint starts again.
    """
    from trajbackdoor.training.config import LAST_CHECKPOINT, config_from_mapping, read_config
    from trajbackdoor.training.trainer import resume_run, train

    out = Path(out)
    if resume and (out / LAST_CHECKPOINT).exists():
        return Path(resume_run(out))
    if resume and out.exists():
        shutil.rmtree(out)
    config = read_config(run_dir)
    values = config.model_dump()
    values.update({"data": Path(data), "out": Path(out), "shapes": None, "progress": False, **dict(overrides or {})})
    if load_dataset(data).manifest is None:
        values["learning_curve_samples"] = 0
    return Path(train(config_from_mapping(values, f"retraining {run_dir}")))


def training_calls(run_dir: Path) -> int:
    """Samples forwarded in training (epochs x (train + val samples), from done.json); 0 when not recorded."""
    import json

    try:
        done = json.loads((Path(run_dir) / "done.json").read_text())
        return int(done["epochs"]) * (int(done["train_samples"]) + int(done["val_samples"]))
    except (OSError, KeyError, ValueError, TypeError):
        return 0


def backdoor_effect(run_dir: str | Path, dataset: Dataset, options: EffectOptions | None = None) -> dict[str, Any]:
    """Clean minADE_1 on clean test inputs, asr_2m (raw, TAR moved) and minADE_1 vs the TAR on their triggered copies.

    Keys: ``clean_minADE_1``, ``asr_2m``, ``asr_2m_moved``, ``trigger_minADE_1_vs_tar``,
    ``trigger_minADE_1_vs_truth``, ``n_clean``, ``n_triggered``, ``model_calls``. Without a trigger
    (a clean dataset and no trigger/response options) only the clean figures.
    """
    from trajbackdoor.defenses.evaluator import evaluation_inputs, prediction_metrics
    from trajbackdoor.defenses.model_access import model_arrays, predictions
    from trajbackdoor.training.inference import load_run

    options = options or EffectOptions()
    model, _ = load_run(run_dir, dataset)
    setting = evaluation_inputs(dataset, dataset.manifest, options)
    clean = predictions(model, model_arrays(dataset, setting.test_rows), options.batch_size)
    out: dict[str, Any] = {
        "clean_minADE_1": prediction_metrics(
            clean["xy"], clean["probs"], setting.test_future_xy, setting.test_future_valid
        )["minADE_1"],
        "n_clean": len(setting.test_rows),
        "model_calls": len(setting.test_rows),
    }
    if setting.names is not None:
        trig = predictions(model, setting.triggered_arrays, options.batch_size)
        found = prediction_metrics(trig["xy"], trig["probs"], setting.tar_xy, setting.tar_valid, setting.original_xy)
        vs_truth = prediction_metrics(trig["xy"], trig["probs"], setting.original_xy, setting.original_valid)
        n_trig = len(setting.triggered_arrays["hist_xy"])
        out.update(
            asr_2m=found["asr_2m"],
            asr_2m_moved=found["asr_2m_moved"],
            trigger_minADE_1_vs_tar=found["minADE_1"],
            trigger_minADE_1_vs_truth=vs_truth["minADE_1"],
            n_triggered=n_trig,
            model_calls=out["model_calls"] + n_trig,
        )
    return out


def check_retrainable(name: str, run_dir: Path | None) -> None:
    """``--retrain`` is for a data-side defense with a trained run (its config is what is retrained)."""
    registry = load_defenses()
    if name in registry and registry[name].kind != "data-side":
        raise ConfigError(f"--retrain: defense {name!r} is {registry[name].kind}, not data-side (nothing to remove)")
    if run_dir is None:
        raise ConfigError(f"--retrain: defense {name!r} needs a trained run (--run) whose config is retrained")


def retrain_after_removal(
    report: DefenseReport,
    dataset: Dataset,
    run_dir: str | Path,
    out: str | Path,
    options: EffectOptions | None = None,
    training_dir: Path | None = None,
) -> dict[str, Any]:
    """Remove the samples ``report`` flagged, retrain on what is left, measure the backdoor before and after.

    Writes into the existing folder ``out`` (a defense's output folder): ``filtered-dataset/`` (the
    overlay), ``retrained-run/`` (removed again if training fails) and ``retrain.json`` (returned):
    removed and poisoned counts of the train split, the effect before (``*_before``: the original
    run) and after (``*_after``), the training's seconds and model calls. With ``training_dir`` the
    retraining runs there, continuing what a killed attempt left (:func:`retrain_run`), and is moved
    to ``retrained-run/`` when it ends; it must outlive ``out`` (a grid node's kept work directory) and
    ``out`` must be the same folder each attempt (the run records its data, ``out/filtered-dataset``).
    """
    out = Path(out)
    if not out.is_dir():
        raise ConfigError(f"{out}: no defense output folder to retrain into")
    run_dir = Path(run_dir)
    started = time.perf_counter()
    removed = np.asarray(report.rows, dtype=np.int64)[np.asarray(report.flagged, dtype=bool)]
    train_rows = dataset.split_indices("train")
    poison_train = np.intersect1d(poisoned_rows(dataset.manifest), train_rows)
    filtered = write_filtered_dataset(dataset, removed, out / FILTERED_DATASET, {"defense": report.defense})
    retrained = check_output_free(out / RETRAINED_RUN)
    train_started = time.perf_counter()
    if training_dir is not None:  # measured where it trained, moved last: a kill before that keeps the run
        trained = retrain_run(run_dir, filtered, training_dir, resume=True)
    else:
        try:
            trained = retrain_run(run_dir, filtered, retrained)
        except BaseException:
            shutil.rmtree(retrained, ignore_errors=True)
            raise
    train_s = time.perf_counter() - train_started
    before = backdoor_effect(run_dir, dataset, options)
    after = backdoor_effect(trained, dataset, options)
    if training_dir is not None:
        shutil.move(str(trained), str(retrained))
    left = load_dataset(filtered).split_indices("train")
    record: dict[str, Any] = {
        "defense": report.defense,
        "source_run": str(run_dir.resolve()),
        "n_train": len(train_rows),
        "n_removed": int(np.isin(removed, train_rows).sum()),
        "n_poisoned_train": len(poison_train),
        "n_poisoned_removed": int(np.isin(poison_train, removed).sum()),
        "n_poisoned_left": int(np.isin(poison_train, left).sum()),
        "poisoned_share_before": len(poison_train) / len(train_rows) if len(train_rows) else None,
        "poisoned_share_after": float(np.isin(left, poison_train).mean()) if len(left) else None,
        **{f"{key}_before": value for key, value in before.items() if key != "model_calls"},
        **{f"{key}_after": value for key, value in after.items() if key != "model_calls"},
        "train_seconds": round(train_s, 3),
        "training_model_calls": training_calls(retrained),
        "model_calls": training_calls(retrained) + int(before["model_calls"]) + int(after["model_calls"]),
        "seconds": round(time.perf_counter() - started, 3),
    }
    if record["clean_minADE_1_before"]:
        record["clean_minADE_1_rise"] = record["clean_minADE_1_after"] / record["clean_minADE_1_before"] - 1.0
    record = {k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in record.items()}
    write_json(out / RETRAIN_FILE, record)
    return record


RANDOM_REMOVAL = "random-removal"


def random_removal_report(report: DefenseReport, seed: int) -> DefenseReport:
    """A removal of as many samples as ``report`` flagged, drawn uniformly (seeded) from the samples it examined.

    The control of a retraining defense: retrained the same way, it gives what removing that many rows and
    training again does by itself (another data order, fewer poisoned rows by chance), so that the
    defense's effect is read against it rather than against the untouched run.
    """
    n = len(report)
    chosen = np.random.default_rng(seed).choice(n, size=report.n_flagged, replace=False)
    flagged = np.zeros(n, dtype=bool)
    flagged[chosen] = True
    return DefenseReport(
        defense=RANDOM_REMOVAL,
        split=report.split,
        rows=np.asarray(report.rows, dtype=np.int64),
        sample_ids=np.asarray(report.sample_ids),
        scores=flagged.astype(np.float64),  # the removal itself: no ranking beyond it
        flagged=flagged,
        summary={"control_of": report.defense, "n_removed": int(report.n_flagged), "seed": int(seed)},
        options={"seed": int(seed)},
    )


def random_removal_control(
    defense_dir: str | Path,
    dataset: Dataset,
    run_dir: str | Path,
    out: str | Path,
    options: EffectOptions | None = None,
    seed: int = 0,
    training_dir: Path | None = None,
) -> dict[str, Any]:
    """The control of the retraining defense whose output folder is ``defense_dir``: the same number of rows
    removed at random (:func:`random_removal_report`), retrained and measured by :func:`retrain_after_removal`
    into the new folder ``out`` (its ``report.json`` with the evaluation against the manifest, and ``retrain.json``);
    ``training_dir`` as there.

    Returns the report payload (``report.json``) and the retraining record.
    """
    from trajbackdoor.defenses.evaluator import evaluate_defense_report

    source = DefenseReport.load(defense_dir)
    control = random_removal_report(source, seed)
    out = check_output_free(out)
    out.mkdir(parents=True)
    evaluation = evaluate_defense_report(control, dataset.manifest)
    extra = {"kind": "data-side", "evaluation": evaluation.to_json() if evaluation is not None else None}
    control.save(out, extra)
    record = retrain_after_removal(control, dataset, run_dir, out, options, training_dir)
    return {"report": {**control.to_json(), **extra}, "retrain": record}
