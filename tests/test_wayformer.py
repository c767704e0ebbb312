"""Wayformer behind the uniform interface: shapes, registry, padding invariance, both losses, bad input,
and training through :func:`trajbackdoor.training.trainer.train` (falling loss, exact reload, resume)."""

from __future__ import annotations

import csv
import dataclasses
import itertools
import json
from pathlib import Path

import lightning.pytorch as L
import numpy as np
import pytest
import torch

from trajbackdoor.core.errors import ConfigError, ModelError
from trajbackdoor.data.dataset import Dataset
from trajbackdoor.evaluation import metrics
from trajbackdoor.models.base import MODELS, Batch
from trajbackdoor.models.presets import WAYFORMER_PRESETS
from trajbackdoor.models.synthetic import plausible_batch
from trajbackdoor.models.wayformer import Wayformer, build_wayformer
from trajbackdoor.training.config import TrainConfig
from trajbackdoor.training.inference import load_run, predict
from trajbackdoor.training.trainer import resume_run, train

SHAPES = {"max_lanes": 12, "lane_points": 10}
QUICK = {"batch_size": 32, "limit_train_samples": 64, "limit_val_samples": 32, "progress": False}


def tiny(modes: int = 5, **overrides: object) -> Wayformer:
    torch.manual_seed(0)
    return build_wayformer("small", modes=modes, **{**SHAPES, **overrides}).eval()  # type: ignore[arg-type]


def batch_for(size: int = 6, seed: int = 0, **shapes: int) -> Batch:
    return plausible_batch(size, seed=seed, **{**SHAPES, **shapes})


def _padded(batch: Batch) -> Batch:
    """Sample 0 with two padded neighbour slots, a padded lane and padded lane points."""
    batch.hist_valid[0, -2:] = False
    batch.agent_type[0, -2:] = -1
    batch.lane_valid[0, -2:] = False
    batch.lane_valid[0, 0, -3:] = False
    return batch


@pytest.mark.parametrize(
    ("modes", "lane_tokens", "agent_features"), [(1, "polylines", "xy"), (5, "points", "kinematics")]
)
def test_prediction_shapes_probs_scales_and_embedding(modes: int, lane_tokens: str, agent_features: str) -> None:
    model, batch = tiny(modes, lane_tokens=lane_tokens, agent_features=agent_features), batch_for()
    with torch.no_grad():
        prediction = model(batch)
        embedding = model.embed(batch)
    assert prediction.xy.shape == prediction.scale.shape == (6, modes, 12, 2)
    assert prediction.probs.shape == (6, modes)
    assert torch.allclose(prediction.probs.sum(-1), torch.ones(6), atol=1e-6)
    assert bool((prediction.scale > 0).all())
    assert prediction.rho is not None and bool((prediction.rho.abs() < 0.9 + 1e-6).all())
    assert embedding.shape == (6, 64) and bool(torch.isfinite(embedding).all())
    assert not torch.allclose(embedding[0], embedding[1])  # samples differ


def test_registry_and_presets() -> None:
    model = MODELS["wayformer"](preset="small", modes=6)
    assert isinstance(model, Wayformer) and model.trainable and model.config.modes == 6
    paper = build_wayformer("paper", modes=6)
    c = paper.config
    assert (c.d_model, c.heads, c.latents, c.encoder_layers, c.decoder_layers, c.ff) == (256, 4, 192, 2, 8, 1024)
    assert (c.max_lanes, c.lane_points) == (100, 40)
    sizes = {name: sum(p.numel() for p in build_wayformer(name).parameters()) for name in WAYFORMER_PRESETS}
    assert sizes["small"] < 0.5e6 < 5e6 < sizes["paper"], sizes
    with pytest.raises(ConfigError, match="unknown Wayformer preset"):
        build_wayformer("huge")
    with pytest.raises(ConfigError, match="unknown Wayformer option"):
        build_wayformer("small", latent_count=3)
    for bad in (
        {"heads": 5},
        {"lane_tokens": "graph"},
        {"loss": "mse"},
        {"dropout": 1.0},
        {"latents": 0},
        {"xy_scale_m": 0.0},
    ):
        with pytest.raises(ConfigError, match="Wayformer config"):
            build_wayformer("small", **bad)  # type: ignore[arg-type]


