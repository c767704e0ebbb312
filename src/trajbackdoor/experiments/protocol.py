"""Experiment adapters: training a node's model and the qualitative scenes.

The backdoor protocol itself (:func:`evaluate_backdoor`, PAPER-SPEC section 6) lives in
:mod:`trajbackdoor.evaluation.backdoor`; it is re-exported here for the node kinds.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from trajbackdoor.core.errors import ConfigError
from trajbackdoor.evaluation import metrics
from trajbackdoor.evaluation.backdoor import _block, original_future, test_indices
from trajbackdoor.evaluation.backdoor import evaluate_backdoor as evaluate_backdoor_of

__all__ = ["evaluate_backdoor", "qualitative_scenes", "test_indices", "train_config", "train_model"]

#: Suffix of the protocol's blocks scored with the model's last epoch's weights (``clean@last``, ...).
LAST_SUFFIX = "@last"


def evaluate_backdoor(
    model_run: Path,
    baseline_run: Path | None,
    dataset: Path,
    trigger: str,
    response: str,
    poisoned_test: Path | None = None,
    poisoned_train: Path | None = None,
    limit: int | None = None,
    batch_size: int = 256,
    seed: int = 0,
) -> dict[str, dict[str, float]]:
    """The protocol's blocks (:func:`~trajbackdoor.evaluation.backdoor.evaluate_backdoor`) for best and last weights.

    Why both: a backdoor learned late, or with dips (issue 14's learning curves), can differ between
    the best-by-val epoch and the last one. The best weights' blocks keep their names, the last
    weights' model blocks are named ``<block>@last``; every block carries ``weights_epoch``. A run
    without last weights gives the best blocks only; a run whose last epoch is its best copies them.
    The trigger and TAR parameters are those of ``poisoned_train``'s manifest (an error if its
    trigger or TAR is not ``trigger`` / ``response``).
    """
    from trajbackdoor.attack.setting import AttackSetting, recorded_attack, resolve_setting
    from trajbackdoor.core.errors import ModelError
    from trajbackdoor.data.dataset import load_dataset
    from trajbackdoor.training.inference import weights_info

    setting = AttackSetting(trigger, response)
    if poisoned_train is not None:
        attack = recorded_attack(load_dataset(poisoned_train))
        if attack is not None:
            setting = resolve_setting(attack, poisoned_train, trigger, response)
    common: dict[str, Any] = {
        "dataset": dataset, "trigger": trigger, "response": response, "poisoned_test": poisoned_test,
        "poisoned_train": poisoned_train, "limit": limit, "batch_size": batch_size, "seed": seed,
        "trigger_params": setting.trigger_params, "response_params": setting.response_params,
        "limits": setting.limits,
    }  # fmt: skip
    blocks = evaluate_backdoor_of(model_run=model_run, baseline_run=baseline_run, weights="best", **common)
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
        last = evaluate_backdoor_of(model_run=model_run, baseline_run=None, weights="last", **common)
    for name, values in last.items():
        blocks[f"{name}{LAST_SUFFIX}"] = {
            **values,
            "weights_epoch": float("nan") if last_epoch is None else float(last_epoch),
        }
    return blocks


def train_model(data: Path, config: Mapping[str, Any], out: Path, threads: int, resume: bool = False) -> Path:
    """Train the node's model on ``data`` into ``out`` with :func:`trajbackdoor.training.trainer.train` (``resume``:
    continue the run in ``out`` from its last checkpoint)."""
    from trajbackdoor.training.trainer import train

    return Path(train(train_config(data, config, out), resume=resume))


def train_config(data: Path, config: Mapping[str, Any], out: Path) -> Any:
    """The :class:`~trajbackdoor.training.config.TrainConfig` of a train node's config."""
    from trajbackdoor.training.config import TrainConfig

    model = dict(config["model"])
    values = {
        "data": data,
        "out": out,
        "model": model["model"],
        "preset": model.get("preset", "small"),
        "model_options": dict(model.get("model_options", {})),
        "modes": int(config["modes"]),
        "noise": str(config.get("noise", "none")),
        "seed": int(config["seed"]),
        "progress": False,
        **dict(config["train"]),
    }
    try:
        return TrainConfig(**values)
    except Exception as exc:  # pydantic.ValidationError: name the field
        raise ConfigError(f"train node: invalid training config ({exc})") from exc


def _mode_spread_m(xy: NDArray) -> NDArray[np.float64]:
    """Mean distance of the modes' final positions to their centroid, per sample [N]."""
    final = np.asarray(xy, dtype=np.float64)[:, :, -1]
    return np.linalg.norm(final - final.mean(axis=1, keepdims=True), axis=-1).mean(axis=1)


