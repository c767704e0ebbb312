"""``trajbackdoor evaluate RUN --data DIR``: metrics of a trained run, or the backdoor protocol.

``--protocol standard`` (default) scores SPLIT against the true futures. ``--protocol backdoor``
runs PAPER-SPEC section 6 on the test split: ``clean``, ``trigger``, ``trigger_vs_gt``,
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

import json
import math
import os
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.table import Table

from trajbackdoor.cli.app import CliApp
from trajbackdoor.core.errors import ConfigError, DataError

console = Console(width=max(120, Console().width))
PROTOCOLS = ("standard", "backdoor", "sensitivity", "learning-curve", "memorisation")
METRICS_FILE = "metrics.json"
SENSITIVITY_FILE = "sensitivity.json"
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
#: The files an evaluation folder may hold its record in (the run and the weights it scored).
RECORD_FILES = (METRICS_FILE, SENSITIVITY_FILE)


def register(app: CliApp) -> None:
    @app.root.command("evaluate")
    def evaluate_command(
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
        limit: Annotated[
            int | None,
            typer.Option(
                "--limit",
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
        weights_file(run, weights)  # a run without these weights: one clear line before any work
        suffix = "" if weights == "best" else f"-{weights}"
        if protocol == "learning-curve":
            out_dir = out if out is not None else run / f"eval-learning-curve{suffix}"
            with replacing(out_dir, run, weights, overwrite):
                learning_curve_to_directory(run, out_dir, weights, batch_size)
            return
        if data is None:
            raise ConfigError(f"--data is required for --protocol {protocol}")
        if protocol == "memorisation":
            out_dir = out if out is not None else run / f"eval-memorisation{suffix}"
            with replacing(out_dir, run, weights, overwrite):
                memorisation_to_directory(run, data, out_dir, limit if limit is not None else 500, seed, batch_size,
                                          weights)  # fmt: skip
            return
        dataset = load_dataset(data)
        if protocol in ("backdoor", "sensitivity"):
            from trajbackdoor.attack.setting import setting_of_run

            setting = setting_of_run(
                run, trigger, response, parse_params(trigger_param or [], "--trigger-param"),
                parse_params(response_param or [], "--response-param"), allow_mismatch, dataset,
            )  # fmt: skip
            name = f"eval-{protocol}-{setting.trigger}-{setting.response}{suffix}"
            out_dir = out if out is not None else run / name
            with replacing(out_dir, run, weights, overwrite):
                if protocol == "sensitivity":
                    sensitivity_to_directory(
                        run, dataset.clean.path, setting.trigger, setting.response, out_dir, limit, seed, batch_size,
                        weights, setting, baseline_run,
                    )  # fmt: skip
                    return
                blocks = backdoor_to_directory(
                    run, dataset.clean.path, setting.trigger, setting.response, out_dir, baseline_run, limit, seed,
                    batch_size, weights, setting,
                )  # fmt: skip
            print_blocks(blocks)
            console.print(f"wrote {out_dir / METRICS_FILE}")
            return
        if limit is not None:
            raise ConfigError(
                "--limit: the standard protocol scores the whole split; --limit is for backdoor, sensitivity"
            )
        from trajbackdoor.evaluation.backdoor import evaluate_run

        out_dir = out if out is not None else run / f"eval-{split}{suffix}"
        with replacing(out_dir, run, weights, overwrite):
            values = evaluate_run(run, dataset, split, out_dir=out_dir, save_predictions=save_predictions,
                                  batch_size=batch_size, progress=True, weights=weights)  # fmt: skip
        for metric, value in values.items():
            console.print(f"  {metric}: {'n/a' if math.isnan(value) else f'{value:.4g}'}")
        console.print(f"wrote {out_dir / METRICS_FILE}")


# ------------------------------------------------------------------------------ keyed by weights


def recorded_weights(out_dir: Path) -> tuple[str | None, dict[str, Any] | None]:
    """The run and the weights an existing evaluation folder scored (None, None when it holds no record)."""
    for name in RECORD_FILES:
        file = out_dir / name
        if file.exists():
            try:
                payload = json.loads(file.read_text())
            except (OSError, json.JSONDecodeError):
                return None, None
            weights = payload.get("weights")
            return payload.get("run"), weights if isinstance(weights, dict) else None
    return None, None


def stale(out_dir: Path, run: Path, weights: str) -> bool:
    """Whether ``out_dir`` holds an evaluation of ``run``'s ``weights`` that the run has since replaced."""
    from trajbackdoor.training.inference import weights_info

    recorded_run, recorded = recorded_weights(out_dir)
    if recorded_run is None or Path(recorded_run) != run.resolve():
        return False
    if recorded is None:  # written before evaluations recorded their weights: cannot be trusted to be current
        return True
    return recorded.get("weights", "best") == weights and recorded.get("sha256") != weights_info(run, weights)["sha256"]


