"""The interface of data-side defenses: a dataset (and, where needed, a trained run) in, a report out.

A data-side defense looks at the training data of a possibly poisoned dataset and returns a
:class:`DefenseReport`: one suspicion score per sample it examined (higher = more suspicious), the
samples it flags, a summary of scalar findings, and any further tables (e.g. one row per k for
clustering). It never reads the attack's manifest to decide anything: the manifest is handed over
only so the defense can *report* figures that need it (e.g. the off-road share of poisoned rows, or
the paper's inspection budget, which assumes the defender knows which clusters hold TARs). Scoring a
report against the truth is the job of :mod:`trajbackdoor.defenses.evaluator`, the same for every
defense.

A defense is generic in its options: ``class XDefense(Defense[XOptions])`` types ``self.options`` as
``XOptions`` and sets ``XDefense.Options`` (what ``--option KEY=VALUE`` is parsed into) from the
same parameter, so the two cannot disagree. Defenses are registered by name in :data:`DEFENSES` with
:func:`register_defense`. Every module of the :mod:`trajbackdoor.defenses` package is imported by
:func:`load_defenses`, so adding a defense touches one file: write the module, decorate the class.
"""

from __future__ import annotations

import importlib
import json
import pkgutil
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Generic, TypeVar, cast, get_args, get_origin

import numpy as np
import pandas as pd
import pydantic
from numpy.typing import NDArray

from trajbackdoor.core.errors import ConfigError, DataError
from trajbackdoor.core.io import write_json
from trajbackdoor.data.dataset import Dataset

REPORT_FORMAT_VERSION = 1


@dataclass
class DefenseInputs:
    """What a data-side defense may look at.

    ``manifest`` is the attack record (``dataset.manifest`` for a poisoned dataset, ``None`` for a
    clean one); defenses use it only for reporting, never for scoring or flagging. ``training_dir`` is
    where a defense that trains a model (masking) writes that run, and continues the run a killed
    attempt left there (a grid node's kept work directory); ``None``: a temporary folder.
    """

    dataset: Dataset
    split: str = "train"
    run_dir: Path | None = None
    manifest: pd.DataFrame | None = None
    training_dir: Path | None = None

    @classmethod
    def from_dataset(
        cls, dataset: Dataset, split: str = "train", run_dir: Path | None = None, training_dir: Path | None = None
    ) -> DefenseInputs:
        return cls(dataset=dataset, split=split, run_dir=run_dir, manifest=dataset.manifest, training_dir=training_dir)

    def rows(self) -> NDArray[np.int64]:
        """Dataset rows of the split the defense examines."""
        return self.dataset.split_indices(self.split)

    def poisoned_rows(self) -> NDArray[np.int64]:
        """Dataset rows the manifest records as poisoned (empty for a clean dataset)."""
        return poisoned_rows(self.manifest)


def poisoned_rows(manifest: pd.DataFrame | None) -> NDArray[np.int64]:
    """Sorted unique dataset rows of a manifest (its ``row`` column); empty when there is none."""
    if manifest is None or len(manifest) == 0:
        return np.zeros(0, dtype=np.int64)
    if "row" not in manifest.columns:
        raise DataError(f"manifest lacks column 'row' (has {sorted(manifest.columns)})")
    return np.unique(manifest["row"].to_numpy(dtype=np.int64))


