"""The interface of data sources: recorded or simulated traffic in, a dataset folder and an :class:`ImportReport` out.

A source is a dataclass of its parameters (the input path, the split, ``strict``, ``limit``, a
progress callback, ...) with one method, :meth:`Source.write`: write the dataset to a new folder
through a :class:`~trajbackdoor.data.dataset.DatasetWriter` (which counts the skipped samples by
reason and records the samples per split) and return the source's own figures (files read, lanes
dropped, ...). :meth:`Source.import_to` runs it and returns the :class:`ImportReport` every source
shares. Sources are registered by name in :data:`SOURCES` with :func:`register_source`; every module
of :mod:`trajbackdoor.data.sources` is imported by :func:`load_sources`.
"""

from __future__ import annotations

import abc
import importlib
import json
import pkgutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar, TypeVar

from trajbackdoor.core.errors import ConfigError, DataError
from trajbackdoor.data.dataset import SPLITS


@dataclass
class ImportReport:
    """What an import wrote, the same for every source (what the import commands print).

    ``samples`` and ``skipped`` are the written dataset's own record (``dataset.json``): samples per
    split, every split named, in :data:`~trajbackdoor.data.dataset.SPLITS` order, and skips by reason.
    ``counts`` holds the source's figures beyond them, by name (e.g. ScenarioNet's ``n_files``,
    ``n_scenes``, ``dropped_lanes``); ``seconds`` the import's wall time.
    """

    source: str
    path: Path
    samples: dict[str, int]
    skipped: dict[str, int]
    seconds: float
    counts: dict[str, int] = field(default_factory=dict)

    @property
    def n_samples(self) -> int:
        """Samples written, all splits together."""
        return sum(self.samples.values())


class Source(abc.ABC):
    """A data source: subclass it (a dataclass of the source's parameters), implement :meth:`write`, register it."""

    name: ClassVar[str] = ""

    @abc.abstractmethod
    def write(self, out: Path) -> dict[str, int]:
        """Write the dataset to the new folder ``out`` and return the source's own counts.

        Refuse an existing ``out`` (:func:`~trajbackdoor.core.io.check_output_free`, after the checks of
        the source's own parameters) and write through a :class:`~trajbackdoor.data.dataset.DatasetWriter`:
        nothing appears at ``out`` unless the import completes. Count every skipped sample with its
        reason (``writer.count_skip``), or raise :class:`~trajbackdoor.core.errors.DataError` under ``strict``.
        """

    def import_to(self, out: str | Path) -> ImportReport:
        """Write the dataset to ``out`` (:meth:`write`); the report, timed, with the dataset's own record."""
        started = time.perf_counter()
        path = Path(out)
        counts = self.write(path)
        info_file = path / "dataset.json"
        try:
            info = json.loads(info_file.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise DataError(f"{info_file}: source {self.name!r} wrote no readable dataset record ({exc})") from exc
        return ImportReport(
            source=self.name,
            path=path,
            samples={split: int(info["splits"].get(split, 0)) for split in SPLITS},
            skipped={reason: int(n) for reason, n in info["skipped"].items()},
            seconds=time.perf_counter() - started,
            counts=dict(counts),
        )


#: name -> source class; filled by :func:`register_source`, complete after :func:`load_sources`.
SOURCES: dict[str, type[Source]] = {}

SourceT = TypeVar("SourceT", bound=type[Source])


def register_source(name: str) -> Callable[[SourceT], SourceT]:
    def decorate(cls: SourceT) -> SourceT:
        if name in SOURCES and SOURCES[name] is not cls:
            raise ValueError(f"source {name!r} registered twice ({SOURCES[name].__name__}, {cls.__name__})")
        cls.name = name
        SOURCES[name] = cls
        return cls

    return decorate


def load_sources() -> dict[str, type[Source]]:
    """Import every module of :mod:`trajbackdoor.data.sources` (each registers its source); the registry."""
    import trajbackdoor.data.sources as package

    for info in pkgutil.iter_modules(package.__path__):
        if not info.name.startswith("_") and info.name != "base":
            importlib.import_module(f"{package.__name__}.{info.name}")
    return SOURCES


def get_source(name: str) -> type[Source]:
    """The source class ``name``; an unknown name raises :class:`ConfigError` listing the known."""
    registry = load_sources()
    if name not in registry:
        raise ConfigError(f"unknown data source {name!r}; known: {', '.join(sorted(registry)) or 'none'}")
    return registry[name]
