r"""A split's rows streamed from its shards in a seeded order, in memory that does not grow
with the split.

An epoch's order depends on the seed, the epoch and the number of streams :math:`S` only:

1. The epoch's generator permutes the shards and deals them to the streams in turn: stream
   :math:`s` reads the shards at positions :math:`s, s + S, \dots`. Under ``torchrun`` each
   rank reads its own streams, so ranks read disjoint shards.
2. A stream reads its shards :data:`MIX_SHARDS` at a time: the blocks of those shards (whole
   HDF5 chunks, about :data:`BLOCK_BYTES` each) in a random order.
3. Rows pass through a shuffle buffer of about :data:`BUFFER_BYTES` (:class:`ShuffleBuffer`).

Reading a block is a pure function of its key, so worker processes may read ahead in any
number without changing what the stream yields.

References:
    | TensorFlow's ``tf.data.Dataset.shuffle``: the buffer's scheme, here per block.
"""

__all__ = [
    "BLOCK_BYTES",
    "BUFFER_BYTES",
    "MIX_SHARDS",
    "BlockReader",
    "ShardFile",
    "ShuffleBuffer",
    "block_rows",
    "buffer_generator",
    "buffer_rows",
    "checked",
    "rebatch",
    "shard_blocks",
    "stream_blocks",
    "stream_shards",
]

import os
from collections import OrderedDict, deque
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from zoo.core.files import sha256_file
from zoo.data.shards import CHUNK_BYTES
from zoo.errors import ChecksumError

BLOCK_BYTES = 4 << 20
BUFFER_BYTES = 256 << 20
MIX_SHARDS = 4
OPEN_SHARDS = 2 * MIX_SHARDS

Rows = dict[str, np.ndarray]
BlockKey = tuple[int, int, int, int]
r"""``(epoch, shard, start, stop)``: the rows ``start:stop`` of a shard, read in an epoch."""


@dataclass(frozen=True)
class ShardFile:
    r"""A shard as its manifest records it."""

    path: Path
    rows: int
    sha256: str


