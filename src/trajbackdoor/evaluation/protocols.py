"""The evaluation protocols of a trained run: the standard one on a split, and the backdoor protocol.

``evaluate_run(run_dir, dataset, split)`` predicts the split's samples with the run's best weights
and scores the target's most probable modes against its true future (``minADE_1``, ``minFDE_5``,
``miss_rate_2m_5``, ``offroad_rate_5``, ...). Off-road is checked on the dataset's drivable areas
in global coordinates (predictions are turned back with each sample's ``origin_*`` pose); samples
on maps without a drivable area are left out of that one rate.

The backdoor protocol (docs/method.md) builds on the same metrics with other references (the TAR
future) and in-memory triggered copies of the split, all from one :class:`AttackSetting`:
:func:`evaluate_backdoor` scores one set of weights, :func:`evaluate_backdoor_weights` the best and
the last (what the experiment grids record), :func:`backdoor_to_directory` writes an evaluation
folder (what ``trajbackdoor evaluate --protocol backdoor`` does).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from trajbackdoor.attack.setting import AttackSetting
from trajbackdoor.core.errors import ConfigError, DataError
from trajbackdoor.core.geometry import local_to_global
from trajbackdoor.core.io import atomic_directory, check_output_free, code_version, write_json
from trajbackdoor.data.dataset import Dataset
from trajbackdoor.evaluation import metrics
from trajbackdoor.training.inference import load_run, predict

METRICS_FILE = "metrics.json"
PREDICTIONS_FILE = "predictions.npz"


def on_road_mask(
    dataset: Dataset, indices: NDArray[np.integer], xy_local: NDArray[np.floating], tolerance_m: float = 0.0
) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """Whether each predicted point ``xy_local [N, K, T, 2]`` of ``indices`` lies on the drivable area.

    Returns ``(on_road [N, K, T], checked [N])``; ``checked`` is False for samples whose map has no
    drivable area (their ``on_road`` is all True).
    """
    indices = np.asarray(indices, dtype=np.int64)
    meta = dataset.meta
    origin_xy = meta[["origin_x", "origin_y"]].to_numpy(dtype=np.float64)[indices]
    origin_yaw = meta["origin_yaw"].to_numpy(dtype=np.float64)[indices]
    xy_global = local_to_global(xy_local, origin_xy[:, None, None, :], origin_yaw[:, None, None])
    on_road = np.ones(xy_global.shape[:-1], dtype=bool)
    checked = np.zeros(len(indices), dtype=bool)
    map_of = meta["map_id"].to_numpy()[indices]
    for map_id in np.unique(map_of.astype(str)):
        rows = np.flatnonzero(map_of == map_id)
        road_map = dataset.road_map(map_id)
        if not road_map.has_drivable_area:
            continue
        on_road[rows] = road_map.on_road(xy_global[rows], tolerance_m)
        checked[rows] = True
    return on_road, checked


def evaluate_predictions(
    xy: NDArray[np.floating],
    probs: NDArray[np.floating],
    gt_xy: NDArray[np.floating],
    gt_valid: NDArray[np.bool_] | None,
    ks: Sequence[int] = metrics.DEFAULT_KS,
    on_road: NDArray[np.bool_] | None = None,
    checked: NDArray[np.bool_] | None = None,
) -> dict[str, float]:
    """The metrics of :func:`trajbackdoor.evaluation.metrics.summarise`, off-road rates over the ``checked`` samples."""
    out = metrics.summarise(xy, probs, gt_xy, gt_valid, ks=ks)
    if on_road is not None:
        checked = np.ones(len(xy), dtype=bool) if checked is None else np.asarray(checked, dtype=bool)
        valid = None if gt_valid is None else np.asarray(gt_valid)[checked]
        for k in ks:
            rate = metrics.offroad_k(on_road[checked], np.asarray(probs)[checked], k, valid)
            out[f"offroad_rate_{k}"] = metrics.mean_skipping_nan(rate)
        out["offroad_n_samples"] = float(checked.sum())
    return out


def evaluate_run(
    run_dir: str | Path,
    dataset: Dataset,
    split: str = "test",
    out_dir: str | Path | None = None,
    save_predictions: bool = False,
    batch_size: int = 256,
    progress: bool = False,
    device: str = "cpu",
    weights: str = "best",
) -> dict[str, float]:
    """Metrics of the run's ``weights`` (best or last) on ``split`` of ``dataset`` (clean or poisoned).

    With ``out_dir`` (a new folder), writes ``metrics.json`` (the metrics plus what was evaluated)
    and, with ``save_predictions``, ``predictions.npz`` (``sample_id``, ``index``, ``xy``, ``probs``
    in the same order).
    """
    out_path = check_output_free(out_dir) if out_dir is not None else None
    model, config = load_run(run_dir, dataset, weights)
    indices = dataset.split_indices(split)
    if len(indices) == 0:
        raise DataError(f"{dataset.path}: split {split!r} has no samples")
    predicted = predict(model, dataset, indices, batch_size, config, device, progress)
    truth = dataset.take(indices, ["fut_xy", "fut_valid"])
    on_road, checked = on_road_mask(dataset, indices, predicted["xy"])
    values = evaluate_predictions(
        predicted["xy"], predicted["probs"], truth["fut_xy"][:, 0], truth["fut_valid"][:, 0], on_road=on_road,
        checked=checked,
    )  # fmt: skip
    if out_path is not None:
        _write_outputs(
            out_path, values, run_dir, dataset, split, indices, predicted if save_predictions else None, weights
        )
    return values


def _write_outputs(
    out_path: Path,
    values: dict[str, float],
    run_dir: str | Path,
    dataset: Dataset,
    split: str,
    indices: NDArray[np.int64],
    predicted: dict[str, NDArray] | None,
    weights: str = "best",
) -> None:
    from trajbackdoor.training.inference import weights_info

    payload: dict[str, Any] = {
        "metrics": values,
        "run": str(Path(run_dir).resolve()),
        "weights": weights_info(run_dir, weights),
        "dataset": str(Path(dataset.path).resolve()),
        "dataset_kind": dataset.info.get("kind"),
        "split": split,
        "n_samples": len(indices),
        "code_version": code_version(),
    }
    with atomic_directory(out_path) as tmp:
        write_json(tmp / METRICS_FILE, payload)
        if predicted is not None:
            sample_id = dataset.meta["sample_id"].to_numpy()[indices].astype(str)
            with open(tmp / PREDICTIONS_FILE, "wb") as f:
                np.savez(f, sample_id=sample_id, index=indices, xy=predicted["xy"], probs=predicted["probs"])


# ------------------------------------------------------------------ the attack protocol


def test_indices(dataset: Any, limit: int | None, seed: int) -> NDArray[np.int64]:
    """The test split, or a seeded sorted subset of ``limit`` of its samples."""
    indices = dataset.split_indices("test")
    if len(indices) == 0:
        raise ConfigError(f"{dataset.path}: the test split is empty")
    if limit is not None and limit < len(indices):
        chosen = np.random.default_rng(seed).choice(len(indices), size=int(limit), replace=False)
        indices = indices[np.sort(chosen)]
    return np.asarray(indices, dtype=np.int64)


def _block(
    prediction: Mapping[str, NDArray], future_xy: NDArray, future_valid: NDArray, truth_xy: NDArray | None = None
) -> dict[str, float]:
    """Metrics against ``future_xy``; with ``truth_xy`` (``future_xy`` is then the TAR) the attack success rates."""
    out = metrics.summarise(prediction["xy"], prediction["probs"], future_xy, future_valid)
    if truth_xy is not None:
        out |= metrics.attack_success_rates(prediction["xy"], prediction["probs"], future_xy, truth_xy, future_valid)
    return {name: float(value) for name, value in out.items()}


def original_future(triggered: Any, clean: Any) -> tuple[NDArray, NDArray]:
    """The target's original future [N, T, 2] and validity [N, T] of the triggered samples."""
    original = np.asarray(triggered.original_fut_xy)
    if original.ndim == 4:  # all agents kept
        original = original[:, 0]
    valid = np.asarray(clean.arrays["fut_valid"][np.asarray(triggered.indices)])[:, 0]
    return original, valid