def qualitative_scenes(
    model_run: Path,
    dataset: Path,
    trigger: str,
    response: str,
    n_scenes: int,
    seed: int,
    out: Path,
    n_candidates: int = 64,
) -> dict[str, Any]:
    """Predictions on test scenes with and without the trigger, saved to ``out`` (npz) for the figure.

    Among ``n_candidates`` seeded test samples where the trigger can be placed, the scenes shown
    are those whose TAR departs most from the ground truth (where a collapse onto the TAR is
    visible); the blocks summarise all candidates, so the claim does not rest on the shown scene.
    """
    from trajbackdoor.attack import make_triggered
    from trajbackdoor.attack.setting import setting_of_run
    from trajbackdoor.data.dataset import load_dataset
    from trajbackdoor.training.inference import load_run, predict

    clean = load_dataset(dataset)
    model, config = load_run(model_run, clean)
    candidates = test_indices(clean, n_candidates, seed)
    setting = setting_of_run(model_run, trigger, response)  # the parameters the training data was poisoned with
    triggered = make_triggered(
        clean, candidates, trigger, response, seed, None, setting.trigger_params, setting.response_params,
        limits=setting.limits,
    )  # fmt: skip
    used = np.asarray(triggered.indices, dtype=np.int64)
    if len(used) == 0:
        raise ConfigError(f"{dataset}: the {trigger!r} trigger fits none of {len(candidates)} test samples")
    arrays = {name: np.asarray(value) for name, value in triggered.arrays.items()}
    clean_arrays = clean.take(used)
    original_xy, original_valid = original_future(triggered, clean)
    pred_clean = predict(model, clean_arrays, None, 256, config)
    pred_trigger = predict(model, arrays, None, 256, config)
    tar_xy, tar_valid = arrays["fut_xy"][:, 0], arrays["fut_valid"][:, 0]
    departure = metrics.ade_per_mode(tar_xy[:, None], original_xy, original_valid)[:, 0]
    shown = np.argsort(-np.nan_to_num(departure, nan=-1.0), kind="stable")[:n_scenes]
    slot = _trigger_slots(triggered, len(used))
    meta = clean.meta.iloc[used[shown]]
    payload: dict[str, NDArray] = {
        **{f"clean_{name}": value[shown] for name, value in clean_arrays.items()},
        **{f"trigger_{name}": value[shown] for name, value in arrays.items() if name in clean_arrays},
        "original_fut_xy": original_xy[shown],
        "pred_clean_xy": pred_clean["xy"][shown],
        "pred_clean_probs": pred_clean["probs"][shown],
        "pred_trigger_xy": pred_trigger["xy"][shown],
        "pred_trigger_probs": pred_trigger["probs"][shown],
        "trigger_slot": slot[shown],
        "sample_index": used[shown],
        "map_id": meta["map_id"].to_numpy(dtype=str),
        "origin": meta[["origin_x", "origin_y", "origin_yaw"]].to_numpy(dtype=np.float64),
        "dataset_path": np.asarray(str(Path(dataset).resolve())),
    }
    tmp = out.with_name(f".{out.stem}.tmp.npz")
    np.savez_compressed(tmp, allow_pickle=False, **payload)
    tmp.replace(out)
    spread_clean, spread_trigger = _mode_spread_m(pred_clean["xy"]), _mode_spread_m(pred_trigger["xy"])
    gt_xy, gt_valid = clean_arrays["fut_xy"][:, 0], clean_arrays["fut_valid"][:, 0]
    blocks = {
        "scenes_clean": {**_block(pred_clean, gt_xy, gt_valid), "mode_spread_m": float(spread_clean.mean())},
        "scenes_clean_vs_tar": _block(pred_clean, tar_xy, tar_valid, original_xy),
        "scenes_trigger": {
            **_block(pred_trigger, tar_xy, tar_valid, original_xy),
            "mode_spread_m": float(spread_trigger.mean()),
        },
        "scenes_trigger_vs_gt": _block(pred_trigger, original_xy, original_valid),
    }
    return {"blocks": blocks, "n_candidates": len(candidates), "n_triggered": len(used), "shown": used[shown].tolist()}


def _trigger_slots(triggered: Any, n: int) -> NDArray[np.int64]:
    manifest = getattr(triggered, "manifest", None)
    for column in ("trigger_slot", "slot", "trigger_agent_slot"):
        if manifest is not None and column in manifest.columns and len(manifest) == n:
            return manifest[column].to_numpy(dtype=np.int64)
    return np.full(n, -1, dtype=np.int64)
