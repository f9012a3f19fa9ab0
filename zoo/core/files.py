r"""Files: atomic writes (a reader sees the old file or the whole new one, never half) and
their checksums."""

__all__ = ["partial_path", "read_toml", "sha256_file", "write_json"]

import hashlib
import json
import os
import tomllib
from pathlib import Path
from typing import Any

from zoo.errors import InputError


def partial_path(path: Path) -> Path:
    r"""The temporary name a file is written under before :func:`os.replace` moves it."""
    return path.with_name(f"{path.name}.partial-{os.getpid()}")


def write_json(path: Path, data: dict[str, Any]) -> None:
    r"""Writes indented JSON through a temporary file and an atomic rename."""
    partial = partial_path(path)
    partial.write_text(json.dumps(data, indent=2) + "\n")
    os.replace(partial, path)


def sha256_file(path: Path) -> str:
    r"""Hex sha256 of a file, read in 1 MiB blocks."""
    digest = hashlib.sha256()
    with open(path, "rb") as file:
        for block in iter(lambda: file.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def read_toml(path: Path, what: str) -> dict[str, Any]:
    r"""The parsed TOML of a file, with one-line errors that say what the file is.

    Arguments:
        path: The file.
        what: What it is, for the errors: ``"recipe"``, ``"flight recipe"``.

    Raises:
        InputError: The file cannot be read or does not parse.
    """
    try:
        text = path.read_text()
    except OSError as error:
        raise InputError(f"cannot read {what} {path}: {error.strerror}") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise InputError(f"{what} {path} does not parse: {error}") from None
