"""Writing files so that nothing is half written, and the code version every result records.

Every directory the project writes is filled under a temporary sibling name and renamed when it is
complete (:func:`atomic_directory`); a JSON file is written the same way (:func:`write_json`); an
output folder that already exists is refused (:func:`check_output_free`).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from trajbackdoor import __version__
from trajbackdoor.core.errors import DataError


def code_version() -> str:
    """The package version plus the git revision of the source tree when there is one."""
    try:
        revision = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"],
            cwd=Path(__file__).resolve().parent,
            capture_output=True,
            text=True,
            timeout=5,
            check=False,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        revision = ""
    return f"{__version__}+{revision}" if revision else __version__


def _temporary_sibling(path: Path) -> Path:
    return path.with_name(f".{path.name}.tmp-{os.getpid()}")


@contextmanager
def atomic_directory(path: Path) -> Iterator[Path]:
    """A fresh temporary sibling of ``path`` to write into; renamed to ``path`` when the block succeeds.

    On any error the temporary folder is removed and ``path`` is left as it was (nothing half written).
    """
    tmp = _temporary_sibling(path)
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def check_output_free(path: str | Path) -> Path:
    """Refuse an output directory that already exists (nothing is ever overwritten)."""
    path = Path(path)
    if path.exists():
        raise DataError(f"{path}: output folder already exists; choose another --out or remove it")
    check_parent_folder(path)
    return path


def check_parent_folder(path: str | Path) -> None:
    """Refuse an output path under something that is not a folder (``--out afile/sub``): one clear line
    now rather than a NotADirectoryError from deep inside a writer."""
    for parent in Path(path).absolute().parents:
        if parent.exists():
            if not parent.is_dir():
                raise DataError(f"{path}: cannot write there, {parent} is a file, not a folder")
            return


def write_json(path: Path, payload: Mapping[str, Any]) -> None:
    """Write JSON atomically (temporary name, then rename)."""
    tmp = path.with_name(path.name + f".tmp-{os.getpid()}")
    tmp.write_text(json.dumps(payload, indent=2, sort_keys=True, default=_json_default) + "\n")
    os.replace(tmp, path)


def _json_default(value: object) -> object:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")
