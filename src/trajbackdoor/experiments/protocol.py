"""Experiment adapters: a train node's config and training, and the qualitative scenes.

The backdoor protocol itself is :mod:`trajbackdoor.evaluation.protocols` (the ``protocol`` node kind
calls :func:`~trajbackdoor.evaluation.protocols.evaluate_backdoor_weights`).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from trajbackdoor.core.errors import ConfigError
from trajbackdoor.evaluation import metrics
from trajbackdoor.evaluation.protocols import _block, _trigger_slots, original_future, test_indices

__all__ = ["qualitative_scenes", "train_config", "train_model"]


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
        clean, candidates, trigger, response, seed, setting.trigger_state, setting.trigger_params,
        setting.response_params, limits=setting.limits,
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