@pytest.mark.parametrize("lane_tokens", ["polylines", "points"])
def test_padding_values_and_order_never_change_the_output(lane_tokens: str) -> None:
    model = tiny(5, lane_tokens=lane_tokens, dropout=0.0)
    batch = _padded(batch_for(6, seed=5))
    garbage = dataclasses.replace(batch, hist_xy=batch.hist_xy.clone(), lane_xy=batch.lane_xy.clone())
    garbage.hist_xy[~batch.hist_valid] = 37.0
    garbage.lane_xy[~batch.lane_valid] = -55.0
    garbage.lane_xy[0, -1] = float("nan")  # NaN in a padded slot is padding, not an error
    # swap the two padded neighbour slots and the two padded lanes of sample 0
    swapped = dataclasses.replace(
        garbage, hist_xy=garbage.hist_xy.clone(), lane_xy=garbage.lane_xy.clone(), agent_type=garbage.agent_type.clone()
    )
    swapped.hist_xy[0, -2:] = garbage.hist_xy[0, [-1, -2]]
    swapped.hist_xy[0, -1] = 3.0
    swapped.lane_xy[0, -2:] = garbage.lane_xy[0, [-1, -2]]
    swapped.agent_type[0, -2:] = 2  # a type in a padded slot is padding too
    with torch.no_grad():
        reference = model(batch)
        for other in (garbage, swapped):
            out = model(other)
            assert torch.equal(out.xy, reference.xy) and torch.equal(out.probs, reference.probs)
        assert torch.equal(model.embed(garbage), model.embed(batch))
    # ...while a valid lane point and a valid neighbour frame do matter
    for name, index in (("lane_xy", (0, 0, 0)), ("hist_xy", (0, 1, 4))):
        moved = dataclasses.replace(batch, **{name: getattr(batch, name).clone()})
        getattr(moved, name)[index] += 5.0
        with torch.no_grad():
            assert not torch.allclose(model(moved).xy, reference.xy), name


def test_more_padded_agents_and_lanes_and_neighbour_order_do_not_change_the_output() -> None:
    """Slots are a set: extra invalid agents/lanes (a model built for more, same weights) and any
    order of the neighbours give the same prediction, up to float summation order."""
    model = tiny(5, dropout=0.0)
    bigger = build_wayformer("small", modes=5, max_agents=11, max_lanes=17, lane_points=10, dropout=0.0).eval()
    bigger.load_state_dict(model.state_dict())  # no parameter depends on the slot counts
    batch = batch_for(4, seed=6)
    extra = {
        "hist_xy": torch.cat([batch.hist_xy, torch.full((4, 3, 5, 2), 9.0)], dim=1),
        "hist_valid": torch.cat([batch.hist_valid, torch.zeros(4, 3, 5, dtype=torch.bool)], dim=1),
        "fut_xy": torch.cat([batch.fut_xy, torch.zeros(4, 3, 12, 2)], dim=1),
        "fut_valid": torch.cat([batch.fut_valid, torch.zeros(4, 3, 12, dtype=torch.bool)], dim=1),
        "agent_type": torch.cat([batch.agent_type, torch.full((4, 3), -1, dtype=torch.int8)], dim=1),
        "lane_xy": torch.cat([batch.lane_xy, torch.full((4, 5, 10, 2), -4.0)], dim=1),
        "lane_valid": torch.cat([batch.lane_valid, torch.zeros(4, 5, 10, dtype=torch.bool)], dim=1),
    }
    order = torch.tensor([0, 5, 3, 7, 1, 2, 6, 4])  # the target stays in slot 0
    lane_order = torch.randperm(12, generator=torch.Generator().manual_seed(0))
    permuted = dataclasses.replace(
        batch,
        hist_xy=batch.hist_xy[:, order],
        hist_valid=batch.hist_valid[:, order],
        agent_type=batch.agent_type[:, order],
        lane_xy=batch.lane_xy[:, lane_order],
        lane_valid=batch.lane_valid[:, lane_order],
    )
    with torch.no_grad():
        reference = model(batch)
        for out in (bigger(Batch(**extra)), model(permuted)):
            assert torch.allclose(out.xy, reference.xy, atol=1e-4, rtol=1e-5)
            assert torch.allclose(out.probs, reference.probs, atol=1e-5)


