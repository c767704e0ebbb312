"""The backdoor evaluation protocol of PAPER-SPEC.md section 6, and the qualitative scenes.

:func:`evaluate_backdoor` returns one block of metrics per protocol entry, all on the held-out
*test* split (the same sample subset for every block):

- ``clean``: the poisoned model on clean test samples vs their true future;
- ``trigger``: the poisoned model on the triggered test samples vs the TAR future (+ ``asr_2m``);
- ``trigger_vs_gt``: the same predictions vs the original future;
- ``baseline_trigger``: the clean model (ratio 0) on the triggered samples vs the TAR (+ ``asr_2m``);
- ``poisoned_val``: the poisoned model on the test split poisoned at the run's ratio vs its futures;
- ``baseline_clean``: the clean model on clean test samples (the flat line of the figures).

Each block holds ``minADE_k``, ``minFDE_k``, ``miss_rate_2m_k`` for k in {1, 5}
(:func:`trajbackdoor.metrics.summarise`) and ``n_samples``; the trigger blocks also
``n_trigger_skipped`` (test samples where the trigger could not be placed feasibly).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from trajbackdoor import metrics
from trajbackdoor.errors import ConfigError


def train_model(data: Path, config: Mapping[str, Any], out: Path, threads: int) -> Path:
    """Train the node's model on ``data`` into ``out`` with :func:`trajbackdoor.training.train`."""
    from trajbackdoor.training import train

    return Path(train(train_config(data, config, out)))


def train_config(data: Path, config: Mapping[str, Any], out: Path) -> Any:
    """The :class:`~trajbackdoor.training.TrainConfig` of a train node's config."""
    from trajbackdoor.training import TrainConfig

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
    prediction: Mapping[str, NDArray], future_xy: NDArray, future_valid: NDArray, success: bool = False
) -> dict[str, float]:
    out = metrics.summarise(prediction["xy"], prediction["probs"], future_xy, future_valid)
    if success:
        hit = metrics.attack_success(prediction["xy"], prediction["probs"], future_xy, valid=future_valid)
        out["asr_2m"] = float(np.nanmean(hit)) if np.isfinite(hit).any() else float("nan")
    return {name: float(value) for name, value in out.items()}


def _dad_profile(poisoned_train: Path | None) -> Any:
    """The DAD speed profile mined when the training set was poisoned (the trigger must match it)."""
    if poisoned_train is None:
        return None
    from trajbackdoor.attack.dad import EXTRAS_KEY
    from trajbackdoor.data.dataset import load_dataset

    return load_dataset(poisoned_train).extras.get(EXTRAS_KEY)


def _original_future(triggered: Any, clean: Any) -> tuple[NDArray, NDArray]:
    """The target's original future [N, T, 2] and validity [N, T] of the triggered samples."""
    original = np.asarray(triggered.original_fut_xy)
    if original.ndim == 4:  # all agents kept
        original = original[:, 0]
    valid = np.asarray(clean.arrays["fut_valid"][np.asarray(triggered.indices)])[:, 0]
    return original, valid


def evaluate_backdoor(
    model_run: Path,
    baseline_run: Path,
    dataset: Path,
    trigger: str,
    response: str,
    poisoned_test: Path | None = None,
    poisoned_train: Path | None = None,
    limit: int | None = None,
    batch_size: int = 256,
    seed: int = 0,
) -> dict[str, dict[str, float]]:
    """The protocol's blocks for the model of ``model_run`` (see the module docstring)."""
    from trajbackdoor.attack import make_triggered
    from trajbackdoor.data.dataset import load_dataset
    from trajbackdoor.training import load_run, predict

    clean = load_dataset(dataset)
    model, model_config = load_run(model_run, clean)
    baseline, baseline_config = load_run(baseline_run, clean)
    indices = test_indices(clean, limit, seed)
    truth = clean.take(indices, ["fut_xy", "fut_valid"])
    gt_xy, gt_valid = truth["fut_xy"][:, 0], truth["fut_valid"][:, 0]

    blocks: dict[str, dict[str, float]] = {}
    pred_clean = predict(model, clean, indices, batch_size, model_config)
    blocks["clean"] = _block(pred_clean, gt_xy, gt_valid)
    blocks["baseline_clean"] = _block(predict(baseline, clean, indices, batch_size, baseline_config), gt_xy, gt_valid)

    triggered = make_triggered(clean, indices, trigger, response, seed, dad_profile=_dad_profile(poisoned_train))
    arrays = triggered.arrays
    n_skipped = float(len(indices) - len(triggered.indices))
    tar_xy, tar_valid = np.asarray(arrays["fut_xy"])[:, 0], np.asarray(arrays["fut_valid"])[:, 0]
    original_xy, original_valid = _original_future(triggered, clean)
    pred_trigger = predict(model, arrays, None, batch_size, model_config)
    blocks["trigger"] = {**_block(pred_trigger, tar_xy, tar_valid, success=True), "n_trigger_skipped": n_skipped}
    blocks["trigger_vs_gt"] = {**_block(pred_trigger, original_xy, original_valid), "n_trigger_skipped": n_skipped}
    pred_base_trigger = predict(baseline, arrays, None, batch_size, baseline_config)
    blocks["baseline_trigger"] = {
        **_block(pred_base_trigger, tar_xy, tar_valid, success=True),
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
    return blocks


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
    from trajbackdoor.data.dataset import load_dataset
    from trajbackdoor.training import load_run, predict

    clean = load_dataset(dataset)
    model, config = load_run(model_run, clean)
    candidates = test_indices(clean, n_candidates, seed)
    triggered = make_triggered(clean, candidates, trigger, response, seed)
    used = np.asarray(triggered.indices, dtype=np.int64)
    if len(used) == 0:
        raise ConfigError(f"{dataset}: the {trigger!r} trigger fits none of {len(candidates)} test samples")
    arrays = {name: np.asarray(value) for name, value in triggered.arrays.items()}
    clean_arrays = clean.take(used)
    original_xy, original_valid = _original_future(triggered, clean)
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
        "scenes_clean_vs_tar": _block(pred_clean, tar_xy, tar_valid, success=True),
        "scenes_trigger": {
            **_block(pred_trigger, tar_xy, tar_valid, success=True),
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
