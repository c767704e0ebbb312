"""Reading weights and checkpoints with ``torch.load(weights_only=True)``, refusals in our words.

Why: torch's own refusal of a file that holds other Python objects than tensors ends with the advice
to retry with ``weights_only=False``, which would run whatever code the file carries; the CLI must
not pass that advice on. :func:`load_error` turns any load failure into one line naming the file and
what is wrong with it (refused object, truncated or corrupt), and :func:`load_weights_only` raises it
as a :class:`~trajbackdoor.core.errors.ModelError`.
"""

from __future__ import annotations

import pickle
import re
import zipfile
from pathlib import Path
from typing import Any

import torch

from trajbackdoor.core.errors import ModelError

#: torch's message names the refused global after this, up to the advice that follows it
_REFUSED = re.compile(r"WeightsUnpickler error:\s*(.*?)(?:\.\s*Please use|\n|$)", re.S)


def load_error(file: str | Path, exc: BaseException, what: str = "checkpoint") -> str:
    """One line for a failed ``torch.load`` of ``file``: refused content, or truncated/corrupt, no advice."""
    text = str(exc)
    if Path(file).is_file() and not zipfile.is_zipfile(file):  # torch.save writes a zip archive: garbage is not one
        return f"{file}: truncated or corrupt {what} (not a torch checkpoint archive)"
    refused = _REFUSED.search(text)
    if refused or "weights_only" in text:
        detail = " ".join(refused.group(1).split()) if refused else type(exc).__name__
        return (
            f"{file}: refused: the {what} holds Python objects other than tensors ({detail}); trajbackdoor "
            "loads weights only and never runs code from a file"
        )
    if isinstance(exc, pickle.UnpicklingError | EOFError | RuntimeError | ValueError | OSError):
        first = " ".join(text.split())[:200] or type(exc).__name__
        return f"{file}: truncated or corrupt {what} ({first})"
    return f"{file}: unreadable {what} ({type(exc).__name__})"


def load_weights_only(file: str | Path, what: str = "checkpoint", mmap: bool = False) -> Any:
    """``torch.load(file, map_location="cpu", weights_only=True)``; any failure a :class:`ModelError` (one line)."""
    try:
        return torch.load(file, map_location="cpu", weights_only=True, mmap=mmap)
    except Exception as exc:  # torch raises RuntimeError, UnpicklingError, EOFError, ... on corrupt files
        raise ModelError(load_error(file, exc, what)) from exc
