r"""Errors that the command line reports as one line, with exit code 2 for bad input."""

__all__ = ["ChecksumError", "InputError"]


class InputError(Exception):
    r"""Bad input from the user: a recipe, a file, a path or an option that cannot be used."""


class ChecksumError(InputError):
    r"""A file on disk does not match the checksum its manifest records."""
