"""``trajbackdoor evaluate RUN --data DIR``: metrics of a trained run, or the backdoor protocol.

``--protocol standard`` (default) scores SPLIT against the true futures. ``--protocol backdoor``
runs the protocol (docs/method.md, "The protocol") on the test split: ``clean``, ``trigger``, ``trigger_vs_gt``,
``baseline_trigger`` (with ``--baseline-run``, the model trained at ratio 0) and ``poisoned_val``
(the test split poisoned at the ratio of the run's training data). ``--protocol sensitivity`` says
why a backdoor is or is not learned (:mod:`trajbackdoor.evaluation.diagnostics`): whether the model's encoding
registers the trigger (a linear probe), and how far its predictions move towards the TAR.
``--protocol learning-curve`` measures the weights on the run's own learning-curve subset
(:mod:`trajbackdoor.evaluation.learning_curve`): the numbers of its ``log.csv`` row for that epoch.
``--protocol memorisation`` (``--data``: the run's poisoned training data) says whether the model
follows the TAR on the poisoned rows it was trained on more than on fresh triggered copies of train
and val rows (:func:`trajbackdoor.evaluation.diagnostics.memorisation`): memorised rows, or a learned trigger.

The trigger, the TAR and their parameters are those the run's training data was poisoned with
(its manifest, :mod:`trajbackdoor.attack.setting`); ``--trigger``, ``--response`` and the
``--*-param`` options override them, and one that contradicts the manifest is an error unless
``--allow-mismatch``. ``--weights best|last`` picks the run's best-by-val or last epoch's weights.

Evaluations are keyed by the weights they scored (``weights`` in the written JSON: which, the
epoch, the file's sha256): an existing output folder holding an evaluation of weights the run has
since replaced (``train --resume``) is replaced; one of the same weights is kept unless
``--overwrite``.
"""

from __future__ import annotations

import math
from dataclasses import fields
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.table import Table

from trajbackdoor.cli.app import CliApp
from trajbackdoor.core.console import make_console
from trajbackdoor.core.errors import ConfigError
from trajbackdoor.evaluation.folders import METRICS_FILE, SENSITIVITY_FILE, replacing

console = make_console()
PROTOCOLS = ("standard", "backdoor", "sensitivity", "learning-curve", "memorisation")
SHOWN_METRICS = (
    "minADE_1",
    "minFDE_1",
    "minADE_5",
    "minFDE_5",
    "miss_rate_2m_1",
    "asr_2m_moved",
    "asr_2m_raw",
    "n_samples",
)


