r"""Checkpoints: ``model.safetensors`` (weights only) and ``config.json``; nothing is unpickled.

The files of a run folder, and reading its configuration without torch, are
:mod:`zoo.core.run_folder`'s.
"""

__all__ = [
    "build_model",
    "load_model",
    "load_state",
    "save_model",
    "save_state",
]

import json
import os
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file, save_file

from zoo.core.files import partial_path, write_json
from zoo.core.run_folder import CHECKPOINT_FORMAT, CONFIG, LAST, LAST_STATE, MODEL, load_config
from zoo.errors import InputError
from zoo.models import DataSpec, DensityModel, family_class


def _save_tensors(path: Path, tensors: dict[str, torch.Tensor]) -> None:
    partial = partial_path(path)
    save_file(
        {k: v.detach().contiguous().cpu() for k, v in tensors.items()},
        str(partial),
        metadata={"format": CHECKPOINT_FORMAT},
    )
    os.replace(partial, path)


def _load_tensors(path: Path) -> dict[str, torch.Tensor]:
    r"""Reads a safetensors file of this project, refusing pickles and foreign files."""
    if not path.exists():
        raise InputError(f"{path} does not exist: not a trained run folder")
    with open(path, "rb") as file:
        head = file.read(9)
    # safetensors: an 8-byte header length, then the JSON header; torch.save writes a zip
    # archive (or, before 1.6, a bare pickle starting with the PROTO opcode 0x80).
    if head[8:9] != b"{":
        if head.startswith(b"PK\x03\x04") or head[:1] == b"\x80":
            raise InputError(
                f"{path} is a pickle (torch.save) file; pickled checkpoints are never loaded"
            )
        raise InputError(f"{path} is corrupt or not a safetensors file")
    try:
        with safe_open(str(path), "pt") as file:
            metadata = file.metadata() or {}
        tensors = load_file(str(path))
    except (SafetensorError, OSError, ValueError) as error:
        raise InputError(f"{path} is corrupt or not a safetensors file: {error}") from None
    if metadata.get("format") != CHECKPOINT_FORMAT:
        raise InputError(
            f"{path} is not an aleatoric-zoo checkpoint (format {metadata.get('format')!r})"
        )
    return tensors


def save_model(
    folder: Path, model: DensityModel, config: dict[str, Any], name: str = MODEL
) -> None:
    r"""Writes the model's weights and, beside them, ``config.json``."""
    _save_tensors(folder / name, model.state_dict())
    write_json(folder / CONFIG, config)


def build_model(config: dict[str, Any]) -> DensityModel:
    r"""An untrained model of the family and shape a configuration describes."""
    try:
        cls = family_class(config["family"])
        spec = DataSpec(
            **{k: tuple(v) if isinstance(v, list) else v for k, v in config["spec"].items()}
        )
        return cls(spec, **config["hyperparameters"])
    except (KeyError, TypeError, ValueError) as error:
        raise InputError(f"run configuration does not describe a model: {error}") from None


def load_model(folder: Path, name: str = MODEL) -> DensityModel:
    r"""Rebuilds a trained model from a run folder, in eval mode.

    Raises:
        InputError: The folder is not a run, or its weights are missing, corrupt, pickled, of
            another project, or do not fit the configured model.
    """
    folder = Path(folder)
    model = build_model(load_config(folder))
    tensors = _load_tensors(folder / name)
    expected = model.state_dict()
    if set(tensors) != set(expected) or any(
        tensors[k].shape != expected[k].shape for k in expected
    ):
        raise InputError(f"{folder / name} does not fit the model its config.json describes")
    model.load_state_dict(tensors)
    return model.eval()


def save_state(
    folder: Path, model: DensityModel, optimizer: torch.optim.Optimizer, state: dict[str, Any]
) -> None:
    r"""Writes what ``--resume`` needs: weights, optimizer tensors and the loop's counters."""
    optimizer_state = optimizer.state_dict()
    tensors = {f"model.{k}": v for k, v in model.state_dict().items()}
    for index, values in optimizer_state["state"].items():
        for key, value in values.items():
            tensors[f"optimizer.{index}.{key}"] = torch.as_tensor(value)
    _save_tensors(folder / LAST, tensors)
    write_json(folder / LAST_STATE, {**state, "param_groups": optimizer_state["param_groups"]})


def load_state(
    folder: Path, model: DensityModel, optimizer: torch.optim.Optimizer
) -> dict[str, Any]:
    r"""Restores what :func:`save_state` wrote and returns the loop's counters.

    Raises:
        InputError: There is no resumable state in the folder, or it is corrupt.
    """
    path = folder / LAST_STATE
    if not path.exists():
        raise InputError(f"{folder} holds no state to resume from ({LAST_STATE} missing)")
    tensors = _load_tensors(folder / LAST)
    state = json.loads(path.read_text())
    model.load_state_dict({k[6:]: v for k, v in tensors.items() if k.startswith("model.")})
    optimizer_state: dict[int, dict[str, torch.Tensor]] = {}
    for key, value in tensors.items():
        if key.startswith("optimizer."):
            _, index, name = key.split(".", 2)
            optimizer_state.setdefault(int(index), {})[name] = value
    optimizer.load_state_dict(
        {"state": optimizer_state, "param_groups": state.pop("param_groups")}
    )
    return state