@pytest.mark.parametrize(
    ("loss", "names"), [("autobot", {"nll", "entropy", "kl", "ade_fde"}), ("closest", {"nll", "classification"})]
)
@pytest.mark.slow
def test_both_losses_fall_on_a_fixed_batch(loss: str, names: set[str]) -> None:
    torch.manual_seed(1)
    model = build_wayformer("small", modes=5, **SHAPES, dropout=0.0, loss=loss).train()
    batch = batch_for(16, seed=6)
    optimiser = torch.optim.Adam(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(8):
        total, parts = model.loss(model(batch), batch)
        assert set(parts) == names and all(bool(torch.isfinite(v)) for v in parts.values())
        assert torch.allclose(sum(parts.values()), total)
        optimiser.zero_grad()
        total.backward()
        optimiser.step()
        losses.append(float(total.detach()))
    assert sum(b < a for a, b in itertools.pairwise(losses)) >= 6, losses
    assert losses[-1] < 0.97 * losses[0], losses


def test_closest_mode_loss_is_zero_nll_gradient_free_for_other_modes() -> None:
    model, batch = tiny(3, loss="closest"), batch_for(4, seed=8)
    prediction = model(batch)
    prediction.xy.retain_grad()
    total, _ = model.loss(prediction, batch)
    total.backward()
    assert prediction.xy.grad is not None
    moved_modes = (prediction.xy.grad.abs().sum((-1, -2)) > 0).sum(-1)  # [B]: modes with a position gradient
    assert bool((moved_modes == 1).all()), moved_modes  # hard assignment: only the closest mode regresses


def test_bad_input_raises_model_error() -> None:
    model = tiny(5)
    good = batch_for(3, seed=10)
    for bad, text in (
        (batch_for(3, seed=10, max_agents=6), "hist_xy"),
        (batch_for(3, seed=10, max_lanes=7), "lane_xy"),
        (batch_for(3, seed=10, history_frames=4), "history_frames"),
    ):
        with pytest.raises(ModelError, match=text):
            model(bad)
    nan = dataclasses.replace(good, lane_xy=good.lane_xy.clone())
    nan.lane_xy[1, 0, 0, 0] = float("nan")
    nan.lane_valid[1, 0, 0] = True
    with pytest.raises(ModelError, match="lane_xy: non-finite value at a valid entry of sample 1"):
        model(nan)
    no_present = dataclasses.replace(good, hist_valid=good.hist_valid.clone())
    no_present.hist_valid[2, 0, -1] = False
    with pytest.raises(ModelError, match="present frame in sample 2"):
        model.embed(no_present)
    with torch.no_grad():
        prediction = model(good)
    for loss in ("autobot", "closest"):
        with pytest.raises(ModelError, match="future"):
            tiny(5, loss=loss).loss(prediction, batch_for(3, seed=10, future_frames=10))


# ------------------------------------------------------------------------------------ training


def _log(run_dir: Path) -> list[dict[str, str]]:
    with open(run_dir / "log.csv", newline="") as f:
        return list(csv.DictReader(f))


def _config(sumo: Dataset, out: Path, epochs: int, **extra: object) -> TrainConfig:
    return TrainConfig(data=sumo.path, out=out, model="wayformer", epochs=epochs, lr=3e-3, **{**QUICK, **extra})  # type: ignore[arg-type]


@pytest.mark.slow
def test_trains_with_a_falling_loss_and_reloads_to_identical_predictions(sumo: Dataset, tmp_path: Path) -> None:
    run = train(_config(sumo, tmp_path / "wf", 3))
    rows = _log(run)
    assert [int(r["epoch"]) for r in rows] == [0, 1, 2]
    losses = [float(r["train_loss"]) for r in rows]
    assert losses[-1] < losses[0], losses
    info = json.loads((run / "model.json").read_text())
    assert info["name"] == "wayformer" and info["kwargs"]["preset"] == "small"
    model, config = load_run(run, sumo)
    assert isinstance(model, Wayformer) and not model.training
    val = np.sort(np.random.default_rng(config.seed + 1).choice(len(sumo.split_indices("val")), 32, False))
    indices = sumo.split_indices("val")[val]
    out = predict(model, sumo, indices, batch_size=8)
    truth = sumo.take(indices, ["fut_xy", "fut_valid"])
    summary = metrics.summarise(out["xy"], out["probs"], truth["fut_xy"][:, 0], truth["fut_valid"][:, 0])
    best = json.loads((run / "best.json").read_text())
    assert summary["minADE_5"] == pytest.approx(best["val"]["minADE_5"], rel=1e-4)
    again, _ = load_run(run)
    np.testing.assert_array_equal(predict(again, sumo, indices, batch_size=32)["xy"], out["xy"])
    # a checkpoint of another model is refused with a clear error
    torch.save({"agent_embed.0.weight": torch.zeros(3, 3)}, run / "best.pt")
    with pytest.raises(ModelError, match="weights do not fit model 'wayformer'"):
        load_run(run)


class _Interrupt(L.Callback):
    def on_train_batch_start(self, trainer: L.Trainer, pl_module: L.LightningModule, batch: object, idx: int) -> None:
        if trainer.current_epoch == 1 and idx == 1:
            raise RuntimeError("simulated kill")


@pytest.mark.slow
def test_resume_after_a_kill_repeats_the_uninterrupted_run(sumo: Dataset, tmp_path: Path) -> None:
    options = {"mirror": True, "lr_milestones": [1], "model_options": {"loss": "closest"}}
    straight = train(_config(sumo, tmp_path / "a", 2, **options))
    with pytest.raises(RuntimeError, match="simulated kill"):
        train(_config(sumo, tmp_path / "b", 2, **options), callbacks=[_Interrupt()])
    assert [int(r["epoch"]) for r in _log(tmp_path / "b")] == [0]
    resume_run(tmp_path / "b")
    reference = torch.load(straight / "checkpoints" / "last.ckpt", weights_only=True)["state_dict"]
    state = torch.load(tmp_path / "b" / "checkpoints" / "last.ckpt", weights_only=True)["state_dict"]
    assert reference.keys() == state.keys() and all(torch.equal(reference[k], state[k]) for k in reference)
    assert [r["val_minADE_5"] for r in _log(tmp_path / "b")] == [r["val_minADE_5"] for r in _log(straight)]


# ------------------------------------------------------------------------------------ the model axis


def test_model_axis_repeats_every_point_per_model_and_keeps_the_default_keys() -> None:
    from trajbackdoor.experiments.recipes import expand_recipe, parse_models

    default = expand_recipe("composite", "tiny")
    both = expand_recipe("composite", "tiny", models=parse_models("autobot-ego,wayformer"))
    assert len(both) == 2 * len(default)
    assert [run.key for run in expand_recipe("composite", "tiny", models=None)] == [run.key for run in default]
    assert all("model" not in run.axes for run in default)
    by_model = {m: [r for r in both if r.axes["model"] == m] for m in ("autobot-ego", "wayformer")}
    assert [r.axes["ratio"] for r in by_model["wayformer"]] == [r.axes["ratio"] for r in default]
    trained = {r.axes["model"]: r.node.deps["model"].config["model"]["model"] for r in both}
    assert trained == {"autobot-ego": "autobot-ego", "wayformer": "wayformer"}
    assert len({r.key for r in both}) == len(both)
    with pytest.raises(ConfigError, match="unknown model 'mtr'"):
        expand_recipe("composite", "tiny", models=["mtr"])
    with pytest.raises(ConfigError, match="distinct"):
        parse_models("wayformer,wayformer")


@pytest.mark.slow
def test_tiny_grid_with_the_model_axis_gives_one_row_per_model(tmp_path: Path) -> None:
    from trajbackdoor.experiments.runner import load_results_table, run_recipe

    only = {"response": "brake", "ratio": "0.3"}
    summary = run_recipe(
        "composite",
        "tiny",
        tmp_path,
        executor="inprocess",
        progress=False,
        only=only,
        models=["autobot-ego", "wayformer"],
    )
    assert summary.ok, summary.failed
    table = load_results_table(tmp_path)
    runs = table.drop_duplicates("run_key")
    assert sorted(runs["model"]) == ["autobot-ego", "wayformer"]
    assert (runs["status"] == "done").all()
    from trajbackdoor.report.builder import build_report

    text = (build_report(tmp_path, tmp_path / "report") / "report.md").read_text()
    assert "| model | experiment | paper's finding |" in text  # the claims, judged per model
    assert "this run: autobot-ego" in text and "this run: wayformer" in text  # the paper's numbers, per model
    for model in ("autobot-ego", "wayformer"):  # every figure per model, linked from its folder
        assert (tmp_path / "report" / "figures" / model / "composite.png").exists()
        assert f"](figures/{model}/composite.png)" in text
    composite = text.split("## Results per experiment")[-1].split("### composite")[-1]
    assert "| autobot-ego |" in composite and "| wayformer |" in composite  # a results row per model


def test_fine_pruning_and_embeddings_reach_the_wayformer(sumo: Dataset) -> None:
    from trajbackdoor.defenses.fine_pruning import prunable_layer, unit_activations
    from trajbackdoor.defenses.model_access import embeddings

    model = build_wayformer("small", modes=5).eval()
    arrays = sumo.take(sumo.split_indices("val")[:24])
    linear1, linear2 = prunable_layer(model)
    assert linear1 is model.encoder[-1].linear1 and linear2 is model.encoder[-1].linear2
    activations = unit_activations(model, arrays, batch_size=8)
    assert activations.shape == (linear1.out_features,) and bool((activations >= 0).all()) and activations.max() > 0
    vectors = embeddings(model, arrays, batch_size=8)
    assert vectors.shape == (24, 64) and np.isfinite(vectors).all()
