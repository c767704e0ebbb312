"""``trajbackdoor plot scene|predictions``: draw one sample of a dataset, or a run's saved predictions, to a PNG."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from trajbackdoor.cli.app import CliApp
from trajbackdoor.core.console import make_console
from trajbackdoor.core.errors import ConfigError, DataError

PREDICTIONS_FILE = "predictions.npz"


def png_path(out: Path, default_name: str) -> Path:
    """``--out`` as a PNG file: an existing folder (or one written with a trailing slash) gets ``default_name``."""
    if out.is_dir() or str(out).endswith(("/", "\\")):
        return out / default_name
    if out.suffix.lower() != ".png":
        raise ConfigError(f"--out {out}: expected a .png file or an existing folder")
    return out


def figure_free(path: Path, overwrite: bool) -> Path:
    """Refuse to replace an existing figure unless ``--overwrite`` (like every other command's output)."""
    from trajbackdoor.core.io import check_parent_folder

    if path.exists() and not path.is_dir() and not overwrite:
        raise ConfigError(f"{path}: exists; choose another --out, or pass --overwrite to replace it")
    check_parent_folder(path)
    return path


def predictions_file(source: Path) -> Path:
    """The ``predictions.npz`` named by ``source``: the file, an evaluation folder, or a run with one of them."""
    if source.is_file():
        return source
    if (source / PREDICTIONS_FILE).is_file():
        return source / PREDICTIONS_FILE
    if not source.is_dir():
        raise ConfigError(f"{source}: no such file or folder")
    found = sorted(source.glob(f"*/{PREDICTIONS_FILE}"))
    if not found:
        raise ConfigError(
            f"{source}: no {PREDICTIONS_FILE} in it or its evaluation folders; write one with "
            f"`trajbackdoor evaluate {source} --data DIR --save-predictions`"
        )
    if len(found) > 1:
        folders = ", ".join(str(f.parent) for f in found)
        raise ConfigError(f"{source}: {len(found)} evaluations with predictions ({folders}); give one of them")
    return found[0]


def register(app: CliApp) -> None:
    group = app.group("plot", "Figures of datasets, saved predictions and learning curves.")

    @group.command("scene")
    def scene(
        dataset_dir: Path = typer.Argument(..., metavar="DIR", help="A dataset directory (clean or poisoned)."),
        index: int = typer.Option(0, "--index", help="Sample index (row of the dataset)."),
        out: Path = typer.Option(..., "--out", help="Output image file (.png), or an existing folder."),
        overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing image (else refused)."),
    ) -> None:
        """Drivable area, lanes with direction, agents' history (solid) and future (dashed), target highlighted."""
        from trajbackdoor.data.dataset import load_dataset
        from trajbackdoor.report.scenes import plot_dataset_scene

        target = figure_free(png_path(out, f"scene-{index}.png"), overwrite)
        path = plot_dataset_scene(load_dataset(dataset_dir), index, target)
        make_console().print(f"wrote {path}")

    @group.command("predictions")
    def predictions(
        source: Path = typer.Argument(
            ...,
            metavar="RUN|EVAL|NPZ",
            help="A run with one saved evaluation, an evaluation folder, or its predictions.npz "
            "(written by `trajbackdoor evaluate RUN --data DIR --save-predictions`).",
        ),
        out: Path = typer.Option(..., "--out", help="Output image file (.png), or an existing folder."),
        index: int | None = typer.Option(
            None, "--index", help="Dataset row to draw (default: the first one predicted)."
        ),
        data: Path | None = typer.Option(
            None, "--data", help="Dataset the predictions were made on (default: the one their metrics.json names)."
        ),
        overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing image (else refused)."),
    ) -> None:
        """A scene with the run's predicted modes (purple, with probabilities); on a poisoned sample the trigger
        agent is orange and the clean future green beside the TAR."""
        import numpy as np

        from trajbackdoor.data.dataset import load_dataset
        from trajbackdoor.report.scenes import plot_dataset_scene

        file = predictions_file(source)
        if data is None:
            record = file.parent / "metrics.json"
            if not record.is_file():
                raise ConfigError(f"{file}: no metrics.json beside it to name the dataset; pass --data")
            data = Path(json.loads(record.read_text())["dataset"])
        dataset = load_dataset(data)
        with np.load(file, allow_pickle=False) as saved:
            rows, sample_ids, xy, probs = saved["index"], saved["sample_id"], saved["xy"], saved["probs"]
        if len(rows) == 0:
            raise DataError(f"{file}: holds no predictions")
        row = int(rows[0]) if index is None else index
        hit = np.flatnonzero(rows == row)
        if len(hit) == 0:
            raise ConfigError(f"--index {row}: not predicted in {file} ({len(rows)} rows, {rows.min()}..{rows.max()})")
        position = int(hit[0])
        if not 0 <= row < len(dataset) or str(dataset.meta["sample_id"].iloc[row]) != str(sample_ids[position]):
            raise DataError(f"{file}: row {row} is sample {sample_ids[position]!r}, not a sample of {dataset.path}")
        path = plot_dataset_scene(
            dataset, row, figure_free(png_path(out, f"predictions-{row}.png"), overwrite), predictions=xy[position],
            prediction_probs=probs[position],
        )  # fmt: skip
        console = make_console()
        manifest = dataset.manifest
        if manifest is not None and "row" in manifest.columns:
            entry = manifest[manifest["row"].to_numpy() == row]
            if len(entry):
                slot = entry.iloc[0].get("trigger_slot")
                console.print(
                    f"row {row} is poisoned ({entry.iloc[0].get('trigger')}/{entry.iloc[0].get('response')}); "
                    f"trigger agent: slot {slot}"
                )
        console.print(f"wrote {path}")
