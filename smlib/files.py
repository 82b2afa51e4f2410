"""Writing files so that nothing is ever half-written (``atomic_write``), and checkpoint values
that load with ``torch.load(weights_only=True)`` (``to_storable`` / ``to_numpy``).

Every file smlib writes (prepared data, checkpoints, classifiers, metrics, histories, figures)
goes through one helper: the content is written to a temporary file in the same folder (named
with the process id and a random tag, so two writers never share one), flushed to disk, then renamed over the
target with ``os.replace``. A crash at any moment leaves the old file or the new one, never a
partial one.
"""

from __future__ import annotations

import contextlib
import json
import os
import uuid
from pathlib import Path
from typing import IO, Any, Callable, Iterator

import numpy as np
import torch

__all__ = ["atomic_destination", "atomic_write", "atomic_write_text", "atomic_write_json", "to_storable", "to_numpy"]


@contextlib.contextmanager
def atomic_destination(path: str | os.PathLike) -> Iterator[Path]:
    """A temporary path beside ``path`` (same suffix, for writers that go by it) to write to;
    renamed to ``path`` when the block ends without error, removed in any case.

    For writers that want a file name rather than a handle (matplotlib's animation writers).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp{path.suffix}")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def atomic_write(path: str | os.PathLike, write: Callable[[IO[bytes]], Any], fsync: bool = True) -> Path:
    """Call ``write(handle)`` on a temporary binary file beside ``path``, then rename it to ``path``.

    The folder is created if needed. On any error the temporary file is removed and ``path`` is
    left as it was.
    """
    path = Path(path)
    with atomic_destination(path) as tmp, open(tmp, "wb") as handle:
        write(handle)
        handle.flush()
        if fsync:
            os.fsync(handle.fileno())
    return path


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    return atomic_write(path, lambda handle: handle.write(text.encode("utf-8")), fsync=False)


def atomic_write_json(path: str | os.PathLike, values: Any) -> Path:
    """Write ``values`` as indented strict JSON (no NaN) to ``path`` atomically."""
    return atomic_write_text(path, json.dumps(values, indent=2, allow_nan=False) + "\n")


def to_storable(value: Any) -> Any:
    """numpy arrays -> torch tensors (recursively), so checkpoints load with weights_only=True."""
    if isinstance(value, np.ndarray):
        return torch.from_numpy(value.copy())  # a contiguous copy (keeps 0-d arrays 0-d)
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, dict):
        return {k: to_storable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(to_storable(v) for v in value)
    return value


def to_numpy(value: Any) -> Any:
    """The inverse of ``to_storable`` for dicts of tensors."""
    if isinstance(value, torch.Tensor):
        return value.numpy()
    if isinstance(value, dict):
        return {k: to_numpy(v) for k, v in value.items()}
    return value
