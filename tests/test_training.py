"""Training, resume, reload and evaluation on a tiny real SUMO dataset; bad inputs give clear errors."""

from __future__ import annotations

import csv
import json
import shutil
import subprocess
import sys
from pathlib import Path

import lightning.pytorch as L
import numpy as np
import pytest
import torch

from trajbackdoor import cli
from trajbackdoor.core.errors import DataError, ModelError
from trajbackdoor.data.dataset import Dataset, DatasetWriter, SampleConfig, load_dataset
from trajbackdoor.data.sources.sumo import simulate_dataset
from trajbackdoor.data.torch_data import BatchSampler
from trajbackdoor.evaluation import metrics
from trajbackdoor.evaluation.protocols import evaluate_run
from trajbackdoor.models.base import MODELS
from trajbackdoor.training.config import TrainConfig, import_models, read_config
from trajbackdoor.training.inference import load_run, predict
from trajbackdoor.training.trainer import resume_run, train

QUICK = {"batch_size": 32, "limit_train_samples": 96, "limit_val_samples": 64, "progress": False}


@pytest.fixture(scope="session")
def sumo_tiny(tmp_path_factory: pytest.TempPathFactory) -> Dataset:
    """A tiny real SUMO dataset (grid network, half a minute per split: a few hundred samples each)."""
    path = tmp_path_factory.mktemp("sumo-tiny") / "data"
    simulate_dataset(path, minutes={"train": 0.5, "val": 0.5, "test": 0.5}, seed=1)
    return load_dataset(path)


@pytest.fixture(scope="session")
def trained_run(sumo_tiny: Dataset, tmp_path_factory: pytest.TempPathFactory) -> Path:
    config = TrainConfig(
        data=sumo_tiny.path, out=tmp_path_factory.mktemp("runs") / "autobot", epochs=3, lr=3e-3, **QUICK
    )
    return train(config)


def _log(run_dir: Path) -> list[dict[str, str]]:
    with open(run_dir / "log.csv", newline="") as f:
        return list(csv.DictReader(f))


def test_training_lowers_the_loss_and_the_checkpoint_reloads(trained_run: Path, sumo_tiny: Dataset) -> None:
    rows = _log(trained_run)
    assert [int(r["epoch"]) for r in rows] == [0, 1, 2]
    assert float(rows[-1]["train_loss"]) < float(rows[0]["train_loss"])
    assert {"val_minADE_1", "val_minADE_5", "val_minFDE_1", "val_minFDE_5", "lr", "time_s"} <= set(rows[0])
    for name in ("config.yaml", "environment.json", "model.json", "best.pt", "checkpoints/last.ckpt", "done.json"):
        assert (trained_run / name).exists(), name
    env = json.loads((trained_run / "environment.json").read_text())
    assert env["torch"] == torch.__version__ and env["code_version"]
    # best.pt reloads (weights_only) to the model whose val metrics best.json recorded
    best = json.loads((trained_run / "best.json").read_text())
    model, config = load_run(trained_run, sumo_tiny)
    assert config.shapes is not None and config.shapes["history_frames"] == 5
    val = np.sort(np.random.default_rng(config.seed + 1).choice(len(sumo_tiny.split_indices("val")), 64, False))
    indices = sumo_tiny.split_indices("val")[val]
    out = predict(model, sumo_tiny, indices, batch_size=16)
    truth = sumo_tiny.take(indices, ["fut_xy", "fut_valid"])
    summary = metrics.summarise(out["xy"], out["probs"], truth["fut_xy"][:, 0], truth["fut_valid"][:, 0])
    assert summary["minADE_5"] == pytest.approx(best["val"]["minADE_5"], rel=1e-4)
    again, _ = load_run(trained_run)
    np.testing.assert_array_equal(predict(again, sumo_tiny, indices)["xy"], out["xy"])
    # the same samples passed as in-memory arrays give the same predictions
    arrays = sumo_tiny.take(indices)
    np.testing.assert_array_equal(predict(again, arrays, batch_size=64)["xy"], out["xy"])


def test_evaluate_writes_metrics_and_aligned_predictions(trained_run: Path, sumo_tiny: Dataset) -> None:
    out_dir = trained_run / "eval-test-lib"
    values = evaluate_run(trained_run, sumo_tiny, "test", out_dir=out_dir, save_predictions=True)
    assert {"minADE_1", "minADE_5", "minFDE_5", "miss_rate_2m_5", "offroad_rate_5"} <= set(values)
    assert values["minADE_5"] <= values["minADE_1"] + 1e-9
    assert 0.0 <= values["offroad_rate_5"] <= 1.0
    saved = json.loads((out_dir / "metrics.json").read_text())
    assert saved["metrics"]["minADE_1"] == pytest.approx(values["minADE_1"])
    with np.load(out_dir / "predictions.npz", allow_pickle=False) as npz:
        test = sumo_tiny.split_indices("test")
        np.testing.assert_array_equal(npz["index"], test)
        assert npz["sample_id"].tolist() == sumo_tiny.meta["sample_id"].to_numpy()[test].astype(str).tolist()
        assert npz["xy"].shape == (len(test), 5, 12, 2) and npz["probs"].shape == (len(test), 5)
    with pytest.raises(DataError, match="already exists"):
        evaluate_run(trained_run, sumo_tiny, "test", out_dir=out_dir)