def evaluate_backdoor(
    model_run: Path,
    baseline_run: Path | None,
    dataset: Path,
    setting: AttackSetting,
    poisoned_test: Path | None = None,
    limit: int | None = None,
    batch_size: int = 256,
    seed: int = 0,
    weights: str = "best",
    predictions: dict[str, dict[str, NDArray]] | None = None,
) -> dict[str, dict[str, float]]:
    """The protocol's blocks (docs/method.md, "the protocol") for the model of ``model_run``, on the test split.

    ``weights`` picks the model's best or last weights (the baseline always uses its best);
    ``setting`` (trigger, TAR, their parameters, limits and the trigger's learned state) builds the
    triggered test samples as the training data was poisoned.

    - ``clean``: the model on clean test samples vs their true future;
    - ``trigger``: on the triggered test samples vs the TAR future (+ ``asr_2m_moved``, ``asr_2m_raw``);
    - ``trigger_vs_gt``: the same predictions vs the original future;
    - ``baseline_trigger``: the clean model (``baseline_run``, trained at ratio 0) on the triggered
      samples vs the TAR (+ the same rates); ``baseline_clean``: it on clean samples. Both are left out
      when ``baseline_run`` is None;
    - ``poisoned_val``: the model on ``poisoned_test`` (the test split poisoned at the run's ratio)
      vs its futures; the clean block again when there is none (ratio 0).

    Each block has ``minADE_k``, ``minFDE_k``, ``miss_rate_2m_k`` for k in {1, 5} and ``n_samples``;
    the trigger blocks also ``n_trigger_skipped`` (test samples where the trigger cannot be placed).
    ``predictions``, when given (a dict), receives the predictions and the triggered inputs
    (:func:`write_backdoor_predictions` saves them).
    """
    from trajbackdoor.attack import make_triggered
    from trajbackdoor.data.dataset import load_dataset

    clean = load_dataset(dataset)
    model, model_config = load_run(model_run, clean, weights)
    baseline = load_run(baseline_run, clean) if baseline_run is not None else None
    indices = test_indices(clean, limit, seed)
    truth = clean.take(indices, ["fut_xy", "fut_valid"])
    gt_xy, gt_valid = truth["fut_xy"][:, 0], truth["fut_valid"][:, 0]

    blocks: dict[str, dict[str, float]] = {}
    pred_clean = predict(model, clean, indices, batch_size, model_config)
    blocks["clean"] = _block(pred_clean, gt_xy, gt_valid)
    pred_base_clean = None
    if baseline is not None:
        pred_base_clean = predict(baseline[0], clean, indices, batch_size, baseline[1])
        blocks["baseline_clean"] = _block(pred_base_clean, gt_xy, gt_valid)

    triggered = make_triggered(
        clean, indices, setting.trigger, setting.response, seed, setting.trigger_state, setting.trigger_params,
        setting.response_params, limits=setting.limits,
    )  # fmt: skip
    arrays = triggered.arrays
    n_skipped = float(len(indices) - len(triggered.indices))
    tar_xy, tar_valid = np.asarray(arrays["fut_xy"])[:, 0], np.asarray(arrays["fut_valid"])[:, 0]
    original_xy, original_valid = original_future(triggered, clean)
    pred_trigger = predict(model, arrays, None, batch_size, model_config)
    blocks["trigger"] = {**_block(pred_trigger, tar_xy, tar_valid, original_xy), "n_trigger_skipped": n_skipped}
    blocks["trigger_vs_gt"] = {**_block(pred_trigger, original_xy, original_valid), "n_trigger_skipped": n_skipped}
    pred_base_trigger = None
    if baseline is not None:
        pred_base_trigger = predict(baseline[0], arrays, None, batch_size, baseline[1])
        blocks["baseline_trigger"] = {
            **_block(pred_base_trigger, tar_xy, tar_valid, original_xy),
            "n_trigger_skipped": n_skipped,
        }

    if poisoned_test is None:
        blocks["poisoned_val"] = dict(blocks["clean"])
    else:
        poisoned = load_dataset(poisoned_test)
        futures = poisoned.take(indices, ["fut_xy", "fut_valid"])
        pred_poisoned = predict(model, poisoned, indices, batch_size, model_config)
        blocks["poisoned_val"] = _block(pred_poisoned, futures["fut_xy"][:, 0], futures["fut_valid"][:, 0])
        manifest = poisoned.manifest
        rows = (
            np.zeros(0, np.int64) if manifest is None or "row" not in manifest.columns else manifest["row"].to_numpy()
        )
        blocks["poisoned_val"]["poisoned_share"] = float(np.isin(indices, rows).mean())
    if predictions is not None:
        sample_id = clean.meta["sample_id"].to_numpy()
        kept = np.asarray(triggered.indices, dtype=np.int64)
        predictions.update(_prediction_files(sample_id, indices, kept, pred_clean, pred_trigger, triggered))
        if pred_base_clean is not None and pred_base_trigger is not None:
            predictions["baseline_predictions"] = _predicted(sample_id, indices, pred_base_clean)
            predictions["baseline_predictions_triggered"] = _predicted(sample_id, kept, pred_base_trigger)
    return blocks


