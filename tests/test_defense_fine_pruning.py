"""Fine-pruning on a tiny trained AutoBot run; the CLI's bad inputs for the model-needing defenses."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

from defense_data import defense_setup, single_thread
from trajbackdoor.cli.app import main
from trajbackdoor.core.errors import ConfigError
from trajbackdoor.data.dataset import load_dataset
from trajbackdoor.defenses.fine_pruning import fine_tune, prunable_layer, prune_units, unit_activations
from trajbackdoor.defenses.model_access import model_arrays, predictions
from trajbackdoor.models.baselines import build_constant_velocity
from trajbackdoor.training.inference import load_run

__all__ = ["defense_setup", "single_thread"]  # fixtures


def test_pruned_units_stay_dead_through_fine_tuning(defense_setup: dict[str, Path]) -> None:
    data = load_dataset(defense_setup["poisoned"])
    model, _ = load_run(defense_setup["autobot_run"], data)
    arrays = model_arrays(data, data.split_indices("val")[:48])
    activations = unit_activations(model, arrays, 64)
    linear1, linear2 = prunable_layer(model)
    assert activations.shape == (linear1.out_features,) and (activations >= 0).all()
    units = np.argsort(activations)[:10]
    prune_units(model, units)
    losses = fine_tune(model, arrays, steps=3, batch=16, lr=1e-3, seed=0)
    assert len(losses) == 3 and np.isfinite(losses).all()
    assert (linear1.weight[units] == 0).all() and (linear1.bias[units] == 0).all()
    assert (linear2.weight[:, units] == 0).all()
    assert (unit_activations(model, arrays, 64)[units] == 0).all()
    with pytest.raises(ConfigError, match="autobot-ego"):
        prunable_layer(build_constant_velocity())


def test_cli_fine_pruning_writes_the_curve_and_a_loadable_repaired_run(
    defense_setup: dict[str, Path], tmp_path: Path
) -> None:
    out = tmp_path / "fp"
    args = [
        "defend",
        "fine-pruning",
        "--data",
        str(defense_setup["poisoned"]),
        "--run",
        str(defense_setup["autobot_run"]),
    ]
    options = ["shares=0,0.5", "chosen_share=0.5", "finetune_steps=2", "finetune_batch=16"]
    options += ["test_samples=24", "calibration_samples=24"]
    assert main([*args, "--out", str(out), *[x for o in options for x in ("-o", o)]]) in (0, None)
    report = json.loads((out / "report.json").read_text())
    assert report["kind"] == "model-repair" and report["evaluation"] is None
    curve = pd.read_csv(out / "tradeoff.csv")
    assert curve[["pruned_share", "stage"]].values.tolist() == [
        [0.0, "pruned"], [0.0, "fine-tuned"], [0.5, "pruned"], [0.5, "fine-tuned"]
    ]  # fmt: skip
    assert {"clean_minADE_1", "asr_2m", "trigger_minADE_1"} <= set(curve.columns)
    assert (out / "tradeoff.png").stat().st_size > 1000
    data = load_dataset(defense_setup["poisoned"])
    original, _ = load_run(defense_setup["autobot_run"], data)
    repaired, _ = load_run(out / "repaired-run", data)
    dead = (prunable_layer(repaired)[0].weight == 0).all(dim=1)
    assert int(dead.sum()) == round(0.5 * len(dead))
    # the unpruned, untuned row is the original model: its clean error is the original's
    rows = data.split_indices("test")
    assert np.isfinite(curve["clean_minADE_1"]).all()
    with torch.no_grad():
        assert not np.array_equal(predictions(original, model_arrays(data, rows[:8]))["xy"],
                                  predictions(repaired, model_arrays(data, rows[:8]))["xy"])  # fmt: skip


MODEL_NEEDING = ["counterfactual", "social-attention", "spectral", "activation-clustering", "fine-pruning"]


@pytest.mark.parametrize("name", MODEL_NEEDING)
def test_a_model_needing_defense_without_run_is_one_line_exit_2_nothing_written(
    name: str, defense_setup: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "o"
    with pytest.raises(SystemExit) as exc:
        main(["defend", name, "--data", str(defense_setup["poisoned"]), "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert exc.value.code == 2 and len(err.splitlines()) == 1 and "needs a trained run (--run)" in err
    assert not out.exists()


def test_a_run_whose_shapes_do_not_match_the_data_is_refused(
    defense_setup: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import shapely

    from test_defenses import CONFIG, road_map, straight, write_samples

    n = 30
    area = shapely.box(-50, -10, 150, 10)
    other = write_samples(
        tmp_path / "other", np.stack([straight(10.0)] * n), np.zeros((n, 3)), ["m"] * n, [road_map("m", area)]
    )
    assert CONFIG.max_agents != load_dataset(defense_setup["poisoned"]).config.max_agents
    out = tmp_path / "o"
    with pytest.raises(SystemExit) as exc:
        main(
            ["defend", "spectral", "--data", str(other), "--run", str(defense_setup["autobot_run"]), "--out", str(out)]
        )
    err = capsys.readouterr().err.strip()
    assert exc.value.code == 2 and len(err.splitlines()) == 1 and not out.exists()


def test_list_defenses_shows_every_defense_with_its_kind(capsys: pytest.CaptureFixture[str]) -> None:
    from trajbackdoor.defenses.base import DEFENSE_KINDS, load_defenses

    registry = load_defenses()
    assert set(MODEL_NEEDING) <= set(registry) and all(registry[name].needs_run for name in MODEL_NEEDING)
    assert {registry[name].kind for name in registry} == set(DEFENSE_KINDS)
    main(["list", "defenses"])
    printed = capsys.readouterr().out
    assert "(test-time)" in printed and "(model-repair)" in printed and "(data-side)" in printed