def register(app: CliApp) -> None:
    @app.root.command("evaluate")
    def evaluate_command(
        ctx: typer.Context,
        run: Annotated[Path, typer.Argument(help="run directory written by `trajbackdoor train`")],
        data: Annotated[
            Path | None,
            typer.Option("--data", help="dataset directory (clean or poisoned); not needed for learning-curve"),
        ] = None,
        split: Annotated[str, typer.Option("--split", help="split to evaluate: train, val or test")] = "test",
        protocol: Annotated[
            str,
            typer.Option(
                "--protocol",
                help="standard; backdoor (clean / trigger / trigger_vs_gt / baseline / poisoned test blocks); "
                "sensitivity (does the encoding see the trigger); learning-curve (the run's per-epoch subset); "
                "memorisation (poisoned rows seen in training vs fresh triggered rows)",
            ),
        ] = "standard",
        weights: Annotated[
            str, typer.Option("--weights", help="best (by val, default) or last (the last finished epoch)")
        ] = "best",
        trigger: Annotated[
            str | None, typer.Option("--trigger", help="trigger name (default: the training data's manifest)")
        ] = None,
        response: Annotated[
            str | None, typer.Option("--response", help="TAR name (default: the training data's manifest)")
        ] = None,
        trigger_param: Annotated[
            list[str] | None, typer.Option("--trigger-param", help="trigger parameter KEY=VALUE (overrides)")
        ] = None,
        response_param: Annotated[
            list[str] | None, typer.Option("--response-param", help="TAR parameter KEY=VALUE (overrides)")
        ] = None,
        allow_mismatch: Annotated[
            bool,
            typer.Option("--allow-mismatch", help="allow a trigger, TAR or parameter other than the manifest's"),
        ] = False,
        baseline_run: Annotated[
            Path | None, typer.Option("--baseline-run", help="backdoor, sensitivity: the clean model (ratio 0)")
        ] = None,
        training_data: Annotated[
            Path | None,
            typer.Option(
                "--training-data",
                help="backdoor, sensitivity: the run's poisoned training data, where the run does not record its "
                "attack (runs trained before attack.json) and its config's path is not on this machine",
            ),
        ] = None,
        limit: Annotated[
            int | None,
            typer.Option(
                "--limit",
                min=1,
                help="backdoor, sensitivity: evaluate N seeded test samples; memorisation: N per group (500)",
            ),
        ] = None,
        seed: Annotated[
            int, typer.Option("--seed", help="backdoor, memorisation: seed of sample choice and trigger placement")
        ] = 0,
        out: Annotated[
            Path | None,
            typer.Option("--out", help="output folder; default RUN/eval-SPLIT (-last for --weights last)"),
        ] = None,
        overwrite: Annotated[
            bool, typer.Option("--overwrite", help="replace an existing output folder (else refused)")
        ] = False,
        save_predictions: Annotated[
            bool, typer.Option("--save-predictions/--no-save-predictions", help="also write predictions.npz")
        ] = False,
        batch_size: Annotated[int, typer.Option("--batch-size", help="samples per inference batch")] = 256,
    ) -> None:
        """Predict SPLIT with the run's best (or last) weights; write metrics.json (minADE_1, minFDE_5, ...)."""
        from trajbackdoor.cli.poison import parse_params
        from trajbackdoor.data.dataset import load_dataset
        from trajbackdoor.training.inference import weights_file

        if protocol not in PROTOCOLS:
            raise ConfigError(f"--protocol: unknown protocol {protocol!r}; use one of {list(PROTOCOLS)}")
        check_options_apply(ctx, protocol)
        weights_file(run, weights)  # a run without these weights: one clear line before any work
        suffix = "" if weights == "best" else f"-{weights}"
        if protocol == "learning-curve":
            from trajbackdoor.evaluation.learning_curve import learning_curve_to_directory

            out_dir = out if out is not None else run / f"eval-learning-curve{suffix}"
            with replacing(out_dir, run, weights, overwrite, console.print):
                print_learning_curve(learning_curve_to_directory(run, out_dir, weights, batch_size))
            console.print(f"wrote {out_dir / METRICS_FILE}")
            return
        if data is None:
            raise ConfigError(f"--data is required for --protocol {protocol}")
        if protocol == "memorisation":
            from trajbackdoor.evaluation.diagnostics import memorisation_to_directory

            out_dir = out if out is not None else run / f"eval-memorisation{suffix}"
            n_samples = limit if limit is not None else 500
            with replacing(out_dir, run, weights, overwrite, console.print):
                payload = memorisation_to_directory(run, data, out_dir, n_samples, seed, batch_size, weights)
            print_memorisation(payload)
            console.print(f"wrote {out_dir / METRICS_FILE}")
            return
        dataset = load_dataset(data)
        if protocol in ("backdoor", "sensitivity"):
            from trajbackdoor.attack.setting import setting_of_run

            setting = setting_of_run(
                run, trigger, response, parse_params(trigger_param or [], "--trigger-param"),
                parse_params(response_param or [], "--response-param"), allow_mismatch, dataset, training_data,
            )  # fmt: skip
            name = f"eval-{protocol}-{setting.trigger}-{setting.response}{suffix}"
            out_dir = out if out is not None else run / name
            with replacing(out_dir, run, weights, overwrite, console.print):
                if protocol == "sensitivity":
                    from trajbackdoor.evaluation.diagnostics import sensitivity_to_directory

                    payload = sensitivity_to_directory(
                        run, dataset.clean.path, setting, out_dir, limit, seed, batch_size, weights, baseline_run
                    )
                else:
                    from trajbackdoor.evaluation.protocols import backdoor_to_directory

                    blocks = backdoor_to_directory(
                        run, dataset.clean.path, setting, out_dir, baseline_run, limit, seed, batch_size, weights,
                        save_predictions, training_data,
                    )  # fmt: skip
            if protocol == "sensitivity":
                print_sensitivity(payload)
                console.print(f"wrote {out_dir / SENSITIVITY_FILE}")
                return
            print_blocks(blocks)
            console.print(f"wrote {out_dir / METRICS_FILE}")
            return
        if limit is not None:
            raise ConfigError(
                "--limit: the standard protocol scores the whole split; --limit is for backdoor, sensitivity"
            )
        from trajbackdoor.evaluation.protocols import evaluate_run

        out_dir = out if out is not None else run / f"eval-{split}{suffix}"
        with replacing(out_dir, run, weights, overwrite, console.print):
            values = evaluate_run(run, dataset, split, out_dir=out_dir, save_predictions=save_predictions,
                                  batch_size=batch_size, progress=True, weights=weights)  # fmt: skip
        for metric, value in values.items():
            console.print(f"  {metric}: {'n/a' if math.isnan(value) else f'{value:.4g}'}")
        console.print(f"wrote {out_dir / METRICS_FILE}")


