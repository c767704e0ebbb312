"""trajbackdoor: backdoor attacks on trajectory prediction and defenses against them.

The short way through the pipeline is re-exported here from :mod:`trajbackdoor.api` (``simulate``,
``poison``, ``train``, ``evaluate``, ``evaluate_backdoor``, ``defend``) and loaded on first use, so
that ``import trajbackdoor`` (and the command line's start) stays cheap.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

if TYPE_CHECKING:
    from pathlib import Path

    from trajbackdoor.api import defend, evaluate, evaluate_backdoor, poison, simulate, train
    from trajbackdoor.data.dataset import Dataset

_API = ("defend", "evaluate", "evaluate_backdoor", "poison", "simulate", "train")


def load_dataset(path: str | Path) -> Dataset:
    """Open a dataset directory (clean or poisoned); see :func:`trajbackdoor.data.dataset.load_dataset`."""
    from trajbackdoor.data.dataset import load_dataset as _load

    return _load(path)


def __getattr__(name: str) -> Any:
    if name in _API:
        import importlib

        return getattr(importlib.import_module("trajbackdoor.api"), name)
    raise AttributeError(f"module 'trajbackdoor' has no attribute {name!r}")


__all__ = ["__version__", "defend", "evaluate", "evaluate_backdoor", "load_dataset", "poison", "simulate", "train"]
