"""What a new user meets first: a light start, quiet training, short tables, help that points somewhere.

The commands run as real subprocesses on the tiny SUMO data (``attack_data.tiny_sumo``).
"""

from __future__ import annotations

import io
import json
import os
import shlex
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import typer
from rich.console import Console

from attack_data import scratch, tiny_sumo
from trajbackdoor.cli.app import build_app
from trajbackdoor.data.dataset import Dataset, load_dataset
from trajbackdoor.report.summary import summarize_dataset
from trajbackdoor.report.terminal import print_dataset_summary as render

EXE = Path(sys.executable).with_name("trajbackdoor")
REPO = Path(__file__).resolve().parents[1]
HEAVY_MODULES = ("torch", "lightning", "pandas", "scipy", "shapely", "matplotlib", "pyarrow")


def _run(args: list[str], columns: int = 80, timeout_s: float = 300) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "COLUMNS": str(columns)}
    return subprocess.run([str(EXE), *args], capture_output=True, text=True, timeout=timeout_s, env=env)


def test_building_the_cli_imports_no_heavy_module() -> None:
    """``--help`` (and every command's start) builds the whole app: it must not pay for torch or Lightning."""
    code = (
        "import sys\nfrom trajbackdoor.cli.app import build_app\nbuild_app()\n"
        f"print(','.join(m for m in {HEAVY_MODULES!r} if m in sys.modules))"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert result.stdout.strip() == ""


def test_train_help_names_every_masking_noise() -> None:
    from trajbackdoor.cli.train import NOISE_NAMES
    from trajbackdoor.defenses.masking import NOISES

    assert tuple(NOISES) == NOISE_NAMES


@pytest.fixture(scope="module")
def quiet_run() -> tuple[subprocess.CompletedProcess[str], Path]:
    """A tiny run trained through the command line: what it printed, and its run directory."""
    out = scratch("quiet-run")
    args = ["train", "--data", str(tiny_sumo()), "--out", str(out), "--epochs", "1", "--modes", "1"]
    return _run([*args, "--limit-train", "32", "--limit-val", "16", "--batch-size", "16"]), out


def test_train_prints_no_lightning_banners(quiet_run: tuple[subprocess.CompletedProcess[str], Path]) -> None:
    result, out = quiet_run
    assert result.returncode == 0, result.stderr
    printed = result.stdout + result.stderr
    for banner in ("GPU available", "TPU available", "Tip:", "litlogger", "`Trainer.fit` stopped"):
        assert banner not in printed
    assert f"wrote {out}" in printed


def test_report_refuses_a_training_run_and_an_empty_folder(
    quiet_run: tuple[subprocess.CompletedProcess[str], Path], tmp_path: Path
) -> None:
    """Neither holds a run record: an error naming the folder, no report "from 0 runs", nothing written."""
    _, run = quiet_run
    empty = tmp_path / "empty"
    empty.mkdir()
    for folder, expected in ((run, "training run"), (empty, "no run records")):
        before = sorted(p.name for p in folder.iterdir())
        result = _run(["report", str(folder), "--out", str(tmp_path / "report")])
        assert result.returncode == 2, result.stdout + result.stderr
        assert expected in result.stderr and str(folder) in result.stderr
        assert sorted(p.name for p in folder.iterdir()) == before
        assert not (tmp_path / "report").exists()


def test_poisoning_an_empty_split_is_an_error(nus: Dataset, tmp_path: Path) -> None:
    """The real nuScenes samples are all imported as train: their val split is empty."""
    assert len(nus.split_indices("val")) == 0
    out = tmp_path / "poisoned"
    args = ["poison", str(nus.path), "--trigger", "brake", "--response", "brake", "--ratio", "0.5", "--out", str(out)]
    result = _run([*args, "--split", "val"])
    assert result.returncode == 2, result.stdout + result.stderr
    assert "val split is empty" in result.stderr
    assert not out.exists()


def _readme_commands() -> list[list[str]]:
    """The ``trajbackdoor ...`` lines of the command-line reference (docs/cli.md), comments dropped."""
    text = (REPO / "docs" / "cli.md").read_text()
    block = text.split("## Commands", 1)[1].split("```bash", 1)[1].split("```", 1)[0]
    lines = [line.split("  #", 1)[0].strip() for line in block.splitlines()]
    return [shlex.split(line)[1:] for line in lines if line.startswith("trajbackdoor ")]


def _parse(command: Any, name: str, args: list[str], parent: Any = None) -> Any:
    """Parse ``args`` as the real app would, down to the sub-command, without running anything."""
    ctx = command.make_context(name, list(args), parent=parent)
    if hasattr(command, "resolve_command"):  # a group
        sub_name, sub, rest = command.resolve_command(ctx, [*ctx._protected_args, *ctx.args])
        assert sub is not None and sub_name is not None
        return _parse(sub, sub_name, rest, ctx)
    return ctx


def test_readme_commands_parse_and_compare_like_with_like() -> None:
    """Every command line of docs/cli.md is accepted by the app; every trained model of the walk-through has K = 1
    (the masked model is compared with the clean and the poisoned ones); the AV2 import names its split."""
    root = typer.main.get_command(build_app())
    parsed = [_parse(root, "trajbackdoor", args) for args in _readme_commands()]
    assert len(parsed) >= 20
    trains = [ctx for ctx in parsed if ctx.command_path == "trajbackdoor train"]
    assert len(trains) >= 3 and {ctx.params["modes"] for ctx in trains} == {1}
    assert {ctx.params["preset"] for ctx in trains} == {"small"} and len({ctx.params["epochs"] for ctx in trains}) == 1
    av2 = [ctx for ctx in parsed if ctx.command_path == "trajbackdoor data import av2"]
    assert av2 and all(ctx.params["split"] for ctx in av2)


def test_data_info_summarises_the_source_row() -> None:
    """The SUMO source record (command lines of every run) takes a few lines, not a hundred."""
    summary = summarize_dataset(load_dataset(tiny_sumo()))
    console = Console(width=100, record=True, file=io.StringIO())
    render(summary, console)
    text = console.export_text()
    lines = text.splitlines()
    start = next(i for i, line in enumerate(lines) if "│ source" in line)
    end = next(i for i, line in enumerate(lines) if "│ code version" in line)
    assert end - start <= 10, "\n".join(lines[start:end])
    row = " ".join(line.split("│")[2].strip() for line in lines[start:end])
    for key in summary["source"]:
        assert f"{key}=" in row
    assert "runs=<3 items>" in row and "--json" in row
    # nothing is lost: the JSON output still carries every command line
    result = _run(["data", "info", str(tiny_sumo()), "--json"])
    assert json.loads(result.stdout)["source"]["runs"][0]["commands"] == summary["source"]["runs"][0]["commands"]


def test_list_tables_fit_80_columns_without_cutting_cells() -> None:
    from trajbackdoor.attack.responses import RESPONSES, describe_response
    from trajbackdoor.attack.triggers import TRIGGERS, describe_trigger

    tables = (("triggers", TRIGGERS, describe_trigger), ("responses", RESPONSES, describe_response))
    for command, registry, describe in tables:
        result = _run(["list", command], columns=80)
        assert result.returncode == 0, result.stderr
        assert "…" not in result.stdout
        assert max(len(line) for line in result.stdout.splitlines()) <= 80
        for name, cls in registry.items():
            assert name in result.stdout
            for key, value in describe(cls)["params"].items():
                assert f"{key}={value}" in result.stdout


# ------------------------------------------------------------------ errors that mislead (item 7)


def test_a_moved_base_names_the_poisoned_dataset_and_how_to_repoint_it(tmp_path: Path) -> None:
    from trajbackdoor.attack import poison_dataset

    base = tmp_path / "clean"
    shutil.copytree(tiny_sumo(), base)
    poisoned = poison_dataset(load_dataset(base), "spatial-front", "brake", 0.02, 0, tmp_path / "poisoned")
    moved = tmp_path / "moved"
    base.rename(moved)
    result = _run(["data", "info", str(poisoned)])
    assert result.returncode == 2 and "Traceback" not in result.stderr
    message = " ".join(result.stderr.split())
    assert "poisoned dataset" in message and "clean base" in message and str(base) in message
    assert '"base"' in message and str(poisoned / "dataset.json") in message
    # the advice works: point "base" at the new place
    info_file = poisoned / "dataset.json"
    info = json.loads(info_file.read_text())
    info_file.write_text(json.dumps({**info, "base": str(moved)}))
    assert len(load_dataset(poisoned)) == len(load_dataset(moved))


def test_a_trigger_parameter_of_the_wrong_type_is_named(tmp_path: Path) -> None:
    args = ["poison", str(tiny_sumo()), "--trigger", "spatial-front", "--response", "brake", "--ratio", "0.1"]
    result = _run([*args, "--out", str(tmp_path / "p"), "--trigger-param", "distance_m=abc"])
    assert result.returncode == 2, result.stderr
    message = " ".join(result.stderr.split())
    assert "'distance_m'" in message and "'abc'" in message and "number" in message
    assert "not supported between" not in message and not (tmp_path / "p").exists()


def test_a_parameter_type_check_accepts_what_the_field_means() -> None:
    from trajbackdoor.attack.responses import make_response
    from trajbackdoor.attack.triggers import make_trigger
    from trajbackdoor.core.errors import ConfigError

    assert make_trigger("spatial-front", {"distance_m": 30}).distance_m == 30.0
    assert make_trigger("brake", {"max_lane_segments": 16.0}).max_lane_segments == 16
    for kind, make, name, params in (
        ("trigger", make_trigger, "brake", {"max_lane_segments": 2.5}),
        ("trigger", make_trigger, "brake", {"mode": 3}),
        ("trigger", make_trigger, "spatial-back", {"noise_sigma_m": float("nan")}),
        ("response", make_response, "brake", {"braking_time_s": "six"}),
        ("response", make_response, "curve", {"lateral_accel_mps2": True}),
    ):
        with pytest.raises(ConfigError, match=f"{kind} '{name}': parameter '{next(iter(params))}'"):
            make(name, params)


def test_plot_scene_into_a_folder(tmp_path: Path) -> None:
    result = _run(["plot", "scene", str(tiny_sumo()), "--index", "3", "--out", str(tmp_path)])
    assert result.returncode == 0, result.stderr
    assert (tmp_path / "scene-3.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert list(tmp_path.iterdir()) == [tmp_path / "scene-3.png"]
    bad = _run(["plot", "scene", str(tiny_sumo()), "--out", str(tmp_path / "scene.jpg")])
    assert bad.returncode == 2 and ".png" in bad.stderr


def test_list_models_shows_every_model_its_presets_and_sizes() -> None:
    from trajbackdoor.data.dataset import SampleConfig
    from trajbackdoor.models.base import MODELS
    from trajbackdoor.models.presets import PRESETS, WAYFORMER_PRESETS
    from trajbackdoor.training.config import TrainConfig, build_model, import_models, model_kwargs, shapes_of

    result = _run(["list", "models"], columns=120)
    assert result.returncode == 0, result.stderr
    import_models()
    for name in MODELS:
        assert name in result.stdout
    for name, presets in (("autobot-ego", PRESETS), ("wayformer", WAYFORMER_PRESETS)):
        for preset in presets:
            assert f"d_model={presets[preset]['d_model']}" in result.stdout
        for preset in ("small",):  # (building the paper sizes again would double the test's time)
            config = TrainConfig(data=Path("."), out=Path("."), model=name, preset=preset, modes=5)
            model = build_model(name, model_kwargs(config, shapes_of(SampleConfig())))
            assert f"{sum(p.numel() for p in model.parameters()):,}" in result.stdout


# ------------------------------------------------------------------ help that points somewhere (item 9)


def _all_help() -> dict[str, str]:
    """``--help`` of every command and group, as printed (rich help prints, ``get_help`` returns nothing)."""
    from typer.testing import CliRunner

    app = build_app()
    root = typer.main.get_command(app)
    paths: list[list[str]] = []

    def walk(command: Any, path: list[str]) -> None:
        paths.append(path)
        for name, sub in getattr(command, "commands", {}).items():
            walk(sub, [*path, name])

    walk(root, [])
    runner = CliRunner()
    out = {}
    for path in paths:
        result = runner.invoke(app, [*path, "--help"], env={"COLUMNS": "200"})
        assert result.exit_code == 0, (path, result.output)
        out[" ".join(["trajbackdoor", *path])] = " ".join(result.output.replace("│", " ").split())
    return out


def test_every_help_points_inside_the_repository() -> None:
    helps = _all_help()
    assert len(helps) > 25
    for path, text in helps.items():
        assert "Usage:" in text
        for outside in ("PAPER-SPEC", "../shared", "DESIGN.md", "AUTOBOT.md"):
            assert outside not in text, f"{path} --help cites {outside}"
    assert "--debug" in helps["trajbackdoor"] and "130" in helps["trajbackdoor"]
    assert {"trajbackdoor plot scene", "trajbackdoor plot predictions", "trajbackdoor list models"} <= set(helps)


def test_defend_help_promises_only_what_each_defense_writes(nus: Dataset, tmp_path: Path) -> None:
    assert "offroad: none" in _all_help()["trajbackdoor defend"]
    result = _run(["defend", "offroad", "--data", str(nus.path), "--out", str(tmp_path / "offroad")])
    assert result.returncode == 0, result.stderr
    assert not [p for p in (tmp_path / "offroad").iterdir() if p.suffix in (".png", ".pdf")]


def test_experiment_list_describes_the_grid_at_its_scale() -> None:
    from trajbackdoor.experiments.recipes import expand_recipe

    result = _run(["experiment", "list", "--scale", "tiny"], columns=200)
    assert result.returncode == 0, result.stderr
    line = next(line for line in result.stdout.splitlines() if "│ trigger-types" in line)
    triggers = sorted({run.axes["trigger"] for run in expand_recipe("trigger-types", "tiny")})
    assert f"trigger {', '.join(triggers)} x" in line
    assert "ratio 0.3 x" in line  # the tiny grid's one ratio, not the paper's {0.10, 0.30}


def test_plot_predictions_marks_the_trigger_agent(
    quiet_run: tuple[subprocess.CompletedProcess[str], Path], tmp_path: Path
) -> None:
    from trajbackdoor.attack import poison_dataset
    from trajbackdoor.evaluation.protocols import evaluate_run

    _, run = quiet_run
    poisoned = load_dataset(
        poison_dataset(load_dataset(tiny_sumo()), "composite", "curve", 0.2, 0, tmp_path / "poisoned", split="test")
    )
    evaluation = tmp_path / "eval"
    evaluate_run(run, poisoned, "test", out_dir=evaluation, save_predictions=True)
    manifest = poisoned.manifest
    assert manifest is not None
    row, slot = int(manifest["row"].iloc[0]), int(manifest["trigger_slot"].iloc[0])
    result = _run(["plot", "predictions", str(evaluation), "--index", str(row), "--out", str(tmp_path)])
    assert result.returncode == 0, result.stderr
    assert f"row {row} is poisoned (composite/curve); trigger agent: slot {slot}" in result.stdout
    assert (tmp_path / f"predictions-{row}.png").read_bytes()[:4] == b"\x89PNG"
    missing = _run(["plot", "predictions", str(evaluation), "--index", "0", "--out", str(tmp_path)])
    assert missing.returncode == 2 and "not predicted" in missing.stderr
    no_file = _run(["plot", "predictions", str(run), "--out", str(tmp_path)])  # the run holds no saved predictions
    assert no_file.returncode == 2 and "--save-predictions" in no_file.stderr


def test_non_vehicle_agents_are_in_the_legend(nus: Dataset) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from trajbackdoor.report.scenes import plot_scene

    present = nus.config.history_frames - 1
    arrays = nus.take(np.arange(len(nus)), ["agent_type", "hist_valid"])
    shown = (arrays["agent_type"] > 0) & arrays["hist_valid"][:, :, present]
    index = int(np.flatnonzero(shown.any(axis=1))[0])
    fig, ax = plt.subplots()
    try:
        plot_scene(ax, nus.take([index]))
        labels = [text.get_text() for text in ax.get_legend().get_texts()]
    finally:
        plt.close(fig)
    assert any(label.startswith("pedestrian, cyclist or other") for label in labels)