@dataclass
class DefenseReport:
    """What a data-side defense found, keyed by dataset row and sample id.

    ``scores`` are suspicion scores (higher = more suspicious, NaN = the defense could not judge the
    sample); ``flagged`` the samples the defense calls poisoned. ``summary`` holds JSON-able scalars
    and small lists; ``tables`` further tables (e.g. ``"budgets"``: one row per k), ``columns``
    further per-sample columns (same order as ``rows``).
    """

    defense: str
    split: str
    rows: NDArray[np.int64]
    sample_ids: NDArray[np.str_]
    scores: NDArray[np.float64]
    flagged: NDArray[np.bool_]
    summary: dict[str, Any] = field(default_factory=dict)
    options: dict[str, Any] = field(default_factory=dict)
    tables: dict[str, pd.DataFrame] = field(default_factory=dict)
    columns: dict[str, NDArray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        n = len(self.rows)
        for name in ("sample_ids", "scores", "flagged"):
            if len(getattr(self, name)) != n:
                raise ValueError(f"DefenseReport.{name} has {len(getattr(self, name))} entries for {n} rows")
        for name, column in self.columns.items():
            if len(column) != n:
                raise ValueError(f"DefenseReport column {name!r} has {len(column)} entries for {n} rows")

    def __len__(self) -> int:
        return len(self.rows)

    @property
    def n_flagged(self) -> int:
        return int(np.count_nonzero(self.flagged))

    def sample_table(self) -> pd.DataFrame:
        """One row per examined sample: row, sample_id, score, flagged, then the extra columns."""
        return pd.DataFrame(
            {
                "row": np.asarray(self.rows, dtype=np.int64),
                "sample_id": np.asarray(self.sample_ids, dtype=str),
                "score": np.asarray(self.scores, dtype=np.float64),
                "flagged": np.asarray(self.flagged, dtype=bool),
                **{name: np.asarray(values) for name, values in self.columns.items()},
            }
        )

    def to_json(self) -> dict[str, Any]:
        """The report without its per-sample table (which goes to ``samples.parquet``)."""
        return {
            "format_version": REPORT_FORMAT_VERSION,
            "defense": self.defense,
            "split": self.split,
            "n_samples": len(self),
            "n_flagged": self.n_flagged,
            "options": self.options,
            "summary": self.summary,
            "tables": {name: _records(table) for name, table in self.tables.items()},
        }

    def save(self, directory: Path, extra: Mapping[str, Any] | None = None) -> list[Path]:
        """Write ``report.json`` (+ ``extra`` keys) and ``samples.parquet`` into an existing directory."""
        payload = {**self.to_json(), **(extra or {})}
        write_json(directory / "report.json", payload)
        samples = directory / "samples.parquet"
        tmp = samples.with_name(samples.name + ".tmp")
        self.sample_table().to_parquet(tmp, index=False)
        tmp.replace(samples)
        return [directory / "report.json", samples]

    @classmethod
    def load(cls, directory: str | Path) -> DefenseReport:
        """Read a report written by :meth:`save`."""
        directory = Path(directory)
        file = directory / "report.json"
        try:
            payload = json.loads(file.read_text())
            table = pd.read_parquet(directory / "samples.parquet")
        except (OSError, json.JSONDecodeError) as exc:
            raise DataError(f"{directory}: cannot read defense report ({exc})") from exc
        if payload.get("format_version") != REPORT_FORMAT_VERSION:
            raise DataError(f"{file}: field 'format_version' is {payload.get('format_version')!r}")
        base = {"row", "sample_id", "score", "flagged"}
        return cls(
            defense=payload["defense"],
            split=payload["split"],
            rows=table["row"].to_numpy(dtype=np.int64),
            sample_ids=table["sample_id"].to_numpy(dtype=str),
            scores=table["score"].to_numpy(dtype=np.float64),
            flagged=table["flagged"].to_numpy(dtype=bool),
            summary=payload.get("summary", {}),
            options=payload.get("options", {}),
            tables={name: pd.DataFrame(records) for name, records in payload.get("tables", {}).items()},
            columns={c: table[c].to_numpy() for c in table.columns if c not in base},
        )


def _records(table: pd.DataFrame) -> list[dict[str, Any]]:
    out: list[dict[str, Any]] = json.loads(table.to_json(orient="records"))
    return out


#: What a defense does: flags training samples, flags (and mitigates) test inputs, repairs the model, or
#: changes the training (masking noise).
DEFENSE_KINDS = ("data-side", "test-time", "model-repair", "training-side")


class DefenseOptions(pydantic.BaseModel):
    """Options of a defense; subclasses add typed fields with defaults. Unknown names are refused."""

    model_config = pydantic.ConfigDict(extra="forbid", frozen=True)


#: The options type of a defense (``Defense[OptionsT]``).
OptionsT = TypeVar("OptionsT", bound=DefenseOptions)


class Defense(Generic[OptionsT]):
    """A defense. Subclasses set ``name`` and implement :meth:`run`; ``class X(Defense[XOptions])`` sets ``Options``.

    ``needs_run``: whether the defense needs a trained run directory (``--run``). ``kind``: one of
    :data:`DEFENSE_KINDS` (data-side: flags training samples; test-time: flags triggered inputs and
    mitigates their predictions; model repair: returns a changed model).
    """

    name: ClassVar[str] = ""
    needs_run: ClassVar[bool] = False
    kind: ClassVar[str] = "data-side"
    #: The options class, from the type parameter (a shared base generic in a bound type variable takes the bound).
    Options: ClassVar[type[DefenseOptions]] = DefenseOptions

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        declared = _declared_options(cls)
        if declared is None:
            return
        own = cls.__dict__.get("Options")
        if own is not None and own is not declared:
            raise TypeError(f"{cls.__name__}.Options is {own.__name__}, its type parameter {declared.__name__}")
        cls.Options = declared

    def __init__(self, options: OptionsT | None = None, **values: Any):
        if options is not None and values:
            raise ConfigError(f"defense {self.name!r}: give options or keyword values, not both")
        if options is not None and not isinstance(options, self.Options):
            raise ConfigError(
                f"defense {self.name!r}: options are {type(options).__name__}, expected {self.Options.__name__}"
            )
        # parse_options builds self.Options, which __init_subclass__ set from OptionsT
        self.options: OptionsT = (
            options if options is not None else cast(OptionsT, parse_options(self.Options, values, self.name))
        )

    def run(self, inputs: DefenseInputs) -> DefenseReport:
        raise NotImplementedError

    def trained_run(self, inputs: DefenseInputs) -> Path:
        """``inputs.run_dir``, the run a ``needs_run`` defense reads; a :class:`ConfigError` when there is none."""
        if inputs.run_dir is None:
            raise ConfigError(f"defense {self.name!r} needs a trained run (--run)")
        return inputs.run_dir

    def write_figures(self, report: DefenseReport, directory: Path) -> list[Path]:
        """Figures of a report (none by default); returns the files written."""
        return []

    @classmethod
    def description(cls) -> str:
        return (cls.__doc__ or "").strip().splitlines()[0] if cls.__doc__ else ""


def _declared_options(cls: type) -> type[DefenseOptions] | None:
    """The options class of ``class X(Defense[Y])`` (``Y``, or its bound where ``Y`` is a type variable)."""
    for base in cls.__dict__.get("__orig_bases__", ()):
        origin = get_origin(base)
        if not (isinstance(origin, type) and issubclass(origin, Defense)):
            continue
        (argument,) = get_args(base)
        if isinstance(argument, TypeVar):
            argument = argument.__bound__
        if isinstance(argument, type) and issubclass(argument, DefenseOptions):
            return argument
    return None


def parse_options(options_type: type[DefenseOptions], values: Mapping[str, Any], defense: str) -> DefenseOptions:
    """Validate option values (strings from the command line are converted); errors name the option."""
    try:
        return options_type(**dict(values))
    except pydantic.ValidationError as exc:
        error = exc.errors()[0]
        where = ".".join(str(part) for part in error.get("loc", ())) or "?"
        raise ConfigError(
            f"defense {defense!r}: option {where!r}: {error.get('msg')} (got {error.get('input')!r}); "
            f"options are {sorted(options_type.model_fields)}"
        ) from exc


def parse_option_pairs(pairs: Sequence[str]) -> dict[str, str]:
    """``["k_max=20", "seed=3"]`` -> ``{"k_max": "20", "seed": "3"}``; a pair without ``=`` is refused."""
    out: dict[str, str] = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"option {pair!r}: expected NAME=VALUE")
        out[key.strip()] = value.strip()
    return out


