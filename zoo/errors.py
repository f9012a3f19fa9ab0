r"""Errors that the command line reports as one line, with exit code 2 for bad input."""

__all__ = ["ChecksumError", "InputError", "MissingExtra"]


class InputError(Exception):
    r"""Bad input from the user: a recipe, a file, a path or an option that cannot be used."""


class ChecksumError(InputError):
    r"""A file on disk does not match the checksum its manifest records."""


class MissingExtra(InputError, ImportError):
    r"""An optional dependency of an adapter is not installed; the message names the extra.

    Arguments:
        module: The adapter, e.g. ``zoo.estimators.gtsam``.
        package: The missing package as its users know it, e.g. ``GTSAM``.
        extra: The extra of ``aleatoric-zoo`` that installs it.
    """

    def __init__(self, module: str, package: str, extra: str) -> None:
        super().__init__(f"{module} needs {package}: pip install 'aleatoric-zoo[{extra}]'")
