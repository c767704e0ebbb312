"""trajbackdoor: backdoor attacks on trajectory prediction and defenses against them."""

from __future__ import annotations

from typing import TYPE_CHECKING

__version__ = "0.1.0"

if TYPE_CHECKING:
    from trajbackdoor.data.dataset import Dataset


def load_dataset(path: str) -> Dataset:
    """Open a dataset directory (clean or poisoned); see :func:`trajbackdoor.data.dataset.load_dataset`."""
    from trajbackdoor.data.dataset import load_dataset as _load

    return _load(path)


__all__ = ["__version__", "load_dataset"]
