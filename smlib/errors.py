"""Errors that name the file, line or value at fault and what was expected.

Every error smlib raises on bad input is a ``SmlibError`` (a ``ValueError``). The command line
(``smlib.cli``) catches it once and prints it as one line, ``error: ...``, exiting with 1.
"""

from __future__ import annotations

__all__ = ["SmlibError", "BVHError", "DataError", "CheckpointError", "TrainingError", "EvaluationError"]


class SmlibError(ValueError):
    """Base class of every error smlib raises on bad input."""


class BVHError(SmlibError):
    """A BVH file that cannot be parsed, or one on another skeleton; the message names the file and line."""

    def __init__(self, path: object, message: str, line: int | None = None):
        where = f"{path}" if line is None else f"{path}:{line}"
        super().__init__(f"{where}: {message}")
        self.path, self.line = path, line


class DataError(SmlibError):
    """Missing, empty or mis-named data."""


class CheckpointError(SmlibError):
    """A checkpoint that is missing, corrupt or from another config or dataset."""


class TrainingError(SmlibError):
    """Training stopped (e.g. a non-finite loss); the message names the step and the term."""


class EvaluationError(SmlibError):
    """Features or samples that cannot be scored as asked."""
