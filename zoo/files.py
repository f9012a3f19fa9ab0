r"""Atomic file writes: a reader sees the old file or the whole new one, never half."""

__all__ = ["partial_path", "write_json"]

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
