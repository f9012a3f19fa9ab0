r"""Files: atomic writes (a reader sees the old file or the whole new one, never half) and
their checksums."""

__all__ = ["partial_path", "sha256_file", "write_json"]

import hashlib
import json
import os
from pathlib import Path
from typing import Any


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