#: name -> defense class; filled by :func:`register_defense`, complete after :func:`load_defenses`.
DEFENSES: dict[str, type[Defense[Any]]] = {}

#: A defense class (what :func:`register_defense` hands back unchanged).
DefenseT = TypeVar("DefenseT", bound="type[Defense[Any]]")


def register_defense(name: str) -> Callable[[DefenseT], DefenseT]:
    def decorate(cls: DefenseT) -> DefenseT:
        if name in DEFENSES and DEFENSES[name] is not cls:
            raise ValueError(f"defense {name!r} registered twice ({DEFENSES[name].__name__}, {cls.__name__})")
        cls.name = name
        DEFENSES[name] = cls
        return cls

    return decorate


def load_defenses() -> dict[str, type[Defense[Any]]]:
    """Import the modules of :mod:`trajbackdoor.defenses` that register defenses; the registry.

    A module whose source never mentions ``register_defense`` (e.g. the training-side masking noise,
    which pulls in torch) is not imported, so listing defenses stays quick.
    """
    import trajbackdoor.defenses as package

    for info in pkgutil.iter_modules(package.__path__):
        if info.name.startswith("_"):
            continue
        source = Path(package.__path__[0]) / f"{info.name}.py"
        if source.is_file() and "register_defense" not in source.read_text(encoding="utf-8"):
            continue
        importlib.import_module(f"{package.__name__}.{info.name}")
    return DEFENSES


def get_defense_class(name: str) -> type[Defense[Any]]:
    """The registered class of defense ``name``; an unknown name raises :class:`ConfigError` listing the known."""
    registry = load_defenses()
    if name not in registry:
        raise ConfigError(f"unknown defense {name!r}; known: {', '.join(sorted(registry)) or 'none'}")
    return registry[name]


def get_defense(name: str, options: Mapping[str, Any] | None = None) -> Defense[Any]:
    """The defense ``name`` with ``options``; an unknown name raises :class:`ConfigError` listing the known."""
    registry = load_defenses()
    if name not in registry:
        raise ConfigError(f"unknown defense {name!r}; known: {', '.join(sorted(registry)) or 'none'}")
    return registry[name](**dict(options or {}))


def run_defense(
    name: str,
    dataset: Dataset,
    split: str = "train",
    run_dir: Path | None = None,
    options: Mapping[str, Any] | None = None,
) -> DefenseReport:
    """Run the defense ``name`` on ``dataset`` (its manifest handed over for reporting)."""
    defense = get_defense(name, options)
    if defense.needs_run and run_dir is None:
        raise ConfigError(f"defense {name!r} needs a trained run (--run)")
    return defense.run(DefenseInputs.from_dataset(dataset, split=split, run_dir=run_dir))