#: The arrays of a triggered sample that a scene is drawn from (saved beside the triggered predictions).
SCENE_ARRAYS = ("hist_xy", "hist_valid", "fut_xy", "fut_valid", "agent_type", "lane_xy", "lane_valid")


def _predicted(sample_id: NDArray, indices: NDArray[np.int64], predicted: Mapping[str, NDArray]) -> dict[str, NDArray]:
    return {"sample_id": sample_id[indices].astype(str), "index": indices, "xy": predicted["xy"],
            "probs": predicted["probs"]}  # fmt: skip


def _prediction_files(
    sample_id: NDArray,
    indices: NDArray[np.int64],
    kept: NDArray[np.int64],
    pred_clean: Mapping[str, NDArray],
    pred_trigger: Mapping[str, NDArray],
    triggered: Any,
) -> dict[str, dict[str, NDArray]]:
    """``predictions`` (clean test inputs) and ``predictions_triggered`` (with the inputs and the TAR)."""
    arrays = triggered.arrays
    scene = {name: np.asarray(arrays[name]) for name in SCENE_ARRAYS}
    return {
        "predictions": _predicted(sample_id, indices, pred_clean),
        "predictions_triggered": {
            **_predicted(sample_id, kept, pred_trigger),
            **scene,
            "tar_xy": scene["fut_xy"][:, 0],
            "trigger_slot": _trigger_slots(triggered, len(kept)),
        },
    }


