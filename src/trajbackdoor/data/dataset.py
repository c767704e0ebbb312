"""The on-disk dataset: fixed-shape, target-centric samples, memory-mapped, with poison overlays.

Layout of a clean dataset directory::

    dataset.json          format version, shapes, dt, source, build config, skip counts, code version
    meta.parquet          one row per sample: sample_id, scene_id, target_id, map_id, t0,
                          origin_x, origin_y, origin_yaw, split (+ source-specific columns)
    arrays/<name>.npy     one array per field, first axis = sample (see ARRAY_SPECS)
    maps/<map_id>.npz     each map once, global coordinates (see trajbackdoor.data.maps)

A poisoned dataset is a directory with ``dataset.json`` (kind "overlay", the path of its base),
``overlay/rows.npy`` (the changed sample indices, sorted), ``overlay/<name>.npy`` (the changed rows
of the arrays it touches), ``manifest.parquet`` and optional extra files (``extras/``). Its
:class:`Dataset` shows the base with the changed rows replaced; the base is never written to.

Every directory is written under a temporary name and renamed when complete.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from numpy.typing import DTypeLike, NDArray

from trajbackdoor.core.errors import DataError
from trajbackdoor.core.io import _temporary_sibling, atomic_directory, check_output_free, code_version, write_json
from trajbackdoor.data.maps import RoadMap

FORMAT_VERSION = 1
SPLITS = ("train", "val", "test")
#: An overlay extra: dataset rows a defense removed; they belong to :data:`REMOVED_SPLIT`, no split of SPLITS.
REMOVED_ROWS = "removed_rows"
REMOVED_SPLIT = "removed"

#: Agent types stored in ``agent_type``; padding slots hold -1.
AGENT_TYPES = {"vehicle": 0, "pedestrian": 1, "cyclist": 2, "other": 3}
AGENT_PADDING = -1

META_COLUMNS = (
    "sample_id",
    "scene_id",
    "target_id",
    "map_id",
    "t0",
    "origin_x",
    "origin_y",
    "origin_yaw",
    "split",
)


@dataclass(frozen=True)
class SampleConfig:
    """Shapes and sampling of a dataset: what every source builds to."""

    dt_s: float = 0.5
    history_frames: int = 5  # index history_frames - 1 = the present
    future_frames: int = 12
    max_agents: int = 8  # slot 0 = the target, then neighbours nearest at the present first
    max_lanes: int = 64
    lane_points: int = 20
    lane_spacing_m: float = 2.0
    neighbour_radius_m: float = 60.0

    @classmethod
    def paper(cls) -> SampleConfig:
        """The paper's configuration: 100 lane segments of 40 points."""
        return cls(max_lanes=100, lane_points=40)


def array_specs(config: SampleConfig) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
    """Per-sample shape and dtype of every stored array (the first, sample axis omitted)."""
    a, h, t = config.max_agents, config.history_frames, config.future_frames
    lanes, points = config.max_lanes, config.lane_points
    f32, b = np.dtype(np.float32), np.dtype(bool)
    return {
        "hist_xy": ((a, h, 2), f32),  # metres, target frame
        "hist_valid": ((a, h), b),
        "hist_yaw": ((a, h), f32),  # rad, target frame
        "fut_xy": ((a, t, 2), f32),
        "fut_valid": ((a, t), b),
        "fut_yaw": ((a, t), f32),
        "agent_type": ((a,), np.dtype(np.int8)),
        "agent_size": ((a, 2), f32),  # length, width in metres
        "lane_xy": ((lanes, points, 2), f32),  # centreline points in driving order
        "lane_valid": ((lanes, points), b),
    }


def empty_arrays(config: SampleConfig, n: int) -> dict[str, NDArray]:
    """Arrays for ``n`` samples filled with padding (zeros, False, agent_type -1)."""
    out = {name: np.zeros((n, *shape), dtype=dtype) for name, (shape, dtype) in array_specs(config).items()}
    out["agent_type"][:] = AGENT_PADDING
    return out


# ---------------------------------------------------------------------------------------- writing


