"""A run's ``log.csv`` (one row per epoch), read and checked: the file every resumed run and curve plot reads.

Kept apart from :mod:`trajbackdoor.training.trainer` so that reading a log does not import Lightning
(``plot learning-curve``, the report). A log that is not one (binary garbage, no ``epoch`` column, a
value that is not a number) is a :class:`~trajbackdoor.core.errors.DataError` naming the file, the row
and the column, never a parser's traceback.
"""

from __future__ import annotations

import csv
from pathlib import Path

from trajbackdoor.core.errors import DataError


def read_log(path: str | Path) -> list[dict[str, str]]:
    """The rows of the training log ``path`` as text (``[]`` when there is no file yet), checked.

    Every row has an integer ``epoch`` and numbers (or nothing) in its other columns.
    """
    path = Path(path)
    if not path.exists():
        return []
    try:
        with open(path, newline="", encoding="utf-8") as f:
            reader = csv.DictReader(f)
            rows = list(reader)
            columns = list(reader.fieldnames or [])
    except (UnicodeDecodeError, csv.Error, OSError) as exc:
        raise DataError(f"{path}: not a training log ({exc})") from exc
    if "epoch" not in columns:
        raise DataError(f"{path}: not a training log (no 'epoch' column; columns {columns[:5]})")
    for number, row in enumerate(rows, start=2):  # line 1 is the header
        if None in row or any(value is None for value in row.values()):
            raise DataError(f"{path}: line {number} does not have the header's {len(columns)} columns")
        if not row["epoch"].isdigit():
            raise DataError(f"{path}: line {number}: 'epoch' is {row['epoch']!r}, expected an integer")
        for column, value in row.items():
            if value and not _is_number(value):
                raise DataError(f"{path}: line {number}: column {column!r} is {value!r}, expected a number")
    return rows


def _is_number(text: str) -> bool:
    """Whether ``text`` is a number as the log writes them (``nan`` and ``inf`` included)."""
    try:
        float(text)
    except ValueError:
        return False
    return True
