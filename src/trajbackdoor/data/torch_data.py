"""From a dataset (memory-mapped, maybe overlaid) to torch batches, a whole batch at a time.

A batch is built by one vectorised :meth:`Dataset.take` over its indices (no per-sample Python
work): :class:`BatchSampler` yields index arrays, :class:`BatchedSamples` turns one into a
:class:`~trajbackdoor.models.base.Batch`, and the ``DataLoader`` runs with ``batch_size=None``.
Shuffling is a function of ``(seed, epoch)`` only, so a resumed run sees the same batches as an
uninterrupted one; with several processes each rank takes every ``world_size``-th batch.

Sources are either a :class:`~trajbackdoor.data.dataset.Dataset` or an in-memory mapping
``name -> array`` (e.g. a triggered copy of the test split).
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray

from trajbackdoor.core.errors import DataError
from trajbackdoor.data.batch import BATCH_ARRAYS, Batch
from trajbackdoor.data.dataset import Dataset

ArraySource = Dataset | Mapping[str, Any]

#: Arrays whose values must be finite (the masks and types are integers/booleans).
FLOAT_ARRAYS = ("hist_xy", "fut_xy", "lane_xy")


def source_length(source: ArraySource) -> int:
    if isinstance(source, Dataset):
        return len(source)
    return len(source["hist_xy"])


def take_arrays(source: ArraySource, indices: NDArray[np.integer]) -> dict[str, NDArray]:
    """The model's arrays for ``indices`` (sorted reads are fastest on memory maps)."""
    if isinstance(source, Dataset):
        return source.take(indices, BATCH_ARRAYS)
    missing = [name for name in BATCH_ARRAYS if name not in source]
    if missing:
        raise DataError(f"in-memory samples lack array {missing[0]!r} (need {', '.join(BATCH_ARRAYS)})")
    return {name: np.asarray(source[name][indices]) for name in BATCH_ARRAYS}


def check_finite(arrays: Mapping[str, NDArray], indices: NDArray[np.integer], where: str) -> None:
    """Refuse NaN or infinite coordinates with a message naming the array and the sample index."""
    for name in FLOAT_ARRAYS:
        values = arrays[name]
        bad = ~np.isfinite(values).reshape(len(values), -1).all(axis=1)
        if bad.any():
            first = int(np.asarray(indices)[np.argmax(bad)])
            raise DataError(
                f"{where}: array {name!r} has NaN or infinite values in {int(bad.sum())} sample(s), "
                f"first at sample index {first}"
            )


def describe(source: ArraySource) -> str:
    return str(source.path) if isinstance(source, Dataset) else "in-memory samples"


class BatchedSamples(torch.utils.data.Dataset[Batch]):
    """A torch dataset indexed by *arrays of sample indices*: ``samples[idx]`` is a whole :class:`Batch`."""

    def __init__(self, source: ArraySource):
        self.source = source
        self.where = describe(source)

    def __len__(self) -> int:
        return source_length(self.source)

    def __getitem__(self, indices: Any) -> Batch:
        indices = np.asarray(indices, dtype=np.int64)
        order = np.argsort(indices, kind="stable")
        arrays = take_arrays(self.source, indices[order])
        if not np.array_equal(order, np.arange(len(order))):
            inverse = np.empty_like(order)
            inverse[order] = np.arange(len(order))
            arrays = {name: value[inverse] for name, value in arrays.items()}
        check_finite(arrays, indices, self.where)
        return Batch.from_numpy(arrays)


class BatchSampler(torch.utils.data.Sampler[NDArray[np.int64]]):
    """Index arrays of ``batch_size`` samples; shuffled by ``(seed, epoch)`` when ``shuffle``.

    Lightning calls :meth:`set_epoch` before every epoch. ``rank``/``world_size`` shard the batches
    for multi-process training (each rank gets the same number of batches, the remainder dropped).
    ``every_sample`` (evaluation passes on several ranks) keeps every sample instead: each rank takes
    a contiguous share (sizes differ by at most one), cut into the same number of batches of at most
    ``batch_size``, so each rank makes the same number of steps and every sample is scored once.
    """

    def __init__(
        self,
        indices: NDArray[np.integer],
        batch_size: int,
        shuffle: bool,
        seed: int = 0,
        drop_last: bool = False,
        rank: int = 0,
        world_size: int = 1,
        every_sample: bool = False,
    ):
        if batch_size < 1:
            raise DataError(f"batch_size must be >= 1, got {batch_size}")
        if every_sample and world_size > len(indices):
            raise DataError(f"{len(indices)} samples cannot be shared by {world_size} processes: use fewer devices")
        self.indices = np.asarray(indices, dtype=np.int64)
        self.batch_size = batch_size
        self.shuffle = shuffle
        self.seed = seed
        self.drop_last = drop_last
        self.rank = rank
        self.world_size = world_size
        self.every_sample = every_sample
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def _all_batches(self) -> list[NDArray[np.int64]]:
        indices = self.indices
        if self.shuffle:
            generator = torch.Generator().manual_seed(self.seed * 1_000_003 + self.epoch)
            indices = indices[torch.randperm(len(indices), generator=generator).numpy()]
        if self.every_sample and self.world_size > 1:
            share = np.array_split(indices, self.world_size)[self.rank]
            return list(np.array_split(share, self._shared_batch_count()))
        n_full = len(indices) // self.batch_size
        stop = n_full * self.batch_size if self.drop_last else len(indices)
        batches = [indices[i : i + self.batch_size] for i in range(0, stop, self.batch_size)]
        if self.world_size > 1:  # equal counts per rank, the remainder dropped
            per_rank = len(batches) // self.world_size
            batches = batches[self.rank : per_rank * self.world_size : self.world_size]
        return batches

    def __iter__(self) -> Iterator[NDArray[np.int64]]:
        # a generator: the order is fixed at the first ``next``, after Lightning's ``set_epoch``
        # (the DataLoader creates its sampler iterator before that call)
        yield from self._all_batches()

    def _shared_batch_count(self) -> int:
        """Batches per rank with ``every_sample``: enough for the largest share."""
        largest_share = -(-len(self.indices) // self.world_size)
        return -(-largest_share // self.batch_size)

    def __len__(self) -> int:
        if self.every_sample and self.world_size > 1:
            return self._shared_batch_count()
        n = len(self.indices)
        count = n // self.batch_size if self.drop_last else -(-n // self.batch_size)
        return count // self.world_size if self.world_size > 1 else count


def _identity(batch: Any) -> Any:
    return batch


def batch_loader(
    source: ArraySource,
    indices: NDArray[np.integer],
    batch_size: int,
    shuffle: bool = False,
    seed: int = 0,
    num_workers: int = 0,
    drop_last: bool = False,
    rank: int = 0,
    world_size: int = 1,
    every_sample: bool = False,
) -> torch.utils.data.DataLoader[Batch]:
    """A ``DataLoader`` of :class:`Batch` objects over ``indices`` of ``source`` (see :class:`BatchSampler`)."""
    sampler = BatchSampler(indices, batch_size, shuffle, seed, drop_last, rank, world_size, every_sample)
    return torch.utils.data.DataLoader(
        BatchedSamples(source),
        sampler=sampler,
        batch_size=None,
        collate_fn=_identity,
        num_workers=num_workers,
        persistent_workers=num_workers > 0,
    )
