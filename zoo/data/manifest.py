r"""The manifest: the one file that says what a built dataset holds, written last."""

__all__ = ["MANIFEST", "RECIPE_RECORD", "make_manifest", "read_manifest"]

import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

import zoo
from zoo.data.recipe import SPLITS, Recipe
from zoo.data.shards import SCHEMA_VERSION, ShardInfo
from zoo.errors import InputError

if TYPE_CHECKING:
    from zoo.data.build import ShardJob
    from zoo.data.sources import RowSource

MANIFEST = "manifest.json"
RECIPE_RECORD = "recipe.json"


def read_manifest(folder: Path) -> dict[str, Any]:
    r"""Reads ``folder/manifest.json``.

    Raises:
        InputError: The folder holds no manifest (an unfinished build) or an unreadable one.
    """
    path = folder / MANIFEST
    if not path.exists():
        if (folder / RECIPE_RECORD).exists():
            raise InputError(
                f"dataset in {folder} is unfinished (no {MANIFEST}); re-run zoo build-data"
            )
        raise InputError(f"no dataset in {folder}: it holds no {MANIFEST}")
    try:
        manifest = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as error:
        raise InputError(f"cannot read {path}: {error}") from None
    if manifest.get("schema_version") != SCHEMA_VERSION:
        raise InputError(
            f"{path} has schema {manifest.get('schema_version')!r}, not {SCHEMA_VERSION}"
        )
    return manifest


def make_manifest(
    recipe: Recipe, source: "RowSource", infos: list[ShardInfo], jobs: list["ShardJob"]
) -> dict[str, Any]:
    r"""The manifest of a complete build, with per-split residual statistics.

    It holds no time stamp, so the same recipe gives the same manifest byte for byte.
    """
    splits = {}
    for split in SPLITS:
        shards = [info for info, job in zip(infos, jobs, strict=True) if job.split == split]
        rows = sum(info.rows for info in shards)
        total = np.sum([info.residual_sum for info in shards], axis=0)
        squares = np.sum([info.residual_sum_squares for info in shards], axis=0)
        mean = total / rows
        splits[split] = {
            "rows": rows,
            "bytes": sum(info.bytes for info in shards),
            "out_of_bounds_fraction": sum(info.out_of_bounds for info in shards) / rows,
            "residual_mean": mean.tolist(),
            "residual_std": np.sqrt(np.maximum(squares / rows - mean**2, 0.0)).tolist(),
            "residual_min": np.min([info.residual_min for info in shards], axis=0).tolist(),
            "residual_max": np.max([info.residual_max for info in shards], axis=0).tolist(),
            "true_nll": _true_nll(shards, rows),
            "labels": _label_counts(shards, getattr(source, "label_names", None)),
            "shards": [info.entry() for info in shards],
        }
    lower, upper = source.bounds
    return {
        "schema_version": SCHEMA_VERSION,
        "name": recipe.name,
        "version": recipe.version,
        "source": recipe.source,
        "description": recipe.description,
        "recipe_hash": recipe.hash,
        "zoo_version": zoo.__version__,
        "K": source.K,
        "condition_shape": list(source.condition_shape),
        "condition_names": source.condition_names,
        "bounds": {"lower": lower.tolist(), "upper": upper.tolist()},
        "truth": None if source.truth_modes is None else {"modes": source.truth_modes},
        "labels": getattr(source, "label_names", None),
        "geometry": getattr(source, "geometry", None),
        "rows": sum(split["rows"] for split in splits.values()),
        "bytes": sum(split["bytes"] for split in splits.values()),
        "splits": splits,
        "recipe": recipe.normalised(),
    }


def _label_counts(
    shards: list[ShardInfo], names: dict[str, list[str]] | None
) -> dict[str, dict[str, int]] | None:
    r"""Rows per value of each label in a split (a TRN dataset's class and terrain mix)."""
    if names is None:
        return None
    totals = {key: np.sum([info.label_counts[key] for info in shards], axis=0) for key in names}
    return {
        key: {name: int(count) for name, count in zip(names[key], totals[key], strict=True)}
        for key in names
    }


def _true_nll(shards: list[ShardInfo], rows: int) -> dict[str, float] | None:
    r"""Mean and standard error of the true density's NLL: the paper's "perfect reference"."""
    if shards[0].true_nll_sum is None:
        return None
    total = sum(info.true_nll_sum for info in shards)
    squares = sum(info.true_nll_sum_squares for info in shards)
    mean = total / rows
    variance = max(squares / rows - mean**2, 0.0) * rows / max(rows - 1, 1)
    return {"mean": mean, "standard_error": float(np.sqrt(variance / rows))}
