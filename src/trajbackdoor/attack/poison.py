"""Poisoning: choose samples, apply trigger + TAR, check plausibility, write a sparse overlay + manifest.

:func:`poison_dataset` poisons exactly ``round(ratio * N_split)`` samples of a split, chosen with
the seed among those where the trigger can be placed plausibly: the split is shuffled with the
seed and walked in that order; a sample whose trigger fails every attempt (or whose TAR is not
approximately drivable) is skipped, counted by reason, and the next one is taken. Each sample's
random numbers are drawn once per dataset row from the seed, so the outcome of a sample does not
depend on the others and the result is byte-identical for the same inputs and seed. Nothing is
written until every check has passed; the clean dataset is never written to.

:func:`make_triggered` applies the same functions in memory to given rows (e.g. the test split)
for evaluation: samples where the trigger can't be placed are skipped and counted, not replaced.

Manifest columns: ``sample_id, row, split, trigger, response, mode, trigger_slot, replaced_agent``
(the inserted vehicle took the slot of the farthest neighbour), ``v0_mps`` (the trigger vehicle's
initial speed), ``placement_distance_m`` (see each trigger), ``placed_on_lane`` (lane graph, else
the fallback path), ``attempt``, ``target_v0_mps`` (the TAR's v0), ``seed``, the per-sample values
of the trigger (e.g. ``mimicked_slot``) and response (e.g. ``curve_radius_m``), and every scalar
parameter as ``trigger_<name>`` / ``response_<name>``.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from numpy.typing import NDArray

from trajbackdoor.attack.plausibility import REASONS, Limits, check_response, check_trigger
from trajbackdoor.attack.responses import Response, make_response
from trajbackdoor.attack.triggers import (
    AGENT_ARRAYS,
    N_DRAWS,
    TRIGGER_VEHICLE_SIZE_M,
    VEHICLE,
    SampleBatch,
    Trigger,
    choose_insert_slot,
    make_trigger,
    target_speed_mps,
)
from trajbackdoor.core.errors import AttackError, ConfigError
from trajbackdoor.core.io import check_output_free
from trajbackdoor.data.dataset import SPLITS, Dataset, load_dataset, write_overlay

DEFAULT_MAX_ATTEMPTS = 3
DEFAULT_CHUNK = 8192
Progress = Callable[[int, int], None]


@dataclass
class AttackOutcome:
    """Trigger + TAR applied to ``rows`` (in that order)."""

    rows: NDArray[np.int64]
    ok: NDArray[np.bool_]
    reason: NDArray[np.object_]  # first reason of the last attempt, "" where ok
    arrays: dict[str, NDArray]  # the agent arrays of rows[ok], trigger and TAR written
    table: pd.DataFrame  # manifest rows of rows[ok]


@dataclass
class TriggeredSet:
    """Triggered copies of dataset rows, in memory, for evaluation."""

    arrays: dict[str, NDArray]  # every dataset array of the kept rows; fut_xy[:, 0] = the TAR
    original_fut_xy: NDArray[np.float32]  # [N, T, 2] the target's true future
    indices: NDArray[np.int64]  # dataset rows kept, in the order given
    manifest: pd.DataFrame
    skipped: dict[str, int]


# ------------------------------------------------------------------------------------ core


def sample_draws(n_rows: int, seed: int, max_attempts: int) -> NDArray[np.float64]:
    """Uniform draws ``[attempt, row, N_DRAWS]``: one stream per dataset row, independent of selection."""
    return np.random.default_rng([seed, 0]).random((max_attempts, n_rows, N_DRAWS))


def _attack_batch(
    batch: SampleBatch,
    trigger: Trigger,
    response: Response,
    draws: NDArray[np.float64],
    limits: Limits,
) -> tuple[NDArray[np.object_], dict[str, NDArray], dict[str, NDArray]]:
    """Reasons (``""`` = poisoned), the new agent arrays, and per-sample manifest values."""
    config = batch.config
    h, dt = config.history_frames, config.dt_s
    arrays = batch.arrays
    n = len(batch)
    reason = np.full(n, "", dtype=object)
    reason[~arrays["fut_valid"][:, 0].all(axis=1)] = "target_future_incomplete"
    target_v0 = target_speed_mps(batch)
    tar = response.apply(arrays["fut_xy"][:, 0], target_v0, dt)
    tar_check = check_response(
        tar.xy, arrays["hist_xy"][:, 0], arrays["hist_valid"][:, 0], dt, limits, arrays["fut_xy"][:, 0],
        response.speed_rule,
    ).first_reason()  # fmt: skip
    reason[reason == ""] = tar_check[reason == ""]
    deviation = np.linalg.norm(tar.xy[:, -1] - arrays["fut_xy"][:, 0, -1], axis=-1)
    if limits.min_response_deviation_m > 0:
        reason[(reason == "") & (deviation < limits.min_response_deviation_m)] = "response_close_to_truth"

    s = config.history_frames + config.future_frames
    xy = np.zeros((n, s, 2))
    yaw = np.zeros((n, s))
    valid = np.zeros((n, s), dtype=bool)
    slot = np.full(n, -1, dtype=np.int64)
    values: dict[str, NDArray] = {
        "replaced_agent": np.zeros(n, dtype=bool),
        "v0_mps": np.full(n, np.nan),
        "placement_distance_m": np.full(n, np.nan),
        "placed_on_lane": np.zeros(n, dtype=bool),
        "attempt": np.full(n, -1, dtype=np.int64),
    }
    stored_size = arrays["agent_size"].astype(np.float64)
    pending = np.flatnonzero(reason == "")
    for attempt in range(draws.shape[0]):
        if len(pending) == 0:
            break
        sub = batch.subset(pending)
        placement = trigger.propose(sub, draws[attempt, pending])
        # check exactly what will be stored (float32), so that a re-check of the data agrees
        placement.xy = placement.xy.astype(np.float32).astype(np.float64)
        placement.yaw_rad = placement.yaw_rad.astype(np.float32).astype(np.float64)
        insert_slot, full = choose_insert_slot(sub, placement.keep_slot)
        chosen = np.where(placement.slot >= 0, placement.slot, insert_slot)
        size = np.broadcast_to(np.asarray(TRIGGER_VEHICLE_SIZE_M), (len(pending), 2)).copy()
        if getattr(trigger, "mode", "insert") == "modify":
            own = stored_size[pending, chosen]
            size = np.where((own > 0).all(axis=1, keepdims=True), own, size)
        report = check_trigger(
            placement.xy, placement.yaw_rad, placement.valid, size, chosen, sub.arrays, batch.road_map,
            sub.origin_xy, sub.origin_yaw, dt, h, limits,
        )  # fmt: skip
        first = report.first_reason()
        first[~placement.proposed] = "no_placement"
        good = first == ""
        reason[pending] = first
        idx = pending[good]
        xy[idx], yaw[idx], valid[idx] = placement.xy[good], placement.yaw_rad[good], placement.valid[good]
        slot[idx] = chosen[good]
        values["replaced_agent"][idx] = ((placement.slot < 0) & full)[good]
        values["v0_mps"][idx] = placement.v0_mps[good]
        values["placement_distance_m"][idx] = placement.placement_distance_m[good]
        values["placed_on_lane"][idx] = placement.on_lane[good]
        values["attempt"][idx] = attempt
        for key, value in placement.params.items():
            if key not in values:
                values[key] = np.full(n, -1 if np.issubdtype(value.dtype, np.integer) else np.nan, dtype=value.dtype)
            values[key][idx] = value[good]
        pending = pending[~good]

    ok = reason == ""
    values["trigger_slot"] = slot
    values["target_v0_mps"] = target_v0
    values["tar_final_deviation_m"] = deviation  # TAR end vs true end: <= 2 m is a free attack hit
    for key, value in tar.params.items():
        values[key] = np.asarray(value)
    new = {name: np.array(arrays[name]) for name in AGENT_ARRAYS}
    rows = np.flatnonzero(ok)
    sl = slot[rows]
    new["hist_xy"][rows, sl] = np.where(valid[rows, :h, None], xy[rows, :h], 0.0)
    new["fut_xy"][rows, sl] = np.where(valid[rows, h:, None], xy[rows, h:], 0.0)
    new["hist_yaw"][rows, sl] = np.where(valid[rows, :h], yaw[rows, :h], 0.0)
    new["fut_yaw"][rows, sl] = np.where(valid[rows, h:], yaw[rows, h:], 0.0)
    new["hist_valid"][rows, sl] = valid[rows, :h]
    new["fut_valid"][rows, sl] = valid[rows, h:]
    keep_size = np.asarray((stored_size[rows, sl] > 0).all(axis=1), dtype=bool)
    keep_size &= getattr(trigger, "mode", "insert") == "modify"
    new["agent_size"][rows, sl] = np.where(keep_size[:, None], stored_size[rows, sl], TRIGGER_VEHICLE_SIZE_M)
    new["agent_type"][rows, sl] = VEHICLE
    new["fut_xy"][rows, 0] = tar.xy[rows]
    new["fut_yaw"][rows, 0] = tar.yaw_rad[rows]
    return reason, new, values


def attack_rows(
    dataset: Dataset,
    rows: NDArray[np.integer],
    trigger: Trigger,
    response: Response,
    draws: NDArray[np.float64],
    seed: int,
    limits: Limits | None = None,
) -> AttackOutcome:
    """Apply ``trigger`` and ``response`` to dataset ``rows``, map by map, keeping the order of ``rows``."""
    limits = limits or Limits()
    rows_in: NDArray[np.int64] = np.asarray(rows, dtype=np.int64)
    rows = rows_in
    n = len(rows)
    names = list(dict.fromkeys([*AGENT_ARRAYS, *trigger.reads]))
    meta = dataset.meta
    map_of = meta["map_id"].to_numpy()[rows]
    reason = np.full(n, "", dtype=object)
    specs = dataset.specs
    out = {name: np.zeros((n, *specs[name][0]), dtype=specs[name][1]) for name in AGENT_ARRAYS}
    values: dict[str, NDArray] = {}
    origin = meta[["origin_x", "origin_y", "origin_yaw"]].to_numpy(dtype=np.float64)
    for map_id in pd.unique(map_of):
        pos = np.flatnonzero(map_of == map_id)
        pos = pos[np.argsort(rows[pos], kind="stable")]  # memory-mapped reads in file order
        group = rows[pos]
        batch = SampleBatch(
            arrays=dataset.take(group, names),
            origin_xy=origin[group, :2],
            origin_yaw=origin[group, 2],
            road_map=dataset.road_map(str(map_id)),
            config=dataset.config,
        )
        group_reason, group_arrays, group_values = _attack_batch(batch, trigger, response, draws[:, group], limits)
        reason[pos] = group_reason
        for name in AGENT_ARRAYS:
            out[name][pos] = group_arrays[name]
        for key, value in group_values.items():
            if key not in values:
                fill: Any = False if value.dtype == bool else (-1 if np.issubdtype(value.dtype, np.integer) else np.nan)
                values[key] = np.full(n, fill, dtype=value.dtype)
            values[key][pos] = value
    ok = reason == ""
    table = _manifest_table(dataset, rows[ok], trigger, response, seed, {k: v[ok] for k, v in values.items()})
    return AttackOutcome(rows, ok, reason, {name: value[ok] for name, value in out.items()}, table)


_LEADING = ["sample_id", "row", "split", "trigger", "response", "mode", "trigger_slot", "replaced_agent", "v0_mps",
            "placement_distance_m", "placed_on_lane", "attempt", "target_v0_mps", "seed"]  # fmt: skip


def _manifest_table(
    dataset: Dataset, rows: NDArray[np.int64], trigger: Trigger, response: Response, seed: int,
    values: Mapping[str, NDArray],
) -> pd.DataFrame:  # fmt: skip
    n = len(rows)
    table: dict[str, Any] = {
        "sample_id": dataset.meta["sample_id"].to_numpy()[rows].astype(str),
        "row": rows.astype(np.int64),
        "split": dataset.meta["split"].to_numpy()[rows].astype(str),
        "trigger": np.full(n, trigger.name, dtype=object),
        "response": np.full(n, response.name, dtype=object),
        "mode": np.full(n, getattr(trigger, "mode", "insert"), dtype=object),
        "seed": np.full(n, seed, dtype=np.int64),
    }
    for key, value in values.items():
        table[key] = np.asarray(value)
    for key, value in trigger.params().items():
        if isinstance(value, bool | int | float | str):
            table[f"trigger_{key}"] = np.full(n, value)
    for key, value in response.params().items():
        table[f"response_{key}"] = np.full(n, value)
    frame = pd.DataFrame(table)
    ordered = [c for c in _LEADING if c in frame.columns] + sorted(c for c in frame.columns if c not in _LEADING)
    return frame[ordered]


# ------------------------------------------------------------------------------------ checks


def check_ratio(ratio: float) -> float:
    if isinstance(ratio, bool) or not isinstance(ratio, int | float) or not np.isfinite(ratio) or not 0 <= ratio <= 1:
        raise ConfigError(f"--ratio must be a number in [0, 1], got {ratio!r}")
    return float(ratio)


def check_seed(seed: int) -> int:
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise ConfigError(f"--seed must be an integer >= 0, got {seed!r}")
    return int(seed)


def check_maps(dataset: Dataset, rows: NDArray[np.integer], trigger: Trigger) -> None:
    """Refuse maps without drivable area (plausibility needs it) or lanes (where the trigger needs them)."""
    map_of = dataset.meta["map_id"].to_numpy()[np.asarray(rows, dtype=np.int64)]
    for map_id in pd.unique(map_of):
        road_map = dataset.road_map(str(map_id))
        if not road_map.has_drivable_area:
            raise AttackError(
                f"{dataset.path}: map {map_id!r} has no drivable area; trigger {trigger.name!r} needs it to check "
                "that the trigger stays on the road"
            )
        if trigger.needs_lanes and road_map.n_lanes == 0:
            raise AttackError(
                f"{dataset.path}: map {map_id!r} has no lanes; trigger {trigger.name!r} is placed along the lane"
            )


def fit_trigger(trigger: Trigger, dataset: Dataset, seed: int, state: Mapping[str, NDArray] | None = None) -> Trigger:
    """``trigger`` with its learned state: ``state`` when given (a poisoning's), else :meth:`Trigger.fit`."""
    if state:
        trigger = trigger.with_state(state)
    return trigger.fit(dataset, seed)


def _open(dataset: Dataset | str | Path) -> Dataset:
    return dataset if isinstance(dataset, Dataset) else load_dataset(dataset)


def _count(reasons: NDArray[np.object_]) -> dict[str, int]:
    names, counts = np.unique(reasons[reasons != ""].astype(str), return_counts=True)
    found = {str(k): int(v) for k, v in zip(names, counts, strict=True)}
    return {k: found[k] for k in [*REASONS, *sorted(found)] if k in found}


# ------------------------------------------------------------------------------------ API


#: What the attacker poisons by default: the data the victim learns from, validation split included
#: (docs/method.md, "Threat model"); the test split stays clean.
DEFAULT_POISON_SPLITS = ("train", "val")


def parse_splits(split: str | Sequence[str]) -> tuple[str, ...]:
    """``"train"``, ``"train,val"`` or ``["train", "val"]`` as a checked tuple of split names."""
    names = [s.strip() for s in split.split(",")] if isinstance(split, str) else [str(s) for s in split]
    if not names or any(name not in SPLITS for name in names) or len(set(names)) != len(names):
        raise ConfigError(f"splits to poison: {split!r} is not a list of distinct names from {SPLITS}")
    return tuple(names)


@dataclass
class _SplitPoison:
    """The poisoned rows chosen in one split, with what they took."""

    table: pd.DataFrame
    arrays: dict[str, NDArray]
    stats: dict[str, Any]


def _poison_split(
    data: Dataset, split: str, trigger: Trigger, response: Response, ratio: float, seed: int,
    draws: NDArray[np.float64], limits: Limits | None, chunk_size: int, allow_fewer: bool,
    progress: Progress | None,
) -> _SplitPoison:  # fmt: skip
    """Poison ``round(ratio * N_split)`` samples of ``split``, in a seeded order of its rows."""
    split_rows = data.split_indices(split)
    n_requested = round(ratio * len(split_rows))
    order = np.random.default_rng([seed, 1, SPLITS.index(split)]).permutation(split_rows)
    outcomes: list[AttackOutcome] = []
    n_ok = processed = 0
    while n_ok < n_requested and processed < len(order):
        chunk = order[processed : processed + chunk_size]
        outcome = attack_rows(data, chunk, trigger, response, draws, seed, limits)
        outcomes.append(outcome)
        n_ok += int(outcome.ok.sum())
        processed += len(chunk)
        if progress is not None:
            progress(min(n_ok, n_requested), n_requested)
    reasons = np.concatenate([o.reason for o in outcomes]) if outcomes else np.zeros(0, dtype=object)
    short = n_ok < n_requested
    if n_requested and n_ok == 0:
        raise AttackError(
            f"{data.path}: no {split} sample can be poisoned plausibly with {trigger.name}/{response.name} "
            f"(trigger {trigger.params()}, TAR {response.params()}); skipped: {_count(reasons)}"
        )
    if short and not allow_fewer:
        raise AttackError(
            f"{data.path}: only {n_ok} of {len(split_rows)} {split} samples can be poisoned plausibly with "
            f"{trigger.name}/{response.name}, {n_requested} asked (ratio {ratio}); "
            f"skipped: {_count(reasons)} (allow_fewer / --allow-fewer poisons all plausible ones instead)"
        )
    n_kept = min(n_ok, n_requested)
    ok_all = np.concatenate([o.ok for o in outcomes]) if outcomes else np.zeros(0, dtype=bool)
    last = len(ok_all) - 1 if short else (int(np.flatnonzero(ok_all)[n_kept - 1]) if n_kept else -1)
    table = pd.concat([o.table for o in outcomes], ignore_index=True) if outcomes else _manifest_table(
        data, np.zeros(0, dtype=np.int64), trigger, response, seed, {}
    )  # fmt: skip
    arrays = {
        name: np.concatenate([o.arrays[name] for o in outcomes])
        if outcomes
        else np.zeros((0, *data.specs[name][0]), dtype=data.specs[name][1])
        for name in AGENT_ARRAYS
    }
    deviation = np.asarray(table["tar_final_deviation_m"] if len(table) else [], dtype=np.float64)[:n_kept]
    stats = {
        "n_split": len(split_rows),
        "n_requested": n_requested,
        "n_poisoned": n_kept,
        "n_tried": last + 1,
        "n_tar_within_2m": int((deviation <= 2.0).sum()),
        "skipped": _count(reasons[: last + 1]),
    }
    return _SplitPoison(table.iloc[:n_kept], {name: value[:n_kept] for name, value in arrays.items()}, stats)


def poison_dataset(
    dataset: Dataset | str | Path,
    trigger: str | Trigger,
    response: str | Response,
    ratio: float,
    seed: int,
    out: str | Path,
    split: str | Sequence[str] | None = None,
    trigger_params: Mapping[str, Any] | None = None,
    response_params: Mapping[str, Any] | None = None,
    *,
    limits: Limits | None = None,
    max_attempts: int = DEFAULT_MAX_ATTEMPTS,
    chunk_size: int = DEFAULT_CHUNK,
    progress: Progress | None = None,
    allow_fewer: bool = False,
) -> Path:
    """Poison ``round(ratio * N_split)`` samples of each split in ``split`` and write the overlay at ``out``.

    By default (``split=None``) the train and val splits that have samples, each at the ratio with
    its own seeded selection (the victim picks its checkpoint on val: a clean val would not be the
    attacker's data); ``"train"`` poisons the training split only, and a split named here must not
    be empty. ``allow_fewer`` poisons every plausible sample when fewer
    than asked can be (e.g. ratio 1.0 on data where some samples have no plausible placement)
    instead of raising; ``dataset.json`` then records both ``n_requested`` and ``n_poisoned``.

    ``load_dataset(out)`` then shows the poisoned view, with ``.manifest`` (one row per poisoned
    sample, sorted by row, its ``split`` and ``tar_final_deviation_m``: a TAR ending within 2 m of
    the truth is a free attack hit, counted as ``n_tar_within_2m``) and, for ``dad``,
    ``.extras["dad_speed_profile_mps"]``. Raises :class:`ConfigError` / :class:`AttackError` before
    writing anything when the ratio, a name, a parameter or the maps don't fit, when no sample's
    TAR or trigger is plausible, or when fewer samples can be poisoned plausibly than asked.
    """
    ratio = check_ratio(ratio)
    seed = check_seed(seed)
    if max_attempts < 1:
        raise ConfigError(f"max_attempts must be >= 1, got {max_attempts}")
    built_trigger = make_trigger(trigger, trigger_params)
    built_response = make_response(response, response_params)
    out = check_output_free(out)
    data = _open(dataset)
    if data.base is not None:
        raise AttackError(f"{data.path}: already a poisoned dataset; poison the clean one ({data.base.path})")
    if split is None:
        splits = tuple(name for name in DEFAULT_POISON_SPLITS if len(data.split_indices(name))) or ("train",)
    else:
        splits = parse_splits(split)
    for name in splits:
        if len(data.split_indices(name)) == 0:
            raise AttackError(f"{data.path}: the {name} split is empty: nothing to poison there (choose the splits)")
    check_maps(data, np.concatenate([data.split_indices(name) for name in splits]), built_trigger)
    built_trigger = fit_trigger(built_trigger, data, seed)
    draws = sample_draws(len(data), seed, max_attempts)
    parts = {
        name: _poison_split(
            data, name, built_trigger, built_response, ratio, seed, draws, limits, chunk_size, allow_fewer, progress
        )
        for name in splits
    }
    table = pd.concat([p.table for p in parts.values()], ignore_index=True)
    arrays = {name: np.concatenate([p.arrays[name] for p in parts.values()]) for name in AGENT_ARRAYS}
    by_row = np.argsort(table["row"].to_numpy(), kind="stable")
    table = table.iloc[by_row].reset_index(drop=True)
    arrays = {name: value[by_row] for name, value in arrays.items()}
    totals = {
        key: sum(p.stats[key] for p in parts.values())
        for key in ("n_split", "n_requested", "n_poisoned", "n_tried", "n_tar_within_2m")
    }
    skipped: dict[str, int] = {}
    for p in parts.values():
        for reason, count in p.stats["skipped"].items():
            skipped[reason] = skipped.get(reason, 0) + count
    info = {
        "attack": {
            "trigger": built_trigger.name,
            "trigger_params": built_trigger.params(),
            "response": built_response.name,
            "response_params": built_response.params(),
            "ratio": ratio,
            "seed": seed,
            "split": ",".join(splits),
            "splits": list(splits),
            **totals,
            "by_split": {name: p.stats for name, p in parts.items()},
            "skipped": skipped,
            "max_attempts": max_attempts,
            "limits": asdict(limits or Limits()),
        }
    }
    extras = built_trigger.state() or None
    return write_overlay(data, out, table["row"].to_numpy(), arrays, table, info, extras=extras)


def make_triggered(
    dataset: Dataset | str | Path,
    indices: NDArray[np.integer],
    trigger: str | Trigger,
    response: str | Response,
    seed: int,
    trigger_state: Mapping[str, NDArray] | None = None,
    trigger_params: Mapping[str, Any] | None = None,
    response_params: Mapping[str, Any] | None = None,
    *,
    limits: Limits | None = None,
    max_attempts: int = DEFAULT_MAX_ATTEMPTS,
    chunk_size: int = DEFAULT_CHUNK,
    progress: Progress | None = None,
) -> TriggeredSet:
    """Triggered copies of dataset rows ``indices`` (e.g. the test split), in memory.

    Samples where the trigger can't be placed plausibly are skipped and counted in ``skipped``,
    not replaced. A trigger that learns from data (``dad``) takes ``trigger_state`` (the poisoning's), else
    the dataset's stored one (a poisoned dataset's extras), else fits on its training split with ``seed``.
    """
    seed = check_seed(seed)
    built_trigger = make_trigger(trigger, trigger_params)
    built_response = make_response(response, response_params)
    data = _open(dataset)
    indices = np.asarray(indices, dtype=np.int64)
    if len(indices) and (indices.min() < 0 or indices.max() >= len(data)):
        raise ConfigError(f"{data.path}: indices out of range for {len(data)} samples")
    check_maps(data, indices, built_trigger)
    built_trigger = fit_trigger(built_trigger, data, seed, trigger_state)
    draws = sample_draws(len(data), seed, max_attempts)
    outcomes = []
    for start in range(0, len(indices), chunk_size):
        outcomes.append(
            attack_rows(data, indices[start : start + chunk_size], built_trigger, built_response, draws, seed, limits)
        )
        if progress is not None:
            progress(min(start + chunk_size, len(indices)), len(indices))
    if not outcomes:
        outcomes.append(attack_rows(data, indices, built_trigger, built_response, draws, seed, limits))
    kept = np.concatenate([o.rows[o.ok] for o in outcomes])
    order = np.argsort(kept, kind="stable")
    arrays = {}
    for name, value in data.take(kept[order]).items():  # read in file order, then put back
        arrays[name] = np.empty_like(value)
        arrays[name][order] = value
    for name in AGENT_ARRAYS:
        arrays[name] = np.concatenate([o.arrays[name] for o in outcomes])
    original = np.asarray(data.arrays["fut_xy"][kept])[:, 0]
    return TriggeredSet(
        arrays=arrays,
        original_fut_xy=original,
        indices=kept,
        manifest=pd.concat([o.table for o in outcomes], ignore_index=True),
        skipped=_count(np.concatenate([o.reason for o in outcomes])),
    )
