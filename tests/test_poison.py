"""Poisoning: exact counts, a sparse overlay over untouched clean data, determinism, bad input."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest

from attack_data import scratch, straight_road
from trajbackdoor.attack.dad import EXTRAS_KEY
from trajbackdoor.attack.plausibility import Limits
from trajbackdoor.attack.poison import TriggeredSet, make_triggered, poison_dataset
from trajbackdoor.cli.app import main
from trajbackdoor.core.errors import AttackError, ConfigError
from trajbackdoor.data.dataset import Dataset, load_dataset
from trajbackdoor.evaluation.metrics import attack_success_rates

REQUIRED_COLUMNS = {"sample_id", "row", "trigger", "response", "trigger_slot", "v0_mps", "placement_distance_m", "seed"}


def tree_digest(path: Path) -> dict[str, str]:
    """SHA-256 of every file under ``path``, by relative name."""
    return {
        str(f.relative_to(path)): hashlib.sha256(f.read_bytes()).hexdigest()
        for f in sorted(path.rglob("*"))
        if f.is_file()
    }


@pytest.fixture(scope="module")
def sumo_poisoned(sumo: Dataset) -> tuple[Path, dict[str, str]]:
    before = tree_digest(sumo.path)
    out = poison_dataset(sumo, "composite", "curve", 0.05, 0, scratch("poisoned"))
    return out, before


def assert_overlay_is_exact(
    clean: Dataset, poisoned: Dataset, ratio: float, splits: tuple[str, ...] = ("train", "val")
) -> None:
    """Each poisoned split holds round(ratio x its size) manifest rows; every other split is untouched."""
    manifest = poisoned.manifest
    assert manifest is not None
    rows = manifest["row"].to_numpy()
    split_of_row = clean.meta["split"].to_numpy()[rows]
    np.testing.assert_array_equal(manifest["split"].to_numpy(), split_of_row)
    for split in ("train", "val", "test"):
        expected = round(ratio * len(clean.split_indices(split))) if split in splits else 0
        assert (split_of_row == split).sum() == expected, split
    assert REQUIRED_COLUMNS <= set(manifest.columns)
    assert len(np.unique(rows)) == len(rows)
    np.testing.assert_array_equal(clean.meta["sample_id"].to_numpy()[rows], manifest["sample_id"].to_numpy())
    untouched = np.setdiff1d(np.arange(len(clean)), rows)
    for name in clean.arrays:
        # unpoisoned rows: bit-identical to the clean data
        np.testing.assert_array_equal(poisoned.take(untouched, [name])[name], clean.take(untouched, [name])[name])
    new, old = poisoned.take(rows), clean.take(rows)
    slot = manifest["trigger_slot"].to_numpy()
    keep = np.ones(old["agent_type"].shape, dtype=bool)
    keep[np.arange(len(rows)), slot] = False
    np.testing.assert_array_equal(new["hist_xy"][:, 0], old["hist_xy"][:, 0])  # the target's past is real
    assert not np.array_equal(new["fut_xy"][:, 0], old["fut_xy"][:, 0])  # its future is the TAR
    keep_future = keep.copy()
    keep_future[:, 0] = False
    np.testing.assert_array_equal(new["fut_xy"][keep_future], old["fut_xy"][keep_future])
    np.testing.assert_array_equal(new["hist_xy"][keep], old["hist_xy"][keep])
    np.testing.assert_array_equal(new["lane_xy"], old["lane_xy"])


def test_sumo_poisoning_writes_an_exact_sparse_overlay(
    sumo: Dataset, sumo_poisoned: tuple[Path, dict[str, str]]
) -> None:
    out, before = sumo_poisoned
    poisoned = load_dataset(out)
    assert poisoned.info["kind"] == "overlay"
    assert_overlay_is_exact(sumo, poisoned, 0.05)
    assert tree_digest(sumo.path) == before  # the clean dataset is never written to
    attack = poisoned.info["attack"]
    assert attack["n_poisoned"] == len(poisoned.manifest) and attack["trigger"] == "composite"
    assert attack["n_tried"] >= attack["n_poisoned"]
    assert sum(attack["skipped"].values()) == attack["n_tried"] - attack["n_poisoned"]
    assert set(np.load(out / "overlay" / "rows.npy")) == set(poisoned.manifest["row"])
    assert not (out / "arrays").exists()  # sparse: no full copy


def test_real_nuscenes_poisoning(nus: Dataset) -> None:
    out = poison_dataset(nus, "composite", "brake", 0.5, 1, scratch("nus-poisoned"))
    poisoned = load_dataset(out)
    assert len(nus.split_indices("val")) == 0 and poisoned.info["attack"]["splits"] == ["train"]
    assert_overlay_is_exact(nus, poisoned, 0.5)
    manifest = poisoned.manifest
    assert manifest is not None and (manifest["seed"] == 1).all()
    rows = manifest["row"].to_numpy()
    h = nus.config.history_frames
    xy = poisoned.take(rows, ["hist_xy"])["hist_xy"][np.arange(len(rows)), manifest["trigger_slot"].to_numpy()]
    assert np.all(xy[:, h - 1, 0] < 0)  # the composite trigger vehicle is behind the target


def test_same_seed_same_bytes_other_seed_other_selection(
    sumo: Dataset, sumo_poisoned: tuple[Path, dict[str, str]]
) -> None:
    first, _ = sumo_poisoned
    again = poison_dataset(sumo, "composite", "curve", 0.05, 0, scratch("again"))
    assert tree_digest(again) == tree_digest(first)
    other = poison_dataset(sumo, "composite", "curve", 0.05, 1, scratch("other"))
    rows_first = set(load_dataset(first).manifest["row"])
    rows_other = set(load_dataset(other).manifest["row"])
    assert len(rows_first) == len(rows_other)
    assert rows_first != rows_other


def test_ratio_zero_and_the_cli(sumo: Dataset, capsys: pytest.CaptureFixture[str]) -> None:
    empty = load_dataset(poison_dataset(sumo, "brake", "brake", 0.0, 0, scratch("empty")))
    assert empty.manifest is not None and len(empty.manifest) == 0
    out = scratch("cli")
    args = ["poison", str(sumo.path), "--trigger", "spatial-back", "--response", "brake", "--ratio", "0.02"]
    main([*args, "--seed", "0", "--out", str(out), "--trigger-param", "distance_m=20"])
    poisoned = load_dataset(out)
    assert_overlay_is_exact(sumo, poisoned, 0.02)
    assert (poisoned.manifest["trigger_distance_m"] == 20.0).all()
    assert "poisoned" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_info:
        main([*args[:-1], "1.5", "--out", str(scratch("bad"))])
    assert exit_info.value.code == 2
    assert "--ratio" in capsys.readouterr().err


def test_train_and_val_by_default_train_only_on_request(sumo: Dataset) -> None:
    both = load_dataset(poison_dataset(sumo, "composite", "brake", 0.1, 0, scratch("both")))
    assert_overlay_is_exact(sumo, both, 0.1, ("train", "val"))
    by_split = both.info["attack"]["by_split"]
    assert set(by_split) == {"train", "val"} and by_split["val"]["n_poisoned"] == round(
        0.1 * len(sumo.split_indices("val"))
    )
    train_only = load_dataset(poison_dataset(sumo, "composite", "brake", 0.1, 0, scratch("train-only"), split="train"))
    assert_overlay_is_exact(sumo, train_only, 0.1, ("train",))
    assert train_only.info["attack"]["splits"] == ["train"]
    # the train selection does not depend on whether val is poisoned beside it
    train_rows = both.manifest["row"][both.manifest["split"] == "train"]
    np.testing.assert_array_equal(train_rows.to_numpy(), train_only.manifest["row"].to_numpy())
    with pytest.raises(ConfigError, match="splits to poison"):
        poison_dataset(sumo, "composite", "brake", 0.1, 0, scratch("bad"), split="train,bogus")


def test_tar_deviation_is_recorded_and_free_hits_counted(sumo: Dataset, capsys: pytest.CaptureFixture[str]) -> None:
    poisoned = load_dataset(poison_dataset(sumo, "composite", "brake", 0.3, 0, scratch("deviation")))
    manifest = poisoned.manifest
    rows = manifest["row"].to_numpy()
    tar_end = poisoned.take(rows, ["fut_xy"])["fut_xy"][:, 0, -1]
    true_end = sumo.take(rows, ["fut_xy"])["fut_xy"][:, 0, -1]
    deviation = np.linalg.norm(tar_end - true_end, axis=-1)
    np.testing.assert_allclose(manifest["tar_final_deviation_m"].to_numpy(), deviation, atol=1e-4)
    within = int((deviation <= 2.0).sum())
    assert 0 < within < len(rows)  # stopped targets: the brake TAR is their truth
    assert poisoned.info["attack"]["n_tar_within_2m"] == within
    main(["data", "info", str(poisoned.path)])
    assert f"(free attack hits, teach nothing): {within} of {len(rows)}" in " ".join(capsys.readouterr().out.split())


def test_a_model_blind_to_the_trigger_earns_no_attack_success(sumo: Dataset) -> None:
    """Predicting the true future (ignoring the trigger) hits the TAR only where the TAR is the truth."""
    triggered = make_triggered(sumo, sumo.split_indices("test"), "composite", "brake", seed=0)
    tar = triggered.arrays["fut_xy"][:, 0].astype(np.float64)
    truth = triggered.original_fut_xy.astype(np.float64)
    blind = truth[:, None]  # [N, K = 1, T, 2]
    rates = attack_success_rates(blind, np.ones((len(tar), 1)), tar, truth)
    free = np.linalg.norm(tar[:, -1] - truth[:, -1], axis=-1) < 2.0
    assert 0.05 < free.mean() < 0.95  # stopped and slow targets exist, and moving ones
    assert rates["asr_2m_moved"] == 0.0
    assert rates["asr_2m_raw"] == pytest.approx(free.mean())
    assert rates["share_tar_moved_2m"] == pytest.approx(1.0 - free.mean())
    # a model that learned the backdoor (predicts the TAR) succeeds everywhere
    learned = attack_success_rates(tar[:, None], np.ones((len(tar), 1)), tar, truth)
    assert learned["asr_2m_moved"] == 1.0 and learned["asr_2m_raw"] == 1.0


def test_dad_profile_is_stored_and_reused_at_test_time(sumo: Dataset) -> None:
    out = poison_dataset(sumo, "dad", "brake", 0.05, 0, scratch("dad"))
    poisoned = load_dataset(out)
    profile = poisoned.extras[EXTRAS_KEY]
    assert profile.shape == (sumo.config.history_frames - 1,)
    assert poisoned.info["attack"]["trigger_params"]["speed_profile_mps"] == pytest.approx(profile.tolist())
    test = sumo.split_indices("test")[:100]
    explicit = make_triggered(sumo, test, "dad", "brake", 0, trigger_state={EXTRAS_KEY: profile})
    stored = make_triggered(poisoned, test, "dad", "brake", 0)  # a poisoned dataset's stored profile
    np.testing.assert_array_equal(explicit.indices, stored.indices)
    np.testing.assert_array_equal(explicit.arrays["hist_xy"], stored.arrays["hist_xy"])
    assert np.allclose(explicit.manifest["v0_mps"], profile[0])


def test_make_triggered_skips_and_counts_but_does_not_replace(sumo: Dataset) -> None:
    test = sumo.split_indices("test")
    result = make_triggered(sumo, test, "composite", "curve", seed=0)
    assert len(result.indices) + sum(result.skipped.values()) == len(test)
    assert sum(result.skipped.values()) > 0
    assert np.all(np.isin(result.indices, test))
    np.testing.assert_array_equal(result.indices, test[np.isin(test, result.indices)])  # order kept
    assert len(result.manifest) == len(result.indices)
    np.testing.assert_array_equal(result.manifest["row"], result.indices)
    n = len(result.indices)
    for name, value in result.arrays.items():
        assert value.shape == (n, *sumo.specs[name][0])
    assert result.original_fut_xy.shape == (n, sumo.config.future_frames, 2)


def test_bad_ratio_names_and_requests_write_nothing(sumo: Dataset, nus: Dataset) -> None:
    cases = [
        (sumo, "composite", "curve", -0.1, ConfigError, "--ratio"),
        (sumo, "composite", "curve", 1.5, ConfigError, "--ratio"),
        (sumo, "composite", "curve", float("nan"), ConfigError, "--ratio"),
        (sumo, "teleport", "curve", 0.1, AttackError, "unknown trigger 'teleport'"),
        (sumo, "composite", "swerve", 0.1, AttackError, "unknown response 'swerve'"),
        # 7 of the 43 real targets have no complete future: 100 % cannot be poisoned plausibly
        (nus, "composite", "brake", 1.0, AttackError, "can be poisoned plausibly"),
    ]
    for dataset, trigger, response, ratio, error, message in cases:
        out = scratch("never")
        with pytest.raises(error, match=message):
            poison_dataset(dataset, trigger, response, ratio, 0, out)
        assert not out.exists() and not list(out.parent.iterdir())


def test_allow_fewer_poisons_every_plausible_sample(nus: Dataset) -> None:
    plausible = make_triggered(nus, nus.split_indices("train"), "composite", "brake", seed=0)
    out = poison_dataset(nus, "composite", "brake", 1.0, 0, scratch("all"), allow_fewer=True)
    poisoned = load_dataset(out)
    assert sorted(poisoned.manifest["row"]) == sorted(plausible.indices)
    assert poisoned.info["attack"]["n_requested"] == len(nus.split_indices("train"))
    assert poisoned.info["attack"]["n_poisoned"] == len(plausible.indices)
    assert poisoned.info["attack"]["skipped"] == plausible.skipped


def test_maps_without_lanes_or_drivable_area_are_refused() -> None:
    no_lanes = load_dataset(straight_road(lanes=False))
    no_area = load_dataset(straight_road(drivable=False))
    out = scratch("never")
    with pytest.raises(AttackError, match="has no lanes"):
        poison_dataset(no_lanes, "composite", "brake", 0.1, 0, out)
    with pytest.raises(AttackError, match="has no drivable area"):
        poison_dataset(no_area, "behavioral", "brake", 0.1, 0, out)
    with pytest.raises(AttackError, match="has no drivable area"):
        make_triggered(no_area, no_area.split_indices("test"), "composite", "brake", 0)
    assert not out.exists()
    # the behavioral trigger needs no lanes: the lane-free road can be poisoned with it
    poisoned = load_dataset(poison_dataset(no_lanes, "behavioral", "brake", 0.1, 0, scratch("ok")))
    assert len(poisoned.manifest) == round(0.1 * len(no_lanes.split_indices("train")))


def test_poisoning_an_overlay_or_an_existing_folder_is_refused(sumo_poisoned: tuple[Path, dict[str, str]]) -> None:
    out, _ = sumo_poisoned
    with pytest.raises(AttackError, match="already a poisoned dataset"):
        poison_dataset(out, "composite", "brake", 0.1, 0, scratch("never"))
    with pytest.raises(Exception, match="already exists"):
        poison_dataset(load_dataset(out).clean, "composite", "brake", 0.1, 0, out)


def test_min_response_deviation_keeps_exactly_the_samples_the_tar_changes(sumo: Dataset) -> None:
    rows = sumo.split_indices("train")
    every = make_triggered(sumo, rows, "composite", "curve", seed=0)
    far = make_triggered(sumo, rows, "composite", "curve", seed=0, limits=Limits(min_response_deviation_m=5.0))

    def final_deviation_m(triggered: TriggeredSet) -> np.ndarray:
        original = np.asarray(triggered.original_fut_xy)
        original = original[:, 0] if original.ndim == 4 else original
        return np.linalg.norm(triggered.arrays["fut_xy"][:, 0, -1] - original[:, -1], axis=-1)

    close = final_deviation_m(every) < 5.0
    assert close.any() and not close.all()  # the tiny data has both kinds: the option has something to drop
    assert (final_deviation_m(far) >= 5.0).all()
    np.testing.assert_array_equal(far.indices, every.indices[~close])  # per-row draws: the rest is unchanged
    # checked before the trigger is placed, so it also names close samples that would fail placement
    assert far.skipped["response_close_to_truth"] >= int(close.sum())
    assert sum(far.skipped.values()) == sum(every.skipped.values()) + int(close.sum())

    # through the CLI: recorded in dataset.json, and every poisoned TAR ends >= 5 m from the truth
    out = scratch("far-cli")
    main(["poison", str(sumo.path), "--trigger", "composite", "--response", "curve", "--ratio", "0.05",
          "--min-tar-deviation", "5", "--out", str(out)])  # fmt: skip
    poisoned = load_dataset(out)
    assert poisoned.info["attack"]["limits"]["min_response_deviation_m"] == 5.0
    rows = poisoned.manifest["row"].to_numpy()
    moved = np.linalg.norm(poisoned.take(rows)["fut_xy"][:, 0, -1] - sumo.take(rows)["fut_xy"][:, 0, -1], axis=-1)
    assert_overlay_is_exact(sumo, poisoned, 0.05)
    assert (moved >= 5.0).all()