class _Interrupt(L.Callback):
    def on_train_batch_start(self, trainer: L.Trainer, pl_module: L.LightningModule, batch: object, idx: int) -> None:
        if trainer.current_epoch == 1 and idx == 1:
            raise RuntimeError("simulated kill")


@pytest.mark.slow
def test_resume_continues_to_the_same_result(sumo_tiny: Dataset, tmp_path: Path) -> None:
    options = {
        **QUICK,
        "limit_train_samples": 64,
        "limit_val_samples": 32,
        "noise": "mask-half-past",
        "mirror": True,
        "lr_milestones": [1],
    }
    straight = train(TrainConfig(data=sumo_tiny.path, out=tmp_path / "a", epochs=2, **options))
    # one epoch, then resumed to two
    train(TrainConfig(data=sumo_tiny.path, out=tmp_path / "b", epochs=1, **options))
    resume_run(tmp_path / "b", {"epochs": 2})
    # killed in the middle of the second epoch, then resumed
    with pytest.raises(RuntimeError, match="simulated kill"):
        train(TrainConfig(data=sumo_tiny.path, out=tmp_path / "c", epochs=2, **options), callbacks=[_Interrupt()])
    assert [int(r["epoch"]) for r in _log(tmp_path / "c")] == [0]
    resume_run(tmp_path / "c")
    reference = torch.load(straight / "checkpoints" / "last.ckpt", weights_only=True)["state_dict"]
    for run in ("b", "c"):
        state = torch.load(tmp_path / run / "checkpoints" / "last.ckpt", weights_only=True)["state_dict"]
        assert all(torch.equal(reference[k], state[k]) for k in reference), run
        rows = _log(tmp_path / run)
        assert [r["val_minADE_5"] for r in rows] == [r["val_minADE_5"] for r in _log(straight)]
        assert [float(r["lr"]) for r in rows] == [7.5e-4, 3.75e-4]
    with pytest.raises(Exception, match="cannot resume with seed"):
        resume_run(tmp_path / "c", {"seed": 5})


def test_shuffling_depends_on_seed_and_epoch_only() -> None:
    sampler = BatchSampler(np.arange(100), 10, shuffle=True, seed=4)
    sampler.set_epoch(3)
    first = np.concatenate(list(sampler))
    sampler.set_epoch(0)
    sampler.set_epoch(3)
    assert np.array_equal(first, np.concatenate(list(sampler)))
    assert sorted(first.tolist()) == list(range(100))
    sampler.set_epoch(4)
    assert not np.array_equal(first, np.concatenate(list(sampler)))


