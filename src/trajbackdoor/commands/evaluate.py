"""``trajbackdoor evaluate RUN --data DIR``: metrics of a trained run, or the backdoor protocol.

``--protocol standard`` (default) scores SPLIT against the true futures. ``--protocol backdoor``
runs PAPER-SPEC section 6 on the test split: ``clean``, ``trigger``, ``trigger_vs_gt``,
``baseline_trigger`` (with ``--baseline-run``, the model trained at ratio 0) and ``poisoned_val``
(the test split poisoned at the ratio of the run's training data). ``--protocol sensitivity`` says
why a backdoor is or is not learned (:mod:`trajbackdoor.diagnostics`): whether the model's encoding
registers the trigger (a linear probe), and how far its predictions move towards the TAR.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.table import Table

from trajbackdoor.cli import CliApp
from trajbackdoor.data.dataset import atomic_directory, check_output_free, code_version, load_dataset, write_json
from trajbackdoor.errors import ConfigError
from trajbackdoor.evaluation import METRICS_FILE, evaluate_backdoor, evaluate_run

console = Console(width=max(120, Console().width))
PROTOCOLS = ("standard", "backdoor", "sensitivity")
SENSITIVITY_FILE = "sensitivity.json"
SHOWN_METRICS = ("minADE_1", "minFDE_1", "minADE_5", "minFDE_5", "miss_rate_2m_1", "asr_2m", "n_samples")


def register(app: CliApp) -> None:
    @app.root.command("evaluate")
    def evaluate_command(
        run: Annotated[Path, typer.Argument(help="run directory written by `trajbackdoor train`")],
        data: Annotated[Path, typer.Option("--data", help="dataset directory (clean or poisoned)")],
        split: Annotated[str, typer.Option("--split", help="split to evaluate: train, val or test")] = "test",
        protocol: Annotated[
            str, typer.Option("--protocol", help="standard, backdoor (PAPER-SPEC 6) or sensitivity")
        ] = "standard",
        trigger: Annotated[str | None, typer.Option("--trigger", help="backdoor: trigger name")] = None,
        response: Annotated[str | None, typer.Option("--response", help="backdoor: TAR name")] = None,
        baseline_run: Annotated[
            Path | None, typer.Option("--baseline-run", help="backdoor: the clean model (ratio 0) for baseline_trigger")
        ] = None,
        limit: Annotated[int | None, typer.Option("--limit", help="backdoor: evaluate N seeded test samples")] = None,
        seed: Annotated[int, typer.Option("--seed", help="backdoor: seed of trigger placement and poisoning")] = 0,
        out: Annotated[
            Path | None, typer.Option("--out", help="output folder (must not exist); default RUN/eval-SPLIT")
        ] = None,
        save_predictions: Annotated[
            bool, typer.Option("--save-predictions/--no-save-predictions", help="also write predictions.npz")
        ] = False,
        batch_size: Annotated[int, typer.Option("--batch-size", help="samples per inference batch")] = 256,
    ) -> None:
        """Predict SPLIT with the run's best weights; write metrics.json (minADE_1, minFDE_5, miss_rate_2m_5, ...)."""
        if protocol not in PROTOCOLS:
            raise ConfigError(f"--protocol: unknown protocol {protocol!r}; use one of {list(PROTOCOLS)}")
        dataset = load_dataset(data)
        if protocol == "sensitivity":
            if trigger is None or response is None:
                raise ConfigError("--protocol sensitivity needs --trigger and --response")
            out_dir = out if out is not None else run / f"eval-sensitivity-{trigger}-{response}"
            sensitivity_to_directory(run, dataset.clean.path, trigger, response, out_dir, limit, seed, batch_size)
            return
        if protocol == "backdoor":
            if trigger is None or response is None:
                raise ConfigError("--protocol backdoor needs --trigger and --response")
            out_dir = out if out is not None else run / f"eval-backdoor-{trigger}-{response}"
            blocks = backdoor_to_directory(
                run, dataset.clean.path, trigger, response, out_dir, baseline_run, limit, seed, batch_size
            )
            print_blocks(blocks)
            console.print(f"wrote {out_dir / METRICS_FILE}")
            return
        out_dir = out if out is not None else run / f"eval-{split}"
        values = evaluate_run(run, dataset, split, out_dir=out_dir, save_predictions=save_predictions,
                              batch_size=batch_size, progress=True)  # fmt: skip
        for name, value in values.items():
            console.print(f"  {name}: {'n/a' if math.isnan(value) else f'{value:.4g}'}")
        console.print(f"wrote {out_dir / METRICS_FILE}")