class DatasetWriter:
    """Stream samples into a new dataset directory; nothing appears at ``path`` until :meth:`close`.

    Use as a context manager: on an exception the temporary directory is removed.
    """

    def __init__(self, path: str | Path, config: SampleConfig, source: Mapping[str, Any]):
        self.path = check_output_free(path)
        self.config = config
        self.source = dict(source)
        self._tmp = _temporary_sibling(self.path)
        if self._tmp.exists():
            shutil.rmtree(self._tmp)
        (self._tmp / "parts").mkdir(parents=True)
        (self._tmp / "maps").mkdir()
        self._n_parts = 0
        self._n_samples = 0
        self._meta_parts: list[pd.DataFrame] = []
        self._maps: set[str] = set()
        self.skipped: dict[str, int] = {}

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(self, exc_type: object, exc: object, tb: object) -> None:
        if exc_type is not None:
            shutil.rmtree(self._tmp, ignore_errors=True)

    def add_map(self, road_map: RoadMap) -> None:
        if road_map.map_id in self._maps:
            return
        road_map.save(self._tmp / "maps" / f"{_safe_name(road_map.map_id)}.npz")
        self._maps.add(road_map.map_id)

    def count_skip(self, reason: str, count: int = 1) -> None:
        if count:
            self.skipped[reason] = self.skipped.get(reason, 0) + count

    def add(self, arrays: Mapping[str, NDArray], meta: pd.DataFrame) -> None:
        """Append a chunk of samples (arrays with the spec's shapes, and their metadata rows)."""
        n = len(meta)
        if n == 0:
            return
        specs = array_specs(self.config)
        for name, (shape, _dtype) in specs.items():
            if name not in arrays:
                raise DataError(f"{self.path}: chunk lacks array {name!r}")
            if arrays[name].shape != (n, *shape):
                raise DataError(f"{self.path}: array {name!r} has shape {arrays[name].shape}, expected {(n, *shape)}")
        for column in META_COLUMNS:
            if column not in meta.columns:
                raise DataError(f"{self.path}: chunk metadata lacks column {column!r}")
        bad_split = set(meta["split"]) - set(SPLITS)
        if bad_split:
            raise DataError(f"{self.path}: unknown split {sorted(bad_split)[0]!r}; use one of {SPLITS}")
        missing_maps = set(meta["map_id"]) - self._maps
        if missing_maps:
            raise DataError(f"{self.path}: samples refer to map {sorted(missing_maps)[0]!r} not added")
        for name, (_, dtype) in specs.items():
            np.save(self._tmp / "parts" / f"{name}.{self._n_parts:06d}.npy", np.asarray(arrays[name], dtype=dtype))
        self._meta_parts.append(meta.reset_index(drop=True))
        self._n_parts += 1
        self._n_samples += n

    def close(self) -> Path:
        """Concatenate the chunks, write metadata and ``dataset.json``, and rename into place."""
        specs = array_specs(self.config)
        arrays_dir = self._tmp / "arrays"
        arrays_dir.mkdir()
        for name, (shape, dtype) in specs.items():
            out = np.lib.format.open_memmap(
                arrays_dir / f"{name}.npy", mode="w+", dtype=dtype, shape=(self._n_samples, *shape)
            )
            row = 0
            for part in range(self._n_parts):
                part_path = self._tmp / "parts" / f"{name}.{part:06d}.npy"
                chunk = np.load(part_path)
                out[row : row + len(chunk)] = chunk
                row += len(chunk)
                part_path.unlink()
            out.flush()
            del out
        shutil.rmtree(self._tmp / "parts")
        meta = (
            pd.concat(self._meta_parts, ignore_index=True)
            if self._meta_parts
            else pd.DataFrame({c: pd.Series(dtype=object) for c in META_COLUMNS})
        )
        if meta["sample_id"].duplicated().any():
            duplicate = meta.loc[meta["sample_id"].duplicated(), "sample_id"].iloc[0]
            raise DataError(f"{self.path}: duplicate sample_id {duplicate!r}")
        meta.to_parquet(self._tmp / "meta.parquet", index=False)
        info = {
            "format_version": FORMAT_VERSION,
            "kind": "clean",
            "config": asdict(self.config),
            "n_samples": self._n_samples,
            "splits": {s: int((meta["split"] == s).sum()) for s in SPLITS},
            "maps": sorted(self._maps),
            "skipped": dict(sorted(self.skipped.items())),
            "source": self.source,
            "code_version": code_version(),
        }
        write_json(self._tmp / "dataset.json", info)
        os.replace(self._tmp, self.path)
        return self.path


def _safe_name(map_id: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in map_id)


