r"""A user's own residual log (``.npz``, ``.h5`` or CSV) as a source of dataset rows."""

__all__ = ["ImportedRows", "read_residual_log"]

import csv
from pathlib import Path
from typing import TYPE_CHECKING

import h5py
import numpy as np

from zoo.data.shards import ShardRows
from zoo.errors import InputError

if TYPE_CHECKING:
    from zoo.data.recipe import Recipe

FORMATS = (".npz", ".h5", ".hdf5", ".csv")


def read_residual_log(
    path: Path,
    condition_columns: list[str] | None = None,
    residual_columns: list[str] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    r"""Reads and validates a residual log.

    A ``.npz`` archive or an HDF5 file holds arrays ``condition`` :math:`(N, *C)` and
    ``residual`` :math:`(N, K)` (a 1-D array is one column); a CSV file has a header row and the
    recipe names its condition and residual columns.

    Returns:
        ``condition`` and ``residual`` as float32, with at least two axes each.

    Raises:
        InputError: The file cannot be read, lacks an array or column, has non-numeric or
            non-finite values, or its arrays disagree in row count.
    """
    suffix = path.suffix.lower()
    if suffix not in FORMATS:
        raise InputError(
            f"residual log {path}: unsupported format {suffix!r}; use .npz, .h5, .csv"
        )
    try:
        if suffix == ".npz":
            with np.load(path, allow_pickle=False) as archive:
                arrays = [_array(archive, key, path) for key in ("condition", "residual")]
        elif suffix in (".h5", ".hdf5"):
            with h5py.File(path, "r") as file:
                arrays = [_array(file, key, path) for key in ("condition", "residual")]
        else:
            arrays = _read_csv(path, condition_columns, residual_columns)
    except (OSError, ValueError) as error:
        raise InputError(f"cannot read residual log {path}: {error}") from None
    condition, residual = (a.reshape(len(a), -1) if a.ndim == 1 else a for a in arrays)
    if residual.ndim != 2:
        raise InputError(f"residual log {path}: residual must be (N, K), got {residual.shape}")
    if len(condition) != len(residual):
        raise InputError(
            f"residual log {path}: {len(condition)} conditions but {len(residual)} residuals"
        )
    for name, array in (("condition", condition), ("residual", residual)):
        bad = ~np.isfinite(array.reshape(len(array), -1)).all(axis=1)
        if bad.any():
            row = int(np.argmax(bad))
            raise InputError(
                f"residual log {path}: {int(bad.sum())} rows with non-finite {name} "
                f"values (first at row {row})"
            )
    return condition, residual


def _array(container: object, key: str, path: Path) -> np.ndarray:
    if key not in container:
        raise InputError(f"residual log {path} has no array {key!r}")
    array = np.asarray(container[key])
    if not np.issubdtype(array.dtype, np.number):
        raise InputError(f"residual log {path}: {key!r} is not numeric ({array.dtype})")
    with np.errstate(over="ignore"):
        return array.astype(np.float32)


def _read_csv(
    path: Path, condition_columns: list[str], residual_columns: list[str]
) -> list[np.ndarray]:
    with open(path, newline="") as file:
        header = next(csv.reader(file), None)
    if header is None:
        raise InputError(f"residual log {path} is empty")
    header = [name.strip() for name in header]
    missing = [c for c in condition_columns + residual_columns if c not in header]
    if missing:
        raise InputError(f"residual log {path} has no column {missing[0]!r}")
    columns = [header.index(c) for c in condition_columns + residual_columns]
    table = np.loadtxt(path, delimiter=",", skiprows=1, usecols=columns, ndmin=2)
    with np.errstate(over="ignore"):
        table = table.astype(np.float32)
    return [table[:, : len(condition_columns)], table[:, len(condition_columns) :]]


class ImportedRows:
    r"""Splits an imported residual log by a seeded shuffle and serves its rows to shards.

    Arguments:
        recipe: An ``import`` recipe.

    Raises:
        InputError: The log is invalid, too short to split, or disagrees with the recipe's
            ``K`` or bounds.
    """

    truth_modes = None

    def __init__(self, recipe: "Recipe") -> None:
        options = recipe.options
        path = recipe.folder / options["path"]
        self.condition, self.residual = read_residual_log(
            path, options["condition_columns"], options["residual_columns"]
        )
        rows, K = self.residual.shape
        if recipe.K is not None and recipe.K != K:
            raise InputError(f"recipe says K = {recipe.K} but residual log {path} has K = {K}")
        self.K = K
        self.condition_shape = tuple(self.condition.shape[1:])
        self.condition_names = options["condition_columns"]
        self.bounds = self._bounds(recipe.bounds, path)
        n_val = round(rows * options["val_fraction"])
        n_test = round(rows * options["test_fraction"])
        n_train = rows - n_val - n_test
        if min(n_train, n_val, n_test) < 1:
            raise InputError(f"residual log {path} has {rows} rows: too few to split")
        order = np.random.default_rng(np.random.SeedSequence(recipe.seed, spawn_key=(0,)))
        permutation = order.permutation(rows)
        self.indices = {
            "train": permutation[:n_train],
            "val": permutation[n_train : n_train + n_val],
            "test": permutation[n_train + n_val :],
        }
        self.split_rows = {split: len(index) for split, index in self.indices.items()}

    def _bounds(
        self, bounds: tuple[tuple[float, ...], tuple[float, ...]] | None, path: Path
    ) -> tuple[np.ndarray, np.ndarray]:
        r"""The recipe's bounds, or the data's range widened by 1% on each side."""
        if bounds is None:
            low, high = self.residual.min(axis=0), self.residual.max(axis=0)
            if np.any(high == low):
                raise InputError(
                    f"residual log {path}: a residual column is constant; set bounds in the recipe"
                )
            margin = 0.01 * (high - low)
            return (low - margin).astype(np.float32), (high + margin).astype(np.float32)
        lower, upper = (np.asarray(b, dtype=np.float32) for b in bounds)
        if len(lower) == 1:
            lower, upper = np.repeat(lower, self.K), np.repeat(upper, self.K)
        if len(lower) != self.K:
            raise InputError(
                f"bounds has {len(lower)} [low, high] pairs but the log has K = {self.K}"
            )
        return lower, upper

    def rows(self, split: str, start: int, stop: int, seed: np.random.SeedSequence) -> ShardRows:
        r"""Rows ``start:stop`` of the shuffled ``split``; the seed is unused, the order fixed."""
        index = self.indices[split][start:stop]
        return ShardRows(self.condition[index], self.residual[index])