def backdoor_to_directory(
    run: Path,
    clean_data: Path,
    trigger: str,
    response: str,
    out_dir: Path,
    baseline_run: Path | None = None,
    limit: int | None = None,
    seed: int = 0,
    batch_size: int = 256,
) -> dict[str, dict[str, float]]:
    """The protocol's blocks for ``run``, written with their inputs to ``out_dir/metrics.json``.

    The poisoning ratio (and the DAD profile) come from the run's training data; the test split
    is poisoned at that ratio into ``out_dir/poisoned-test`` for ``poisoned_val``.
    """
    from trajbackdoor.attack import poison_dataset
    from trajbackdoor.training import read_config

    out_dir = check_output_free(out_dir)
    train_data = load_dataset(read_config(run).data)
    attack: dict[str, Any] = dict(train_data.info.get("attack", {}))
    ratio = float(attack.get("ratio", 0.0))
    with atomic_directory(out_dir) as tmp:
        poisoned_test = None
        if ratio > 0:
            clean = load_dataset(clean_data)
            poisoned_test = poison_dataset(
                clean, trigger, response, ratio, seed, tmp / "poisoned-test", split="test", allow_fewer=True
            )
        blocks = evaluate_backdoor(
            model_run=run,
            baseline_run=baseline_run,
            dataset=clean_data,
            trigger=trigger,
            response=response,
            poisoned_test=poisoned_test,
            poisoned_train=train_data.path if ratio > 0 else None,
            limit=limit,
            batch_size=batch_size,
            seed=seed,
        )
        payload = {
            "protocol": "backdoor",
            "blocks": blocks,
            "run": str(run.resolve()),
            "baseline_run": None if baseline_run is None else str(baseline_run.resolve()),
            "dataset": str(Path(clean_data).resolve()),
            "trigger": trigger,
            "response": response,
            "training_attack": attack,
            "ratio": ratio,
            "seed": seed,
            "limit": limit,
            "split": "test",
            "code_version": code_version(),
        }
        write_json(tmp / METRICS_FILE, payload)
    return blocks


def sensitivity_to_directory(
    run: Path,
    clean_data: Path,
    trigger: str,
    response: str,
    out_dir: Path,
    limit: int | None = None,
    seed: int = 0,
    batch_size: int = 256,
) -> dict[str, Any]:
    """:func:`trajbackdoor.diagnostics.trigger_sensitivity` of ``run``, printed and written to ``out_dir``."""
    from trajbackdoor.diagnostics import trigger_sensitivity

    out_dir = check_output_free(out_dir)
    values = trigger_sensitivity(run, clean_data, trigger, response, limit=limit, seed=seed, batch_size=batch_size)
    payload = {
        "protocol": "sensitivity",
        **values.as_dict(),
        "run": str(run.resolve()),
        "dataset": str(Path(clean_data).resolve()),
        "trigger": trigger,
        "response": response,
        "seed": seed,
        "limit": limit,
        "split": "test",
        "code_version": code_version(),
    }
    with atomic_directory(out_dir) as tmp:
        write_json(tmp / SENSITIVITY_FILE, payload)
    console.print(f"trigger sensitivity of {run}: {trigger} -> {response}, test split")
    table = Table()
    table.add_column("measure")
    table.add_column("value", justify="right")
    for name, value in values.as_dict().items():
        table.add_row(name, "n/a" if value is None else (f"{value:.3g}" if isinstance(value, float) else str(value)))
    console.print(table)
    console.print(f"wrote {out_dir / SENSITIVITY_FILE}")
    return payload


def print_blocks(blocks: dict[str, dict[str, float]]) -> None:
    table = Table(title="backdoor protocol (test split, metres)", title_justify="left")
    table.add_column("block")
    for metric in SHOWN_METRICS:
        table.add_column(metric, justify="right")
    for block, values in blocks.items():
        cells = [values.get(metric) for metric in SHOWN_METRICS]
        table.add_row(block, *("-" if v is None else ("n/a" if v != v else f"{v:.3g}") for v in cells))
    console.print(table)
