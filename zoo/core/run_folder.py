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
    "load_config",
    "training_finished",
]

import json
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
