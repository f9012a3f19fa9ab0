r"""``zoo pull``: a registry's model fetched into the user cache, verified, atomically.

A model's files land in ``<cache>/<name>/<version>/`` only when all of them are there and
match their sha256: they are fetched into a hidden partial folder beside it, which is renamed
into place at the end and removed on any failure or interruption, so the cache never holds half
a model. Files come over HTTP with pooch (sha256 check, temporary file, rename) or are copied
from a registry folder with the same checks. A cached model is used without asking the registry
again; ``force`` fetches it anew, and the copy in the cache is replaced only by a whole one.

References:
    pooch: https://www.fatiando.org/pooch/
"""

__all__ = ["CACHE_VARIABLE", "ENTRY", "cache_root", "cached_versions", "pull", "verify_folder"]

import json
import os
import re
import shutil
import warnings
from pathlib import Path
from typing import Any

from zoo.core.files import sha256_file
from zoo.errors import ChecksumError, InputError
from zoo.registry.index import (
    RegistryUnreachable,
    default_registry,
    is_url,
    lookup,
    parse_spec,
    read_index,
    version_key,
)

CACHE_VARIABLE = "ZOO_CACHE"
ENTRY = ".registry-entry.json"
r"""The index entry a cached model was fetched by, kept in its folder to verify it later."""


def cache_root() -> Path:
    r"""``$ZOO_CACHE`` if set, else the platform's cache folder for ``aleatoric-zoo``."""
    chosen = os.environ.get(CACHE_VARIABLE)
    if chosen:
        return Path(chosen)
    import pooch

    return Path(pooch.os_cache("aleatoric-zoo"))


def cached_versions(name: str, cache: Path | None = None) -> list[str]:
    r"""The versions of ``name`` in the cache, oldest first."""
    folder = (cache or cache_root()) / name
    if not folder.is_dir():
        return []
    # Partial and replaced folders are hidden: only whole fetches of a version count.
    found = [
        v.name
        for v in folder.iterdir()
        if re.fullmatch(r"\d+\.\d+\.\d+", v.name) and (v / ENTRY).is_file()
    ]
    return sorted(found, key=version_key)


def verify_folder(folder: Path, files: dict[str, dict[str, Any]]) -> str | None:
    r"""The first of ``files`` that ``folder`` lacks or holds with another sha256, else
    ``None``."""
    for path, file in files.items():
        local = folder / path
        if not local.is_file() or sha256_file(local) != file["sha256"]:
            return path
    return None


def pull(
    spec: str,
    registry: str | Path | None = None,
    cache: Path | None = None,
    force: bool = False,
) -> Path:
    r"""Fetches ``NAME[@VERSION]`` from a registry into the cache; returns its export folder.

    A version already cached is returned without asking the registry (after checking its
    files' sha256); a bare name is satisfied by the newest cached version. Where the registry
    cannot be reached, a cached copy is used with a warning.

    Arguments:
        spec: ``NAME`` (the newest version) or ``NAME@VERSION``.
        registry: A folder or ``http(s)://`` URL [:func:`~zoo.registry.default_registry`].
        cache: The cache folder [:func:`cache_root`].
        force: Fetch again, even if cached.

    Raises:
        InputError: An unknown name or version; a registry that cannot be reached, with no
            cached copy; a transfer or disk error (nothing is left half-written).
        ChecksumError: A fetched or cached file does not match the index's sha256.
    """
    name, version = parse_spec(spec)
    cache = Path(cache) if cache is not None else cache_root()
    cached = cached_versions(name, cache)
    wanted = version or (cached[-1] if cached else None)
    if not force and wanted in cached:
        return _checked(cache / name / wanted, f"{name}@{wanted}")
    where = str(registry if registry is not None else default_registry())
    try:
        index = read_index(where)
    except RegistryUnreachable as error:
        fallback = wanted if wanted in cached else None
        if fallback is None:
            raise
        warnings.warn(f"{error}; using the cached copy of {name}@{fallback}", stacklevel=2)
        return _checked(cache / name / fallback, f"{name}@{fallback}")
    version = lookup(index, name, version, where)
    entry = index["models"][name][version]
    return _fetch(where, name, version, entry, cache / name)


def _checked(folder: Path, label: str) -> Path:
    r"""A cached model's folder, after checking its files against the entry it was fetched by."""
    try:
        entry = json.loads((folder / ENTRY).read_text())
        bad = verify_folder(folder, entry["files"])
    except (OSError, ValueError, KeyError, TypeError):
        bad = ENTRY
    if bad is not None:
        raise ChecksumError(
            f"the cached copy of {label} is damaged ({bad} does not match its sha256); "
            "zoo pull --force fetches it again"
        )
    return folder


def _fetch(where: str, name: str, version: str, entry: dict[str, Any], parent: Path) -> Path:
    r"""Fetches a version's files into a partial folder and renames it into place."""
    final = parent / version
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise InputError(f"cannot write the cache {parent}: {error.strerror}") from None
    partial = parent / f".{version}.partial-{os.getpid()}"
    shutil.rmtree(partial, ignore_errors=True)
    try:
        for path, file in entry["files"].items():
            _fetch_file(where, f"{name}/{version}/{path}", file, partial / path)
        (partial / ENTRY).write_text(json.dumps(entry, indent=2) + "\n")
        _replace(partial, final)
    except OSError as error:
        raise InputError(
            f"cannot fetch {name}@{version} into {parent}: {error.strerror or error}; "
            "nothing was cached"
        ) from None
    finally:
        shutil.rmtree(partial, ignore_errors=True)
    return final


def _fetch_file(where: str, relative: str, file: dict[str, Any], target: Path) -> None:
    r"""One file, verified against its sha256, written to ``target`` whole or not at all."""
    target.parent.mkdir(parents=True, exist_ok=True)
    if is_url(where):
        _download(f"{where.rstrip('/')}/{relative}", file, target)
        return
    source = Path(where) / relative
    temporary = target.with_name(f"{target.name}.partial")
    try:
        shutil.copyfile(source, temporary)
    except FileNotFoundError:
        raise InputError(f"registry {where} lists {relative} but does not hold it") from None
    if sha256_file(temporary) != file["sha256"]:
        raise ChecksumError(
            f"{relative} in registry {where} does not match its sha256 in the index: refused"
        )
    os.replace(temporary, target)


def _download(url: str, file: dict[str, Any], target: Path) -> None:
    import pooch
    import requests

    pooch.get_logger().setLevel("WARNING")
    try:
        pooch.retrieve(
            url,
            known_hash=f"sha256:{file['sha256']}",
            fname=target.name,
            path=target.parent,
            progressbar=False,
        )
    except ValueError as error:
        if "hash" not in str(error).lower():
            raise
        raise ChecksumError(f"{url} does not match its sha256 in the index: refused") from None
    except requests.RequestException as error:
        raise InputError(f"cannot fetch {url}: {error}; nothing was cached") from None


def _replace(partial: Path, final: Path) -> None:
    r"""Moves a whole fetched folder to ``final``, replacing an earlier copy only once the new
    one is complete."""
    if not final.exists():
        os.replace(partial, final)
        return
    old = final.with_name(f".{final.name}.old-{os.getpid()}")
    os.replace(final, old)
    os.replace(partial, final)
    shutil.rmtree(old, ignore_errors=True)
