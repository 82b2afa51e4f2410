"""Errors that name the file, line or value at fault and what was expected."""

from __future__ import annotations


class SmlibError(ValueError):
    """Base class of every error smlib raises on bad input."""


class BVHError(SmlibError):
    """A BVH file that cannot be parsed; the message names the file and line."""

    def __init__(self, path: object, message: str, line: int | None = None):
        where = f"{path}" if line is None else f"{path}:{line}"
        super().__init__(f"{where}: {message}")
        self.path, self.line = path, line


class DataError(SmlibError):
    """Missing, empty or mis-named data."""


class CheckpointError(SmlibError):
    """A checkpoint that is missing, corrupt or from another config or dataset."""
