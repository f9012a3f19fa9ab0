r"""Reading a built dataset: by folder or ``name@version``, checksummed, lazily opened."""

__all__ = ["Dataset", "Split", "resolve_dataset"]

import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from zoo.core.files import sha256_file
from zoo.data.manifest import read_manifest
from zoo.data.recipe import SPLITS
from zoo.errors import ChecksumError, InputError


def resolve_dataset(ref: str | Path, root: Path = Path("datasets")) -> Path:
    r"""The folder of a dataset given as a folder or as ``name@version`` under ``root``.

    Raises:
        InputError: Neither names an existing folder.
    """
    path = Path(ref)
    if path.is_dir():
        return path
    text = str(ref)
    if "@" in text and "/" not in text:
        name, version = text.split("@", 1)
        folder = root / name / version
        if folder.is_dir():
            return folder
        raise InputError(f"no dataset {text}: {folder} does not exist (run zoo build-data)")
    raise InputError(f"no dataset {text}: give a folder holding manifest.json or name@version")


class Dataset:
    r"""A built dataset.

    Arguments:
        folder: The folder holding ``manifest.json``.
        verify: Check every shard against its sha256 first.

    Example:
        >>> data = Dataset.open("quickstart@1.0.0")  # doctest: +SKIP
        >>> arrays = data.split("train").load()  # doctest: +SKIP
    """

    def __init__(self, folder: Path, verify: bool = True) -> None:
        self.folder = folder
        self.manifest = read_manifest(folder)
        missing = [
            shard["file"]
            for split in self.manifest["splits"].values()
            for shard in split["shards"]
            if not (folder / shard["file"]).exists()
        ]
        if missing:
            raise InputError(
                f"dataset in {folder} lacks shard {missing[0]}; re-run zoo build-data"
            )
        if verify:
            self.verify()

    @classmethod
    def open(
        cls, ref: str | Path, root: Path = Path("datasets"), verify: bool = True
    ) -> "Dataset":
        r"""Opens a dataset by folder or ``name@version`` (see :func:`resolve_dataset`)."""
        return cls(resolve_dataset(ref, root), verify=verify)

    @property
    def identifier(self) -> str:
        r"""``name@version``."""
        return f"{self.manifest['name']}@{self.manifest['version']}"

    @property
    def K(self) -> int:
        r"""Residual dimension."""
        return self.manifest["K"]

    @property
    def condition_shape(self) -> tuple[int, ...]:
        r"""Shape of one condition."""
        return tuple(self.manifest["condition_shape"])

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        r"""Lower and upper residual bounds, shape :math:`(K,)` each."""
        bounds = self.manifest["bounds"]
        return np.asarray(bounds["lower"]), np.asarray(bounds["upper"])

    @property
    def label_names(self) -> dict[str, list[str]]:
        r"""The names of the values of each per-row label (empty where rows have none), e.g.
        ``{"match_class": ["inlier", "outlier", "multi-peak"], "terrain": [...]}``."""
        return dict(self.manifest.get("labels") or {})

    @property
    def has_truth(self) -> bool:
        r"""Whether every row stores its true density."""
        return self.manifest["truth"] is not None

    def verify(self) -> int:
        r"""Checks every shard's sha256 against the manifest.

        Returns:
            The number of shards checked.

        Raises:
            ChecksumError: A shard's bytes differ from what the manifest records.
        """
        checked = 0
        for split in self.manifest["splits"].values():
            for shard in split["shards"]:
                if sha256_file(self.folder / shard["file"]) != shard["sha256"]:
                    raise ChecksumError(
                        f"shard {self.folder / shard['file']} does not match the sha256 in its "
                        "manifest: the file is corrupt or was changed"
                    )
                checked += 1
        return checked

    def split(self, name: str) -> "Split":
        r"""One split, ``train``, ``val`` or ``test``."""
        if name not in SPLITS:
            raise InputError(f"unknown split {name!r}; splits are {', '.join(SPLITS)}")
        entry = self.manifest["splits"][name]
        return Split([(self.folder / shard["file"], shard["rows"]) for shard in entry["shards"]])


class Split:
    r"""The rows of one split across its shards.

    HDF5 files are opened on first access in each process (and reopened after a fork), so a
    split can be handed to data-loader worker processes.

    Arguments:
        shards: The split's shard files in order, each with its row count.
    """

    def __init__(self, shards: list[tuple[Path, int]]) -> None:
        self.files = [file for file, _ in shards]
        self.offsets = np.cumsum([0, *(rows for _, rows in shards)])
        self._handles: dict[int, list[h5py.File]] = {}

    def __len__(self) -> int:
        return int(self.offsets[-1])

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "_handles": {}}

    def _open(self) -> list[h5py.File]:
        pid = os.getpid()
        if pid not in self._handles:
            self._handles = {pid: [h5py.File(file, "r") for file in self.files]}
        return self._handles[pid]

    def __getitem__(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        r"""Condition and residual of one row."""
        if not -len(self) <= index < len(self):
            raise IndexError(f"row {index} out of range for a split of {len(self)} rows")
        index %= len(self)
        shard = int(np.searchsorted(self.offsets, index, side="right")) - 1
        handle = self._open()[shard]
        row = index - int(self.offsets[shard])
        return handle["condition"][row], handle["residual"][row]

    def load(self, truth: bool = False, labels: bool = False) -> dict[str, np.ndarray]:
        r"""The whole split as arrays: ``condition``, ``residual`` and, with ``truth``, the
        ``truth/`` arrays, with ``labels`` the ``labels/`` arrays, under their own names."""
        # Each shard is copied into arrays of the whole split as it is read: the split's bytes
        # once, plus a shard's.
        arrays: dict[str, np.ndarray] = {}
        start = 0
        for batch in self.batches(truth=truth, labels=labels):
            rows = len(batch["residual"])
            for key, value in batch.items():
                if key not in arrays:
                    arrays[key] = np.empty((len(self), *value.shape[1:]), dtype=value.dtype)
                arrays[key][start : start + rows] = value
            start += rows
        return arrays

    def batches(
        self, truth: bool = False, labels: bool = False
    ) -> Iterator[dict[str, np.ndarray]]:
        r"""One dictionary of arrays per shard, in order."""
        for handle in self._open():
            arrays = {"condition": handle["condition"][()], "residual": handle["residual"][()]}
            for wanted, group, what in (
                (truth, "truth", "ground truth"),
                (labels, "labels", "labels"),
            ):
                if wanted:
                    if group not in handle:
                        raise InputError(f"{handle.filename} holds no {what}")
                    arrays.update({key: value[()] for key, value in handle[group].items()})
            yield arrays

    def close(self) -> None:
        r"""Closes this process's open files."""
        for handle in self._handles.pop(os.getpid(), []):
            handle.close()
