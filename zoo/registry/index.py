r"""A registry's ``index.json``: its models, each version's files with their sha256 and size, and
a summary of its card.

A registry is a folder or an ``http(s)://`` base URL. Its index lists, for every model name
(the export's model id, ``family.dataset``) and version, the files of the export folder as
paths relative to ``<name>/<version>/``, which is where the registry holds them. A published
version never changes (:func:`zoo.registry.publish`).

References:
    The index follows pooch's registry files (sha256 per file, fetched once and cached):
    https://www.fatiando.org/pooch/latest/registry-files.html
"""

__all__ = [
    "INDEX",
    "INDEX_FORMAT",
    "RegistryUnreachable",
    "UnknownModel",
    "check_index",
    "default_registry",
    "is_url",
    "lookup",
    "parse_spec",
    "read_index",
    "version_key",
]

import difflib
import json
import os
import re
from pathlib import Path
from typing import Any

from zoo.errors import InputError

INDEX = "index.json"
INDEX_FORMAT = "aleatoric-zoo/registry/1"
REGISTRY_VARIABLE = "ZOO_REGISTRY"
SHIPPED = Path(__file__).resolve().parent.parent.parent / "pretrained"
r"""The repository's own registry of pretrained models."""

_VERSION = re.compile(r"^\d+\.\d+\.\d+$")
_NAME = re.compile(r"^[a-z0-9][a-z0-9.\-]*$")


class RegistryUnreachable(InputError):
    r"""A registry's index cannot be fetched or read: a cached copy may serve instead."""


class UnknownModel(InputError):
    r"""A registry holds no model of that name, or not that version of it."""


def is_url(registry: str | Path) -> bool:
    r"""Whether a registry is an ``http(s)://`` base URL rather than a folder."""
    return str(registry).startswith(("http://", "https://"))


def default_registry() -> str:
    r"""``$ZOO_REGISTRY`` if set, else the repository's ``pretrained/`` folder.

    Raises:
        InputError: Neither is there (an installed package without its repository).
    """
    chosen = os.environ.get(REGISTRY_VARIABLE)
    if chosen:
        return chosen
    if (SHIPPED / INDEX).is_file():
        return str(SHIPPED)
    raise InputError(f"no registry: pass --registry or set {REGISTRY_VARIABLE}")


def version_key(version: str) -> tuple[int, ...]:
    r"""A version ``MAJOR.MINOR.PATCH`` as a tuple that sorts as versions do."""
    return tuple(int(part) for part in version.split("."))


def parse_spec(spec: str) -> tuple[str, str | None]:
    r"""``NAME[@VERSION]`` as ``(name, version or None)``.

    Raises:
        InputError: The name or the version is not well formed.
    """
    name, _, version = str(spec).partition("@")
    if not _NAME.match(name):
        raise InputError(f"{spec!r} is not a model name (family.dataset, lower case)")
    if version and not _VERSION.match(version):
        raise InputError(f"{spec!r}: a version is MAJOR.MINOR.PATCH, got {version!r}")
    return name, version or None


def read_index(registry: str | Path) -> dict[str, Any]:
    r"""The checked index of a registry folder or URL.

    Raises:
        InputError: The registry cannot be reached or read, or its index is not one.
    """
    where = str(registry)
    if is_url(where):
        import requests

        url = f"{where.rstrip('/')}/{INDEX}"
        try:
            response = requests.get(url, timeout=10)
            response.raise_for_status()
            text = response.text
        except requests.RequestException as error:
            raise RegistryUnreachable(f"registry {where} cannot be reached: {error}") from None
    else:
        try:
            text = (Path(where) / INDEX).read_text()
        except OSError as error:
            raise RegistryUnreachable(
                f"registry {where} cannot be read: no {INDEX} ({error.strerror})"
            ) from None
    try:
        index = json.loads(text)
    except ValueError:
        raise InputError(f"registry {where}: {INDEX} is not JSON") from None
    check_index(index, where)
    return index


def check_index(index: Any, where: str) -> None:
    r"""Checks that ``index`` is a registry index: its models' versions each list files with a
    sha256 and a size, at paths inside the version's folder.

    Raises:
        InputError: It is not.
    """

    def fail(what: str) -> None:
        raise InputError(f"registry {where}: {INDEX} is not a registry index: {what}")

    if not isinstance(index, dict) or index.get("format") != INDEX_FORMAT:
        fail(f"format is not {INDEX_FORMAT!r}")
    models = index.get("models")
    if not isinstance(models, dict):
        fail("no models")
    for name, versions in models.items():
        if not _NAME.match(name) or not isinstance(versions, dict):
            fail(f"model {name!r}")
        for version, entry in versions.items():
            files = entry.get("files") if isinstance(entry, dict) else None
            if not _VERSION.match(version) or not isinstance(files, dict) or not files:
                fail(f"{name}@{version} lists no files")
            for path, file in files.items():
                parts = Path(path).parts
                if Path(path).is_absolute() or ".." in parts or not parts:
                    fail(f"{name}@{version} has file {path!r} outside its folder")
                if not isinstance(file, dict) or not re.fullmatch(
                    r"[0-9a-f]{64}", str(file.get("sha256"))
                ):
                    fail(f"{name}@{version}: {path} has no sha256")


def lookup(index: dict[str, Any], name: str, version: str | None, where: str) -> str:
    r"""The version of ``name`` a pull gets: ``version``, or the newest.

    Raises:
        InputError: The registry has no such model or version; the message names the closest
            names or the versions there are.
    """
    models = index["models"]
    if name not in models:
        close = difflib.get_close_matches(name, list(models), n=3, cutoff=0.5)
        hint = f"; closest: {', '.join(close)}" if close else f"; it has {len(models)} models"
        raise UnknownModel(
            f"there is no model {name!r} in registry {where}{hint} (zoo models lists them)"
        )
    versions = sorted(models[name], key=version_key)
    if version is None:
        return versions[-1]
    if version not in models[name]:
        raise UnknownModel(
            f"{name} has no version {version} in registry {where}; versions: {', '.join(versions)}"
        )
    return version