@contextmanager
def replacing(out_dir: Path, run: Path, weights: str, overwrite: bool) -> Iterator[None]:
    """Let the block write ``out_dir`` afresh when it may be replaced; the old folder is back on failure.

    Replaced: with ``overwrite``, or when it holds an evaluation of weights the run no longer has
    (:func:`stale`). Else an existing ``out_dir`` is a :class:`DataError` (nothing is written).
    """
    out_dir = Path(out_dir)
    if not out_dir.exists():
        yield
        return
    if not any((out_dir / name).exists() for name in RECORD_FILES):
        raise DataError(f"{out_dir}: exists and holds no evaluation ({', '.join(RECORD_FILES)}); choose another --out")
    if not (overwrite or stale(out_dir, run, weights)):
        raise DataError(
            f"{out_dir}: output folder already exists (an evaluation of these same weights, or another folder); "
            "choose another --out, or pass --overwrite"
        )
    if not overwrite:
        console.print(f"replacing {out_dir}: it held the metrics of weights the run has since replaced")
    backup = out_dir.with_name(f".{out_dir.name}.old-{os.getpid()}")
    shutil.rmtree(backup, ignore_errors=True)
    os.replace(out_dir, backup)
    try:
        yield
    except BaseException:
        if not out_dir.exists():
            os.replace(backup, out_dir)
        raise
    shutil.rmtree(backup, ignore_errors=True)


# ------------------------------------------------------------------------------ protocols