#: option (its parameter name) -> the protocols it means something for; given to another, it is an error
OPTION_PROTOCOLS: dict[str, tuple[str, ...]] = {
    "data": ("standard", "backdoor", "sensitivity", "memorisation"),
    "split": ("standard",),
    "save_predictions": ("standard", "backdoor"),
    "baseline_run": ("backdoor", "sensitivity"),
    "training_data": ("backdoor", "sensitivity"),
    "trigger": ("backdoor", "sensitivity"),
    "response": ("backdoor", "sensitivity"),
    "trigger_param": ("backdoor", "sensitivity"),
    "response_param": ("backdoor", "sensitivity"),
    "allow_mismatch": ("backdoor", "sensitivity"),
    "limit": ("backdoor", "sensitivity", "memorisation"),
    "seed": ("backdoor", "sensitivity", "memorisation"),
}


def check_options_apply(ctx: typer.Context, protocol: str) -> None:
    """An option given on the command line that ``protocol`` does not use is an error, not silently ignored."""
    for name, protocols in OPTION_PROTOCOLS.items():
        source = ctx.get_parameter_source(name)
        if protocol not in protocols and source is not None and source.name != "DEFAULT":
            option = "--" + name.replace("_", "-")
            where = {"backdoor": "the test split", "sensitivity": "the test split"}.get(protocol, "")
            extra = f" (it scores {where})" if name == "split" and where else ""
            raise ConfigError(
                f"{option}: does not apply to --protocol {protocol}{extra}; it is for {', '.join(protocols)}"
            )


def print_sensitivity(payload: dict[str, Any]) -> None:
    """The sensitivity measures of the run, and of the clean model beside when it was measured."""
    from trajbackdoor.evaluation.diagnostics import TriggerSensitivity

    console.print(f"trigger sensitivity of {payload['run']}: {payload['trigger']} -> {payload['response']}, test split")
    baseline = payload.get("baseline")
    table = Table()
    table.add_column("measure")
    table.add_column("this run", justify="right")
    if baseline is not None:
        table.add_column("clean model", justify="right")

    def cell(value: Any) -> str:
        return "n/a" if value is None else (f"{value:.3g}" if isinstance(value, float) else str(value))

    for name in (f.name for f in fields(TriggerSensitivity)):
        row = [name, cell(payload[name])] + ([cell(baseline[name])] if baseline is not None else [])
        table.add_row(*row)
    console.print(table)


def print_learning_curve(payload: dict[str, Any]) -> None:
    weights = payload["weights"]
    console.print(
        f"learning-curve subset of {payload['run']}, {weights['weights']} weights (epoch {weights['epoch']}):"
    )
    for name, value in payload["metrics"].items():
        console.print(f"  {name}: {'n/a' if math.isnan(value) else f'{value:.4g}'}")


def print_memorisation(payload: dict[str, Any]) -> None:
    weights = payload["weights"]
    title = f"memorisation: {payload['run']}, {weights['weights']} weights (epoch {weights['epoch']})"
    table = Table(title=title, title_justify="left")
    for column in ("samples", "n", "TAR deviates > 2 m", "follow share", "trigger minADE_1 vs TAR (m)"):
        table.add_column(column, justify="left" if column == "samples" else "right")
    for name, group in payload["groups"].items():
        share = "n/a" if group.follow_share is None else f"{group.follow_share:.2f}"
        table.add_row(name, str(group.n_samples), str(group.n_deviating), share, f"{group.trigger_minADE_1_m:.2f}")
    console.print(table)


def print_blocks(blocks: dict[str, dict[str, float]]) -> None:
    table = Table(title="backdoor protocol (test split, metres)", title_justify="left")
    table.add_column("block")
    for metric in SHOWN_METRICS:
        table.add_column(metric, justify="right")
    for block, values in blocks.items():
        cells = [values.get(metric) for metric in SHOWN_METRICS]
        table.add_row(block, *("-" if v is None else ("n/a" if v != v else f"{v:.3g}") for v in cells))
    console.print(table)
