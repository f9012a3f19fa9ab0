r"""The rows ``zoo train`` learns from: a split held in memory, or streamed from its shards.

Both give, for each step of an epoch, this process's share of the global batch and the size
of that batch, and batches to score. A split whose float32 rows exceed the memory budget
streams (:mod:`zoo.data.stream`): each process then holds a shuffle buffer and a few blocks
of rows, whatever the size of the split.
"""

__all__ = ["MemoryRows", "Moments", "StreamedRows", "split_bytes", "split_files"]

import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor
from torch.utils.data import DataLoader

from zoo.core.interrupt import init_worker
from zoo.data import Dataset
from zoo.data.stream import (
    BlockKey,
    BlockReader,
    ShardFile,
    ShuffleBuffer,
    block_rows,
    buffer_generator,
    buffer_rows,
    checked,
    rebatch,
    shard_blocks,
    stream_blocks,
    stream_shards,
)

Share = tuple[Tensor, Tensor, int]
r"""This process's conditions and residuals of a step, and the rows of the global batch."""
Reduce = Callable[[np.ndarray], np.ndarray]
r"""Sums an array over the processes of a run (the identity for one process)."""


def split_files(data: Dataset, split: str) -> list[ShardFile]:
    r"""A split's shards, with their rows and sha256, as its manifest records them."""
    return [
        ShardFile(data.folder / shard["file"], shard["rows"], shard["sha256"])
        for shard in data.manifest["splits"][split]["shards"]
    ]


def split_bytes(data: Dataset, split: str) -> int:
    r"""The bytes of a split's conditions and residuals as float32 arrays."""
    row = 4 * (max(math.prod(data.condition_shape), 1) + data.K)
    return row * sum(shard.rows for shard in split_files(data, split))


class MemoryRows:
    r"""A split held in memory as tensors, shuffled whole each epoch.

    Arguments:
        condition: The conditions :math:`(N, *C)`.
        residual: The residuals :math:`(N, K)`.
        batch_size: Rows of a global batch.
        seed: The seed of every epoch's permutation.
        rank: This process's rank.
        world: The number of processes; each takes every ``world``-th row of a batch.
    """

    def __init__(
        self,
        condition: Tensor,
        residual: Tensor,
        batch_size: int,
        seed: int,
        rank: int = 0,
        world: int = 1,
    ) -> None:
        self.condition, self.residual = condition, residual
        self.batch_size, self.seed, self.rank, self.world = batch_size, seed, rank, world
        self.rows = len(residual)
        self.steps = math.ceil(self.rows / batch_size)

    def epoch(self, epoch: int) -> Iterator[Share]:
        r"""The steps of an epoch."""
        order = torch.randperm(
            self.rows, generator=torch.Generator().manual_seed(self.seed * 100_003 + epoch)
        )
        for index in range(self.steps):
            batch = order[index * self.batch_size : (index + 1) * self.batch_size]
            share = batch[self.rank :: self.world]
            yield self.condition[share], self.residual[share], len(batch)

    def scored(self, rows: int) -> Iterator[tuple[Tensor, Tensor]]:
        r"""This process's batches of at most ``rows`` rows to score, all rows among all
        processes."""
        for start in range(self.rank * rows, self.rows, self.world * rows):
            yield self.condition[start : start + rows], self.residual[start : start + rows]


@dataclass
class Moments:
    r"""Sums of a split's rows, from which its means and standard deviations follow.

    Arguments:
        image: Whether conditions are images, whose pixels share one mean and deviation.
    """

    image: bool
    rows: float = 0.0
    pixels: float = 0.0
    condition: np.ndarray | None = None
    residual: np.ndarray | None = None

    def add(self, condition: np.ndarray, residual: np.ndarray) -> None:
        r"""Adds a block of rows."""
        condition = condition.astype(np.float64).reshape(len(condition), -1)
        residual = residual.astype(np.float64)
        if self.image:
            condition = condition.reshape(-1, 1)
        sums = np.concatenate([condition.sum(0), np.square(condition).sum(0)])
        residual_sums = np.concatenate([residual.sum(0), np.square(residual).sum(0)])
        self.condition = sums if self.condition is None else self.condition + sums
        self.residual = residual_sums if self.residual is None else self.residual + residual_sums
        self.rows += len(residual)
        self.pixels += len(condition)

    def vector(self) -> np.ndarray:
        r"""Every sum as one vector, to be summed over processes."""
        return np.concatenate([[self.rows, self.pixels], self.condition, self.residual])

    @staticmethod
    def _mean_std(sums: np.ndarray, count: float) -> tuple[np.ndarray, np.ndarray]:
        mean, square = np.split(sums / count, 2)
        return mean, np.sqrt(np.maximum(square - np.square(mean), 0.0))

    def statistics(self, vector: np.ndarray) -> tuple[np.ndarray, ...]:
        r"""The condition and residual means and standard deviations from a summed
        :meth:`vector`."""
        rows, pixels = vector[:2]
        conditions = len(self.condition)
        condition = self._mean_std(vector[2 : 2 + conditions], pixels)
        residual = self._mean_std(vector[2 + conditions :], rows)
        return (*condition, *residual)