@pytest.mark.parametrize("n_samples", [32, 513, 1001])
def test_evaluation_shards_score_every_sample_once_in_equal_steps(n_samples: int) -> None:
    world = 2
    samplers = [
        BatchSampler(np.arange(n_samples), 256, False, rank=r, world_size=world, every_sample=True)
        for r in range(world)
    ]
    batches = [list(sampler) for sampler in samplers]
    assert len(batches[0]) == len(batches[1]) == len(samplers[0]) >= 1  # the same number of steps per rank
    assert all(0 < len(b) <= 256 for rank in batches for b in rank)
    scored = np.concatenate([b for rank in batches for b in rank])
    assert sorted(scored.tolist()) == list(range(n_samples))  # every sample once
    # the training shards instead drop the remainder so that every step has a full batch per rank
    train = [list(BatchSampler(np.arange(n_samples), 256, False, rank=r, world_size=world)) for r in range(world)]
    assert len(train[0]) == len(train[1]) == (-(-n_samples // 256)) // world
    with pytest.raises(DataError, match="3 processes"):
        BatchSampler(np.arange(2), 256, False, rank=0, world_size=3, every_sample=True)


def test_constant_velocity_baseline_runs_through_train_and_evaluate(sumo_tiny: Dataset, tmp_path: Path) -> None:
    import_models()
    assert "constant-velocity" in MODELS  # registered by import_models(): a missing one is a failure, not a skip
    run = train(TrainConfig(data=sumo_tiny.path, out=tmp_path / "cv", model="constant-velocity", **QUICK))
    assert not (run / "checkpoints" / "last.ckpt").exists()  # nothing to fit
    values = evaluate_run(run, sumo_tiny, "test")
    assert np.isfinite(values["minADE_1"]) and values["minADE_1"] > 0.0
    assert values["minADE_5"] == pytest.approx(values["minADE_1"])  # identical modes
    # constant velocity extrapolates the present speed: on real traffic it is right to within metres
    assert values["minADE_1"] < 15.0


def test_cli_train_and_evaluate(sumo_tiny: Dataset, tmp_path: Path) -> None:
    run = tmp_path / "cli-run"
    args = ["train", "--data", str(sumo_tiny.path), "--out", str(run), "--model", "constant-velocity", "--modes", "1"]
    cli.main([*args, "--limit-val", "64", "--no-progress"])
    assert (run / "best.pt").exists() and (run / "log.csv").exists()
    with pytest.raises(SystemExit) as refused:  # an existing run directory is never overwritten
        cli.main(args)
    assert refused.value.code == 2
    cli.main(["evaluate", str(run), "--data", str(sumo_tiny.path), "--split", "val", "--save-predictions"])
    saved = json.loads((run / "eval-val" / "metrics.json").read_text())
    assert saved["split"] == "val" and saved["n_samples"] == len(sumo_tiny.split_indices("val"))
    assert {"minADE_1", "minFDE_1", "miss_rate_2m_1", "offroad_rate_1"} <= set(saved["metrics"])
    assert (run / "eval-val" / "predictions.npz").exists()


def test_bad_inputs_give_clear_errors(trained_run: Path, sumo_tiny: Dataset, tmp_path: Path) -> None:
    model, config = load_run(trained_run)
    indices = sumo_tiny.split_indices("test")[:16]
    arrays = sumo_tiny.take(indices)
    # another agent count than the checkpoint
    wider = {**arrays, "hist_xy": np.concatenate([arrays["hist_xy"], arrays["hist_xy"][:, :2]], axis=1)}
    with pytest.raises(ModelError, match="max_agents = 10"):
        predict(model, wider, config=config)
    # another history length: a real dataset written with H = 4
    short_config = SampleConfig(history_frames=4)
    short_path = tmp_path / "short"
    with DatasetWriter(short_path, short_config, {"kind": "test"}) as writer:
        for map_id in sumo_tiny.map_ids():
            writer.add_map(sumo_tiny.road_map(map_id))
        cut = {k: (v[:, :, 1:] if k.startswith("hist_") else v) for k, v in arrays.items()}
        writer.add(cut, sumo_tiny.meta.iloc[indices])
        writer.close()
    with pytest.raises(ModelError, match="history_frames = 4"):
        evaluate_run(trained_run, load_dataset(short_path), "test")
    # NaN in the inputs
    broken = {**arrays, "hist_xy": arrays["hist_xy"].copy()}
    broken["hist_xy"][3, 0, 2, 0] = np.nan
    with pytest.raises(DataError, match=r"hist_xy.*sample index 3"):
        predict(model, broken, config=config)
    # a missing and a corrupted checkpoint
    copy = tmp_path / "run"
    shutil.copytree(trained_run, copy)
    (copy / "best.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ModelError, match="corrupt"):
        load_run(copy)
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["evaluate", str(copy), "--data", str(sumo_tiny.path), "--out", str(tmp_path / "e")])
    assert exit_info.value.code == 2
    (copy / "best.pt").unlink()
    with pytest.raises(ModelError, match="missing"):
        load_run(copy)
    with pytest.raises(ModelError, match="no such run"):
        load_run(tmp_path / "nowhere")


def test_the_epoch_train_loss_is_the_sample_weighted_mean_of_the_steps(tmp_path: Path) -> None:
    from trajbackdoor.models.synthetic import plausible_batch
    from trajbackdoor.training.trainer import TrajectoryModule

    model = MODELS["autobot-ego"](preset="small", modes=1, d_model=16, heads=2, map_heads=2, ff=32)
    module = TrajectoryModule(model, TrainConfig(data=tmp_path, out=tmp_path / "run"))
    batches = [plausible_batch(size, max_agents=8, max_lanes=64, lane_points=20, seed=size) for size in (3, 1)]
    totals = [float(module.training_step(batch, index).detach()) for index, batch in enumerate(batches)]
    means = module.train_epoch_means()
    assert set(means) >= {"train/loss", "train/nll"}
    assert means["train/loss"] == pytest.approx((3 * totals[0] + totals[1]) / 4, rel=1e-5)
    assert means["train/loss"] != pytest.approx(sum(totals) / 2, rel=1e-3)  # not the plain mean of the steps


@pytest.mark.slow
def test_two_cpu_processes_train_one_run(sumo_tiny: Dataset, tmp_path: Path) -> None:
    # Lightning runs the command line again for the second device: that process must join the run
    # the first one started (it used to refuse the existing run directory, exit 2)
    run = tmp_path / "two-devices"
    exe = Path(sys.executable).with_name("trajbackdoor")
    args = ["train", "--data", str(sumo_tiny.path), "--out", str(run), "--modes", "1", "--epochs", "2"]
    options = ["--batch-size", "16", "--limit-train", "64", "--limit-val", "32", "--devices", "2", "--no-progress"]
    result = subprocess.run([str(exe), *args, *options], capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    assert result.stdout.count("wrote") == 1  # printed by the first process only
    rows = _log(run)
    assert [int(r["epoch"]) for r in rows] == [0, 1]
    assert all(np.isfinite(float(r["train_loss"])) and np.isfinite(float(r["val_minADE_1"])) for r in rows)
    assert json.loads((run / "done.json").read_text())["epochs"] == 2
    assert read_config(run).devices == 2
