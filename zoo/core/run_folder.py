r"""A training run's folder as files: their names, its configuration and whether it finished.

Readable without torch, so that cards, catalogues and reproduce's bookkeeping can inspect a run
that :mod:`zoo.training` wrote. A run folder holds the best model (``model.safetensors``), the
state to resume from (``last.safetensors`` with the optimizer's tensors, ``last.json`` with the
rest), ``config.json`` (how to rebuild the model and which dataset it was trained on), the
training log and, once evaluated, ``metrics.json``.
"""

__all__ = [
    "CHECKPOINT_FORMAT",
    "CONFIG",
    "LAST",
    "LAST_STATE",
    "LOG",
    "METRICS",
    "MODEL",
    "exported_run",
    "load_config",
    "relative_run",
    "trained_on",
    "training_finished",
]

import json
import os
from pathlib import Path
from typing import Any

from zoo.errors import InputError

CHECKPOINT_FORMAT = "aleatoric-zoo/checkpoint/1"
CONFIG = "config.json"
MODEL = "model.safetensors"
LAST = "last.safetensors"
LAST_STATE = "last.json"
LOG = "train_log.jsonl"
METRICS = "metrics.json"
PICKLE_SUFFIXES = (".pt", ".pth", ".ckpt", ".pkl", ".bin")


def load_config(folder: Path) -> dict[str, Any]:
    r"""Reads and checks a run folder's ``config.json``.

    Raises:
        InputError: The folder is not a run of this project.
    """
    folder = Path(folder)
    for suffix in PICKLE_SUFFIXES:
        if any(folder.glob(f"*{suffix}")) and not (folder / MODEL).exists():
            raise InputError(
                f"{folder} holds a {suffix} file: pickled checkpoints are never loaded"
            )
    path = folder / CONFIG
    try:
        config = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(f"{folder} is not a trained run folder (no {CONFIG})") from None
    except (OSError, json.JSONDecodeError) as error:
        raise InputError(f"cannot read {path}: {error}") from None
    if not isinstance(config, dict) or config.get("format") != CHECKPOINT_FORMAT:
        raise InputError(f"{path} is not an aleatoric-zoo run configuration")
    return config


def training_finished(folder: Path) -> bool:
    r"""Whether a run folder's training reached its end: the last epoch of its schedule or an
    early stop (a non-finite loss stops a run before either). A family with nothing to train is
    finished once it is fitted."""
    folder = Path(folder)
    training = load_config(folder)["training"]
    try:
        state = json.loads((folder / LAST_STATE).read_text())
    except (OSError, ValueError):
        return (folder / MODEL).exists() and not (folder / LAST).exists()
    return (
        state["epoch"] >= training["max_epochs"] or state["stale_epochs"] >= training["patience"]
    )


def relative_run(run: Path, export: Path) -> str:
    r"""The path an export's manifest keeps of its run folder: relative to the export folder,
    so that it names no folder of the machine that built it."""
    return os.path.relpath(Path(run).resolve(), Path(export).resolve())


def exported_run(export: Path, manifest: dict[str, Any]) -> Path | None:
    r"""The run folder an export came from, as its manifest records it (relative to the export
    folder, or absolute in manifests of earlier versions); ``None`` where none is recorded."""
    folder = manifest.get("run", {}).get("folder")
    return None if folder is None else Path(export) / folder


def trained_on(config: dict[str, Any]) -> str | Path:
    r"""The dataset a run was trained on: the folder it was read from, or its
    ``name@version`` (under the caller's datasets folder) where that folder is gone: a run
    copied from another machine."""
    folder = Path(config["dataset"]["folder"])
    return folder if folder.is_dir() else config["dataset"]["identifier"]