def write_overlay(
    base: Dataset,
    path: str | Path,
    rows: NDArray[np.integer],
    arrays: Mapping[str, NDArray],
    manifest: pd.DataFrame,
    info: Mapping[str, Any],
    extras: Mapping[str, NDArray] | None = None,
) -> Path:
    """Write a poison overlay on ``base``: replaced ``rows`` of some arrays, a manifest, extras.

    ``arrays[name]`` holds the new content of ``rows`` (same order). ``extras`` are small arrays
    stored beside (e.g. the mined DAD speed profile). The base is not touched.
    """
    path = check_output_free(path)
    rows = np.asarray(rows, dtype=np.int64)
    order = np.argsort(rows, kind="stable")
    rows_sorted = rows[order]
    if len(np.unique(rows_sorted)) != len(rows_sorted):
        raise DataError(f"{path}: overlay rows are not unique")
    if len(rows_sorted) and (rows_sorted[0] < 0 or rows_sorted[-1] >= len(base)):
        raise DataError(f"{path}: overlay row out of range for {len(base)} samples")
    with atomic_directory(path) as tmp:
        (tmp / "overlay").mkdir()
        np.save(tmp / "overlay" / "rows.npy", rows_sorted)
        specs = base.specs
        for name, values in arrays.items():
            if name not in specs:
                raise DataError(f"{path}: overlay array {name!r} is not a dataset array")
            shape, dtype = specs[name]
            if values.shape != (len(rows), *shape):
                raise DataError(f"{path}: overlay array {name!r} has shape {values.shape}")
            np.save(tmp / "overlay" / f"{name}.npy", np.asarray(values, dtype=dtype)[order])
        manifest.reset_index(drop=True).to_parquet(tmp / "manifest.parquet", index=False)
        if extras:
            (tmp / "extras").mkdir()
            for name, value in extras.items():
                np.save(tmp / "extras" / f"{name}.npy", np.asarray(value))
        payload = {
            **info,
            "format_version": FORMAT_VERSION,
            "kind": "overlay",
            "base": str(Path(base.path).resolve()),
            "base_n_samples": len(base),
            "base_fingerprint": base.fingerprint,
            "n_overlay_rows": len(rows_sorted),
            "code_version": code_version(),
        }
        write_json(tmp / "dataset.json", payload)
    return path


# ---------------------------------------------------------------------------------------- reading


class OverlaidArray(np.lib.mixins.NDArrayOperatorsMixin):
    """A read-only array view: a memory-mapped base with some rows (first axis) replaced.

    Indexing follows NumPy's rules for every form (ints, negative ints, slices, ``...``, ``None``,
    boolean masks over one or several axes, fancy indices on any axes) and only reads the base
    rows the key selects. Arithmetic, ufuncs and the common ndarray methods (``mean``, ``sum``,
    ``astype``, ...) act on the materialised array. The result is always a NumPy array (a copy).
    """

    #: ndarray methods and attributes served from the materialised array
    _ARRAY_ATTRIBUTES = frozenset(
        "all any argmax argmin astype clip copy cumsum max mean min nonzero prod ravel reshape round "
        "std sum T tolist transpose var size nbytes itemsize flat".split()
    )

    def __init__(self, base: NDArray, rows: NDArray[np.int64], values: NDArray):
        self.base = base
        self.rows = rows
        self.values = values

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(self.base.shape)

    @property
    def dtype(self) -> np.dtype:
        return self.base.dtype

    @property
    def ndim(self) -> int:
        return self.base.ndim

    def __len__(self) -> int:
        return len(self.base)

    def __repr__(self) -> str:
        return f"OverlaidArray(shape={self.shape}, dtype={self.dtype}, {len(self.rows)} rows replaced)"

    def _rows(self, index: NDArray[np.int64]) -> NDArray:
        """Base rows ``index`` (non-negative, in range) with the overlay applied."""
        out = np.array(self.base[index])
        if len(self.rows) and len(index):
            pos = np.minimum(np.searchsorted(self.rows, index), len(self.rows) - 1)
            hit = self.rows[pos] == index
            out[hit] = self.values[pos[hit]]
        return out

    def __getitem__(self, key: Any) -> NDArray:
        parts = list(key) if isinstance(key, tuple) else [key]
        if sum(p is Ellipsis for p in parts) > 1:
            raise IndexError("an index can only have a single ellipsis ('...')")
        # the sample axis is the first part that consumes an axis (``None`` adds one)
        first = next((i for i, p in enumerate(parts) if p is not None), None)
        if first is None or parts[first] is Ellipsis:
            # the sample axis lies under '...' (or is not indexed): all rows, NumPy does the rest
            return self._rows(np.arange(len(self.base)))[tuple(parts)]
        sample_key = parts[first]
        if isinstance(sample_key, np.ndarray | list) and np.asarray(sample_key).dtype == bool:
            mask = np.asarray(sample_key)
            if mask.ndim and mask.shape != self.shape[: mask.ndim]:
                raise IndexError(f"boolean index of shape {mask.shape} does not match array shape {self.shape}")
            if mask.ndim > 1:  # a mask over several axes is the index arrays of its True cells
                parts[first : first + 1] = list(np.nonzero(mask))
                sample_key = parts[first]
        selected = np.arange(len(self.base))[sample_key]  # normalises negatives, raises IndexError
        if np.ndim(selected) == 0:
            block = self._rows(np.atleast_1d(selected))
            parts[first] = 0
        elif isinstance(sample_key, slice):
            block = self._rows(np.asarray(selected, dtype=np.int64))
            parts[first] = slice(None)
        else:  # fancy or 1-d boolean: read each needed row once, index the block by position
            unique, inverse = np.unique(selected, return_inverse=True)
            block = self._rows(unique.astype(np.int64))
            parts[first] = inverse.reshape(np.shape(selected))
        return block[tuple(parts)]

    def __array__(self, dtype: DTypeLike | None = None, copy: bool | None = None) -> NDArray:
        out = self._rows(np.arange(len(self.base)))
        return out if dtype is None else out.astype(dtype)

    def __array_ufunc__(self, ufunc: np.ufunc, method: str, *inputs: Any, **kwargs: Any) -> Any:
        plain = [np.asarray(x) if isinstance(x, OverlaidArray) else x for x in inputs]
        return getattr(ufunc, method)(*plain, **kwargs)

    def __iter__(self) -> Iterator[NDArray]:
        return iter(np.asarray(self))

    def __getattr__(self, name: str) -> Any:
        if name in OverlaidArray._ARRAY_ATTRIBUTES:
            return getattr(np.asarray(self), name)
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")