def block_rows(condition_shape: Sequence[int]) -> int:
    r"""Rows per block: whole chunks of the shard writer's (:data:`zoo.data.shards.CHUNK_BYTES`
    each), about :data:`BLOCK_BYTES` in all."""
    row_bytes = 4 * max(int(np.prod(condition_shape)), 1)
    chunk = max(CHUNK_BYTES // row_bytes, 1)
    return chunk * max(BLOCK_BYTES // (chunk * row_bytes), 1)


def buffer_rows(condition_shape: Sequence[int], K: int) -> int:
    r"""Rows of the shuffle buffer: about :data:`BUFFER_BYTES` of float32 rows, and at least
    four blocks."""
    row_bytes = 4 * (max(int(np.prod(condition_shape)), 1) + K)
    return max(BUFFER_BYTES // row_bytes, 4 * block_rows(condition_shape))


def _epoch_seeds(seed: int, epoch: int) -> np.random.SeedSequence:
    return np.random.SeedSequence([seed, epoch])


def stream_shards(shards: int, streams: int, seed: int, epoch: int) -> list[list[int]]:
    r"""The shards each stream reads in an epoch, in its reading order."""
    order = np.random.default_rng(_epoch_seeds(seed, epoch)).permutation(shards)
    return [order[stream::streams].tolist() for stream in range(streams)]


def stream_blocks(
    shard_rows: Sequence[int],
    streams: int,
    stream: int,
    seed: int,
    epoch: int,
    rows_per_block: int,
) -> list[BlockKey]:
    r"""The blocks a stream reads in an epoch, in order: its shards :data:`MIX_SHARDS` at a
    time, their blocks shuffled together."""
    generator = _stream_generators(seed, epoch, streams)[stream][0]
    shards = stream_shards(len(shard_rows), streams, seed, epoch)[stream]
    keys: list[BlockKey] = []
    for first in range(0, len(shards), MIX_SHARDS):
        window = [
            key
            for shard in shards[first : first + MIX_SHARDS]
            for key in shard_blocks(epoch, shard, shard_rows[shard], rows_per_block)
        ]
        keys.extend(window[i] for i in generator.permutation(len(window)))
    return keys


def shard_blocks(epoch: int, shard: int, rows: int, rows_per_block: int) -> list[BlockKey]:
    r"""The keys of a shard's blocks in order."""
    return [
        (epoch, shard, start, min(start + rows_per_block, rows))
        for start in range(0, rows, rows_per_block)
    ]


def _stream_generators(
    seed: int, epoch: int, streams: int
) -> list[tuple[np.random.Generator, np.random.Generator]]:
    r"""Each stream's generator of its block order and of its shuffle buffer."""
    children = _epoch_seeds(seed, epoch).spawn(streams)
    return [tuple(np.random.default_rng(c) for c in child.spawn(2)) for child in children]


def buffer_generator(seed: int, epoch: int, streams: int, stream: int) -> np.random.Generator:
    r"""The generator of a stream's shuffle buffer in an epoch."""
    return _stream_generators(seed, epoch, streams)[stream][1]


class ShuffleBuffer:
    r"""A shuffle buffer that takes and gives rows a block at a time.

    Until it is full, a block is stored. Then each block of :math:`n` rows takes the places of
    :math:`n` rows drawn at random without replacement, and those rows are given out; at the
    end, :meth:`drain` gives the rest in a random order. Each row is thus given out once, and
    the buffer never holds more than ``capacity`` rows.

    Arguments:
        capacity: The rows the buffer holds.
        generator: Draws the places.
    """

    def __init__(self, capacity: int, generator: np.random.Generator) -> None:
        self.capacity = capacity
        self.generator = generator
        self.filled = 0
        self._rows: Rows = {}

    def add(self, rows: Rows) -> Rows | None:
        r"""Stores a block; returns as many rows given out, or :py:`None` while filling."""
        n = len(next(iter(rows.values())))
        if not self._rows:
            self._rows = {
                key: np.empty((self.capacity, *value.shape[1:]), value.dtype)
                for key, value in rows.items()
            }
        space = min(self.capacity - self.filled, n)
        for key, value in rows.items():
            self._rows[key][self.filled : self.filled + space] = value[:space]
        self.filled += space
        if space == n:
            return None
        places = self.generator.choice(self.capacity, n - space, replace=False)
        given = {key: value[places] for key, value in self._rows.items()}
        for key, value in rows.items():
            self._rows[key][places] = value[space:]
        return given

    def drain(self) -> Rows | None:
        r"""The rows still held, in a random order; the buffer is empty after."""
        if not self.filled:
            return None
        order = self.generator.permutation(self.filled)
        given = {key: value[: self.filled][order] for key, value in self._rows.items()}
        self._rows, self.filled = {}, 0
        return given


def rebatch(groups: Iterable[Rows], size: int) -> Iterator[Rows]:
    r"""Groups of rows as batches of ``size`` rows, in order; the last may be smaller."""
    pending: deque[Rows] = deque()
    held = 0
    for group in groups:
        pending.append(group)
        held += len(group["residual"])
        while held >= size:
            yield _take(pending, size)
            held -= size
    if held:
        yield _take(pending, held)


def _take(pending: deque[Rows], size: int) -> Rows:
    r"""The first ``size`` rows of the pending groups, which keep the rest as views."""
    pieces = []
    while size:
        group = pending[0]
        rows = len(group["residual"])
        if rows <= size:
            pieces.append(pending.popleft())
            size -= rows
        else:
            pieces.append({key: value[:size] for key, value in group.items()})
            pending[0] = {key: value[size:] for key, value in group.items()}
            size = 0
    if len(pieces) == 1:
        return pieces[0]
    return {key: np.concatenate([piece[key] for piece in pieces]) for key in pieces[0]}


class BlockReader:
    r"""Reads blocks of a split's shards by key: a map-style dataset for ``torch.utils.data``.

    The first time a process reads a shard in an epoch it checks the shard's sha256 and opens
    it afresh, so a shard changed or removed during training is found before its rows are
    used. A failure is returned, not raised, as ``{"error": message}``: :meth:`rows` raises it
    as one :class:`~zoo.errors.ChecksumError` in whichever process consumes the block.

    Arguments:
        shards: The split's shards in order.
        bounds: Lower and upper residual bounds; rows outside them are left out. :py:`None`
            keeps every row.
        fields: The arrays to read.
    """

    def __init__(
        self,
        shards: Sequence[ShardFile],
        bounds: tuple[np.ndarray, np.ndarray] | None = None,
        fields: tuple[str, ...] = ("condition", "residual"),
    ) -> None:
        self.shards = list(shards)
        self.bounds = bounds
        self.fields = fields
        self._pid = os.getpid()
        self._open: OrderedDict[int, tuple[int, h5py.File]] = OrderedDict()

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "_open": OrderedDict()}

    def __getitem__(self, key: BlockKey) -> Rows:
        epoch, shard, start, stop = key
        try:
            handle = self._handle(epoch, shard)
            rows = {field: handle[field][start:stop] for field in self.fields}
        except ChecksumError as error:
            return {"error": np.array(str(error))}
        except (OSError, KeyError) as error:
            message = f"shard {self.shards[shard].path} cannot be read: {error}"
            return {"error": np.array(message)}
        if self.bounds is not None:
            lower, upper = self.bounds
            residual = rows["residual"]
            keep = np.all((residual >= lower) & (residual <= upper), axis=1)
            if not keep.all():
                rows = {field: value[keep] for field, value in rows.items()}
        return rows

    def rows(self, key: BlockKey) -> Rows:
        r"""The block's rows; raises what :meth:`__getitem__` returns as an error."""
        return checked(self[key])

    def _handle(self, epoch: int, shard: int) -> h5py.File:
        if os.getpid() != self._pid:
            self._pid, self._open = os.getpid(), OrderedDict()
        opened = self._open.get(shard)
        if opened is not None and opened[0] == epoch:
            self._open.move_to_end(shard)
            return opened[1]
        if opened is not None:
            opened[1].close()
            del self._open[shard]
        file = self.shards[shard]
        if not file.path.exists():
            raise ChecksumError(f"shard {file.path} is missing: it went away during training")
        if sha256_file(file.path) != file.sha256:
            raise ChecksumError(
                f"shard {file.path} does not match the sha256 in its manifest: the file is "
                "corrupt or was changed"
            )
        self._open[shard] = (epoch, h5py.File(file.path, "r"))
        while len(self._open) > OPEN_SHARDS:
            self._open.popitem(last=False)[1][1].close()
        return self._open[shard][1]

    def close(self) -> None:
        r"""Closes this process's open shards."""
        while self._open:
            self._open.popitem()[1][1].close()


def checked(rows: Rows) -> Rows:
    r"""A block from :meth:`BlockReader.__getitem__`, raising the error it carries."""
    if "error" in rows:
        raise ChecksumError(str(rows["error"]))
    return rows