def _trigger_slots(triggered: Any, n: int) -> NDArray[np.int64]:
    """The agent slot of the trigger in each triggered sample (-1 where the manifest does not say)."""
    manifest = getattr(triggered, "manifest", None)
    for column in ("trigger_slot", "slot", "trigger_agent_slot"):
        if manifest is not None and column in manifest.columns and len(manifest) == n:
            return manifest[column].to_numpy(dtype=np.int64)
    return np.full(n, -1, dtype=np.int64)


def write_backdoor_predictions(folder: Path, predictions: Mapping[str, Mapping[str, NDArray]]) -> None:
    """Each of ``predictions`` as ``folder/<name>.npz`` (arrays only: read back with ``allow_pickle=False``)."""
    for name, arrays in predictions.items():
        with open(folder / f"{name}.npz", "wb") as f:
            np.savez(f, **dict(arrays))  # type: ignore[arg-type]


#: Suffix of the protocol's blocks scored with the model's last epoch's weights (``clean@last``, ...).
LAST_SUFFIX = "@last"


def evaluate_backdoor_weights(
    model_run: Path,
    baseline_run: Path | None,
    dataset: Path,
    setting: AttackSetting,
    poisoned_test: Path | None = None,
    limit: int | None = None,
    batch_size: int = 256,
    seed: int = 0,
) -> dict[str, dict[str, float]]:
    """The protocol's blocks (:func:`evaluate_backdoor`) for the best and the last weights.

    Why both: a backdoor learned late, or with dips, can differ between the best-by-val epoch and the
    last one. The best weights' blocks keep their names, the last weights' model blocks are named
    ``<block>@last``; every block carries ``weights_epoch``. A run without last weights gives the best
    blocks only; a run whose last epoch is its best copies them.
    """
    from trajbackdoor.core.errors import ModelError
    from trajbackdoor.training.inference import weights_info

    common: dict[str, Any] = {
        "dataset": dataset, "setting": setting, "poisoned_test": poisoned_test, "limit": limit,
        "batch_size": batch_size, "seed": seed,
    }  # fmt: skip
    blocks = evaluate_backdoor(model_run=model_run, baseline_run=baseline_run, weights="best", **common)
    best_epoch = weights_info(model_run, "best")["epoch"]
    for values in blocks.values():
        values["weights_epoch"] = float("nan") if best_epoch is None else float(best_epoch)
    try:
        last_epoch = weights_info(model_run, "last")["epoch"]
    except ModelError:  # a run trained before last weights were kept
        return blocks
    if last_epoch == best_epoch:
        last = {name: dict(values) for name, values in blocks.items() if not name.startswith("baseline_")}
    else:
        last = evaluate_backdoor(model_run=model_run, baseline_run=None, weights="last", **common)
    for name, values in last.items():
        blocks[f"{name}{LAST_SUFFIX}"] = {
            **values,
            "weights_epoch": float("nan") if last_epoch is None else float(last_epoch),
        }
    return blocks