class Dataset:
    """A dataset directory opened for reading (use :func:`load_dataset`)."""

    def __init__(
        self,
        path: Path,
        info: dict[str, Any],
        arrays: Mapping[str, Any],
        meta: pd.DataFrame,
        manifest: pd.DataFrame | None = None,
        base: Dataset | None = None,
        extras: Mapping[str, NDArray] | None = None,
    ):
        self.path = path
        self.info = info
        self.arrays: Mapping[str, Any] = arrays
        self.meta = meta
        self.manifest = manifest
        self.base = base
        self.extras: Mapping[str, NDArray] = extras or {}
        self._maps: dict[str, RoadMap] = {}
        self._fingerprint: dict[str, str] | None = None

    def __len__(self) -> int:
        return len(self.meta)

    def __repr__(self) -> str:
        return f"Dataset({str(self.path)!r}, n={len(self)}, kind={self.info.get('kind')!r})"

    @property
    def config(self) -> SampleConfig:
        info = self.base.info if self.base is not None else self.info
        return SampleConfig(**info["config"])

    @property
    def specs(self) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
        return array_specs(self.config)

    @property
    def fingerprint(self) -> dict[str, str]:
        """The dataset's identity by content, cheap to compute at open (see :func:`dataset_fingerprint`)."""
        if self._fingerprint is None:
            self._fingerprint = dataset_fingerprint(self)
        return self._fingerprint

    @property
    def clean(self) -> Dataset:
        """The clean dataset underneath (itself, when not an overlay)."""
        return self.base if self.base is not None else self

    def split_indices(self, split: str) -> NDArray[np.int64]:
        """Indices of the samples of ``split`` (train, val or test)."""
        if split not in SPLITS:
            raise DataError(f"{self.path}: unknown split {split!r}; use one of {SPLITS}")
        return np.flatnonzero(self.meta["split"].to_numpy() == split).astype(np.int64)

    def take(
        self, indices: NDArray[np.integer] | Sequence[int], names: Sequence[str] | None = None
    ) -> dict[str, NDArray]:
        """Materialise the given samples as NumPy arrays (the overlay applied)."""
        indices = np.asarray(indices, dtype=np.int64)
        names = list(names) if names is not None else list(self.arrays)
        return {name: np.asarray(self.arrays[name][indices]) for name in names}

    def map_ids(self) -> list[str]:
        return list((self.base.info if self.base is not None else self.info)["maps"])

    def road_map(self, map_id: str) -> RoadMap:
        """The map ``map_id`` (loaded once, cached)."""
        root = self.clean.path
        if map_id not in self._maps:
            path = root / "maps" / f"{_safe_name(map_id)}.npz"
            if not path.exists():
                raise DataError(f"{root}: no map file for map_id {map_id!r} ({path.name})")
            self._maps[map_id] = RoadMap.load(path)
        return self._maps[map_id]

    def iter_maps(self, indices: NDArray[np.integer] | None = None) -> Iterator[tuple[RoadMap, NDArray[np.int64]]]:
        """Group samples by map: yields (map, sample indices on it)."""
        indices = np.arange(len(self)) if indices is None else np.asarray(indices, dtype=np.int64)
        map_of = self.meta["map_id"].to_numpy()[indices]
        for map_id in pd.unique(map_of):
            yield self.road_map(str(map_id)), indices[map_of == map_id]