class StreamedRows:
    r"""A split streamed from its shards (:mod:`zoo.data.stream`).

    With :math:`S` streams and :math:`W` processes, process :math:`r` reads streams
    :math:`r, r + W, \dots`. Stream :math:`s` gives :math:`\lfloor B / S \rfloor` rows of each
    global batch of :math:`B` (one more for the first :math:`B \bmod S`); the epoch ends when
    the longest stream does, so a stream whose shards hold fewer rows sits out its last steps.
    One process with :math:`S` streams therefore takes the same steps as :math:`S` processes.

    Arguments:
        shards: The split's shards.
        condition_shape: The shape of one condition.
        K: The residual dimension.
        bounds: Residual bounds outside which rows are left out, or :py:`None`.
        batch_size: Rows of a global batch.
        seed: The seed of every epoch's order.
        streams: The number of streams of :meth:`epoch`: a multiple of ``world``, and at most
            the shards.
        rank: This process's rank.
        world: The number of processes.
        workers: Processes reading blocks ahead of each stream (0: read in this process).
    """

    def __init__(
        self,
        shards: list[ShardFile],
        condition_shape: tuple[int, ...],
        K: int,
        bounds: tuple[np.ndarray, np.ndarray] | None,
        batch_size: int,
        seed: int,
        streams: int,
        rank: int = 0,
        world: int = 1,
        workers: int = 0,
    ) -> None:
        self.shards, self.condition_shape, self.K = shards, condition_shape, K
        self.batch_size, self.seed, self.streams = batch_size, seed, streams
        self.rank, self.world, self.workers = rank, world, workers
        self.reader = BlockReader(shards, bounds)
        self.block_rows = block_rows(condition_shape)
        self.kept = np.array([shard.rows for shard in shards])
        self.rows = int(self.kept.sum())
        self._loaders: dict[int, DataLoader] = {}
        self._passes = 0

    @property
    def steps(self) -> int:
        r"""Steps of an epoch in which every stream holds its share of rows."""
        return math.ceil(self.rows / self.batch_size)

    def stream_batch(self, stream: int) -> int:
        r"""A stream's rows of a full global batch."""
        return self.batch_size // self.streams + (stream < self.batch_size % self.streams)

    def _blocks(self, epoch: int, shard: int) -> list[BlockKey]:
        return shard_blocks(epoch, shard, self.shards[shard].rows, self.block_rows)

    def _keys(self, epoch: int, stream: int) -> list[BlockKey]:
        rows = [shard.rows for shard in self.shards]
        return stream_blocks(rows, self.streams, stream, self.seed, epoch, self.block_rows)

    def _read(self, keys: list[BlockKey], stream: int) -> Iterator[dict[str, np.ndarray]]:
        r"""The blocks of ``keys`` in order, read ahead by the stream's workers if any."""
        if not self.workers:
            yield from map(self.reader.rows, keys)
            return
        if stream not in self._loaders:
            self._loaders[stream] = DataLoader(
                self.reader,
                sampler=_Keys(),
                batch_size=None,
                num_workers=self.workers,
                collate_fn=_as_tensors,
                persistent_workers=True,
                prefetch_factor=4,
                worker_init_fn=_init_reader,
                multiprocessing_context="spawn",
            )
        loader = self._loaders[stream]
        loader.sampler.keys = keys
        yield from map(_as_arrays, loader)

    def count(self, reduce: Reduce, image: bool) -> tuple[np.ndarray, ...]:
        r"""Reads the split once, this process every :math:`W`-th shard: counts the rows kept
        in each shard and returns the moments of the kept rows (:meth:`Moments.statistics`)."""
        moments = Moments(image)
        kept = np.zeros(len(self.shards))
        for shard in range(self.rank, len(self.shards), self.world):
            for block in map(self.reader.rows, self._blocks(-1, shard)):
                moments.add(block["condition"], block["residual"])
                kept[shard] += len(block["residual"])
        if moments.condition is None:
            moments.add(np.zeros((0, *self.condition_shape)), np.zeros((0, self.K)))
        total = reduce(np.concatenate([kept, moments.vector()]))
        self.kept = total[: len(self.shards)].astype(np.int64)
        self.rows = int(self.kept.sum())
        return moments.statistics(total[len(self.shards) :])

    def residuals(self) -> np.ndarray:
        r"""Every kept residual of the split, in shard order."""
        reader = BlockReader(self.shards, self.reader.bounds, fields=("residual",))
        parts = [
            reader.rows((-1, shard, 0, file.rows))["residual"]
            for shard, file in enumerate(self.shards)
        ]
        reader.close()
        return np.concatenate(parts)

    def epoch(self, epoch: int) -> Iterator[Share]:
        r"""The steps of an epoch: each of this process's streams' batches, joined."""
        assignment = stream_shards(len(self.shards), self.streams, self.seed, epoch)
        held = [int(self.kept[shards].sum()) for shards in assignment]
        sizes = [self.stream_batch(stream) for stream in range(self.streams)]
        steps = max(math.ceil(rows / size) for rows, size in zip(held, sizes, strict=True))
        mine = range(self.rank, self.streams, self.world)
        batches = [self._stream(epoch, stream) for stream in mine]
        for step in range(steps):
            parts = [part for part in (next(b, None) for b in batches) if part is not None]
            total = sum(
                min(size, max(rows - step * size, 0))
                for rows, size in zip(held, sizes, strict=True)
            )
            if len(parts) == 1:
                condition, residual = parts[0]["condition"], parts[0]["residual"]
            elif parts:
                condition = np.concatenate([part["condition"] for part in parts])
                residual = np.concatenate([part["residual"] for part in parts])
            else:
                condition = np.zeros((0, *self.condition_shape), np.float32)
                residual = np.zeros((0, self.K), np.float32)
            yield torch.from_numpy(condition), torch.from_numpy(residual), total

    def _stream(self, epoch: int, stream: int) -> Iterator[dict[str, np.ndarray]]:
        generator = buffer_generator(self.seed, epoch, self.streams, stream)
        buffer = ShuffleBuffer(buffer_rows(self.condition_shape, self.K), generator)

        def given() -> Iterator[dict[str, np.ndarray]]:
            for block in self._read(self._keys(epoch, stream), stream):
                out = buffer.add(block)
                if out is not None:
                    yield out
            rest = buffer.drain()
            if rest is not None:
                yield rest

        yield from rebatch(given(), self.stream_batch(stream))

    def scored(self, rows: int) -> Iterator[tuple[Tensor, Tensor]]:
        r"""This process's batches of at most ``rows`` rows to score: the blocks of every
        shard in order, every :math:`W`-th block to this process."""
        self._passes += 1
        keys = [
            key for shard in range(len(self.shards)) for key in self._blocks(self._passes, shard)
        ]
        for batch in rebatch(map(self.reader.rows, keys[self.rank :: self.world]), rows):
            yield torch.from_numpy(batch["condition"]), torch.from_numpy(batch["residual"])

    def close(self) -> None:
        r"""Stops the reading workers and closes the shards."""
        for loader in self._loaders.values():
            # A DataLoader has no public call that stops its persistent workers.
            iterator = loader._iterator
            if iterator is not None:
                iterator._shutdown_workers()
        self._loaders.clear()
        self.reader.close()


class _Keys(torch.utils.data.Sampler):
    r"""The block keys of the epoch being read, replaced before each epoch."""

    def __init__(self) -> None:
        self.keys: list[BlockKey] = []

    def __iter__(self) -> Iterator[BlockKey]:
        return iter(self.keys)

    def __len__(self) -> int:
        return len(self.keys)


def _as_tensors(block: dict[str, np.ndarray]) -> dict[str, Any]:
    r"""A block as tensors, which pass from a reading worker through shared memory where
    arrays would be pickled through a pipe."""
    return {
        key: value if key == "error" else torch.from_numpy(value) for key, value in block.items()
    }


def _as_arrays(block: dict[str, Any]) -> dict[str, np.ndarray]:
    return checked({key: np.asarray(value) for key, value in block.items()})


def _init_reader(worker: int) -> None:
    init_worker()