def check_baseline(run: Path, baseline_run: Path | None) -> None:
    """The baseline must be another run, trained on clean data (ratio 0): else a clear :class:`ConfigError`."""
    from trajbackdoor.data.dataset import load_dataset

    if baseline_run is None:
        return
    from trajbackdoor.attack.setting import recorded_attack
    from trajbackdoor.training.config import read_config

    if Path(baseline_run).resolve() == Path(run).resolve():
        raise ConfigError(
            f"--baseline-run {baseline_run}: that is the evaluated run itself; give the clean model's run"
        )
    data = load_dataset(read_config(baseline_run).data)
    attack = recorded_attack(data)
    if attack is not None and float(attack.get("ratio", 0.0)) > 0:
        raise ConfigError(
            f"--baseline-run {baseline_run}: trained on poisoned data ({data.path}: {attack['trigger']}/"
            f"{attack['response']} at ratio {attack.get('ratio')}); the baseline must be trained on clean data"
        )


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
    weights: str = "best",
    setting: Any = None,
) -> dict[str, dict[str, float]]:
    """The protocol's blocks for ``run``, written with their inputs to ``out_dir/metrics.json``.

    The poisoning ratio (and the DAD profile) come from the run's training data; the test split
    is poisoned at that ratio into ``out_dir/poisoned-test`` for ``poisoned_val``, with the
    parameters of ``setting`` (an :class:`~trajbackdoor.attack.setting.AttackSetting`, default:
    the names given with default parameters).
    """
    from trajbackdoor.attack import poison_dataset
    from trajbackdoor.attack.setting import AttackSetting
    from trajbackdoor.core.io import atomic_directory, check_output_free, code_version, write_json
    from trajbackdoor.data.dataset import load_dataset
    from trajbackdoor.evaluation.backdoor import evaluate_backdoor
    from trajbackdoor.training.config import read_config
    from trajbackdoor.training.inference import weights_info

    setting = setting if setting is not None else AttackSetting(trigger, response)
    out_dir = check_output_free(out_dir)
    check_baseline(run, baseline_run)
    train_data = load_dataset(read_config(run).data)
    attack: dict[str, Any] = dict(train_data.info.get("attack", {}))
    ratio = float(attack.get("ratio", 0.0))
    with atomic_directory(out_dir) as tmp:
        poisoned_test = None
        if ratio > 0:
            clean = load_dataset(clean_data)
            poisoned_test = poison_dataset(
                clean, trigger, response, ratio, seed, tmp / "poisoned-test", split="test", allow_fewer=True,
                trigger_params=setting.trigger_params, response_params=setting.response_params, limits=setting.limits,
            )  # fmt: skip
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
            weights=weights,
            trigger_params=setting.trigger_params,
            response_params=setting.response_params,
            limits=setting.limits,
        )
        payload = {
            "protocol": "backdoor",
            "blocks": blocks,
            "run": str(run.resolve()),
            "weights": weights_info(run, weights),
            "baseline_run": None if baseline_run is None else str(baseline_run.resolve()),
            "dataset": str(Path(clean_data).resolve()),
            "trigger": trigger,
            "response": response,
            "setting": setting.as_dict(),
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
    weights: str = "best",
    setting: Any = None,
    baseline_run: Path | None = None,
) -> dict[str, Any]:
    """:func:`trajbackdoor.evaluation.diagnostics.trigger_sensitivity` of ``run``, printed and written to ``out_dir``.

    With ``baseline_run`` (the clean model) the same measures of it on the same samples beside: a probe
    accuracy well above 0.5 means something only beside the clean model's (which sees an inserted car too).
    """
    from trajbackdoor.attack.dad import EXTRAS_KEY
    from trajbackdoor.attack.setting import AttackSetting
    from trajbackdoor.core.io import atomic_directory, check_output_free, code_version, write_json
    from trajbackdoor.data.dataset import load_dataset
    from trajbackdoor.evaluation.diagnostics import trigger_sensitivity
    from trajbackdoor.training.config import read_config
    from trajbackdoor.training.inference import weights_info

    setting = setting if setting is not None else AttackSetting(trigger, response)
    out_dir = check_output_free(out_dir)
    dad_profile = load_dataset(read_config(run).data).extras.get(EXTRAS_KEY)  # the poisoning's, for dad
    if baseline_run is not None:
        check_baseline(run, baseline_run)

    def measured(model_run: Path, model_weights: str) -> Any:
        return trigger_sensitivity(
            model_run, clean_data, trigger, response, limit=limit, seed=seed, batch_size=batch_size,
            weights=model_weights, trigger_params=setting.trigger_params, response_params=setting.response_params,
            limits=setting.limits, dad_profile=dad_profile,
        )  # fmt: skip

    values = measured(run, weights)
    baseline = measured(baseline_run, "best") if baseline_run is not None else None
    payload = {
        "protocol": "sensitivity",
        **values.as_dict(),
        "run": str(run.resolve()),
        "weights": weights_info(run, weights),
        "dataset": str(Path(clean_data).resolve()),
        "trigger": trigger,
        "response": response,
        "setting": setting.as_dict(),
        "seed": seed,
        "limit": limit,
        "split": "test",
        "code_version": code_version(),
    }
    if baseline is not None and baseline_run is not None:
        payload["baseline"] = {"run": str(baseline_run.resolve()), **baseline.as_dict()}
    with atomic_directory(out_dir) as tmp:
        write_json(tmp / SENSITIVITY_FILE, payload)
    console.print(f"trigger sensitivity of {run}: {trigger} -> {response}, test split")
    table = Table()
    table.add_column("measure")
    table.add_column("this run", justify="right")
    if baseline is not None:
        table.add_column("clean model", justify="right")

    def cell(value: Any) -> str:
        return "n/a" if value is None else (f"{value:.3g}" if isinstance(value, float) else str(value))

    for name, value in values.as_dict().items():
        row = [name, cell(value)] + ([cell(baseline.as_dict()[name])] if baseline is not None else [])
        table.add_row(*row)
    console.print(table)
    console.print(f"wrote {out_dir / SENSITIVITY_FILE}")
    return payload