def load_dataset(path: str | Path, _chain: tuple[Path, ...] = ()) -> Dataset:
    """Open a dataset directory (clean or poisoned) with memory-mapped arrays.

    Raises :class:`DataError` naming the file and field when something is missing or inconsistent,
    and when a poisoned dataset's base is not the dataset it was made on (:data:`FINGERPRINT_FIELD`).
    """
    path = Path(path)
    info = _read_info(path)
    if info.get("kind") == "overlay":
        if not isinstance(info.get("base"), str) or not info["base"]:
            raise DataError(f"{path / 'dataset.json'}: field 'base' is {info.get('base')!r}, expected a path")
        chain = (*_chain, path.resolve())
        if Path(info["base"]).resolve() in chain:
            loop = " -> ".join(str(p) for p in (*chain, Path(info["base"]).resolve()))
            raise DataError(f"{path / 'dataset.json'}: field 'base' makes a loop of overlays ({loop})")
        try:
            base = load_dataset(info["base"], chain)
        except DataError as exc:
            raise DataError(
                f"{path}: poisoned dataset whose clean base {info['base']} cannot be opened ({exc}); move the "
                f'clean dataset back there, or set "base" in {path / "dataset.json"} to where it is now'
            ) from exc
        if len(base) != info.get("base_n_samples"):
            raise DataError(
                f"{path}: base {info['base']} has {len(base)} samples, overlay expects {info.get('base_n_samples')}"
            )
        _check_base_fingerprint(path, info, base)
        rows = _load_npy(path / "overlay" / "rows.npy", mmap=False)
        arrays: dict[str, Any] = dict(base.arrays)
        for name in base.specs:
            file = path / "overlay" / f"{name}.npy"
            if file.exists():
                values = _load_npy(file, mmap=False)
                if values.shape != (len(rows), *base.arrays[name].shape[1:]):
                    raise DataError(f"{file}: shape {values.shape} does not fit {len(rows)} overlay rows")
                arrays[name] = OverlaidArray(base.arrays[name], rows, values)
        manifest = _read_parquet(path / "manifest.parquet")
        extras = {}
        if (path / "extras").is_dir():
            extras = {f.stem: _load_npy(f, mmap=False) for f in sorted((path / "extras").glob("*.npy"))}
        meta = base.meta
        if REMOVED_ROWS in extras:  # a defense's removal (defenses.retrain): these rows leave their split
            split = meta["split"].to_numpy(dtype=object, copy=True)
            split[np.asarray(extras[REMOVED_ROWS], dtype=np.int64)] = REMOVED_SPLIT
            meta = meta.assign(split=split)
        return Dataset(path, info, arrays, meta, manifest=manifest, base=base, extras=extras)
    config = SampleConfig(**info["config"])
    meta = _read_parquet(path / "meta.parquet")
    for column in META_COLUMNS:
        if column not in meta.columns:
            raise DataError(f"{path / 'meta.parquet'}: missing column {column!r}")
    arrays = {}
    for name, (shape, dtype) in array_specs(config).items():
        file = path / "arrays" / f"{name}.npy"
        array = _load_npy(file, mmap=True)
        if array.shape != (len(meta), *shape) or array.dtype != dtype:
            raise DataError(f"{file}: shape {array.shape} dtype {array.dtype}, expected {(len(meta), *shape)} {dtype}")
        arrays[name] = array
    return Dataset(path, info, arrays, meta)


#: The overlay field recording its base's :func:`dataset_fingerprint` (absent in overlays written before it).
FINGERPRINT_FIELD = "base_fingerprint"


