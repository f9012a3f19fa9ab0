r"""A folder claimed by one command at a time: an exclusive lock held while the command runs.

The claim is an ``flock`` on a file in the folder, so the kernel releases it when its process
ends however it ends (``kill -9`` included) and no stale claim is ever left to clear by hand.
The file names its holder for the message a second command gets, and goes when the claim is
released.
"""

__all__ = ["CLAIM", "FolderInUse", "claim"]

import fcntl
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from zoo.errors import InputError

CLAIM = ".zoo-claim"

_held: dict[Path, int] = {}
r"""The claims this process holds, by path, with how many nested blocks hold each."""


class FolderInUse(InputError):
    r"""Another command holds the folder."""


@contextmanager
def claim(folder: Path, holder: str, name: str = CLAIM) -> Iterator[None]:
    r"""Holds ``folder`` (created if missing) for the block: another process that claims it
    meanwhile gets :class:`FolderInUse`. Claims nest within one process, so a command that
    calls another's library function on its folder does not lock itself out.

    Arguments:
        folder: The run, export or output folder.
        holder: What holds it, for the message, e.g. ``zoo train``.
        name: The claim file; jobs that share a folder by design (a build's shard jobs) each
            claim their own.

    Raises:
        FolderInUse: Another process holds the claim.
        InputError: The folder cannot be created or written.
    """
    path = (Path(folder) / name).resolve()
    if path in _held:
        _held[path] += 1
        try:
            yield
        finally:
            _held[path] -= 1
        return
    try:
        Path(folder).mkdir(parents=True, exist_ok=True)
        descriptor = _lock(path, folder)
    except OSError as error:
        raise InputError(f"cannot write {folder}: {error.strerror}") from None
    os.ftruncate(descriptor, 0)
    os.write(descriptor, f"{holder} (pid {os.getpid()})\n".encode())
    _held[path] = 1
    try:
        yield
    finally:
        del _held[path]
        # Removed while still locked: a process waiting on this file finds it gone and
        # claims a new one.
        path.unlink(missing_ok=True)
        os.close(descriptor)


def _lock(path: Path, folder: Path) -> int:
    r"""A descriptor of the claim file at ``path``, exclusively locked."""
    while True:
        descriptor = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(descriptor, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.read(descriptor, 200).decode(errors="replace").strip()
            os.close(descriptor)
            raise FolderInUse(
                f"{folder} is in use by {holder or 'another command'}; wait for it to end or "
                "choose another folder"
            ) from None
        try:
            same = os.stat(path).st_ino == os.fstat(descriptor).st_ino
        except FileNotFoundError:
            same = False
        if same:
            return descriptor
        os.close(descriptor)