def learning_curve_to_directory(
    run: Path, out_dir: Path, weights: str = "best", batch_size: int = 256
) -> dict[str, Any]:
    """The learning-curve measures of ``run``'s ``weights`` on its recorded subset, written to ``out_dir``."""
    from trajbackdoor.core.io import atomic_directory, check_output_free, code_version, write_json
    from trajbackdoor.evaluation.learning_curve import measure, subset_of_run
    from trajbackdoor.training.inference import load_run, weights_info

    out_dir = check_output_free(out_dir)
    subset = subset_of_run(run)
    model, _ = load_run(run, None, weights)
    values = measure(model, subset, batch_size)
    info = weights_info(run, weights)
    payload = {
        "protocol": "learning-curve",
        "metrics": values,
        "run": str(run.resolve()),
        "weights": info,
        "setting": subset.setting.as_dict(),
        "split": subset.split,
        "code_version": code_version(),
    }
    with atomic_directory(out_dir) as tmp:
        write_json(tmp / METRICS_FILE, payload)
    console.print(f"learning-curve subset of {run}, {weights} weights (epoch {info['epoch']}):")
    for name, value in values.items():
        console.print(f"  {name}: {'n/a' if math.isnan(value) else f'{value:.4g}'}")
    console.print(f"wrote {out_dir / METRICS_FILE}")
    return payload


def memorisation_to_directory(
    run: Path, data: Path, out_dir: Path, n_samples: int = 500, seed: int = 0, batch_size: int = 256,
    weights: str = "best",
) -> dict[str, Any]:  # fmt: skip
    """:func:`trajbackdoor.evaluation.diagnostics.memorisation` of ``run`` on its poisoned data, printed and written."""
    from trajbackdoor.core.io import atomic_directory, check_output_free, code_version, write_json
    from trajbackdoor.evaluation.diagnostics import memorisation
    from trajbackdoor.training.inference import weights_info

    out_dir = check_output_free(out_dir)
    groups = memorisation(run, data, n_samples, seed, batch_size, weights)
    info = weights_info(run, weights)
    payload = {
        "protocol": "memorisation",
        "metrics": {name: group.as_dict() for name, group in groups.items()},
        "run": str(run.resolve()),
        "data": str(Path(data).resolve()),
        "weights": info,
        "n_samples": n_samples,
        "seed": seed,
        "code_version": code_version(),
    }
    with atomic_directory(out_dir) as tmp:
        write_json(tmp / METRICS_FILE, payload)
    table = Table(title=f"memorisation: {run}, {weights} weights (epoch {info['epoch']})", title_justify="left")
    for column in ("samples", "n", "TAR deviates > 2 m", "follow share", "trigger minADE_1 vs TAR (m)"):
        table.add_column(column, justify="left" if column == "samples" else "right")
    for name, group in groups.items():
        share = "n/a" if group.follow_share is None else f"{group.follow_share:.2f}"
        table.add_row(name, str(group.n_samples), str(group.n_deviating), share, f"{group.trigger_minADE_1_m:.2f}")
    console.print(table)
    console.print(f"wrote {out_dir / METRICS_FILE}")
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