def dataset_fingerprint(dataset: Dataset) -> dict[str, str]:
    """A dataset's identity by content: a hash of its sample ids (in row order) and one of its arrays' headers.

    Why: an overlay replaces rows *by index*, so it must be applied to the very base it was made on;
    a base with the same number of samples but other or reordered ones would silently mix. The sample ids
    and the ``.npy`` headers (shape, dtype, order) are read at open anyway, so the check costs nothing
    that scales with the data. An overlay's own identity adds its rows and replaced arrays to its base's.
    """
    ids = hashlib.sha256()
    for sample_id in dataset.meta["sample_id"].astype(str):
        ids.update(sample_id.encode())
        ids.update(b"\0")
    headers = hashlib.sha256()
    if dataset.base is None:
        files = [dataset.path / "arrays" / f"{name}.npy" for name in dataset.specs]
    else:
        headers.update(json.dumps(dataset.base.fingerprint, sort_keys=True).encode())
        rows = dataset.path / "overlay" / "rows.npy"
        try:
            headers.update(rows.read_bytes())
        except OSError as exc:
            raise DataError(f"{rows}: unreadable ({exc.strerror})") from exc
        files = sorted((dataset.path / "overlay").glob("*.npy"))
    for file in files:
        headers.update(file.name.encode())
        headers.update(_npy_header(file))
    return {"sample_ids_sha256": ids.hexdigest()[:16], "array_headers_sha256": headers.hexdigest()[:16]}


def _npy_header(file: Path) -> bytes:
    """The magic string and header of a ``.npy`` file (shape, dtype, order), not its data."""
    try:
        with open(file, "rb") as f:
            major, _ = np.lib.format.read_magic(f)
            if major == 1:
                np.lib.format.read_array_header_1_0(f)
            else:
                np.lib.format.read_array_header_2_0(f)
            size = f.tell()
            f.seek(0)
            return f.read(size)
    except (OSError, ValueError, EOFError) as exc:
        raise DataError(f"{file}: corrupt or truncated array file ({exc})") from exc


def _check_base_fingerprint(path: Path, info: Mapping[str, Any], base: Dataset) -> None:
    recorded = info.get(FINGERPRINT_FIELD)
    if recorded is None:  # an overlay written before fingerprints: only its sample count was checked
        return
    if not isinstance(recorded, dict):
        raise DataError(f"{path / 'dataset.json'}: field {FINGERPRINT_FIELD!r} is {recorded!r}, expected an object")
    actual = base.fingerprint
    if recorded != actual:
        what = (
            "sample ids (other or reordered samples)"
            if recorded.get("sample_ids_sha256") != actual["sample_ids_sha256"]
            else "array headers (shapes or dtypes)"
        )
        raise DataError(
            f"{path}: made on a base with fingerprint {_short(recorded)}, but its base {base.path} has "
            f'{_short(actual)}: the {what} differ; point "base" in {path / "dataset.json"} at the dataset it was '
            "made on"
        )


def _short(fingerprint: Mapping[str, Any]) -> str:
    return f"ids {fingerprint.get('sample_ids_sha256')} / arrays {fingerprint.get('array_headers_sha256')}"


def _read_info(path: Path) -> dict[str, Any]:
    file = path / "dataset.json"
    if not path.is_dir():
        raise DataError(f"{path}: not a dataset directory")
    if not file.exists():
        raise DataError(f"{file}: missing (not a trajbackdoor dataset)")
    try:
        info = json.loads(file.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DataError(f"{file}: not valid JSON ({exc})") from exc
    if not isinstance(info, dict):
        raise DataError(f"{file}: expected a JSON object")
    version = info.get("format_version")
    if version != FORMAT_VERSION:
        raise DataError(f"{file}: field 'format_version' is {version!r}, this code reads {FORMAT_VERSION}")
    if info.get("kind") == "clean" and "config" not in info:
        raise DataError(f"{file}: missing field 'config'")
    if info.get("kind") not in ("clean", "overlay"):
        raise DataError(f"{file}: field 'kind' is {info.get('kind')!r}, expected 'clean' or 'overlay'")
    return info


def _load_npy(file: Path, mmap: bool) -> NDArray:
    if not file.exists():
        raise DataError(f"{file}: missing")
    try:
        return np.load(file, mmap_mode="r" if mmap else None, allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise DataError(f"{file}: corrupt or truncated array file ({exc})") from exc


def _read_parquet(file: Path) -> pd.DataFrame:
    if not file.exists():
        raise DataError(f"{file}: missing")
    try:
        return pd.read_parquet(file)
    except Exception as exc:  # pyarrow raises several types for corrupt files
        raise DataError(f"{file}: corrupt or unreadable table ({exc})") from exc