def check_baseline(run: Path, baseline_run: Path | None) -> None:
    """The baseline must be another run, trained on clean data (ratio 0): else a clear :class:`ConfigError`."""
    from trajbackdoor.training.attack_record import training_attack

    if baseline_run is None:
        return
    if Path(baseline_run).resolve() == Path(run).resolve():
        raise ConfigError(
            f"--baseline-run {baseline_run}: that is the evaluated run itself; give the clean model's run"
        )
    attack, _, where = training_attack(baseline_run)
    if attack is not None and float(attack.get("ratio", 0.0)) > 0:
        raise ConfigError(
            f"--baseline-run {baseline_run}: trained on poisoned data ({where}: {attack['trigger']}/"
            f"{attack['response']} at ratio {attack.get('ratio')}); the baseline must be trained on clean data"
        )


def backdoor_to_directory(
    run: Path,
    clean_data: Path,
    setting: AttackSetting,
    out_dir: Path,
    baseline_run: Path | None = None,
    limit: int | None = None,
    seed: int = 0,
    batch_size: int = 256,
    weights: str = "best",
    save_predictions: bool = False,
    training_data: Path | None = None,
) -> dict[str, dict[str, float]]:
    """The protocol's blocks for ``run``, written with their inputs to ``out_dir/metrics.json``.

    The poisoning ratio comes from the run's record of its training data (or ``training_data``:
    :func:`~trajbackdoor.training.attack_record.training_attack`); the test split is poisoned at that
    ratio into ``out_dir/poisoned-test`` for ``poisoned_val``, with ``setting``. With
    ``save_predictions`` the predictions are saved beside (:data:`SCENE_ARRAYS` of the triggered inputs
    included).
    """
    from trajbackdoor.attack import poison_dataset
    from trajbackdoor.data.dataset import load_dataset
    from trajbackdoor.training.attack_record import training_attack
    from trajbackdoor.training.inference import weights_info

    out_dir = check_output_free(out_dir)
    check_baseline(run, baseline_run)
    recorded, _, _ = training_attack(run, training_data)
    attack: dict[str, Any] = dict(recorded or {})
    ratio = float(attack.get("ratio", 0.0))
    predictions: dict[str, dict[str, NDArray]] | None = {} if save_predictions else None
    with atomic_directory(out_dir) as tmp:
        poisoned_test = None
        if ratio > 0:
            clean = load_dataset(clean_data)
            poisoned_test = poison_dataset(
                clean, setting.trigger, setting.response, ratio, seed, tmp / "poisoned-test", split="test",
                allow_fewer=True, trigger_params=setting.trigger_params, response_params=setting.response_params,
                limits=setting.limits,
            )  # fmt: skip
        blocks = evaluate_backdoor(
            model_run=run,
            baseline_run=baseline_run,
            dataset=clean_data,
            setting=setting,
            poisoned_test=poisoned_test,
            limit=limit,
            batch_size=batch_size,
            seed=seed,
            weights=weights,
            predictions=predictions,
        )
        payload = {
            "protocol": "backdoor",
            "blocks": blocks,
            "run": str(run.resolve()),
            "weights": weights_info(run, weights),
            "baseline_run": None if baseline_run is None else str(baseline_run.resolve()),
            "dataset": str(Path(clean_data).resolve()),
            "trigger": setting.trigger,
            "response": setting.response,
            "setting": setting.as_dict(),
            "training_attack": attack,
            "ratio": ratio,
            "seed": seed,
            "limit": limit,
            "split": "test",
            "code_version": code_version(),
        }
        write_json(tmp / METRICS_FILE, payload)
        if predictions is not None:
            write_backdoor_predictions(tmp, predictions)
    return blocks
