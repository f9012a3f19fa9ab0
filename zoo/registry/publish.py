r"""``zoo publish``: an export folder added to a registry folder, under its model id and a
version that never changes afterwards.

The files are copied into ``<registry>/<name>/<version>/`` through a partial folder and a
rename, and only then is the index rewritten, atomically: a publish that stops half-way leaves
the registry as it was. Publishing the same files again under a published version is a no-op;
other files under it are refused (bump the version).
"""

__all__ = ["publish", "summary"]

import datetime
import json
import os
import shutil
from pathlib import Path
from typing import Any

from zoo.core.files import sha256_file, write_json
from zoo.errors import InputError
from zoo.registry.catalogue import describe_export
from zoo.registry.index import INDEX, INDEX_FORMAT, check_index, is_url, parse_spec
from zoo.runtime.model import MANIFEST


def summary(export: Path) -> dict[str, Any]:
    r"""What ``zoo models`` shows of an export, read from its manifest, card and bench."""
    row = describe_export(export)
    if row is None:
        raise InputError(f"{export} is not an export folder (no readable {MANIFEST})")
    return {key: row[key] for key in row if key != "folder"}


def publish(
    export: Path, registry: Path, version: str = "1.0.0", command: str | None = None
) -> dict[str, Any]:
    r"""Adds an export folder to a registry folder; returns its index entry.

    Arguments:
        export: A folder written by ``zoo export --onnx`` (with its card as ``README.md`` and
            its ``bench.json``, for the summary ``zoo models`` shows).
        registry: The registry folder; made, with an empty index, if missing.
        version: The version to publish it as, ``MAJOR.MINOR.PATCH``.
        command: The command that trained the model, recorded in the entry.

    Raises:
        InputError: Not an export folder; a URL as registry; a version already published with
            other files.
    """
    export, registry = Path(export), Path(registry)
    if is_url(registry):
        raise InputError("zoo publish writes to a registry folder, not a URL; upload the folder")
    about = summary(export)
    name = about["model_id"]
    parse_spec(f"{name}@{version}")
    files = {
        path.relative_to(export).as_posix(): _file(path)
        for path in sorted(export.rglob("*"))
        if path.is_file()
    }
    index = _read_or_new(registry)
    published = index["models"].get(name, {}).get(version)
    if published is not None:
        old = published["files"]
        if old != files:
            changed = sorted(p for p in set(files) | set(old) if files.get(p) != old.get(p))
            raise InputError(
                f"{name}@{version} is published in {registry} with other files "
                f"({', '.join(changed[:3])} differ); publish it as a new --version"
            )
        return published
    entry = {
        "files": files,
        "bytes": sum(file["bytes"] for file in files.values()),
        "card": about,
        "command": command,
        "published": datetime.date.today().isoformat(),
    }
    _copy(export, registry / name / version, files)
    index["models"].setdefault(name, {})[version] = entry
    write_json(registry / INDEX, index)
    return entry


def _file(path: Path) -> dict[str, Any]:
    return {"sha256": sha256_file(path), "bytes": path.stat().st_size}


def _read_or_new(registry: Path) -> dict[str, Any]:
    path = registry / INDEX
    if not path.exists():
        return {"format": INDEX_FORMAT, "models": {}}
    try:
        index = json.loads(path.read_text())
    except (OSError, ValueError) as error:
        raise InputError(f"cannot read {path}: {error}") from None
    check_index(index, str(registry))
    return index


def _copy(export: Path, target: Path, files: dict[str, Any]) -> None:
    r"""Copies the files into ``target`` through a partial folder renamed at the end."""
    if target.exists():
        raise InputError(f"{target} exists but its index does not list it; move it away")
    partial = target.with_name(f".{target.name}.partial-{os.getpid()}")
    shutil.rmtree(partial, ignore_errors=True)
    try:
        for path in files:
            (partial / path).parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(export / path, partial / path)
        os.replace(partial, target)
    except OSError as error:
        raise InputError(f"cannot write {target}: {error.strerror or error}") from None
    finally:
        shutil.rmtree(partial, ignore_errors=True)
