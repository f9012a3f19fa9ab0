r"""One HDF5 shard: the rows it holds, how it is written atomically, and its summary."""

__all__ = [
    "SCHEMA_VERSION",
    "ShardInfo",
    "ShardRows",
    "read_shard_info",
    "write_shard",
]

import os
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from zoo.core.files import partial_path, sha256_file

SCHEMA_VERSION = 1
CHUNK_BYTES = 1 << 18
# Level 1: on float data it compresses within 2% of level 4 at 1.2-1.4x the speed.
COMPRESSION = {"compression": "gzip", "compression_opts": 1, "shuffle": True}


@dataclass
class ShardRows:
    r"""Rows of one shard before they are written.

    Arguments:
        condition: Conditions, shape :math:`(N, *C)`, float32.
        residual: Residuals, shape :math:`(N, K)`, float32.
        truth: The true MM-SGED of each row and ``log_prob`` of its residual, or ``None`` where
            the density is unknown (an imported log).
        labels: Integer labels per row, each :math:`(N,)` int8 (a TRN match's class and
            terrain), written to the ``labels/`` group, or ``None``.
        label_names: The name of each value of each label, stored as the ``names`` attribute
            of its dataset.
    """

    condition: np.ndarray
    residual: np.ndarray
    truth: dict[str, np.ndarray] | None = None
    labels: dict[str, np.ndarray] | None = None
    label_names: dict[str, list[str]] | None = None


@dataclass(frozen=True)
class ShardInfo:
    r"""What a manifest records of a finished shard, with the statistics it aggregates."""

    file: str
    rows: int
    sha256: str
    bytes: int
    residual_sum: list[float]
    residual_sum_squares: list[float]
    residual_min: list[float]
    residual_max: list[float]
    out_of_bounds: int
    true_nll_sum: float | None
    true_nll_sum_squares: float | None
    label_counts: dict[str, list[int]] | None = None

    def entry(self) -> dict[str, object]:
        r"""The manifest's entry for this shard."""
        return {"file": self.file, "rows": self.rows, "sha256": self.sha256, "bytes": self.bytes}


def write_shard(
    path: Path,
    rows: ShardRows,
    attrs: dict[str, object],
    bounds: tuple[np.ndarray, np.ndarray],
) -> ShardInfo:
    r"""Writes a shard under a temporary name and renames it into place once complete.

    A file at ``path`` is therefore always a whole shard, which is what lets an interrupted
    build resume by skipping the shards that exist.

    Arguments:
        path: Final file name, ``<split>-<i:05d>-of-<n:05d>.h5``.
        rows: The rows to store.
        attrs: File attributes (name, version, split, shard index, ...).
        bounds: Lower and upper residual bounds, for the out-of-bounds count.
    """
    residual = rows.residual
    lower, upper = bounds
    outside = int(np.any((residual < lower) | (residual > upper), axis=1).sum())
    stats = {
        "residual_sum": residual.sum(axis=0, dtype=np.float64),
        "residual_sum_squares": np.square(residual, dtype=np.float64).sum(axis=0),
        "residual_min": residual.min(axis=0).astype(np.float64),
        "residual_max": residual.max(axis=0).astype(np.float64),
        "out_of_bounds": outside,
    }
    if rows.truth is not None:
        nll = -rows.truth["log_prob"].astype(np.float64)
        stats.update(true_nll_sum=nll.sum(), true_nll_sum_squares=np.square(nll).sum())
    chunk_rows = int(np.clip(CHUNK_BYTES // max(rows.condition[:1].nbytes, 1), 1, len(residual)))
    partial = partial_path(path)
    try:
        _write(partial, rows, attrs, stats, chunk_rows)
    except BaseException:
        partial.unlink(missing_ok=True)
        raise
    os.replace(partial, path)
    return read_shard_info(path)


def _write(
    partial: Path,
    rows: ShardRows,
    attrs: dict[str, object],
    stats: dict[str, np.ndarray],
    chunk_rows: int,
) -> None:
    with h5py.File(partial, "w") as file:
        file.attrs.update({**attrs, "rows": len(rows.residual), "schema_version": SCHEMA_VERSION})
        file.attrs.update(stats)
        _dataset(file, "condition", rows.condition, chunk_rows)
        _dataset(file, "residual", rows.residual, chunk_rows)
        if rows.truth is not None:
            group = file.create_group("truth")
            for key, value in rows.truth.items():
                _dataset(group, key, value, chunk_rows)
        if rows.labels is not None:
            group = file.create_group("labels")
            for key, value in rows.labels.items():
                _dataset(group, key, value.astype(np.int8), len(value))
                group[key].attrs["names"] = list(rows.label_names[key])


def read_shard_info(path: Path) -> ShardInfo:
    r"""Summarises a finished shard from its attributes and its bytes on disk."""
    with h5py.File(path, "r") as file:
        attrs = dict(file.attrs)
        counts = None
        if "labels" in file:
            counts = {
                key: np.bincount(value[()], minlength=len(value.attrs["names"])).tolist()
                for key, value in file["labels"].items()
            }
    return ShardInfo(
        file=path.name,
        rows=int(attrs["rows"]),
        sha256=sha256_file(path),
        bytes=path.stat().st_size,
        residual_sum=attrs["residual_sum"].tolist(),
        residual_sum_squares=attrs["residual_sum_squares"].tolist(),
        residual_min=attrs["residual_min"].tolist(),
        residual_max=attrs["residual_max"].tolist(),
        out_of_bounds=int(attrs["out_of_bounds"]),
        true_nll_sum=_optional_float(attrs.get("true_nll_sum")),
        true_nll_sum_squares=_optional_float(attrs.get("true_nll_sum_squares")),
        label_counts=counts,
    )


def _optional_float(value: object) -> float | None:
    return None if value is None else float(value)


def _dataset(group: h5py.Group, name: str, value: np.ndarray, chunk_rows: int) -> None:
    chunks = (chunk_rows, *value.shape[1:]) if value.ndim else None
    group.create_dataset(name, data=value, chunks=chunks, **COMPRESSION)
