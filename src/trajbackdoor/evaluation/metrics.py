"""Every metric of the project, as small pure NumPy functions over whole arrays (metres).

Shapes: ``pred_xy [N, K, T, 2]`` (K hypotheses), ``probs [N, K]`` (mode probabilities),
``gt_xy [N, T, 2]`` (the true or the TAR future of the target), ``valid [N, T]`` (which future
steps are observed; ``None`` = all). "Over the k most probable modes" means: rank the modes by
probability (ties keep the model's order), keep the first ``min(k, K)`` and take the best of them,
the way the nuScenes prediction challenge does (``nuscenes.eval.prediction.metrics``):

- ``minADE_k``: the smallest mean pointwise error over the top-k modes.
- ``minFDE_k``: the smallest error at the final (last observed) step over the top-k modes.
- ``miss_rate_<d>m_k``: share of samples where *every* top-k mode has a maximum pointwise error
  of at least ``d`` metres (nuScenes: ``max_distances >= tolerance``).
- ``offroad_rate_k``: share of top-k predicted trajectories that leave the drivable area at any
  step (1 - drivable-area compliance); the on-road test itself lives with the maps.
- ``asr_<d>m_moved``: attack success, share of triggered samples whose most probable predicted
  final position lies within ``d`` metres of the TAR's final position (docs/method.md, "The protocol"),
  counted only over samples whose TAR ends more than ``d`` metres from the true future: where
  the TAR barely moves the target (stopped or slow targets), a model that ignores the trigger
  scores a hit for free. ``asr_<d>m_raw`` counts every triggered sample (the paper's wording).

Per-sample functions return ``[N]`` arrays; samples without any valid future step give NaN and
are left out of the means of :func:`summarise`.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.floating]
BoolArray = NDArray[np.bool_]

#: The k of the paper's tables (docs/method.md, "Model and metrics").
DEFAULT_KS = (1, 5)
#: Miss / attack-success distance threshold, metres.
DEFAULT_THRESHOLD_M = 2.0


def top_k_modes(probs: FloatArray, k: int) -> NDArray[np.int64]:
    """Indices ``[N, min(k, K)]`` of the k most probable modes, most probable first (stable on ties)."""
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    probs = np.asarray(probs)
    order = np.argsort(-probs, axis=-1, kind="stable")
    return order[:, : min(k, probs.shape[-1])].astype(np.int64)


def pointwise_errors(pred_xy: FloatArray, gt_xy: FloatArray) -> NDArray[np.float64]:
    """Euclidean distance ``[N, K, T]`` between every hypothesis and the reference at every step."""
    pred = np.asarray(pred_xy, dtype=np.float64)
    gt = np.asarray(gt_xy, dtype=np.float64)
    if pred.ndim != 4 or gt.ndim != 3 or pred.shape[0] != gt.shape[0] or pred.shape[2:] != gt.shape[1:]:
        raise ValueError(f"pred_xy {pred.shape} must be [N, K, T, 2] and gt_xy {gt.shape} [N, T, 2]")
    return np.linalg.norm(pred - gt[:, None], axis=-1)


def _valid_or_all(valid: BoolArray | None, n: int, t: int) -> BoolArray:
    if valid is None:
        return np.ones((n, t), dtype=bool)
    valid = np.asarray(valid, dtype=bool)
    if valid.shape != (n, t):
        raise ValueError(f"valid has shape {valid.shape}, expected {(n, t)}")
    return valid


def ade_per_mode(pred_xy: FloatArray, gt_xy: FloatArray, valid: BoolArray | None = None) -> NDArray[np.float64]:
    """Mean error over the valid steps, per mode ``[N, K]`` (NaN where no step is valid)."""
    errors = pointwise_errors(pred_xy, gt_xy)
    mask = _valid_or_all(valid, errors.shape[0], errors.shape[2])[:, None, :]
    count = mask.sum(axis=-1)
    total = np.where(mask, errors, 0.0).sum(axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / np.maximum(count, 1), np.nan)


def fde_per_mode(pred_xy: FloatArray, gt_xy: FloatArray, valid: BoolArray | None = None) -> NDArray[np.float64]:
    """Error at the last valid step, per mode ``[N, K]`` (NaN where no step is valid)."""
    errors = pointwise_errors(pred_xy, gt_xy)
    n, _, t = errors.shape
    mask = _valid_or_all(valid, n, t)
    last = t - 1 - np.argmax(mask[:, ::-1], axis=-1)  # [N]
    final = errors[np.arange(n), :, last]  # [N, K]
    observed = np.asarray(mask.any(axis=-1))
    return np.where(observed[:, None], final, np.nan)


def max_error_per_mode(pred_xy: FloatArray, gt_xy: FloatArray, valid: BoolArray | None = None) -> NDArray[np.float64]:
    """Largest error over the valid steps, per mode ``[N, K]`` (NaN where no step is valid)."""
    errors = pointwise_errors(pred_xy, gt_xy)
    mask = _valid_or_all(valid, errors.shape[0], errors.shape[2])[:, None, :]
    worst = np.where(mask, errors, -np.inf).max(axis=-1)
    return np.where(np.isfinite(worst), worst, np.nan)


def _best_of_top_k(per_mode: NDArray[np.float64], probs: FloatArray, k: int) -> NDArray[np.float64]:
    top = top_k_modes(probs, k)
    return np.take_along_axis(per_mode, top, axis=1).min(axis=1)


def min_ade_k(
    pred_xy: FloatArray, probs: FloatArray, gt_xy: FloatArray, k: int, valid: BoolArray | None = None
) -> NDArray[np.float64]:
    """minADE over the k most probable modes, per sample ``[N]``."""
    return _best_of_top_k(ade_per_mode(pred_xy, gt_xy, valid), probs, k)


def min_fde_k(
    pred_xy: FloatArray, probs: FloatArray, gt_xy: FloatArray, k: int, valid: BoolArray | None = None
) -> NDArray[np.float64]:
    """minFDE over the k most probable modes, per sample ``[N]``."""
    return _best_of_top_k(fde_per_mode(pred_xy, gt_xy, valid), probs, k)


def miss_k(
    pred_xy: FloatArray,
    probs: FloatArray,
    gt_xy: FloatArray,
    k: int,
    threshold_m: float = DEFAULT_THRESHOLD_M,
    valid: BoolArray | None = None,
) -> NDArray[np.float64]:
    """1.0 where every top-k mode has a maximum pointwise error >= ``threshold_m``, else 0.0 (NaN: no valid step)."""
    best_max = _best_of_top_k(max_error_per_mode(pred_xy, gt_xy, valid), probs, k)
    return np.where(np.isnan(best_max), np.nan, (best_max >= threshold_m).astype(np.float64))


def offroad_k(on_road: BoolArray, probs: FloatArray, k: int, valid: BoolArray | None = None) -> NDArray[np.float64]:
    """Share of the top-k predicted trajectories that leave the drivable area, per sample ``[N]``.

    ``on_road [N, K, T]`` says whether each predicted point lies on the drivable area (see
    :meth:`trajbackdoor.data.maps.RoadMap.on_road`); ``valid [N, T]`` restricts the steps checked.
    """
    on_road = np.asarray(on_road, dtype=bool)
    n, _, t = on_road.shape
    mask = _valid_or_all(valid, n, t)[:, None, :]
    leaves = (~on_road & mask).any(axis=-1)  # [N, K]
    top = top_k_modes(probs, k)
    share = np.take_along_axis(leaves, top, axis=1).mean(axis=1)
    return np.where(mask[:, 0].any(axis=-1), share, np.nan)


def attack_success(
    pred_xy: FloatArray,
    probs: FloatArray,
    target_xy: FloatArray,
    threshold_m: float = DEFAULT_THRESHOLD_M,
    valid: BoolArray | None = None,
) -> NDArray[np.float64]:
    """1.0 where the most probable mode's final position lies within ``threshold_m`` of the TAR's, per sample."""
    final = min_fde_k(pred_xy, probs, target_xy, 1, valid)
    return np.where(np.isnan(final), np.nan, (final < threshold_m).astype(np.float64))


def attack_success_rates(
    pred_xy: FloatArray,
    probs: FloatArray,
    tar_xy: FloatArray,
    truth_xy: FloatArray,
    valid: BoolArray | None = None,
    threshold_m: float = DEFAULT_THRESHOLD_M,
) -> dict[str, float]:
    """``asr_<d>m_moved``, ``asr_<d>m_raw`` and ``share_tar_moved_<d>m`` (see the module doc).

    ``tar_xy`` and ``truth_xy`` are the TAR and the original future of the same triggered samples;
    "the TAR ends more than ``d`` from the truth" compares their last valid steps.
    """
    hit = attack_success(pred_xy, probs, tar_xy, threshold_m, valid)
    moved = fde_per_mode(np.asarray(tar_xy)[:, None], truth_xy, valid)[:, 0] > threshold_m
    scored = ~np.isnan(hit)
    suffix = _threshold_name(threshold_m)
    return {
        f"asr_{suffix}_moved": mean_skipping_nan(hit[scored & moved]),
        f"asr_{suffix}_raw": mean_skipping_nan(hit[scored]),
        f"share_tar_moved_{suffix}": mean_skipping_nan(moved[scored]),
    }


def _threshold_name(threshold_m: float) -> str:
    return f"{threshold_m:g}".replace(".", "p") + "m"


def summarise(
    pred_xy: FloatArray,
    probs: FloatArray,
    gt_xy: FloatArray,
    valid: BoolArray | None = None,
    ks: Sequence[int] = DEFAULT_KS,
    threshold_m: float = DEFAULT_THRESHOLD_M,
    on_road: BoolArray | None = None,
) -> dict[str, float]:
    """Dataset-level means: ``minADE_k``, ``minFDE_k``, ``miss_rate_2m_k`` (and ``offroad_rate_k`` given ``on_road``).

    Means are over samples with at least one valid future step (``n_samples`` counts them). k is
    capped at the model's K, so a single-mode model reports minADE_5 == minADE_1.
    """
    ade = ade_per_mode(pred_xy, gt_xy, valid)
    fde = fde_per_mode(pred_xy, gt_xy, valid)
    worst = max_error_per_mode(pred_xy, gt_xy, valid)
    out: dict[str, float] = {}
    scored = ~np.isnan(ade[:, 0])
    suffix = _threshold_name(threshold_m)
    for k in ks:
        out[f"minADE_{k}"] = mean_skipping_nan(_best_of_top_k(ade, probs, k)[scored])
        out[f"minFDE_{k}"] = mean_skipping_nan(_best_of_top_k(fde, probs, k)[scored])
        out[f"miss_rate_{suffix}_{k}"] = mean_skipping_nan((_best_of_top_k(worst, probs, k) >= threshold_m)[scored])
        if on_road is not None:
            out[f"offroad_rate_{k}"] = mean_skipping_nan(offroad_k(on_road, probs, k, valid)[scored])
    out["n_samples"] = float(scored.sum())
    return out


def mean_skipping_nan(values: NDArray) -> float:
    """Mean over the non-NaN entries (NaN when there are none)."""
    values = np.asarray(values, dtype=np.float64)
    values = values[~np.isnan(values)]
    return float(values.mean()) if len(values) else float("nan")
